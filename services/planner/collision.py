"""The hard rule of the scorer: C_coll ∈ {0, 1} and the facts behind it (paper §III-C, docs/design/scorer.md).

Collision (C_coll ∈ {0, 1}): oriented-box overlap of the ego at each waypoint with every
agent predicted at constant velocity in its lane (:func:`predict_agents`: a lane change ends in the
next lane), a plan that reverses (:func:`reversing`) or leaves the car's reach (inside its turning
circle, :func:`inside_turning_circle`; counted like a contact when every candidate collides), or a waypoint
off the drivable road or within ``EDGE_MARGIN_M`` of its outer edge (the sim counts the ego
off-road once its centre leaves every lane; without the margin, tracking error takes a plan that
grazes the edge off). The ego box is
inflated forward by a speed-dependent margin ``d0 + τ·v`` (a time gap to the vehicle ahead):
bare overlap inside a 3 s constant-velocity horizon flags a closing leader only when it is
already too late to brake comfortably. The gap is kept along the lane, not along the plan: the
inflated box is the bare box's bounding box in the direction of the ego's lane at the waypoint,
extended forward in that direction (:func:`_margin_boxes`). Along the plan's heading, the 17 m
gap of a lane change at 15 m/s pointed diagonally across the next lane into the one beyond.
"""

from __future__ import annotations

import dataclasses
from typing import NamedTuple

import numpy as np

from services.common import geometry as geo
from services.planner.context import DT_S, ScoringContext

#: Collision margin: forward inflation d0 + τ·v of the ego box, lateral inflation each side.
MARGIN_D0_M = 2.0
MARGIN_TIME_GAP_S = 1.0
MARGIN_LATERAL_M = 0.2


class Margin(NamedTuple):
    """The collision margin ahead of the ego box: ``d0_m + time_gap_s · v`` (v: the ego's speed at
    the waypoint). ``opening``: without the time gap towards an agent pulling away, i.e. faster
    along the ego's heading than the ego by more than ``OPENING_MPS``. ``leaving``: without the time
    gap towards the agents now in the ego's lane (an escape's margin: it leaves that lane)."""

    d0_m: float
    time_gap_s: float
    opening: bool = False
    leaving: bool = False


OPENING_MPS = 0.5
#: Margin tiers, widest first. When no own candidate keeps the full margin, the cheapest own one
#: that keeps the next one is taken before any braking fallback (``score``). The time gap is there
#: to leave room to brake; towards a car pulling away from the ego it is not needed, and
#: highway-env spawns cars 10 to 15 m apart with the one ahead often faster: there no learned
#: candidate kept the full margin, and the ego took the hardest braking member where the expert
#: eases off (docs/design/scorer.md, "Margin tiers").
MARGIN_TIERS: tuple[Margin, ...] = (Margin(MARGIN_D0_M, MARGIN_TIME_GAP_S),
                                    Margin(MARGIN_D0_M, MARGIN_TIME_GAP_S, opening=True))
#: An escape's margin: no time gap towards the cars of the lane it leaves (the bare contact and
#: the 2 m gap stand; the full margin towards every other car). The time gap leaves room to brake
#: behind a car the ego goes on following; an escape leaves that car's lane (docs/design/scorer.md,
#: "Escapes").
LEAVING_MARGIN = Margin(MARGIN_D0_M, MARGIN_TIME_GAP_S, leaving=True)
#: Off-road, as the sim counts it: the ego centre further than half a lane width from every lane
#: centreline (highway-env's ``on_road``). Edge margin: a waypoint whose centre lies within this of
#: the road's OUTER edge violates the margin (C_coll = 1), as the inflated box does for agents. An
#: edge shared by two lanes is not an outer edge: a point there is within half a width + this of both.
EDGE_MARGIN_M = 0.3
#: The margin box follows the lane's direction unless the plan turns further from it than this
#: (then the plan's own heading, as at a junction).
MARGIN_ALIGN_MAX_RAD = np.pi / 4
#: A plan segment at least this long (0.5 m/s over 0.5 s) that points backwards is a reversal.
REVERSE_MIN_STEP_M = 0.25
#: Turning circle: a car starting from the ego pose (no reversing) cannot reach a point inside
#: either circle of this radius tangent to its heading (a mid-size car turns on ~5 m).
MIN_TURN_RADIUS_M = 5.0
#: Points within this of the reachable set count as reachable (a learned plan's scatter at
#: standstill, which the tracker absorbs).
TURN_TOLERANCE_M = 0.25

