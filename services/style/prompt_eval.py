"""Offline evaluation of prompt templates against a labelled few-shot set.

For every template directory and every example of the evaluated set: build the prompt with
:class:`PromptBuilder` from the example's facts plus the ``shots`` nearest examples of the
*pool* (``--examples``, default the curated set; never the evaluated set itself), send the
example's JPEG and the messages to the backend, parse the text with :func:`parse_answer` and
compare the decision with the example's labelled answer.

Figures per template (all over every example of the set; an invalid answer or a failed request
counts as a miss, so ``style_accuracy <= valid_rate``):

* ``valid_rate`` — share of answers :func:`parse_answer` accepts.
* ``style_accuracy`` — share of answers whose ``style`` equals the label's.
* ``level_agreement`` — per weight, share of answers naming the same level as the label for
  that weight, a weight left out counting as its own level ``"absent"``; ``mean`` is the mean
  over the weights.
* ``latency_ms`` — ``p50`` / ``p95`` of the wall-clock time of each backend request
  (failed ones included).
* ``rejections`` — count per :data:`services.style.answer.REJECTION_CODES` code, and
  ``backend_<code>`` for requests that failed (:class:`BackendError` codes).

The JSON report: ``{"machine", "command", "commit", "backend", "set", "examples", "shots", "n_examples", "templates":
{<name>: {"template_dir", "system_hash", "valid_rate", "style_accuracy", "level_agreement",
"latency_ms", "rejections"}}}``; template names are the directory names (made unique).
"""

from __future__ import annotations

import argparse
import collections
import dataclasses
import functools
import logging
import math
import sys
import time
from collections.abc import Callable, Sequence
from concurrent.futures import Executor, as_completed
from pathlib import Path
from typing import Any

import numpy as np

from services.common.weights import WEIGHT_NAMES
from services.common import jsonio, provenance
from services.common.executors import add_executor_arguments, open_executor
from services.style.answer import Decision, answer_schema, parse_answer
from services.style.backends import Backend, BackendError, make_backend, redact_url
from services.style.fewshot import Example, FewShotError, load_examples, select_examples
from services.style.prompting import DEFAULT_TEMPLATE_DIR, PromptBuilder, PromptTemplateError
from services.style.stream import DEFAULT_EXAMPLES, DEFAULT_SHOTS

log = logging.getLogger(__name__)

#: The level of a weight an answer leaves out.
ABSENT = "absent"
DEFAULT_TIMEOUT_S = 60.0
#: The figures reported per template (keys of each ``templates`` entry of the JSON).
METRIC_KEYS = ("valid_rate", "style_accuracy", "level_agreement", "latency_ms", "rejections")


class EvalError(ValueError):
    """Bad input to the evaluation (directory, set, template, backend); one line."""


def levels_of(adjustments: Sequence[Any]) -> dict[str, str]:
    """Level per weight (``"absent"`` for a weight not adjusted); items are dicts or structs."""
    levels = {name: ABSENT for name in WEIGHT_NAMES}
    for adj in adjustments:
        weight = adj["weight"] if isinstance(adj, dict) else adj.weight
        level = adj["level"] if isinstance(adj, dict) else adj.level
        levels[weight] = level
    return levels


@dataclasses.dataclass
class _Tally:
    """Running counts of one template."""

    name: str
    template_dir: Path
    system_hash: str
    n: int = 0
    valid: int = 0
    style_correct: int = 0
    level_agree: collections.Counter = dataclasses.field(default_factory=collections.Counter)
    latencies_ms: list[float] = dataclasses.field(default_factory=list)
    rejections: collections.Counter = dataclasses.field(default_factory=collections.Counter)

    def add(self, example: Example, decision: Decision | None, latency_ms: float,
            rejection: str | None) -> None:
        self.n += 1
        self.latencies_ms.append(latency_ms)
        if decision is None:
            self.rejections[rejection or "invalid"] += 1
            return
        self.valid += 1
        self.style_correct += decision.style == example.answer["style"]
        truth = levels_of(example.answer["adjustments"])
        said = levels_of(decision.adjustments)
        for name in WEIGHT_NAMES:
            self.level_agree[name] += said[name] == truth[name]

    def report(self) -> dict[str, Any]:
        n = max(self.n, 1)
        agreement = {name: self.level_agree[name] / n for name in WEIGHT_NAMES}
        agreement["mean"] = sum(agreement.values()) / len(WEIGHT_NAMES)
        lat = np.asarray(self.latencies_ms, dtype=float)
        return {
            "template_dir": _shown(self.template_dir),
            "system_hash": self.system_hash,
            "n": self.n,
            "valid_rate": self.valid / n,
            "style_accuracy": self.style_correct / n,
            "level_agreement": agreement,
            "latency_ms": {
                "p50": float(np.percentile(lat, 50)) if lat.size else math.nan,
                "p95": float(np.percentile(lat, 95)) if lat.size else math.nan,
            },
            "rejections": dict(sorted(self.rejections.items())),
        }


