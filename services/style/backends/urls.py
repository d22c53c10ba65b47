"""Backend URLs: parsing them into a backend (:func:`make_backend`), and keeping secrets out
of them and out of everything that shows them (:func:`redact_url`).

An API key is read only from the environment variable named by ``api_key_env`` (default
``OPENAI_API_KEY``); a key or credentials in the URL are refused.
"""

from __future__ import annotations

import logging
import math
import os
import re
from typing import Any
from urllib.parse import parse_qsl, urlsplit

from services.style import judges
from services.style.backends.base import (
    DEFAULT_OLLAMA_MODEL, DEFAULT_OLLAMA_PORT, OLLAMA_KEEP_ALIVE, VALID_FORMS, Backend,
)
from services.style.backends.http import OllamaBackend, OpenAIBackend
from services.style.backends.mock import _MOCK_KEYS, MockBackend, OracleBackend

log = logging.getLogger(__name__)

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


#: The options that may be given bare (``?adversarial``), and the values a flag option takes.
_FLAG_OPTIONS = ("adversarial",)
_FLAG_VALUES = {"": True, "1": True, "true": True, "0": False, "false": False}


def _bad(url: str, why: str) -> ValueError:
    return ValueError(f"invalid backend {_redact(url)!r}: {why}; valid forms: {VALID_FORMS}")


def _query(url: str, query: str, allowed: tuple[str, ...]) -> dict[str, str]:
    # a bare flag (?adversarial) is that option with an empty value; any other bare word (a key
    # pasted in, say) stays unparseable and is never echoed
    query = "&".join(part + "=" if part in _FLAG_OPTIONS and part in allowed else part for part in query.split("&"))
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
            elif key == "adversarial":
                if value.lower() not in _FLAG_VALUES:
                    raise _bad(url, f"adversarial={value!r}: give it bare (?adversarial) or as "
                                    f"{'/'.join(v for v in _FLAG_VALUES if v)}")
                kwargs[key] = _FLAG_VALUES[value.lower()]
            else:
                kwargs[key] = _number(url, key, value, 0.0, 1.0)
        if "style" in kwargs and ("wrong" in kwargs or kwargs.get("adversarial")):
            raise _bad(url, "a forced style cannot be wrong: give style, or wrong / adversarial")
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
