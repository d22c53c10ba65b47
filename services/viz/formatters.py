"""What each message looks like in a recording: the geometry to draw and the text to show.

Pure functions of the messages (no zenoh, no rerun): world-frame outlines and trajectories
(world frame of :mod:`services.common.contract`, metres), the colours of the candidates, and
the text of the style log, the current-style document and the episode log.
:class:`services.viz.recording.Recorder` turns their results into rerun archetypes.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence

import numpy as np

from services.common import geometry
from services.common.contract.scene import EgoState, EpisodeSummary, SceneState
from services.common.weights import Adjustment
from services.common.contract.style import StyleDecision

#: Value of the ``metrics/style`` series per style; anything else (base weights) is 0.
STYLE_VALUES: dict[str, float] = {"aggressive": 1.0, "conservative": -1.0}

#: Longest question / answer text copied into a text-log entry (characters).
MAX_TEXT_CHARS = 4000


@dataclasses.dataclass(frozen=True)
class Pose2D:
    """Where the ego frame of scene ``step`` sits in the world frame (metres, radians)."""

    x_m: float
    y_m: float
    heading_rad: float
    step: int = -1

    @classmethod
    def of_ego(cls, ego: EgoState, step: int = -1) -> Pose2D:
        return cls(ego.x_m, ego.y_m, ego.heading_rad, step)

    @classmethod
    def of_scene(cls, scene: SceneState) -> Pose2D:
        return cls.of_ego(scene.ego, scene.step)


def candidates_to_world(
    candidates: Sequence[Sequence[tuple[float, float]]], pose: Pose2D
) -> np.ndarray:
    """Candidates in the ego frame → world frame, each starting at the ego's position.

    ``candidates``: (n_anchors, T, 2) ego frame of ``pose.step``, metres;
    returns (n_anchors, T + 1, 2) world frame, metres.
    """
    points = np.asarray(candidates, dtype=float)  # (n_anchors, T, 2)
    if points.ndim != 3 or points.shape[-1] != 2:
        raise ValueError(f"candidates must have shape (n, T, 2), got {points.shape}")
    return geometry.ego_to_world(
        geometry.with_origin(points), np.array([pose.x_m, pose.y_m]), pose.heading_rad
    )


def cost_colors(c_total: Sequence[float], alpha: int = 255) -> np.ndarray:
    """RGBA per candidate from its C_total, min-max normalised over this cycle's candidates.

    Lowest cost → green, middle → yellow, highest → red; all equal → all green.
    (n,) → (n, 4) uint8.
    """
    cost = np.asarray(c_total, dtype=float)
    span = float(cost.max() - cost.min()) if cost.size else 0.0
    t = (cost - cost.min()) / span if span > 1e-9 else np.zeros_like(cost)
    red = np.clip(2.0 * t, 0.0, 1.0)
    green = np.clip(2.0 * (1.0 - t), 0.0, 1.0)
    rgba = np.stack(
        [red * 255, green * 210, np.zeros_like(t), np.full_like(t, float(alpha))], axis=-1
    )
    return np.round(rgba).astype(np.uint8)


def box_outlines(
    centers: np.ndarray, headings_rad: np.ndarray, lengths_m: np.ndarray, widths_m: np.ndarray
) -> np.ndarray:
    """Closed outlines of oriented boxes: (N, 2), (N,), (N,), (N,) → (N, 5, 2) world frame."""
    corners = geometry.box_corners(
        np.asarray(centers, dtype=float).reshape(-1, 2),
        np.asarray(headings_rad, dtype=float).reshape(-1),
        np.asarray(lengths_m, dtype=float).reshape(-1),
        np.asarray(widths_m, dtype=float).reshape(-1),
    )  # (N, 4, 2)
    return np.concatenate([corners, corners[:, :1]], axis=1)


def lane_edges(
    centerline: Sequence[tuple[float, float]], width_m: float
) -> tuple[np.ndarray, np.ndarray]:
    """Both edges of a lane: its centreline (M, 2) offset by ±width/2 along the normals."""
    line = np.asarray(centerline, dtype=float)  # (M, 2)
    tangent = np.gradient(line, axis=0)
    norm = np.linalg.norm(tangent, axis=1, keepdims=True)
    tangent = tangent / np.maximum(norm, 1e-9)
    normal = np.stack([-tangent[:, 1], tangent[:, 0]], axis=1)  # +90° side
    half = width_m / 2.0
    return line - half * normal, line + half * normal


def style_value(style: str) -> float:
    """:data:`STYLE_VALUES` of ``style`` (0 for base weights / unknown)."""
    return STYLE_VALUES.get(style, 0.0)


def format_adjustments(adjustments: Sequence[Adjustment]) -> str:
    """``w_lon III×0.50, w_dis I×2.00`` (or ``none``)."""
    if not adjustments:
        return "none"
    return ", ".join(f"{a.weight} {a.level}×{a.factor:.2f}" for a in adjustments)


def _clip(text: str, limit: int = MAX_TEXT_CHARS) -> str:
    text = text.strip()
    return text if len(text) <= limit else text[: limit - 1] + "…"


def format_decision(decision: StyleDecision) -> str:
    """One text-log entry: the decision line, then the question and the raw answer."""
    if decision.accepted:
        head = (
            f"#{decision.seq} accepted: {decision.style} "
            f"({format_adjustments(decision.adjustments)})"
        )
    else:
        head = f"#{decision.seq} REJECTED: {decision.rejection_reason or 'no reason given'}"
        if decision.style:
            head += f" (answered {decision.style})"
    if decision.rationale:
        head += f" — {_clip(decision.rationale, 500)}"
    return (
        f"{head}\n"
        f"[{decision.backend}/{decision.model}, {decision.latency_s:.2f} s, "
        f"prompt {decision.prompt_hash[:12]}]\n"
        f"Q: {_clip(decision.question)}\n"
        f"A: {_clip(decision.raw_answer)}"
    )


def decision_markdown(decision: StyleDecision) -> str:
    """The latest decision as a small Markdown document (``style/current``)."""
    status = "accepted" if decision.accepted else f"rejected: {decision.rejection_reason}"
    return "\n".join([
        f"## Style: {decision.style or '—'}",
        "",
        f"- decision #{decision.seq} at {decision.sim_time_s:.1f} s sim time: **{status}**",
        f"- adjustments: {format_adjustments(decision.adjustments)}",
        f"- backend: {decision.backend} / {decision.model}, {decision.latency_s:.2f} s",
        "",
        f"> {_clip(decision.rationale, 1000) or '(no rationale)'}",
    ])


def format_episode(summary: EpisodeSummary) -> str:
    return (
        f"episode end ({summary.reason}): {summary.scenario} seed {summary.seed}, "
        f"{summary.steps} steps, {summary.sim_time_s:.1f} s, crashed={summary.crashed}, "
        f"offroad={summary.offroad}, deadline misses {summary.deadline_misses}"
    )