def _same_dir(a: Path, b: Path) -> bool:
    try:
        return a.resolve() == b.resolve() or a.samefile(b)
    except OSError:
        return False


def _template_names(dirs: Sequence[Path]) -> list[str]:
    names: list[str] = []
    for d in dirs:
        base = d.name or str(d)
        name, i = base, 2
        while name in names:
            name, i = f"{base}#{i}", i + 1
        names.append(name)
    return names


def load_inputs(
    set_dir: Path, examples_dir: Path, template_dirs: Sequence[Path], shots: int
) -> tuple[list[Example], list[Example], list[tuple[str, PromptBuilder]]]:
    """Validate and load everything; raise :class:`EvalError` with one line."""
    if shots < 0:
        raise EvalError(f"--shots must be >= 0, got {shots}")
    if not set_dir.is_dir():
        raise EvalError(f"{set_dir}: evaluation set directory not found")
    if _same_dir(set_dir, examples_dir):
        raise EvalError(
            f"--set and --examples are the same directory ({set_dir}): few-shot examples must "
            "never come from the evaluated set"
        )
    try:
        evaluated = load_examples(set_dir)
    except FewShotError as exc:
        raise EvalError(str(exc)) from None
    if not evaluated:
        raise EvalError(f"{set_dir}: evaluation set has no examples (*.json)")
    for example in evaluated:
        if example.image is None:
            raise EvalError(f"{set_dir}: example {example.id!r} has no image (needed to ask)")
    pool: list[Example] = []
    if shots > 0:
        try:
            pool = load_examples(examples_dir)
        except FewShotError as exc:
            raise EvalError(str(exc)) from None
        ids = {e.id for e in evaluated}
        overlap = [e.id for e in pool if e.id in ids]
        if overlap:
            log.warning("%d pool examples share an id with the evaluated set; not used (%s...)",
                        len(overlap), overlap[0])
            pool = [e for e in pool if e.id not in ids]
        if not pool:
            raise EvalError(
                f"{examples_dir}: no few-shot examples to select from (--shots {shots})"
            )
    builders: list[tuple[str, PromptBuilder]] = []
    for name, directory in zip(_template_names(template_dirs), template_dirs):
        try:
            builder = PromptBuilder(directory)
            builder.build(evaluated[0].facts, select_examples(pool, evaluated[0].facts, shots))
        except PromptTemplateError as exc:
            raise EvalError(f"template {exc}") from None
        builders.append((name, builder))
    return evaluated, pool, builders


