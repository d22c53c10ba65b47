"""What the viz records, and where: bus messages → rerun entities (pure logic, no zenoh).

:class:`Recorder` wraps one ``rr.RecordingStream`` of its own (never rerun's global stream)
and turns each message type into rerun archetypes. Every ``log_*`` call first sets the two
timelines, ``sim_time`` (a duration, sim seconds) and ``step`` (a sequence, sim steps), so
the viewer can scrub either; rerun adds ``log_time`` (wall clock) by itself.

Entity paths
------------
Top-down world view (world frame of :mod:`services.common.messages`, metres; highway-env's
``y`` grows downwards, as in a rerun 2-D view, so the picture matches highway-env's own)::

    world/lanes/centerlines   LineStrips2D   one strip per lane centreline
    world/lanes/edges         LineStrips2D   both edges of each lane (centreline ± width/2)
    world/agents              LineStrips2D   one closed 4-corner outline per agent, label = id
    world/ego                 LineStrips2D   the ego's outline (red once crashed)
    world/target              Points2D       the navigation target
    world/plan/candidates     LineStrips2D   every candidate, ego frame → world frame,
                                             coloured by C_total (green low → red high,
                                             normalised per cycle), label = "#i C_total"
    world/plan/selected       LineStrips2D   the selected candidate, wider, drawn on top
    world/plan/waypoints      Points2D       the selected candidate's waypoints

Boxes are outlines because ``Boxes2D`` has no rotation in rerun 0.41 (only ``Boxes3D`` does).
Each trajectory starts at the ego's position (the ego-frame origin) before its waypoints.

Time series (``Scalars``), one entity per series::

    metrics/weights/<w_name>    scorer weights in force for the plan (w_coll, w_dev, …)
    metrics/cost/<term>         the selected candidate's costs (c_coll, …, C_total)
    metrics/speed_mps           ego speed (scene)
    metrics/cycle_latency_ms    planner cycle latency (plan)
    metrics/style               style the planner applied: +1 aggressive, −1 conservative,
                                0 base weights
    metrics/vlm_latency_s       style backend request latency (decision)

Other::

    camera          EncodedImage   the sim's JPEG camera frame
    style/log       TextLog        every style decision: question, answer, decision,
                                   accepted or the rejection reason (WARN when rejected)
    style/current   TextDocument   the latest decision as Markdown
    episode/log     TextLog        crash / off-road onsets and the end-of-episode summary

:func:`default_blueprint` lays these out: the world view large on the left; camera, weights,
costs and the text log on the right; speed and latency under the world view.
"""

from __future__ import annotations

import dataclasses
import datetime
import logging
import uuid
from collections.abc import Mapping, Sequence
from pathlib import Path

import numpy as np
import rerun as rr
import rerun.blueprint as rrb

from services.common import geometry
from services.common.messages import EgoState, SceneState
from services.common.weights import Adjustment
from services.common.wire import CameraFrame, EpisodeSummary, PlanMessage, StyleDecision
from services.viz.segments import segment_files, segment_path  # noqa: F401  (re-exported)

log = logging.getLogger(__name__)

#: Application id of every ComDrive recording (the viewer groups recordings by it).
APPLICATION_ID = "comdrive"

#: rerun's default viewer proxy URL (``rerun`` listens there; ``--connect`` without a URL).
DEFAULT_GRPC_URL = "rerun+http://127.0.0.1:9876/proxy"

#: Default size of one recording segment file (see :meth:`Recorder.maybe_rotate`); 0: the
#: whole run in one file (no rotation: each new stream keeps ~2-3 MB that rerun 0.41 never
#: gives back, and with the batching below one stream no longer grows).
DEFAULT_SEGMENT_MB = 0.0

