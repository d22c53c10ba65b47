"""Shared test helpers: waiting on a condition, free loopback ports, a pair of buses, tiny
JPEGs, scene builders (a straight road, cars on it, a :class:`SceneState`, a scorer context)
and a tiny trained diffusion checkpoint.

Plain functions are imported (``from tests.conftest import wait_until``); fixtures are found by
pytest. Helpers about processes (starting, signalling, cleaning up) are in ``tests/procs.py``.
"""

from __future__ import annotations

import contextlib
import math
import os
import socket
import time
from collections.abc import Callable, Iterator, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from services.common.contract.scene import AgentState, EgoState, LaneGeometry, SceneState

# highway-env's pygame renderer wants an XDG runtime dir; never set SDL_VIDEODRIVER=dummy
# (every frame would come back as one flat colour).
os.environ.setdefault("XDG_RUNTIME_DIR", f"/tmp/comdrive-xdg-{os.getuid()}")
Path(os.environ["XDG_RUNTIME_DIR"]).mkdir(mode=0o700, exist_ok=True)


# ------------------------------------------------------------------------------ waiting
def wait_until(pred: Callable[[], Any], timeout_s: float = 5.0, what: str | None = None,
               poll_s: float = 0.01) -> bool:
    """Poll ``pred`` every ``poll_s`` until it is truthy or ``timeout_s`` has passed.

    Returns whether it became true (checked once more at the deadline); with ``what`` given,
    a timeout raises ``AssertionError("timed out after N s waiting for <what>")`` instead.
    """
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if pred():
            return True
        time.sleep(poll_s)
    if pred():
        return True
    if what is not None:
        raise AssertionError(f"timed out after {timeout_s:.0f} s waiting for {what}")
    return False


#: The control deadline of a lockstep run that must equal the in-process one (``comdrive sim
#: --deadline-s``, wall s): no machine's speed reaches it, so a slow cycle on a loaded machine waits
#: instead of the sim holding the last control (which would change the trajectory).
LOCKSTEP_DEADLINE_S = 30.0


# -------------------------------------------------------------------------- loopback ports
def free_port() -> int:
    """A TCP port on 127.0.0.1 that nobody listened on a moment ago."""
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def free_endpoint() -> str:
    """A zenoh endpoint ``tcp/127.0.0.1:<free port>``."""
    return f"tcp/127.0.0.1:{free_port()}"


@pytest.fixture
def endpoint() -> str:
    """A free loopback zenoh endpoint for this test."""
    return free_endpoint()


@contextlib.contextmanager
def bus_pair(endpoint: str, vehicle: str) -> Iterator[tuple[Any, Any]]:
    """(a bus listening on ``endpoint``, a bus connected to it), both of ``vehicle``; closed after."""
    from services.common.bus import open_session

    with open_session(listen=endpoint, connect=[], vehicle=vehicle) as a:
        with open_session(connect=[endpoint], vehicle=vehicle) as b:
            yield a, b


# ---------------------------------------------------------------------------------- JPEGs
def tiny_jpeg(width: int = 16, height: int = 12, grey: int = 128) -> bytes:
    """A flat grey ``width`` x ``height`` JPEG."""
    import cv2

    ok, buf = cv2.imencode(".jpg", np.full((height, width, 3), grey, np.uint8))
    assert ok
    return buf.tobytes()


def jpeg_claiming(jpeg: bytes, width: int, height: int) -> bytes:
    """``jpeg`` whose frame header claims ``width`` x ``height`` (a decompression bomb)."""
    data = bytearray(jpeg)
    i = 2
    while data[i + 1] not in (0xC0, 0xC1, 0xC2):
        i += 2 + int.from_bytes(data[i + 2 : i + 4], "big")
    data[i + 5 : i + 9] = height.to_bytes(2, "big") + width.to_bytes(2, "big")
    return bytes(data)


# ---------------------------------------------------------------------------- scene builders
def straight_lanes(n: int = 3, width_m: float = 4.0, x0_m: float = 0.0, x1_m: float = 500.0,
                   prefix: str = "0>1#", speed_limit_mps: float = 30.0) -> list[LaneGeometry]:
    """``n`` straight lanes along +x, lane ``i`` centred at y = i * ``width_m``, ids ``prefix + i``."""
    return [LaneGeometry.from_points(id=f"{prefix}{i}", points=[(x0_m, i * width_m), (x1_m, i * width_m)],
                         width_m=width_m, speed_limit_mps=speed_limit_mps)
            for i in range(n)]


def agent(id_: int, x_m: float, y_m: float = 0.0, speed_mps: float = 20.0,
          heading_rad: float = 0.0, **fields: Any) -> AgentState:
    """A car at (x, y) driving along ``heading_rad`` at ``speed_mps`` (velocity to match; along
    +x exactly (speed, 0.0), never -0.0)."""
    vx, vy = ((speed_mps * math.cos(heading_rad), speed_mps * math.sin(heading_rad))
              if heading_rad else (speed_mps, 0.0))
    return AgentState(id=id_, x_m=x_m, y_m=y_m, heading_rad=heading_rad, speed_mps=speed_mps,
                      vx_mps=vx, vy_mps=vy, **fields)


