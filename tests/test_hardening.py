"""Hardening: bad input of every kind gets ONE clear line (no traceback), secrets stay out of
messages, nothing listens beyond loopback by default, and the TLS router config enforces who
may publish what (checked over real TLS links with throw-away certificates).
"""

from __future__ import annotations

import argparse
import ast
import builtins
import json
import http.server
import logging
import math
import pickle
import random
import shutil
import subprocess
import threading
from collections.abc import Callable, Iterator
from pathlib import Path
from urllib.parse import urlsplit

import cv2
import httpx
import msgspec
import pytest
import torch
import yaml
import zenoh

from services.common import bus as busmod
from services.common import keyexprs
from services.common import weights as W
from services.common.bus import DEFAULT_ENDPOINT, BusConfig, BusConfigError, BusError, open_session
from services.common.contract.scene import Control, EpisodeSummary
from services.common.contract.camera import MAX_IMAGE_BYTES, MAX_IMAGE_SIDE_PX, CameraFrame, jpeg_size
from services.common.contract.plan import WeightsInForce
from services.common.contract.style import StyleStatus, WeightUpdate
from services.launch import stack as stackmod
from services.launch.stack import StackError
from services.sim.scenarios import SCENARIOS, ScenarioError, get_scenario
from services.style.backends import BackendError, MockBackend, OpenAIBackend, make_backend
from services.style.prompting import DEFAULT_TEMPLATE_DIR, PromptBuilder, PromptTemplateError
from services.common.keyexprs import PLANNER_CONTROL, PLANNER_WEIGHTS, SIM_EPISODE, STYLE_STATUS, STYLE_WEIGHTS
from tests.conftest import free_port, jpeg_claiming, tiny_jpeg, wait_until

REPO = Path(__file__).resolve().parents[1]
DEPLOY = REPO / "deploy"


def one_line(message: str) -> str:
    """``message`` if it is one clear line: no newline, no traceback, no Rust internals."""
    assert "\n" not in message, message
    assert "Traceback" not in message and ".rs:" not in message, message
    assert "Message {" not in message and "Location {" not in message, message
    return message


# ------------------------------------------------------------------------ zenoh config
ZENOH_FILES = {
    "mode_type": ("{\n  mode: 42,\n}\n", ["line 2, column", "invalid type: integer `42`",
                                          "'router', 'peer' or 'client'"]),
    "mode_value": ("{\n  mode: 'banana',\n}\n", ["line 2", "unknown variant `banana`"]),
    "bool_type": ("{\n  mode: 'peer',\n  scouting: { multicast: { enabled: 'yes' } },\n}\n",
                  ["line 3", 'invalid type: string "yes", expected a boolean']),
    "endpoints_type": ("{ listen: { endpoints: 'tcp/127.0.0.1:0' } }",
                       ["expected list of endpoints"]),
    "unknown_top": ("{\n  mode: 'peer',\n  bogus: 1,\n}\n", ["line 3", "unknown field `bogus`",
                                                             "expected one of `id`"]),
    "unknown_nested": ("{ transport: { link: { tls: { root_ca: 'x' } } } }",
                       ["unknown field `root_ca`", "`root_ca_certificate`"]),
    "acl_type": ("{ access_control: { enabled: true, default_permission: 'maybe' } }",
                 ["unknown variant `maybe`"]),
    "syntax": ("{ mode: 'peer', ", []),
    "empty": ("", ["Empty config file"]),
}


@pytest.mark.parametrize("case", list(ZENOH_FILES))
def test_bad_zenoh_config_file_is_one_line(case: str, tmp_path: Path,
                                           monkeypatch: pytest.MonkeyPatch) -> None:
    text, expected = ZENOH_FILES[case]
    path = tmp_path / f"{case}.json5"
    path.write_text(text)
    for attempt in (lambda: BusConfig.resolve(str(path)).to_zenoh(),
                    lambda: open_session(str(path))):
        with pytest.raises(BusConfigError) as err:
            attempt()
        message = one_line(str(err.value))
        assert message.startswith(f"zenoh config file {str(path)!r} is invalid: "), message
        for part in expected:
            assert part in message, (part, message)
    monkeypatch.setenv(busmod.ENV_CONFIG, str(path))  # the same through $ZENOH_CONFIG
    with pytest.raises(BusConfigError, match=case):
        open_session()


