"""The recorder: bus messages → one rerun recording stream (pure logic, no zenoh).

:class:`Recorder` wraps one ``rr.RecordingStream`` of its own (never rerun's global stream)
and turns each message type into rerun archetypes, at the entity paths listed (and laid out)
in :mod:`services.viz.blueprint`, with the geometry and text of :mod:`services.viz.formatters`.
Every ``log_*`` call first sets the two timelines, ``sim_time`` (a duration, sim seconds) and
``step`` (a sequence, sim steps), so the viewer can scrub either; rerun adds ``log_time``
(wall clock) by itself.
"""

from __future__ import annotations

import datetime
import logging
import os
import subprocess
import time
import uuid
from pathlib import Path

import numpy as np
import rerun as rr
import rerun.blueprint as rrb

from services.common.contract.scene import EpisodeSummary, EpisodeTracker, SceneState
from services.common.contract.camera import CameraFrame
from services.common.contract.plan import PlanMessage
from services.common.contract.style import StyleDecision
from services.viz.blueprint import (
    AGENTS, CAMERA, CANDIDATES, COST_PREFIX, CYCLE_LATENCY, EGO, EPISODE_LOG, LANE_CENTERLINES,
    LANE_EDGES, SELECTED, SPEED, STYLE_CURRENT, STYLE_LOG, STYLE_SCALAR, TARGET, VLM_LATENCY,
    WAYPOINTS, WEIGHTS_PREFIX, default_blueprint,
)
from services.viz.formatters import (
    Pose2D, box_outlines, candidates_to_world, cost_colors, decision_markdown, format_decision,
    format_episode, lane_edges, style_value,
)
from services.viz.segments import INDEX_AT_CLOSE_TIMEOUT_S, segment_path

log = logging.getLogger(__name__)

#: Application id of every ComDrive recording (the viewer groups recordings by it).
APPLICATION_ID = "comdrive"

#: rerun's default viewer proxy URL (``rerun`` listens there; ``--connect`` without a URL).
DEFAULT_GRPC_URL = "rerun+http://127.0.0.1:9876/proxy"

#: Default size of one recording segment file (see :meth:`Recorder.maybe_rotate`); 0: the
#: whole run in one file (no rotation: each new stream keeps memory that rerun 0.41 never
#: gives back, and without the file's index (WRITE_FOOTER) one stream no longer grows; (docs/design/bus.md, "The recorder's memory")).
DEFAULT_SEGMENT_MB = 0.0

#: Whether a recording file ends with rerun's index of its chunks (the .rrd footer; ``comdrive
#: viz --index`` asks for it). rerun 0.41 builds that index in memory as it writes and keeps it
#: until the file is closed, a cost that grows with the run (upstream: rerun-io/rerun#12623;
#: (docs/design/bus.md, "The recorder's memory")).
#: Without it the file is a valid .rrd that rerun reads from start to end, the way a file still
#: being written is read, but ``rerun rrd verify`` fails it ("Missing RRD footer") and rerun's
#: readers call it legacy; so once the file is closed (a run's end, SIGTERM) the viz has rerun's
#: own ``rrd optimize`` rewrite it with the index (:func:`add_index`), which costs the recording
#: process no memory.
WRITE_FOOTER = False

#: Chunk batching of a recording written to a file only: chunks cut at most every
#: BATCH_FLUSH_S, or once an entity has BATCH_FLUSH_ROWS rows waiting (10 s of the sim's 10
#: Hz). Few large chunks make a smaller file that reads faster than rerun's default batching (a
#: chunk per entity every 200 ms, and at every explicit flush); a recording is then written
#: every BATCH_FLUSH_S. A row waiting in a batch holds memory, hence the row cap: by time alone
#: a burst of fast lockstep steps (queues drained after a stall) raised the memory for good
#: (docs/design/bus.md, "The recorder's memory").
#: That freed rows also leave the process is the purge delay set in :mod:`services.viz`. With a
#: live viewer the default batching stays (data shows as it comes).
def add_index(path: Path, timeout_s: float = INDEX_AT_CLOSE_TIMEOUT_S) -> bool:
    """Rewrite the closed recording ``path`` with rerun's chunk index (the .rrd footer that
    ``rerun rrd verify`` and other tools expect) by rerun's own ``rrd optimize``, with the CLI
    rerun-sdk ships; in place, atomically. The index then costs the viz no memory while it
    records (WRITE_FOOTER). False, and the file as it was, when that fails."""
    import rerun_cli

    cli = Path(rerun_cli.__file__).parent / "rerun"
    tmp = path.with_name(f".{path.name}.indexed.tmp")
    started = time.monotonic()
    try:
        done = subprocess.run([str(cli), "rrd", "optimize", "--max-rows", str(BATCH_FLUSH_ROWS), str(path),
                               "-o", str(tmp)],  # chunks as the viz cut them: merged up to one batch
                              capture_output=True, timeout=timeout_s, stdin=subprocess.DEVNULL)
        if done.returncode != 0 or not tmp.is_file():
            tail = done.stderr.decode(errors="replace").strip().splitlines()[-1:] or [""]
            log.warning("could not add the index to %s (exit %d): %s", path, done.returncode, tail[0][:200])
            return False
        os.replace(tmp, path)
        log.info("index added to %s in %.1f s", path.name, time.monotonic() - started)
        return True
    except (OSError, subprocess.TimeoutExpired) as err:
        log.warning("could not add the index to %s: %s", path, " ".join(str(err).split())[:200])
        return False
    finally:
        tmp.unlink(missing_ok=True)


