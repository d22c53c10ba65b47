"""Condition features C for the diffusion planner, all in the CURRENT ego frame.

``featurize(scene, history)`` turns one :class:`~services.common.contract.scene.SceneState` plus the
previous selected plans into a dict of fixed-size float32 arrays (shapes in :class:`FeatureSpec`).
The planner service calls it once per cycle; the data collector calls it once per recorded step
and stacks the dicts (:func:`stack_features`) into the ``.npz`` dataset (see ``train.py``).

Keys (shapes for the default spec; ``N = n_agents = 12``, ``K_h = n_history = 2``)::

    agents          (12, 9)   nearest agents within 80 m, nearest first, zero rows = absent:
                              rel x, rel y (m), rel vx, rel vy (m/s; agent minus ego velocity,
                              rotated into the ego frame), cos/sin of heading relative to the ego,
                              length, width (m), present (1/0)
    lane            (8,)      has_lane (1/0), lateral offset from the ego lane's centre (m, + towards
                              higher lane indices), lane_index, lane_count, distance from the ego
                              centre to the left (towards lane 0) and right road edge (m), lane
                              width (m), lane speed limit (m/s)
    lane_centerline (5, 2)    ego lane centreline at 5, 15, 30, 50, 80 m of arc length ahead of the
                              ego's projection, ego frame (m); zeros without a lane. Past the
                              lane's end it goes on along the route (``lane_route``,
                              :func:`route_centerline`: the lane that begins where it ends, towards
                              the navigation target); without ``lane_route``, straight on
    target_point    (2,)      navigation target, ego frame (m)
    set_speed       (1,)      the set (cruise) speed the planner is asked to hold on a free road (m/s):
                              in the data the expert's own IDM target speed (it varies per episode, see
                              ``collect.expert_params_for``), in closed loop the scene's top speed
                              ``speed_max_mps`` (the evaluation expert's target); without it the model
                              must guess the driver's intent from a few seconds of motion
    kinematics      (3,)      K = (speed m/s, accel m/s², yaw rate rad/s) of the ego
    history         (2, 6, 2) H: the previous selected plans, most recent first, re-expressed in the
                              current ego frame and (by default) shifted in time so that waypoint k
                              is again ``(k + 1)·dt`` after *now*; zeros where absent
    history_mask    (2,)      1 where ``history[i]`` holds a plan

"Left"/"right" follow the lane indices (highway-env draws lane 0 at the top, ``y`` growing
downwards; the ego frame's +y points to the higher lane indices), not a driver's view.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np

from services.common.geometry import (
    ego_to_world,
    project_to_polyline,
    rotation,
    world_to_ego,
    wrap_angle,
)
from services.common.contract.scene import SceneState

AGENT_FEATURES = (
    "x_m", "y_m", "vx_mps", "vy_mps", "cos_heading", "sin_heading", "length_m", "width_m", "present",
)
LANE_FEATURES = (
    "has_lane", "lateral_offset_m", "lane_index", "lane_count",
    "dist_left_edge_m", "dist_right_edge_m", "lane_width_m", "speed_limit_mps",
)
KINEMATICS_FEATURES = ("speed_mps", "accel_mps2", "yaw_rate_radps")
#: History H = the plans made this many sim steps before now, most recent first; shared by the
#: data collector (the expert's futures), the proposer (its own plans) and the training-time
#: corruption (their ages). One sim step is SIM_STEP_S.
HISTORY_OFFSETS_STEPS: tuple[int, ...] = (5, 10)
SIM_STEP_S = 0.1
#: Index of the presence flag in ``agents[..., :]``.
AGENT_PRESENT = AGENT_FEATURES.index("present")


@dataclass(frozen=True)
class FeatureSpec:
    """Sizes of the condition arrays; :meth:`shapes` gives every key's per-sample shape."""

    n_agents: int = 12
    agent_radius_m: float = 80.0
    n_history: int = 2
    horizon: int = 6
    dt_s: float = 0.5
    lane_lookahead_m: tuple[float, ...] = field(default=(5.0, 15.0, 30.0, 50.0, 80.0))
    #: The centreline ahead follows the route past the ego lane's end (:func:`route_centerline`);
    #: False: it runs straight on past the end (the data of checkpoints before format 3).
    lane_route: bool = True

    def shapes(self) -> dict[str, tuple[int, ...]]:
        """Per-sample shape of every feature key (a dataset prepends the sample axis N)."""
        return {
            "agents": (self.n_agents, len(AGENT_FEATURES)),
            "lane": (len(LANE_FEATURES),),
            "lane_centerline": (len(self.lane_lookahead_m), 2),
            "target_point": (2,),
            "set_speed": (1,),
            "kinematics": (len(KINEMATICS_FEATURES),),
            "history": (self.n_history, self.horizon, 2),
            "history_mask": (self.n_history,),
        }


