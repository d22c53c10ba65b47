"""Hardening, TLS: the shipped TLS configs say what the README says, and the TLS router config
enforces who may publish what, checked over real TLS links with throw-away certificates.
"""

from __future__ import annotations

import json
import shutil
import subprocess
from collections.abc import Callable, Iterator
from pathlib import Path

import msgspec
import pytest
import zenoh

from services.common import bus as busmod
from services.common import keyexprs
from services.common import weights as W
from services.common.bus import BusConfig, BusError, open_session
from services.common.contract.scene import Control, EpisodeSummary
from services.common.contract.plan import WeightsInForce
from services.common.contract.style import StyleStatus, WeightUpdate
from services.common.keyexprs import (
    PLANNER_CONTROL,
    PLANNER_WEIGHTS,
    SIM_EPISODE,
    STYLE_STATUS,
    STYLE_WEIGHTS,
)
from tests.conftest import free_port, wait_until
from tests.hardening import DEPLOY, one_line


# -------------------------------------------------------------------- TLS + access control
TLS_FILES = ("zenoh-router-tls.json5", "zenoh-client-tls.json5")


def get(config: zenoh.Config, key: str):
    return json.loads(config.get_json(key))


def test_tls_configs_parse_and_say_what_the_readme_says() -> None:
    for name in TLS_FILES:
        path = str(DEPLOY / name)
        config = zenoh.Config.from_file(path)  # parses with eclipse-zenoh (paths not opened yet)
        BusConfig.resolve(path).to_zenoh()  # and through the bus's own loader
        assert get(config, "transport/link/protocols") == ["tls"]
        tls = get(config, "transport/link/tls")
        assert tls["enable_mtls"] is True and tls["root_ca_certificate"].endswith("ca.pem")
        assert get(config, "scouting/multicast/enabled") is False
    router = zenoh.Config.from_file(str(DEPLOY / "zenoh-router-tls.json5"))
    client = zenoh.Config.from_file(str(DEPLOY / "zenoh-client-tls.json5"))
    assert get(router, "mode") == "router" and get(client, "mode") == "client"
    assert all(e.startswith("tls/") for e in get(router, "listen/endpoints"))
    assert all(e.startswith("tls/") for e in get(client, "connect/endpoints"))
    assert get(client, "transport/link/tls/verify_name_on_connect") is True
    acl = get(router, "access_control")
    assert acl["enabled"] is True and acl["default_permission"] == "deny"
    rules = {r["id"]: r for r in acl["rules"]}
    subjects = {s["id"]: s for s in acl["subjects"]}
    for policy in acl["policies"]:  # every policy names existing rules and subjects
        assert set(policy["rules"]) <= set(rules) and set(policy["subjects"]) <= set(subjects)
    for rule in rules.values():
        assert all(k.startswith(keyexprs.ROOT + "/") for k in rule["key_exprs"]), rule
        assert rule["permission"] == "allow"  # default deny, explicit allows only
    granted: dict[str, set[str]] = {s: set() for s in subjects}
    for policy in acl["policies"]:
        for subject in policy["subjects"]:
            granted[subject] |= set(policy["rules"])
    publish = {"ego/planner-publish": "planner", "ego/style-publish": "style", "ego/sim-publish": "sim"}
    for rule_id, service in publish.items():  # each service its own keys of its own vehicle
        assert all(k.startswith(f"{keyexprs.ROOT}/ego/{service}/") for k in rules[rule_id]["key_exprs"])
        assert "put" in rules[rule_id]["messages"] and rules[rule_id]["flows"] == ["ingress"]
        assert [s for s, got in granted.items() if rule_id in got] == [f"ego/{service}"]
    assert subjects["ego/planner"]["cert_common_names"] == ["comdrive-planner.ego"]
    assert not any(r in granted["ego/viz"] for r in publish)  # the viewer publishes nothing


def _openssl(args: list[str], cwd: Path) -> None:
    subprocess.run(["openssl", *args], cwd=cwd, check=True, capture_output=True)


