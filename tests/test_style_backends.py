"""VQA backends: URL parsing, the HTTP wire formats against real loopback servers, the mock."""

from __future__ import annotations

import base64
import json
import socket
import threading
import time
from collections import Counter
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer
from typing import Any

import cv2
import httpx
import numpy as np
import pytest

from services.style import backends
from services.style.answer import Decision, Rejection, answer_schema, parse_answer
from services.style.backends import (
    Backend,
    BackendAnswer,
    BackendError,
    MockBackend,
    OllamaBackend,
    OpenAIBackend,
    make_backend,
    redact_url,
)
from tests.conftest import free_port, wait_until

VALID_TEXT = json.dumps(
    {
        "style": "conservative",
        "adjustments": [{"weight": "w_coll", "level": "I", "factor": 2.0}],
        "rationale": "dense traffic",
    }
)
MESSAGES = [
    {"role": "system", "content": "You advise on driving style."},
    {"role": "user", "content": "example scene"},
    {"role": "assistant", "content": VALID_TEXT},
    {"role": "user", "content": "current scene"},
]


def _jpeg(image_rgb: np.ndarray) -> bytes:
    ok, buf = cv2.imencode(".jpg", cv2.cvtColor(image_rgb, cv2.COLOR_RGB2BGR))
    assert ok
    return buf.tobytes()


@pytest.fixture(scope="module")
def tiny_jpeg() -> bytes:
    return _jpeg(np.full((32, 32, 3), 100, np.uint8))


