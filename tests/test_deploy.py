"""deploy/ is kept correct by reading it (Docker does not run here)."""

from pathlib import Path

import yaml

from services.cli import build_parser
from services.common.bus import BusConfig
from services.launch.stack import load

DEPLOY = Path(__file__).resolve().parents[1] / "deploy"


def compose() -> dict:
    return yaml.safe_load((DEPLOY / "compose.yaml").read_text())


def test_compose_services_images_and_pins():
    doc = compose()
    services = doc["services"]
    assert set(services) == {"zenohd", "planner", "style", "viz", "sim", "ollama"}
    assert services["zenohd"]["image"] == "eclipse/zenoh:1.10.2"  # same minor as eclipse-zenoh on PyPI
    assert services["ollama"]["image"].startswith("ollama/ollama:") and not services["ollama"]["image"].endswith(":latest")
    gpu = services["ollama"]["deploy"]["resources"]["reservations"]["devices"][0]
    assert gpu["capabilities"] == ["gpu"]
    for name in ("planner", "style", "viz", "sim"):
        assert services[name]["image"] == "comdrive:0.1.0"
        assert services[name]["environment"]["ZENOH_CONFIG"] == "/app/deploy/zenoh-client-tls.json5"


def test_compose_runs_the_tls_router_with_access_rules_and_nothing_as_root():
    """The shipped deployment is the secure one: zenohd with deploy/zenoh-router-tls.json5 and not
    published on the host, every ComDrive container a non-root user with its own certificate."""
    services = compose()["services"]
    router = services["zenohd"]
    assert "./zenoh-router-tls.json5:/etc/zenoh/router.json5:ro" in router["volumes"]
    assert "ports" not in router and not any(svc.get("ports") for svc in services.values())
    for name in ("zenohd", "planner", "style", "viz", "sim"):
        user = str(services[name].get("user", "0"))
        assert user.split(":")[0] not in ("0", "root"), name
    for name in ("planner", "style", "viz", "sim"):
        assert f"./tls/{name}.pem:/etc/comdrive/tls/service.pem:ro" in services[name]["volumes"]
        assert f"./tls/{name}-key.pem:/etc/comdrive/tls/service-key.pem:ro" in services[name]["volumes"]
    dockerfile = (DEPLOY / "Dockerfile").read_text().splitlines()
    assert [line for line in dockerfile if line.startswith("USER ")] == ["USER 10001:10001"]


def test_router_access_rules_are_the_codes_each_service_its_own_keys_of_its_own_vehicle():
    """deploy/zenoh-router-tls.json5 holds exactly what services.common.bus.trust makes for the
    vehicle "ego" (the run's peers enforce the same rules)."""
    import json

    import zenoh

    from services.common.bus import trust

    router = zenoh.Config.from_file(str(DEPLOY / "zenoh-router-tls.json5"))
    acl = json.loads(router.get_json("access_control"))
    expected = trust.access_control("ego", ("planner", "style", "sim", "viz", "monitor", "passenger"))
    def given(items: list[dict]) -> list[dict]:  # zenoh fills in the fields a file leaves out
        return [{k: v for k, v in item.items() if v is not None} for item in items]

    assert (acl["enabled"], acl["default_permission"]) == (True, "deny")
    for part in ("rules", "subjects", "policies"):
        assert given(acl[part]) == given(expected[part]), part


def test_compose_commands_parse_with_the_real_cli_and_point_at_the_router():
    parser = build_parser()
    router_port = 7447
    for name in ("planner", "style", "viz", "sim"):
        command = compose()["services"][name]["command"]
        assert command[0] == name
        args = parser.parse_args(command)  # raises SystemExit on an unknown option
        assert args.zenoh_connect == [f"tls/zenohd:{router_port}"]
    style = parser.parse_args(compose()["services"]["style"]["command"])
    assert style.backend.startswith("ollama://ollama:11434/")
    sim = parser.parse_args(compose()["services"]["sim"]["command"])
    assert set(sim.wait_for) == {"planner", "style", "viz"}


def test_zenoh_configs_agree():
    router = BusConfig.resolve(str(DEPLOY / "zenoh-router.json5")).to_zenoh()
    assert '"router"' in router.get_json("mode")
    assert "7447" in router.get_json("listen/endpoints")
    client = BusConfig.resolve(str(DEPLOY / "zenoh-client.json5")).to_zenoh()
    assert '"client"' in client.get_json("mode")
    peer = BusConfig.resolve(str(DEPLOY / "zenoh-peer.json5")).to_zenoh()
    assert "127.0.0.1" in peer.get_json("listen/endpoints")
    assert "ports" not in compose()["services"]["zenohd"]  # reached only inside the compose network


def test_stack_file_is_valid_and_sim_comes_last():
    stack = load(DEPLOY / "stack.toml")
    assert stack.names()[-1] == "sim"
    assert set(stack.names()) == {"planner", "style", "viz", "sim"}
    assert stack.listen.startswith("tcp/127.0.0.1:")
    assert not stack.get("viz").required
