"""The viz: Recorder logic against a real .rrd file, and the service as a real process.

Recordings are read back with ``rerun.chunk.RrdReader`` (rerun 0.41). The service test
starts ``python -m services.viz.service`` with ``subprocess`` (never fork after
``zenoh.open``) and talks to it over loopback zenoh.
"""

from __future__ import annotations

import collections
import math
import os
import signal
import subprocess
import sys
import threading
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import pytest
from rerun.chunk import RrdReader
from rerun_bindings import check_for_rrd_footer

from services.common import bus as busmod
from services.common.bus import open_session
from services.common.keyexprs import Topic
from services.common.contract.scene import AgentState, EgoState, EpisodeSummary, LaneGeometry, SceneState
from services.common.weights import Adjustment, base_weights
from services.common.contract.camera import CameraFrame
from services.common.contract.plan import PlanMessage
from services.common.contract.style import StyleDecision
from services.viz import blueprint as bp
from services.viz import formatters as fmt
from services.viz import recording as rec
from services.viz.recording import Pose2D, Recorder, RecorderError
from services.launch.processes import GRACE_S
from services.viz.segments import INDEX_AT_CLOSE_TIMEOUT_S, segment_files
from services.viz.service import PoseBook
from tests.conftest import free_endpoint, wait_until

REPO = Path(__file__).resolve().parents[1]
VEHICLE = "t"
COST_TERMS = ("c_coll", "c_dis", "c_dev", "c_speed", "c_lat", "c_lon", "c_cent", "C_total")


# ----------------------------------------------------------------------- sample messages
def make_scene(step: int, n_agents: int = 2) -> SceneState:
    x = 10.0 + 2.5 * step
    return SceneState(
        scenario="highway-v0", seed=1001, episode_id="test", step=step, sim_time_s=step * 0.1, dt_s=0.1,
        ego=EgoState(x_m=x, y_m=4.0, heading_rad=0.1, speed_mps=25.0),
        agents=[
            AgentState(id=i + 1, x_m=x + 20.0 * (i + 1), y_m=4.0 * (i % 2), heading_rad=0.0,
                       speed_mps=22.0, vx_mps=22.0, vy_mps=0.0)
            for i in range(n_agents)
        ],
        lanes=[
            LaneGeometry.from_points(id=f"0>1#{k}", points=[(0.0, 4.0 * k), (200.0, 4.0 * k)],
                         width_m=4.0, speed_limit_mps=30.0)
            for k in range(2)
        ],
        ego_lane=1, target_x_m=x + 100.0, target_y_m=4.0, speed_min_mps=20.0,
        speed_max_mps=30.0, crashed=step >= 4,
    )


def make_plan(step: int, selected: int = 1) -> PlanMessage:
    candidates = [[(2.5 * (t + 1), 0.5 * k * (t + 1)) for t in range(6)] for k in (-1, 0, 1)]
    costs = {term: [0.1 * k for k in range(3)] for term in COST_TERMS}
    costs["C_total"] = [3.0, 1.0, 9.0]
    return PlanMessage(
        step=step, sim_time_s=step * 0.1, candidates=candidates, costs=costs, selected=selected,
        weights=base_weights(), style="aggressive", cycle_latency_ms=12.5 + step, planner="fts",
    )