# ----------------------------------------------------------------------------- fake servers
class FakeServer:
    """A loopback server speaking Ollama's /api/chat or OpenAI's /v1/chat/completions.

    It checks every request (one base64 JPEG on the last user message, the schema, the model,
    the auth header) and answers 400 with the violation when a check fails; ``mode`` picks
    the answer: ok | malformed | slow | 500 | 404 | no_content.
    """

    def __init__(self, api: str, model: str, schema: dict, api_key: str | None = None) -> None:
        self.api, self.model, self.schema, self.api_key = api, model, schema, api_key
        self.mode = "ok"
        self.slow_s = 1.0
        self.requests: list[dict[str, Any]] = []
        self.problems: list[str] = []
        fake = self

        class Handler(BaseHTTPRequestHandler):
            def log_message(self, *args: Any) -> None:  # keep pytest output clean
                pass

            def do_POST(self) -> None:  # noqa: N802 (http.server API)
                body = self.rfile.read(int(self.headers.get("Content-Length", 0)))
                fake.handle(self, body)

        self.httpd = ThreadingHTTPServer(("127.0.0.1", 0), Handler)
        self.httpd.daemon_threads = True
        self.port = self.httpd.server_address[1]
        self.thread = threading.Thread(
            target=self.httpd.serve_forever, kwargs={"poll_interval": 0.05}, daemon=True
        )
        self.thread.start()

    def close(self) -> None:
        self.httpd.shutdown()
        self.httpd.server_close()

    # -- request checks
    @staticmethod
    def _decode_jpeg(b64: str) -> str | None:
        try:
            raw = base64.b64decode(b64, validate=True)
        except ValueError:
            return "image is not base64"
        if raw[:3] != b"\xff\xd8\xff":
            return "image is not a JPEG"
        if cv2.imdecode(np.frombuffer(raw, np.uint8), cv2.IMREAD_COLOR) is None:
            return "image does not decode"
        return None

    def check(self, path: str, headers: Any, req: Any) -> str | None:
        if not isinstance(req, dict):
            return "body is not a JSON object"
        if req.get("model") != self.model:
            return f"model {req.get('model')!r} != {self.model!r}"
        messages = req.get("messages")
        if not isinstance(messages, list) or not messages:
            return "no messages"
        user_idx = [i for i, m in enumerate(messages) if m.get("role") == "user"]
        if self.api == "ollama":
            if path != "/api/chat":
                return f"path {path}"
            if req.get("stream") is not False or req.get("keep_alive") != "10m":
                return "stream/keep_alive"
            if req.get("options", {}).get("temperature") != 0:
                return "temperature"
            if req.get("format") != self.schema:
                return "format is not the answer schema"
            images = [(i, im) for i, m in enumerate(messages) for im in m.get("images", [])]
            if len(images) != 1:
                return f"{len(images)} images"
            if images[0][0] != user_idx[-1]:
                return "image not on the last user message"
            if not all(isinstance(m.get("content"), str) for m in messages):
                return "content not text"
            return self._decode_jpeg(images[0][1])
        if path != "/v1/chat/completions":
            return f"path {path}"
        auth = headers.get("Authorization")
        want = f"Bearer {self.api_key}" if self.api_key else None
        if auth != want:
            return f"authorization {auth!r} != {want!r}"
        rf = req.get("response_format", {})
        if rf.get("type") != "json_schema":
            return "response_format.type"
        js = rf.get("json_schema", {})
        if js.get("schema") != self.schema or js.get("strict") is not True or not js.get("name"):
            return "response_format.json_schema"
        if req.get("temperature") != 0:
            return "temperature"
        parts = [
            (i, p)
            for i, m in enumerate(messages)
            if isinstance(m.get("content"), list)
            for p in m["content"]
            if p.get("type") == "image_url"
        ]
        if len(parts) != 1:
            return f"{len(parts)} images"
        if parts[0][0] != user_idx[-1]:
            return "image not on the last user message"
        url = parts[0][1]["image_url"]["url"]
        prefix = "data:image/jpeg;base64,"
        if not url.startswith(prefix):
            return "image_url is not a JPEG data URL"
        return self._decode_jpeg(url[len(prefix):])

    # -- answers
    def handle(self, handler: BaseHTTPRequestHandler, body: bytes) -> None:
        try:
            req = json.loads(body)
        except ValueError:
            req = None
        self.requests.append({"path": handler.path, "body": req})
        problem = self.check(handler.path, handler.headers, req)
        if problem:
            self.problems.append(problem)
            return self.send(handler, 400, json.dumps({"error": problem}).encode())
        mode = self.mode
        if mode == "slow":
            time.sleep(self.slow_s)
        if mode == "malformed":
            return self.send(handler, 200, b"<html>this is not json")
        if mode == "500":
            return self.send(handler, 500, json.dumps({"error": "model runner crashed"}).encode())
        if mode == "404":
            missing = {"error": f"model {self.model!r} not found"}
            return self.send(handler, 404, json.dumps(missing).encode())
        if mode == "no_content":
            return self.send(handler, 200, b"{}")
        if self.api == "ollama":
            answer = {
                "model": self.model, "created_at": "2025-01-01T00:00:00Z",
                "message": {"role": "assistant", "content": VALID_TEXT},
                "done": True, "done_reason": "stop",
                "prompt_eval_count": 321, "eval_count": 42,
            }
        else:
            answer = {
                "id": "chatcmpl-1", "object": "chat.completion", "model": self.model,
                "choices": [{"index": 0, "finish_reason": "stop",
                             "message": {"role": "assistant", "content": VALID_TEXT}}],
                "usage": {"prompt_tokens": 321, "completion_tokens": 42, "total_tokens": 363},
            }
        self.send(handler, 200, json.dumps(answer).encode())

    @staticmethod
    def send(handler: BaseHTTPRequestHandler, status: int, payload: bytes) -> None:
        try:
            handler.send_response(status)
            handler.send_header("Content-Type", "application/json")
            handler.send_header("Content-Length", str(len(payload)))
            handler.end_headers()
            handler.wfile.write(payload)
        except (BrokenPipeError, ConnectionResetError):  # the client gave up (timeout test)
            pass


