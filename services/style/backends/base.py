"""What every VQA backend is: :class:`Backend` (``ask`` -> :class:`BackendAnswer`, or
:class:`BackendError` with a one-line reason and a short code) and the request check they share."""

from __future__ import annotations

import math
from typing import Any, Protocol, runtime_checkable

import msgspec

from services.common.contract.camera import check_image_size

DEFAULT_OLLAMA_MODEL = "llama3.2-vision:11b"
DEFAULT_OLLAMA_PORT = 11434
OLLAMA_KEEP_ALIVE = "10m"
SCHEMA_NAME = "style_decision"

VALID_FORMS = (
    "mock://[?latency_s=S&malformed=P&unknown_weight=P&out_of_range=P&hang=P&seed=N"
    "&px_per_m=X&style=aggressive|conservative&wrong=P&adversarial], oracle://, ollama://HOST:PORT/MODEL, "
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
    """A VQA backend: one image + chat messages + answer JSON schema -> text.

    A backend that judges from the scene facts rather than the image (``reads_facts = True``: the
    mock, the oracle) is asked with three more keywords: ``facts`` (the
    :class:`~services.style.facts.SceneFacts` the prompt states), ``in_force`` (the style in force,
    or None) and ``preference`` (the passenger's, or None); a VLM reads all three in the prompt.
    """

    name: str

    def ask(
        self, image_jpeg: bytes, messages: list[dict], schema: dict, timeout_s: float
    ) -> BackendAnswer:
        """Ask once; raise :class:`BackendError` on any failure (``timeout_s`` seconds)."""
        ...

    def close(self) -> None:
        """Release connections."""
        ...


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
