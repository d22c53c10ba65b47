"""Build few-shot datasets from highway-env scenes: find, render and label each example; the CLI.

A dataset (format: :mod:`services.style.fewshot`) is built kind by kind. A *scene kind* is a
recipe (:data:`~services.eval.fewshot_recipes.RECIPES`): a scenario preset with overrides, a warm-up window of expert
(IDM/MOBIL) driving and an acceptance test on the scene. For each example the builder tries
seeds ``seed_start, seed_start + 1, ...``; per seed it drives the expert for a seed-dependent
number of warm-up steps (drawn from the recipe's window), then keeps stepping until the scene
passes the test or the recipe's last step is reached (then the next seed). The accepted scene
gives the 560x560 camera JPEG, its :class:`SceneFacts` and the answer :func:`label` computes
from those facts. Everything is deterministic in (kind, seed).

Files written into the output directory, per example ``<id>.json`` + ``<id>.jpg`` with
``id = <kind>-<seed>-<step:03d>`` (e.g. ``slow-leader-20004-037``), and one
``manifest.csv`` (not ``*.json``, so :func:`load_examples` ignores it) recording how each
built example was made: id, kind, scenario, overrides, seed, step.

The ego is painted in highway-env's ego green before rendering: with continuous actions (and
in expert mode) highway-env draws the ego like any other car, while the prompt and the mock
backend expect a green ego.

Labelling rule: :mod:`services.style.labelling` (written out in ``fewshot_dataset/README.md``).
"""

from __future__ import annotations

import argparse
import csv
import dataclasses
import json
import logging
import sys
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from services.common import jsonio
from services.style.facts import SceneFacts, facts_from_scene
from services.style.fewshot import FewShotError, load_examples
from services.eval.fewshot_recipes import KINDS, RECIPES, Probe, Recipe
from services.style.labelling import LABEL_RULE_VERSION, label

log = logging.getLogger(__name__)

MANIFEST_NAME = "manifest.csv"
MANIFEST_FIELDS = ("id", "kind", "scenario", "overrides", "seed", "step")
JPEG_QUALITY = 80
IMAGE_SIZE_PX = 560


class BuildError(ValueError):
    """A dataset could not be built; the message is one line."""


def example_id(kind: str, seed: int, step: int) -> str:
    return f"{kind}-{seed}-{step:03d}"


def _overrides_text(overrides: dict[str, Any]) -> str:
    return ";".join(f"{k}={v}" for k, v in sorted(overrides.items()))


def _paint_ego(sim: Any) -> None:
    from highway_env.vehicle.graphics import VehicleGraphics

    sim.ego_vehicle.color = VehicleGraphics.EGO_COLOR


def _encode_jpeg(rgb: np.ndarray) -> bytes:
    import cv2

    if rgb.shape[:2] != (IMAGE_SIZE_PX, IMAGE_SIZE_PX):
        rgb = cv2.resize(rgb, (IMAGE_SIZE_PX, IMAGE_SIZE_PX), interpolation=cv2.INTER_AREA)
    ok, buf = cv2.imencode(
        ".jpg", cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR), [cv2.IMWRITE_JPEG_QUALITY, JPEG_QUALITY]
    )
    if not ok:
        raise BuildError("JPEG encoding failed")
    return buf.tobytes()


@dataclasses.dataclass(frozen=True)
class Found:
    """One accepted scene."""

    id: str
    kind: str
    scenario: str
    overrides: dict[str, Any]
    seed: int
    step: int
    facts: SceneFacts
    jpeg: bytes

    def record(self) -> dict[str, Any]:
        """The example file's content (format of :mod:`services.style.fewshot`)."""
        return {
            "id": self.id,
            "kind": self.facts.kind,
            "facts": self.facts.to_dict(),
            "answer": label(self.facts),
            "image": f"{self.id}.jpg",
        }