def test_missing_zenoh_config_and_bad_endpoints_are_one_line(tmp_path: Path) -> None:
    missing = tmp_path / "nope.json5"
    with pytest.raises(BusConfigError) as err:
        open_session(str(missing))
    assert one_line(str(err.value)) == f"zenoh config file {str(missing)!r} not found"
    with pytest.raises(BusConfigError) as err:
        open_session(listen="bogus", connect=[])
    message = one_line(str(err.value))
    assert "bad zenoh listen endpoints ['bogus']" in message and "<protocol>/<address>" in message
    with pytest.raises(BusError) as err:
        open_session(listen="tcp/127.0.0.1:notaport", connect=[])
    assert "invalid port" in one_line(str(err.value))


def service_args(module, argv: list[str]) -> argparse.Namespace:
    parser = argparse.ArgumentParser()
    module.add_arguments(parser)
    return parser.parse_args(argv)


def test_services_exit_with_one_line_on_a_bad_zenoh_config(tmp_path: Path) -> None:
    """`comdrive planner|style --zenoh-config BAD`: SystemExit with one line, no traceback."""
    from services.planner import service as planner_service
    from services.style import service as style_service

    bad = tmp_path / "bad.json5"
    bad.write_text("{ mode: 42 }")
    for name, module, extra in (("planner", planner_service, ["--planner", "fts"]),
                                ("style", style_service, ["--backend", "mock://", "--shots", "0"])):
        for path in (bad, tmp_path / "missing.json5"):
            args = service_args(module, [*extra, "--zenoh-config", str(path)])
            with pytest.raises(SystemExit) as exc:
                module.run(args)
            message = one_line(str(exc.value.code))
            assert message.startswith(f"comdrive {name}: zenoh config file {str(path)!r}"), message


# -------------------------------------------------------------------------- stack file
STACKS = {
    "listen_type": ("[launcher]\nlisten = 7447\n[[service]]\nname = 'sim'\n",
                    "[launcher] listen must be an endpoint"),
    "timeout_type": ("[launcher]\nready_timeout_s = '60'\n[[service]]\nname = 'sim'\n",
                     "ready_timeout_s must be a positive number, got '60'"),
    "timeout_nan": ("[launcher]\nready_timeout_s = nan\n[[service]]\nname = 'sim'\n",
                    "ready_timeout_s must be a positive number, got nan"),
    "timeout_inf": ("[launcher]\nready_timeout_s = inf\n[[service]]\nname = 'sim'\n",
                    "ready_timeout_s must be a positive number, got inf"),
    "timeout_bool": ("[launcher]\nready_timeout_s = true\n[[service]]\nname = 'sim'\n",
                     "ready_timeout_s must be a positive number, got True"),
    "launcher_type": ("launcher = 3\n[[service]]\nname = 'sim'\n", "[launcher] must be a table"),
    "launcher_key": ("[launcher]\nlisen = 'tcp/127.0.0.1:7447'\n[[service]]\nname = 'sim'\n",
                     "[launcher] unknown key(s) ['lisen']; valid: listen, ready_timeout_s"),
    "section": ("[services]\nname = 'sim'\n", "unknown section(s) ['services']"),
    "service_type": ("service = 'sim'\n", "service must be [[service]] tables, got str"),
    "service_table": ("[service]\nname = 'sim'\n", "service must be [[service]] tables, got dict"),
    "entry_type": ("service = [1]\n", "[[service]] #1 must be a table"),
    "entry_key": ("[[service]]\nname = 'sim'\nargv = []\n",
                  "[[service]] #1: unknown key(s) ['argv']; valid: name, args, required"),
    "name_type": ("[[service]]\nname = ['sim']\n", "unknown service ['sim']"),
    "args_type": ("[[service]]\nname = 'sim'\nargs = '--seed 1'\n",
                  "[[service]] #1 (sim): args must be a list of strings"),
    "args_items": ("[[service]]\nname = 'sim'\nargs = ['--seed', 1]\n",
                   "args must be a list of strings"),
    "required_type": ("[[service]]\nname = 'sim'\nrequired = 'yes'\n",
                      "required must be true or false"),
    "no_sim": ("[[service]]\nname = 'planner'\n", "the stack needs a sim service"),
    "twice": ("[[service]]\nname = 'sim'\n[[service]]\nname = 'sim'\n", "listed twice"),
    "toml": ("[launcher\n", "not valid TOML"),
}


