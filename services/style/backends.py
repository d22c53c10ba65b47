"""VQA backends behind one interface: ``mock://``, ``ollama://``, ``openai+http(s)://``.

Every backend answers :meth:`Backend.ask` with a :class:`BackendAnswer` or raises
:class:`BackendError` (one-line ``reason``, short ``code``); callers never see a raw
traceback. Each request carries exactly one JPEG image (Llama 3.2 Vision takes one), attached
by the backend to the last user message; ``messages`` are plain ``{"role", "content": str}``
dicts as built by :mod:`services.style.prompting`.

URL forms (:func:`make_backend`)::

    mock://?latency_s=S&malformed=P&unknown_weight=P&out_of_range=P&hang=P&seed=N&px_per_m=X
    mock://?style=aggressive|conservative   (a fixed answer: the extreme update, for benchmarks)
    oracle://                         (the few-shot labelling rule on the live scene facts)
    ollama://HOST:PORT/MODEL          (MODEL defaults to llama3.2-vision:11b, PORT to 11434)
    openai+http://HOST:PORT/v1?model=NAME[&api_key_env=VAR]   (also openai+https://)

Timeouts: ``timeout_s`` is one total deadline per request (connect, send, headers, the whole
body): a server that trickles bytes is cut off at it, and so is a request the caller abandons
(:meth:`_HttpBackend.abort`); a response body is read up to ``MAX_RESPONSE_BYTES``.

Secrets: an API key is read only from the environment variable named by ``api_key_env``
(default ``OPENAI_API_KEY``); a key or credentials in the URL are refused, and no key appears
in a log line, an error message or a repr. Images: one JPEG of at most
``wire.MAX_IMAGE_BYTES`` and ``wire.MAX_IMAGE_SIDE_PX`` a side, else ``BackendError("image")``.
"""

from __future__ import annotations

import base64
import json
import logging
import math
import os
import random
import re
import socket
import ssl
import threading
import time
import weakref
from collections.abc import Callable
from typing import Any, Protocol, runtime_checkable
from urllib.parse import parse_qsl, urlsplit

import cv2
import httpcore
import msgspec
import numpy as np

from services.common import weights
from services.common.wire import check_image_size
from services.style import judges
from services.style.facts import SceneFacts

log = logging.getLogger(__name__)

DEFAULT_OLLAMA_MODEL = "llama3.2-vision:11b"
DEFAULT_OLLAMA_PORT = 11434
OLLAMA_KEEP_ALIVE = "10m"
SCHEMA_NAME = "style_decision"

VALID_FORMS = (
    "mock://[?latency_s=S&malformed=P&unknown_weight=P&out_of_range=P&hang=P&seed=N"
    "&px_per_m=X&style=aggressive|conservative], oracle://, ollama://HOST:PORT/MODEL, "
    "openai+http(s)://HOST:PORT/v1?model=NAME[&api_key_env=VAR]"
)


class BackendAnswer(msgspec.Struct, frozen=True):
    """One answer: raw ``text`` (to be parsed by ``answer.parse_answer``), wall-clock
    ``latency_s`` of the request, token counts when the server reports them."""

    text: str
    latency_s: float
    prompt_tokens: int | None
    completion_tokens: int | None
    model: str
    backend: str  # "mock" | "ollama" | "openai"


class BackendError(Exception):
    """A request failed; ``reason`` is one line, ``code`` one of ``timeout``, ``connect``,
    ``transport``, ``http``, ``bad_response``, ``image``."""

    def __init__(self, code: str, reason: str) -> None:
        self.code = code
        self.reason = " ".join(str(reason).split())
        super().__init__(f"{code}: {self.reason}")


@runtime_checkable
class Backend(Protocol):
    """A VQA backend: one image + chat messages + answer JSON schema -> text."""

    name: str

    def ask(
        self, image_jpeg: bytes, messages: list[dict], schema: dict, timeout_s: float
    ) -> BackendAnswer:
        """Ask once; raise :class:`BackendError` on any failure (``timeout_s`` seconds)."""
        ...

    def close(self) -> None:
        """Release connections."""
        ...


