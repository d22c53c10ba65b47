"""The bounded Jinja sandbox the style prompts render in: resource limits on top of
:class:`jinja2.sandbox.SandboxedEnvironment`, so that a template cannot make a render build a huge
string, compute a huge number or run without end.

A template that breaks a limit gets :func:`violation`, a ``SecurityError`` that
:class:`~services.style.prompting.PromptBuilder` reports as a "sandbox violation" naming the file
and the line (``tests/test_template_bombs.py`` tries each kind of bomb).
"""

from __future__ import annotations

import collections.abc
import functools
import re
from collections.abc import Sequence
from typing import Any

import jinja2
import jinja2.compiler
import jinja2.filters
import jinja2.nodes
import jinja2.sandbox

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
            raise violation(f"iterating past {MAX_PROMPT_CHARS} characters of content is not allowed")
        yield item


def _bounded_args(args: Sequence[Any]) -> list[Any]:
    """Arguments for a filter or a method: containers size-checked, iterators counted."""
    out = []
    for value in args:
        if isinstance(value, (str, bytes, list, tuple, set, frozenset, dict)):
            if _too_long(value):
                raise violation(f"values longer than {MAX_PROMPT_CHARS} are not allowed")
        elif isinstance(value, collections.abc.Iterator):
            value = _bounded_iter(value)
        out.append(value)
    return out


def violation(reason: str) -> jinja2.exceptions.SecurityError:
    return jinja2.exceptions.SecurityError(reason)


def _check_result(value: Any) -> Any:
    if _too_long(value):
        raise violation(f"values longer than {MAX_PROMPT_CHARS} are not allowed")
    if isinstance(value, int) and value.bit_length() > MAX_TEMPLATE_INT_BITS:
        raise violation(f"integers above {MAX_TEMPLATE_INT_BITS} bits are not allowed")
    return value


def _refuse_if_larger(predicted: int, what: str) -> None:
    if predicted > MAX_PROMPT_CHARS:
        raise violation(f"{what} would build {predicted} characters, more than {MAX_PROMPT_CHARS}: not run")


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
        raise violation(f"str.{name} is not allowed in a prompt template")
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
            raise violation(f"numbers above {MAX_TEMPLATE_INT} may not be passed to a filter or method")


def _check_format(fmt: Any) -> None:
    if isinstance(fmt, str) and _BIG_FORMAT_WIDTH.search(fmt):
        raise violation(f"format widths above {MAX_TEMPLATE_INT} are not allowed")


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
            raise violation(f"range() calls of one render may yield at most {MAX_RANGE_ITEMS} items in all")
        return rng

    def bounded_concat(self, parts: Sequence[Any]) -> str:
        return _check_result("".join(map(str, parts)))

    def call_binop(self, context: Any, operator: str, left: Any, right: Any) -> Any:
        if operator == "*":
            seq, n = (left, right) if isinstance(right, int) else (right, left)
            if isinstance(n, int) and isinstance(seq, (str, bytes, list, tuple)) and \
                    max(_size(seq), 1) * max(n, 0) > MAX_PROMPT_CHARS:
                raise violation(f"repetition longer than {MAX_PROMPT_CHARS} items is not allowed")
            if isinstance(left, int) and isinstance(right, int) and \
                    left.bit_length() + right.bit_length() > MAX_TEMPLATE_INT_BITS:
                raise violation(f"integers above {MAX_TEMPLATE_INT_BITS} bits are not allowed")
        elif operator == "**":
            if isinstance(right, (int, float)) and abs(right) > MAX_TEMPLATE_EXPONENT and \
                    isinstance(left, (int, float)) and abs(left) > 1:
                raise violation(f"exponents above {MAX_TEMPLATE_EXPONENT} are not allowed")
            if isinstance(left, int) and isinstance(right, int) and right > 0 and \
                    left.bit_length() * right > MAX_TEMPLATE_INT_BITS:  # before the C loop runs
                raise violation(f"integers above {MAX_TEMPLATE_INT_BITS} bits are not allowed")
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