@pytest.mark.parametrize("case", list(STACKS))
def test_bad_stack_file_is_one_line(case: str, tmp_path: Path) -> None:
    text, expected = STACKS[case]
    with pytest.raises(StackError) as err:
        stackmod.parse(text, "stack.toml")
    message = one_line(str(err.value))
    assert message.startswith("stack.toml: ") and expected in message, message
    path = tmp_path / "stack.toml"
    path.write_text(text)
    with pytest.raises(StackError, match="stack.toml"):
        stackmod.load(path)


# ------------------------------------------------------------------- scenario overrides
SCENARIO_OVERRIDES = [
    ({"vehicles_count": "50"}, "vehicles_count='50' is not a number"),
    ({"vehicles_count": None}, "is not a number"),
    ({"vehicles_count": [50]}, "is not a number"),
    ({"lanes_count": True}, "lanes_count=True is not a number"),
    ({"lanes_count": 2.5}, "lanes_count=2.5 must be an integer"),
    ({"vehicles_count": math.inf}, "vehicles_count=inf out of range [0, 200]"),
    ({"vehicles_count": math.nan}, "vehicles_count=nan out of range"),
    ({"duration": -math.inf}, "duration=-inf out of range"),
    ({"vehicles_density": math.nan}, "vehicles_density=nan out of range"),
    ({"duration": 10**400}, "out of range"),
    ({"duration": "30"}, "is not a number"),
    ({"ego_spacing": {"m": 1}}, "is not a number"),
    ({"density": 2.0}, "unknown scenario option 'density'; valid: duration, ego_spacing"),
]


@pytest.mark.parametrize(("overrides", "expected"), SCENARIO_OVERRIDES)
def test_bad_scenario_override_is_one_line(overrides: dict, expected: str) -> None:
    for name in SCENARIOS:
        with pytest.raises(ScenarioError) as err:
            get_scenario(name, **overrides)
        message = one_line(str(err.value))
        assert expected in message, message
    with pytest.raises(ScenarioError, match="unknown scenario 'highway'; valid: "):
        get_scenario("highway")
    assert get_scenario("merge", vehicles_count=10.0).overrides["vehicles_count"] == 10


# --------------------------------------------------------------------- prompt sandbox
ESCAPES = {
    "mro_subclasses": ("{{ ''.__class__.__mro__[1].__subclasses__() }}",
                       "sandbox violation: access to attribute '__class__' of 'str' object is unsafe"),
    "cycler_globals": ("{{ cycler.__init__.__globals__ }}",
                       "sandbox violation: access to attribute '__init__'"),
    "joiner_os": ("{{ joiner.__init__.__globals__.os.system('touch {marker}') }}",
                  "sandbox violation: access to attribute '__init__'"),
    "private_attr": ("{{ self._TemplateReference__context }}",
                     "sandbox violation: access to attribute '_TemplateReference__context'"),
    "dunder_dict": ("{{ self.__dict__ }}", "sandbox violation: access to attribute '__dict__'"),
    "private_missing": ("{{ weights[0]._name }}", "undefined: 'dict object' has no attribute '_name'"),
    "bound_self": ("{{ {}.update.__self__ }}", "sandbox violation: access to attribute '__self__'"),
    "import_os": ("{% import os %}", "syntax error: expected token 'as'"),
    "import_file": ("{% import 'os' as os %}", "template 'os' not found: include and import may "
                                               "only name files inside"),
    "include_parent": ("{% include '../pyproject.toml' %}", "template '../pyproject.toml' not found"),
    "include_abs": ("{% include '/etc/passwd' %}", "template '/etc/passwd' not found"),
    # resource exhaustion: each would allocate a gigabyte or spin for minutes
    "repeat_string": ("{{ 'a' * 10**9 }}", "sandbox violation: repetition longer than 100000"),
    "repeat_list": ("{{ ([1] * 10**8)|length }}", "sandbox violation: repetition longer than 100000"),
    "huge_power": ("{{ 2 ** 100000000 }}", "sandbox violation: exponents above 64"),
    "center_filter": ("{{ 'a'|center(10**9) }}", "sandbox violation: numbers above 100000"),
    "center_method": ("{{ 'a'.center(10**9) }}", "sandbox violation: numbers above 100000"),
    "doubling": ("{% set s = namespace(v='ab') %}{% for i in range(40) %}{% set s.v = s.v ~ s.v %}"
                 "{% endfor %}{{ s.v|length }}", "sandbox violation: "),
    "doubling_set": ("{% set a = 'ab' %}" + "{% set a = a ~ a %}" * 40 + "{{ a|length }}",
                     "sandbox violation: values longer than 100000"),
    "format_width": ("{{ '%01000000000d' % 1 }}", "sandbox violation: format widths above 100000"),
    "format_method": ("{{ '{:>1000000000}'.format(1) }}", "sandbox violation: format widths above"),
    "format_filter": ("{{ '%01000000000d'|format(1) }}", "sandbox violation: format widths above"),
    "join_of_repeats": ("{{ (['a' * 99999] * 99999)|join }}",
                        "sandbox violation: repetition longer than 100000"),
    "join_of_a_generator": ("{{ range(1000)|map('string')|map('center', 99999)|join }}",
                            "sandbox violation: iterating past 100000 characters"),
    "method_join_of_a_generator": ("{{ ''.join(range(1000)|map('string')|map('center', 99999)) }}",
                                   "sandbox violation: iterating past 100000 characters"),
    "list_of_a_generator": ("{{ (range(1000)|map('string')|map('center', 99999)|list)|length }}",
                            "sandbox violation: iterating past 100000 characters"),
    "busy_loops": ("{% for a in [1] * 1000 %}{% for b in [1] * 1000 %}{% for c in [1] * 1000 %}"
                   "{% endfor %}{% endfor %}{% endfor %}", "sandbox violation: rendering took longer than 1 s"),
    "nested_ranges": ("{% for i in range(100000) %}{% for j in range(100000) %}{% endfor %}{% endfor %}",
                      "sandbox violation: range() calls of one render may yield at most 100000"),
}
INJECT_AT_LINE = 7  # a plain-text line of prompts/system.md.j2


