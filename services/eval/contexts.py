"""Figures of an episode by the part of the road it drove (its context label, e.g. free / dense,
from :meth:`services.sim.adapter.HighwaySim.context`) and around the moments the style in force
switched (docs/design/evaluation.md, "Changing traffic" and "Switches").

Both work on the per-step series of :class:`services.eval.closed_loop.EpisodeRecord`; both return
sums and counts next to the figures, so that episodes pool (:func:`pool_switches`,
:func:`pool_contexts`).
"""

from __future__ import annotations

import math

import numpy as np

from services.eval.metrics import LON_ACCEL_RANGE_MPS2

#: The window after a switch of the style in force that :func:`switch_figures` looks at (s).
AFTER_SWITCH_S = 2.0
#: Braking harder than this is a hard-braking event (m/s², nuPlan's comfort bound).
HARD_BRAKING_MPS2 = LON_ACCEL_RANGE_MPS2[0]
#: The figures of a context, averaged over the episodes that drove it (:func:`pool_contexts`).
CONTEXT_FIGURES = ("share", "mean_speed_mps", "time_headway_s_mean", "headway_under_1s_share",
                   "rms_jerk_mps3", "hard_braking_per_km")


def switch_figures(styles: list[str | None], j_t: np.ndarray, dt_s: float) -> dict:
    """Switches of the style in force (a change after the first style of the episode, to another
    style or back to base) and the longitudinal jerk over the ``AFTER_SWITCH_S`` after each one and
    over the rest: ``style_switches``, ``drive_s`` and the sums of squares with their counts."""
    n = min(len(styles), len(j_t))
    switches = [i for i in range(1, n) if styles[i - 1] is not None and styles[i] != styles[i - 1]]
    after = np.zeros(n, dtype=bool)
    for i in switches:
        after[i:i + int(round(AFTER_SWITCH_S / dt_s))] = True
    j = np.asarray(j_t[:n], dtype=float)
    return {"style_switches": len(switches), "drive_s": n * dt_s,
            "after_switch_sq": float((j[after] ** 2).sum()), "after_switch_n": int(after.sum()),
            "rest_sq": float((j[~after] ** 2).sum()), "rest_n": int((~after).sum())}


#: The style each part of the road calls for: what :func:`context_lags` waits for.
CONTEXT_STYLE: dict[str, str] = {"free": "aggressive", "dense": "conservative"}


def context_lags(contexts: list[str], styles: list[str | None], dt_s: float) -> list[float | None]:
    """For each change of context after the first step (free → dense, dense → free), the time until
    the style in force is the one the new part calls for (:data:`CONTEXT_STYLE`; s, 0 where it
    already is: a switch that saw the change coming), or None if it is not before the next change
    of context or the episode's end."""
    n = min(len(contexts), len(styles))
    changes = [i for i in range(1, n) if contexts[i] != contexts[i - 1]]
    lags: list[float | None] = []
    for k, i in enumerate(changes):
        until = changes[k + 1] if k + 1 < len(changes) else n
        wanted = CONTEXT_STYLE.get(contexts[i])
        right = [j for j in range(i, until) if styles[j] is not None and styles[j] == wanted]
        lags.append((right[0] - i) * dt_s if right else None)
    return lags


def pool_switches(episodes: list[dict]) -> dict:
    """:func:`switch_figures` pooled over episodes: switches per 30 s of driving, the RMS jerk after
    a switch and over the rest, and their ratio; on a road with parts (episodes with
    ``context_lags_s``, :func:`context_lags`) also the share of the changes of context that the
    style followed within 10 s and the median time it took."""
    parts = [e["switching"] for e in episodes if "switching" in e]
    if not parts:
        return {}
    total = {k: sum(p[k] for p in parts) for k in parts[0]}
    after = math.sqrt(total["after_switch_sq"] / total["after_switch_n"]) if total["after_switch_n"] else math.nan
    rest = math.sqrt(total["rest_sq"] / total["rest_n"]) if total["rest_n"] else math.nan
    out = {"episodes": len(parts), "style_switches": total["style_switches"],
           "switches_per_30s": 30.0 * total["style_switches"] / total["drive_s"] if total["drive_s"] else math.nan,
           "rms_jerk_after_switch_mps3": after, "rms_jerk_rest_mps3": rest,
           "after_switch_over_rest": after / rest if rest else math.nan}
    lags = [lag for e in episodes for lag in e.get("context_lags_s", [])]
    if lags:
        known = [lag for lag in lags if lag is not None]
        out.update({"context_changes": len(lags),
                    "style_follows_within_10s": sum(lag <= 10.0 for lag in known) / len(lags),
                    "context_lag_s_median": float(np.median(known)) if known else math.nan})
    return out


def context_figures(contexts: list[str], speeds: list[float], headways_s: list[float], a_t: np.ndarray,
                    j_t: np.ndarray, step_m: np.ndarray) -> dict[str, dict]:
    """Per context label: the share of the episode's steps, mean speed, mean time headway, the share
    of the label's steps under 1 s of headway, RMS longitudinal jerk and hard-braking events (entries
    below ``HARD_BRAKING_MPS2``) per km; ``steps`` and ``km`` for pooling. ``step_m``: the distance
    driven in each step."""
    n = min(len(contexts), len(speeds), len(a_t))
    labels = np.array(contexts[:n])
    thw = np.asarray(headways_s[:n], dtype=float)
    braking = np.asarray(a_t[:n]) < HARD_BRAKING_MPS2
    onsets = braking & ~np.concatenate([[False], braking[:-1]])
    out: dict[str, dict] = {}
    for label in dict.fromkeys(labels.tolist()):
        mask = labels == label
        known = thw[mask & np.isfinite(thw)]
        km = float(np.asarray(step_m[:n])[mask].sum()) / 1000.0
        out[label] = {
            "steps": int(mask.sum()), "km": km, "share": float(mask.mean()),
            "mean_speed_mps": float(np.mean(np.asarray(speeds[:n])[mask])),
            "time_headway_s_mean": float(known.mean()) if known.size else math.nan,
            "headway_under_1s_share": float((known < 1.0).sum() / mask.sum()),
            "rms_jerk_mps3": float(np.sqrt(np.mean(np.asarray(j_t[:n])[mask] ** 2))),
            "hard_braking_per_km": float(onsets[mask].sum()) / km if km > 0 else math.nan,
        }
    return out


def pool_contexts(episodes: list[dict]) -> dict[str, dict]:
    """Per context label: each of :data:`CONTEXT_FIGURES` averaged over the episodes that drove it
    (a bootstrap interval comes with ``report.intervals`` through ``per_context.<label>.<figure>``)."""
    labels = dict.fromkeys(label for e in episodes for label in e.get("per_context", {}))
    out: dict[str, dict] = {}
    for label in labels:
        parts = [e["per_context"][label] for e in episodes if label in e.get("per_context", {})]
        figures = {}
        for figure in CONTEXT_FIGURES:
            values = [p[figure] for p in parts if p.get(figure) is not None and math.isfinite(p[figure])]
            figures[figure] = float(np.mean(values)) if values else math.nan
        out[label] = {"episodes": len(parts), **figures}
    return out