# ----------------------------------------------------------------------------- helpers
def _check_request(image_jpeg: bytes, messages: list[dict], timeout_s: float) -> int:
    """Validate the caller's request; return the index of the last user message."""
    if not isinstance(image_jpeg, (bytes, bytearray)) or bytes(image_jpeg[:3]) != b"\xff\xd8\xff":
        raise ValueError("image_jpeg must be the bytes of one JPEG image")
    try:
        check_image_size("image_jpeg", bytes(image_jpeg))
    except ValueError as exc:
        raise BackendError("image", str(exc)) from None
    if not math.isfinite(timeout_s) or timeout_s <= 0:
        raise ValueError(f"timeout_s must be a positive number of seconds, got {timeout_s!r}")
    last_user = -1
    for i, message in enumerate(messages):
        if not isinstance(message, dict) or set(message) != {"role", "content"}:
            raise ValueError(
                f"messages[{i}] must be a dict with exactly 'role' and 'content' "
                "(the backend attaches the one image itself)"
            )
        if message["role"] not in ("system", "user", "assistant"):
            raise ValueError(f"messages[{i}].role {message['role']!r} invalid")
        if not isinstance(message["content"], str):
            raise ValueError(f"messages[{i}].content must be text")
        if message["role"] == "user":
            last_user = i
    if last_user < 0:
        raise ValueError("messages need at least one user message to carry the image")
    return last_user


def _short(text: str, limit: int = 160) -> str:
    line = " ".join(text.split())
    return line if len(line) <= limit else line[: limit - 3] + "..."


def _int_or_none(value: Any) -> int | None:
    return value if isinstance(value, int) and not isinstance(value, bool) else None


#: Largest response body read from a VLM server; past it the request fails (``bad_response``).
#: An answer is a few hundred bytes of JSON inside the server's envelope.
MAX_RESPONSE_BYTES = 1024 * 1024


class _TrackedNetwork(httpcore.NetworkBackend):
    """httpcore's blocking network backend, remembering the sockets it opened, so that another
    thread can cut a request off: ``shutdown`` wakes a read blocked on the socket (``close``
    from another thread does not)."""

    def __init__(self) -> None:
        self._inner = httpcore.SyncBackend()
        self._lock = threading.Lock()
        self._sockets: weakref.WeakSet[socket.socket] = weakref.WeakSet()

    def connect_tcp(self, host: str, port: int, timeout: float | None = None,
                    local_address: str | None = None, socket_options: Any = None) -> httpcore.NetworkStream:
        stream = self._inner.connect_tcp(host, port, timeout, local_address, socket_options)
        sock = stream.get_extra_info("socket")
        if sock is not None:
            with self._lock:
                self._sockets.add(sock)
        return stream

    def connect_unix_socket(self, path: str, timeout: float | None = None,
                            socket_options: Any = None) -> httpcore.NetworkStream:
        return self._inner.connect_unix_socket(path, timeout, socket_options)

    def sleep(self, seconds: float) -> None:
        self._inner.sleep(seconds)

    def cut_all(self) -> int:
        """Shut down every socket opened so far; how many were still open."""
        with self._lock:
            sockets = list(self._sockets)
            self._sockets.clear()
        cut = 0
        for sock in sockets:
            try:
                sock.shutdown(socket.SHUT_RDWR)
                cut += 1
            except OSError:  # already closed
                pass
        return cut