@pytest.fixture(autouse=True)
def _no_proxy(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("NO_PROXY", "127.0.0.1,localhost")


@pytest.fixture
def ollama_server():
    server = FakeServer("ollama", "llama3.2-vision:11b", answer_schema())
    yield server
    server.close()


@pytest.fixture
def openai_server():
    server = FakeServer("openai", "Llama-3.2-11B-Vision", answer_schema(), api_key="sk-test")
    yield server
    server.close()


# ----------------------------------------------------------------------------- ollama
def test_ollama_wire_format_and_answer(ollama_server: FakeServer, tiny_jpeg: bytes) -> None:
    backend = make_backend(f"ollama://127.0.0.1:{ollama_server.port}/")
    assert isinstance(backend, OllamaBackend) and isinstance(backend, Backend)
    answer = backend.ask(tiny_jpeg, MESSAGES, answer_schema(), timeout_s=5.0)
    assert ollama_server.problems == []
    assert answer.text == VALID_TEXT
    assert (answer.prompt_tokens, answer.completion_tokens) == (321, 42)
    assert answer.backend == "ollama" and answer.model == "llama3.2-vision:11b"
    assert answer.latency_s > 0
    assert isinstance(parse_answer(answer.text), Decision)
    sent = ollama_server.requests[0]["body"]["messages"]
    assert [m["content"] for m in sent] == [m["content"] for m in MESSAGES]
    assert "images" not in MESSAGES[-1]  # the caller's list is not modified
    backend.close()


def test_ollama_model_from_url(ollama_server: FakeServer, tiny_jpeg: bytes) -> None:
    ollama_server.model = "llava:7b"
    backend = make_backend(f"ollama://127.0.0.1:{ollama_server.port}/llava:7b")
    assert backend.ask(tiny_jpeg, MESSAGES, answer_schema(), 5.0).model == "llava:7b"
    assert ollama_server.problems == []


def test_fake_server_catches_protocol_violations(ollama_server: FakeServer, tiny_jpeg: bytes) -> None:
    """The checks above can fail: a request with two images or no schema is refused."""
    backend = OllamaBackend(f"http://127.0.0.1:{ollama_server.port}")
    body = backend.request_body(tiny_jpeg, MESSAGES, answer_schema(), last_user=3)
    body["messages"][1]["images"] = body["messages"][3]["images"]
    r = httpx.post(f"http://127.0.0.1:{ollama_server.port}/api/chat", json=body)
    assert r.status_code == 400 and "2 images" in r.text
    with pytest.raises(BackendError, match="format is not the answer schema"):
        backend.ask(tiny_jpeg, MESSAGES, {"type": "object"}, 5.0)


@pytest.mark.parametrize(
    ("mode", "code", "text"),
    [
        ("malformed", "bad_response", "non-JSON"),
        ("500", "http", "HTTP 500"),
        ("404", "http", "HTTP 404"),
        ("no_content", "bad_response", "message.content"),
    ],
)
def test_ollama_failures(ollama_server: FakeServer, tiny_jpeg: bytes, mode: str, code: str,
                         text: str) -> None:
    ollama_server.mode = mode
    backend = make_backend(f"ollama://127.0.0.1:{ollama_server.port}")
    with pytest.raises(BackendError) as info:
        backend.ask(tiny_jpeg, MESSAGES, answer_schema(), 5.0)
    assert info.value.code == code and text in info.value.reason
    assert "\n" not in str(info.value)


def test_ollama_timeout(ollama_server: FakeServer, tiny_jpeg: bytes) -> None:
    ollama_server.mode = "slow"
    backend = make_backend(f"ollama://127.0.0.1:{ollama_server.port}")
    t0 = time.perf_counter()
    with pytest.raises(BackendError) as info:
        backend.ask(tiny_jpeg, MESSAGES, answer_schema(), timeout_s=0.2)
    assert info.value.code == "timeout"
    assert time.perf_counter() - t0 < ollama_server.slow_s


def test_connection_refused(tiny_jpeg: bytes) -> None:
    port = free_port()  # nobody listens there now
    with pytest.raises(BackendError) as info:
        make_backend(f"ollama://127.0.0.1:{port}").ask(tiny_jpeg, MESSAGES, {}, 2.0)
    assert info.value.code == "connect"


# ----------------------------------------------------------------------------- openai
def _openai_url(server: FakeServer) -> str:
    return f"openai+http://127.0.0.1:{server.port}/v1?model=Llama-3.2-11B-Vision"


def test_openai_wire_format_and_answer(openai_server: FakeServer, tiny_jpeg: bytes,
                                       monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("MY_KEY", "sk-test")
    backend = make_backend(
        f"openai+http://127.0.0.1:{openai_server.port}/v1?model=Llama-3.2-11B-Vision&api_key_env=MY_KEY"
    )
    assert isinstance(backend, OpenAIBackend)
    answer = backend.ask(tiny_jpeg, MESSAGES, answer_schema(), 5.0)
    assert openai_server.problems == []
    assert answer == BackendAnswer(
        text=VALID_TEXT, latency_s=answer.latency_s, prompt_tokens=321, completion_tokens=42,
        model="Llama-3.2-11B-Vision", backend="openai",
    )
    last = openai_server.requests[0]["body"]["messages"][-1]["content"]
    assert last[0] == {"type": "text", "text": "current scene"}


def test_openai_no_key_no_header(openai_server: FakeServer, tiny_jpeg: bytes,
                                 monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.delenv("OPENAI_API_KEY", raising=False)
    openai_server.api_key = None
    backend = make_backend(_openai_url(openai_server))
    backend.ask(tiny_jpeg, MESSAGES, answer_schema(), 5.0)
    assert openai_server.problems == []
    # and with the default variable set, the header is sent
    monkeypatch.setenv("OPENAI_API_KEY", "sk-test")
    openai_server.api_key = "sk-test"
    backend = make_backend(_openai_url(openai_server))
    backend.ask(tiny_jpeg, MESSAGES, answer_schema(), 5.0)
    assert openai_server.problems == []


@pytest.mark.parametrize(
    ("mode", "code"), [("malformed", "bad_response"), ("500", "http"), ("404", "http"),
                       ("no_content", "bad_response"), ("slow", "timeout")],
)
def test_openai_failures(openai_server: FakeServer, tiny_jpeg: bytes, mode: str, code: str,
                         monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("OPENAI_API_KEY", "sk-test")
    openai_server.mode = mode
    backend = make_backend(_openai_url(openai_server))
    with pytest.raises(BackendError) as info:
        backend.ask(tiny_jpeg, MESSAGES, answer_schema(), timeout_s=0.3)
    assert info.value.code == code, info.value.reason
    assert openai_server.problems == []


# ----------------------------------------------------------------------------- URLs
@pytest.mark.parametrize(
    "url",
    [
        "mock://", "mock://?seed=3&latency_s=0.5&malformed=0.3&unknown_weight=0.2"
        "&out_of_range=0.2&hang=0.1", "ollama://gpu-box:11434/llama3.2-vision:11b",
        "ollama://localhost", "openai+https://api.example.com/v1?model=gpt-4o-mini",
        "openai+http://127.0.0.1:8000/v1?model=meta-llama/Llama-3.2-11B-Vision-Instruct",
    ],
)
def test_make_backend_valid(url: str) -> None:
    backend = make_backend(url)
    assert isinstance(backend, Backend)
    backend.close()


def test_make_backend_parsed_fields() -> None:
    b = make_backend("ollama://gpu-box/")
    assert (b.base_url, b.model) == ("http://gpu-box:11434", "llama3.2-vision:11b")
    o = make_backend("openai+https://api.example.com/v1/?model=m")
    assert (o.base_url, o.model) == ("https://api.example.com:443/v1", "m")
    m = make_backend("mock://?hang=0.25&seed=7&latency_s=1.5")
    assert m.probabilities["hang"] == 0.25 and m.seed == 7 and m.latency_s == 1.5


@pytest.mark.parametrize(
    ("url", "why"),
    [
        ("gpt4", "SCHEME"), ("ftp://x", "unknown scheme"), ("mock://?colour=red", "'colour'"),
        ("mock://?malformed=1.5", "outside"), ("mock://?hang=abc", "not a number"),
        ("mock://?seed=1.5", "not an integer"), ("mock://host", "no host"),
        ("mock://?hang=0.1&hang=0.2", "twice"), ("ollama:///llava", "HOST"),
        ("ollama://h:99999/m", "port"), ("ollama://h/m?temperature=1", "'temperature'"),
        ("openai+http://h:8000/v1", "model"), ("openai+http://h:8000/v1?model=m&key=x", "'key'"),
    ],
)
def test_make_backend_invalid(url: str, why: str) -> None:
    with pytest.raises(ValueError) as info:
        make_backend(url)
    message = str(info.value)
    assert why in message and "valid forms" in message
    # the URL is quoted back, with any secret-looking value masked
    assert repr(url) in message or ("***" in message and "key=x" not in message)
    assert "\n" not in message


def test_request_validation(tiny_jpeg: bytes) -> None:
    backend = make_backend("mock://")
    with pytest.raises(ValueError, match="JPEG"):
        backend.ask(b"\x89PNG....", MESSAGES, {}, 1.0)
    with pytest.raises(ValueError, match="user message"):
        backend.ask(tiny_jpeg, [{"role": "system", "content": "x"}], {}, 1.0)
    with pytest.raises(ValueError, match="exactly 'role' and 'content'"):
        backend.ask(tiny_jpeg, [{"role": "user", "content": "x", "images": ["..."]}], {}, 1.0)


# ----------------------------------------------------------------------------- mock
def _render(density: float, vehicles_count: int) -> bytes:
    import gymnasium
    import highway_env  # noqa: F401  (registers the environments)

    env = gymnasium.make(
        "highway-v0",
        render_mode="rgb_array",
        config={
            "screen_width": 560, "screen_height": 560, "scaling": 5.5,
            "centering_position": [0.3, 0.5], "vehicles_density": density,
            "vehicles_count": vehicles_count,
        },
    )
    try:
        env.reset(seed=0)
        frame = env.render()  # (560, 560, 3) RGB uint8
    finally:
        env.close()
    assert frame.std() > 1.0, "flat frame: is SDL_VIDEODRIVER=dummy set?"
    return _jpeg(frame)


@pytest.fixture(scope="module")
def frames() -> dict[str, bytes]:
    return {"empty": _render(1.0, 0), "dense": _render(2.5, 50)}


def test_mock_reads_the_image(frames: dict[str, bytes]) -> None:
    empty = backends.analyse_frame(frames["empty"])
    dense = backends.analyse_frame(frames["dense"])
    assert empty.ego_found and dense.ego_found
    assert abs(empty.px_per_m - 5.5) < 0.3  # scaling measured from the ego's length
    assert empty.n_vehicles == 0 and empty.nearest_m is None
    assert dense.n_near >= 3 and dense.nearest_m is not None and dense.nearest_m < 15.0


def test_mock_styles_follow_traffic(frames: dict[str, bytes]) -> None:
    backend = make_backend("mock://")
    empty = parse_answer(backend.ask(frames["empty"], MESSAGES, answer_schema(), 1.0).text)
    dense = parse_answer(backend.ask(frames["dense"], MESSAGES, answer_schema(), 1.0).text)
    assert isinstance(empty, Decision) and isinstance(dense, Decision)
    assert empty.style == "aggressive" and dense.style == "conservative"
    e, d = empty.resolved_weights(), dense.resolved_weights()
    assert e["w_speed"] > d["w_speed"] and d["w_coll"] > e["w_coll"]


def test_mock_without_ego_is_conservative(tiny_jpeg: bytes) -> None:
    decision = parse_answer(make_backend("mock://").ask(tiny_jpeg, MESSAGES, {}, 1.0).text)
    assert isinstance(decision, Decision) and decision.style == "conservative"


def test_mock_is_deterministic(frames: dict[str, bytes]) -> None:
    url = "mock://?malformed=0.3&unknown_weight=0.3&out_of_range=0.3&seed=5"
    a, b = make_backend(url), make_backend(url)
    seq_a = [a.ask(frames["dense"], MESSAGES, {}, 1.0).text for _ in range(12)]
    seq_b = [b.ask(frames["dense"], MESSAGES, {}, 1.0).text for _ in range(12)]
    assert seq_a == seq_b and len(set(seq_a)) > 1  # faults fired, same sequence
    other = make_backend(url.replace("seed=5", "seed=6"))
    assert [other.ask(frames["dense"], MESSAGES, {}, 1.0).text for _ in range(12)] != seq_a


@pytest.mark.parametrize(
    ("option", "code"),
    [("malformed", "malformed_json"), ("unknown_weight", "unknown_weight"),
     ("out_of_range", "out_of_range")],
)
def test_mock_fault_rates(frames: dict[str, bytes], option: str, code: str) -> None:
    n, p = 150, 0.3
    backend = make_backend(f"mock://?{option}={p}&seed=11")
    codes = Counter()
    for _ in range(n):
        result = parse_answer(backend.ask(frames["dense"], MESSAGES, {}, 1.0).text)
        codes[result.code if isinstance(result, Rejection) else "accepted"] += 1
    assert set(codes) == {code, "accepted"}, codes
    assert 0.18 * n <= codes[code] <= 0.42 * n, codes  # about 3 sigma around p·n = 45


def test_mock_hang_rate(tiny_jpeg: bytes) -> None:
    slept: list[float] = []
    backend = MockBackend(hang=0.2, seed=3, sleep=slept.append)
    timeouts = 0
    for _ in range(200):
        try:
            backend.ask(tiny_jpeg, MESSAGES, {}, timeout_s=4.0)
        except BackendError as exc:
            assert exc.code == "timeout"
            timeouts += 1
    assert 20 <= timeouts <= 60
    assert slept == [4.0] * timeouts  # each hang sleeps the whole timeout


def test_mock_latency_and_real_hang(tiny_jpeg: bytes) -> None:
    answer = make_backend("mock://?latency_s=0.05").ask(tiny_jpeg, MESSAGES, {}, 1.0)
    assert answer.latency_s >= 0.05
    t0 = time.perf_counter()
    with pytest.raises(BackendError, match="within 0.1 s"):
        make_backend("mock://?latency_s=6").ask(tiny_jpeg, MESSAGES, {}, timeout_s=0.1)
    with pytest.raises(BackendError) as info:
        make_backend("mock://?hang=1").ask(tiny_jpeg, MESSAGES, {}, timeout_s=0.1)
    assert info.value.code == "timeout" and time.perf_counter() - t0 >= 0.2  # each slept its timeout
    # what is slept, counted: the timeout, never the latency beyond it (no wall-clock bound)
    slept: list[float] = []
    for backend in (MockBackend(latency_s=6.0, sleep=slept.append), MockBackend(hang=1.0, sleep=slept.append)):
        with pytest.raises(BackendError) as info:
            backend.ask(tiny_jpeg, MESSAGES, {}, timeout_s=0.1)
        assert info.value.code == "timeout"
    assert slept == [0.1, 0.1]


def test_mock_bad_image_is_a_backend_error() -> None:
    with pytest.raises(BackendError) as info:
        make_backend("mock://").ask(b"\xff\xd8\xff\xe0garbage", MESSAGES, {}, 1.0)
    assert info.value.code == "image"


# ----------------------------------------------------------------------------- credentials
@pytest.mark.parametrize(
    "url",
    ["ollama://user:hunter2@gpu-box:11434/llava", "ollama://hunter2@gpu-box/llava",
     "openai+https://user:hunter2@api.example.com/v1?model=m", "mock://user:hunter2@/"],
)
def test_credentials_in_any_backend_url_are_refused_and_never_shown(url: str) -> None:
    with pytest.raises(ValueError) as info:
        make_backend(url)
    assert "credentials" in str(info.value) and "hunter2" not in str(info.value)
    assert "hunter2" not in redact_url(url) and "***@" in redact_url(url)


def test_the_backend_url_on_the_bus_and_in_logs_is_redacted(caplog: pytest.LogCaptureFixture) -> None:
    """StyleDecision.backend / StyleStatus.backend (bus, .rrd) and the launcher's log line."""
    from services.launch.up import _shown_argv
    from services.style.stream import StyleStream

    url = "ollama://user:hunter2@gpu-box:11434/llava"
    stream = StyleStream(make_backend("mock://"), url)
    assert "hunter2" not in stream.status(0.0).backend
    assert stream.backend_url == "ollama://***@gpu-box:11434/llava"
    shown = " ".join(_shown_argv(["style", "--backend", url, "--period-s", "5"]))
    assert "hunter2" not in shown and "--backend ollama://***@gpu-box:11434/llava" in shown


# ----------------------------------------------------------------------------- deadlines
class RawServer:
    """A loopback TCP server whose every connection is handled by ``serve(conn)`` (raw bytes:
    a server that trickles, floods or never answers). Records when each connection closed."""

    def __init__(self, serve) -> None:
        self.sock = socket.socket()
        self.sock.bind(("127.0.0.1", 0))
        self.sock.listen(8)
        self.port = self.sock.getsockname()[1]
        self.closed_by_client: list[float] = []
        self._serve = serve
        self._stop = threading.Event()
        threading.Thread(target=self._accept, daemon=True).start()

    def _accept(self) -> None:
        self.sock.settimeout(0.1)
        while not self._stop.is_set():
            try:
                conn, _ = self.sock.accept()
            except OSError:
                continue
            threading.Thread(target=self._handle, args=(conn,), daemon=True).start()

    def _handle(self, conn: socket.socket) -> None:
        with conn:
            conn.settimeout(0.05)
            request = b""
            while b"\r\n\r\n" not in request and not self._stop.is_set():
                try:
                    request += conn.recv(65536)
                except TimeoutError:
                    continue
            try:
                self._serve(conn, self._stop)
            except OSError:  # the client cut the connection: what the tests want to see
                self.closed_by_client.append(time.monotonic())

    def close(self) -> None:
        self._stop.set()
        self.sock.close()


def _trickle(data: bytes, every_s: float):
    """A ``serve`` that sends ``data`` a byte every ``every_s``, then a space every ``every_s``
    for ever; ``serve.sent`` gets the number of bytes of ``data`` sent when it stopped."""
    def serve(conn: socket.socket, stop: threading.Event) -> None:
        i = 0
        try:
            for i in range(len(data)):
                if stop.is_set():
                    return
                conn.sendall(data[i : i + 1])
                time.sleep(every_s)
            i = len(data)
            while not stop.is_set():  # then keep the connection open, silently
                conn.sendall(b" ")
                time.sleep(every_s)
        finally:
            serve.sent.append(i)

    serve.sent = []
    serve.size = len(data)
    return serve


_BODY = json.dumps({"message": {"content": VALID_TEXT}}).encode()
_HEAD = b"HTTP/1.1 200 OK\r\nContent-Type: application/json\r\nContent-Length: %d\r\n\r\n"


@pytest.mark.parametrize(
    "serve",
    [
        _trickle(_HEAD % len(_BODY) + _BODY, 0.05),                      # headers trickled
        _trickle(_HEAD % (len(_BODY) + 100000) + _BODY, 0.05),           # body trickled, never ends
    ],
    ids=["headers", "body"],
)
def test_a_trickling_server_meets_one_total_deadline(serve, tiny_jpeg: bytes) -> None:
    server = RawServer(serve)
    backend = make_backend(f"ollama://127.0.0.1:{server.port}/m")
    try:
        t0 = time.monotonic()
        with pytest.raises(BackendError) as info:
            backend.ask(tiny_jpeg, MESSAGES, answer_schema(), timeout_s=1.0)
        elapsed = time.monotonic() - t0
    finally:
        backend.close()
        server.close()
    assert info.value.code == "timeout"
    assert elapsed >= 0.9, elapsed  # not before its deadline
    # cut off while the server was still sending the response (a per-read timeout never fires on
    # a trickle: the headers would arrive whole, ~10 s later, and the body never ends)
    assert wait_until(lambda: serve.sent, 5.0) and serve.sent[0] < serve.size, serve.sent


def test_a_response_body_has_a_byte_cap(tiny_jpeg: bytes) -> None:
    from services.style.backends import MAX_RESPONSE_BYTES

    def flood(conn: socket.socket, stop: threading.Event) -> None:
        conn.sendall(_HEAD % (4 * MAX_RESPONSE_BYTES))
        chunk = b" " * 65536
        for _ in range(4 * MAX_RESPONSE_BYTES // len(chunk)):
            conn.sendall(chunk)

    server = RawServer(flood)
    backend = make_backend(f"ollama://127.0.0.1:{server.port}/m")
    try:
        with pytest.raises(BackendError) as info:
            backend.ask(tiny_jpeg, MESSAGES, answer_schema(), timeout_s=10.0)
    finally:
        backend.close()
        server.close()
    assert info.value.code == "bad_response" and "bytes" in info.value.reason


def test_an_abandoned_request_is_cut_off_and_its_connection_closed(tiny_jpeg: bytes) -> None:
    """The style stream abandons a request past its timeout and calls ``abort``: the blocked
    request ends at once (as a timeout) and the server sees its connection closed."""

    asked = threading.Event()

    def silent(conn: socket.socket, stop: threading.Event) -> None:
        asked.set()  # the request has arrived whole
        conn.settimeout(0.05)
        while not stop.is_set():
            try:
                if conn.recv(1) == b"":
                    raise ConnectionResetError("closed by the client")
            except TimeoutError:
                pass

    server = RawServer(silent)
    backend = make_backend(f"ollama://127.0.0.1:{server.port}/m")
    errors: list[BackendError] = []

    def ask() -> None:
        try:
            backend.ask(tiny_jpeg, MESSAGES, answer_schema(), timeout_s=60.0)
        except BackendError as exc:
            errors.append(exc)

    worker = threading.Thread(target=ask, daemon=True)
    try:
        worker.start()
        assert asked.wait(10.0), "the request never reached the server"
        backend.abort()
        worker.join(10.0)  # far below the request's own 60 s timeout: the abort ended it
        wait_until(lambda: server.closed_by_client, 5.0)
    finally:
        backend.close()
        server.close()
    assert not worker.is_alive()
    assert errors and errors[0].code == "timeout"
    assert server.closed_by_client, "the server never saw the connection closed"
