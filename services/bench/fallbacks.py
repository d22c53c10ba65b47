"""`comdrive bench fallbacks`: where and why the diffusion planner drives without a learned plan.

Plays diffusion episodes with :class:`services.eval.fallbacks.DiagnosedCycle` (the same choices
as ``comdrive eval``) and reports, per scenario: the share of cycles driven by a braking
fallback or the start member; for those cycles, which rule of the hard rule rejects the model's
candidates first and how far the best of them misses; and how often it happens in each kind of
scene (speed band, leader headway band, a car beside).
"""

from __future__ import annotations

import collections
import dataclasses
import statistics

from services.common.table import table
from services.eval.fallbacks import GAPS_S, HEADWAY_BANDS, RULES, SLOWER_MPS2, SPEED_BANDS

SEED_START = 1000
_CYCLE = None  # one diagnosed cycle per process: the model loads once


def diagnose_episode(job: tuple[str, int]) -> dict:
    """One diffusion episode: how many cycles fell in each (speed, headway, beside) band, and the
    diagnosis of each cycle without a learned plan (picklable, for a worker)."""
    global _CYCLE
    from services.eval.closed_loop import run_episode
    from services.eval.fallbacks import DiagnosedCycle
    from services.planner.core import make_proposer

    scenario, seed = job
    if _CYCLE is None:
        _CYCLE = DiagnosedCycle(make_proposer("diffusion"))
    _CYCLE.diagnoses, _CYCLE.bands = [], []
    record = run_episode(scenario, seed, "diffusion", cycle=_CYCLE)
    counts = collections.Counter(_CYCLE.bands)
    return {"scenario": scenario, "seed": seed, "steps": record.steps, "fallbacks": record.fallbacks,
            "starts": record.starts, "bands": [[*band, n] for band, n in sorted(counts.items(), key=str)],
            "diagnoses": [dataclasses.asdict(d) for d in _CYCLE.diagnoses]}


def _share(part: int, whole: int) -> float:
    return part / whole if whole else 0.0


def summarise(scenario: str, episodes: list[dict]) -> dict:
    """The figures of one scenario's episodes."""
    cycles = sum(count for e in episodes for *_, count in e["bands"])
    diagnoses = [d for e in episodes for d in e["diagnoses"]]
    n = len(diagnoses)
    causes = collections.Counter(d["cause"] for d in diagnoses)
    best_margin = [d for d in diagnoses if d["best_rule"] == "margin"]
    by_band = {}
    for field, index, names in (("speed_band", 0, [b for _, b in SPEED_BANDS]),
                                ("headway_band", 1, [b for _, b in HEADWAY_BANDS]),
                                ("car_beside", 2, [True, False])):
        total = collections.Counter()
        for e in episodes:
            for *band, count in e["bands"]:
                total[band[index]] += count
        hit = collections.Counter(d[field] for d in diagnoses)
        by_band[field] = {str(name): {"cycles": total[name], "without_learned": hit[name],
                                      "rate": _share(hit[name], total[name])} for name in names}
    return {
        "scenario": scenario,
        "episodes": len(episodes),
        "cycles": cycles,
        "without_learned": n,
        "without_learned_rate": _share(n, cycles),
        "fallback_rate": _share(sum(d["chosen"] == "fallback" for d in diagnoses), cycles),
        "start_rate": _share(sum(d["chosen"] == "start" for d in diagnoses), cycles),
        "causes": {rule: _share(causes[rule], n) for rule in (*RULES, "none")},
        "best_first_violation_s_median": statistics.median(d["best_first_violation_s"] for d in diagnoses)
        if diagnoses else None,
        "best_breaks_margin": _share(len(best_margin), n),
        "none_kept": _share(sum(not d["any_kept"] for d in diagnoses), n),
        "slower_keeps": {str(a): _share(sum(d["slower_keeps_mps2"] == a for d in diagnoses), n) for a in SLOWER_MPS2},
        "best_free_gap_s": {str(gap): _share(sum(d["best_free_gap_s"] == gap for d in best_margin), len(best_margin))
                            for gap in GAPS_S[1:]},
        "by_band": by_band,
    }


