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
        assert services[name]["environment"]["ZENOH_CONFIG"] == "/app/deploy/zenoh-client.json5"


def test_compose_commands_parse_with_the_real_cli_and_point_at_the_router():
    parser = build_parser()
    router_port = 7447
    for name in ("planner", "style", "viz", "sim"):
        command = compose()["services"][name]["command"]
        assert command[0] == name
        args = parser.parse_args(command)  # raises SystemExit on an unknown option
        assert args.zenoh_connect == [f"tcp/zenohd:{router_port}"]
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
    ports = compose()["services"]["zenohd"]["ports"]
    assert ports == ["127.0.0.1:7447:7447"]  # published on loopback only by default


def test_stack_file_is_valid_and_sim_comes_last():
    stack = load(DEPLOY / "stack.toml")
    assert stack.names()[-1] == "sim"
    assert set(stack.names()) == {"planner", "style", "viz", "sim"}
    assert stack.listen.startswith("tcp/127.0.0.1:")
    assert not stack.get("viz").required
