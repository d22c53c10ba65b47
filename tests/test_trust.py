"""Trust on the bus: per-run identities, each service's own keys, forged input refused and reported.

The rules and the evidence: docs/design/bus.md, "Trust on the bus"; the code:
services/common/bus/trust.py (identities, access rules), services/launch/up.py (the run),
services/planner/style_gate.py (the order of weight updates), services/sim/service.py (controls).
"""

from __future__ import annotations

import json
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest

from services.common import bus as busmod
from services.common import weights as W
from services.common.bus import trust
from services.common.contract.scene import Control, SceneState
from services.common.contract.style import StyleDecision, WeightUpdate
from services.common.weights import Adjustment
from services.planner.style_gate import MAX_SEQ_STEP, StyleGate
from services.common.keyexprs import PLANNER_CONTROL, SIM_SCENE, STYLE_DECISION, STYLE_WEIGHTS
from tests.conftest import free_port, make_scene, wait_until
from tests.procs import clean_up, started

REPO = Path(__file__).resolve().parents[1]


def _rules_for(acl: dict, role: str, message: str, flow: str = "ingress") -> list[str]:
    role = role if "/" in role else f"car7/{role}"
    rules = {r["id"]: r for r in acl["rules"]}
    keys: list[str] = []
    for policy in acl["policies"]:
        if role in policy["subjects"]:
            for rid in policy["rules"]:
                rule = rules[rid]
                if message in rule["messages"] and flow in rule["flows"]:
                    keys += rule["key_exprs"]
    return keys


def test_each_role_may_publish_only_its_own_keys_of_its_own_vehicle() -> None:
    acl = trust.access_control("car7")
    assert acl["enabled"] and acl["default_permission"] == "deny"
    subjects = {s["id"]: s["cert_common_names"] for s in acl["subjects"]}
    assert subjects["car7/planner"] == ["comdrive-planner.car7"]
    assert _rules_for(acl, "sim", "put") == [
        "comdrive/@v1/car7/sim/scene", "comdrive/@v1/car7/sim/camera", "comdrive/@v1/car7/sim/episode",
        "comdrive/@v1/car7/sim/camera_latest"]
    assert _rules_for(acl, "planner", "put") == [
        "comdrive/@v1/car7/planner/control", "comdrive/@v1/car7/planner/plan", "comdrive/@v1/car7/planner/weights"]
    assert _rules_for(acl, "style", "put") == [
        "comdrive/@v1/car7/style/decision", "comdrive/@v1/car7/style/weights", "comdrive/@v1/car7/style/status"]
    for role in ("viz", "launcher", "monitor"):
        assert _rules_for(acl, role, "put") == [] and _rules_for(acl, role, "reply") == []
    assert _rules_for(acl, "style", "liveliness_token") == ["comdrive/@v1/car7/alive/style"]
    assert _rules_for(acl, "viz", "declare_subscriber") == ["comdrive/@v1/car7/**"]
    assert not any("*" in k for r in acl["rules"] for k in r["key_exprs"] if not k.endswith("/**"))
    both = trust.access_control(["car7", "car8"])  # a router for two vehicles: each its own keys
    assert _rules_for(both, "car8/planner", "put") == [
        "comdrive/@v1/car8/planner/control", "comdrive/@v1/car8/planner/plan", "comdrive/@v1/car8/planner/weights"]
    assert _rules_for(both, "car8/planner", "declare_subscriber") == ["comdrive/@v1/car8/**"]


def test_identities_are_private_and_the_ca_key_is_never_written(tmp_path: Path) -> None:
    ids = trust.make_identities(tmp_path / "bus", "ego", ["planner", "sim"])
    assert (tmp_path / "bus").stat().st_mode & 0o777 == 0o700
    for identity in ids.values():
        assert identity.key.stat().st_mode & 0o777 == 0o600
    assert sorted(p.name for p in (tmp_path / "bus").iterdir()) == [
        "ca.pem", "planner-key.pem", "planner.pem", "sim-key.pem", "sim.pem"]
    from cryptography import x509

    cert = x509.load_pem_x509_certificate(ids["sim"].cert.read_bytes())
    assert cert.subject.rfc4514_string() == "CN=comdrive-sim.ego"


def _update(seq: int, style: str = "conservative") -> WeightUpdate:
    adjustments = [Adjustment("w_lon", "I", 2.0)] if style == "conservative" else [Adjustment("w_speed", "I", 2.0)]
    return WeightUpdate(seq=seq, sim_time_s=0.0, style=style, adjustments=adjustments, source="test")