def make_scene(ego: EgoState | None = None, agents: Sequence[AgentState] = (),
          lanes: Sequence[LaneGeometry] | None = None, step: int = 0, **fields: Any) -> SceneState:
    """A :class:`SceneState` with test defaults: highway-v0, seed 1, 10 Hz (``sim_time_s`` =
    ``step`` / 10), the ego at the origin at 20 m/s on lane 0 of one straight lane, target
    200 m ahead in its lane, speed band 20-30 m/s. ``fields`` override any other field."""
    ego = ego if ego is not None else EgoState(x_m=0.0, y_m=0.0, heading_rad=0.0, speed_mps=20.0)
    values: dict[str, Any] = dict(
        scenario="highway-v0", seed=1, episode_id="test", sim_time_s=step / 10, dt_s=0.1, ego_lane=0,
        target_x_m=ego.x_m + 200.0, target_y_m=ego.y_m, speed_min_mps=20.0, speed_max_mps=30.0)
    values.update(fields)
    return SceneState(step=step, ego=ego, agents=list(agents),
                      lanes=list(lanes) if lanes is not None else straight_lanes(1), **values)


# ----------------------------------------------------------------- plans and scorer contexts
DT_S = 0.5
T_S = DT_S * np.arange(1, 7)  # (6,) plan times, s


def straight(speed: float, accel: float = 0.0, y: float = 0.0) -> np.ndarray:
    """A straight plan along +x from the origin, (6, 2) ego frame, metres."""
    x = speed * T_S + 0.5 * accel * T_S**2
    return np.stack([x, np.full_like(x, y)], axis=-1)


def road_ctx(agents=(), lanes=(-4.0, 0.0, 4.0), target=(90.0, 0.0), ego_speed=0.0):
    """A scorer context: a straight road of lanes centred at the given y, the ego at the origin
    heading +x; agents (x, y, vx) keep their lanes at constant speed."""
    from services.planner import context
    from services.planner import scorer

    xs = np.linspace(-50, 200, 60)
    lane_lines = [np.stack([xs, np.full_like(xs, y)], -1) for y in lanes]
    fut, head, length, width = [], [], [], []
    for x, y, vx in agents:
        fut.append(np.stack([x + vx * T_S, np.full_like(T_S, y)], -1))
        head.append(0.0)
        length.append(5.0)
        width.append(2.0)
    return context.ScoringContext(
        target=np.array(target),
        reference=lane_lines[list(lanes).index(0.0)] if 0.0 in lanes else lane_lines[0],
        lanes=lane_lines,
        lane_half_widths=np.full(len(lanes), 2.0),
        agents_future=np.array(fut).reshape(-1, 6, 2),
        agents_heading=np.array(head),
        agents_length=np.array(length),
        agents_width=np.array(width),
        speed_min_mps=20.0,
        speed_max_mps=30.0,
        agents_pos=np.array([(x, y) for x, y, _ in agents], dtype=float).reshape(-1, 2),
        agents_vel=np.array([(vx, 0.0) for _, _, vx in agents], dtype=float).reshape(-1, 2),
        ego_speed_mps=ego_speed,
    )


# ------------------------------------------------------------- a tiny diffusion checkpoint
def synthetic_data(n: int, seed: int, spec=None) -> dict[str, np.ndarray]:
    """Dataset-format arrays (``FeatureSpec`` shapes, ``spec`` or the default): straight plans
    at the speed in ``kinematics``."""
    from services.planner.diffusion.features import FeatureSpec

    spec = spec if spec is not None else FeatureSpec()
    rng = np.random.default_rng(seed)
    out = {k: rng.normal(size=(n, *s)).astype(np.float32) for k, s in spec.shapes().items()}
    out["agents"][..., 8] = rng.random((n, spec.n_agents)) < 0.5
    out["history_mask"][:] = 1.0
    speed = rng.uniform(15, 30, n).astype(np.float32)
    out["kinematics"][:, 0] = speed
    t = 0.5 * np.arange(1, 7)
    out["target"] = np.stack([speed[:, None] * t, rng.normal(0, 0.3, (n, 6))], -1).astype(np.float32)
    out["agents_future"] = np.zeros((n, spec.n_agents, 6, 2), np.float32)
    out["agents_future_mask"] = np.zeros((n, spec.n_agents, 6), bool)
    out["seed"] = np.full(n, seed, np.int64)
    out["step"] = np.arange(n, dtype=np.int64)
    return out


def train_tiny_checkpoint(path, epochs: int = 2) -> None:
    """A tiny trained checkpoint at ``path`` (a couple of seconds on one thread)."""
    from services.planner.diffusion.checkpoint import save_checkpoint
    from services.planner.diffusion.config import PlannerConfig
    from services.planner.diffusion.train import TrainConfig, train

    tiny = PlannerConfig(down_dims=(16, 32), time_embed_dim=32, agent_embed_dim=16, attn_heads=2,
                         scene_dim=32, history_dim=16, kinematics_dim=16)
    model, metrics = train(synthetic_data(128, 0), tiny, TrainConfig(epochs=epochs, batch_size=64),
                           progress=False)
    save_checkpoint(path, model, data_hash="synthetic", metrics=metrics)


# ------------------------------------------------------------------------------- fixtures
@pytest.fixture
def one_torch_thread():
    """Run the test on one torch thread (the CI machine has two cores for everything)."""
    import torch

    prev = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(prev)
