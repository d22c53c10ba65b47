"""A faster traffic step for highway-env's :class:`~highway_env.road.road.Road`, same semantics.

Nearly all of an episode's time is highway-env's own traffic step (docs/design/evaluation.md,
"A fast traffic step"): every IDM car's neighbour search projects every vehicle onto a lane, and
the collision check runs over every pair. Positions do not move while the vehicles act, nor while
collisions are checked, so both can share work without changing a single result:

- **Neighbours.** During :meth:`Road.act` each lane's projection of every vehicle and object
  (``lane.local_coordinates`` and ``lane.on_lane``, highway-env's own functions) is made once, on
  the first query of that lane, and every :meth:`Road.neighbour_vehicles` reads it. The choice is
  highway-env's: the nearest vehicle at or ahead of the query (the last in road order on a tie),
  the nearest strictly behind (the first on a tie).
- **Collisions.** :meth:`Road.step` calls ``handle_collisions`` only for the pairs that
  highway-env's own spherical pre-check could let through (with a micrometre of slack), in
  highway-env's pair order; for every other pair the call does nothing.
- **Lanes** (:mod:`services.sim.lanes`): lane coordinates and the closest-lane search of
  straight, sine and circular lanes on Python floats, highway-env's arithmetic in its order.
- **IDM cars** (:mod:`services.sim.idm`): each ``IDMVehicle`` acts (steering, IDM, MOBIL's
  accelerations) and moves (the bicycle step) on Python floats, highway-env's code in its order.
- **Few entities** (under ``MIN_ENTITIES``: merge, the roundabout): neighbours are highway-env's
  scan on the float coordinates, collisions its spherical pre-check on floats (with the slack).

The floats are numpy's bits where :mod:`services.sim.floats` finds, at import, that this machine's
math gives them; where it does not, that part runs highway-env's code.

:func:`install` puts all of it on one road (each reset builds a new road, so the sim installs it
after every reset): methods on that road, its network, its lanes and its IDM cars, never on
highway-env's classes, which are neither forked nor changed. Anything not covered here
(connected-lane search, other vehicle classes, queries outside ``act``) runs highway-env's own
code. ``COMDRIVE_REFERENCE_SIM=1`` (or ``--reference-sim``) keeps highway-env's code throughout,
for comparison.
"""

from __future__ import annotations

import bisect
import math
import os
import types

import numpy as np
from highway_env.road.lane import StraightLane
from highway_env.road.road import Road
from highway_env.vehicle.objects import Landmark

from services.sim.floats import VECTOR_PROJECTION
from services.sim.idm import act_one, step_one
from services.sim.lanes import ClosestLane, lane_math

#: Set to "1" to run highway-env's own traffic step (``--reference-sim``).
REFERENCE_ENV = "COMDRIVE_REFERENCE_SIM"
#: Slack of the collision pre-filter (m): far above float rounding, far below any vehicle size.
PREFILTER_SLACK_M = 1e-6
#: On a road with fewer entities (vehicles and objects) sharing the lane projections costs more
#: than it saves: neighbours and collisions are scanned entity by entity on floats instead.
MIN_ENTITIES = 12


def reference_requested() -> bool:
    """Whether the environment asks for highway-env's own traffic step."""
    return os.environ.get(REFERENCE_ENV, "") not in ("", "0")


