"""Prompt templates -> chat messages for the style VLM.

Templates live in a directory (default: the repository's ``prompts/``) and are rendered with
:class:`jinja2.sandbox.SandboxedEnvironment` and :class:`jinja2.StrictUndefined`:

* ``system.md.j2`` — the role, the weights (names, base values, meaning), the level ranges and
  the answer format. Rendered with :func:`template_context`.
* ``question.md.j2`` — one scene: the context plus ``facts`` (a :class:`SceneFacts` dict) and
  ``has_image`` (``True`` only for the current scene, whose camera frame the backend attaches).

Weight names, base weights, level ranges and styles are read from
:mod:`services.common.weights` at render time, never typed into a template.

Messages: ``[system, (user: example question, assistant: example answer) * k, user: current
question]``, each ``{"role": ..., "content": str}``; the backend attaches the one image to the
last user message. A template that does not compile or render raises
:class:`PromptTemplateError` naming the file, the line and the reason.
"""

from __future__ import annotations

import collections.abc
import functools
import hashlib
import json
import logging
import re
import sys
import time
import traceback
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import jinja2
import jinja2.compiler
import jinja2.filters
import jinja2.nodes
import jinja2.sandbox

from services.common import weights
from services.style.answer import MAX_RATIONALE_CHARS, answer_schema
from services.style.facts import GAP_HORIZON_M, SceneFacts
from services.style.fewshot import Example

log = logging.getLogger(__name__)

#: The repository's prompt directory.
DEFAULT_TEMPLATE_DIR = Path(__file__).resolve().parents[2] / "prompts"
SYSTEM_TEMPLATE = "system.md.j2"
QUESTION_TEMPLATE = "question.md.j2"

#: Resource limits of the sandbox (the stock one bounds only ``range`` at 100,000 items): no
#: string or list longer than MAX_PROMPT_CHARS may be built, by ``*``, ``+``, ``~``, ``%``, a
#: filter or a method (``'a' * 10**9``, 40 doublings of ``s ~ s``); no number above
#: MAX_TEMPLATE_INT may be passed to a filter or method (``'a'|center(10**9)``) nor written as a
#: format width (``'%01000000000d' % 1``); no exponent above MAX_TEMPLATE_EXPONENT; all ``range``
#: calls of one render share MAX_RANGE_ITEMS items (nested loops); the rendered prompt is cut off
#: with an error once it passes MAX_PROMPT_CHARS. Each is a "sandbox violation" naming the file
#: and line. (Prompt templates are the user's own files; the limits are for shared ones.)
#: Sizes count content, not items: a list of 99,999 strings of 99,999 characters is 10^10, so
#: ``(['a'*99999]*99999)|join`` is refused at the repetition, before anything is built; an
#: iterator handed to a filter or a method (``range(n)|map(...)|join``) is consumed through a
#: counter that stops it at MAX_PROMPT_CHARS. Time: one render may take at most
#: MAX_RENDER_S seconds (checked on every line and call of the template's code, so a loop
#: that builds nothing stops too). The filters and string methods that can build more than they
#: are given (``replace``, ``join``, ``format`` and ``%``, ``indent``, ``wordwrap``,
#: ``expandtabs``) have their result's size predicted from their operands and are refused before
#: they run (``str.translate`` is refused outright), so no single call in C builds a huge value.
MAX_PROMPT_CHARS = 100_000
MAX_TEMPLATE_INT = 100_000
MAX_TEMPLATE_EXPONENT = 64
MAX_RANGE_ITEMS = 100_000
MAX_RENDER_S = 1.0
#: Largest integer a template may compute, in bits (10**1233): ``**`` and ``*`` on integers are
#: refused *before* they run when their result would be larger, so no big-number arithmetic in
#: C (which the per-line time check cannot interrupt) ever runs long.
MAX_TEMPLATE_INT_BITS = 4096
_BIG_FORMAT_WIDTH = re.compile(r"[%{:][^%{}:]{0,8}?\d{6,}")


