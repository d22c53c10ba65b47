"""Few-shot examples: the dataset format on disk, loading with validation, and selection.

Format
------
A dataset is a directory; every ``*.json`` file in it is one example::

    {
      "id": "highway-dense-001",            # unique within the dataset
      "kind": "highway",                    # highway | merge | roundabout (= facts.kind)
      "facts": { ...SceneFacts fields... }, # see services.style.facts.SceneFacts
      "answer": {"style": "conservative",   # a valid answer (services.style.answer)
                 "adjustments": [{"weight": "w_coll", "level": "I", "factor": 2.0}],
                 "rationale": "dense traffic, short gap ahead"},
      "image": "highway-dense-001.jpg"      # optional, file name inside the directory
    }

Examples are shown to the VLM as text only (one image per request is the current frame).

Selection distance
------------------
:func:`select_examples` ranks examples by the Euclidean distance between normalised feature
vectors of their facts and the current facts (:func:`feature_vector`):

==============================  ===============================================  =========
feature                         value                                            scale
==============================  ===============================================  =========
speed in band                   (speed - speed_min) / (speed_max - speed_min)     1
n_vehicles_50m                  count                                            5
nearest_ahead_gap_m             clipped to [0, 100] m, ``None`` -> 100 m         50 m
nearest_ahead_rel_speed_mps     clipped to [-20, 20] m/s, ``None`` -> 0          5 m/s
nearest_behind_gap_m            clipped to [0, 100] m, ``None`` -> 100 m         50 m
left_lane_free, right_lane_free 0 or 1                                           1
==============================  ===============================================  =========

Each feature is divided by its scale; an example of another scenario kind gets
:data:`KIND_MISMATCH_PENALTY` added, so same-kind examples come first whenever there are
enough. Ties are broken by ``id``; the result is deterministic.
"""

from __future__ import annotations

import json
import logging
import math
from pathlib import Path
from typing import Any

import msgspec

from services.style.answer import Decision, parse_answer, schema_form
from services.style.facts import SceneFacts

log = logging.getLogger(__name__)

#: Added to the distance of an example whose kind differs from the current scene's.
KIND_MISMATCH_PENALTY = 10.0
_GAP_CAP_M = 100.0
_REL_SPEED_CAP_MPS = 20.0


class FewShotError(ValueError):
    """A few-shot file or dataset is invalid; the message names the file."""


class Example(msgspec.Struct, frozen=True, forbid_unknown_fields=True):
    """One few-shot example (see module docstring for the file format)."""

    id: str
    kind: str
    facts: SceneFacts
    answer: dict[str, Any]
    image: str | None = None  # file name inside the dataset directory

    @property
    def answer_json(self) -> str:
        """The answer as compact JSON text (what the assistant 'said'), in the form of the
        answer schema (``answer.schema_form``), as a constrained decoder would write it."""
        return json.dumps(schema_form(self.answer), separators=(", ", ": "))


def load_example(path: Path) -> Example:
    """Load and validate one example file; raise :class:`FewShotError` naming the file."""
    path = Path(path)
    try:
        raw = path.read_bytes()
    except OSError as exc:
        raise FewShotError(f"{path}: cannot read ({exc.strerror or exc})") from None
    try:
        example = msgspec.json.decode(raw, type=Example)
    except (msgspec.ValidationError, msgspec.DecodeError) as exc:
        raise FewShotError(f"{path}: {' '.join(str(exc).split())}") from None
    except ValueError as exc:  # SceneFacts.__post_init__
        raise FewShotError(f"{path}: {exc}") from None
    if example.kind != example.facts.kind:
        raise FewShotError(
            f"{path}: kind {example.kind!r} differs from facts.kind {example.facts.kind!r}"
        )
    parsed = parse_answer(json.dumps(example.answer))
    if not isinstance(parsed, Decision):
        raise FewShotError(f"{path}: answer rejected ({parsed.code}): {parsed.reason}")
    if example.image is not None:
        image = Path(example.image)
        if image.is_absolute() or ".." in image.parts or image.name != example.image:
            raise FewShotError(f"{path}: image {example.image!r} must be a plain file name")
        if not (path.parent / image).is_file():
            raise FewShotError(f"{path}: image file {example.image!r} not found next to it")
    return example


def load_examples(directory: Path | str) -> list[Example]:
    """Load every ``*.json`` example of a dataset directory, sorted by ``id``.

    Raises :class:`FewShotError` for a missing directory, a bad file (naming it) or a
    duplicate id. An empty directory gives an empty list (logged as a warning).
    """
    directory = Path(directory)
    if not directory.is_dir():
        raise FewShotError(f"{directory}: few-shot dataset directory not found")
    examples: list[Example] = []
    origin: dict[str, Path] = {}
    for path in sorted(directory.glob("*.json")):
        example = load_example(path)
        if example.id in origin:
            raise FewShotError(
                f"{path}: duplicate id {example.id!r} (also in {origin[example.id].name})"
            )
        origin[example.id] = path
        examples.append(example)
    if not examples:
        log.warning("few-shot dataset %s has no examples", directory)
    log.info("loaded %d few-shot examples from %s", len(examples), directory)
    return sorted(examples, key=lambda e: e.id)


def feature_vector(facts: SceneFacts) -> tuple[float, ...]:
    """Normalised numeric features of ``facts`` (dimensionless, see module docstring)."""
    band = facts.speed_max_mps - facts.speed_min_mps
    speed = (facts.speed_mps - facts.speed_min_mps) / band if band > 0 else 0.0

    def gap(value: float | None) -> float:
        return _GAP_CAP_M if value is None else min(max(value, 0.0), _GAP_CAP_M)

    rel = facts.nearest_ahead_rel_speed_mps
    rel = 0.0 if rel is None else min(max(rel, -_REL_SPEED_CAP_MPS), _REL_SPEED_CAP_MPS)
    return (
        speed,
        facts.n_vehicles_50m / 5.0,
        gap(facts.nearest_ahead_gap_m) / 50.0,
        rel / 5.0,
        gap(facts.nearest_behind_gap_m) / 50.0,
        float(facts.left_lane_free),
        float(facts.right_lane_free),
    )


def distance(a: SceneFacts, b: SceneFacts) -> float:
    """Selection distance between two fact sets (dimensionless, >= 0)."""
    d = math.dist(feature_vector(a), feature_vector(b))
    return d + (KIND_MISMATCH_PENALTY if a.kind != b.kind else 0.0)


def select_examples(examples: list[Example], facts: SceneFacts, k: int) -> list[Example]:
    """The ``k`` examples nearest to ``facts``, nearest first (ties by ``id``)."""
    if k < 0:
        raise ValueError(f"k must be >= 0, got {k}")
    ranked = sorted(examples, key=lambda e: (distance(e.facts, facts), e.id))
    return ranked[:k]