def evaluate(
    backend: Backend,
    set_dir: Path,
    evaluated: Sequence[Example],
    pool: Sequence[Example],
    builders: Sequence[tuple[str, PromptBuilder]],
    shots: int,
    timeout_s: float = DEFAULT_TIMEOUT_S,
    progress: Callable[[str, Example], None] | None = None,
    executor: Executor | None = None,
    backend_url: str | None = None,
) -> dict[str, dict[str, Any]]:
    """Run every example through every template; the per-template report (see module doc).

    ``executor`` (``services.common.executors``, e.g. Ray tasks): each request runs there, on a
    backend built from ``backend_url`` once per worker process; prompts are built and answers
    parsed here, and tallied in the serial order, so the report equals the serial one but for
    the latencies when the backend answers each request on its own (a real VLM, ``mock://`` and
    ``oracle://`` without injected faults, whose draws follow the order of the requests)."""
    schema = answer_schema()
    images = {e.id: (set_dir / e.image).read_bytes() for e in evaluated if e.image}
    # a backend that judges from the facts (mock, oracle) gets them as data, as in the stream
    reads_facts = getattr(backend, "reads_facts", False)
    asks: list[tuple[str, Example, list[dict]]] = []  # (template, example, messages) in serial order
    for name, builder in builders:
        for example in evaluated:
            try:
                prompt = builder.build(example.facts, select_examples(pool, example.facts, shots))
            except PromptTemplateError as exc:
                raise EvalError(f"template {exc}") from None
            asks.append((name, example, prompt.messages))

    def job(example: Example, messages: list[dict]) -> tuple:
        return (images[example.id], messages, schema, timeout_s, {"facts": example.facts} if reads_facts else {})

    outcomes: list[tuple[str, Any, float] | None] = [None] * len(asks)
    if executor is None:
        for i, (name, example, messages) in enumerate(asks):
            outcomes[i] = _ask(backend, *job(example, messages))
            if outcomes[i][0] == "invalid":
                break  # reported below, before any figure
            if progress is not None:
                progress(name, example)
    else:
        if backend_url is None:
            raise ValueError("evaluate: an executor needs backend_url (its workers build their own backend)")
        futures = {executor.submit(_ask_in_worker, backend_url, *job(example, messages)): i
                   for i, (_, example, messages) in enumerate(asks)}
        for future in as_completed(futures):
            i = futures[future]
            outcomes[i] = future.result()
            if progress is not None:
                progress(asks[i][0], asks[i][1])
    tallies = {name: _Tally(name, builder.template_dir, builder.build(evaluated[0].facts).system_hash)
               for name, builder in builders}
    for (name, example, _), outcome in zip(asks, outcomes):
        if outcome is None:  # not asked: an earlier request was invalid
            break
        kind, value, latency_ms = outcome
        if kind == "invalid":  # the request itself is invalid (e.g. not a JPEG)
            raise EvalError(f"{set_dir}: example {example.id!r}: {value}")
        if kind == "backend":
            log.debug("%s / %s: backend %s", name, example.id, value)
            tallies[name].add(example, None, latency_ms, f"backend_{value.split(':', 1)[0]}")
            continue
        parsed = parse_answer(value)
        if isinstance(parsed, Decision):
            tallies[name].add(example, parsed, latency_ms, None)
        else:
            log.debug("%s / %s: rejected %s: %s", name, example.id, parsed.code, parsed.reason)
            tallies[name].add(example, None, latency_ms, parsed.code)
    return {name: tally.report() for name, tally in tallies.items()}


def _ask(backend: Backend, image: bytes, messages: list[dict], schema: dict, timeout_s: float,
         extra: dict) -> tuple[str, Any, float]:
    """One request: ``("text", answer text, ms)``, ``("backend", "<code>: <reason>", ms)`` for a
    failed request, or ``("invalid", reason, 0)`` for a request the backend refuses to send."""
    t0 = time.perf_counter()
    try:
        text = backend.ask(image, messages, schema, timeout_s, **extra).text
    except ValueError as exc:
        return "invalid", str(exc), 0.0
    except BackendError as exc:
        return "backend", str(exc), (time.perf_counter() - t0) * 1000.0
    return "text", text, (time.perf_counter() - t0) * 1000.0


@functools.cache
def _worker_backend(url: str) -> Backend:
    return make_backend(url)


def _ask_in_worker(url: str, *request) -> tuple[str, Any, float]:
    """:func:`_ask` in an executor's worker process, on its own backend of ``url``."""
    return _ask(_worker_backend(url), *request)