FEATURE_KEYS = tuple(FeatureSpec().shapes())


@dataclass(frozen=True)
class HistoryPlan:
    """One earlier selected plan, as the planner made it.

    ``points`` (T, 2) are in the ego frame of ``pose`` = (x_m, y_m, heading_rad) in the world frame,
    the ego pose of the cycle that made it; ``sim_time_s`` is that cycle's sim time (``None``: no
    time shift). A plan known in the world frame is ``HistoryPlan(points_world, (0, 0, 0), t)``.
    """

    points: np.ndarray
    pose: tuple[float, float, float]
    sim_time_s: float | None = None


# ----------------------------------------------------------------------------- history
def shift_plan_in_time(plan: np.ndarray, shift_s: float, dt_s: float) -> np.ndarray:
    """Resample a plan (T, 2) made ``shift_s`` ago so that waypoint k is at (k + 1)·dt from now.

    The plan's implicit start is its own origin (0, 0) at t = 0; times past the last waypoint are
    extrapolated with the last segment's velocity (before t = 0 with the first segment's).
    """
    plan = np.asarray(plan, dtype=np.float64)
    if shift_s == 0.0:
        return plan.copy()
    t_knots = dt_s * np.arange(plan.shape[0] + 1)  # (T + 1,)
    knots = np.concatenate([np.zeros((1, 2)), plan], axis=0)  # (T + 1, 2)
    t_query = dt_s * np.arange(1, plan.shape[0] + 1) + shift_s  # (T,)
    seg = np.clip(np.searchsorted(t_knots, t_query, side="right") - 1, 0, len(t_knots) - 2)
    frac = (t_query - t_knots[seg]) / dt_s  # may be < 0 or > 1: linear extrapolation
    return knots[seg] + frac[:, None] * (knots[seg + 1] - knots[seg])


def reproject_plan(
    plan_ego_prev: np.ndarray,
    prev_ego_pose: tuple[float, float, float],
    cur_ego_pose: tuple[float, float, float],
    shift_s: float = 0.0,
    dt_s: float = 0.5,
) -> np.ndarray:
    """A plan (T, 2) in the ego frame of ``prev_ego_pose`` -> the ego frame of ``cur_ego_pose``.

    Poses are (x_m, y_m, heading_rad) in the world frame. ``shift_s`` > 0 (the replanning interval
    between the two poses) first resamples the plan in time (:func:`shift_plan_in_time`), so that
    the result is comparable waypoint by waypoint with a plan made at the current pose.
    """
    plan = shift_plan_in_time(plan_ego_prev, shift_s, dt_s)
    world = ego_to_world(plan, np.asarray(prev_ego_pose[:2]), float(prev_ego_pose[2]))
    return world_to_ego(world, np.asarray(cur_ego_pose[:2]), float(cur_ego_pose[2]))


# ----------------------------------------------------------------------------- lanes
def _points_at(poly: np.ndarray, s_m: np.ndarray) -> np.ndarray:
    """Points (K, 2) at arc lengths ``s_m`` (K,) along ``poly`` (M, 2), extrapolated linearly past
    either end."""
    seg = np.diff(poly, axis=0)
    seg_len = np.maximum(np.linalg.norm(seg, axis=1), 1e-9)
    cum = np.concatenate([[0.0], np.cumsum(seg_len)])
    i = np.clip(np.searchsorted(cum, s_m, side="right") - 1, 0, len(seg_len) - 1)
    return poly[i] + ((s_m - cum[i]) / seg_len[i])[:, None] * seg[i]


