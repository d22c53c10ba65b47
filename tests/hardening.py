"""What the hardening tests (``tests/test_hardening_*.py``) share: the repository's paths, the
one-line check of an error message, a service's parsed arguments and a minimal chat prompt.
"""

from __future__ import annotations

import argparse
from pathlib import Path


REPO = Path(__file__).resolve().parents[1]
DEPLOY = REPO / "deploy"


def one_line(message: str) -> str:
    """``message`` if it is one clear line: no newline, no traceback, no Rust internals."""
    assert "\n" not in message, message
    assert "Traceback" not in message and ".rs:" not in message, message
    assert "Message {" not in message and "Location {" not in message, message
    return message


def service_args(module, argv: list[str]) -> argparse.Namespace:
    parser = argparse.ArgumentParser()
    module.add_arguments(parser)
    return parser.parse_args(argv)


MESSAGES = [{"role": "system", "content": "s"}, {"role": "user", "content": "q"}]
