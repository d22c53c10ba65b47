"""`comdrive bench bus`: what the bus costs.

1. Hop latency: real SceneState messages (recorded from the sim) published by this process
   and received by a separate subscriber process over loopback zenoh; one-way latency from
   CLOCK_MONOTONIC (system-wide on Linux, so comparable across processes on one machine),
   carried in the message's ``sim_time_s``.
2. Stack vs in-process: the same seed and duration run through `comdrive up` (sim + FTS
   planner in lockstep, no style, no viz, no camera) and through the in-process runner; steps
   per second of each and the stack's time ratio.
"""

from __future__ import annotations

import argparse
import json
import socket
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import msgspec
import numpy as np

REPO = Path(__file__).resolve().parents[2]


def _free_endpoint() -> str:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return f"tcp/127.0.0.1:{s.getsockname()[1]}"


def _receiver(endpoint: str, count: int, out: str, vehicle: str) -> int:
    """Child process: receive ``count`` scenes, write one-way latencies (ms) to ``out``."""
    from services.common import bus as busmod
    from services.common.messages import SceneState

    bus = busmod.open_session(connect=[endpoint], vehicle=vehicle)
    latencies: list[float] = []

    def on_scene(scene: SceneState) -> None:
        latencies.append((time.monotonic() - scene.sim_time_s) * 1000.0)

    sub = bus.subscribe(bus.topic_key("sim/scene"), SceneState, on_scene, maxsize=count + 10)
    bus.declare_alive("planner")
    deadline = time.monotonic() + 120
    while len(latencies) < count and time.monotonic() < deadline:
        time.sleep(0.01)
    Path(out).write_text(json.dumps({"latencies_ms": latencies, "dropped": sub.dropped}))
    bus.close()
    return 0


def hop_latency(n: int = 2000, rate_hz: float = 200.0) -> dict:
    from services.common import bus as busmod
    from services.sim.adapter import HighwaySim

    sim = HighwaySim("highway-4-2.0", 1000, expert=True, render=False)
    scenes = [sim.reset()] + [sim.step(None) for _ in range(49)]
    sim.close()
    payload_bytes = int(np.mean([len(msgspec.msgpack.encode(s)) for s in scenes]))
    endpoint = _free_endpoint()
    vehicle = "bench"
    bus = busmod.open_session(listen=endpoint, connect=[], vehicle=vehicle)
    with tempfile.TemporaryDirectory() as tmp:
        out = Path(tmp) / "hop.json"
        child = subprocess.Popen(
            [sys.executable, "-m", "services.bench.bus", "--receiver", endpoint, str(n), str(out), vehicle],
            cwd=REPO,
        )
        try:
            if bus.wait_alive(["planner"], 60):
                raise RuntimeError("bench receiver did not come up")
            pub = bus.publisher(bus.topic_key("sim/scene"), type(scenes[0]), block=True)
            time.sleep(0.5)
            period = 1.0 / rate_hz
            next_t = time.monotonic()
            for i in range(n + 50):  # a few extra in case the first ones race the subscription
                scene = msgspec.structs.replace(scenes[i % len(scenes)], sim_time_s=time.monotonic())
                pub.put(scene)
                next_t += period
                delay = next_t - time.monotonic()
                if delay > 0:
                    time.sleep(delay)
            child.wait(120)
        finally:
            if child.poll() is None:
                child.kill()
            bus.close()
        data = json.loads(out.read_text())
    lat = np.array(data["latencies_ms"][:n])
    return {
        "hop_messages": int(lat.size),
        "hop_payload_bytes": payload_bytes,
        "hop_rate_hz": rate_hz,
        "hop_p50_ms": float(np.percentile(lat, 50)),
        "hop_p99_ms": float(np.percentile(lat, 99)),
        "hop_max_ms": float(lat.max()),
    }


def stack_vs_inprocess(seed: int = 1000, duration_s: float = 30.0) -> dict:
    from services.eval.closed_loop import run_episode
    from services.sim.scenarios import get_scenario

    scenario = get_scenario("highway-4-2.0", duration=duration_s)
    t0 = time.perf_counter()
    record = run_episode(scenario, seed, "fts")
    inproc_s = time.perf_counter() - t0
    with tempfile.TemporaryDirectory() as tmp:
        stack = Path(tmp) / "stack.toml"
        stack.write_text(
            '[[service]]\nname = "planner"\nargs = ["--planner", "fts"]\n\n'
            '[[service]]\nname = "sim"\nargs = ["--camera-hz", "0"]\n'
        )
        summary = Path(tmp) / "summary.json"
        proc = subprocess.run(
            [sys.executable, "-m", "services.cli", "up", "--stack", str(stack), "--scenario", "highway-4-2.0",
             "--seed", str(seed), "--duration", str(duration_s), "--no-reference",
             "--zenoh-listen", _free_endpoint(), "--run-dir", tmp, "--summary", str(summary)],
            cwd=REPO, capture_output=True, text=True, timeout=600,
        )
        if proc.returncode != 0:
            raise RuntimeError(f"stack run failed: {proc.stderr[-500:]}")
        report = json.loads(summary.read_text())
    episode = report["per_episode"][0]
    stack_sps = episode["steps_per_s"]
    inproc_sps = record.steps / inproc_s
    return {
        "seed": seed,
        "steps": record.steps,
        "stack_steps_per_s": stack_sps,
        "inprocess_steps_per_s": inproc_sps,
        "stack_time_ratio": inproc_sps / stack_sps,
        "stack_deadline_misses": report["deadline_misses"],
    }


def run_bus_bench(n: int = 2000, duration_s: float = 30.0) -> dict:
    result = hop_latency(n)
    result.update(stack_vs_inprocess(duration_s=duration_s))
    return result


def print_report(result: dict) -> None:
    print("bus benchmark (this machine)")
    print(f"  scene -> planner hop ({result['hop_messages']} msgs, {result['hop_payload_bytes']} B, "
          f"{result['hop_rate_hz']:.0f} Hz): p50 {result['hop_p50_ms']:.3f} ms  p99 {result['hop_p99_ms']:.3f} ms"
          f"  max {result['hop_max_ms']:.3f} ms")
    print(f"  lockstep stack: {result['stack_steps_per_s']:.1f} steps/s   in-process: "
          f"{result['inprocess_steps_per_s']:.1f} steps/s   stack time ratio: {result['stack_time_ratio']:.2f}x"
          f"   (seed {result['seed']}, {result['steps']} steps, {result['stack_deadline_misses']} deadline misses)")


if __name__ == "__main__":
    parser = argparse.ArgumentParser()
    parser.add_argument("--receiver", nargs=4, metavar=("ENDPOINT", "COUNT", "OUT", "VEHICLE"))
    ns = parser.parse_args()
    if ns.receiver:
        endpoint, count, out, vehicle = ns.receiver
        sys.exit(_receiver(endpoint, int(count), out, vehicle))