#: A lane continues into one whose centreline begins within this distance of its end (m).
JOIN_TOLERANCE_M = 1.0
#: At most this many lanes are chained after the ego lane (a roundabout's quarter ring is ~30 m).
MAX_ROUTE_LANES = 6


def route_centerline(scene: SceneState, poly: np.ndarray, length_m: float) -> np.ndarray:
    """The ego lane's centreline ``poly`` (M, 2), world frame, continued past its end along the
    route until it is ``length_m`` long: into the lane of ``scene.lanes`` that begins where the
    last one ends (within ``JOIN_TOLERANCE_M``), of several the one ending nearest the navigation
    target. *Why:* a roundabout's lanes are quarter rings; run straight on past the end, the
    centreline ahead pointed off the ring, and the model's plans left the road there
    (docs/design/diffusion.md, "The route ahead")."""
    length = float(np.linalg.norm(np.diff(poly, axis=0), axis=1).sum())
    if length >= length_m or not scene.lanes:
        return poly  # long enough (every highway cycle): no lane table built on the 10 Hz path
    starts = np.array([lane.centerline[0] for lane in scene.lanes])  # (L, 2)
    ends = np.array([lane.centerline[-1] for lane in scene.lanes])
    target = np.array([scene.target_x_m, scene.target_y_m])
    parts = [poly]
    for _ in range(MAX_ROUTE_LANES):
        if length >= length_m:
            break
        end = parts[-1][-1]
        joins = np.flatnonzero(np.linalg.norm(starts - end, axis=1) <= JOIN_TOLERANCE_M)
        joins = [j for j in joins if np.linalg.norm(ends[j] - end) > JOIN_TOLERANCE_M]  # not itself
        if not joins:
            break
        nxt = min(joins, key=lambda j: (float(np.linalg.norm(ends[j] - target)), j))
        line = np.asarray(scene.lanes[nxt].centerline, dtype=np.float64)
        parts.append(line[1:])
        length += float(np.linalg.norm(np.diff(line, axis=0), axis=1).sum())
    return np.concatenate(parts, axis=0)


def _lane_features(scene: SceneState, spec: FeatureSpec, ego_xy: np.ndarray, ego_h: float
                   ) -> tuple[np.ndarray, np.ndarray]:
    lane = np.zeros(len(LANE_FEATURES), dtype=np.float64)
    centre = np.zeros((len(spec.lane_lookahead_m), 2), dtype=np.float64)
    lane[2] = scene.lane_index
    lane[3] = scene.lane_count
    if not scene.lanes:
        return lane, centre  # no lane geometry: has_lane = 0, geometric fields 0
    geom = scene.lanes[scene.ego_lane]
    poly = np.asarray(geom.centerline, dtype=np.float64)
    s, lateral = project_to_polyline(ego_xy, poly)
    s, lateral = float(s), float(lateral)
    w = geom.width_m
    lane[:] = (
        1.0,
        lateral,
        scene.lane_index,
        scene.lane_count,
        scene.lane_index * w + w / 2 + lateral,
        (scene.lane_count - 1 - scene.lane_index) * w + w / 2 - lateral,
        w,
        geom.speed_limit_mps,
    )
    reach = s + np.asarray(spec.lane_lookahead_m, dtype=np.float64)
    if spec.lane_route:
        poly = route_centerline(scene, poly, float(reach.max()))
    ahead = _points_at(poly, reach)
    centre = world_to_ego(ahead, ego_xy, ego_h)
    return lane, centre