def _segments(points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The plan's segments from the ego (origin) on, (N, T, 2), and their lengths (N, T)."""
    seg = np.diff(geo.with_origin(points), axis=-2)
    return seg, np.linalg.norm(seg, axis=-1)


def _ego_poses(seg: np.ndarray, seg_len: np.ndarray, dt_s: float
               ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Heading (N, T), unit heading vector (N, T, 2) and speed (N, T) of the ego at each waypoint:
    along the segment that ends there (+x while standing still)."""
    heading = np.where(seg_len < 1e-2, 0.0, np.arctan2(seg[..., 1], seg[..., 0]))
    return heading, np.stack([np.cos(heading), np.sin(heading)], -1), seg_len / dt_s


#: An oriented box: centre (..., 2), heading, length and width (...), as ``geo.box_corners`` takes them.
Box = tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]


def _box_params(points: np.ndarray, poses: tuple[np.ndarray, np.ndarray, np.ndarray], length_m: float,
                width_m: float, inflate: bool, margin: Margin = MARGIN_TIERS[0]) -> Box:
    heading, unit, speed = poses
    front = margin.d0_m + margin.time_gap_s * speed if inflate else np.zeros_like(speed)  # (N, T)
    # shift the centre forward by half the margin so only the front grows
    center = points + (front / 2)[..., None] * unit
    width = np.full_like(front, width_m + (2 * MARGIN_LATERAL_M if inflate else 0.0))
    return center, heading, length_m + front, width


def _margin_box_params(points: np.ndarray, poses: tuple[np.ndarray, np.ndarray, np.ndarray],
                       length_m: float, width_m: float, lane_heading: np.ndarray | None,
                       margin: Margin = MARGIN_TIERS[0]) -> Box:
    """The inflated ego boxes (each part (N, T)): the bare box's bounding box in the lane's direction at
    each waypoint (``lane_heading`` (N, T); None: the plan's own heading), grown by the lateral
    margin each side and by the gap ``d0 + τ·v`` ahead along that direction. It contains the bare box."""
    if lane_heading is None:
        return _box_params(points, poses, length_m, width_m, True, margin)
    heading, _, speed = poses
    turn = np.abs(geo.wrap_angle(heading - lane_heading))
    aligned = turn < MARGIN_ALIGN_MAX_RAD
    box_heading = np.where(aligned, lane_heading, heading)
    turn = np.where(aligned, turn, 0.0)
    c, s = np.cos(turn), np.sin(turn)
    half_length = 0.5 * (length_m * c + width_m * s)
    half_width = 0.5 * (length_m * s + width_m * c) + MARGIN_LATERAL_M
    front = margin.d0_m + margin.time_gap_s * speed
    unit = np.stack([np.cos(box_heading), np.sin(box_heading)], -1)
    center = points + (front / 2)[..., None] * unit
    return center, box_heading, 2 * half_length + front, 2 * half_width


def _boxes(points: np.ndarray, poses: tuple[np.ndarray, np.ndarray, np.ndarray], length_m: float,
           width_m: float, inflate: bool) -> np.ndarray:
    """Corners (N, T, 4, 2) of :func:`_box_params`."""
    return geo.box_corners(*_box_params(points, poses, length_m, width_m, inflate))


def _margin_boxes(points: np.ndarray, poses: tuple[np.ndarray, np.ndarray, np.ndarray], length_m: float,
                  width_m: float, lane_heading: np.ndarray | None) -> np.ndarray:
    """Corners (N, T, 4, 2) of :func:`_margin_box_params`."""
    return geo.box_corners(*_margin_box_params(points, poses, length_m, width_m, lane_heading))


def lane_headings(points: np.ndarray, reference: np.ndarray, s_m: np.ndarray | None = None) -> np.ndarray:
    """Direction (rad, ego frame) of the ``reference`` lane where each waypoint projects onto it
    (``s_m``: the waypoints' arc lengths on it, when the caller has them)."""
    s = geo.project_to_polyline(points, reference)[0] if s_m is None else s_m
    tangent = geo.polyline_tangent(reference, s)
    return np.arctan2(tangent[..., 1], tangent[..., 0])


def ego_boxes(
    points: np.ndarray, length_m: float, width_m: float, dt_s: float = DT_S, inflate: bool = True
) -> np.ndarray:
    """Ego boxes at every waypoint, inflated by the collision margin unless told not: (N, T, 4, 2)."""
    points = np.asarray(points, dtype=float)
    return _boxes(points, _ego_poses(*_segments(points), dt_s), length_m, width_m, inflate)


@dataclasses.dataclass
class CollisionCheck:
    """Per-waypoint collision facts for N candidates over T waypoints."""

    margin_hit: np.ndarray  # (N, T) inflated ego box overlaps an agent
    contact: np.ndarray  # (N, T) bare ego box overlaps an agent
    offroad: np.ndarray  # (N, T) waypoint centre off the drivable road
    edge_hit: np.ndarray  # (N, T) waypoint centre within EDGE_MARGIN_M of the outer road edge
    reverse: np.ndarray  # (N, T) the plan has turned back on itself by this waypoint (see below)
    tight_turn: np.ndarray  # (N, T) a waypoint inside the turning circle has been reached (see below)
    #: The ego's heading (N, T), unit heading (N, T, 2) and speed (N, T) at each waypoint (:func:`_ego_poses`),
    #: for the scorer's other terms.
    poses: tuple[np.ndarray, np.ndarray, np.ndarray]

    @property
    def violations(self) -> np.ndarray:
        """(N, T): any margin violation (agents or road edge), contact, off-road, reversing or
        unreachable waypoint."""
        return self.margin_hit | self.contact | self.offroad | self.edge_hit | self.reverse | self.tight_turn

    @property
    def c_coll(self) -> np.ndarray:
        """C_coll (N,) ∈ {0, 1}: any waypoint in :attr:`violations`."""
        return self.violations.any(axis=1).astype(float)

    def first_contact_s(self, dt_s: float = DT_S) -> np.ndarray:
        """Time of the first bare contact, off-road or unreachable waypoint (N,), inf when none
        (a plan the car cannot follow is as bad as a contact: it ends wherever the tracker goes)."""
        hard = self.contact | self.offroad | self.tight_turn
        times = dt_s * np.arange(1, hard.shape[1] + 1)
        return np.where(hard.any(axis=1), times[np.argmax(hard, axis=1)], np.inf)

    def clear_waypoints(self) -> np.ndarray:
        """Number of waypoints free of any violation (N,)."""
        return (~self.violations).sum(axis=1)


def reversing(points: np.ndarray, min_step_m: float = REVERSE_MIN_STEP_M) -> np.ndarray:
    """(N, T): True from the first segment that points backwards, i.e. more than 90° away from the
    direction of travel so far (the ego's heading, +x, before it has moved ``min_step_m``).

    The car cannot reverse and the tracker would drive such a plan forwards. A learned planner
    near standstill proposes waypoints that scatter by a few decimetres in every direction; one
    that steps back clears the forward collision margin of a stopped car ahead and, tracked forwards,
    creeps into it. Segments shorter than ``min_step_m`` (standing still) never count.
    """
    return _reversing(*_segments(np.asarray(points, dtype=float)), min_step_m)


def _reversing(seg: np.ndarray, length: np.ndarray, min_step_m: float = REVERSE_MIN_STEP_M) -> np.ndarray:
    moving = length >= min_step_m
    # direction of travel before each segment: the last moving segment, else the heading (+x)
    heading = np.broadcast_to(np.array([1.0, 0.0]), seg.shape).copy()
    for k in range(1, seg.shape[1]):
        heading[:, k] = np.where(moving[:, k - 1, None], seg[:, k - 1], heading[:, k - 1])
    back = moving & (np.einsum("ntk,ntk->nt", seg, heading) < 0)
    return np.logical_or.accumulate(back, axis=1)


def inside_turning_circle(points: np.ndarray, radius_m: float = MIN_TURN_RADIUS_M,
                          tolerance_m: float = TURN_TOLERANCE_M) -> np.ndarray:
    """(N, T): True from the first waypoint the car cannot reach without reversing, i.e. one more
    than ``tolerance_m`` inside either circle of ``radius_m`` tangent to the ego's heading at the
    origin (centres (0, ±radius_m), ego frame).

    Near standstill a lane change that keeps its lateral profile (FTS's 4 s quintic, a learned
    plan's sideways step) asks the car to slide sideways; the tracker steers hard instead and the
    ego creeps forwards into a stopped car close ahead (docs/design/scorer.md, "The hard rule: C_coll").
    """
    p = np.asarray(points, dtype=float)
    gap = np.hypot(p[..., 0], np.abs(p[..., 1]) - radius_m)  # distance to the nearer circle's centre
    return np.logical_or.accumulate(gap < radius_m - tolerance_m, axis=-1)


def margin_hits(points: np.ndarray, ctx: ScoringContext, poses: tuple[np.ndarray, np.ndarray, np.ndarray],
                 lane_heading: np.ndarray | None, margin: Margin, dt_s: float) -> np.ndarray:
    """(N, A, T): the ego box inflated by ``margin`` at each waypoint of ``points`` (N, T, 2) overlaps
    agent a's predicted box (``poses``: :func:`_ego_poses`; ``lane_heading``: :func:`lane_headings`
    or None)."""
    heading, unit, speed = (p[:, None] for p in poses)  # (N, 1, T[, 2])
    if margin.opening:  # no time gap to an agent faster along the ego's heading than the ego
        along = np.einsum("nitk,atk->nat", unit, np.gradient(ctx.agents_future, dt_s, axis=1))
        speed = np.where(along > speed + OPENING_MPS, 0.0, speed)  # (N, A, T)
    if margin.leaving:  # no time gap to an agent now in the ego's lane
        _, lateral = geo.project_to_polyline(ctx.agents_pos, ctx.reference)
        speed = np.where((np.abs(lateral) < 0.5 * ctx.lane_width_m)[None, :, None], 0.0, speed)  # (N, A, T)
    inflated = _margin_box_params(points[:, None], (heading, unit, speed), ctx.ego_length_m, ctx.ego_width_m,
                                  None if lane_heading is None else lane_heading[:, None], margin)
    return geo.oriented_boxes_overlap(*inflated, *_agent_boxes(ctx))


def _agent_boxes(ctx: ScoringContext) -> Box:
    """The agents' predicted boxes, shaped (1, A, T) to broadcast against the ego's (N, 1, T)."""
    return (ctx.agents_future[None], ctx.agents_headings()[None],
            ctx.agents_length[None, :, None], ctx.agents_width[None, :, None])


def collision_check(points: np.ndarray, ctx: ScoringContext, dt_s: float = DT_S,
                    frenet_sl: tuple[np.ndarray, np.ndarray] | None = None) -> CollisionCheck:
    """Box overlap (inflated by the full margin, and bare) against the predicted agents, off-road
    and reversal tests. ``frenet_sl``: :func:`frenet` of the points on ``ctx.reference``, when the
    caller has it."""
    n, t = points.shape[:2]
    segments = _segments(points)  # shared by the ego boxes and the reversal test
    margin_hit = np.zeros((n, t), dtype=bool)
    contact = np.zeros((n, t), dtype=bool)
    offroad = np.zeros((n, t), dtype=bool)
    edge_hit = np.zeros((n, t), dtype=bool)
    poses = _ego_poses(*segments, dt_s)
    if ctx.agents_future.shape[0]:
        lane_heading = None
        if ctx.lanes:
            lane_heading = lane_headings(points, ctx.reference,
                                         None if frenet_sl is None else frenet_sl[0][:, 1:])
        hit = margin_hits(points, ctx, poses, lane_heading, MARGIN_TIERS[0], dt_s)  # (N, A, T)
        touch = np.zeros_like(hit)
        if hit.any():  # the bare box lies inside the inflated one: it counts only where that hit
            bare = _box_params(points, poses, ctx.ego_length_m, ctx.ego_width_m, False)
            touch = hit & geo.oriented_boxes_overlap(*(p[:, None] for p in bare), *_agent_boxes(ctx))
        margin_hit = hit.any(axis=1)  # (N, T)
        contact = touch.any(axis=1)
    if ctx.lanes:
        dist = geo.distance_to_polylines(points, ctx.lanes) - ctx.lane_half_widths[:, None, None]  # (L, N, T)
        offroad = dist.min(axis=0) > 0.0
        deep_inside = (dist <= -EDGE_MARGIN_M).any(axis=0)
        near_shared_edge = (dist <= EDGE_MARGIN_M).sum(axis=0) >= 2
        edge_hit = ~offroad & ~deep_inside & ~near_shared_edge
    return CollisionCheck(margin_hit=margin_hit, contact=contact, offroad=offroad, edge_hit=edge_hit,
                          reverse=_reversing(*segments), tight_turn=inside_turning_circle(points),
                          poses=poses)