def make_certificates(directory: Path) -> None:
    """A CA, the router's certificate (localhost) and one per service (CN comdrive-<name>)."""
    def key(name: str) -> None:
        _openssl(["genpkey", "-algorithm", "EC", "-pkeyopt", "ec_paramgen_curve:P-256",
                  "-out", f"{name}-key.pem"], directory)

    def issue(name: str, cn: str, ca: str, ext: str) -> None:
        key(name)
        _openssl(["req", "-new", "-key", f"{name}-key.pem", "-subj", f"/CN={cn}",
                  "-out", f"{name}.csr"], directory)
        (directory / f"{name}.ext").write_text(ext)
        _openssl(["x509", "-req", "-in", f"{name}.csr", "-CA", f"{ca}.pem", "-CAkey", f"{ca}-key.pem",
                  "-CAcreateserial", "-days", "2", "-sha256", "-extfile", f"{name}.ext",
                  "-out", f"{name}.pem"], directory)

    for ca in ("ca", "rogue-ca"):
        key(ca)
        _openssl(["req", "-x509", "-new", "-key", f"{ca}-key.pem", "-sha256", "-days", "2",
                  "-subj", f"/CN={ca}", "-addext", "basicConstraints=critical,CA:TRUE",
                  "-addext", "keyUsage=critical,keyCertSign,cRLSign", "-out", f"{ca}.pem"], directory)
    issue("router", "zenohd", "ca", "subjectAltName=DNS:localhost,IP:127.0.0.1\n"
                                    "extendedKeyUsage=serverAuth\n")
    for name in ("planner", "style", "sim", "viz"):
        issue(name, f"comdrive-{name}.ego", "ca", "extendedKeyUsage=clientAuth\n")
    issue("other-car", "comdrive-planner.car2", "ca", "extendedKeyUsage=clientAuth\n")
    issue("rogue", "comdrive-planner.ego", "rogue-ca", "extendedKeyUsage=clientAuth\n")


#: A client without TLS, pointed at the TLS router's port.
PLAIN_TCP_CLIENT = ("{{ mode: 'client', connect: {{ endpoints: ['tcp/127.0.0.1:{port}'] }}, "
                    "scouting: {{ multicast: {{ enabled: false }}, timeout: 1000 }} }}")


def deploy_file(name: str, directory: Path, replace: dict[str, str]) -> str:
    """A copy of deploy/<name> with its placeholder paths and endpoints replaced."""
    text = (DEPLOY / name).read_text()
    for old, new in replace.items():
        assert old in text, old
        text = text.replace(old, new)
    path = directory / name
    path.write_text(text)
    return str(path)


@pytest.fixture
def tls_mesh(tmp_path: Path) -> Iterator[Callable[[str], busmod.Bus]]:
    if shutil.which("openssl") is None:
        pytest.skip("openssl not installed")
    make_certificates(tmp_path)
    port = free_port()
    tls = "/etc/comdrive/tls/"
    router = open_session(deploy_file("zenoh-router-tls.json5", tmp_path, {
        "tls/0.0.0.0:7447": f"tls/127.0.0.1:{port}", tls: f"{tmp_path}/"}))
    opened = [router]

    def client(cert: str) -> busmod.Bus:
        directory = tmp_path / cert
        directory.mkdir(exist_ok=True)
        path = deploy_file("zenoh-client-tls.json5", directory, {
            "tls/zenohd:7447": f"tls/localhost:{port}",
            f"{tls}service-key.pem": f"{tmp_path}/{cert}-key.pem",
            f"{tls}service.pem": f"{tmp_path}/{cert}.pem", tls: f"{tmp_path}/"})
        bus = open_session(path)
        opened.append(bus)
        return bus

    client.port, client.dir = port, tmp_path  # type: ignore[attr-defined]
    try:
        yield client
    finally:
        for bus in reversed(opened):
            bus.close()


