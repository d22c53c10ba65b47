"""Hardening, secrets and processes: API keys stay out of URLs, messages and logs, the launcher
never uses a shell, and nothing listens beyond loopback by default.
"""

from __future__ import annotations

import argparse
import ast
import json
import http.server
import logging
import threading
from collections.abc import Iterator
from pathlib import Path
from urllib.parse import urlsplit

import pytest
import yaml

from services.common import bus as busmod
from services.common.bus import DEFAULT_ENDPOINT, BusConfig
from services.launch import stack as stackmod
from services.style.backends import BackendError, make_backend
from tests.conftest import tiny_jpeg
from tests.hardening import DEPLOY, MESSAGES, REPO, one_line, service_args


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