# ----------------------------------------------------------------------------- agents
def _agent_features(scene: SceneState, spec: FeatureSpec, ego_xy: np.ndarray, ego_h: float
                    ) -> np.ndarray:
    out = np.zeros((spec.n_agents, len(AGENT_FEATURES)), dtype=np.float64)
    if not scene.agents:
        return out
    pos = np.array([(a.x_m, a.y_m) for a in scene.agents], dtype=np.float64)  # (A, 2)
    dist = np.linalg.norm(pos - ego_xy, axis=1)
    ids = np.array([a.id for a in scene.agents])
    order = np.lexsort((ids, dist))  # nearest first, ties by id: deterministic
    order = [i for i in order if dist[i] <= spec.agent_radius_m][: spec.n_agents]
    if not order:
        return out
    ego_v = scene.ego.speed_mps * np.array([np.cos(ego_h), np.sin(ego_h)])
    sel = [scene.agents[i] for i in order]
    n = len(sel)
    rel_pos = world_to_ego(pos[order], ego_xy, ego_h)
    vel = np.array([(a.vx_mps, a.vy_mps) for a in sel], dtype=np.float64) - ego_v
    rel_vel = vel @ rotation(ego_h)  # world vectors -> ego frame, as world_to_ego does
    rel_h = wrap_angle(np.array([a.heading_rad for a in sel]) - ego_h)
    out[:n, 0:2] = rel_pos
    out[:n, 2:4] = rel_vel
    out[:n, 4] = np.cos(rel_h)
    out[:n, 5] = np.sin(rel_h)
    out[:n, 6] = [a.length_m for a in sel]
    out[:n, 7] = [a.width_m for a in sel]
    out[:n, AGENT_PRESENT] = 1.0
    return out


# ----------------------------------------------------------------------------- featurize
def featurize(
    scene: SceneState,
    history: Sequence[HistoryPlan | None] = (),
    spec: FeatureSpec = FeatureSpec(),
    time_shift: bool = True,
    set_speed_mps: float | None = None,
) -> dict[str, np.ndarray]:
    """Condition arrays for one scene (shapes: :meth:`FeatureSpec.shapes`; float32; deterministic).

    ``set_speed_mps``: the set speed (default ``scene.speed_max_mps``).
    ``history``: the previous selected plans, most recent first (``None`` for a missing one);
    entries past ``spec.n_history`` are ignored. With ``time_shift`` each plan is shifted by
    ``scene.sim_time_s - plan.sim_time_s`` (when known) before reprojection.
    """
    ego = scene.ego
    ego_xy = np.array([ego.x_m, ego.y_m], dtype=np.float64)
    ego_h = float(ego.heading_rad)
    cur_pose = (ego.x_m, ego.y_m, ego_h)

    lane, centre = _lane_features(scene, spec, ego_xy, ego_h)
    hist = np.zeros((spec.n_history, spec.horizon, 2), dtype=np.float64)
    mask = np.zeros(spec.n_history, dtype=np.float64)
    for i, plan in enumerate(list(history)[: spec.n_history]):
        if plan is None:
            continue
        pts = np.asarray(plan.points, dtype=np.float64)
        if pts.shape != (spec.horizon, 2) or not np.all(np.isfinite(pts)):
            raise ValueError(
                f"history[{i}].points must be finite with shape {(spec.horizon, 2)}, got {pts.shape}"
            )
        shift = 0.0
        if time_shift and plan.sim_time_s is not None:
            shift = float(scene.sim_time_s - plan.sim_time_s)
        hist[i] = reproject_plan(pts, plan.pose, cur_pose, shift_s=shift, dt_s=spec.dt_s)
        mask[i] = 1.0

    feats = {
        "agents": _agent_features(scene, spec, ego_xy, ego_h),
        "lane": lane,
        "lane_centerline": centre,
        "target_point": world_to_ego(np.array([scene.target_x_m, scene.target_y_m]), ego_xy, ego_h),
        "set_speed": np.array([scene.speed_max_mps if set_speed_mps is None else set_speed_mps]),
        "kinematics": np.array([ego.speed_mps, ego.accel_mps2, ego.yaw_rate_radps]),
        "history": hist,
        "history_mask": mask,
    }
    return {k: v.astype(np.float32) for k, v in feats.items()}


def stack_features(samples: Sequence[dict[str, np.ndarray]]) -> dict[str, np.ndarray]:
    """Stack per-sample feature dicts into (N, ...) arrays (the dataset layout)."""
    if not samples:
        raise ValueError("stack_features needs at least one sample")
    return {k: np.stack([s[k] for s in samples]).astype(np.float32) for k in samples[0]}
