"""How a bus session is opened: :class:`BusConfig` (defaults, a JSON5 file, endpoints), the
command-line options every service shares, and the one-line errors of a bad configuration.

Default: peer mode, multicast scouting off, on loopback. The launcher's session listens on
one endpoint (:data:`DEFAULT_ENDPOINT`); every other session listens on a random loopback
port and connects to it (gossip then lets peers find each other). A JSON5 file given by
``--zenoh-config`` or ``$ZENOH_CONFIG`` replaces these defaults entirely (e.g.
``deploy/zenoh-client.json5`` for a zenohd router); explicit listen/connect override it.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import re
from collections.abc import Sequence

import zenoh

from services.common import keyexprs
from services.common.bus.codec import IMAGE_PAYLOAD_BYTES

#: The launcher's listening endpoint; every other process connects to it by default.
DEFAULT_ENDPOINT = "tcp/127.0.0.1:7447"

#: Environment variable naming a zenoh JSON5 configuration file.
ENV_CONFIG = "ZENOH_CONFIG"

_LISTEN_ANY_LOOPBACK = "tcp/127.0.0.1:0"

#: zenoh's own receive limit (``transport/link/rx/max_message_size``, 1 GiB by default): the
#: largest payload any ComDrive message may have plus room for zenoh's framing, so a peer
#: cannot make this process buffer a gigabyte before our size check even sees it.
ZENOH_RX_MAX_MESSAGE_BYTES = IMAGE_PAYLOAD_BYTES + 64 * 1024


class BusError(RuntimeError):
    """The bus could not be opened or used; the message is one line meant for the user."""


class BusConfigError(BusError):
    """A zenoh configuration (file or endpoint) was rejected."""


#: serde's rendering of a JSON5 error inside a zenoh error: the message and its location.
_SERDE_ERROR = re.compile(
    r'(?:JSON error: |Json5Err\()?Message \{ msg: "(?P<msg>(?:[^"\\]|\\.)*)", '
    r"location: (?:Some\(Location \{ line: (?P<line>\d+), column: (?P<col>\d+) \}\)|None) \}\)?"
)


def _one_line(error: BaseException | str) -> str:
    """zenoh errors span lines, wrap serde's ``Message { msg, location }`` and cite a Rust
    source path: keep the useful part (``line L, column C: msg``)."""
    text = " ".join(str(error).split())

    def serde(match: re.Match[str]) -> str:
        msg = match["msg"].replace('\\"', '"')
        return f"line {match['line']}, column {match['col']}: {msg}" if match["line"] else msg

    text = _SERDE_ERROR.sub(serde, text)
    return re.sub(r"\s+at \S+\.rs:\d+\.?", "", text).rstrip()


@dataclasses.dataclass(frozen=True)
class BusConfig:
    """How a session is opened. ``config_path`` set: that JSON5 file is the base config.

    Without a file: peer mode, multicast scouting off, ``listen`` endpoints (default a random
    loopback port) and ``connect`` endpoints (default :data:`DEFAULT_ENDPOINT`, unless this
    process is the one listening on a fixed endpoint).
    """

    vehicle: str = keyexprs.DEFAULT_VEHICLE
    config_path: str | None = None
    listen: tuple[str, ...] | None = None
    connect: tuple[str, ...] | None = None

    @classmethod
    def resolve(
        cls,
        config_path: str | None = None,
        listen: str | None = None,
        connect: Sequence[str] | None = None,
        vehicle: str = keyexprs.DEFAULT_VEHICLE,
    ) -> BusConfig:
        """Apply the defaults: ``$ZENOH_CONFIG`` when no path is given, then the endpoints."""
        keyexprs.check_name("vehicle", vehicle)
        path = config_path or os.environ.get(ENV_CONFIG) or None
        listen_eps = (listen,) if listen else None
        connect_eps = tuple(connect) if connect is not None else None
        if path is None:
            if listen_eps is None:
                listen_eps = (_LISTEN_ANY_LOOPBACK,)
            if connect_eps is None:
                connect_eps = () if listen else (DEFAULT_ENDPOINT,)
        return cls(vehicle=vehicle, config_path=path, listen=listen_eps, connect=connect_eps)

    def to_zenoh(self) -> zenoh.Config:
        """The zenoh configuration; raises :class:`BusConfigError` with one clear line."""
        if self.config_path is not None:
            if not os.path.isfile(self.config_path):
                raise BusConfigError(f"zenoh config file {self.config_path!r} not found")
            try:
                config = zenoh.Config.from_file(self.config_path)
            except zenoh.ZError as err:
                raise BusConfigError(
                    f"zenoh config file {self.config_path!r} is invalid: {_one_line(err)}"
                ) from None
        else:
            config = zenoh.Config.from_json5(json.dumps({
                "mode": "peer",
                "scouting": {"multicast": {"enabled": False}},
            }))
        try:  # zenoh's receive limit: ours, unless the file already sets a smaller one
            configured = int(json.loads(config.get_json("transport/link/rx/max_message_size")))
        except (zenoh.ZError, ValueError, TypeError):
            configured = None
        if configured is None or configured > ZENOH_RX_MAX_MESSAGE_BYTES:
            config.insert_json5("transport/link/rx/max_message_size", str(ZENOH_RX_MAX_MESSAGE_BYTES))
        for field, endpoints in (("listen", self.listen), ("connect", self.connect)):
            if endpoints is None:
                continue
            try:
                config.insert_json5(f"{field}/endpoints", json.dumps(list(endpoints)))
            except zenoh.ZError as err:
                raise BusConfigError(
                    f"bad zenoh {field} endpoints {list(endpoints)}: {_one_line(err)}"
                ) from None
        return config

    def describe(self) -> str:
        """One line for logs: where the config came from and the endpoints."""
        base = f"file {self.config_path}" if self.config_path else "peer/loopback defaults"
        return f"{base}, listen {list(self.listen or [])}, connect {list(self.connect or [])}"


def add_bus_arguments(parser: argparse.ArgumentParser) -> None:
    """Add ``--vehicle``, ``--zenoh-config``, ``--zenoh-listen``, ``--zenoh-connect``."""
    group = parser.add_argument_group("bus")
    group.add_argument("--vehicle", default=keyexprs.DEFAULT_VEHICLE,
                       help="vehicle name in every key (default: %(default)s)")
    group.add_argument("--zenoh-config", metavar="FILE", default=None,
                       help=f"zenoh JSON5 config file (default: ${ENV_CONFIG}, "
                            "else peer on loopback)")
    group.add_argument("--zenoh-listen", metavar="ENDPOINT", default=None,
                       help="endpoint to listen on (the launcher's; others connect to it)")
    group.add_argument("--zenoh-connect", metavar="ENDPOINT", action="append", default=None,
                       help=f"endpoint to connect to, repeatable (default: {DEFAULT_ENDPOINT})")