#: Chunk batching of a recording written to a file only. rerun 0.41's stream keeps an index
#: entry for every chunk it has written (for the .rrd footer) as long as it lives; with its
#: default batching (a chunk per entity every 200 ms, and at every explicit flush) that index
#: grew the viz by ~3 MB a minute. Chunks cut at most every BATCH_FLUSH_S (or BATCH_FLUSH_BYTES)
#: keep it small: a recording is then written every BATCH_FLUSH_S. With a live viewer the
#: default batching stays (data shows as it comes).
BATCH_FLUSH_S = 10.0
BATCH_FLUSH_BYTES = 16 * 2**20
#: How often the viz service flushes (and may rotate): file only, or with a live viewer.
FILE_FLUSH_EVERY_S = BATCH_FLUSH_S
LIVE_FLUSH_EVERY_S = 1.0

#: Port of a viewer started with ``--spawn``.
DEFAULT_VIEWER_PORT = 9876

# Entity paths (documented in the module docstring).
LANE_CENTERLINES = "world/lanes/centerlines"
LANE_EDGES = "world/lanes/edges"
AGENTS = "world/agents"
EGO = "world/ego"
TARGET = "world/target"
CANDIDATES = "world/plan/candidates"
SELECTED = "world/plan/selected"
WAYPOINTS = "world/plan/waypoints"
CAMERA = "camera"
WEIGHTS_PREFIX = "metrics/weights"
COST_PREFIX = "metrics/cost"
SPEED = "metrics/speed_mps"
CYCLE_LATENCY = "metrics/cycle_latency_ms"
STYLE_SCALAR = "metrics/style"
VLM_LATENCY = "metrics/vlm_latency_s"
STYLE_LOG = "style/log"
STYLE_CURRENT = "style/current"
EPISODE_LOG = "episode/log"

#: Value of :data:`STYLE_SCALAR` per style; anything else (base weights) is 0.
STYLE_VALUES: dict[str, float] = {"aggressive": 1.0, "conservative": -1.0}

# Line radii in scene units (metres) and draw order (higher is on top).
_LANE_RADIUS_M = 0.05
_EDGE_RADIUS_M = 0.08
_BOX_RADIUS_M = 0.10
_CANDIDATE_RADIUS_M = 0.12
_SELECTED_RADIUS_M = 0.35
_WAYPOINT_RADIUS_M = 0.45
_TARGET_RADIUS_M = 1.0

_LANE_COLOR = (110, 110, 110)
_EDGE_COLOR = (200, 200, 200)
_AGENT_COLOR = (230, 230, 90)
_EGO_COLOR = (60, 160, 255)
_CRASHED_COLOR = (255, 40, 40)
_TARGET_COLOR = (255, 0, 255)
_WAYPOINT_COLOR = (255, 255, 255)
_CANDIDATE_ALPHA = 170

#: Longest question / answer text copied into a text-log entry (characters).
MAX_TEXT_CHARS = 4000


class RecorderError(RuntimeError):
    """The recording could not be opened; the message is one line meant for the user."""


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


# ------------------------------------------------------------------------- pure helpers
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


# ----------------------------------------------------------------------------- blueprint
def default_blueprint() -> rrb.Blueprint:
    """World view large on the left, camera / weights / costs / text log on the right."""
    world = rrb.Spatial2DView(origin="world", name="Top-down (world frame)")
    speed = rrb.TimeSeriesView(origin=SPEED, contents="$origin", name="Ego speed (m/s)")
    latency = rrb.TimeSeriesView(
        origin=CYCLE_LATENCY, contents="$origin", name="Planner cycle latency (ms)"
    )
    style = rrb.TimeSeriesView(
        origin="metrics", contents=[f"+ /{STYLE_SCALAR}", f"+ /{VLM_LATENCY}"],
        name="Style (+1 aggr., −1 cons.) / VLM latency (s)",
    )
    right = rrb.Vertical(
        rrb.Spatial2DView(origin=CAMERA, name="Camera"),
        rrb.TimeSeriesView(origin=WEIGHTS_PREFIX, name="Scorer weights"),
        rrb.TimeSeriesView(origin=COST_PREFIX, name="Selected candidate costs"),
        rrb.Tabs(
            rrb.TextLogView(
                origin="/", contents=[f"+ /{STYLE_LOG}", f"+ /{EPISODE_LOG}"], name="Style log"
            ),
            rrb.TextDocumentView(origin=STYLE_CURRENT, name="Current style"),
        ),
        row_shares=[3, 2, 2, 2],
    )
    left = rrb.Vertical(world, rrb.Horizontal(speed, latency, style), row_shares=[3, 1])
    return rrb.Blueprint(rrb.Horizontal(left, right, column_shares=[3, 2]), collapse_panels=False)