def _size(value: Any, limit: int = MAX_PROMPT_CHARS) -> int:
    """Content size of ``value``: characters of a string, items plus the sizes of the items of
    a list, tuple, set or dict (recursively); counting stops once past ``limit``."""
    if isinstance(value, (str, bytes)):
        return len(value)
    if isinstance(value, dict):
        value = [*value.keys(), *value.values()]
    if isinstance(value, (list, tuple, set, frozenset)):
        total = len(value)
        for item in value:
            if total > limit:
                break
            if isinstance(item, (str, bytes, list, tuple, set, frozenset, dict)):
                total += _size(item, limit - total)
        return total
    return 0


def _too_long(value: Any) -> bool:
    return _size(value) > MAX_PROMPT_CHARS


def _bounded_iter(items: Any) -> Any:
    """``items`` consumed through a counter: at most MAX_PROMPT_CHARS of content in all."""
    total = 0
    for item in items:
        total += max(_size(item), 1)
        if total > MAX_PROMPT_CHARS:
            raise _violation(f"iterating past {MAX_PROMPT_CHARS} characters of content is not allowed")
        yield item


def _bounded_args(args: Sequence[Any]) -> list[Any]:
    """Arguments for a filter or a method: containers size-checked, iterators counted."""
    out = []
    for value in args:
        if isinstance(value, (str, bytes, list, tuple, set, frozenset, dict)):
            if _too_long(value):
                raise _violation(f"values longer than {MAX_PROMPT_CHARS} are not allowed")
        elif isinstance(value, collections.abc.Iterator):
            value = _bounded_iter(value)
        out.append(value)
    return out


def _violation(reason: str) -> jinja2.exceptions.SecurityError:
    return jinja2.exceptions.SecurityError(reason)


def _check_result(value: Any) -> Any:
    if _too_long(value):
        raise _violation(f"values longer than {MAX_PROMPT_CHARS} are not allowed")
    if isinstance(value, int) and value.bit_length() > MAX_TEMPLATE_INT_BITS:
        raise _violation(f"integers above {MAX_TEMPLATE_INT_BITS} bits are not allowed")
    return value


def _refuse_if_larger(predicted: int, what: str) -> None:
    if predicted > MAX_PROMPT_CHARS:
        raise _violation(f"{what} would build {predicted} characters, more than {MAX_PROMPT_CHARS}: not run")


def _arg(args: Sequence[Any], kwargs: dict[str, Any], i: int, name: str, default: Any = None) -> Any:
    return args[i] if len(args) > i else kwargs.get(name, default)


def _predict_replace(s: Any, old: Any, new: Any, count: Any = None) -> None:
    """``s.replace(old, new[, count])``: its size, from counting ``old`` (no copy is made)."""
    if not (isinstance(s, str) and isinstance(old, str) and isinstance(new, str)):
        return
    n = len(s) + 1 if old == "" else s.count(old)
    if isinstance(count, int) and count >= 0:
        n = min(n, count)
    _refuse_if_larger(len(s) + n * (len(new) - len(old)), "replace")


def _predict_join(sep: Any, items: Any) -> Any:
    """``sep.join(items)``: its size; an iterator is first taken in through the counter."""
    if isinstance(items, collections.abc.Iterator):
        items = list(_bounded_iter(items))
    if isinstance(sep, str) and isinstance(items, (list, tuple, set, frozenset, dict, str)):
        _refuse_if_larger(_size(items) + len(sep) * max(len(items) - 1, 0), "join")
    return items


def _predict_format(fmt: Any, args: Sequence[Any], kwargs: dict[str, Any], marker: str) -> None:
    """``fmt.format(...)`` / ``fmt % ...``: each replacement field may hold the largest argument."""
    if not isinstance(fmt, str):
        return
    _check_format(fmt)
    largest = max((_size(v) if isinstance(v, (str, bytes, list, tuple, set, frozenset, dict)) else 32
                   for v in (*args, *kwargs.values())), default=0)
    _refuse_if_larger(len(fmt) + fmt.count(marker) * largest, "format")