# ============================================================================ CLI
def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Arguments of ``comdrive prompts eval``."""
    parser.add_argument("--backend", required=True,
                        help="backend URL, e.g. mock:// or ollama://HOST:PORT/MODEL")
    parser.add_argument("--set", required=True, dest="set_dir", metavar="DIR",
                        help="labelled set to evaluate (e.g. fewshot_dataset/heldout)")
    parser.add_argument("--template", action="append", dest="templates", metavar="DIR",
                        help="prompt template dir; repeat to compare "
                        "(default: the repo's prompts/)")
    parser.add_argument("--shots", type=int, default=DEFAULT_SHOTS,
                        help=f"few-shot examples per prompt (default {DEFAULT_SHOTS})")
    parser.add_argument("--examples", default=None,
                        help="few-shot pool (default fewshot_dataset/curated; never the --set dir)")
    parser.add_argument("--timeout-s", type=float, default=DEFAULT_TIMEOUT_S,
                        help=f"per-request timeout (default {DEFAULT_TIMEOUT_S:g} s)")
    parser.add_argument("--out", required=True, help="write the JSON report here")
    add_executor_arguments(parser, workers=False)


def side_by_side(reports: dict[str, dict[str, Any]]) -> str:
    """Metrics as rows, templates as columns (plain text)."""
    names = list(reports)
    rows: list[tuple[str, list[str]]] = []

    def row(label: str, get: Callable[[dict[str, Any]], Any], fmt: str) -> None:
        rows.append((label, [format(get(reports[n]), fmt) for n in names]))

    row("valid_rate", lambda r: r["valid_rate"], ".3f")
    row("style_accuracy", lambda r: r["style_accuracy"], ".3f")
    for weight in (*WEIGHT_NAMES, "mean"):
        row(f"level {weight}", lambda r, w=weight: r["level_agreement"][w], ".3f")
    row("latency p50 ms", lambda r: r["latency_ms"]["p50"], ".1f")
    row("latency p95 ms", lambda r: r["latency_ms"]["p95"], ".1f")
    codes = sorted({c for r in reports.values() for c in r["rejections"]})
    for code in codes:
        row(f"rejected {code}", lambda r, c=code: r["rejections"].get(c, 0), "d")
    header = ["metric", *names]
    body = [[label, *cells] for label, cells in rows]
    widths = [max(len(h), *(len(r[i]) for r in body)) for i, h in enumerate(header)]

    def line(cells: Sequence[str]) -> str:  # metric names left, figures right aligned
        return "  ".join(
            c.ljust(w) if i == 0 else c.rjust(w) for i, (c, w) in enumerate(zip(cells, widths))
        )

    return "\n".join([line(header), line(["-" * w for w in widths]), *map(line, body)])


def _shown(path: Path) -> str:
    """``path`` relative to the working directory when it lies below it (a report does not
    carry the checkout's absolute location)."""
    try:
        return str(path.resolve().relative_to(Path.cwd().resolve()))
    except ValueError:
        return str(path)


def run(args: argparse.Namespace) -> int:
    """``comdrive prompts eval``: evaluate, show a bar, print the table, write the JSON."""
    from tqdm import tqdm

    meta = provenance.record(getattr(args, "argv", None))  # the load average before the first ask
    set_dir = Path(args.set_dir)
    examples_dir = Path(args.examples) if args.examples else DEFAULT_EXAMPLES
    template_dirs = [Path(t) for t in args.templates] if args.templates else [DEFAULT_TEMPLATE_DIR]
    try:
        if not (math.isfinite(args.timeout_s) and args.timeout_s > 0):
            raise EvalError(f"--timeout-s must be a positive number, got {args.timeout_s}")
        evaluated, pool, builders = load_inputs(set_dir, examples_dir, template_dirs, args.shots)
        try:
            backend = make_backend(args.backend)
            # local: every request from this process, one after the other
            executor = open_executor(args.executor, 1, args.ray_address, local=lambda _n: None)
        except ValueError as exc:  # ExecutorError is one too
            raise EvalError(str(exc)) from None
        bar = tqdm(total=len(builders) * len(evaluated), desc="prompts eval", unit="ask",
                   file=sys.stderr)

        def progress(name: str, example: Example) -> None:
            bar.update(1)
            bar.set_postfix(template=name)

        try:
            reports = evaluate(backend, set_dir, evaluated, pool, builders, args.shots,
                               args.timeout_s, progress, executor=executor, backend_url=args.backend)
        finally:
            bar.close()
            backend.close()
            if executor is not None:
                executor.shutdown(cancel_futures=True)
    except EvalError as exc:
        print(f"comdrive prompts eval: {exc}", file=sys.stderr)
        return 2
    report = {
        **meta,
        "backend": redact_url(args.backend),
        "set": str(set_dir),
        "examples": _shown(examples_dir) if args.shots > 0 else None,
        "shots": args.shots,
        "n_examples": len(evaluated),
        "templates": reports,
    }
    print(side_by_side(reports))
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    jsonio.write_atomic(out, report)
    print(f"wrote {out}")
    return 0


def main(argv: list[str] | None = None) -> int:
    """``python -m services.style.prompt_eval ...`` (until the CLI is wired)."""
    parser = argparse.ArgumentParser(prog="python -m services.style.prompt_eval",
                                     description="evaluate prompt templates on a labelled set")
    add_arguments(parser)
    args = parser.parse_args(argv)
    logging.basicConfig(level=logging.WARNING, format="%(levelname)s %(name)s: %(message)s")
    return run(args)


if __name__ == "__main__":
    sys.exit(main())