@pytest.mark.parametrize("case", list(ESCAPES))
def test_prompt_template_cannot_escape_the_sandbox(case: str, tmp_path: Path) -> None:
    template, expected = ESCAPES[case]
    marker = tmp_path / "escaped"
    directory = tmp_path / "prompts"
    shutil.copytree(DEFAULT_TEMPLATE_DIR, directory)
    system = directory / "system.md.j2"
    lines = system.read_text().splitlines()
    lines.insert(INJECT_AT_LINE - 1, "Note: " + template.replace("{marker}", str(marker)))
    system.write_text("\n".join(lines) + "\n")
    with pytest.raises(PromptTemplateError) as err:
        PromptBuilder(directory).render_system()
    message = one_line(str(err.value))
    assert message.startswith(f"{system}:{INJECT_AT_LINE}: "), message  # file and line
    assert err.value.file == str(system) and err.value.line == INJECT_AT_LINE
    assert expected in message, message
    assert not marker.exists()


def test_prompt_longer_than_the_limit_is_one_line(tmp_path: Path) -> None:
    directory = tmp_path / "prompts"
    shutil.copytree(DEFAULT_TEMPLATE_DIR, directory)
    system = directory / "system.md.j2"
    # few loop turns of a long literal: the size limit trips, not the render-time one (a slow machine)
    system.write_text(system.read_text() + "{% for i in range(1100) %}" + "0123456789" * 10 + "{% endfor %}\n")
    with pytest.raises(PromptTemplateError) as err:
        PromptBuilder(directory).render_system()
    assert one_line(str(err.value)) == (
        f"{system}: sandbox violation: rendered prompt has more than 100000 characters")


# ---------------------------------------------------------------------- image limits
MESSAGES = [{"role": "system", "content": "s"}, {"role": "user", "content": "q"}]


def test_jpeg_size_reads_the_header_only() -> None:
    jpeg = tiny_jpeg(16, 12)
    assert jpeg_size(jpeg) == (16, 12)
    assert jpeg_size(jpeg_claiming(jpeg, 60000, 2)) == (60000, 2)
    assert jpeg_size(b"\xff\xd8" + bytes(range(256))) is None  # not a real header: unknown
    assert jpeg_size(b"PNG") is None and jpeg_size(jpeg[:20]) is None