class _ActPhase:
    """What one ``Road.act`` shares: no vehicle moves while the vehicles act, so each lane queried
    for neighbours gets every entity's coordinates once (highway-env's ``local_coordinates`` and
    ``on_lane``, or for a straight lane the same arithmetic over all entities at once), sorted."""

    def __init__(self, road: Road) -> None:
        self.entities = road.vehicles + road.objects
        self.index = {id(e): i for i, e in enumerate(self.entities)}
        #: Landmarks are never neighbours (highway-env skips them).
        self.eligible = np.array([not isinstance(e, Landmark) for e in self.entities], dtype=bool)
        self.xy = np.array([e.position for e in self.entities], dtype=float).reshape(-1, 2)  # (n + m, 2)
        #: id(lane) -> (lane, each entity's coordinate, sorted on-lane (coordinate, entity index))
        self._sorted: dict[int, tuple[object, list[float], list[tuple[float, int]]]] = {}

    def _project(self, lane) -> tuple[list[float], list[bool]]:
        if VECTOR_PROJECTION and type(lane) is StraightLane:
            delta = self.xy - lane.start
            s = delta[:, 0] * lane.direction[0] + delta[:, 1] * lane.direction[1]
            lat = delta[:, 0] * lane.direction_lateral[0] + delta[:, 1] * lane.direction_lateral[1]
            on = ((np.abs(lat) <= lane.width / 2 + 1)
                  & (-lane.VEHICLE_LENGTH <= s) & (s < lane.length + lane.VEHICLE_LENGTH))
            return s.tolist(), (on & self.eligible).tolist()
        s_all, on = [], []
        for entity, eligible in zip(self.entities, self.eligible):
            s_i, lat_i = lane.local_coordinates(entity.position)
            s_all.append(s_i)
            on.append(bool(eligible) and bool(lane.on_lane(entity.position, s_i, lat_i, margin=1)))
        return s_all, on

    def on(self, lane) -> tuple[list[float], list[tuple[float, int]] | None]:
        """Each entity's longitudinal coordinate on ``lane``, and the (coordinate, index) of those on
        it (highway-env's ``on_lane`` with a 1 m margin; landmarks never count), sorted; None for
        the latter where a coordinate is not finite."""
        cached = self._sorted.get(id(lane))
        if cached is None or cached[0] is not lane:
            s_all, on = self._project(lane)
            if not all(map(math.isfinite, s_all)):  # no order to keep: highway-env's scan decides
                return s_all, None
            cached = (lane, s_all, sorted((s_i, i) for i, (s_i, o) in enumerate(zip(s_all, on)) if o))
            self._sorted[id(lane)] = cached
        return cached[1], cached[2]


def _act(road: Road) -> None:
    """``Road.act``: every vehicle acts (:func:`~services.sim.idm.act_one`), with one :class:`_ActPhase` shared by
    every vehicle's neighbour questions where the road holds enough entities."""
    if len(road.vehicles) + len(road.objects) >= MIN_ENTITIES:
        road._comdrive_phase = _ActPhase(road)
    else:  # few: each entity's position as floats, once, for the scans
        road._comdrive_scan = [(v, float(v.position[0]), float(v.position[1]))
                               for v in road.vehicles + road.objects if not isinstance(v, Landmark)]
    try:
        for vehicle in road.vehicles:
            act_one(vehicle)
    finally:
        road._comdrive_phase = road._comdrive_scan = None


def _neighbour_vehicles(road: Road, vehicle, lane_index=None):
    """``Road.neighbour_vehicles`` from the act phase's sorted coordinates (highway-env's code where
    they do not apply): the nearest entity at or ahead (the last in road order on a tie), the
    nearest strictly behind (the first on a tie)."""
    if road.neighbour_vehicles_connected_lanes:
        return Road.neighbour_vehicles(road, vehicle, lane_index)
    lane_index = lane_index or vehicle.lane_index
    if not lane_index:
        return None, None
    lane = road.network.get_lane(lane_index)
    phase = getattr(road, "_comdrive_phase", None)
    if phase is None:
        return _neighbours_by_scan(road, vehicle, lane_index, lane)
    s_all, on = phase.on(lane)
    me = phase.index.get(id(vehicle))
    if me is not None and phase.entities[me] is vehicle:
        s = s_all[me]
    else:
        me, s = None, lane.local_coordinates(vehicle.position)[0]
    if on is None or not math.isfinite(s):
        return Road.neighbour_vehicles(road, vehicle, lane_index)
    k = bisect.bisect_left(on, (s, -1))  # the first entry with coordinate >= s
    front = nearest = None
    for s_v, i in on[k:]:
        if i == me:
            continue
        if nearest is None:
            nearest = s_v
        elif s_v != nearest:
            break
        front = i  # sorted by index within a tie: the last one wins
    rear = None
    if k > 0:
        nearest, rear = on[k - 1]
        j = k - 2
        while j >= 0 and on[j][0] == nearest:
            rear = on[j][1]  # the first one on a tie
            j -= 1
    entities = phase.entities
    return (None if front is None else entities[front]), (None if rear is None else entities[rear])