def test_a_forged_huge_seq_does_not_lock_the_real_updates_out() -> None:
    gate = StyleGate(ttl_s=15.0)
    assert gate.apply(_update(1), 0.0) is None
    assert "more than" in gate.apply(_update(2**62, "aggressive"), 1.0)
    assert gate.style == "conservative" and gate.rejected == {"seq_jump": 1}
    assert gate.apply(_update(2), 5.0) is None  # the real stream goes on
    gate.tick(21.0)  # back to base weights: the forged seq still does not count
    assert gate.apply(_update(2**62 + 1, "aggressive"), 22.0) is not None
    assert gate.apply(_update(3), 25.0) is None and gate.seq == 3
    assert gate.apply(_update(3 + MAX_SEQ_STEP + 1), 26.0) is not None  # a jump in force is refused


# --------------------------------------------------------------- the attacker on a real run
#: The style service runs (its identity exists, as on any run) but its backend never answers in
#: the 8 s episode: a lockstep run is then reproducible step for step (an answer lands after its
#: wall-clock latency, so a style stream's timing differs from run to run).
STACK = """
[[service]]
name = "planner"
args = ["--planner", "fts", "--threads", "1"]

[[service]]
name = "style"
args = ["--backend", "mock://?hang=1"]
required = false

[[service]]
name = "sim"
args = ["--camera-hz", "1"]
"""


def _up(run_dir: Path, port: int) -> subprocess.Popen:
    stack = run_dir.parent / "stack.toml"
    stack.write_text(STACK)
    argv = [sys.executable, "-m", "services.cli", "up", "--stack", str(stack), "--scenario", "highway-4-2.0",
            "--seed", "1001",
            "--duration", "8", "--no-viz", "--no-reference", "--mode", "lockstep",
            "--zenoh-listen", f"tcp/127.0.0.1:{port}", "--run-dir", str(run_dir)]
    return subprocess.Popen(argv, cwd=REPO, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            start_new_session=True)


def _finish(proc: subprocess.Popen, run_dir: Path) -> tuple[dict, str]:
    try:
        out, err = proc.communicate(timeout=240)
    finally:
        clean_up(proc, run_dir)
    assert proc.returncode == 0, err[-3000:]
    return json.loads((run_dir / "summary.json").read_text()), out


class Rogue:
    """A peer with no credentials on the launcher's port: plain TCP, and TLS without a client
    certificate. Publishes controls for every step, weights with a huge seq, a decision."""

    def __init__(self, port: int, ca: Path, tmp: Path) -> None:
        tls_config = tmp / "rogue-tls.json5"
        tls_config.write_text(json.dumps({
            "mode": "peer", "connect": {"endpoints": [f"tls/127.0.0.1:{port}"]},
            "scouting": {"multicast": {"enabled": False}},
            "transport": {"link": {"tls": {"root_ca_certificate": str(ca)}}}}))
        self.buses = [busmod.open_session(None, listen="tcp/127.0.0.1:0", connect=[f"tcp/127.0.0.1:{port}"]),
                      busmod.open_session(str(tls_config))]
        self.seen = 0  # scenes of the run (its own resets, step 0, come back to it locally)
        for b in self.buses:
            b.subscribe(SIM_SCENE, self._on_scene)
        self.sent = 0
        self.stop = threading.Event()
        self.thread = threading.Thread(target=self._attack, daemon=True)
        self.thread.start()

    def _on_scene(self, scene: SceneState) -> None:
        if scene.step > 0:
            self.seen += 1

    def _attack(self) -> None:
        n = 0
        while not self.stop.is_set():
            for b in self.buses:
                for step in range(n % 20 * 20, n % 20 * 20 + 20):  # every step of the episode, over and over
                    b.publisher(PLANNER_CONTROL).put(
                        Control(step=step, accel_mps2=5.0, steering_rad=0.6))
                b.publisher(STYLE_WEIGHTS).put(_update(2**62 + n, "aggressive"))
                b.publisher(STYLE_DECISION).put(StyleDecision(
                    seq=10**6 + n, sim_time_s=0.0, style="aggressive", adjustments=[], rationale="rogue",
                    backend="rogue", model="rogue", prompt_hash="", latency_s=0.0, raw_answer="", question="",
                    accepted=True))
                b.publisher(SIM_SCENE).put(make_scene(step=0, seed=1001))  # a reset
                self.sent += 23
            n += 1
            time.sleep(0.02)

    def close(self) -> int:
        self.stop.set()
        self.thread.join(5)
        got = self.seen
        for b in self.buses:
            b.close()
        return got