def test_oversized_camera_frame_rejected_with_one_line() -> None:
    jpeg = tiny_jpeg()
    limit_mib = MAX_IMAGE_BYTES // 2**20
    cases = [
        (dict(jpeg=jpeg + bytes(MAX_IMAGE_BYTES)), f"over the {limit_mib} MiB image limit"),
        (dict(width=MAX_IMAGE_SIDE_PX + 1), f"over the {MAX_IMAGE_SIDE_PX} px a side image limit"),
        (dict(height=60000), "60000 is over the 4096 px a side"),
        (dict(jpeg=jpeg_claiming(jpeg, 60000, 60000)), "60000x60000 px, over the 4096 px a side"),
    ]
    base = dict(step=1, sim_time_s=0.1, jpeg=jpeg, width=16, height=12)
    for change, expected in cases:
        with pytest.raises(ValueError) as err:
            CameraFrame(**{**base, **change})
        assert expected in one_line(str(err.value)), err.value
        # the same frame arriving on the bus is dropped as invalid, with that reason
        payload = msgspec.msgpack.encode({**base, **change})
        with pytest.raises(busmod.DecodeFailure) as failure:
            busmod.decode(CameraFrame, payload, busmod.encoding_tag(CameraFrame))
        assert failure.value.kind == "invalid" and expected in failure.value.detail
    at_limit = jpeg_claiming(jpeg, MAX_IMAGE_SIDE_PX, MAX_IMAGE_SIDE_PX)  # inclusive
    assert CameraFrame(**{**base, "jpeg": at_limit, "width": 4096, "height": 4096})


def test_oversized_backend_image_rejected_before_decoding(monkeypatch: pytest.MonkeyPatch) -> None:
    jpeg = tiny_jpeg()
    decoded: list[int] = []
    real_imdecode = cv2.imdecode
    monkeypatch.setattr(cv2, "imdecode", lambda *a: decoded.append(1) or real_imdecode(*a))
    sent: list[httpx.Request] = []
    openai = OpenAIBackend("http://vlm.invalid/v1", "m")
    openai._client = httpx.Client(transport=httpx.MockTransport(lambda r: sent.append(r)))
    for backend in (MockBackend(), openai):
        for image, expected in ((jpeg_claiming(jpeg, 5000, 5000), "5000x5000 px, over the 4096 px"),
                                (jpeg + bytes(MAX_IMAGE_BYTES), "MiB image limit")):
            with pytest.raises(BackendError) as err:
                backend.ask(image, MESSAGES, {}, 1.0)
            assert err.value.code == "image" and expected in one_line(str(err.value))
    assert not decoded and not sent  # refused before any decoding or request
    assert MockBackend().ask(jpeg, MESSAGES, {}, 1.0).backend == "mock"  # a normal one passes


# ------------------------------------------------------------------------- checkpoints
TINY = dict(down_dims=(16, 32), time_embed_dim=16, scene_dim=16, history_dim=16, kinematics_dim=8,
            agent_embed_dim=16, attn_heads=2)


@pytest.fixture(scope="module")
def checkpoint(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, dict[str, torch.Tensor]]:
    from services.planner.diffusion.checkpoint import save_checkpoint
    from services.planner.diffusion.config import PlannerConfig
    from services.planner.diffusion.policy import DiffusionPlanner

    torch.manual_seed(0)
    model = DiffusionPlanner(PlannerConfig(**TINY))
    path = tmp_path_factory.mktemp("ckpt") / "planner.pt"
    save_checkpoint(path, model, data_hash="abc", metrics={"loss": 0.5})
    return path, {k: v.clone() for k, v in model.state_dict().items()}


class WritesAFile:
    """A pickle payload that creates ``path`` when unpickled (no shell involved)."""

    def __init__(self, path: Path) -> None:
        self.path = str(path)

    def __reduce__(self):
        return (builtins.exec, (f"open({self.path!r}, 'w').write('pwned')",))


@pytest.mark.filterwarnings("ignore:Detected pickle protocol")
def test_malicious_pickle_checkpoint_never_runs(tmp_path: Path) -> None:
    from services.planner.diffusion.checkpoint import CheckpointError, load_checkpoint

    marker = tmp_path / "pwned"
    payload = WritesAFile(marker)
    files = {
        "torch_zip": lambda p: torch.save({"format": payload}, p),
        "nested": lambda p: torch.save({"model": {"w": torch.zeros(1), "x": payload}}, p),
        "legacy_pickle": lambda p: p.write_bytes(pickle.dumps(payload)),
        "legacy_protocol_2": lambda p: p.write_bytes(pickle.dumps({"format": payload}, protocol=2)),
    }
    for name, write in files.items():
        path = tmp_path / f"{name}.pt"
        write(path)
        with pytest.raises(CheckpointError) as err:
            load_checkpoint(path)
        message = one_line(str(err.value))
        assert message.startswith(f"{path}: not a readable checkpoint"), message
        assert not marker.exists(), name
    pickle.loads((tmp_path / "legacy_pickle.pt").read_bytes())  # the payload is live:
    assert marker.read_text() == "pwned"  # plain pickle would have run it