class _HttpBackend:
    """Shared HTTP plumbing and error mapping for the HTTP backends (httpcore, one request at
    a time).

    Each request has one total deadline of ``timeout_s``: connect, send, the response headers
    and the whole body, however slowly the server trickles bytes. At the deadline a watchdog
    shuts the connection down, which ends a blocked read at once; :meth:`abort` does the same
    from another thread (the style stream calls it when it abandons a request). A body larger
    than :data:`MAX_RESPONSE_BYTES` is refused. A connection that was cut is never reused.
    """

    name = "http"

    def __init__(self, base_url: str, model: str, headers: dict[str, str] | None = None) -> None:
        self.base_url = base_url.rstrip("/")
        self.model = model
        self._headers = [("Content-Type", "application/json"), ("Accept", "application/json"),
                         *(headers or {}).items()]
        self._lock = threading.Lock()
        self._network = _TrackedNetwork()
        self._pool = self._new_pool()
        self._cut = threading.Event()  # set when the request in flight was cut off

    def _new_pool(self) -> httpcore.ConnectionPool:
        return httpcore.ConnectionPool(
            ssl_context=ssl.create_default_context(), max_connections=1, network_backend=self._network,
        )

    def close(self) -> None:
        self.abort()
        self._pool.close()

    def abort(self) -> None:
        """Cut off the request in flight, if any (from any thread): it fails as a timeout."""
        self._cut.set()
        self._network.cut_all()

    def _post(self, path: str, body: dict[str, Any], timeout_s: float) -> tuple[Any, float]:
        url = f"{self.base_url}{path}"
        content = json.dumps(body).encode("utf-8")
        t0 = time.perf_counter()
        deadline = time.monotonic() + timeout_s
        self._cut.clear()
        watchdog = threading.Timer(timeout_s, self.abort)
        watchdog.daemon = True
        status, raw = 0, b""
        with self._lock:
            watchdog.start()
            try:
                limits = {"connect": timeout_s, "read": timeout_s, "write": timeout_s, "pool": timeout_s}
                with self._pool.stream("POST", url, headers=self._headers, content=content,
                                       extensions={"timeout": limits}) as response:
                    status = response.status
                    chunks, size = [], 0
                    for chunk in response.iter_stream():
                        size += len(chunk)
                        if size > MAX_RESPONSE_BYTES:
                            raise BackendError("bad_response", f"{url} answered more than {MAX_RESPONSE_BYTES} bytes")
                        if time.monotonic() > deadline:
                            raise BackendError("timeout", f"no whole answer from {url} within {timeout_s:g} s")
                        chunks.append(chunk)
                    raw = b"".join(chunks)
            except BackendError:
                self._reset_pool()
                raise
            except Exception as exc:  # noqa: BLE001 - every failure becomes one BackendError
                self._reset_pool()
                if self._cut.is_set() or time.monotonic() >= deadline or isinstance(exc, httpcore.TimeoutException):
                    raise BackendError("timeout", f"no whole answer from {url} within {timeout_s:g} s") from None
                if isinstance(exc, httpcore.ConnectError):
                    raise BackendError("connect", f"cannot connect to {url}: {exc}") from None
                raise BackendError("transport", f"{url}: {type(exc).__name__}: {exc}") from None
            finally:
                watchdog.cancel()
            if self._cut.is_set():  # the watchdog fired just as the answer completed
                self._reset_pool()
        latency_s = time.perf_counter() - t0
        text = raw.decode("utf-8", errors="replace")
        if status >= 400:
            detail = text
            try:
                payload = json.loads(text)
                if isinstance(payload, dict) and "error" in payload:
                    error = payload["error"]
                    detail = error.get("message", error) if isinstance(error, dict) else error
            except ValueError:
                pass
            raise BackendError("http", f"HTTP {status} from {url}: {_short(str(detail))}")
        try:
            payload = json.loads(text)
        except ValueError:
            raise BackendError("bad_response", f"{url} answered non-JSON: {_short(text)!r}") from None
        if not isinstance(payload, dict):
            raise BackendError("bad_response", f"{url} answered {type(payload).__name__}, not an object")
        return payload, latency_s

    def _reset_pool(self) -> None:
        """A connection that failed or was cut is not reused: a fresh pool for the next request."""
        try:
            self._pool.close()
        except Exception:  # noqa: BLE001
            pass
        self._pool = self._new_pool()


# ----------------------------------------------------------------------------- ollama
class OllamaBackend(_HttpBackend):
    """Ollama's native ``POST /api/chat`` (``images`` on the last user message, ``format``)."""

    name = "ollama"

    def __init__(self, base_url: str, model: str = DEFAULT_OLLAMA_MODEL,
                 keep_alive: str = OLLAMA_KEEP_ALIVE) -> None:
        super().__init__(base_url, model)
        self.keep_alive = keep_alive

    def request_body(self, image_jpeg: bytes, messages: list[dict], schema: dict,
                     last_user: int) -> dict[str, Any]:
        """The JSON body of one chat request."""
        wire = [dict(m) for m in messages]
        wire[last_user]["images"] = [base64.b64encode(bytes(image_jpeg)).decode("ascii")]
        return {
            "model": self.model,
            "messages": wire,
            "stream": False,
            "format": schema,
            "keep_alive": self.keep_alive,
            "options": {"temperature": 0},
        }

    def ask(self, image_jpeg: bytes, messages: list[dict], schema: dict,
            timeout_s: float) -> BackendAnswer:
        """See :meth:`Backend.ask`."""
        last_user = _check_request(image_jpeg, messages, timeout_s)
        body = self.request_body(image_jpeg, messages, schema, last_user)
        payload, latency_s = self._post("/api/chat", body, timeout_s)
        if "error" in payload:
            raise BackendError("bad_response", f"ollama error: {_short(str(payload['error']))}")
        message = payload.get("message")
        content = message.get("content") if isinstance(message, dict) else None
        if not isinstance(content, str):
            raise BackendError("bad_response", "ollama answer has no message.content text")
        return BackendAnswer(
            text=content,
            latency_s=latency_s,
            prompt_tokens=_int_or_none(payload.get("prompt_eval_count")),
            completion_tokens=_int_or_none(payload.get("eval_count")),
            model=str(payload.get("model", self.model)),
            backend=self.name,
        )