def _predict_method(method: Any, args: Sequence[Any], kwargs: dict[str, Any]) -> tuple[Any, ...]:
    """Refuse a string method whose result would be too large, before it runs; the args."""
    method = getattr(method, "__wrapped__", method)  # jinja2 wraps str.format in a safe formatter
    owner, name = getattr(method, "__self__", None), getattr(method, "__name__", "")
    if not isinstance(owner, str):
        return tuple(args)
    if name == "replace":
        _predict_replace(owner, _arg(args, kwargs, 0, "old"), _arg(args, kwargs, 1, "new"), _arg(args, kwargs, 2, "count"))
    elif name == "join" and args:
        args = (_predict_join(owner, args[0]), *args[1:])
    elif name in ("format", "format_map"):
        values = [*args, *(args[0].values() if name == "format_map" and args and isinstance(args[0], dict) else ())]
        _predict_format(owner, values, kwargs, "{")
    elif name == "expandtabs":
        tabsize = _arg(args, kwargs, 0, "tabsize", 8)
        if isinstance(tabsize, int):
            _refuse_if_larger(len(owner) + owner.count("\t") * max(tabsize, 0), "expandtabs")
    elif name in ("translate", "maketrans"):  # a table may map each character to a long string
        raise _violation(f"str.{name} is not allowed in a prompt template")
    return tuple(args)