# ------------------------------------------------------------------------------ recorder
class Recorder:
    """Logs ComDrive messages into one recording stream (not rerun's global one).

    Create with :meth:`open` (sinks chosen there) or wrap a stream you configured yourself.
    Not thread-safe: call it from one thread. Call :meth:`close` at the end; it flushes and
    finalises the file (an .rrd without its footer is still readable but slow to index).
    """

    def __init__(self, stream: rr.RecordingStream, save_path: Path | None = None, *,
                 segment_bytes: int | None = None, connect_url: str | None = None,
                 blueprint: rrb.Blueprint | None = None, recording_name: str | None = None,
                 recording_id: str | None = None) -> None:
        self.stream = stream
        self.save_path = save_path
        self.segment_paths: list[Path] = [save_path] if save_path is not None else []
        self.segment_bytes = segment_bytes
        self._connect_url = connect_url
        self._blueprint = blueprint
        self._recording_name = recording_name
        self._recording_id = recording_id
        self.counts: dict[str, int] = {
            "scene": 0, "plan": 0, "plan_unplaced": 0, "camera": 0, "decision": 0, "episode": 0,
        }
        self._closed = False
        #: how often the owner should call :meth:`flush` (see BATCH_FLUSH_S)
        self.flush_every_s = LIVE_FLUSH_EVERY_S if connect_url is not None else FILE_FLUSH_EVERY_S
        self._last_time: tuple[int, float, float] | None = None  # (step, sim_time_s, dt_s)
        self._crashed = False
        self._offroad = False

    @classmethod
    def open(
        cls,
        *,
        save_path: str | Path | None = None,
        connect_url: str | None = None,
        spawn: bool = False,
        viewer_port: int = DEFAULT_VIEWER_PORT,
        recording_name: str | None = None,
        blueprint: rrb.Blueprint | None = None,
        segment_mb: float | None = DEFAULT_SEGMENT_MB,
    ) -> Recorder:
        """A recorder streaming to any of: an .rrd file, a running viewer, a spawned viewer.

        ``connect_url``: a viewer's gRPC proxy URL (e.g. :data:`DEFAULT_GRPC_URL`).
        ``spawn``: start a ``rerun`` viewer on ``viewer_port`` and stream to it.
        ``segment_mb``: once the file holds this much, the recording goes on in the next segment
        (:meth:`maybe_rotate`); ``None`` or 0: one file however long the run.
        Raises :class:`RecorderError` (one line) when no sink is given or one fails.
        """
        if save_path is None and connect_url is None and not spawn:
            raise RecorderError("nothing to record to: give a file, a viewer URL or spawn")
        if spawn and connect_url is not None:
            raise RecorderError("spawn a viewer or connect to one, not both")
        if segment_mb is not None and segment_mb < 0:
            raise RecorderError(f"segment size must be >= 0 MB, got {segment_mb}")
        recording_id = str(uuid.uuid4())
        path = Path(save_path) if save_path is not None else None
        try:
            if path is not None:
                path.parent.mkdir(parents=True, exist_ok=True)
            if spawn:
                rr.spawn(port=viewer_port, connect=False)
                connect_url = f"rerun+http://127.0.0.1:{viewer_port}/proxy"
        except (OSError, ValueError, RuntimeError) as err:
            detail = " ".join(str(err).split())
            raise RecorderError(f"cannot open the recording: {detail}") from None
        recorder = cls(
            None, path, segment_bytes=int(segment_mb * 1e6) if segment_mb else None,  # type: ignore[arg-type]
            connect_url=connect_url, blueprint=blueprint, recording_name=recording_name,
            recording_id=recording_id,
        )
        recorder.stream = recorder._new_stream(path)
        return recorder

    def _new_stream(self, path: Path | None) -> rr.RecordingStream:
        """A stream of this recording (same id: the viewer joins the segments) to ``path`` and
        the viewer, if any."""
        batcher = None
        if self._connect_url is None:  # file only: few, large chunks (see BATCH_FLUSH_S)
            batcher = rr.ChunkBatcherConfig(
                flush_tick=datetime.timedelta(seconds=BATCH_FLUSH_S), flush_num_bytes=BATCH_FLUSH_BYTES,
                flush_num_rows=2**20,
            )
        stream = rr.RecordingStream(APPLICATION_ID, recording_id=self._recording_id or uuid.uuid4(),
                                    batcher_config=batcher)
        sinks: list[object] = []
        try:
            if path is not None:
                sinks.append(rr.FileSink(str(path)))
            if self._connect_url is not None:
                sinks.append(rr.GrpcSink(self._connect_url))
            stream.set_sinks(*sinks, default_blueprint=self._blueprint or default_blueprint())
        except (OSError, ValueError, RuntimeError) as err:
            detail = " ".join(str(err).split())
            raise RecorderError(f"cannot open the recording: {detail}") from None
        if self._recording_name:
            stream.send_recording_name(self._recording_name)
        return stream

    # -- segments
    def maybe_rotate(self) -> bool:
        """Go on in a new segment file once the current one holds ``segment_bytes``.

        For file size only: memory is held flat by the chunk batching (BATCH_FLUSH_S), and each
        new stream costs ~2-3 MB that rerun 0.41 keeps. Segments are ``recording.rrd``, ``recording.1.rrd``, … with one recording id,
        so ``rerun runs/<dir>/recording*.rrd`` shows them as one recording.
        """
        if not self.segment_bytes or not self.segment_paths or self._closed:
            return False
        try:
            size = self.segment_paths[-1].stat().st_size
        except OSError:
            return False
        if size < self.segment_bytes:
            return False
        self.flush()
        self.stream.disconnect()
        path = segment_path(self.segment_paths[0], len(self.segment_paths))
        self.stream = self._new_stream(path)
        self.segment_paths.append(path)
        log.info("recording continues in %s", path)
        return True

    def recorded_bytes(self) -> int:
        """Bytes in every segment file so far."""
        return sum(p.stat().st_size for p in self.segment_paths if p.exists())

    # -- timelines
    def _at(self, sim_time_s: float, step: int) -> None:
        self.stream.set_time("sim_time", duration=float(sim_time_s))
        self.stream.set_time("step", sequence=int(step))

    def _step_at(self, sim_time_s: float) -> int:
        """Best step for a message that carries sim time only (style decisions)."""
        if self._last_time is None:
            return 0
        step, time_s, dt_s = self._last_time
        return max(step + round((sim_time_s - time_s) / dt_s), 0)

    # -- messages
    def log_scene(self, scene: SceneState) -> None:
        """Lanes, agents, ego, target and the ego speed of one sim step."""
        new_episode = self._last_time is not None and (
            scene.step == 0 or scene.sim_time_s < self._last_time[1]
        )
        if new_episode:
            self._crashed = self._offroad = False
        self._last_time = (scene.step, scene.sim_time_s, scene.dt_s)
        self._at(scene.sim_time_s, scene.step)
        rec = self.stream

        if scene.lanes:
            rec.log(LANE_CENTERLINES, rr.LineStrips2D(
                [np.asarray(lane.centerline, dtype=float) for lane in scene.lanes],
                radii=_LANE_RADIUS_M, colors=_LANE_COLOR, labels=[lane.id for lane in scene.lanes],
                show_labels=False, draw_order=0.0,
            ))
            edges = [e for lane in scene.lanes for e in lane_edges(lane.centerline, lane.width_m)]
            rec.log(LANE_EDGES, rr.LineStrips2D(
                edges, radii=_EDGE_RADIUS_M, colors=_EDGE_COLOR, draw_order=1.0,
            ))
        else:
            rec.log(LANE_CENTERLINES, rr.Clear(recursive=False))
            rec.log(LANE_EDGES, rr.Clear(recursive=False))

        if scene.agents:
            agents = scene.agents
            outlines = box_outlines(
                np.array([[a.x_m, a.y_m] for a in agents]),
                np.array([a.heading_rad for a in agents]),
                np.array([a.length_m for a in agents]),
                np.array([a.width_m for a in agents]),
            )
            rec.log(AGENTS, rr.LineStrips2D(
                outlines, radii=_BOX_RADIUS_M, colors=_AGENT_COLOR,
                labels=[f"{a.id} {a.speed_mps:.1f} m/s" for a in agents], show_labels=False,
                draw_order=15.0,
            ))
        else:
            rec.log(AGENTS, rr.Clear(recursive=False))

        ego = scene.ego
        outline = box_outlines(
            np.array([[ego.x_m, ego.y_m]]), np.array([ego.heading_rad]),
            np.array([ego.length_m]), np.array([ego.width_m]),
        )
        rec.log(EGO, rr.LineStrips2D(
            outline, radii=_BOX_RADIUS_M * 1.5,
            colors=_CRASHED_COLOR if scene.crashed else _EGO_COLOR,
            labels=[f"ego {ego.speed_mps:.1f} m/s"], show_labels=False, draw_order=16.0,
        ))
        rec.log(TARGET, rr.Points2D(
            [[scene.target_x_m, scene.target_y_m]], radii=_TARGET_RADIUS_M,
            colors=_TARGET_COLOR, labels=["target"], draw_order=30.0,
        ))
        rec.log(SPEED, rr.Scalars(ego.speed_mps))

        if scene.crashed and not self._crashed:
            rec.log(EPISODE_LOG, rr.TextLog(
                f"crashed at step {scene.step} ({scene.sim_time_s:.1f} s)",
                level=rr.TextLogLevel.ERROR,
            ))
        if not scene.on_road and not self._offroad:
            rec.log(EPISODE_LOG, rr.TextLog(
                f"off road at step {scene.step} ({scene.sim_time_s:.1f} s)",
                level=rr.TextLogLevel.WARN,
            ))
        self._crashed |= scene.crashed
        self._offroad |= not scene.on_road
        self.counts["scene"] += 1

    def log_plan(self, plan: PlanMessage, scene_pose: Pose2D | None) -> None:
        """Candidates (world frame, placed with ``scene_pose``), the selected one, costs, weights.

        ``scene_pose``: the ego pose of the scene the plan answers (``plan.step``); None when
        unknown, in which case only the time series are logged.
        """
        self._at(plan.sim_time_s, plan.step)
        rec = self.stream
        c_total = plan.costs["C_total"]
        n = len(plan.candidates)
        if scene_pose is not None:
            world = candidates_to_world(plan.candidates, scene_pose)  # (n, T + 1, 2)
            colors = cost_colors(c_total, alpha=_CANDIDATE_ALPHA)
            rec.log(CANDIDATES, rr.LineStrips2D(
                list(world), radii=_CANDIDATE_RADIUS_M, colors=colors,
                labels=[f"#{i} C_total {c_total[i]:.3f}" for i in range(n)], show_labels=False,
                draw_order=10.0,
            ))
            sel = plan.selected
            sel_color = cost_colors(c_total)[sel]
            rec.log(SELECTED, rr.LineStrips2D(
                [world[sel]], radii=_SELECTED_RADIUS_M, colors=[sel_color],
                labels=[f"selected #{sel} C_total {c_total[sel]:.3f}"], show_labels=True,
                draw_order=20.0,
            ))
            rec.log(WAYPOINTS, rr.Points2D(
                world[sel][1:], radii=_WAYPOINT_RADIUS_M, colors=_WAYPOINT_COLOR, draw_order=21.0,
            ))
        else:
            self.counts["plan_unplaced"] += 1
        for name, value in plan.weights.items():
            rec.log(f"{WEIGHTS_PREFIX}/{name}", rr.Scalars(value))
        for term, values in plan.costs.items():
            rec.log(f"{COST_PREFIX}/{term}", rr.Scalars(values[plan.selected]))
        rec.log(CYCLE_LATENCY, rr.Scalars(plan.cycle_latency_ms))
        rec.log(STYLE_SCALAR, rr.Scalars(style_value(plan.style)))
        self.counts["plan"] += 1

    def log_camera(self, frame: CameraFrame) -> None:
        """The JPEG as it came (the viewer decodes it)."""
        self._at(frame.sim_time_s, frame.step)
        self.stream.log(CAMERA, rr.EncodedImage(contents=frame.jpeg, media_type="image/jpeg"))
        self.counts["camera"] += 1

    def log_decision(self, decision: StyleDecision) -> None:
        """A text-log entry (WARN when rejected), the Markdown summary and the VLM latency."""
        self._at(decision.sim_time_s, self._step_at(decision.sim_time_s))
        rec = self.stream
        rec.log(STYLE_LOG, rr.TextLog(
            format_decision(decision),
            level=rr.TextLogLevel.INFO if decision.accepted else rr.TextLogLevel.WARN,
        ))
        rec.log(STYLE_CURRENT, rr.TextDocument(
            decision_markdown(decision), media_type=rr.MediaType.MARKDOWN
        ))
        rec.log(VLM_LATENCY, rr.Scalars(decision.latency_s))
        self.counts["decision"] += 1

    def log_episode(self, summary: EpisodeSummary) -> None:
        """The end-of-episode summary (ERROR when crashed, WARN when off road)."""
        self._at(summary.sim_time_s, summary.steps)
        level = (
            rr.TextLogLevel.ERROR if summary.crashed
            else rr.TextLogLevel.WARN if summary.offroad
            else rr.TextLogLevel.INFO
        )
        self.stream.log(EPISODE_LOG, rr.TextLog(format_episode(summary), level=level))
        self.counts["episode"] += 1

    # -- lifetime
    def flush(self, timeout_s: float = 2.0) -> None:
        try:
            self.stream.flush(timeout_sec=timeout_s)
        except Exception as err:  # noqa: BLE001 - a viewer gone away must not stop the service
            log.warning("flushing the recording: %s", " ".join(str(err).split()))

    def close(self) -> None:
        """Flush and close every sink (finalises the .rrd file). Idempotent."""
        if self._closed:
            return
        self._closed = True
        self.flush()
        self.stream.disconnect()

    def __enter__(self) -> Recorder:
        return self

    def __exit__(self, *_exc: object) -> None:
        self.close()


def entity_paths_for(weights: Mapping[str, float], cost_terms: Sequence[str]) -> set[str]:
    """Every entity path a full stream (scene, plan, camera, decision, episode) writes."""
    paths = {
        LANE_CENTERLINES, LANE_EDGES, AGENTS, EGO, TARGET, CANDIDATES, SELECTED, WAYPOINTS,
        CAMERA, SPEED, CYCLE_LATENCY, STYLE_SCALAR, VLM_LATENCY, STYLE_LOG, STYLE_CURRENT,
        EPISODE_LOG,
    }
    paths |= {f"{WEIGHTS_PREFIX}/{w}" for w in weights}
    paths |= {f"{COST_PREFIX}/{t}" for t in cost_terms}
    return paths