def test_tampered_checkpoint_is_one_line(checkpoint: tuple[Path, dict], tmp_path: Path) -> None:
    from services.planner.diffusion.checkpoint import CheckpointError, load_checkpoint

    path, state = checkpoint
    data = path.read_bytes()
    rng = random.Random(5)
    outcomes = {"refused": 0, "identical": 0}
    for i in range(24):  # flipped bytes anywhere: refused, or (zip padding) the same model
        damaged = bytearray(data)
        for _ in range(rng.randint(1, 3)):
            damaged[rng.randrange(len(damaged))] ^= 1 << rng.randrange(8)
        target = tmp_path / f"flip{i}.pt"
        target.write_bytes(bytes(damaged))
        try:
            model = load_checkpoint(target)
        except CheckpointError as err:
            assert one_line(str(err)).startswith(str(target))
            outcomes["refused"] += 1
            continue
        loaded = model.state_dict()
        assert loaded.keys() == state.keys()
        assert all(torch.equal(loaded[k], state[k]) for k in state)  # never a silently other model
        outcomes["identical"] += 1
    print(f"\nbyte flips: {outcomes}")
    assert outcomes["refused"] >= 18

    payload = torch.load(path, weights_only=True)

    def first_float(p: dict) -> torch.Tensor:
        return next(v for v in p["model"].values() if v.is_floating_point() and v.numel())

    edits: dict[str, Callable[[dict], object]] = {  # each returns what to save
        "missing key(s) model": lambda p: {k: v for k, v in p.items() if k != "model"},
        "expected a dict": lambda p: [1, 2],
        "'model' lacks tensor(s)": lambda p: {**p, "model": dict(list(p["model"].items())[1:])},
        "'model' has unexpected tensor(s) extra": lambda p: {
            **p, "model": {**p["model"], "extra": torch.zeros(1)}},
        "contains NaN or inf": lambda p: (first_float(p).fill_(math.inf), p)[1],
        "content hash mismatch": lambda p: {**p, "data_hash": "other"},
        "format_version 1 is not supported": lambda p: {**p, "format_version": 1},  # an older file
        "unknown config field": lambda p: {**p, "config": {**p["config"], "shell": "rm -rf /"}},
    }
    for expected, edit in edits.items():
        copy = {**payload, "model": {k: v.clone() for k, v in payload["model"].items()}}
        target = tmp_path / "edited.pt"
        torch.save(edit(copy), target)
        with pytest.raises(CheckpointError) as err:
            load_checkpoint(target)
        assert expected in one_line(str(err.value)), (expected, err.value)


def test_planner_service_exits_with_one_line_on_a_bad_checkpoint(tmp_path: Path) -> None:
    from services.planner import service as planner_service

    evil = tmp_path / "evil.pt"
    marker = tmp_path / "pwned"
    torch.save({"format": WritesAFile(marker)}, evil)
    for path in (evil, tmp_path / "missing.pt"):
        args = service_args(planner_service, ["--planner", "diffusion", "--checkpoint", str(path)])
        with pytest.raises(SystemExit) as exc:
            planner_service.run(args)
        message = one_line(str(exc.value.code))
        assert message.startswith("comdrive planner: ") and str(path) in message, message
    assert not marker.exists()


# ------------------------------------------------------------------------- API keys
SECRET = "sk-test-0123456789abcdefSECRET"


