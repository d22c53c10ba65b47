"""Style decision end to end with a backend (default the mock): scene + camera frame →
facts → prompt with k few-shot examples → backend → parse → weight update, timed per tick."""

from __future__ import annotations

import time

import numpy as np


def run_style_bench(n: int = 50, backend_url: str = "mock://") -> dict:
    from services.sim.adapter import HighwaySim
    from services.style.backends import make_backend
    from services.style.stream import StyleStream, load_default_examples

    sim = HighwaySim("highway-4-2.0", 1000, expert=True, render=True)
    frames = []
    scene = sim.reset()
    for _ in range(n):
        frames.append((scene, sim.camera_jpeg()))
        scene = sim.step(None) if not sim.done else scene
    sim.close()
    stream = StyleStream(make_backend(backend_url), backend_url, examples=load_default_examples(None))
    latencies, accepted = [], 0
    for i, (scene, jpeg) in enumerate(frames):
        t0 = time.perf_counter()
        stream.tick(float(i) * stream.period_s, scene, jpeg)
        stream.request.done.wait(stream.timeout_s + 1.0)
        decision, update = stream.poll()
        latencies.append((time.perf_counter() - t0) * 1000.0)
        accepted += update is not None
    lat = np.array(latencies)
    return {
        "style_backend": backend_url,
        "style_decisions": n,
        "style_accepted": accepted,
        "style_e2e_p50_ms": float(np.percentile(lat, 50)),
        "style_e2e_p99_ms": float(np.percentile(lat, 99)),
    }


def print_report(result: dict) -> None:
    print(f"style decision end to end ({result['style_backend']}, {result['style_decisions']} ticks, "
          f"{result['style_accepted']} accepted): p50 {result['style_e2e_p50_ms']:.1f} ms  "
          f"p99 {result['style_e2e_p99_ms']:.1f} ms")