def find_scene(recipe: Recipe, seed: int) -> Found | None:
    """Drive one seed of ``recipe``; the first accepted scene, or ``None``."""
    from services.sim.adapter import HighwaySim
    from services.sim.scenarios import get_scenario

    scenario = get_scenario(recipe.scenario, **recipe.overrides)
    rng = np.random.default_rng([seed, KINDS.index(recipe.kind)])
    warmup = int(rng.integers(recipe.warmup_steps[0], recipe.warmup_steps[1] + 1))
    sim = HighwaySim(scenario, seed, expert=True, render=True)
    try:
        scene = sim.reset()
        _paint_ego(sim)
        probe = Probe()
        while True:
            if scene.crashed or not scene.on_road:
                return None
            facts = facts_from_scene(scene)
            # every step feeds the probe (lateral speeds need the previous step)
            accepted = recipe.accept(sim, scene, facts, probe)
            if accepted and scene.step >= warmup:
                return Found(
                    id=example_id(recipe.kind, seed, scene.step),
                    kind=recipe.kind,
                    scenario=recipe.scenario,
                    overrides=dict(recipe.overrides),
                    seed=seed,
                    step=scene.step,
                    facts=facts,
                    jpeg=_encode_jpeg(sim.camera_rgb()),
                )
            if scene.step >= recipe.last_step or sim.done:
                return None
            scene = sim.step(None)
    finally:
        sim.close()


def read_manifest(directory: Path) -> dict[str, dict[str, str]]:
    """Rows of ``directory/manifest.csv`` by id (empty when there is none)."""
    path = Path(directory) / MANIFEST_NAME
    if not path.is_file():
        return {}
    with path.open(newline="") as fh:
        return {row["id"]: row for row in csv.DictReader(fh)}


def _write_manifest(directory: Path, rows: dict[str, dict[str, Any]]) -> None:
    path = directory / MANIFEST_NAME
    with path.open("w", newline="") as fh:
        writer = csv.DictWriter(fh, fieldnames=MANIFEST_FIELDS, lineterminator="\n")
        writer.writeheader()
        for key in sorted(rows):
            writer.writerow({k: rows[key][k] for k in MANIFEST_FIELDS})


def build(
    out_dir: Path | str,
    kinds: Sequence[str],
    per_kind: int,
    seed_start: int,
    progress: Callable[[Found], None] | None = None,
    max_seeds_per_example: int = 25,
) -> list[Found]:
    """Build ``per_kind`` examples of each kind into ``out_dir``; return what was written.

    Seeds ``seed_start, seed_start + 1, ...`` are tried per kind (the same seed numbers for
    every kind); at most ``max_seeds_per_example * per_kind`` seeds per kind, then
    :class:`BuildError`. Existing files of the same ids are overwritten; the manifest keeps
    rows of other ids. ``progress`` is called once per example written.
    """
    unknown = [k for k in kinds if k not in RECIPES]
    if unknown:
        raise BuildError(f"unknown kind {unknown[0]!r} (valid: {', '.join(KINDS)})")
    if per_kind < 1:
        raise BuildError(f"per_kind must be >= 1, got {per_kind}")
    if seed_start < 0:
        raise BuildError(f"seed_start must be >= 0, got {seed_start}")
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    rows: dict[str, dict[str, Any]] = dict(read_manifest(out))
    written: list[Found] = []
    for kind in kinds:
        recipe = RECIPES[kind]
        count = 0
        limit = max_seeds_per_example * per_kind
        for seed in range(seed_start, seed_start + limit):
            found = find_scene(recipe, seed)
            if found is None:
                log.debug("%s: seed %d gave no scene", kind, seed)
                continue
            (out / f"{found.id}.jpg").write_bytes(found.jpeg)
            (out / f"{found.id}.json").write_text(json.dumps(found.record(), indent=2) + "\n")
            rows[found.id] = {
                "id": found.id, "kind": kind, "scenario": found.scenario,
                "overrides": _overrides_text(found.overrides), "seed": seed, "step": found.step,
            }
            _write_manifest(out, rows)
            written.append(found)
            if progress is not None:
                progress(found)
            count += 1
            if count == per_kind:
                break
        else:
            raise BuildError(
                f"kind {kind!r}: only {count} of {per_kind} scenes in seeds "
                f"{seed_start}-{seed_start + limit - 1}"
            )
    load_examples(out)  # what we wrote must load
    return written


