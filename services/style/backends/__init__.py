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
``contract.camera.MAX_IMAGE_BYTES`` and ``MAX_IMAGE_SIDE_PX`` a side, else ``BackendError("image")``.

The modules, one role each (import the names below from ``services.style.backends``):

* :mod:`~services.style.backends.base`    the interface: :class:`Backend`, answer, error
* :mod:`~services.style.backends.http`    the HTTP backends (Ollama, OpenAI-compatible)
* :mod:`~services.style.backends.mock`    the ``mock://`` and ``oracle://`` backends
* :mod:`~services.style.backends.frames`  the mock's frame analysis
* :mod:`~services.style.backends.urls`    URL parsing (:func:`make_backend`), secrets, redaction
"""

from services.style.backends.base import Backend, BackendAnswer, BackendError
from services.style.backends.frames import analyse_frame
from services.style.backends.http import MAX_RESPONSE_BYTES, OllamaBackend, OpenAIBackend
from services.style.backends.mock import MockBackend
from services.style.backends.urls import make_backend, redact_url

__all__ = [
    "Backend", "BackendAnswer", "BackendError", "analyse_frame", "MAX_RESPONSE_BYTES",
    "OllamaBackend", "OpenAIBackend", "MockBackend", "make_backend", "redact_url",
]