def run_fallback_bench(scenarios: list[str], seeds: int, seed_start: int = SEED_START, pool=None,
                       progress=None) -> dict:
    """``seeds`` diffusion episodes of each scenario, diagnosed; ``pool``: an executor or None."""
    from services.eval.closed_loop import map_jobs

    jobs = [(s, seed) for s in scenarios for seed in range(seed_start, seed_start + seeds)]
    results = map_jobs(pool, diagnose_episode, jobs, progress)
    rows = [summarise(s, [r for r in results if r["scenario"] == s]) for s in scenarios]
    return {"fallbacks": {"seeds": list(range(seed_start, seed_start + seeds)), "rows": rows,
                          "per_episode": results}}


def _cause_rows(rows: list[dict]) -> list[dict]:
    out = []
    for row in rows:
        flat = {"scenario": row["scenario"], "cycles": row["cycles"], "without": row["without_learned_rate"],
                "fallback": row["fallback_rate"], "start": row["start_rate"],
                "best_t": row["best_first_violation_s_median"], "best_margin": row["best_breaks_margin"],
                "none_kept": row["none_kept"],
                "slower_1": sum(v for k, v in row["slower_keeps"].items() if float(k) <= 1.0),
                "slower_4": sum(row["slower_keeps"].values()),
                "gap_half": sum(v for k, v in row["best_free_gap_s"].items() if float(k) >= 0.5)}
        flat.update({f"cause_{rule}": share for rule, share in row["causes"].items()})
        out.append(flat)
    return out


CAUSE_COLUMNS = [
    ("scenario", "scenario", "s"),
    ("cycles", "cycles", "d"),
    ("without", "no learned plan", ".1%"),
    ("fallback", "fallback", ".1%"),
    ("start", "start", ".1%"),
    *[(f"cause_{rule}", rule, ".0%") for rule in (*RULES, "none")],
    ("best_t", "best fails at s", ".1f"),
    ("best_margin", "best: margin", ".0%"),
    ("gap_half", "of those >=0.5 s gap", ".0%"),
    ("none_kept", "no plan kept it", ".0%"),
    ("slower_1", "a path 1 m/s² slower keeps it", ".0%"),
    ("slower_4", "4 m/s² slower", ".0%"),
]


BAND_COLUMNS = [("scenario", "scenario", "s"), ("scene", "scene", "s"), ("cycles", "cycles", "d"),
                ("rate", "no learned plan", ".1%")]


def cause_rows(result: dict) -> list[dict]:
    """One row per scenario: the shares of cycles without a learned plan, their causes, the best miss."""
    return _cause_rows(result["fallbacks"]["rows"])


def band_rows(result: dict) -> list[dict]:
    """One row per scenario and kind of scene that occurred: its cycles, and how often none was learned."""
    rows = []
    for row in result["fallbacks"]["rows"]:
        for field, bands in row["by_band"].items():
            for name, cell in bands.items():
                if cell["cycles"]:
                    rows.append({"scenario": row["scenario"], "scene": f"{field.replace('_', ' ')}: {name}",
                                 "cycles": cell["cycles"], "rate": cell["rate"]})
    return rows


def print_report(result: dict) -> None:
    seeds = result["fallbacks"]["seeds"]
    print(f"\nCycles without a learned plan, diffusion, seeds {seeds[0]}-{seeds[-1]}: which rule rejects the "
          "model's candidates first (share of those cycles), and when the best of them first breaks one")
    print(table(cause_rows(result), CAUSE_COLUMNS))
    print("\nHow often in each kind of scene (cycles without a learned plan / cycles in that scene)")
    print(table(band_rows(result), BAND_COLUMNS))
