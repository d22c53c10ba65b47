"""``--executor ray``: the same reports as a process pool (services/common/executors.py).

The slow tests run a local Ray of 2 CPUs without a dashboard: eval and collect let the command
start its own (``--workers 2``) and stop it, prompts eval gets one the test started; each
``finally`` stops the Ray of this process should a command have failed before its clean-up.
"""

from __future__ import annotations

import json
import socket
import sys
from pathlib import Path

import pytest

from services.cli import main
from services.common.executors import RAY_MISSING, ExecutorError, open_executor

REPO = Path(__file__).resolve().parents[1]


def _without_latency(value):
    """``value`` with every key naming a latency left out, at any depth."""
    if isinstance(value, dict):
        return {k: _without_latency(v) for k, v in value.items() if "latency" not in k}
    if isinstance(value, list):
        return [_without_latency(v) for v in value]
    return value


def _stop_ray() -> None:
    ray = sys.modules.get("ray")
    if ray is not None and ray.is_initialized():
        ray.shutdown()


def test_ray_missing_is_one_line_naming_the_extra(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setitem(sys.modules, "ray", None)  # `import ray` raises ImportError
    with pytest.raises(ExecutorError, match=r"pip install -e '\.\[cluster\]'"):
        open_executor("ray", 2, None, local=lambda n: None)
    with pytest.raises(SystemExit) as exc:
        main(["eval", "--planner", "expert", "--seeds", "1", "--executor", "ray"])
    assert str(exc.value) == f"comdrive eval: {RAY_MISSING}"


def test_ray_address_needs_the_ray_executor() -> None:
    with pytest.raises(ExecutorError, match="--ray-address needs --executor ray"):
        open_executor("local", 2, "auto", local=lambda n: None)


def test_an_address_where_no_cluster_answers_is_one_line() -> None:
    with socket.socket() as probe:  # a port nothing listens on once the probe is closed
        probe.bind(("127.0.0.1", 0))
        port = probe.getsockname()[1]
    with pytest.raises(ExecutorError, match=f"--ray-address 127.0.0.1:{port}: no Ray cluster answers there"):
        open_executor("ray", 2, f"127.0.0.1:{port}", local=lambda n: None)


def test_local_executor_is_serial_for_one_worker() -> None:
    assert open_executor("local", 1, None, local=lambda n: pytest.fail("no pool for one worker")) is None


@pytest.mark.slow
def test_eval_on_ray_equals_two_workers(tmp_path: Path) -> None:
    args = ["eval", "--planner", "expert,fts", "--scenario", "highway-4-2.0", "--seeds", "2", "--workers", "2"]
    try:
        assert main([*args, "--out", str(tmp_path / "pool.json")]) == 0
        assert main([*args, "--executor", "ray", "--out", str(tmp_path / "ray.json")]) == 0
    finally:
        _stop_ray()
    pool, ray = (json.loads((tmp_path / f"{name}.json").read_text())["runs"] for name in ("pool", "ray"))
    assert [len(r["per_episode"]) for r in ray] == [2, 2]
    assert _without_latency(ray) == _without_latency(pool)


@pytest.mark.slow
def test_collect_on_ray_equals_two_workers(tmp_path: Path) -> None:
    args = ["collect", "--scenarios", "highway-4-2.0", "--train", "2", "--val", "0", "--test", "0", "--workers", "2"]
    try:
        assert main([*args, "--out", str(tmp_path / "pool")]) == 0
        assert main([*args, "--executor", "ray", "--out", str(tmp_path / "ray")]) == 0
    finally:
        _stop_ray()
    pool, ray = (json.loads((tmp_path / name / "meta.json").read_text()) for name in ("pool", "ray"))
    assert ray == pool  # the arrays' sha256 among them


@pytest.mark.slow
def test_prompts_eval_on_ray_equals_serial(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    import ray

    monkeypatch.chdir(REPO)  # the report names template dirs relative to the working directory
    args = ["prompts", "eval", "--backend", "mock://", "--set", "fewshot_dataset/heldout"]
    try:
        assert main([*args, "--out", str(tmp_path / "serial.json")]) == 0
        # a Ray this process has joined: the command uses it and leaves it running
        ray.init(address="local", num_cpus=2, include_dashboard=False)
        assert main([*args, "--executor", "ray", "--out", str(tmp_path / "ray.json")]) == 0
        assert ray.is_initialized()
    finally:
        _stop_ray()
    serial, ray = (json.loads((tmp_path / f"{name}.json").read_text())["templates"] for name in ("serial", "ray"))
    assert next(iter(ray.values()))["n"] > 0
    assert _without_latency(ray) == _without_latency(serial)
