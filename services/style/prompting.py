"""Prompt templates -> chat messages for the style VLM.

Templates live in a directory (default: the repository's ``prompts/``) and are rendered with
:class:`jinja2.sandbox.SandboxedEnvironment` and :class:`jinja2.StrictUndefined`:

* ``system.md.j2`` — the role, the weights (names, base values, meaning), the level ranges and
  the answer format. Rendered with :func:`template_context`.
* ``question.md.j2`` — one scene: the context plus ``facts`` (a :class:`SceneFacts` dict),
  ``has_image`` (``True`` only for the current scene, whose camera frame the backend attaches) and
  ``style_in_force`` (the style the car drives with now, or none) and ``preference`` (the
  passenger's, e.g. "relaxed", or none).

Weight names, base weights, level ranges and styles are read from
:mod:`services.common.weights` at render time, never typed into a template.

Messages: ``[system, (user: example question, assistant: example answer) * k, user: current
question]``, each ``{"role": ..., "content": str}``; the backend attaches the one image to the
last user message. A template that does not compile or render raises
:class:`PromptTemplateError` naming the file, the line and the reason.
"""

from __future__ import annotations

import hashlib
import json
import logging
import sys
import time
import traceback
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import jinja2
import jinja2.sandbox

from services.common import weights
from services.style.answer import MAX_RATIONALE_CHARS, answer_schema
from services.style.facts import GAP_HORIZON_M, SceneFacts
from services.style.fewshot import Example
from services.style.sandbox import MAX_PROMPT_CHARS, MAX_RANGE_ITEMS, MAX_RENDER_S, BoundedSandbox, violation

log = logging.getLogger(__name__)

#: The repository's prompt directory.
DEFAULT_TEMPLATE_DIR = Path(__file__).resolve().parents[2] / "prompts"
SYSTEM_TEMPLATE = "system.md.j2"
QUESTION_TEMPLATE = "question.md.j2"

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
                    raise violation(f"rendered prompt has more than {MAX_PROMPT_CHARS} characters")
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
                raise violation(message)
            return on_line

        def on_call(frame: Any, event: str, arg: Any) -> Any:
            if time.monotonic() > deadline:
                raise violation(message)
            return on_line if frame.f_code.co_filename.startswith(directory) else None

        return on_call

    def render_system(self) -> str:
        """The rendered system prompt."""
        return self._render(SYSTEM_TEMPLATE, template_context())

    def render_question(self, facts: SceneFacts, has_image: bool, style_in_force: str | None = None,
                        preference: str | None = None) -> str:
        """The rendered question for one scene; ``style_in_force``: the style the car drives with
        now, ``preference``: the passenger's (both None in the examples; the style also before the
        first update of an episode)."""
        context = template_context()
        context.update(facts=facts.to_dict(), has_image=has_image, style_in_force=style_in_force,
                       preference=preference)
        return self._render(QUESTION_TEMPLATE, context)

    def build(self, facts: SceneFacts, examples: Sequence[Example] = (),
              style_in_force: str | None = None, preference: str | None = None) -> Prompt:
        """Chat messages for the current scene with few-shot ``examples`` (nearest first)."""
        system = self.render_system()
        messages: list[dict[str, str]] = [{"role": "system", "content": system}]
        for example in examples:
            messages.append(
                {"role": "user", "content": self.render_question(example.facts, has_image=False)}
            )
            messages.append({"role": "assistant", "content": example.answer_json})
        messages.append({"role": "user", "content": self.render_question(
            facts, has_image=True, style_in_force=style_in_force, preference=preference)})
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