# ----------------------------------------------------------------------------- openai
class OpenAIBackend(_HttpBackend):
    """OpenAI-compatible ``POST {base}/chat/completions`` (vLLM, llama.cpp, LM Studio, ...)."""

    name = "openai"

    def __init__(self, base_url: str, model: str, api_key: str | None = None) -> None:
        headers = {"Authorization": f"Bearer {api_key}"} if api_key else {}
        super().__init__(base_url, model, headers)
        self._api_key = api_key or None

    def __repr__(self) -> str:
        key = "set" if self._api_key else "none"
        return f"OpenAIBackend(base_url={self.base_url!r}, model={self.model!r}, api_key={key})"

    def _post(self, path: str, body: dict[str, Any], timeout_s: float) -> tuple[Any, float]:
        try:
            return super()._post(path, body, timeout_s)
        except BackendError as exc:  # a server may echo the key back in its error text
            if self._api_key and self._api_key in exc.reason:
                raise BackendError(exc.code, exc.reason.replace(self._api_key, "[redacted]")) from None
            raise

    def request_body(self, image_jpeg: bytes, messages: list[dict], schema: dict,
                     last_user: int) -> dict[str, Any]:
        """The JSON body of one chat-completions request."""
        wire: list[dict[str, Any]] = [dict(m) for m in messages]
        data_url = "data:image/jpeg;base64," + base64.b64encode(bytes(image_jpeg)).decode("ascii")
        wire[last_user]["content"] = [
            {"type": "text", "text": messages[last_user]["content"]},
            {"type": "image_url", "image_url": {"url": data_url}},
        ]
        return {
            "model": self.model,
            "messages": wire,
            "response_format": {
                "type": "json_schema",
                "json_schema": {"name": SCHEMA_NAME, "schema": schema, "strict": True},
            },
            "temperature": 0,
            "stream": False,
        }

    def ask(self, image_jpeg: bytes, messages: list[dict], schema: dict,
            timeout_s: float) -> BackendAnswer:
        """See :meth:`Backend.ask`."""
        last_user = _check_request(image_jpeg, messages, timeout_s)
        body = self.request_body(image_jpeg, messages, schema, last_user)
        payload, latency_s = self._post("/chat/completions", body, timeout_s)
        try:
            content = payload["choices"][0]["message"]["content"]
        except (KeyError, IndexError, TypeError):
            raise BackendError("bad_response", "answer has no choices[0].message.content") from None
        if not isinstance(content, str):
            raise BackendError("bad_response", "choices[0].message.content is not text")
        usage = payload.get("usage") if isinstance(payload.get("usage"), dict) else {}
        return BackendAnswer(
            text=content,
            latency_s=latency_s,
            prompt_tokens=_int_or_none(usage.get("prompt_tokens")),
            completion_tokens=_int_or_none(usage.get("completion_tokens")),
            model=str(payload.get("model", self.model)),
            backend=self.name,
        )


# ----------------------------------------------------------------------------- mock
#: Vehicle body length in highway-env (``Vehicle.LENGTH``, metres): the ego blob's long side
#: in pixels divided by it gives the render scaling.
VEHICLE_LENGTH_M = 5.0
#: Render scaling used when the ego is not found or measures implausibly (px per metre).
DEFAULT_PX_PER_M = 5.5
#: Other vehicles within this radius of the ego count as "near" (metres, centre to centre).
NEAR_RADIUS_M = 40.0
#: OpenCV hue band (0..180) of the ego's green, RGB(50, 200, 0) ~ hue 52.
_EGO_HUE = (42, 66)
_MIN_SATURATION = 90
_MIN_VALUE = 110


class FrameScene(msgspec.Struct, frozen=True):
    """What the mock sees in a top-down highway-env frame (pixels converted to metres)."""

    ego_found: bool
    px_per_m: float
    n_vehicles: int  # other vehicles in the frame
    n_near: int  # other vehicles within NEAR_RADIUS_M
    nearest_m: float | None  # centre distance to the nearest other vehicle


