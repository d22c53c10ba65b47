"""Lane coordinates and the closest-lane search of highway-env's lanes on Python floats.

After each move every vehicle asks the network for its closest lane
(``RoadNetwork.get_closest_lane_index``: every lane's ``distance_with_heading``), and its
controllers ask lanes for its coordinates (``local_coordinates``). For straight, sine and
circular lanes, :class:`LaneMath` does highway-env's arithmetic on floats kept per lane, the
same operations in the same order (:mod:`services.sim.floats`), and :class:`ClosestLane` picks
the lane ``np.argmin`` would of the same distances (the first minimum, or the first NaN),
skipping a straight lane whose lateral offset alone reaches the best distance so far.
"""

from __future__ import annotations

import math

import numpy as np
from highway_env.road.lane import CircularLane, SineLane, StraightLane

from services.sim.floats import PI, SCALAR_MATH, TWO_PI, VECTOR_PROJECTION, wrap_to_pi


class LaneMath:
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
        phi = self.start_phase + wrap_to_pi(math.atan2(dy, dx) - self.start_phase)
        r = math.sqrt(dx * dx + dy * dy)
        return self.direction * (phi - self.start_phase) * self.radius, self.direction * (self.radius - r)

    def _circular_heading(self, s: float) -> float:
        phi = self.direction * s / self.radius + self.start_phase
        return phi + PI / 2 * self.direction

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
        angle = abs(wrap_to_pi(heading - self.heading_at(s)))
        return abs(r) + max(s - self.length, 0) + max(0 - s, 0) + 1.0 * angle


def lane_math(lane) -> LaneMath | None:
    """The float arithmetic of ``lane``, or None where highway-env's own code must run (another
    lane type, or this machine's math differing from numpy's)."""
    kind = type(lane)
    if not VECTOR_PROJECTION or kind not in (StraightLane, SineLane, CircularLane):
        return None
    if kind is not StraightLane and not SCALAR_MATH:
        return None
    return LaneMath(lane)


class ClosestLane:
    """``RoadNetwork.get_closest_lane_index`` on a network whose every lane has a :class:`LaneMath`:
    each lane's ``distance_with_heading`` on Python floats (a straight lane's written out here),
    in the network's order; ties and NaN go as ``np.argmin`` sends them in highway-env (the first
    minimum, or the first NaN)."""

    def __init__(self, network, lanes: list[tuple[tuple, LaneMath]]) -> None:
        self.network = network
        self.indexes = [index for index, _ in lanes]
        self.lanes = [(m.sx, m.sy, m.ux, m.uy, m.lx, m.ly, m.length, m.heading) if m.kind is StraightLane
                      else m.distance_with_heading for _, m in lanes]

    def closest(self, position, heading=None):
        if heading is None:
            return type(self.network).get_closest_lane_index(self.network, position, heading)
        px, py, heading = float(position[0]), float(position[1]), float(heading)
        if not (math.isfinite(px) and math.isfinite(py) and math.isfinite(heading)):  # NaN's order: highway-env's
            return type(self.network).get_closest_lane_index(self.network, position, heading)
        best, best_distance = 0, math.inf
        for k, lane in enumerate(self.lanes):
            if type(lane) is tuple:
                sx, sy, ux, uy, lx, ly, length, lane_heading = lane
                dx, dy = px - sx, py - sy
                r = dx * lx + dy * ly
                if abs(r) >= best_distance:  # the distance is at least |r|: this lane cannot be the first minimum
                    continue
                s = dx * ux + dy * uy
                angle = abs(((heading - lane_heading + PI) % TWO_PI) - PI)
                past, before = s - length, 0 - s
                # max(x, 0) written out as Python's max decides it: 0 only where 0 > x (NaN, -0.0 kept)
                distance = abs(r) + (0 if 0 > past else past) + (0 if 0 > before else before) + 1.0 * angle
            else:
                distance = lane(px, py, heading)
            if distance != distance:  # np.argmin: the first NaN
                return self.indexes[k]
            if distance < best_distance or k == 0:  # np.argmin: the first of equal minima
                best, best_distance = k, distance
        return self.indexes[best]
