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
- **Lanes.** After each move every vehicle asks the network for its closest lane
  (``RoadNetwork.get_closest_lane_index``, every lane's ``distance_with_heading``), and its
  controllers ask lanes for its coordinates (``local_coordinates``). On straight, sine and circular
  lanes both run highway-env's arithmetic on Python floats kept per lane, in the same order, and
  the closest lane is the one ``np.argmin`` picks of the same distances.
- **IDM cars.** Each ``IDMVehicle`` (that class exactly) acts and moves as highway-env's code
  says, in its order, with its own road following and MOBIL decisions; the lane-keeping steering,
  the IDM acceleration (MOBIL's too) and the bicycle step do their ``np.clip``, ``np.arcsin``,
  ``np.power`` ... on Python floats, as highway-env's scalar calls compute them.
- **Few entities** (under ``MIN_ENTITIES``: merge, the roundabout): neighbours are highway-env's
  scan on the float coordinates, collisions its spherical pre-check on floats (with the slack).

Every shortcut is checked at import against numpy on this machine (``_VECTOR_PROJECTION``,
``_SCALAR_MATH``: the C library's functions, no fused multiply-add); where a check fails, that
part runs highway-env's code.

:func:`install` puts all of it on one road (each reset builds a new road, so the sim installs it
after every reset): methods on that road, its network, its lanes and its IDM cars, never on
highway-env's classes, which are neither forked nor changed. Anything this module does not cover
(connected-lane search, other vehicle classes, queries outside ``act``) runs highway-env's own code. ``COMDRIVE_REFERENCE_SIM=1`` (or ``--reference-sim``)
keeps highway-env's code throughout, for comparison.
"""

from __future__ import annotations

import bisect
import math
import os
import types

import numpy as np
from highway_env.road.lane import CircularLane, SineLane, StraightLane
from highway_env.road.road import Road
from highway_env.utils import not_zero
from highway_env.vehicle.behavior import IDMVehicle
from highway_env.vehicle.kinematics import Vehicle
from highway_env.vehicle.objects import Landmark, RoadObject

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
    """``Road.act``: every vehicle acts (:func:`_act_one`), with one :class:`_ActPhase` shared by
    every vehicle's neighbour questions where the road holds enough entities."""
    if len(road.vehicles) + len(road.objects) >= MIN_ENTITIES:
        road._comdrive_phase = _ActPhase(road)
    try:
        for vehicle in road.vehicles:
            _act_one(vehicle)
    finally:
        road._comdrive_phase = None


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
    lane's float coordinates (:class:`_LaneMath`; highway-env's code where it has none)."""
    lane_math_ = getattr(lane, "_comdrive_math", None)
    if lane_math_ is None:
        return Road.neighbour_vehicles(road, vehicle, lane_index)
    local, length, vehicle_length = lane_math_.local, lane_math_.length, lane.VEHICLE_LENGTH
    half_width = lane_math_.width / 2 + 1  # on_lane's width_at(s) / 2 + margin, margin 1 m
    s = lane.local_coordinates(vehicle.position)[0]
    s_front = s_rear = None
    v_front = v_rear = None
    for v in road.vehicles + road.objects:
        if v is vehicle or isinstance(v, Landmark):
            continue
        s_v, lat_v = local(float(v.position[0]), float(v.position[1]))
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


def _pairs_in_reach_few(entities: list, n: int, dt: float):
    """The (i, j) pairs of :func:`_step`, on a road of few entities: highway-env's spherical
    pre-check on Python floats, with the slack (numpy's arrays cost more than they save here)."""
    xy = [(float(e.position[0]), float(e.position[1])) for e in entities]
    half_diagonal = [e.diagonal / 2.0 for e in entities]
    for i in range(n):
        xi, yi = xy[i]
        reach = half_diagonal[i] + entities[i].speed * dt + PREFILTER_SLACK_M
        for j in range(i + 1, len(entities)):
            dx, dy = xy[j][0] - xi, xy[j][1] - yi
            if not math.sqrt(dx * dx + dy * dy) > reach + half_diagonal[j]:  # "not >": NaN is kept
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
        _step_one(vehicle, dt)
    n = len(vehicles)
    if n == 0:
        return
    entities = vehicles + road.objects
    in_reach = _pairs_in_reach_few if len(entities) < MIN_ENTITIES else _pairs_in_reach_many
    for i, j in in_reach(entities, n, dt):
        vehicles[i].handle_collisions(entities[j], dt)


def _scalar_math_is_numpys() -> bool:
    """Whether Python's ``math`` gives numpy's scalar values bit for bit, on this machine, for
    what highway-env's curved lanes and IDM cars compute (``np.sin``, ``np.cos``, ``np.tan``,
    ``np.arctan``, ``np.arcsin``, ``np.arctan2``, ``np.power``, ``np.linalg.norm`` of a 2-vector,
    and ``wrap_to_pi``'s float remainder); both normally call the C library. If not, curved lanes
    and IDM cars keep highway-env's own code."""
    rng = np.random.default_rng(1)
    angles = rng.uniform(-60.0, 60.0, 2048).tolist()
    points = (rng.uniform(-300.0, 300.0, (2048, 2))).tolist()
    two_pi = 2 * np.pi
    ratios = rng.uniform(-1.0, 1.0, 2048).tolist()
    bases = rng.uniform(0.0, 2.0, 2048).tolist()
    exponents = rng.uniform(3.0, 5.0, 2048).tolist()
    return (all(np.sin(a) == math.sin(a) and np.cos(a) == math.cos(a) and np.arctan(a / 20) == math.atan(a / 20)
                and np.tan(a / 80) == math.tan(a / 80) for a in angles)
            and all(np.arcsin(x) == math.asin(x) for x in ratios)
            and all(np.power(b, e) == b ** e and np.power(b * 9 - 9, 2) == (b * 9 - 9) * (b * 9 - 9)
                    for b, e in zip(bases, exponents))
            and all(np.arctan2(np.float64(y), np.float64(x)) == math.atan2(y, x)
                    and np.linalg.norm(np.array([x, y])) == math.sqrt(x * x + y * y)
                    and (np.float64(x) + np.pi) % two_pi == (x + math.pi) % two_pi for x, y in points))


_SCALAR_MATH = _VECTOR_PROJECTION and _scalar_math_is_numpys()
_PI, _TWO_PI = math.pi, 2 * math.pi  # np.pi and 2 * np.pi, the same floats


def _wrap_to_pi(x: float) -> float:
    """highway-env's ``utils.wrap_to_pi`` on a Python float."""
    return ((x + _PI) % _TWO_PI) - _PI


class _LaneMath:
    """One lane's ``local_coordinates`` and ``heading_at`` on Python floats: highway-env's
    operations on the same values in the same order (``StraightLane``, ``SineLane``,
    ``CircularLane``; :func:`lane_math` says which lanes it covers)."""

    def __init__(self, lane) -> None:
        self.kind = type(lane)
        self.length, self.width = float(lane.length), float(lane.width)
        if self.kind is CircularLane:
            self.cx, self.cy = float(lane.center[0]), float(lane.center[1])
            self.radius, self.start_phase, self.direction = float(lane.radius), float(lane.start_phase), lane.direction
            self.local, self.heading_at = self._circular_local, self._circular_heading
            return
        self.sx, self.sy = float(lane.start[0]), float(lane.start[1])
        self.ux, self.uy = float(lane.direction[0]), float(lane.direction[1])
        self.lx, self.ly = float(lane.direction_lateral[0]), float(lane.direction_lateral[1])
        self.heading = float(lane.heading)
        if self.kind is SineLane:
            self.amplitude, self.pulsation, self.phase = float(lane.amplitude), float(lane.pulsation), float(lane.phase)
            self.local, self.heading_at = self._sine_local, self._sine_heading
        else:
            self.local, self.heading_at = self._straight_local, self._straight_heading

    def _straight_local(self, px: float, py: float) -> tuple[float, float]:
        dx, dy = px - self.sx, py - self.sy
        return dx * self.ux + dy * self.uy, dx * self.lx + dy * self.ly

    def _straight_heading(self, s: float) -> float:
        return self.heading

    def _sine_local(self, px: float, py: float) -> tuple[float, float]:
        s, r = self._straight_local(px, py)
        return s, r - self.amplitude * math.sin(self.pulsation * s + self.phase)

    def _sine_heading(self, s: float) -> float:
        return self.heading + math.atan(self.amplitude * self.pulsation * math.cos(self.pulsation * s + self.phase))

    def _circular_local(self, px: float, py: float) -> tuple[float, float]:
        dx, dy = px - self.cx, py - self.cy
        phi = self.start_phase + _wrap_to_pi(math.atan2(dy, dx) - self.start_phase)
        r = math.sqrt(dx * dx + dy * dy)
        return self.direction * (phi - self.start_phase) * self.radius, self.direction * (self.radius - r)

    def _circular_heading(self, s: float) -> float:
        phi = self.direction * s / self.radius + self.start_phase
        return phi + _PI / 2 * self.direction

    def local_coordinates(self, position) -> tuple:
        """``lane.local_coordinates``, with highway-env's return types (floats for a straight
        lane, numpy floats where its curved lanes return them)."""
        s, r = self.local(float(position[0]), float(position[1]))
        if self.kind is StraightLane:
            return s, r
        if self.kind is SineLane:
            return s, np.float64(r)
        return np.float64(s), np.float64(r)

    def distance_with_heading(self, px: float, py: float, heading: float) -> float:
        """``lane.distance_with_heading(position, heading)`` (heading weight 1)."""
        s, r = self.local(px, py)
        angle = abs(_wrap_to_pi(heading - self.heading_at(s)))
        return abs(r) + max(s - self.length, 0) + max(0 - s, 0) + 1.0 * angle


def lane_math(lane) -> _LaneMath | None:
    """The float arithmetic of ``lane``, or None where highway-env's own code must run (another
    lane type, or this machine's math differing from numpy's)."""
    kind = type(lane)
    if not _VECTOR_PROJECTION or kind not in (StraightLane, SineLane, CircularLane):
        return None
    if kind is not StraightLane and not _SCALAR_MATH:
        return None
    return _LaneMath(lane)


class _ClosestLane:
    """``RoadNetwork.get_closest_lane_index`` on a network whose every lane has a :class:`_LaneMath`:
    each lane's ``distance_with_heading`` on Python floats (a straight lane's written out here),
    in the network's order; ties and NaN go as ``np.argmin`` sends them in highway-env (the first
    minimum, or the first NaN)."""

    def __init__(self, network, lanes: list[tuple[tuple, _LaneMath]]) -> None:
        self.network = network
        self.indexes = [index for index, _ in lanes]
        self.lanes = [(m.sx, m.sy, m.ux, m.uy, m.lx, m.ly, m.length, m.heading) if m.kind is StraightLane
                      else m.distance_with_heading for _, m in lanes]

    def closest(self, position, heading=None):
        if heading is None:
            return type(self.network).get_closest_lane_index(self.network, position, heading)
        px, py, heading = float(position[0]), float(position[1]), float(heading)
        best, best_distance = 0, math.inf
        for k, lane in enumerate(self.lanes):
            if type(lane) is tuple:
                sx, sy, ux, uy, lx, ly, length, lane_heading = lane
                dx, dy = px - sx, py - sy
                s, r = dx * ux + dy * uy, dx * lx + dy * ly
                angle = abs(((heading - lane_heading + _PI) % _TWO_PI) - _PI)
                distance = abs(r) + max(s - length, 0) + max(0 - s, 0) + 1.0 * angle
            else:
                distance = lane(px, py, heading)
            if distance != distance:  # np.argmin: the first NaN
                return self.indexes[k]
            if distance < best_distance or k == 0:  # np.argmin: the first of equal minima
                best, best_distance = k, distance
        return self.indexes[best]


def _clip(x, low, high) -> np.float64:
    """``np.clip`` of one number, as a numpy float: a bound only where ``x`` is strictly beyond it
    (so NaN, and a zero's sign at an equal bound, are kept); numpy's own for an integer ``x``."""
    if isinstance(x, (int, np.integer)):
        return np.clip(x, low, high)
    x = low if x < low else x
    return np.float64(high if x > high else x)


def _power(base: float, exponent: float) -> float:
    """``np.power`` of two numbers: the C library's ``pow``, as Python's ``**``, but for numpy's
    square (``x * x``)."""
    return base * base if exponent == 2 else base ** exponent


def _plain_motion(entity) -> bool:
    """Whether ``entity``'s direction and velocity are highway-env's ``RoadObject`` ones
    (``[cos, sin]`` of its heading, times its speed)."""
    kind = type(entity)
    return kind.direction is RoadObject.direction and kind.velocity in (RoadObject.velocity, Vehicle.velocity)


def _steering_control(vehicle: IDMVehicle, target_lane_index) -> float:
    """``ControlledVehicle.steering_control`` on Python floats."""
    target_lane = vehicle.road.network.get_lane(target_lane_index)
    lane_coords = target_lane.local_coordinates(vehicle.position)
    lane_next_coords = lane_coords[0] + vehicle.speed * vehicle.TAU_PURSUIT
    lane_future_heading = target_lane.heading_at(lane_next_coords)
    lateral_speed_command = -vehicle.KP_LATERAL * lane_coords[1]
    heading_command = math.asin(_clip(lateral_speed_command / not_zero(vehicle.speed), -1, 1))
    heading_ref = lane_future_heading + _clip(heading_command, -_PI / 4, _PI / 4)
    heading_rate_command = vehicle.KP_HEADING * _wrap_to_pi(float(heading_ref - vehicle.heading))
    slip_angle = math.asin(_clip(vehicle.LENGTH / 2 / not_zero(vehicle.speed) * heading_rate_command, -1, 1))
    steering_angle = math.atan(2 * math.tan(slip_angle))
    return float(_clip(steering_angle, -vehicle.MAX_STEERING_ANGLE, vehicle.MAX_STEERING_ANGLE))


def _desired_gap(vehicle: IDMVehicle, ego, front) -> float:
    """``IDMVehicle.desired_gap(ego, front)`` (projected) on Python floats."""
    if not (_plain_motion(ego) and _plain_motion(front)):
        return vehicle.desired_gap(ego, front)
    ab = -vehicle.COMFORT_ACC_MAX * vehicle.COMFORT_ACC_MIN
    ego_cos, ego_sin = math.cos(ego.heading), math.sin(ego.heading)
    front_speed = front.speed
    dvx = ego.speed * ego_cos - front_speed * math.cos(front.heading)
    dvy = ego.speed * ego_sin - front_speed * math.sin(front.heading)
    dv = dvx * ego_cos + dvy * ego_sin  # np.dot of 2-vectors, the elementwise sum here (_VECTOR_PROJECTION)
    return vehicle.DISTANCE_WANTED + ego.speed * vehicle.TIME_WANTED + ego.speed * dv / (2 * math.sqrt(ab))


def _acceleration(vehicle: IDMVehicle, ego, front) -> float:
    """``IDMVehicle.acceleration(ego_vehicle=ego, front_vehicle=front)`` on Python floats."""
    if not ego or not isinstance(ego, Vehicle):
        return 0
    ego_target_speed = getattr(ego, "target_speed", 0)
    if ego.lane and ego.lane.speed_limit is not None:
        ego_target_speed = _clip(ego_target_speed, 0, ego.lane.speed_limit)
    acceleration = vehicle.COMFORT_ACC_MAX * (
        1 - _power(max(ego.speed, 0) / abs(not_zero(ego_target_speed)), vehicle.DELTA))
    if front:
        d = ego.lane_distance_to(front)
        gap_ratio = _desired_gap(vehicle, ego, front) / not_zero(d)
        acceleration -= vehicle.COMFORT_ACC_MAX * (gap_ratio * gap_ratio)  # np.power(x, 2) is x * x
    return acceleration


def _acceleration_method(self: IDMVehicle, ego_vehicle=None, front_vehicle=None, rear_vehicle=None) -> float:
    """``IDMVehicle.acceleration`` as an IDM car's own method (MOBIL asks it): :func:`_acceleration`."""
    return _acceleration(self, ego_vehicle, front_vehicle)


def _idm_act(vehicle: IDMVehicle) -> None:
    """``IDMVehicle.act``: highway-env's steps in its order (its own road following and MOBIL
    lane-change policy), the steering and the IDM acceleration on Python floats."""
    if vehicle.crashed:
        return
    vehicle.follow_road()
    if vehicle.enable_lane_change:
        vehicle.change_lane_policy()
    steering = _clip(_steering_control(vehicle, vehicle.target_lane_index),
                     -vehicle.MAX_STEERING_ANGLE, vehicle.MAX_STEERING_ANGLE)
    front, _rear = vehicle.road.neighbour_vehicles(vehicle, vehicle.lane_index)
    acceleration = _acceleration(vehicle, vehicle, front)
    if vehicle.lane_index != vehicle.target_lane_index:
        front, _rear = vehicle.road.neighbour_vehicles(vehicle, vehicle.target_lane_index)
        acceleration = min(acceleration, _acceleration(vehicle, vehicle, front))
    Vehicle.act(vehicle, {"steering": steering,
                          "acceleration": _clip(acceleration, -vehicle.ACC_MAX, vehicle.ACC_MAX)})


def _act_one(vehicle) -> None:
    """One vehicle's ``act``: highway-env's IDM car (exactly that class) through :func:`_idm_act`
    where this machine's math is numpy's, every other kind its own."""
    if _SCALAR_MATH and type(vehicle) is IDMVehicle:
        if "acceleration" not in vars(vehicle):  # for MOBIL (a car placed after install too)
            vehicle.acceleration = types.MethodType(_acceleration_method, vehicle)
        _idm_act(vehicle)
    else:
        vehicle.act()


def _vehicle_step(vehicle: Vehicle, dt: float) -> None:
    """``Vehicle.step`` (and ``IDMVehicle.step``'s timer first): highway-env's bicycle model in its
    order, the angles on Python floats, the position moved in place."""
    if type(vehicle) is IDMVehicle:
        vehicle.timer += dt
    vehicle.clip_actions()
    beta = math.atan(1 / 2 * math.tan(vehicle.action["steering"]))
    angle = vehicle.heading + beta
    position = vehicle.position
    position[0] += vehicle.speed * math.cos(angle) * dt
    position[1] += vehicle.speed * math.sin(angle) * dt
    if vehicle.impact is not None:
        vehicle.position += vehicle.impact
        vehicle.crashed = True
        vehicle.impact = None
    vehicle.heading += vehicle.speed * math.sin(beta) / (vehicle.LENGTH / 2) * dt
    vehicle.speed += vehicle.action["acceleration"] * dt
    vehicle.on_state_update()


def _step_one(vehicle, dt: float) -> None:
    """One vehicle's ``step``: highway-env's plain and IDM vehicles (exactly those classes) through
    :func:`_vehicle_step` where this machine's math is numpy's, every other kind its own."""
    if _SCALAR_MATH and type(vehicle) in (IDMVehicle, Vehicle):
        _vehicle_step(vehicle, dt)
    else:
        vehicle.step(dt)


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
        road.network.get_closest_lane_index = _ClosestLane(road.network, [(i, m) for i, _, m in maths]).closest
    road.act = types.MethodType(_act, road)
    road.step = types.MethodType(_step, road)
    road.neighbour_vehicles = types.MethodType(_neighbour_vehicles, road)
    road._comdrive_phase = None
