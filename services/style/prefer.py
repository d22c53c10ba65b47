"""`comdrive prefer TEXT`: tell a running stack the passenger's preference ("relaxed", "in a
hurry", or free text), beyond the paper (as Talk2Drive takes spoken commands).

It publishes one :class:`~services.common.contract.style.Preference` on ``passenger/preference``
once the style service is alive, and waits for the style's status to show it: the style service
takes it into its prompt from its next request on (:mod:`services.style.preference`). On an authenticated run (the default of `comdrive up`) only
the run's passenger identity may publish it: ``--run-dir RUN_DIR`` uses RUN_DIR/bus/passenger.json5,
which connects to the run's launcher. An empty TEXT clears the preference.
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

from services.common import bus as busmod
from services.common.bus.lifecycle import open_from_args
from services.common.contract.style import Preference, check_preference_text
from services.common.keyexprs import PASSENGER_PREFERENCE, STYLE_STATUS

#: How long to wait for the style service to be alive on the bus (s).
WAIT_S = 10.0


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("text", help='e.g. "relaxed" or "in a hurry"; "" clears the preference')
    parser.add_argument("--run-dir", default=None,
                        help="a running `comdrive up`'s directory: its passenger identity (RUN_DIR/bus/passenger.json5)")
    parser.add_argument("--wait-s", type=float, default=WAIT_S, help="how long to wait for the style service")
    busmod.add_bus_arguments(parser)


def run(args: argparse.Namespace) -> int:
    try:
        text = check_preference_text(args.text)
    except ValueError as err:
        raise SystemExit(f"comdrive prefer: {err}") from None
    if args.run_dir is not None and args.zenoh_config is None:
        config = Path(args.run_dir) / "bus" / "passenger.json5"
        if not config.is_file():
            raise SystemExit(f"comdrive prefer: no passenger identity at {config} (a run on a plain bus? "
                             "then give --zenoh-connect ENDPOINT instead)")
        args.zenoh_config = str(config)
    try:
        bus = open_from_args(args)
    except busmod.BusError as err:
        raise SystemExit(f"comdrive prefer: {err}") from None
    try:
        if bus.wait_alive(["style"], args.wait_s):  # the services still missing
            raise SystemExit(f"comdrive prefer: no style service alive on the bus within {args.wait_s:g} s")
        statuses = bus.queue(STYLE_STATUS)
        publisher = bus.publisher(PASSENGER_PREFERENCE)
        deadline = time.monotonic() + args.wait_s
        while time.monotonic() < deadline:
            # seq from the wall clock: a later `comdrive prefer` always follows an earlier one; sent
            # again each second until the style's status shows it (a subscriber still matching)
            publisher.put(Preference(seq=time.time_ns(), text=text))
            until = min(time.monotonic() + 1.0, deadline)
            while (status := statuses.get(timeout_s=max(until - time.monotonic(), 0.0))) is not None:
                if status.preference == text:
                    print(f"preference in force: {text!r}" if text else "preference cleared")
                    return 0
        raise SystemExit(f"comdrive prefer: the style service did not confirm the preference within "
                         f"{args.wait_s:g} s")
    finally:
        bus.close()