def _predict_filter(fn: Any, args: tuple[Any, ...], kwargs: dict[str, Any]) -> tuple[Any, ...]:
    """Refuse a filter whose result would be too large, before it runs; the args."""
    f = jinja2.filters
    if fn is f.do_replace and len(args) >= 4:  # (eval_ctx, s, old, new[, count])
        _predict_replace(str(args[1]), args[2], args[3], _arg(args, kwargs, 4, "count"))
    elif fn is f.do_join and len(args) >= 2:  # (eval_ctx, value, d='', attribute=None)
        items = _predict_join(str(_arg(args, kwargs, 2, "d", "")), args[1])
        args = (args[0], items, *args[2:])
    elif fn is f.do_indent and args:  # (s, width=4, first=False, blank=False)
        width = _arg(args, kwargs, 1, "width", 4)
        text = str(args[0])
        if isinstance(width, str):
            _refuse_if_larger(len(text) + (text.count("\n") + 1) * len(width), "indent")
        elif isinstance(width, int):
            _refuse_if_larger(len(text) + (text.count("\n") + 1) * max(width, 0), "indent")
    elif fn is f.do_wordwrap and len(args) >= 2:  # (environment, s, width=79, break_long_words, wrapstring)
        text, width = str(args[1]), _arg(args, kwargs, 2, "width", 79)
        wrap = _arg(args, kwargs, 4, "wrapstring", None)
        if isinstance(width, int) and width > 0:
            _refuse_if_larger(len(text) + (len(text) // width + 1) * len(wrap or "\n"), "wordwrap")
    elif fn is f.do_format and args:  # (value, *args, **kwargs)
        _predict_format(args[0], args[1:], kwargs, "%")
    return args


def _check_numbers(args: Sequence[Any], kwargs: dict[str, Any]) -> None:
    for value in (*args, *kwargs.values()):
        if isinstance(value, (int, float)) and not isinstance(value, bool) and abs(value) > MAX_TEMPLATE_INT:
            raise _violation(f"numbers above {MAX_TEMPLATE_INT} may not be passed to a filter or method")


def _check_format(fmt: Any) -> None:
    if isinstance(fmt, str) and _BIG_FORMAT_WIDTH.search(fmt):
        raise _violation(f"format widths above {MAX_TEMPLATE_INT} are not allowed")


class _BoundedCodeGenerator(jinja2.compiler.CodeGenerator):
    """Compiles ``a ~ b`` to a size-checked join (jinja2 calls ``str.join`` directly)."""

    def visit_Concat(self, node: jinja2.nodes.Concat, frame: jinja2.compiler.Frame) -> None:
        self.write("environment.bounded_concat((")
        for arg in node.nodes:
            self.visit(arg, frame)
            self.write(", ")
        self.write("))")


class BoundedSandbox(jinja2.sandbox.SandboxedEnvironment):
    """jinja2's sandbox plus the resource limits above."""

    code_generator_class = _BoundedCodeGenerator
    intercepted_binops = frozenset({"*", "**", "+", "%"})

    def __init__(self, *args: Any, **kwargs: Any) -> None:
        super().__init__(*args, **kwargs)
        self.filters = {name: _bounded_filter(fn) for name, fn in self.filters.items()}
        self.globals["range"] = self._range
        self.range_left = MAX_RANGE_ITEMS

    def _range(self, *args: int) -> range:
        rng = jinja2.sandbox.safe_range(*args)
        self.range_left -= len(rng)
        if self.range_left < 0:
            raise _violation(f"range() calls of one render may yield at most {MAX_RANGE_ITEMS} items in all")
        return rng

    def bounded_concat(self, parts: Sequence[Any]) -> str:
        return _check_result("".join(map(str, parts)))

    def call_binop(self, context: Any, operator: str, left: Any, right: Any) -> Any:
        if operator == "*":
            seq, n = (left, right) if isinstance(right, int) else (right, left)
            if isinstance(n, int) and isinstance(seq, (str, bytes, list, tuple)) and \
                    max(_size(seq), 1) * max(n, 0) > MAX_PROMPT_CHARS:
                raise _violation(f"repetition longer than {MAX_PROMPT_CHARS} items is not allowed")
            if isinstance(left, int) and isinstance(right, int) and \
                    left.bit_length() + right.bit_length() > MAX_TEMPLATE_INT_BITS:
                raise _violation(f"integers above {MAX_TEMPLATE_INT_BITS} bits are not allowed")
        elif operator == "**":
            if isinstance(right, (int, float)) and abs(right) > MAX_TEMPLATE_EXPONENT and \
                    isinstance(left, (int, float)) and abs(left) > 1:
                raise _violation(f"exponents above {MAX_TEMPLATE_EXPONENT} are not allowed")
            if isinstance(left, int) and isinstance(right, int) and right > 0 and \
                    left.bit_length() * right > MAX_TEMPLATE_INT_BITS:  # before the C loop runs
                raise _violation(f"integers above {MAX_TEMPLATE_INT_BITS} bits are not allowed")
        elif operator == "%":
            _predict_format(left, right if isinstance(right, tuple) else
                            list(right.values()) if isinstance(right, dict) else [right], {}, "%")
        return _check_result(super().call_binop(context, operator, left, right))

    def getattr(self, obj: Any, attribute: str) -> Any:
        if isinstance(obj, str) and attribute in ("format", "format_map"):
            _check_format(obj)
        return super().getattr(obj, attribute)

    def call(__self, __context: Any, __obj: Any, *args: Any, **kwargs: Any) -> Any:  # noqa: N805
        _check_numbers(args, kwargs)
        args = _predict_method(__obj, tuple(_bounded_args(args)), kwargs)
        return _check_result(super().call(__context, __obj, *args, **kwargs))


def _bounded_filter(fn: Any) -> Any:
    @functools.wraps(fn)  # keeps jinja_pass_arg (@pass_context / @pass_environment)
    def wrapper(*args: Any, **kwargs: Any) -> Any:
        _check_numbers(args[1:], kwargs)
        if fn is jinja2.filters.do_format and args:
            _check_format(args[0])
        args = _predict_filter(fn, tuple(_bounded_args(args)), kwargs)
        return _check_result(fn(*args, **kwargs))

    return wrapper


#: What each scorer term measures (docs/design/scorer.md, "The cost"); keyed by weight name.
WEIGHT_MEANINGS: dict[str, str] = {
    "w_coll": "collision or leaving the road",
    "w_dev": "heading deviation from the navigation target",
    "w_dis": "distance from the trajectory end to the target, i.e. progress",
    "w_speed": "leaving the road's speed band, too slow when aggressive, too fast when "
    "conservative",
    "w_lat": "lateral acceleration in the lane frame",
    "w_lon": "longitudinal jerk",
    "w_cent": "centripetal acceleration in curves",
}


class PromptTemplateError(ValueError):
    """A template failed to load, compile or render: ``file:line: reason``."""

    def __init__(self, file: str, line: int | None, reason: str) -> None:
        self.file = file
        self.line = line
        self.reason = " ".join(reason.split())
        where = f"{file}:{line}" if line is not None else file
        super().__init__(f"{where}: {self.reason}")


@dataclass(frozen=True)
class Prompt:
    """A rendered prompt.

    ``prompt_hash``: sha256 (hex) of all rendered text (roles and contents); ``system_hash``:
    sha256 of the rendered system prompt alone (identifies the prompt version across ticks).
    """

    messages: list[dict[str, str]]
    prompt_hash: str
    system_hash: str
    example_ids: tuple[str, ...]


def sha256_text(text: str) -> str:
    """Hex sha256 of UTF-8 text."""
    return hashlib.sha256(text.encode("utf-8")).hexdigest()


def template_context() -> dict[str, Any]:
    """Variables every template sees, built from :mod:`services.common.weights` now."""
    safety = set(weights.SAFETY_WEIGHTS)
    return {
        "weights": [
            {
                "name": name,
                "base": float(base),
                "group": "safety" if name in safety else "comfort",
                "meaning": WEIGHT_MEANINGS.get(name, ""),
                "never_lowered": name in weights.NEVER_LOWERED,
            }
            for name, base in weights.BASE_WEIGHTS.items()
        ],
        "levels": [
            {"name": name, "low": float(low), "high": float(high)}
            for name, (low, high) in weights.LEVEL_RANGES.items()
        ],
        "styles": list(weights.STYLES),
        "never_lowered": list(weights.NEVER_LOWERED),
        "max_rationale_chars": MAX_RATIONALE_CHARS,
        "schema_json": json.dumps(answer_schema()),
        "gap_horizon_m": GAP_HORIZON_M,
    }


def _template_line(exc: BaseException, filename: str) -> int | None:
    """Line in ``filename`` where a render error was raised (Jinja rewrites tracebacks)."""
    line = None
    for frame in traceback.extract_tb(exc.__traceback__):
        if frame.filename == filename:
            line = frame.lineno
    return line


class PromptBuilder:
    """Loads and compiles the templates of one directory; renders prompts from facts."""

    def __init__(self, template_dir: Path | str | None = None) -> None:
        self.template_dir = Path(template_dir) if template_dir is not None else DEFAULT_TEMPLATE_DIR
        if not self.template_dir.is_dir():
            raise PromptTemplateError(str(self.template_dir), None, "template directory not found")
        self._env = BoundedSandbox(
            loader=jinja2.FileSystemLoader(str(self.template_dir)),
            undefined=jinja2.StrictUndefined,
            autoescape=False,
            trim_blocks=True,
            lstrip_blocks=True,
            keep_trailing_newline=False,
        )
        self._templates = {name: self._load(name) for name in (SYSTEM_TEMPLATE, QUESTION_TEMPLATE)}

    def _path(self, name: str) -> str:
        return str(self.template_dir / name)

    def _load(self, name: str) -> jinja2.Template:
        try:
            return self._env.get_template(name)
        except jinja2.TemplateNotFound:
            raise PromptTemplateError(self._path(name), None, "template not found") from None
        except jinja2.TemplateSyntaxError as exc:
            raise PromptTemplateError(
                exc.filename or self._path(name), exc.lineno, f"syntax error: {exc.message}"
            ) from None

    def _render(self, name: str, context: dict[str, Any]) -> str:
        template = self._templates[name]
        filename = template.filename or self._path(name)
        previous_trace = sys.gettrace()
        try:
            self._env.range_left = MAX_RANGE_ITEMS
            parts, size = [], 0
            sys.settrace(self._deadline_tracer(time.monotonic() + MAX_RENDER_S))
            for part in template.generate(context):
                parts.append(part)
                size += len(part)
                if size > MAX_PROMPT_CHARS:
                    raise _violation(f"rendered prompt has more than {MAX_PROMPT_CHARS} characters")
            sys.settrace(previous_trace)
            return "".join(parts).strip() + "\n"
        except jinja2.exceptions.SecurityError as exc:
            raise PromptTemplateError(
                filename, _template_line(exc, filename), f"sandbox violation: {exc}"
            ) from None
        except jinja2.UndefinedError as exc:
            raise PromptTemplateError(
                filename, _template_line(exc, filename), f"undefined: {exc}"
            ) from None
        except jinja2.TemplateNotFound as exc:  # include/import of a file outside the directory
            raise PromptTemplateError(
                filename, _template_line(exc, filename),
                f"template {exc.name!r} not found: include and import may only name files "
                f"inside {self.template_dir}",
            ) from None
        except jinja2.TemplateError as exc:
            raise PromptTemplateError(
                filename, getattr(exc, "lineno", None) or _template_line(exc, filename), str(exc)
            ) from None
        except Exception as exc:  # e.g. a filter applied to the wrong type
            raise PromptTemplateError(
                filename, _template_line(exc, filename), f"{type(exc).__name__}: {exc}"
            ) from None
        finally:
            sys.settrace(previous_trace)

    def _deadline_tracer(self, deadline: float) -> Any:
        """A ``sys.settrace`` function for this thread that raises a sandbox violation once
        ``deadline`` (monotonic) passes: on every call, and on every line of template code (a
        template's compiled code carries its file name, inside the template directory)."""
        directory = str(self.template_dir)
        message = f"rendering took longer than {MAX_RENDER_S:g} s"

        def on_line(frame: Any, event: str, arg: Any) -> Any:
            if time.monotonic() > deadline:
                raise _violation(message)
            return on_line

        def on_call(frame: Any, event: str, arg: Any) -> Any:
            if time.monotonic() > deadline:
                raise _violation(message)
            return on_line if frame.f_code.co_filename.startswith(directory) else None

        return on_call

    def render_system(self) -> str:
        """The rendered system prompt."""
        return self._render(SYSTEM_TEMPLATE, template_context())

    def render_question(self, facts: SceneFacts, has_image: bool) -> str:
        """The rendered question for one scene."""
        context = template_context()
        context.update(facts=facts.to_dict(), has_image=has_image)
        return self._render(QUESTION_TEMPLATE, context)

    def build(self, facts: SceneFacts, examples: Sequence[Example] = ()) -> Prompt:
        """Chat messages for the current scene with few-shot ``examples`` (nearest first)."""
        system = self.render_system()
        messages: list[dict[str, str]] = [{"role": "system", "content": system}]
        for example in examples:
            messages.append(
                {"role": "user", "content": self.render_question(example.facts, has_image=False)}
            )
            messages.append({"role": "assistant", "content": example.answer_json})
        messages.append({"role": "user", "content": self.render_question(facts, has_image=True)})
        joined = "".join(f"<|{m['role']}|>\n{m['content']}" for m in messages)
        prompt = Prompt(
            messages=messages,
            prompt_hash=sha256_text(joined),
            system_hash=sha256_text(system),
            example_ids=tuple(e.id for e in examples),
        )
        log.debug("prompt %s (%d messages)", prompt.prompt_hash[:12], len(messages))
        return prompt


def build_prompt(
    facts: SceneFacts,
    examples: Sequence[Example] = (),
    template_dir: Path | str | None = None,
) -> Prompt:
    """One-shot convenience: :class:`PromptBuilder` (``template_dir``) then ``build``."""
    return PromptBuilder(template_dir).build(facts, examples)