# ============================================================================ CLI
def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Arguments of ``comdrive fewshot build``."""
    parser.add_argument("--out", required=True, help="output dataset directory")
    parser.add_argument("--per-kind", type=int, default=5, help="examples per kind (default 5)")
    parser.add_argument("--seed-start", type=int, default=20000,
                        help="first seed tried (default 20000; held-out sets use another range)")
    parser.add_argument("--kinds", default=",".join(KINDS),
                        help=f"comma-separated scene kinds (default: all: {','.join(KINDS)})")


def _table(rows: list[dict[str, Any]], columns: list[tuple[str, str, str]]) -> str:
    from services.common.table import table

    return table(rows, columns)


def run(args: argparse.Namespace) -> int:
    """``comdrive fewshot build``: build, show a bar, end with a (kind, count) table."""
    from tqdm import tqdm

    kinds = [k.strip() for k in str(args.kinds).split(",") if k.strip()]
    bar = tqdm(total=len(kinds) * max(args.per_kind, 0), desc="fewshot build", unit="ex",
               file=sys.stderr)

    def progress(found: Found) -> None:
        bar.update(1)
        bar.set_postfix(kind=found.kind, seed=str(found.seed))

    try:
        written = build(Path(args.out), kinds, args.per_kind, args.seed_start, progress=progress)
    except (BuildError, FewShotError) as exc:
        bar.close()
        print(f"comdrive fewshot build: {exc}", file=sys.stderr)
        return 2
    bar.close()
    rows = []
    for kind in kinds:
        mine = [f for f in written if f.kind == kind]
        styles = {f.record()["answer"]["style"] for f in mine}
        rows.append({"kind": kind, "count": len(mine),
                     "seeds": f"{min(f.seed for f in mine)}-{max(f.seed for f in mine)}",
                     "styles": "/".join(sorted(styles))})
    rows.append({"kind": "total", "count": len(written), "seeds": "", "styles": ""})
    print(_table(rows, [("kind", "kind", "s"), ("count", "count", "d"), ("seeds", "seeds", "s"),
                        ("styles", "styles", "s")]))
    print(f"wrote {args.out}")
    return 0


def add_check_arguments(parser: argparse.ArgumentParser) -> None:
    """Arguments of ``comdrive fewshot check``."""
    parser.add_argument("directory", help="dataset directory to validate")


def run_check(args: argparse.Namespace) -> int:
    """Validate a dataset (every file must load) and list it by kind; exit 2 when invalid.

    Examples whose answer differs from :func:`label` are counted (not an error: a hand-written
    example may disagree with the rule on purpose).
    """
    directory = Path(args.directory)
    try:
        examples = load_examples(directory)
    except FewShotError as exc:
        print(f"comdrive fewshot check: {exc}", file=sys.stderr)
        return 2
    if not examples:
        print(f"comdrive fewshot check: {directory}: no examples (*.json)", file=sys.stderr)
        return 2
    manifest = read_manifest(directory)
    by_kind: dict[str, dict[str, int]] = {}
    for example in examples:
        kind = manifest.get(example.id, {}).get("kind") or f"({example.kind}, hand-made)"
        row = by_kind.setdefault(kind, {"count": 0, "images": 0, "off_rule": 0})
        row["count"] += 1
        row["images"] += example.image is not None
        row["off_rule"] += label(example.facts) != example.answer
    rows = [{"kind": k, **v} for k, v in sorted(by_kind.items())]
    rows.append({"kind": "total", "count": len(examples),
                 "images": sum(r["images"] for r in rows),
                 "off_rule": sum(r["off_rule"] for r in rows)})
    print(_table(rows, [("kind", "kind", "s"), ("count", "count", "d"),
                        ("images", "with image", "d"), ("off_rule", "differs from rule", "d")]))
    print(f"{directory}: {len(examples)} valid examples")
    return 0


def add_relabel_arguments(parser: argparse.ArgumentParser) -> None:
    """Arguments of ``comdrive fewshot relabel``."""
    parser.add_argument("directory", help="dataset directory to relabel in place")
    parser.add_argument("--all", action="store_true",
                        help="relabel hand-made examples too (default: only the built ones, "
                             "those in manifest.csv)")


def relabel(directory: Path | str, include_hand_made: bool = False) -> list[tuple[str, str, str]]:
    """Rewrite each built example's answer as :func:`label` gives it now (after a rule change);
    return (id, old style, new style) for every example rewritten.

    The whole set is loaded and validated first, so an invalid file stops it before anything is
    written; each file is then replaced atomically, facts and image untouched. Examples missing
    from ``manifest.csv`` (hand-made) keep their answers unless ``include_hand_made``."""
    directory = Path(directory)
    examples = load_examples(directory)
    built = read_manifest(directory)
    changed = []
    for example in examples:
        if example.id not in built and not include_hand_made:
            continue
        answer = label(example.facts)
        if answer == example.answer:
            continue
        path = directory / f"{example.id}.json"
        record = json.loads(path.read_text())
        record["answer"] = answer
        jsonio.write_atomic(path, record)
        changed.append((example.id, example.answer["style"], answer["style"]))
    load_examples(directory)  # what we wrote must load
    return changed


def run_relabel(args: argparse.Namespace) -> int:
    """``comdrive fewshot relabel``: relabel a set in place and list what changed by kind."""
    directory = Path(args.directory)
    try:
        total = len(load_examples(directory))
        changed = relabel(directory, include_hand_made=args.all)
    except FewShotError as exc:
        print(f"comdrive fewshot relabel: {exc}", file=sys.stderr)
        return 2
    manifest = read_manifest(directory)
    by_kind: dict[str, dict[str, Any]] = {}
    for example_id, old, new in changed:
        kind = manifest.get(example_id, {}).get("kind") or "(hand-made)"
        row = by_kind.setdefault(kind, {"kind": kind, "relabelled": 0, "styles": 0})
        row["relabelled"] += 1
        row["styles"] += old != new
    rows = [by_kind[k] for k in sorted(by_kind)]
    rows.append({"kind": "total", "relabelled": len(changed),
                 "styles": sum(r["styles"] for r in rows)})
    print(_table(rows, [("kind", "kind", "s"), ("relabelled", "answers rewritten", "d"),
                        ("styles", "style changed", "d")]))
    print(f"{directory}: {len(changed)} of {total} examples relabelled "
          f"(labelling rule version {LABEL_RULE_VERSION})")
    return 0


def main(argv: list[str] | None = None) -> int:
    """``python -m services.eval.fewshot_build {build,check,relabel} ...`` (as ``comdrive fewshot``)."""
    import os

    parser = argparse.ArgumentParser(prog="python -m services.eval.fewshot_build")
    sub = parser.add_subparsers(dest="command", required=True)
    add_arguments(sub.add_parser("build", help="render and label a few-shot dataset"))
    add_check_arguments(sub.add_parser("check", help="validate a few-shot dataset"))
    add_relabel_arguments(sub.add_parser("relabel", help="relabel a dataset after a rule change"))
    args = parser.parse_args(argv)
    logging.basicConfig(level=logging.WARNING, format="%(levelname)s %(name)s: %(message)s")
    os.environ.setdefault("XDG_RUNTIME_DIR", f"/tmp/comdrive-xdg-{os.getuid()}")
    Path(os.environ["XDG_RUNTIME_DIR"]).mkdir(mode=0o700, exist_ok=True)
    return {"build": run, "check": run_check, "relabel": run_relabel}[args.command](args)


if __name__ == "__main__":
    sys.exit(main())
