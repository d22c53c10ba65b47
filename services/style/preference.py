"""A passenger's preference, beyond the paper (as Talk2Drive takes spoken commands): a short text
such as "relaxed" or "in a hurry" that the style service puts into the prompt (the template
variable ``preference``) and that the offline judges honour.

:func:`~services.common.contract.style.check_preference_text` is the boundary for a text from the
command line or the bus (the ``Preference`` message checks it on decoding); :func:`lean` reads
which way a text leans: ``-1`` towards conservative ("relaxed", "no hurry", ...), ``+1`` towards
aggressive ("in a hurry", "late", ...), ``0`` for anything else (a VLM still reads it in the
prompt). The judges move their threshold by :data:`RISK_SHIFT` per step of lean, one step towards
the style asked for, and lean their factors the same way by :data:`SURENESS_SHIFT`
(:func:`sureness`), still clamped to their level ranges.
"""

from __future__ import annotations

import re

#: How far one step of lean moves the judges' risk threshold (``judges.conservative_at``) ...
RISK_SHIFT = 0.25
#: ... and how much surer it makes an answer of the style asked for (less sure one of the other):
#: the severity / freedom (0..1) the factors grow with, still clamped to their level ranges.
SURENESS_SHIFT = 0.5
#: Words that lean towards a style, matched as whole words or phrases, case-insensitive. "no hurry"
#: is checked before "hurry".
CALM = ("relaxed", "relax", "calm", "gently", "gentle", "smooth", "comfortable", "no hurry",
        "not in a hurry", "take it easy", "careful", "carefully", "slowly", "safe")
HURRY = ("in a hurry", "hurry", "late", "quickly", "fast", "faster", "rush", "sporty", "urgent")


def _has(text: str, phrases: tuple[str, ...]) -> bool:
    return any(re.search(rf"\b{re.escape(p)}\b", text) for p in phrases)


def lean(text: str | None) -> int:
    """-1 (towards conservative), +1 (towards aggressive) or 0 for ``text`` (see module docstring)."""
    if not text:
        return 0
    text = text.lower()
    if _has(text, CALM):
        return -1
    return 1 if _has(text, HURRY) else 0


def sureness(value: float, conservative: bool, text: str | None) -> float:
    """A judge's sureness ``value`` (0..1) of an answer (``conservative`` or aggressive) under the
    preference ``text``: :data:`SURENESS_SHIFT` more per step of lean towards that answer's style,
    less against it, within 0..1."""
    towards = -lean(text) if conservative else lean(text)
    return min(max(value + SURENESS_SHIFT * towards, 0.0), 1.0)
