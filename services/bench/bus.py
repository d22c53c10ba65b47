"""`comdrive bench bus`: what the bus costs.

1. Hop latency: real SceneState messages (recorded from the sim) published by this process
   and received by a separate subscriber process over loopback zenoh; one-way latency from
   CLOCK_MONOTONIC (system-wide on Linux, so comparable across processes on one machine),
   carried in the message's ``sim_time_s``. The hop starts at ``Publisher.put``: each message
   is stamped just before it, and the time the bench takes to build the stamped copy (a
   ``msgspec.structs.replace`` of the recorded scene, not negligible on a cold core) is measured per
   message and taken off. The receiver takes the scenes the two ways the services do:
   * **hop**: through an inline subscription (``Bus.inline``), the handler called on the
     subscription's callback thread as the scene is decoded: the real-time planner's path;
   * **queued hop**: through a typed :class:`~services.common.bus.Queue` read by the main thread
     (the lockstep planner's ``Latest``, the sim's controls, the style service: one more thread
     hand-off).
   Their baseline, in the same run and the same two processes: raw zenoh (no project code: a
   plain session with the same transport config, bytes of the same size at the same rate, a
   subscriber callback reading the send time from the first 8 bytes). Each round starts one
   receiver process; the publisher sends a scene for each path and a raw payload a third of a
   period apart, so where the scheduler puts the processes (one core or two, which changes a
   hop by up to 2x from round to round on a 2-core machine) and any drift of the machine's
   speed hit every path alike. The figures are over all rounds of each, and the ratios are
   bus / raw.
2. Stack vs in-process: the same seed and duration run through `comdrive up` (sim + FTS
   planner in lockstep, no style, no viz, no camera) and through the in-process runner; steps
   per second of each and the stack's time ratio.
"""

from __future__ import annotations

import argparse
import json
import socket
import struct
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

import msgspec
import numpy as np
from services.common.keyexprs import SIM_SCENE

REPO = Path(__file__).resolve().parents[2]


def _free_endpoint() -> str:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return f"tcp/127.0.0.1:{s.getsockname()[1]}"


RAW_KEY = "comdrive/@v1/bench/raw/scene"
READY_TIMEOUT_S = 60.0


def _raw_config(listen: str | None, connect: list[str], config_path: str | None = None):
    """The same zenoh transport config as the project's sessions (peer, no multicast scouting,
    these endpoints; or the same file, e.g. a TLS identity with the access rules), as a plain
    ``zenoh.Config``."""
    from services.common.bus import BusConfig

    return BusConfig.resolve(config_path, listen=listen, connect=connect).to_zenoh()


def _tls_configs(directory: Path, endpoint: str) -> tuple[str, str]:
    """A run's worth of identities (:mod:`services.common.bus.trust`) for the two processes of a
    round: the publisher as the sim (listening on ``endpoint``), the receiver as the planner; the
    rules also let the sim publish the queued path's key and the raw key. Config paths
    (publisher, receiver)."""
    from services.common import keyexprs
    from services.common.bus import trust

    ids = trust.make_identities(directory, "bench", ["sim", "planner"],
                                extra_keys={"sim": [keyexprs.key("bench", *QUEUED_TOPIC), RAW_KEY]})
    return (str(ids["sim"].write_config(directory / "sim.json5", listen=[endpoint])),
            str(ids["planner"].write_config(directory / "planner.json5", connect=[endpoint])))


QUEUED_TOPIC = ("bench", "scene")  # the queued path's key: bus.key(*QUEUED_TOPIC)