@pytest.mark.parametrize("url", [
    f"openai+http://h:1/v1?model=m&api_key={SECRET}",
    f"openai+https://h/v1?api_key={SECRET}&model=m",
    f"openai+http://h:1/v1?model=m&token={SECRET}",
    f"openai+http://h:1/v1?model=m&OPENAI_API_KEY={SECRET}",
    f"openai+http://user:{SECRET}@h:1/v1?model=m",
    f"openai+http://{SECRET}@h:1/v1?model=m",
    f"openai+http://h:1/v1?model=m&api_key_env={SECRET}",  # the key itself instead of a name
    f"openai+http://h:1/v1?model=m&{SECRET}",
    f"ollama://h:1/m?api_key={SECRET}",
])
def test_api_key_never_taken_from_the_url(url: str) -> None:
    with pytest.raises(ValueError) as err:
        make_backend(url)
    message = one_line(str(err.value))
    assert SECRET not in message and "SECRET" not in message, message
    assert "api_key_env" in message, message
    assert message.startswith("invalid backend '")


def test_api_key_from_the_environment_never_shows(monkeypatch: pytest.MonkeyPatch,
                                                  caplog: pytest.LogCaptureFixture) -> None:
    from services.style import service as style_service

    caplog.set_level(logging.DEBUG)
    monkeypatch.setenv("COMDRIVE_TEST_KEY", SECRET)
    seen: list[str] = []

    class Handler(http.server.BaseHTTPRequestHandler):
        def log_message(self, *args: object) -> None:
            pass

        def do_POST(self) -> None:  # noqa: N802 (http.server API)
            self.rfile.read(int(self.headers.get("Content-Length", 0)))
            seen.append(self.headers.get("Authorization", ""))
            if len(seen) == 1:  # a server that echoes the key into its error text
                status, body = 401, {"error": {"message": f"Incorrect API key {SECRET}"}}
            else:
                status, body = 200, {"choices": [{"message": {"content": "{}"}}]}
            payload = json.dumps(body).encode()
            self.send_response(status)
            self.send_header("Content-Type", "application/json")
            self.send_header("Content-Length", str(len(payload)))
            self.end_headers()
            self.wfile.write(payload)

    httpd = http.server.ThreadingHTTPServer(("127.0.0.1", 0), Handler)
    threading.Thread(target=httpd.serve_forever, kwargs={"poll_interval": 0.05}, daemon=True).start()
    port = httpd.server_address[1]
    backend = make_backend(f"openai+http://127.0.0.1:{port}/v1?model=m&api_key_env=COMDRIVE_TEST_KEY")
    try:
        with pytest.raises(BackendError) as err:
            backend.ask(tiny_jpeg(), MESSAGES, {}, 5.0)
        answer = backend.ask(tiny_jpeg(), MESSAGES, {}, 5.0)
    finally:
        backend.close()
        httpd.shutdown()
        httpd.server_close()
    assert err.value.code == "http" and "[redacted]" in str(err.value)
    assert seen == [f"Bearer {SECRET}"] * 2  # the key is sent, as a header only
    shown = [str(err.value), err.value.reason, repr(err.value), repr(backend), str(backend),
             repr(answer), *(r.getMessage() for r in caplog.records)]
    assert all(SECRET not in text for text in shown), [t for t in shown if SECRET in t]
    assert "api_key=set" in repr(backend)
    # the style service refuses a key in --backend with one line that never shows it
    args = service_args(style_service, ["--backend", f"openai+http://h:1/v1?model=m&api_key={SECRET}"])
    with pytest.raises(SystemExit) as exc:
        style_service.run(args)
    message = one_line(str(exc.value.code))
    assert message.startswith("comdrive style: invalid backend") and SECRET not in message


# --------------------------------------------------------------------------- launcher
SUBPROCESS_CALLS = {"Popen", "run", "call", "check_call", "check_output"}
SHELL_CALLS = {("subprocess", "getoutput"), ("subprocess", "getstatusoutput"), ("os", "system"),
               ("os", "popen")}


def _calls(tree: ast.AST) -> Iterator[tuple[str, str, ast.Call]]:
    for node in ast.walk(tree):
        if isinstance(node, ast.Call) and isinstance(node.func, ast.Attribute) \
                and isinstance(node.func.value, ast.Name):
            yield node.func.value.id, node.func.attr, node


