"""The zenoh bus: session set-up, typed pub/sub, queryables, liveliness, clean shutdown.

This package (besides each service's ``service.py``) is the only code that imports zenoh; the
rest of the code sees typed messages only. Keys come from :mod:`services.common.keyexprs`.
Import the names below from ``services.common.bus``; each role lives in its own module:

* :mod:`~services.common.bus.codec`     the wire format: tags, payload limits, encode/decode,
  drop counting (no zenoh)
* :mod:`~services.common.bus.config`    :class:`BusConfig`, the shared ``--zenoh-*`` options,
  the one-line errors of a bad configuration
* :mod:`~services.common.bus.endpoints` publishers and subscribers
* :mod:`~services.common.bus.queryable` queryables
* :mod:`~services.common.bus.liveliness` liveliness tokens and watches
* :mod:`~services.common.bus.session`   :class:`Bus` and :func:`open_session`
* :mod:`~services.common.bus.lifecycle` :func:`run_service`: signals, parent watch, close
* :mod:`~services.common.bus.trust`     who may talk: per-run certificates (mutual TLS) and the
  access rules, each service its own keys of its own vehicle (no zenoh import)

Never fork a process after :func:`open_session`; start other processes with ``subprocess``.
"""

from services.common.bus.codec import (
    DROP_KINDS,
    IMAGE_PAYLOAD_BYTES,
    MAX_PAYLOAD_BYTES,
    DecodeFailure,
    PayloadTooLarge,
    decode,
    encode,
    encode_checked,
    encoding_tag,
)
from services.common.bus.config import (
    DEFAULT_ENDPOINT,
    ENV_CONFIG,
    ZENOH_RX_MAX_MESSAGE_BYTES,
    BusConfig,
    BusConfigError,
    BusError,
    add_bus_arguments,
)
from services.common.bus.endpoints import (
    CallbackSubscription,
    InlineSubscription,
    Latest,
    Publisher,
    Queue,
    Subscription,
)
from services.common.bus.lifecycle import (
    ENV_PARENT_PID,
    install_signal_handlers,
    open_from_args,
    run_service,
)
from services.common.bus.session import Bus, open_session

__all__ = [
    "DROP_KINDS", "IMAGE_PAYLOAD_BYTES", "MAX_PAYLOAD_BYTES", "DecodeFailure", "PayloadTooLarge",
    "decode", "encode", "encode_checked", "encoding_tag", "DEFAULT_ENDPOINT", "ENV_CONFIG",
    "ZENOH_RX_MAX_MESSAGE_BYTES", "BusConfig", "BusConfigError", "BusError", "add_bus_arguments",
    "CallbackSubscription", "InlineSubscription", "Latest", "Publisher", "Queue", "Subscription",
    "ENV_PARENT_PID", "install_signal_handlers", "open_from_args", "run_service", "Bus",
    "open_session",
]