def _receiver(bus_endpoint: str, raw_endpoint: str, count: int, out: str, vehicle: str,
              config_path: str | None = None) -> int:
    """Child process of one round: receive ``count`` scenes through an inline subscription and
    ``count`` through a typed queue read by the main thread, both on the project's bus, and
    ``count`` raw payloads on a plain zenoh session (a callback reading the send time from the
    first 8 bytes, no project code); write the three paths' one-way latencies (ms) and the
    scenes' steps to ``out``."""
    import zenoh

    from services.common import bus as busmod
    from services.common.contract.scene import SceneState

    raw_latencies: list[float] = []
    inline: list[tuple[float, int]] = []  # (latency ms, step), as for the queued path
    queued: list[tuple[float, int]] = []
    raw_done, inline_done = threading.Event(), threading.Event()

    def arrived(scene: SceneState) -> tuple[float, int]:
        return (time.monotonic() - scene.sim_time_s) * 1000.0, scene.step

    def on_raw(sample) -> None:
        sent = struct.unpack_from("<d", sample.payload.to_bytes())[0]
        raw_latencies.append((time.monotonic() - sent) * 1000.0)
        if len(raw_latencies) >= count:
            raw_done.set()

    def on_scene(scene: SceneState) -> None:
        inline.append(arrived(scene))
        if len(inline) >= count:
            inline_done.set()

    raw = zenoh.open(_raw_config(None, [raw_endpoint], config_path))
    bus = busmod.open_session(config_path, connect=[bus_endpoint], vehicle=vehicle)
    try:
        raw_sub = raw.declare_subscriber(RAW_KEY, on_raw)
        bus.inline(SIM_SCENE, on_scene)
        queue = bus.queue(bus.key(*QUEUED_TOPIC), maxsize=count + 100, msg_type=SceneState)
        bus.declare_alive("planner")
        deadline = time.monotonic() + 120
        while len(queued) < count and time.monotonic() < deadline:
            scene = queue.get(timeout_s=1.0)
            if scene is not None:
                queued.append(arrived(scene))
        raw_done.wait(max(deadline - time.monotonic(), 0.0))
        inline_done.wait(max(deadline - time.monotonic(), 0.0))
        raw_sub.undeclare()
        got = {"raw_ms": raw_latencies[:count], "dropped": queue.dropped}
        for path, rows in (("inline", inline[:count]), ("queued", queued)):
            got[f"{path}_ms"], got[f"{path}_steps"] = [lat for lat, _ in rows], [step for _, step in rows]
        Path(out).write_text(json.dumps(got))
    finally:
        bus.close()
        raw.close()
    return 0


def _paced(n: int, rate_hz: float, put) -> None:
    """Call ``put(i)`` ``n`` times at ``rate_hz`` (absolute schedule: no drift)."""
    period = 1.0 / rate_hz
    next_t = time.monotonic()
    for i in range(n):
        put(i)
        next_t += period
        delay = next_t - time.monotonic()
        if delay > 0:
            time.sleep(delay)


def _round(scenes: list, raw_payload: bytes, n: int, rate_hz: float, tmp: Path,
           tls: bool = False) -> dict[str, list[float]]:
    """One round: this process publishes typed scenes on the bus for the inline and the queued
    path and raw bytes of the same size on a plain zenoh session, a third of a period apart,
    each at ``rate_hz``; one child process receives all three. Returns their latencies (ms) by
    path: ``inline``, ``queued``, ``raw``. ``tls``: every session (the raw ones too) as on an
    authenticated `comdrive up`: mutual TLS with per-run identities and the access rules."""
    import zenoh

    from services.common import bus as busmod

    bus_endpoint, raw_endpoint = _free_endpoint(), _free_endpoint()
    out = tmp / "round.json"
    send_config = recv_config = None
    if tls:
        bus_endpoint, raw_endpoint = (e.replace("tcp/", "tls/", 1) for e in (bus_endpoint, raw_endpoint))
        send_config, recv_config = _tls_configs(tmp / "tls", bus_endpoint)
    bus = busmod.open_session(send_config, listen=bus_endpoint, connect=[], vehicle="bench")
    raw = zenoh.open(_raw_config(raw_endpoint, [], send_config))
    buf = bytearray(raw_payload)
    stamping_ms: dict[tuple[str, int], float] = {}

    def publish() -> None:
        if bus.wait_alive(["planner"], READY_TIMEOUT_S):
            raise RuntimeError("bench receiver did not come up")
        msg_type = type(scenes[0])
        pubs = {"inline": bus.publisher(SIM_SCENE, block=True),
                "queued": bus.publisher(bus.key(*QUEUED_TOPIC), block=True, msg_type=msg_type)}
        raw_pub = raw.declare_publisher(RAW_KEY, congestion_control=zenoh.CongestionControl.BLOCK)
        deadline = time.monotonic() + READY_TIMEOUT_S
        while not (all(p.matched for p in pubs.values()) and raw_pub.matching_status.matching):
            if time.monotonic() > deadline:
                raise RuntimeError("bench receiver did not subscribe")
            time.sleep(0.01)
        time.sleep(0.5)
        third = 1.0 / (3.0 * rate_hz)

        def put(i: int) -> None:
            for path, pub in pubs.items():  # neither path nor the raw message waits on another
                sent = time.monotonic()
                msg = msgspec.structs.replace(scenes[i % len(scenes)], sim_time_s=sent, step=i)
                stamping_ms[path, i] = (time.monotonic() - sent) * 1000.0  # the bench's, not the bus's
                pub.put(msg)
                time.sleep(third)
            struct.pack_into("<d", buf, 0, time.monotonic())
            raw_pub.put(bytes(buf))

        _paced(n + 50, rate_hz, put)  # a few extra in case the first ones race the subscription
        raw_pub.undeclare()

    child = subprocess.Popen([sys.executable, "-m", "services.bench.bus", "--receiver", bus_endpoint,
                              raw_endpoint, str(n), str(out), "bench",
                              *(["--config", recv_config] if recv_config else [])], cwd=REPO)
    try:
        publish()
        child.wait(120)
    finally:
        if child.poll() is None:
            child.kill()
            child.wait()
        bus.close()
        raw.close()
    got = json.loads(out.read_text())
    hops = {path: [lat - stamping_ms[path, step] for lat, step in zip(got[f"{path}_ms"], got[f"{path}_steps"])][:n]
            for path in ("inline", "queued")}
    return {**hops, "raw": got["raw_ms"][:n]}