def _neighbours_by_scan(road: Road, vehicle, lane_index, lane):
    """``Road.neighbour_vehicles`` on ``lane`` as highway-env scans it, entity by entity, on the
    lane's float coordinates (:class:`~services.sim.lanes.LaneMath`; highway-env's code where it
    has none)."""
    lane_math_ = getattr(lane, "_comdrive_math", None)
    if lane_math_ is None:
        return Road.neighbour_vehicles(road, vehicle, lane_index)
    local, length, vehicle_length = lane_math_.local, lane_math_.length, lane.VEHICLE_LENGTH
    half_width = lane_math_.width / 2 + 1  # on_lane's width_at(s) / 2 + margin, margin 1 m
    s = lane.local_coordinates(vehicle.position)[0]
    s_front = s_rear = None
    v_front = v_rear = None
    entities = getattr(road, "_comdrive_scan", None)
    if entities is None:  # a query outside Road.act
        entities = [(v, float(v.position[0]), float(v.position[1]))
                    for v in road.vehicles + road.objects if not isinstance(v, Landmark)]
    for v, x, y in entities:
        if v is vehicle:
            continue
        s_v, lat_v = local(x, y)
        if not (abs(lat_v) <= half_width and -vehicle_length <= s_v < length + vehicle_length):
            continue  # highway-env's on_lane with a 1 m margin
        if s <= s_v and (s_front is None or s_v <= s_front):
            s_front, v_front = s_v, v
        if s_v < s and (s_rear is None or s_v > s_rear):
            s_rear, v_rear = s_v, v
    return v_front, v_rear


def _swept_gaps(entities: list, pairs: np.ndarray, dt: float) -> np.ndarray:
    """For each pair (i, j): the largest gap over both boxes' axes between box i swept by the
    pair's relative displacement over ``dt`` and box j (m), the quantity highway-env's
    ``are_polygons_intersecting`` finds positive exactly when the boxes neither touch nor will."""
    centre = np.array([e.position for e in entities], dtype=float)  # (k, 2)
    heading = np.array([e.heading for e in entities], dtype=float)
    half_length = np.array([e.LENGTH for e in entities], dtype=float) / 2.0
    half_width = np.array([e.WIDTH for e in entities], dtype=float) / 2.0
    speed = np.array([e.speed for e in entities], dtype=float)
    direction = np.stack([np.cos(heading), np.sin(heading)], axis=1)  # (k, 2)
    normal = np.stack([-direction[:, 1], direction[:, 0]], axis=1)
    a, b = pairs[:, 0], pairs[:, 1]
    axes = np.stack([direction[a], normal[a], direction[b], normal[b]], axis=1)  # (p, 4, 2)

    def extent(idx):  # (p, 4): the box's half-extent along each axis
        return (half_length[idx, None] * np.abs((axes * direction[idx, None, :]).sum(axis=2))
                + half_width[idx, None] * np.abs((axes * normal[idx, None, :]).sum(axis=2)))

    centre_a = (axes * centre[a, None, :]).sum(axis=2)
    centre_b = (axes * centre[b, None, :]).sum(axis=2)
    min_a, max_a = centre_a - extent(a), centre_a + extent(a)
    min_b, max_b = centre_b - extent(b), centre_b + extent(b)
    relative = (speed[a, None] * direction[a] - speed[b, None] * direction[b]) * dt  # (p, 2)
    sweep = (axes * relative[:, None, :]).sum(axis=2)
    min_a = np.where(sweep < 0, min_a + sweep, min_a)
    max_a = np.where(sweep < 0, max_a, max_a + sweep)
    gap = np.where(min_a < min_b, min_b - max_a, min_a - max_b)
    return gap.max(axis=1)


def _box(entity) -> tuple[float, ...]:
    """(x, y, cos, sin, half length, half width, speed) of an entity, floats."""
    heading = float(entity.heading)
    return (float(entity.position[0]), float(entity.position[1]), math.cos(heading), math.sin(heading),
            entity.LENGTH / 2.0, entity.WIDTH / 2.0, float(entity.speed))


def _swept_gap(a: tuple[float, ...], b: tuple[float, ...], dt: float) -> float:
    """:func:`_swept_gaps` of one pair of :func:`_box` tuples, on floats."""
    ax, ay, ac, as_, al, aw, av = a
    bx, by, bc, bs, bl, bw, bv = b
    rx, ry = (av * ac - bv * bc) * dt, (av * as_ - bv * bs) * dt
    gap = -math.inf
    for ux, uy in ((ac, as_), (-as_, ac), (bc, bs), (-bs, bc)):
        extent_a = al * abs(ux * ac + uy * as_) + aw * abs(ux * -as_ + uy * ac)
        extent_b = bl * abs(ux * bc + uy * bs) + bw * abs(ux * -bs + uy * bc)
        centre_a, centre_b = ux * ax + uy * ay, ux * bx + uy * by
        min_a, max_a = centre_a - extent_a, centre_a + extent_a
        min_b, max_b = centre_b - extent_b, centre_b + extent_b
        sweep = ux * rx + uy * ry
        if sweep < 0:
            min_a += sweep
        else:
            max_a += sweep
        axis_gap = min_b - max_a if min_a < min_b else min_a - max_b
        if axis_gap != axis_gap:
            return math.nan  # as numpy's max: the pair is kept
        gap = axis_gap if axis_gap > gap else gap
    return gap