def analyse_frame(image_jpeg: bytes, px_per_m: float | None = None) -> FrameScene:
    """Find the ego (green) and the other vehicles (any other saturated colour) in a frame.

    highway-env draws the ego RGB(50, 200, 0) and other vehicles yellow RGB(200, 200, 0),
    blue RGB(100, 200, 255) (IDM) or red when crashed, on grey road and white markings.
    ``px_per_m`` overrides the scaling measured from the ego's length.
    """
    frame = cv2.imdecode(np.frombuffer(bytes(image_jpeg), dtype=np.uint8), cv2.IMREAD_COLOR)
    if frame is None:
        raise BackendError("image", "image_jpeg does not decode as an image")
    hsv = cv2.cvtColor(frame, cv2.COLOR_BGR2HSV)  # (H, W, 3) uint8
    hue, sat, val = hsv[..., 0], hsv[..., 1], hsv[..., 2]
    coloured = (sat >= _MIN_SATURATION) & (val >= _MIN_VALUE)
    green = coloured & (hue >= _EGO_HUE[0]) & (hue <= _EGO_HUE[1])
    kernel = np.ones((3, 3), np.uint8)

    def blobs(mask: np.ndarray) -> list[tuple[np.ndarray, float, int]]:
        """(centroid (2,) px, long side px, area px) of each blob in ``mask``."""
        mask = cv2.morphologyEx(mask.astype(np.uint8), cv2.MORPH_OPEN, kernel)
        n, labels, stats, centroids = cv2.connectedComponentsWithStats(mask, connectivity=8)
        found = []
        for i in range(1, n):
            area = int(stats[i, cv2.CC_STAT_AREA])
            if area < 20:
                continue
            x0, y0 = stats[i, cv2.CC_STAT_LEFT], stats[i, cv2.CC_STAT_TOP]
            w0, h0 = stats[i, cv2.CC_STAT_WIDTH], stats[i, cv2.CC_STAT_HEIGHT]
            ys, xs = np.nonzero(labels[y0 : y0 + h0, x0 : x0 + w0] == i)  # within its box
            (_, _), (w, h), _ = cv2.minAreaRect(np.stack([xs, ys], axis=1).astype(np.float32))
            found.append((centroids[i], float(max(w, h)), area))
        return found

    egos = blobs(green)
    others = blobs(coloured & ~green)
    ego = max(egos, key=lambda b: b[2]) if egos else None
    scale = px_per_m
    if scale is None:
        # The body's 1-px black outline hides a pixel at each end, and a rectangle fitted
        # through pixel centres spans one pixel less than the drawn rectangle: +3 px.
        scale = (ego[1] + 3.0) / VEHICLE_LENGTH_M if ego is not None else DEFAULT_PX_PER_M
        if not 1.0 <= scale <= 50.0:
            scale = DEFAULT_PX_PER_M
    min_area = 0.25 * (VEHICLE_LENGTH_M * scale) * (2.0 * scale)  # a quarter of a car
    others = [b for b in others if b[2] >= min_area]
    if ego is None:
        return FrameScene(False, float(scale), len(others), 0, None)
    dists = [float(np.linalg.norm(b[0] - ego[0])) / scale for b in others]
    near = [d for d in dists if d <= NEAR_RADIUS_M]
    return FrameScene(
        ego_found=True,
        px_per_m=float(scale),
        n_vehicles=len(others),
        n_near=len(near),
        nearest_m=min(dists) if dists else None,
    )


def mock_decision(scene: FrameScene) -> dict[str, Any]:
    """The rule the mock answers with (deterministic in the frame).

    risk = max(crowding, proximity) with crowding = n_near / 4 and proximity =
    (30 m - nearest) / 20 m, both clipped to [0, 1]. risk >= 0.5 (or no ego found) ->
    conservative: raise w_coll and w_lon (level I), lower w_speed (level III); else aggressive:
    raise w_speed (level I) and w_dis (level II), more the emptier the road.
    """
    def within(level: str, factor: float) -> float:
        low, high = weights.LEVEL_RANGES[level]
        return round(min(max(factor, low), high), 2)

    if not scene.ego_found:
        return {
            "style": "conservative",
            "adjustments": [{"weight": "w_coll", "level": "I", "factor": within("I", 2.0)}],
            "rationale": "ego vehicle not visible in the frame; staying careful",
        }
    crowding = min(scene.n_near / 4.0, 1.0)
    nearest = math.inf if scene.nearest_m is None else scene.nearest_m
    proximity = min(max((30.0 - nearest) / 20.0, 0.0), 1.0)
    risk = max(crowding, proximity)
    seen = (
        f"{scene.n_near} vehicle{'' if scene.n_near == 1 else 's'} within {NEAR_RADIUS_M:g} m"
        + ("" if scene.nearest_m is None else f", nearest {scene.nearest_m:.0f} m")
    )
    if risk >= 0.5:
        return {
            "style": "conservative",
            "adjustments": [
                {"weight": "w_coll", "level": "I", "factor": within("I", 1.5 + 1.5 * risk)},
                {"weight": "w_lon", "level": "I", "factor": within("I", 1.0 + 1.5 * risk)},
                {"weight": "w_speed", "level": "III", "factor": within("III", 1.2 - 0.9 * risk)},
            ],
            "rationale": f"{seen}: dense or close traffic, keep distance and drive smoothly",
        }
    freedom = 1.0 - 2.0 * risk  # 1 on an empty road, 0 at the threshold
    return {
        "style": "aggressive",
        "adjustments": [
            {"weight": "w_speed", "level": "I", "factor": within("I", 1.5 + 1.5 * freedom)},
            {"weight": "w_dis", "level": "II", "factor": within("II", 1.0 + 0.4 * freedom)},
        ],
        "rationale": f"{seen}: free road, make progress",
    }


