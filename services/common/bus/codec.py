"""The bus's wire format, without zenoh: encoding tags, payload limits, encode/decode, drops.

Every payload is a ``msgspec.Struct`` encoded as msgpack; its zenoh encoding is
``application/msgpack;<TypeName>/v<SCHEMA_VERSION>``. A receiver checks the tag and the size,
then decodes and validates the payload (``__post_init__`` rejects NaN and bad shapes). A sample
that fails is dropped, counted per subscription and per kind (:data:`DROP_KINDS`), and logged
once per kind (:class:`DropCounter`); it never raises into a service.
"""

from __future__ import annotations

import collections
import logging
import threading
from typing import Generic, TypeVar

import msgspec

from services.common.contract import SCHEMA_VERSION, camera

log = logging.getLogger(__name__)

T = TypeVar("T", bound=msgspec.Struct)

#: MIME part of every ComDrive encoding tag.
MIME = "application/msgpack"

#: Why a received sample was dropped:
#: ``encoding`` not application/msgpack with a schema; ``type`` schema names another type;
#: ``version`` other schema version; ``malformed`` not msgpack; ``invalid`` msgpack but not a
#: valid message (wrong fields/types, NaN, bad shape); ``delete`` a DELETE sample;
#: ``overflow`` evicted from a full queue before it was read; ``error`` anything else.
DROP_KINDS: tuple[str, ...] = (
    "encoding", "type", "version", "oversize", "malformed", "invalid", "delete", "overflow", "error",
)


class DecodeFailure(ValueError):
    """A payload was rejected; ``kind`` is one of :data:`DROP_KINDS`."""

    def __init__(self, kind: str, detail: str) -> None:
        super().__init__(f"{kind}: {detail}")
        self.kind = kind
        self.detail = detail


def encoding_tag(msg_type: type[msgspec.Struct]) -> str:
    """``application/msgpack;<TypeName>/v<SCHEMA_VERSION>`` for ``msg_type``."""
    return f"{MIME};{msg_type.__name__}/v{SCHEMA_VERSION}"


_ENCODER = msgspec.msgpack.Encoder()


def encode(msg: msgspec.Struct) -> tuple[bytes, str]:
    """Payload bytes and encoding tag of ``msg``."""
    return _ENCODER.encode(msg), encoding_tag(type(msg))


#: Largest payload accepted for a message type, checked before decoding (kind "oversize").
#: Messages carrying a JPEG get the image limit plus room for their other fields; every other
#: message must stay far below the general limit (docs/design/bus.md, "Payload limits").
MAX_PAYLOAD_BYTES = 1024 * 1024
IMAGE_PAYLOAD_BYTES = camera.MAX_IMAGE_BYTES + 64 * 1024


class PayloadTooLarge(ValueError):
    """A message to publish is larger than its type's payload limit (never sent)."""


def payload_limit(msg_type: type) -> int:
    """Bytes a payload of ``msg_type`` may have."""
    fields = getattr(msg_type, "__struct_fields__", ())
    return IMAGE_PAYLOAD_BYTES if "jpeg" in fields else MAX_PAYLOAD_BYTES


def encode_checked(msg: msgspec.Struct, limit: int | None = None) -> bytes:
    """``msg`` encoded, refused (:class:`PayloadTooLarge`) past its type's payload limit: an
    image is checked before encoding (it alone would be over), the payload as encoded.
    ``limit``: ``payload_limit(type(msg))``, where the caller has it already (a publisher)."""
    if limit is None:
        limit = payload_limit(type(msg))
    # only a type with a ``jpeg`` field has the image limit (payload_limit): no other has an image to check
    jpeg = getattr(msg, "jpeg", None) if limit == IMAGE_PAYLOAD_BYTES else None
    if isinstance(jpeg, (bytes, bytearray)) and len(jpeg) > limit:
        raise PayloadTooLarge(f"{type(msg).__name__}: image of {len(jpeg)} bytes, over the {limit} bytes limit")
    payload = _ENCODER.encode(msg)
    if len(payload) > limit:
        raise PayloadTooLarge(f"{type(msg).__name__}: {len(payload)} bytes, over the {limit} bytes limit")
    return payload


class Codec(Generic[T]):
    """Checks the encoding tag and size, then decodes + validates payloads of one message type."""

    def __init__(self, msg_type: type[T]) -> None:
        self.msg_type = msg_type
        self.tag = encoding_tag(msg_type)
        self.max_bytes = payload_limit(msg_type)
        self._decoder = msgspec.msgpack.Decoder(msg_type)

    def decode(self, payload: bytes, encoding: str) -> T:
        """The decoded message, or raise :class:`DecodeFailure` saying why not."""
        if len(payload) > self.max_bytes:
            raise DecodeFailure(
                "oversize", f"{len(payload)} bytes, over the {self.max_bytes} bytes of a "
                            f"{self.msg_type.__name__}")
        if encoding != self.tag:
            mime, _, schema = encoding.partition(";")
            if mime != MIME or not schema:
                raise DecodeFailure("encoding", f"encoding {encoding!r}, expected {self.tag!r}")
            name, _, version = schema.rpartition("/v")
            if name != self.msg_type.__name__:
                raise DecodeFailure(
                    "type", f"type {name or schema!r}, expected {self.msg_type.__name__}"
                )
            raise DecodeFailure("version", f"schema {schema!r}, expected v{SCHEMA_VERSION}")
        return self.decode_tagged(payload)

    def decode_tagged(self, payload: bytes) -> T:
        """Decode a payload whose tag and size the caller has checked (a subscription, which
        compares zenoh's encoding object, not its text); raises :class:`DecodeFailure`."""
        try:
            return self._decoder.decode(payload)
        except msgspec.ValidationError as err:
            raise DecodeFailure("invalid", str(err)) from None
        except msgspec.DecodeError as err:
            raise DecodeFailure("malformed", str(err)) from None


def decode(msg_type: type[T], payload: bytes, encoding: str) -> T:
    """Decode one payload without a bus (tools, tests); raises :class:`DecodeFailure`."""
    return Codec(msg_type).decode(payload, encoding)


class DropCounter:
    """Counts dropped samples per kind and logs the first of each kind (thread-safe)."""

    def __init__(self, where: str) -> None:
        self.where = where
        self._lock = threading.Lock()
        self._counts: collections.Counter[str] = collections.Counter()

    def count(self, kind: str, detail: str) -> None:
        with self._lock:
            self._counts[kind] += 1
            first = self._counts[kind] == 1
        if first:
            log.warning(
                "dropped a message on %s (%s): %s; further %s drops are only counted",
                self.where, kind, detail, kind,
            )

    @property
    def counts(self) -> dict[str, int]:
        """Drops so far, by kind (kinds with no drop are absent)."""
        with self._lock:
            return dict(self._counts)

    @property
    def total(self) -> int:
        with self._lock:
            return sum(self._counts.values())