def _pairs_in_reach_few(entities: list, n: int, dt: float):
    """The (i, j) pairs of :func:`_step`, on a road of few entities: highway-env's spherical
    pre-check and box test on Python floats, with the slack (numpy's arrays cost more than they
    save here)."""
    xy = [(float(e.position[0]), float(e.position[1])) for e in entities]
    half_diagonal = [e.diagonal / 2.0 for e in entities]
    boxes: dict[int, tuple[float, ...]] = {}
    for i in range(n):
        xi, yi = xy[i]
        reach = half_diagonal[i] + entities[i].speed * dt + PREFILTER_SLACK_M
        for j in range(i + 1, len(entities)):
            dx, dy = xy[j][0] - xi, xy[j][1] - yi
            if math.sqrt(dx * dx + dy * dy) > reach + half_diagonal[j]:  # "not >" keeps NaN
                continue
            box_i = boxes[i] if i in boxes else boxes.setdefault(i, _box(entities[i]))
            box_j = boxes[j] if j in boxes else boxes.setdefault(j, _box(entities[j]))
            if not _swept_gap(box_i, box_j, dt) > PREFILTER_SLACK_M:  # NaN is kept
                yield i, j


def _pairs_in_reach_many(entities: list, n: int, dt: float):
    """The (i, j) pairs of :func:`_step`: highway-env's spherical pre-check over all pairs at once,
    then its box test, each with the slack."""
    xy = np.array([e.position for e in entities], dtype=float)  # (n + m, 2) world, metres
    half_diagonal = np.array([e.diagonal for e in entities], dtype=float) / 2.0
    reach = np.array([v.speed for v in entities[:n]], dtype=float) * dt  # (n,) highway-env's self.speed * dt
    distance = np.sqrt(((xy[:n, None, :] - xy[None, :, :]) ** 2).sum(axis=2))  # (n, n + m)
    threshold = half_diagonal[:n, None] + half_diagonal[None, :] + reach[:, None] + PREFILTER_SLACK_M
    # highway-env's spherical pre-check, and "not >" keeps a NaN distance as it does
    may_touch = np.triu(~(distance > threshold), k=1)
    pairs = np.argwhere(may_touch)  # row-major: highway-env's pair order
    if not len(pairs):
        return pairs
    # its box test, repeated: a pair separated by more than the slack on some axis is left out
    return pairs[~(_swept_gaps(entities, pairs, dt) > PREFILTER_SLACK_M)]


def _step(road: Road, dt: float) -> None:
    """``Road.step``: the same dynamics, then ``handle_collisions`` on the pairs that can touch,
    in highway-env's order (each vehicle with every later vehicle, then with every object)."""
    vehicles = road.vehicles
    for vehicle in vehicles:
        step_one(vehicle, dt)
    n = len(vehicles)
    if n == 0:
        return
    entities = vehicles + road.objects
    in_reach = _pairs_in_reach_few if len(entities) < MIN_ENTITIES else _pairs_in_reach_many
    for i, j in in_reach(entities, n, dt):
        vehicles[i].handle_collisions(entities[j], dt)


def install(road: Road) -> None:
    """Give ``road`` the fast neighbour search and collision check, its lanes the float lane
    coordinates, and, where every lane has them, the network the fast closest-lane search (its
    own instances only)."""
    lanes = [((_from, _to, _id), lane) for _from, to_dict in road.network.graph.items()
             for _to, lanes in to_dict.items() for _id, lane in enumerate(lanes)]
    maths = [(index, lane, lane_math(lane)) for index, lane in lanes]
    for _, lane, math_ in maths:
        if math_ is not None:
            lane.local_coordinates = math_.local_coordinates
            lane._comdrive_math = math_
    if all(math_ is not None for _, _, math_ in maths):
        road.network.get_closest_lane_index = ClosestLane(road.network, [(i, m) for i, _, m in maths]).closest
    road.act = types.MethodType(_act, road)
    road.step = types.MethodType(_step, road)
    road.neighbour_vehicles = types.MethodType(_neighbour_vehicles, road)
    road._comdrive_phase = road._comdrive_scan = None
