"""A closed recording passes `rerun rrd verify` (services/viz/recording.py: the index is added at
close by rerun's own `rrd optimize`; the viz writes without it to keep its memory flat)."""

from __future__ import annotations

import subprocess
from pathlib import Path

import rerun_cli

from services.viz.recording import Pose2D, Recorder
from tests.test_viz import make_plan, make_scene

RERUN = Path(rerun_cli.__file__).parent / "rerun"


def verify(path: Path) -> subprocess.CompletedProcess:
    return subprocess.run([str(RERUN), "rrd", "verify", str(path)], capture_output=True, text=True, timeout=60)


def test_a_closed_recording_and_each_of_its_segments_verify(tmp_path: Path) -> None:
    path = tmp_path / "rec.rrd"
    with Recorder.open(save_path=path, segment_mb=0.02) as recorder:
        for step in range(60):
            scene = make_scene(step, n_agents=8)
            recorder.log_scene(scene)
            recorder.log_plan(make_plan(step), Pose2D.of_scene(scene))
            recorder.maybe_rotate()
        segments = list(recorder.segment_paths)
    assert len(segments) > 1
    for segment in segments:
        done = verify(segment)
        assert done.returncode == 0, (segment, done.stdout[-500:], done.stderr[-500:])
    assert not list(tmp_path.glob(".*.tmp"))  # no temporary file left behind