@pytest.mark.slow  # two `comdrive up` runs (processes, TLS)
def test_a_peer_without_credentials_cannot_steer_a_running_stack(tmp_path: Path) -> None:
    """The same lockstep run twice, once under attack: a peer without credentials (plain TCP,
    and TLS without a certificate) floods controls, weights with a huge seq, decisions and scenes
    that reset the episode; a compromised style host (the style's own identity) sends controls,
    episode resets and one huge-seq update.
    The ego drives exactly as without them; the huge seq is refused and the run reported as
    tampered with (never a success); the rogue without credentials never even sees a scene."""
    reference, _ = _finish(_up(tmp_path / "ref", free_port()), tmp_path / "ref")
    assert reference["bus"]["authenticated"] and not reference["tampered"], reference["tamper_evidence"]
    assert reference["success_rate"] == 1.0

    port, run_dir = free_port(), tmp_path / "attacked"
    proc = _up(run_dir, port)
    rogue = insider = None
    try:
        assert wait_until(lambda: (run_dir / "bus" / "style.json5").is_file() or proc.poll() is not None, 60)
        rogue = Rogue(port, run_dir / "bus" / "ca.pem", tmp_path)
        # the style host, compromised: its own identity, its own (any) port
        insider = busmod.open_session(str(run_dir / "bus" / "style.json5"))
        scenes = insider.latest(SIM_SCENE)
        controls = insider.publisher(PLANNER_CONTROL)
        seen = wait_until(lambda: scenes.peek() is not None or proc.poll() is not None, 120)
        assert seen and proc.poll() is None, "the episode ended before the attack"
        style_pid = started(run_dir)["style"][0]
        cmdline = Path(f"/proc/{style_pid}/cmdline").read_bytes().split(b"\0")
        assert b"--zenoh-config" in cmdline and not any(b"mock://" in a for a in cmdline), cmdline
        insider.publisher(STYLE_WEIGHTS).put(_update(2**62, "aggressive"))
        resets = insider.publisher(SIM_SCENE)
        forged = 0
        while proc.poll() is None:
            scene = scenes.peek()
            for ahead in (0, 1):  # the current step and the next: the sim must take neither
                controls.put(Control(step=scene.step + ahead, accel_mps2=5.0, steering_rad=0.6))
                forged += 1
            if forged % 50 == 0:  # a scene that claims a new episode: only the sim may publish scenes
                resets.put(make_scene(step=0, seed=scene.seed))
            time.sleep(0.005)
        attacked, out = _finish(proc, run_dir)
    finally:
        got = rogue.close() if rogue is not None else 0
        if insider is not None:
            insider.close()
        clean_up(proc, run_dir)
    ref_ep, att_ep = reference["per_episode"][0], attacked["per_episode"][0]
    print(f"\n[attack] rogue sent {rogue.sent}, insider forged {forged} controls; rogue saw {got} scenes; "
          f"refused {attacked['refused']}; ego {att_ep['progress_m']:.3f} m vs {ref_ep['progress_m']:.3f} m")
    assert got == 0 and rogue.sent > 100 and forged > 20
    for key in ("steps", "progress_m", "mean_speed_mps", "collision", "offroad"):
        assert att_ep[key] == ref_ep[key], key
    assert attacked["complete"] and attacked["end_reason"] == "completed"
    assert attacked["style_accepted"] == reference["style_accepted"]  # no forged decision counted
    assert attacked["refused"]["sim"].get("control_ahead", 0) == 0  # the forged controls never reached it
    assert attacked["tampered"] and attacked["tamper_evidence"] == {"planner seq_jump": 1}
    assert attacked["success_rate"] == 0.0 and "TAMPERED" in out


def test_the_backend_url_goes_to_the_style_through_its_environment() -> None:
    from services.launch.secure_run import secrets_to_env
    from services.style.service import ENV_BACKEND

    url = "openai+https://vlm.internal:8443/v1?model=m&api_key_env=VLM_KEY"
    args, env = secrets_to_env("style", ["--backend", url, "--cpus", "others"])
    assert args == ["--cpus", "others"] and env == {ENV_BACKEND: url}
    assert secrets_to_env("planner", ["--planner", "fts"]) == (["--planner", "fts"], {})


def test_up_refuses_a_run_dir_that_holds_an_earlier_run(tmp_path: Path) -> None:
    earlier = tmp_path / "run"
    earlier.mkdir()
    (earlier / "summary.json").write_text('{"earlier": true}')
    proc = subprocess.run([sys.executable, "-m", "services.cli", "up", "--run-dir", str(earlier),
                           "--duration", "1"], cwd=REPO, capture_output=True, text=True, timeout=120)
    assert proc.returncode != 0
    assert "is not empty" in proc.stderr and "--overwrite" in proc.stderr
    assert (earlier / "summary.json").read_text() == '{"earlier": true}'
    assert sorted(p.name for p in earlier.iterdir()) == ["summary.json"]