def _figures(lat: list[float]) -> dict:
    arr = np.array(lat)
    return {"messages": int(arr.size), "p50_ms": float(np.percentile(arr, 50)),
            "p99_ms": float(np.percentile(arr, 99)), "max_ms": float(arr.max())}


def hop_latency(n: int = 2000, rate_hz: float = 200.0, rounds: int = 2) -> dict:
    """The project's scene hop (inline and queued) and the raw zenoh baseline, ``rounds``
    paired rounds of ``n`` messages each (module docstring)."""
    from services.sim.adapter import HighwaySim

    sim = HighwaySim("highway-4-2.0", 1000, expert=True, render=False)
    scenes = [sim.reset()] + [sim.step(None) for _ in range(49)]
    sim.close()
    encoded = [msgspec.msgpack.encode(s) for s in scenes]
    payload_bytes = int(np.mean([len(e) for e in encoded]))
    raw_payload = encoded[0][:payload_bytes].ljust(payload_bytes, b"\0")
    by_transport = {t: {"inline": [], "queued": [], "raw": []} for t in ("plain", "tls")}
    rounds_of: dict[str, list[dict]] = {"plain": [], "tls": []}
    with tempfile.TemporaryDirectory() as tmp:
        for _ in range(rounds):  # a plain round, then a TLS round: machine drift hits both alike
            for transport in ("plain", "tls"):
                got = _round(scenes, raw_payload, n, rate_hz, Path(tmp), tls=transport == "tls")
                for path, lat in got.items():
                    by_transport[transport][path] += lat
                rounds_of[transport].append({"raw": _figures(got["raw"]), "bus": _figures(got["inline"]),
                                             "queued": _figures(got["queued"])})
    out = _hop_figures(by_transport["plain"], rounds_of["plain"], payload_bytes, rate_hz, rounds)
    tls = _hop_figures(by_transport["tls"], rounds_of["tls"], payload_bytes, rate_hz, rounds)
    out.update({f"tls_{k}": v for k, v in tls.items() if k not in ("hop_payload_bytes", "hop_rate_hz", "hop_rounds")})
    out["tls_vs_plain_hop_p50"] = tls["hop_p50_ms"] / out["hop_p50_ms"]
    return out


def _hop_figures(paths: dict[str, list[float]], per_round: list[dict], payload_bytes: int, rate_hz: float,
                 rounds: int) -> dict:
    hop, queued, raw = (_figures(paths[p]) for p in ("inline", "queued", "raw"))
    return {
        "hop_messages": hop["messages"],
        "hop_payload_bytes": payload_bytes,
        "hop_rate_hz": rate_hz,
        "hop_rounds": rounds,
        "hop_p50_ms": hop["p50_ms"],
        "hop_p99_ms": hop["p99_ms"],
        "hop_max_ms": hop["max_ms"],
        "queued_hop_p50_ms": queued["p50_ms"],
        "queued_hop_p99_ms": queued["p99_ms"],
        "queued_hop_max_ms": queued["max_ms"],
        "raw_messages": raw["messages"],
        "raw_p50_ms": raw["p50_ms"],
        "raw_p99_ms": raw["p99_ms"],
        "raw_max_ms": raw["max_ms"],
        "hop_vs_raw_p50": hop["p50_ms"] / raw["p50_ms"],
        "hop_vs_raw_p99": hop["p99_ms"] / raw["p99_ms"],
        "queued_hop_vs_raw_p50": queued["p50_ms"] / raw["p50_ms"],
        "queued_hop_vs_raw_p99": queued["p99_ms"] / raw["p99_ms"],
        "hop_per_round": per_round,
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
             "--zenoh-listen", _free_endpoint(), "--run-dir", str(Path(tmp) / "run"), "--summary", str(summary)],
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


