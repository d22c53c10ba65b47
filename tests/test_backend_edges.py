"""What a VLM server can send back that must not hurt us: a key echoed into a good answer, a
redirect, JSON nested past the decoder's stack, a huge model name (services/style/backends/http.py)."""

from __future__ import annotations

import http.server
import json
import threading
from collections.abc import Iterator

import pytest

from services.style.backends import BackendError, make_backend
from services.style.backends import http as http_backends
from tests.conftest import tiny_jpeg

SECRET = "sk-edge-0123456789abcdefSECRET"
MESSAGES = [{"role": "system", "content": "s"}, {"role": "user", "content": "q"}]


class Script(list):
    """The (status, body) answers still to give, in order; ``port`` the server's."""

    port = 0


@pytest.fixture
def server() -> Iterator[Script]:
    """A local server that answers each POST with the next (status, body) of the script."""
    script = Script()

    class Handler(http.server.BaseHTTPRequestHandler):
        def log_message(self, *args: object) -> None:
            pass

        def do_POST(self) -> None:  # noqa: N802 (http.server API)
            self.rfile.read(int(self.headers.get("Content-Length", 0)))
            status, body = script.pop(0)
            self.send_response(status)
            self.send_header("Content-Type", "application/json")
            if 300 <= status < 400:
                self.send_header("Location", "http://127.0.0.1:1/elsewhere")
            self.send_header("Content-Length", str(len(body)))
            self.end_headers()
            self.wfile.write(body)

    httpd = http.server.ThreadingHTTPServer(("127.0.0.1", 0), Handler)
    threading.Thread(target=httpd.serve_forever, kwargs={"poll_interval": 0.05}, daemon=True).start()
    script.port = httpd.server_address[1]
    try:
        yield script
    finally:
        httpd.shutdown()
        httpd.server_close()


def _answer(content: str, model: str = "m") -> bytes:
    return json.dumps({"model": model, "choices": [{"message": {"content": content}}]}).encode()


def _openai(server, monkeypatch: pytest.MonkeyPatch):
    monkeypatch.setenv("COMDRIVE_EDGE_KEY", SECRET)
    return make_backend(f"openai+http://127.0.0.1:{server.port}/v1?model=m&api_key_env=COMDRIVE_EDGE_KEY")


def test_a_key_echoed_into_a_successful_answer_is_redacted(server, monkeypatch: pytest.MonkeyPatch) -> None:
    server.append((200, _answer(f'{{"style": "aggressive", "rationale": "key {SECRET}"}}', model=f"m-{SECRET}")))
    backend = _openai(server, monkeypatch)
    try:
        answer = backend.ask(tiny_jpeg(), MESSAGES, {}, 5.0)
    finally:
        backend.close()
    assert SECRET not in answer.text and SECRET not in answer.model and SECRET not in repr(answer)
    assert "[redacted]" in answer.text


@pytest.mark.parametrize("status", [301, 302, 307, 308])
def test_a_redirect_with_a_valid_body_is_an_error(server, status: int) -> None:
    server.append((status, _answer('{"style": "aggressive"}')))
    backend = make_backend(f"ollama://127.0.0.1:{server.port}/llava")
    try:
        with pytest.raises(BackendError) as err:
            backend.ask(tiny_jpeg(), MESSAGES, {}, 5.0)
    finally:
        backend.close()
    assert err.value.code == "http" and f"HTTP {status}" in err.value.reason


@pytest.mark.parametrize("status", [200, 500])
def test_json_nested_past_the_stack_is_the_backends_own_error(server, status: int) -> None:
    server.append((status, b"[" * 200_000 + b"]" * 200_000))
    backend = make_backend(f"ollama://127.0.0.1:{server.port}/llava")
    try:
        with pytest.raises(BackendError) as err:
            backend.ask(tiny_jpeg(), MESSAGES, {}, 5.0)
    finally:
        backend.close()
    assert err.value.code in ("bad_response", "http") and "\n" not in err.value.reason
    assert len(err.value.reason) < 400


def test_the_servers_model_name_is_capped(server) -> None:
    server.append((200, json.dumps({"model": "x" * 100_000, "message": {"content": "{}"}}).encode()))
    backend = make_backend(f"ollama://127.0.0.1:{server.port}/llava")
    try:
        answer = backend.ask(tiny_jpeg(), MESSAGES, {}, 5.0)
    finally:
        backend.close()
    assert len(answer.model) <= http_backends.MAX_MODEL_CHARS