BATCH_FLUSH_S = 10.0
BATCH_FLUSH_ROWS = 100
BATCH_FLUSH_BYTES = 16 * 2**20
#: How often the viz service flushes (and may rotate): file only, or with a live viewer.
FILE_FLUSH_EVERY_S = BATCH_FLUSH_S
LIVE_FLUSH_EVERY_S = 1.0

#: Port of a viewer started with ``--spawn``.
DEFAULT_VIEWER_PORT = 9876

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


class RecorderError(RuntimeError):
    """The recording could not be opened; the message is one line meant for the user."""


class Recorder:
    """Logs ComDrive messages into one recording stream (not rerun's global one).

    Create with :meth:`open` (sinks chosen there) or wrap a stream you configured yourself.
    Not thread-safe: call it from one thread. Call :meth:`close` at the end; it flushes and
    ends the file (an .rrd cut short, e.g. by SIGKILL, still reads up to its last flush).
    """

    def __init__(self, stream: rr.RecordingStream, save_path: Path | None = None, *,
                 segment_bytes: int | None = None, connect_url: str | None = None,
                 blueprint: rrb.Blueprint | None = None, recording_name: str | None = None,
                 recording_id: str | None = None, index: bool = WRITE_FOOTER) -> None:
        self.stream = stream
        self.save_path = save_path
        self.segment_paths: list[Path] = [save_path] if save_path is not None else []
        self.segment_bytes = segment_bytes
        self._connect_url = connect_url
        self._blueprint = blueprint
        self._recording_name = recording_name
        self._recording_id = recording_id
        self._index = index
        self.counts: dict[str, int] = {
            "scene": 0, "plan": 0, "plan_unplaced": 0, "camera": 0, "decision": 0, "episode": 0,
        }
        self._closed = False
        #: how often the owner should call :meth:`flush` (see BATCH_FLUSH_S)
        self.flush_every_s = LIVE_FLUSH_EVERY_S if connect_url is not None else FILE_FLUSH_EVERY_S
        self._last_time: tuple[int, float, float] | None = None  # (step, sim_time_s, dt_s)
        self._episodes = EpisodeTracker()  # of the scenes logged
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
        index: bool = WRITE_FOOTER,
    ) -> Recorder:
        """A recorder streaming to any of: an .rrd file, a running viewer, a spawned viewer.

        ``connect_url``: a viewer's gRPC proxy URL (e.g. :data:`DEFAULT_GRPC_URL`).
        ``spawn``: start a ``rerun`` viewer on ``viewer_port`` and stream to it.
        ``segment_mb``: once the file holds this much, the recording goes on in the next segment
        (:meth:`maybe_rotate`); ``None`` or 0: one file however long the run.
        ``index``: end each file with rerun's chunk index (memory grows with it, see
        :data:`WRITE_FOOTER`).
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
            recording_id=recording_id, index=index,
        )
        recorder.stream = recorder._new_stream(path)
        return recorder

    def _new_stream(self, path: Path | None) -> rr.RecordingStream:
        """A stream of this recording (same id: the viewer joins the segments) to ``path`` and
        the viewer, if any."""
        batcher = None
        if self._connect_url is None:  # file only: few, bounded chunks (see BATCH_FLUSH_S)
            batcher = rr.ChunkBatcherConfig(
                flush_tick=datetime.timedelta(seconds=BATCH_FLUSH_S), flush_num_bytes=BATCH_FLUSH_BYTES,
                flush_num_rows=BATCH_FLUSH_ROWS,
            )
        stream = rr.RecordingStream(APPLICATION_ID, recording_id=self._recording_id or uuid.uuid4(),
                                    batcher_config=batcher)
        sinks: list[object] = []
        try:
            if path is not None:
                sinks.append(rr.FileSink(str(path), write_footer=self._index))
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

        For file size only: memory is held flat by the batching (BATCH_FLUSH_ROWS) and the file
        without an index (WRITE_FOOTER), and each new stream costs memory that rerun 0.41
        keeps (docs/design/bus.md, "The recorder's memory"). Segments are ``recording.rrd``, ``recording.1.rrd``, … with one recording id,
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
        if self._episodes.is_new(scene):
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
        """Flush and close every sink (ends the .rrd file), then end each file without an index
        with one (:func:`add_index`). Idempotent."""
        if self._closed:
            return
        self._closed = True
        self.flush()
        self.stream.disconnect()
        if not self._index:
            for path in self.segment_paths:
                if path.is_file() and path.stat().st_size > 0:
                    add_index(path)

    def __enter__(self) -> Recorder:
        return self

    def __exit__(self, *_exc: object) -> None:
        self.close()
