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
- **Straight lanes.** After each move every vehicle asks the network for its closest lane
  (``RoadNetwork.get_closest_lane_index``, every lane's ``distance_with_heading``), and its
  controllers ask lanes for its coordinates (``StraightLane.local_coordinates``). On a network of
  straight lanes both run the same products and sums on floats kept per lane, in the same order,
  and the closest lane is the one ``np.argmin`` picks of the same distances.

:func:`install` puts both on one road (each reset builds a new road, so the sim installs it after
every reset). Anything this module does not cover (connected-lane search, queries outside
``act``) runs highway-env's own code. ``COMDRIVE_REFERENCE_SIM=1`` (or ``--reference-sim``)
keeps highway-env's code throughout, for comparison.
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

#: Set to "1" to run highway-env's own traffic step (``--reference-sim``).
REFERENCE_ENV = "COMDRIVE_REFERENCE_SIM"
#: Slack of the collision pre-filter (m): far above float rounding, far below any vehicle size.
PREFILTER_SLACK_M = 1e-6
#: On a road with fewer entities (vehicles and objects) highway-env's own scans cost less than
#: sharing them does, and run as they are.
MIN_ENTITIES = 12


def reference_requested() -> bool:
    """Whether the environment asks for highway-env's own traffic step."""
    return os.environ.get(REFERENCE_ENV, "") not in ("", "0")


def _elementwise_dot_is_numpy_dot() -> bool:
    """Whether ``x0*y0 + x1*y1`` in numpy arrays gives ``np.dot``'s value for 2-vectors, bit for bit,
    on this machine (its BLAS could fuse the multiply and add; then straight lanes are projected
    one entity at a time, as highway-env does)."""
    rng = np.random.default_rng(0)
    x, y = rng.normal(size=(2, 4096, 2)) * 300.0
    return bool(np.array_equal(x[:, 0] * y[:, 0] + x[:, 1] * y[:, 1], [np.dot(u, v) for u, v in zip(x, y)]))


_VECTOR_PROJECTION = _elementwise_dot_is_numpy_dot()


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
        if _VECTOR_PROJECTION and type(lane) is StraightLane:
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
    """``Road.act`` with one :class:`_ActPhase` shared by every vehicle's questions."""
    if len(road.vehicles) + len(road.objects) < MIN_ENTITIES:
        return Road.act(road)
    road._comdrive_phase = _ActPhase(road)
    try:
        for vehicle in road.vehicles:
            vehicle.act()
    finally:
        road._comdrive_phase = None


def _neighbour_vehicles(road: Road, vehicle, lane_index=None):
    """``Road.neighbour_vehicles`` from the act phase's sorted coordinates (highway-env's code where
    they do not apply): the nearest entity at or ahead (the last in road order on a tie), the
    nearest strictly behind (the first on a tie)."""
    phase = getattr(road, "_comdrive_phase", None)
    if phase is None or road.neighbour_vehicles_connected_lanes:
        return Road.neighbour_vehicles(road, vehicle, lane_index)
    lane_index = lane_index or vehicle.lane_index
    if not lane_index:
        return None, None
    lane = road.network.get_lane(lane_index)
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


def _step(road: Road, dt: float) -> None:
    """``Road.step``: the same dynamics, then ``handle_collisions`` on the pairs that can touch,
    in highway-env's order (each vehicle with every later vehicle, then with every object)."""
    vehicles, objects = road.vehicles, road.objects
    if len(vehicles) + len(objects) < MIN_ENTITIES:
        return Road.step(road, dt)
    for vehicle in vehicles:
        vehicle.step(dt)
    n = len(vehicles)
    if n == 0:
        return
    entities = vehicles + objects
    xy = np.array([e.position for e in entities], dtype=float)  # (n + m, 2) world, metres
    half_diagonal = np.array([e.diagonal for e in entities], dtype=float) / 2.0
    reach = np.array([v.speed for v in vehicles], dtype=float) * dt  # (n,) highway-env's self.speed * dt
    distance = np.sqrt(((xy[:n, None, :] - xy[None, :, :]) ** 2).sum(axis=2))  # (n, n + m)
    threshold = half_diagonal[:n, None] + half_diagonal[None, :] + reach[:, None] + PREFILTER_SLACK_M
    # highway-env's spherical pre-check, and "not >" keeps a NaN distance as it does
    may_touch = np.triu(~(distance > threshold), k=1)
    pairs = np.argwhere(may_touch)  # row-major: highway-env's pair order
    if not len(pairs):
        return
    # its box test, repeated: a pair separated by more than the slack on some axis is left out
    keep = ~(_swept_gaps(entities, pairs, dt) > PREFILTER_SLACK_M)
    for i, j in pairs[keep]:
        vehicles[i].handle_collisions(entities[j], dt)


class _StraightLanes:
    """``RoadNetwork.get_closest_lane_index`` for a network whose lanes are all straight: each
    lane's ``distance_with_heading`` (``StraightLane.local_coordinates``, ``local_angle`` and
    ``wrap_to_pi``) written out on Python floats, the same operations in the same order; ties and
    NaN go as ``np.argmin`` sends them in highway-env (the first minimum, or the first NaN)."""

    def __init__(self, network) -> None:
        self.network = network
        self.indexes, self.lanes = [], []
        for _from, to_dict in network.graph.items():
            for _to, lanes in to_dict.items():
                for _id, lane in enumerate(lanes):
                    self.indexes.append((_from, _to, _id))
                    self.lanes.append((float(lane.start[0]), float(lane.start[1]), float(lane.direction[0]),
                                       float(lane.direction[1]), float(lane.direction_lateral[0]),
                                       float(lane.direction_lateral[1]), float(lane.length), float(lane.heading)))

    @staticmethod
    def applies(network) -> bool:
        return _VECTOR_PROJECTION and all(
            type(lane) is StraightLane for to_dict in network.graph.values() for lanes in to_dict.values()
            for lane in lanes)

    def closest(self, position, heading=None):
        if heading is None:
            return type(self.network).get_closest_lane_index(self.network, position, heading)
        px, py, heading = float(position[0]), float(position[1]), float(heading)
        pi, two_pi = math.pi, 2 * math.pi  # np.pi and 2 * np.pi, the same floats
        best, best_distance = 0, math.inf
        for k, (sx, sy, ux, uy, lx, ly, length, lane_heading) in enumerate(self.lanes):
            dx, dy = px - sx, py - sy
            s, r = dx * ux + dy * uy, dx * lx + dy * ly
            angle = abs(((heading - lane_heading + pi) % two_pi) - pi)
            distance = abs(r) + max(s - length, 0) + max(0 - s, 0) + 1.0 * angle
            if distance != distance:  # np.argmin: the first NaN
                return self.indexes[k]
            if distance < best_distance or k == 0:  # np.argmin: the first of equal minima
                best, best_distance = k, distance
        return self.indexes[best]


def _local_coordinates(lane: StraightLane):
    """``lane.local_coordinates`` of one position on Python floats: ``np.dot`` of the offset with
    the lane's direction is the elementwise sum on this machine (``_VECTOR_PROJECTION``)."""
    sx, sy = float(lane.start[0]), float(lane.start[1])
    ux, uy = float(lane.direction[0]), float(lane.direction[1])
    lx, ly = float(lane.direction_lateral[0]), float(lane.direction_lateral[1])

    def local_coordinates(position) -> tuple[float, float]:
        dx, dy = float(position[0]) - sx, float(position[1]) - sy
        return dx * ux + dy * uy, dx * lx + dy * ly

    return local_coordinates


def install(road: Road) -> None:
    """Give ``road`` the fast neighbour search and collision check, and a network of straight
    lanes the fast closest-lane search and lane coordinates (its own instances only)."""
    if _StraightLanes.applies(road.network):
        road.network.get_closest_lane_index = _StraightLanes(road.network).closest
        for to_dict in road.network.graph.values():
            for lanes in to_dict.values():
                for lane in lanes:
                    lane.local_coordinates = _local_coordinates(lane)
    road.act = types.MethodType(_act, road)
    road.step = types.MethodType(_step, road)
    road.neighbour_vehicles = types.MethodType(_neighbour_vehicles, road)
    road._comdrive_phase = None