_MOCK_KEYS = ("latency_s", "malformed", "unknown_weight", "out_of_range", "hang", "seed",
              "px_per_m", "style")
_FAULT_KINDS = ("hang", "malformed", "unknown_weight", "out_of_range")


class MockBackend:
    """Deterministic backend answering from the image itself, with injectable faults.

    Per request the seeded RNG draws one uniform number per fault kind (always all four, so a
    run's sequence does not depend on which faults fire); the first firing fault in the order
    hang, malformed, unknown_weight, out_of_range wins. ``latency_s`` is slept before
    answering; a latency or hang reaching ``timeout_s`` sleeps ``timeout_s`` and raises a
    ``timeout`` :class:`BackendError`, as a real server would.
    """

    name = "mock"
    #: Given the scene facts the prompt states (``ask(..., facts=)``), it judges from them.
    reads_facts = True

    def __init__(
        self,
        latency_s: float = 0.0,
        malformed: float = 0.0,
        unknown_weight: float = 0.0,
        out_of_range: float = 0.0,
        hang: float = 0.0,
        seed: int = 0,
        px_per_m: float | None = None,
        sleep: Callable[[float], None] = time.sleep,
        style: str | None = None,
    ) -> None:
        if style is not None:
            judges.extreme_answer(style)  # unknown: ValueError naming the valid ones
        self.style = style
        self.latency_s = latency_s
        self.probabilities = {
            "hang": hang, "malformed": malformed,
            "unknown_weight": unknown_weight, "out_of_range": out_of_range,
        }
        self.seed = seed
        self.px_per_m = px_per_m
        self.model = "mock-rules-v1"
        self._rng = random.Random(seed)
        self._lock = threading.Lock()
        self._sleep = sleep

    def close(self) -> None:
        """Nothing to release."""

    def _draw(self) -> tuple[str | None, random.Random]:
        with self._lock:
            draws = {kind: self._rng.random() for kind in _FAULT_KINDS}
            sub = random.Random(self._rng.getrandbits(64))
        for kind in _FAULT_KINDS:
            if draws[kind] < self.probabilities[kind]:
                return kind, sub
        return None, sub

    def ask(self, image_jpeg: bytes, messages: list[dict], schema: dict,
            timeout_s: float, facts: SceneFacts | None = None) -> BackendAnswer:
        """See :meth:`Backend.ask`; the messages and schema are checked but not read. The answer:
        the fixed extreme update with ``style``; else, given ``facts`` and an ego found in the frame,
        the driver rule (``judges.driver_judgement``); else the frame rule (:func:`mock_decision`)."""
        _check_request(image_jpeg, messages, timeout_s)
        t0 = time.perf_counter()
        fault, rng = self._draw()
        if fault == "hang" or self.latency_s >= timeout_s:
            log.debug("mock: %s, sleeping the whole timeout", fault or "latency")
            self._sleep(timeout_s)
            raise BackendError("timeout", f"mock backend gave no answer within {timeout_s:g} s")
        if self.latency_s > 0:
            self._sleep(self.latency_s)
        if self.style is not None:
            answer = judges.extreme_answer(self.style)
        else:
            frame = analyse_frame(image_jpeg, self.px_per_m)
            answer = judges.driver_judgement(facts) if facts is not None and frame.ego_found \
                else mock_decision(frame)
        if fault == "malformed":
            text = self._malformed(answer, rng)
        else:
            if fault == "unknown_weight":
                answer["adjustments"][0]["weight"] = rng.choice(
                    ["w_comfort", "w_jerk", "w_fun", "W_COLL", "speed"]
                )
            elif fault == "out_of_range":
                adj = answer["adjustments"][0]
                low, high = weights.LEVEL_RANGES[adj["level"]]
                adj["factor"] = round(
                    rng.choice([low - rng.uniform(0.01, low / 2), high + rng.uniform(0.1, 2.0)]), 3
                )
            text = json.dumps(answer)
        if fault:
            log.debug("mock: injected fault %s", fault)
        return BackendAnswer(
            text=text,
            latency_s=time.perf_counter() - t0,
            prompt_tokens=None,
            completion_tokens=None,
            model=self.model,
            backend=self.name,
        )

    @staticmethod
    def _malformed(answer: dict[str, Any], rng: random.Random) -> str:
        good = json.dumps(answer)
        variant = rng.randrange(3)
        if variant == 0:  # truncated mid-object
            return good[: rng.randrange(1, len(good) - 1)]
        if variant == 1:  # prose, no JSON at all
            return "I would drive " + answer["style"] + " here because " + answer["rationale"]
        return good.replace('"', "'")  # Python-style quotes: not JSON