def make_jpeg(width: int = 32, height: int = 24) -> bytes:
    image = np.zeros((height, width, 3), dtype=np.uint8)
    image[:, : width // 2] = (0, 128, 255)
    ok, buf = cv2.imencode(".jpg", image)
    assert ok
    return buf.tobytes()


def make_decision(seq: int, accepted: bool, sim_time_s: float = 0.3) -> StyleDecision:
    return StyleDecision(
        seq=seq, sim_time_s=sim_time_s, style="conservative",
        adjustments=[Adjustment(weight="w_lon", level="III", factor=0.5)] if accepted else [],
        rationale="dense traffic ahead", backend="mock", model="mock-1", prompt_hash="ab12cd",
        latency_s=0.8, raw_answer='{"style": "conservative"}', question="How should I drive?",
        accepted=accepted, rejection_reason="" if accepted else "factor out of range",
    )


EPISODE = EpisodeSummary(scenario="highway-v0", seed=1001, steps=5, sim_time_s=0.5,
                         crashed=True, offroad=False, deadline_misses=0, reason="crashed")


# ------------------------------------------------------------------------ reading back
def read_rows(path: Path) -> dict[str, list[dict[str, Any]]]:
    """Temporal rows per entity path (no leading slash), ordered by ``step``."""
    rows: dict[str, list[dict[str, Any]]] = collections.defaultdict(list)
    for chunk in RrdReader(path).stream():
        if chunk.is_static:
            continue
        assert {"sim_time", "step"} <= set(chunk.timeline_names), chunk.entity_path
        rows[chunk.entity_path.lstrip("/")].extend(chunk.to_record_batch().to_pylist())
    for entity_rows in rows.values():
        entity_rows.sort(key=lambda r: r["step"])
    return dict(rows)


def column(row: dict[str, Any], suffix: str) -> Any:
    (name,) = [k for k in row if k.endswith(":" + suffix)]
    return row[name]


# -------------------------------------------------------------------------- pure logic
def test_candidates_to_world_rotates_then_translates() -> None:
    pose = Pose2D(10.0, 5.0, math.pi / 2)
    world = fmt.candidates_to_world([[(1.0, 0.0), (2.0, 1.0)]], pose)
    assert world.shape == (1, 3, 2)
    np.testing.assert_allclose(world[0], [[10.0, 5.0], [10.0, 6.0], [9.0, 7.0]], atol=1e-9)


def test_cost_colors_green_low_red_high() -> None:
    colors = fmt.cost_colors([3.0, 1.0, 9.0])
    assert colors.shape == (3, 4) and colors.dtype == np.uint8
    low, high = colors[1], colors[2]
    assert low[1] > 150 and low[0] == 0  # green
    assert high[0] == 255 and high[1] == 0  # red
    assert (fmt.cost_colors([2.0, 2.0])[:, 0] == 0).all()  # all equal: all green


def test_box_outlines_are_closed_and_oriented() -> None:
    outline = fmt.box_outlines(np.array([[0.0, 0.0]]), np.array([math.pi / 2]),
                               np.array([4.0]), np.array([2.0]))
    assert outline.shape == (1, 5, 2)
    np.testing.assert_allclose(outline[0, 0], outline[0, -1])
    assert np.abs(outline[0, :, 1]).max() == pytest.approx(2.0)  # length along y now


def test_pose_book_matches_step_and_falls_back_to_latest() -> None:
    book = PoseBook(size=3)
    assert book.pose_for(0) is None
    for step in range(5):
        book.add(make_scene(step))
    assert book.pose_for(3) == Pose2D.of_scene(make_scene(3))
    assert book.pose_for(0) == Pose2D.of_scene(make_scene(4))  # evicted: newest pose
    assert book.misses == 1
    book.add(make_scene(0))  # new episode
    assert book.pose_for(4) == Pose2D.of_scene(make_scene(0)) and book.misses == 2


def test_recorder_needs_a_sink() -> None:
    with pytest.raises(RecorderError, match="nothing to record to"):
        Recorder.open()


@pytest.mark.parametrize("module", ["services.viz.recording", "services.viz.blueprint"])
@pytest.mark.slow  # a child interpreter per module
def test_rerun_allocator_purges_freed_memory_at_once(module: str) -> None:
    """mimalloc (rerun's allocator) reads its purge delay when rerun loads: whichever viz module
    loads rerun first, the delay is already 0 (freed pages go back to the OS at once)."""
    env = {k: v for k, v in os.environ.items() if not k.startswith("MIMALLOC_")}
    env["MIMALLOC_VERBOSE"] = "1"  # mimalloc prints its options when it starts
    code = f"import {module}, rerun; rerun.RecordingStream('t').log('x', rerun.Scalars(1.0))"
    out = subprocess.run([sys.executable, "-c", code], cwd=REPO, env=env, capture_output=True,
                         text=True, timeout=120)
    assert out.returncode == 0, out.stderr[-2000:]
    assert "option 'purge_delay': 0 " in out.stderr, out.stderr[-2000:]


# --------------------------------------------------------------------------- recorder
def test_a_recording_to_a_file_is_written_in_few_bounded_chunks(tmp_path: Path) -> None:
    """To a file, chunks are cut every BATCH_FLUSH_S at most, so ~1 s of logging (90 steps, 10 ms
    apart) is one chunk per entity; and a batch holds at most BATCH_FLUSH_ROWS rows of an entity (~1 kB
    a row while it waits), however fast the steps come: a burst is cut into full chunks. The
    file is written without an index (rerun 0.41 would keep ~2.2 kB a chunk in memory for it
    until the end) and gets it once closed (``rerun rrd optimize``: ``rerun rrd verify`` passes)."""
    path = tmp_path / "rec.rrd"
    with Recorder.open(save_path=path) as recorder:
        assert recorder.flush_every_s == rec.BATCH_FLUSH_S >= 10.0
        for step in range(rec.BATCH_FLUSH_ROWS - 10):  # fewer rows than a batch holds: only time could cut
            scene = make_scene(step, n_agents=8)
            recorder.log_scene(scene)
            recorder.log_plan(make_plan(step), Pose2D.of_scene(scene))
            time.sleep(0.01)  # spread out: a short flush tick (rerun's default) would cut many chunks
    chunks = collections.Counter(c.entity_path for c in RrdReader(path).stream() if not c.is_static)
    assert len(chunks) >= 10 and max(chunks.values()) == 1, chunks
    assert segment_files(path) == [path]  # one file: rotation is off by default
    assert check_for_rrd_footer(path)  # added at close
    indexed = tmp_path / "indexed.rrd"
    with Recorder.open(save_path=indexed, index=True) as recorder:  # comdrive viz --index
        recorder.log_scene(make_scene(0))
    assert check_for_rrd_footer(indexed)

    burst = tmp_path / "burst.rrd"
    n_steps = 3 * rec.BATCH_FLUSH_ROWS + 10
    with Recorder.open(save_path=burst) as recorder:
        for step in range(n_steps):  # as fast as it goes: well under BATCH_FLUSH_S
            recorder.log_scene(make_scene(step, n_agents=8))
    rows = collections.defaultdict(list)
    for chunk in RrdReader(burst).stream():
        if not chunk.is_static:
            rows[chunk.entity_path].append(chunk.num_rows)
    assert rows["/" + bp.SPEED] == [rec.BATCH_FLUSH_ROWS] * 3 + [10], rows


def test_recorder_rolls_over_to_segments_of_one_recording(tmp_path: Path) -> None:
    path = tmp_path / "rec.rrd"
    with Recorder.open(save_path=path, segment_mb=0.02) as recorder:
        for step in range(60):
            scene = make_scene(step, n_agents=8)
            recorder.log_scene(scene)
            recorder.log_plan(make_plan(step), Pose2D.of_scene(scene))
            if step % 10 == 9:
                recorder.flush()
                recorder.maybe_rotate()
    segments = segment_files(path)
    assert segments == recorder.segment_paths and len(segments) >= 3
    assert segments[1] == tmp_path / "rec.1.rrd"
    steps = []
    for segment in segments:  # every segment is a complete, readable .rrd
        steps += [r["step"] for r in read_rows(segment).get(bp.SPEED, [])]
    assert sorted(steps) == list(range(60))  # nothing lost, nothing twice
    assert recorder.recorded_bytes() == sum(p.stat().st_size for p in segments)
    # 0 / None: one file however much is written
    single = tmp_path / "one.rrd"
    with Recorder.open(save_path=single, segment_mb=0) as recorder:
        for step in range(60):
            recorder.log_scene(make_scene(step, n_agents=8))
        recorder.flush()
        assert not recorder.maybe_rotate()
    assert segment_files(single) == [single]
    with pytest.raises(RecorderError, match="segment size"):
        Recorder.open(save_path=single, segment_mb=-1)


def test_recorder_writes_expected_entities(tmp_path: Path) -> None:
    path = tmp_path / "sub" / "rec.rrd"
    jpeg = make_jpeg()
    with Recorder.open(save_path=path) as recorder:
        scenes = [make_scene(3), make_scene(4)]
        for scene in scenes:
            recorder.log_scene(scene)
        recorder.log_plan(make_plan(3), Pose2D.of_scene(scenes[0]))
        recorder.log_plan(make_plan(4), None)  # no pose: time series only
        recorder.log_camera(CameraFrame(step=3, sim_time_s=0.3, jpeg=jpeg, width=32, height=24))
        recorder.log_decision(make_decision(1, accepted=True, sim_time_s=0.5))
        recorder.log_decision(make_decision(2, accepted=False, sim_time_s=0.5))
        recorder.log_episode(EPISODE)
        assert recorder.counts == {"scene": 2, "plan": 2, "plan_unplaced": 1, "camera": 1,
                                   "decision": 2, "episode": 1}

    assert len(RrdReader(path).blueprints()) == 1
    rows = read_rows(path)
    expected = bp.entity_paths_for(base_weights(), COST_TERMS)
    assert expected <= set(rows), sorted(expected - set(rows))
    assert len([p for p in rows if p.startswith("metrics/weights/")]) == 7

    # world: one row per scene; 2 agents, 2 lane centrelines, 4 lane edges per row
    assert [len(column(r, "strips")) for r in rows[bp.AGENTS]] == [2, 2]
    assert [len(column(r, "strips")) for r in rows[bp.LANE_CENTERLINES]] == [2, 2]
    assert [len(column(r, "strips")) for r in rows[bp.LANE_EDGES]] == [4, 4]
    assert [len(column(r, "strips")) for r in rows[bp.EGO]] == [1, 1]
    assert all(len(strip) == 5 for strip in column(rows[bp.AGENTS][0], "strips"))
    assert len(rows[bp.TARGET]) == 2 and len(rows[bp.SPEED]) == 2

    # plan: the placed one only; 3 candidates of 6 waypoints + the ego's position
    (cand_row,) = rows[bp.CANDIDATES]
    strips = column(cand_row, "strips")
    assert len(strips) == 3 and all(len(s) == 7 for s in strips)
    assert len(column(cand_row, "colors")) == 3
    (sel_row,) = rows[bp.SELECTED]
    want = fmt.candidates_to_world(make_plan(3).candidates, Pose2D.of_scene(scenes[0]))[1]
    np.testing.assert_allclose(np.array(column(sel_row, "strips")[0]), want, atol=1e-4)
    assert column(sel_row, "radii")[0] > column(cand_row, "radii")[0]  # wider
    assert len(column(rows[bp.WAYPOINTS][0], "positions")) == 6

    # time series: both plans, selected candidate's costs
    assert [column(r, "scalars")[0] for r in rows[f"{bp.COST_PREFIX}/C_total"]] == [1.0, 1.0]
    assert [column(r, "scalars")[0] for r in rows[bp.CYCLE_LATENCY]] == [15.5, 16.5]
    assert [column(r, "scalars")[0] for r in rows[bp.STYLE_SCALAR]] == [1.0, 1.0]
    assert column(rows[f"{bp.WEIGHTS_PREFIX}/w_coll"][0], "scalars") == [5.0]

    # camera, style, episode
    (cam_row,) = rows[bp.CAMERA]
    assert bytes(column(cam_row, "blob")[0]) == jpeg
    style_rows = rows[bp.STYLE_LOG]
    assert len(style_rows) == 2
    texts = [column(r, "text")[0] for r in style_rows]
    assert "accepted: conservative" in texts[0] and "How should I drive?" in texts[0]
    assert "REJECTED: factor out of range" in texts[1]
    assert [column(r, "level")[0] for r in style_rows] == ["INFO", "WARN"]
    assert style_rows[0]["step"] == 5  # estimated from the last scene (step 4 at 0.4 s)
    assert len(rows[bp.STYLE_CURRENT]) == 2
    episode_texts = [column(r, "text")[0] for r in rows[bp.EPISODE_LOG]]
    assert len(episode_texts) == 2  # crash onset (step 4) + the summary
    assert episode_texts[0].startswith("crashed at step 4") and "episode end" in episode_texts[1]


# ---------------------------------------------------------------------------- service
class Child:
    """The viz service as a subprocess; stderr is collected by a reader thread."""

    def __init__(self, args: list[str]) -> None:
        env = dict(os.environ, PYTHONPATH=str(REPO))
        env.pop(busmod.ENV_CONFIG, None)
        self.proc = subprocess.Popen(
            [sys.executable, "-m", "services.viz.service", *args], cwd=REPO, env=env, text=True,
            stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE,
        )
        self.lines: list[str] = []
        self._cond = threading.Condition()
        self._reader = threading.Thread(target=self._read, daemon=True)
        self._reader.start()

    def _read(self) -> None:
        assert self.proc.stderr is not None
        for line in self.proc.stderr:
            with self._cond:
                self.lines.append(line.rstrip())
                self._cond.notify_all()

    def wait_line(self, text: str, timeout_s: float) -> bool:
        with self._cond:
            return self._cond.wait_for(lambda: any(text in ln for ln in self.lines), timeout_s)

    @property
    def log(self) -> str:
        with self._cond:
            return "\n".join(self.lines)


@pytest.fixture
def children() -> Iterator[list[Child]]:
    procs: list[Child] = []
    yield procs
    for child in procs:
        if child.proc.poll() is None:
            child.proc.kill()
            child.proc.wait(timeout=5)


@pytest.mark.parametrize("stop_by", ["sigterm", "episode_end"])
@pytest.mark.slow  # the viz service as a process
def test_service_records_the_bus(tmp_path: Path, children: list[Child], stop_by: str) -> None:
    endpoint = free_endpoint()
    path = tmp_path / "viz.rrd"
    args = ["--save", str(path), "--vehicle", VEHICLE, "--zenoh-connect", endpoint]
    if stop_by == "episode_end":
        args.append("--exit-on-episode-end")
    with open_session(listen=endpoint, connect=[], vehicle=VEHICLE) as bus:
        child = Child(args)
        children.append(child)
        missing = bus.wait_alive(["viz"], 20.0)
        assert not missing, child.log
        assert child.wait_line("recording to", 1.0), child.log
        pubs = {
            name: bus.publisher(bus.topic_key(name), msg_type=msg_type)
            for name, msg_type in [("sim/scene", SceneState), ("planner/plan", PlanMessage),
                                   ("sim/camera", CameraFrame), ("style/decision", StyleDecision),
                                   ("sim/episode", EpisodeSummary)]
        }
        assert wait_until(lambda: all(p.matched for p in pubs.values())), child.log
        for step in range(5):
            assert pubs["sim/scene"].put(make_scene(step))
            assert pubs["planner/plan"].put(make_plan(step))
        assert pubs["sim/camera"].put(
            CameraFrame(step=2, sim_time_s=0.2, jpeg=make_jpeg(), width=32, height=24))
        assert pubs["style/decision"].put(make_decision(1, accepted=True))
        assert pubs["sim/episode"].put(EPISODE)
        # messages of one session arrive in order: once the episode is logged, all are
        assert child.wait_line("episode ended", 10.0), child.log
        if stop_by == "sigterm":
            child.proc.send_signal(signal.SIGTERM)
        try:  # as long as `comdrive up` gives the viz to stop: it indexes its file on the way out
            assert child.proc.wait(timeout=GRACE_S + INDEX_AT_CLOSE_TIMEOUT_S) == 0, child.log
        except subprocess.TimeoutExpired:
            pytest.fail(f"the viz did not stop within {GRACE_S + INDEX_AT_CLOSE_TIMEOUT_S:.0f} s:\n{child.log}")
    assert child.wait_line("recording saved", 2.0), child.log
    import rerun_cli  # the recording a stopped viz leaves passes rerun's own check (SIGTERM too)

    verify = subprocess.run([str(Path(rerun_cli.__file__).parent / "rerun"), "rrd", "verify", str(path)],
                            capture_output=True, text=True, timeout=60)
    assert verify.returncode == 0, verify.stdout[-500:] + verify.stderr[-500:]

    rows = read_rows(path)
    expected = bp.entity_paths_for(base_weights(), COST_TERMS)
    assert expected <= set(rows), sorted(expected - set(rows))
    assert len(rows[bp.EGO]) == 5 and len(rows[bp.CANDIDATES]) == 5
    assert all(len(column(r, "strips")) == 3 for r in rows[bp.CANDIDATES])
    assert len(rows[bp.CAMERA]) == 1 and len(rows[bp.STYLE_LOG]) == 1
    # each plan placed with its own scene's pose (the ego moves 2.5 m per step)
    for r in rows[bp.SELECTED]:
        start = column(r, "strips")[0][0]
        assert start[0] == pytest.approx(10.0 + 2.5 * r["step"], abs=1e-4)


class _FakeQueue:
    def __init__(self) -> None:
        self.items: list[Any] = []

    def drain(self) -> list[Any]:
        items, self.items = self.items, []
        return items


class _FakeBus:
    """Just enough of ``Bus`` for :class:`VizService` without zenoh."""

    def __init__(self) -> None:
        self.queues: dict[str, _FakeQueue] = {}

    def topic_key(self, name: str) -> str:
        return name

    def queue(self, topic: Topic, maxsize: int = 64) -> _FakeQueue:
        return self.queues.setdefault(topic.name, _FakeQueue())

    def dropped(self) -> dict[str, dict[str, int]]:
        return {}


class _FakeRecorder:
    def __init__(self) -> None:
        self.plans: list[tuple[int, Pose2D | None]] = []
        self.counts: dict[str, int] = {}

    def log_scene(self, _scene: SceneState) -> None:
        pass

    def log_plan(self, plan: PlanMessage, pose: Pose2D | None) -> None:
        self.plans.append((plan.step, pose))


def test_service_holds_a_plan_one_round_for_its_scene() -> None:
    from services.viz.service import VizService

    bus, recorder = _FakeBus(), _FakeRecorder()
    service = VizService(bus, recorder)  # type: ignore[arg-type]
    scenes, plans = bus.queues["sim/scene"], bus.queues["planner/plan"]
    scenes.items, plans.items = [make_scene(0)], [make_plan(0), make_plan(1)]
    service.drain_once()  # plan 1 is ahead of every scene: held
    assert recorder.plans == [(0, Pose2D.of_scene(make_scene(0)))]
    scenes.items = [make_scene(1)]
    service.drain_once()  # its scene came: placed with its own pose
    assert recorder.plans[-1] == (1, Pose2D.of_scene(make_scene(1)))
    plans.items = [make_plan(2)]
    service.drain_once()  # held again; its scene never comes
    service.drain_once()
    assert recorder.plans[-1] == (2, Pose2D.of_scene(make_scene(1))) and service.poses.misses == 1
    plans.items = [make_plan(3)]
    service.drain_once(final=True)  # stopping: nothing is held
    assert recorder.plans[-1][0] == 3
