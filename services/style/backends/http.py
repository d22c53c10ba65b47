"""The HTTP backends: ``ollama://`` (Ollama's chat API) and ``openai+http(s)://`` (any
OpenAI-compatible chat completions server), on httpcore, one request at a time.

Timeouts: ``timeout_s`` is one total deadline per request (connect, send, headers, the whole
body): a server that trickles bytes is cut off at it, and so is a request the caller abandons
(:meth:`_HttpBackend.abort`); a response body is read up to ``MAX_RESPONSE_BYTES``. No API key
appears in a log line, an error message or a repr.
"""

from __future__ import annotations

import base64
import json
import logging
import socket
import ssl
import threading
import time
import weakref
from typing import Any

import httpcore

from services.style.backends.base import (
    DEFAULT_OLLAMA_MODEL, OLLAMA_KEEP_ALIVE, SCHEMA_NAME, BackendAnswer, BackendError, _check_request,
    _int_or_none, _short,
)

log = logging.getLogger(__name__)


#: Largest response body read from a VLM server; past it the request fails (``bad_response``).
#: An answer is a few hundred bytes of JSON inside the server's envelope.
MAX_RESPONSE_BYTES = 1024 * 1024
#: Longest model name taken from a server's answer (it goes into every decision); longer is cut.
MAX_MODEL_CHARS = 128


def _loads(text: str):
    """``json.loads``; deep nesting (``RecursionError`` in the decoder) is invalid JSON too."""
    try:
        return json.loads(text)
    except RecursionError:
        raise ValueError("JSON nested too deeply") from None


def _model_name(payload: dict, default: str) -> str:
    return _short(str(payload.get("model", default)), MAX_MODEL_CHARS)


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
        if not 200 <= status < 300:  # a redirect is not followed: its body is not the answer
            detail = text
            try:
                payload = _loads(text)
                if isinstance(payload, dict) and "error" in payload:
                    error = payload["error"]
                    detail = error.get("message", error) if isinstance(error, dict) else error
            except ValueError:
                pass
            raise BackendError("http", f"HTTP {status} from {url}: {_short(str(detail))}")
        try:
            payload = _loads(text)
        except ValueError as exc:
            raise BackendError("bad_response", f"{url} answered non-JSON ({exc}): {_short(text)!r}") from None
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
            model=_model_name(payload, self.model),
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
                raise BackendError(exc.code, self._redact(exc.reason)) from None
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
        return BackendAnswer(  # a server may echo the key into an answer too: it goes no further
            text=self._redact(content),
            latency_s=latency_s,
            prompt_tokens=_int_or_none(usage.get("prompt_tokens")),
            completion_tokens=_int_or_none(usage.get("completion_tokens")),
            model=self._redact(_model_name(payload, self.model)),
            backend=self.name,
        )

    def _redact(self, text: str) -> str:
        return text.replace(self._api_key, "[redacted]") if self._api_key else text