class OracleBackend:
    """The few-shot labelling rule applied to the live scene facts (``judges.oracle_answer``): the
    answer of a VLM that had learned the few-shot examples perfectly, as an upper bound."""

    name = "oracle"
    reads_facts = True
    model = "labelling-rule-v1"

    def close(self) -> None:
        """Nothing to release."""

    def ask(self, image_jpeg: bytes, messages: list[dict], schema: dict,
            timeout_s: float, facts: SceneFacts | None = None) -> BackendAnswer:
        """See :meth:`Backend.ask`; answers from ``facts`` (required), the image is checked only."""
        _check_request(image_jpeg, messages, timeout_s)
        if facts is None:
            raise BackendError("facts", "oracle:// answers from the scene facts, and none were given")
        t0 = time.perf_counter()
        text = json.dumps(judges.oracle_answer(facts))
        return BackendAnswer(text=text, latency_s=time.perf_counter() - t0, prompt_tokens=None,
                             completion_tokens=None, model=self.model, backend=self.name)


# ----------------------------------------------------------------------------- factory
_ENV_NAME = re.compile(r"[A-Za-z_][A-Za-z0-9_]*")
#: Option names that may carry a secret: their values are masked in every message.
_SECRET_WORDS = ("key", "token", "secret", "pass", "auth", "credential")
_SECRET_HINT = (
    "API keys are never read from the URL: export the key in an environment variable and "
    "name it with ?api_key_env=VAR (default OPENAI_API_KEY)"
)


def _secret_option(key: str, value: str = "x") -> bool:
    """Whether ``key=value`` may hold a secret (a bare ``?token`` counts unless option-like)."""
    if not value and not re.fullmatch(r"[a-z_]{1,24}", key):
        return True
    return key != "api_key_env" and any(word in key.lower() for word in _SECRET_WORDS)


def redact_url(url: str) -> str:
    """``url`` as it may be shown anywhere (logs, the bus, recordings, messages): credentials
    (``user:pass@``) and secret-looking option values masked, for every scheme."""
    return _redact(url)


def _redact(url: str) -> str:
    """``url`` as shown in messages: credentials and secret-looking option values masked."""
    if "://" not in url:
        return url if len(url) <= 32 else url[:8] + "***"
    try:
        parts = urlsplit(url)
        netloc = parts.netloc
        if "@" in netloc:
            netloc = "***@" + netloc.rsplit("@", 1)[1]
        pairs = parse_qsl(parts.query, keep_blank_values=True)
    except ValueError:
        return "<unparseable URL>"
    if netloc == parts.netloc and not any(
        _secret_option(k, v) or (k == "api_key_env" and not _ENV_NAME.fullmatch(v)) for k, v in pairs
    ):
        return url
    shown = [
        ("***" if not value else f"{key}=***")
        if _secret_option(key, value) or (key == "api_key_env" and not _ENV_NAME.fullmatch(value))
        else f"{key}={value}"
        for key, value in pairs
    ]
    query = ("?" + "&".join(shown)) if shown else ""
    return f"{parts.scheme}://{netloc}{parts.path}{query}"


def _bad(url: str, why: str) -> ValueError:
    return ValueError(f"invalid backend {_redact(url)!r}: {why}; valid forms: {VALID_FORMS}")