def test_launcher_never_uses_a_shell() -> None:
    launch = REPO / "services" / "launch"
    popens = []
    for path in (launch / "up.py", launch / "processes.py"):  # the launcher and its child processes
        for module, name, call in _calls(ast.parse(path.read_text(), str(path))):
            assert (module, name) not in SHELL_CALLS, f"{path}:{call.lineno}: {module}.{name} runs a shell"
            if module == "subprocess" and name in SUBPROCESS_CALLS:
                popens.append(call)
                for kw in call.keywords:
                    if kw.arg == "shell":
                        assert isinstance(kw.value, ast.Constant) and kw.value.value is False, \
                            f"{path}:{call.lineno}: shell={ast.unparse(kw.value)}"
                    assert kw.arg is not None, f"{path}:{call.lineno}: **kwargs could carry shell=True"
                argv = call.args[0] if call.args else next(k.value for k in call.keywords if k.arg == "args")
                assert not isinstance(argv, (ast.Constant, ast.JoinedStr, ast.BinOp)), \
                    f"{path}:{call.lineno}: argv is a string: {ast.unparse(argv)}"
    assert popens, "the launcher starts its children with subprocess"
    up = launch / "up.py"
    tree = ast.parse(up.read_text(), str(up))
    # the argv handed to Popen is built as a list, never a string
    builders = [n for n in ast.walk(tree) if isinstance(n, ast.FunctionDef) and n.name == "_service_argv"]
    assert builders
    returns = [n.value for n in ast.walk(builders[0]) if isinstance(n, ast.Return)]
    assert returns and all(isinstance(r, ast.List) for r in returns)
    # and nothing in services/ asks for a shell
    for path in (REPO / "services").rglob("*.py"):
        for module, name, call in _calls(ast.parse(path.read_text(), str(path))):
            assert (module, name) not in SHELL_CALLS, f"{path}:{call.lineno}"
            for kw in call.keywords:
                if kw.arg == "shell":
                    assert isinstance(kw.value, ast.Constant) and kw.value.value is False, \
                        f"{path}:{call.lineno}: shell={ast.unparse(kw.value)}"


def test_launcher_child_gets_an_argv_list(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    from services.launch import processes, up

    recorded: list[tuple[object, dict]] = []

    class FakePopen:
        pid = -1

        def __init__(self, argv, **kwargs):
            recorded.append((argv, kwargs))

    monkeypatch.setattr(processes.subprocess, "Popen", FakePopen)
    argv = up._service_argv("planner", ["--planner", "fts; rm -rf /"], DEFAULT_ENDPOINT,
                            ["--vehicle", "ego"])
    child = processes.Child("planner", argv, tmp_path / "planner.log", True)
    child._log.close()
    (got, kwargs), = recorded
    assert isinstance(got, list) and all(isinstance(a, str) for a in got)
    assert "fts; rm -rf /" in got  # one argument, never interpreted
    assert not kwargs.get("shell", False) and kwargs["start_new_session"]


# --------------------------------------------------------------------------- loopback
LOOPBACK = {"127.0.0.1", "localhost", "::1"}


def endpoint_host(endpoint: str) -> str:
    proto, _, address = endpoint.partition("/")
    return urlsplit(f"//{address}").hostname or ""


def test_everything_listens_on_loopback_by_default(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.delenv(busmod.ENV_CONFIG, raising=False)
    assert endpoint_host(DEFAULT_ENDPOINT) == "127.0.0.1"
    parser = argparse.ArgumentParser()
    busmod.add_bus_arguments(parser)
    args = parser.parse_args([])
    for config in (BusConfig.resolve(), BusConfig.resolve(listen=DEFAULT_ENDPOINT),
                   BusConfig.resolve(args.zenoh_config, args.zenoh_listen, args.zenoh_connect)):
        assert config.config_path is None
        endpoints = [*config.listen, *config.connect]
        assert endpoints and all(endpoint_host(e) in LOOPBACK for e in endpoints), endpoints
        zconf = config.to_zenoh()
        assert json.loads(zconf.get_json("mode")) == "peer"
        assert json.loads(zconf.get_json("scouting/multicast/enabled")) is False
        for field in ("listen/endpoints", "connect/endpoints"):
            assert all(endpoint_host(e) in LOOPBACK for e in json.loads(zconf.get_json(field)))
    assert BusConfig.resolve().listen == ("tcp/127.0.0.1:0",)
    assert BusConfig.resolve().connect == (DEFAULT_ENDPOINT,)
    stack = stackmod.load(DEPLOY / "stack.toml")
    assert endpoint_host(stack.listen) == "127.0.0.1"
    compose = yaml.safe_load((DEPLOY / "compose.yaml").read_text())
    published = {name: svc.get("ports", []) for name, svc in compose["services"].items()}
    assert not any(published.values()), published  # the router is reached inside compose only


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