def run_bus_bench(n: int = 2000, duration_s: float = 30.0, rounds: int = 2, rate_hz: float = 200.0,
                  stack: bool = True) -> dict:
    result = hop_latency(n, rate_hz=rate_hz, rounds=rounds)
    if stack:
        result.update(stack_vs_inprocess(duration_s=duration_s))
    return result


def print_report(result: dict) -> None:
    print("bus benchmark (this machine)")
    print(f"  scene -> planner hop, inline ({result['hop_messages']} msgs, {result['hop_payload_bytes']} B, "
          f"{result['hop_rate_hz']:.0f} Hz, {result['hop_rounds']} rounds): p50 {result['hop_p50_ms']:.3f} ms  "
          f"p99 {result['hop_p99_ms']:.3f} ms  max {result['hop_max_ms']:.3f} ms")
    if "queued_hop_p50_ms" in result:
        print(f"  scene hop, queued to the main thread: p50 {result['queued_hop_p50_ms']:.3f} ms  "
              f"p99 {result['queued_hop_p99_ms']:.3f} ms  max {result['queued_hop_max_ms']:.3f} ms")
    print(f"  raw zenoh, same size and rate ({result['raw_messages']} msgs, paired rounds): "
          f"p50 {result['raw_p50_ms']:.3f} ms  p99 {result['raw_p99_ms']:.3f} ms  max {result['raw_max_ms']:.3f} ms")
    print(f"  hop / raw: p50 {result['hop_vs_raw_p50']:.2f}x  p99 {result['hop_vs_raw_p99']:.2f}x")
    if "queued_hop_vs_raw_p50" in result:
        print(f"  queued hop / raw: p50 {result['queued_hop_vs_raw_p50']:.2f}x  "
              f"p99 {result['queued_hop_vs_raw_p99']:.2f}x")
    for i, r in enumerate(result["hop_per_round"]):
        queued = f", queued p50 {r['queued']['p50_ms']:.3f}" if "queued" in r else ""
        print(f"    round {i + 1}: raw p50 {r['raw']['p50_ms']:.3f} / p99 {r['raw']['p99_ms']:.3f} ms, "
              f"bus p50 {r['bus']['p50_ms']:.3f} / p99 {r['bus']['p99_ms']:.3f} ms{queued}")
    if "tls_hop_p50_ms" in result:
        print(f"  over mutual TLS with the access rules (every session, raw ones too; paired rounds): "
              f"hop p50 {result['tls_hop_p50_ms']:.3f} ms  p99 {result['tls_hop_p99_ms']:.3f} ms; queued p50 "
              f"{result['tls_queued_hop_p50_ms']:.3f} ms; raw p50 {result['tls_raw_p50_ms']:.3f} ms  p99 "
              f"{result['tls_raw_p99_ms']:.3f} ms")
        print(f"  TLS hop / TLS raw: p50 {result['tls_hop_vs_raw_p50']:.2f}x  p99 {result['tls_hop_vs_raw_p99']:.2f}x;"
              f"  TLS hop / plain hop: p50 {result['tls_vs_plain_hop_p50']:.2f}x")
    if "stack_steps_per_s" not in result:
        return
    print(f"  lockstep stack: {result['stack_steps_per_s']:.1f} steps/s   in-process: "
          f"{result['inprocess_steps_per_s']:.1f} steps/s   stack time ratio: {result['stack_time_ratio']:.2f}x"
          f"   (seed {result['seed']}, {result['steps']} steps, {result['stack_deadline_misses']} deadline misses)")


if __name__ == "__main__":
    parser = argparse.ArgumentParser()
    parser.add_argument("--receiver", nargs=5, metavar=("BUS_ENDPOINT", "RAW_ENDPOINT", "COUNT", "OUT", "VEHICLE"))
    parser.add_argument("--config", default=None, help="the receiver's zenoh config (TLS rounds)")
    ns = parser.parse_args()
    if ns.receiver:
        bus_endpoint, raw_endpoint, count, out, vehicle = ns.receiver
        sys.exit(_receiver(bus_endpoint, raw_endpoint, int(count), out, vehicle, ns.config))