def _query(url: str, query: str, allowed: tuple[str, ...]) -> dict[str, str]:
    try:
        pairs = parse_qsl(query, keep_blank_values=True, strict_parsing=bool(query))
    except ValueError:
        raise _bad(url, "cannot parse the query (expected ?option=value&...)") from None
    params: dict[str, str] = {}
    for key, value in pairs:
        if key not in allowed:
            if _secret_option(key):
                raise _bad(url, f"option {key!r}: {_SECRET_HINT}")
            raise _bad(url, f"unknown option {key!r} (valid: {', '.join(allowed)})")
        if key in params:
            raise _bad(url, f"option {key!r} given twice")
        params[key] = value
    return params


def _number(url: str, key: str, value: str, low: float, high: float) -> float:
    try:
        number = float(value)
    except ValueError:
        raise _bad(url, f"{key}={value!r} is not a number") from None
    if not (math.isfinite(number) and low <= number <= high):
        raise _bad(url, f"{key}={value!r} outside {low:g}..{high:g}")
    return number


def _host_port(url: str, parts: Any, default_port: int | None) -> tuple[str, int]:
    try:
        host, port = parts.hostname, parts.port
    except ValueError:
        raise _bad(url, "bad port") from None
    if not host:
        raise _bad(url, "missing HOST")
    port = port if port is not None else default_port
    if port is None:
        raise _bad(url, "missing PORT")
    return (f"[{host}]" if ":" in host else host), port


def make_backend(url: str) -> Backend:
    """Build a backend from its URL (see module docstring); bad URLs raise one ValueError."""
    if not isinstance(url, str) or "://" not in url:
        raise _bad(str(url), "expected SCHEME://...")
    parts = urlsplit(url)
    scheme = parts.scheme.lower()
    if "@" in parts.netloc:  # any backend: user:password@ would reach logs, the bus, the .rrd
        hint = _SECRET_HINT if scheme.startswith("openai") else "put credentials in no backend URL"
        raise _bad(url, f"credentials in the URL: {hint}")
    if scheme == "mock":
        if parts.netloc or parts.path not in ("", "/"):
            raise _bad(url, "mock takes no host or path, only ?options")
        params = _query(url, parts.query, _MOCK_KEYS)
        kwargs: dict[str, Any] = {}
        for key, value in params.items():
            if key == "seed":
                try:
                    kwargs["seed"] = int(value)
                except ValueError:
                    raise _bad(url, f"seed={value!r} is not an integer") from None
            elif key == "latency_s":
                kwargs[key] = _number(url, key, value, 0.0, 3600.0)
            elif key == "px_per_m":
                kwargs[key] = _number(url, key, value, 0.5, 100.0)
            elif key == "style":
                if value not in judges.EXTREME_ANSWERS:
                    raise _bad(url, f"style={value!r}: valid are {', '.join(judges.EXTREME_ANSWERS)}")
                kwargs[key] = value
            else:
                kwargs[key] = _number(url, key, value, 0.0, 1.0)
        return MockBackend(**kwargs)
    if scheme == "oracle":
        if parts.netloc or parts.path not in ("", "/") or parts.query:
            raise _bad(url, "oracle takes no host, path or options")
        return OracleBackend()
    if scheme == "ollama":
        host, port = _host_port(url, parts, DEFAULT_OLLAMA_PORT)
        params = _query(url, parts.query, ("keep_alive",))
        model = parts.path.lstrip("/") or DEFAULT_OLLAMA_MODEL
        return OllamaBackend(
            f"http://{host}:{port}", model, params.get("keep_alive", OLLAMA_KEEP_ALIVE)
        )
    if scheme in ("openai+http", "openai+https"):
        host, port = _host_port(url, parts, 443 if scheme.endswith("s") else 80)
        params = _query(url, parts.query, ("model", "api_key_env"))
        model = params.get("model", "")
        if not model:
            raise _bad(url, "missing ?model=NAME")
        key_env = params.get("api_key_env", "OPENAI_API_KEY")
        if not _ENV_NAME.fullmatch(key_env):
            raise _bad(url, "api_key_env must be the NAME of an environment variable holding "
                            "the key (e.g. OPENAI_API_KEY), not the key itself")
        api_key = os.environ.get(key_env) or None
        path = parts.path.rstrip("/") or "/v1"
        base = f"{scheme.split('+', 1)[1]}://{host}:{port}{path}"
        log.info("openai backend %s model %s (api key %s)", base, model,
                 f"from ${key_env}" if api_key else "none")
        return OpenAIBackend(base, model, api_key)
    raise _bad(url, f"unknown scheme {parts.scheme!r}")