@pytest.mark.slow  # TLS: openssl certificates and a router mesh
def test_tls_router_enforces_who_publishes_what(tls_mesh: Callable[[str], busmod.Bus]) -> None:
    planner, style, sim, viz = (tls_mesh(n) for n in ("planner", "style", "sim", "viz"))
    other_car = tls_mesh("other-car")  # the planner of another vehicle, certified by the same CA
    controls = sim.queue(PLANNER_CONTROL)
    updates = planner.queue(STYLE_WEIGHTS)
    stray = sim.queue(sim.key("viz", "anything"), msg_type=Control)
    alive = viz.watch_alive()
    style_marks = sim.queue(STYLE_STATUS)
    sim_marks = planner.queue(SIM_EPISODE)
    weights_key = planner.topic_key("planner/weights")
    planner.queryable(weights_key, lambda: WeightsInForce(weights=W.base_weights(), style="", seq=-1))
    style.queryable(style.key("planner", "weights_forged"),
                    lambda: WeightsInForce(weights=W.base_weights(), style="aggressive", seq=99))
    control_pub = planner.publisher(PLANNER_CONTROL)
    forged_control_pub = style.publisher(PLANNER_CONTROL)
    update_pub = style.publisher(STYLE_WEIGHTS)
    forged_update_pub = sim.publisher(STYLE_WEIGHTS)
    # the declarations have reached the router: every ego publisher, allowed or not, sees its
    # subscriber, and the planner's queryable answers
    wait_until(lambda: all(p.matched for p in (control_pub, forged_control_pub, update_pub, forged_update_pub)),
               10.0, what="every publisher to see its subscriber")
    wait_until(lambda: sim.query(weights_key, 1.0, msg_type=WeightsInForce) is not None, 10.0, what="the planner's queryable")
    control = Control(step=1, accel_mps2=0.0, steering_rad=0.0)
    forged = Control(step=666, accel_mps2=5.0, steering_rad=0.5)
    update = WeightUpdate(seq=1, sim_time_s=0.0, style="aggressive", adjustments=[], source="style")
    control_pub.put(control)
    forged_control_pub.put(forged)  # denied
    style.put_raw(style.topic_key("planner/control"), *busmod.encode(forged))  # denied
    other_car.publisher(PLANNER_CONTROL).put(forged)  # denied: not its vehicle
    update_pub.put(update)
    forged_update_pub.put(msgspec.structs.replace(update, seq=666))  # denied
    viz.put_raw(viz.key("viz", "anything"), *busmod.encode(forged))  # denied
    for service, bus in (("planner", planner), ("viz", viz)):
        bus.declare_alive(service)
    style.declare_alive("sim")  # a forged liveliness token: denied
    assert controls.get(timeout_s=3.0) == control
    assert updates.get(timeout_s=3.0) == update
    # Whatever was let through has arrived once a message sent after it on the same two links has:
    # the router reads each sender's link in order and writes each receiver's in order. The style
    # and the sim send an allowed marker to the receiver of their refused puts; the viz, which may
    # send nothing, makes a query round trip, and then the sim one. (The other car may do nothing
    # at all: its put went out before all of these.)
    style.publisher(STYLE_STATUS).put(StyleStatus(
        sim_time_s=0.0, ticks=0, requests=0, skipped=0, abandoned=0, accepted=0, rejected=0, rejections={},
        backend="marker"))
    sim.publisher(SIM_EPISODE).put(EpisodeSummary(
        scenario="marker", seed=0, steps=0, sim_time_s=0.0, crashed=False, offroad=False, deadline_misses=0,
        reason="marker"))
    assert viz.query(weights_key, 3.0, msg_type=WeightsInForce) is not None
    assert sim.query(weights_key, 3.0, msg_type=WeightsInForce) is not None
    assert style_marks.get(timeout_s=3.0) is not None and sim_marks.get(timeout_s=3.0) is not None
    assert controls.drain() == [] and updates.drain() == [] and stray.received == 0
    assert sim.query(PLANNER_WEIGHTS, 2.0).seq == -1
    assert sim.query(sim.key("planner", "weights_forged"), 1.0, msg_type=WeightsInForce) is None
    assert alive.wait_for({"planner", "viz"}, 3.0) == set()
    assert "sim" not in alive.alive()
    # a certificate from another CA (even with a valid CN) and plain TCP never get in
    with pytest.raises(BusError) as err:
        tls_mesh("rogue")
    assert "Unable to connect" in one_line(str(err.value))
    plain_tcp = tls_mesh.dir / "plain-tcp.json5"  # type: ignore[attr-defined]
    plain_tcp.write_text(PLAIN_TCP_CLIENT.format(port=tls_mesh.port))  # type: ignore[attr-defined]
    with pytest.raises(BusError) as err:
        open_session(str(plain_tcp))
    assert "Unable to connect" in one_line(str(err.value))
