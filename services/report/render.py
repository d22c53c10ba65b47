"""One renderer per kind of result JSON: the data in, markdown tables out.

Every table goes through the project's table formatter (markdown mode); a renderer only picks
the rows and the columns. The figures are printed as the JSON holds them, rounded for reading.
Their 95 % intervals and the paired differences on the same seeds are computed here from
``per_episode`` (``services.eval.report``), so a result written before it recorded intervals
shows them too (docs/design/evaluation.md, "Intervals").
"""

from __future__ import annotations

from collections.abc import Callable

from services.common.table import table
from services.eval import report
from services.eval.style_authority import PAIRED_COLUMNS, against_base
from services.eval.report import EVAL_COLUMNS

Columns = list[tuple[str, str, str]]

STYLE_COLUMNS: Columns = [
    ("planner", "planner", "s"), ("scenario", "scenario", "s"), ("regime", "regime", "s"),
    ("success_rate", "success", ".2f"), ("collisions", "collisions", "d"),
    ("mean_speed_mps", "speed m/s", ".2f"), ("time_headway_s_mean", "THW mean s", ".2f"),
    ("time_headway_s_p10", "THW p10 s", ".2f"), ("headway_under_1s_share", "<1 s share", ".3f"),
    ("lane_changes_per_km", "lane ch./km", ".2f"), ("rms_accel_mps2", "RMS acc m/s²", ".2f"),
    ("rms_jerk_mps3", "RMS jerk m/s³", ".2f"), ("comfort_rate_executed", "comfort exec", ".3f"),
]

OPEN_LOOP_COLUMNS: Columns = [
    ("samples", "n", "d"), ("l2_m.1s", "L2 1s m", ".3f"), ("l2_m.2s", "L2 2s m", ".3f"),
    ("l2_m.3s", "L2 3s m", ".3f"), ("l2_m.avg", "L2 avg m", ".3f"),
    ("collision_rate_pct.avg", "coll % avg", ".2f"), ("comfort_metric", "comfort metric", ".2f"),
]


def present(rows: list[dict], columns: Columns, keep: tuple[str, ...] = ()) -> Columns:
    """The columns that hold a value in at least one row (and those named in ``keep``)."""
    def has(row: dict, dotted: str) -> bool:
        value = row
        for part in dotted.split("."):
            if not isinstance(value, dict) or value.get(part) is None:
                return False
            value = value[part]
        return True

    return [c for c in columns if c[0] in keep or any(has(r, c[0]) for r in rows)]


def md(rows: list[dict], columns: Columns) -> str:
    return table(rows, columns, markdown=True)


def md_intervals(rows: list[dict], columns: Columns) -> str:
    """:func:`md` with each figure that has an interval as ``value [lo, hi]``; the intervals of a
    row with ``per_episode`` are computed from it (``report.intervals``)."""
    rows = [{**r, "intervals": report.intervals(r["per_episode"])} if r.get("per_episode") else r for r in rows]
    return md(*report.interval_rows(rows, columns))


PAIRED_HEAD = "Paired differences on the same seeds ({what}), 95 % bootstrap intervals:\n\n"


def comparisons(data: dict) -> str:
    """Each planner against the first one of its scenario, as paired differences ('' if none)."""
    rows = data["runs"] if "runs" in data else [data]
    compared = report.comparisons([r for r in rows if r.get("per_episode")])
    if not compared:
        return ""
    columns = present(compared, list(report.COMPARISON_COLUMNS))
    return PAIRED_HEAD.format(what="planner − vs") + md(*report.interval_rows(compared, columns))


def eval_reports(data: dict) -> list[dict]:
    """Every `comdrive eval` report in a result: its runs, a style-authority block's reports, or
    those of several style-authority runs."""
    if "style_authority" in data:
        return list(data["style_authority"].get("reports", []))
    if "runs" in data:
        return [r for run in data["runs"] for r in eval_reports(run)]
    return [data] if "per_episode" in data else []


def regimes_against_base(data: dict, baseline: dict | None = None) -> str:
    """Each style regime against base on the same seeds ('' if no base ran); ``baseline``: a
    result on the same commit whose reports are base."""
    paired = against_base(eval_reports(data), eval_reports(baseline) if baseline else [])
    if not paired:
        return ""
    columns: Columns = [("planner", "planner", "s"), ("scenario", "scenario", "s"), ("regime", "regime", "s"),
                        ("baseline", "vs", "s"), ("seeds", "seeds", "d"), *PAIRED_COLUMNS]
    what = "regime − base" if all(p["baseline"] == "base" for p in paired) else "regime − the one under vs"
    return PAIRED_HEAD.format(what=what) + md(*report.interval_rows(paired, present(paired, columns)))


def _scalar_rows(data: dict, prefix: str = "", skip: tuple[str, ...] = ()) -> list[dict]:
    """(figure, value) rows of a dict's numbers and short strings, one level of nesting deep."""
    rows = []
    for key, value in data.items():
        if key in skip or key in ("machine", "command", "commit") or key.endswith("run_dir"):
            continue
        name = prefix + key
        if isinstance(value, bool) or value is None:
            continue
        if isinstance(value, (int, float)):
            rows.append({"figure": name, "value": f"{value:.4g}" if isinstance(value, float) else str(value)})
        elif isinstance(value, str) and len(value) <= 80 and not prefix:
            rows.append({"figure": name, "value": value})
        elif isinstance(value, dict) and not prefix:
            rows += _scalar_rows(value, prefix=f"{key}.", skip=skip)
    return rows


FIGURE_COLUMNS: Columns = [("figure", "figure", "s"), ("value", "value", "s")]


def scalars(data: dict) -> str:
    """Any result: its top-level figures (and those one level down), one per row ('' if none)."""
    rows = _scalar_rows(data, skip=("planner_bench", "samples", "per_episode", "hop_per_round"))
    return md(rows, FIGURE_COLUMNS) if rows else ""


def repo_path(path: str) -> str:
    """A path as the repository names it: ``services/…`` rather than an absolute checkout path."""
    marker = path.find("services/")
    return path[marker:] if path.startswith("/") and marker >= 0 else path


def eval_runs(data: dict) -> str:
    """A `comdrive eval` report (one run, or ``{"runs": [...]}``)."""
    rows = data["runs"] if "runs" in data else [data]
    table_ = md_intervals(rows, present(rows, list(EVAL_COLUMNS), keep=("scenario", "planner")))
    return "\n\n".join(part for part in (table_, comparisons(data)) if part)


def ablation_closed(data: dict) -> str:
    """`comdrive ablate` closed loop: one row per variant, its commit in ``measured_at``."""
    rows = [{"variant": name, **row} for name, row in data["variants"].items()]
    columns = [("variant", "variant", "s")] + [c for c in EVAL_COLUMNS if c[0] not in ("scenario", "episodes")]
    columns = present(rows, columns) + [("measured_at", "commit", "s")]
    head = f"{data.get('scenario', '?')}, seeds {data.get('seeds', '?')}; {data.get('sampling', '')}".rstrip("; ")
    return head + "\n\n" + md_intervals(rows, columns)


def open_loop(data: dict) -> str:
    """`comdrive open-loop`: per scenario, all samples, and the cold start apart."""
    rows = [{"scenario": name, **row} for name, row in data["per_scenario"].items()]
    rows.append({"scenario": "**all**", **{k: data[k] for k in ("samples", "l2_m", "collision_rate_pct", "comfort_metric")}})
    if data.get("cold_start"):
        rows.append({"scenario": "cold start (first steps)", **data["cold_start"]})
    variant = data.get("variant", {})
    head = ", ".join(f"{k} {variant[k]}" for k in ("sampler", "n_anchors", "noise_scale", "noise_per", "escapes", "stride")
                     if k in variant)
    return (f"Planner settings: {head}.\n\n" if head else "") + md(rows, [("scenario", "scenario", "s"), *OPEN_LOOP_COLUMNS])


def ablation_open(data: dict) -> str:
    """`comdrive ablate` open loop: one row per variant, its commit in ``measured_at``."""
    rows = data["open_loop"]
    return md(rows, [("name", "variant", "s"), *OPEN_LOOP_COLUMNS, ("measured_at", "commit", "s")])


def _style_rows(block: dict) -> list[dict]:
    """A style-authority block's rows, each with the ``per_episode`` of its report."""
    reports = {(r["planner"], r["scenario"], r.get("regime")): r for r in block.get("reports", [])}
    return [{**row, "per_episode": reports.get((row["planner"], row["scenario"], row["regime"]), {}).get("per_episode")}
            for row in block["rows"]]


def style_authority(data: dict) -> str:
    """`comdrive bench style-authority`: one row per planner × scenario × regime, each regime against
    base where base ran (and the ratios)."""
    block = data["style_authority"]
    out = md_intervals(_style_rows(block), STYLE_COLUMNS)
    paired = regimes_against_base(data)
    if paired:
        out += "\n\n" + paired
    if block.get("ratios"):
        out += "\n\n" + md(block["ratios"], [
            ("planner", "planner", "s"), ("scenario", "scenario", "s"),
            ("speed_ratio_aggressive_over_conservative", "speed aggressive / conservative", ".3f"),
            ("headway_gain_conservative_s", "headway conservative − aggressive s", ".2f"),
        ])
    return out + _parts_and_switches(block)


def _parts_and_switches(block: dict) -> str:
    """A style-authority block's per-part table (a road with parts) and its switch figures."""
    from services.eval.style_authority import context_rows, format_contexts

    out = ""
    reports = block.get("reports", [])
    if any("per_context" in r for r in reports):
        out += "\n\nPer part of the road (context), 95 % intervals:\n\n" + format_contexts(context_rows(reports))
    if block.get("switching"):
        out += "\n\n" + md(block["switching"], [
            ("planner", "planner", "s"), ("scenario", "scenario", "s"), ("regime", "regime", "s"),
            ("switches_per_30s", "style switches per 30 s", ".2f"),
            ("rms_jerk_after_switch_mps3", "RMS jerk 2 s after a switch", ".2f"),
            ("rms_jerk_rest_mps3", "RMS jerk the rest", ".2f"),
            ("after_switch_over_rest", "after / rest", ".2f"),
            *([("style_follows_within_10s", "context changes followed within 10 s", ".2f"),
               ("context_lag_s_median", "median lag s", ".1f")]
              if any("context_changes" in s for s in block["switching"]) else []),
        ])
    return out


def style_stream(data: dict) -> str:
    """Several style-authority runs of the style stream: their rows in one table, each run's origin."""
    rows, origins = [], []
    for i, run in enumerate(data["runs"], 1):
        rows += _style_rows(run["style_authority"])
        from services.report.provenance import lines

        origins.append(f"Run {i}:\n" + "\n".join("  " + line for line in lines(run)))
    head = f"Off (base weights, no style): {data['off']}.\n\n" if data.get("off") else ""
    return head + md_intervals(rows, STYLE_COLUMNS) + "\n\n" + "\n".join(origins)


def prompts_eval(data: dict) -> str:
    """`comdrive prompts eval`: one row per template directory."""
    rows = [{"template": name, **row} for name, row in data["templates"].items()]
    weights = [k for k in rows[0].get("level_agreement", {}) if k != "mean"] if rows else []
    columns: Columns = [("template", "template", "s"), ("n", "n", "d"), ("valid_rate", "valid", ".3f"),
                        ("style_accuracy", "style accuracy", ".3f"),
                        ("level_agreement.mean", "level agreement (mean)", ".3f"),
                        *[(f"level_agreement.{w}", w, ".2f") for w in weights],
                        ("latency_ms.p50", "latency p50 ms", ".1f"), ("latency_ms.p95", "latency p95 ms", ".1f")]
    head = (f"Backend `{data.get('backend')}`, set `{data.get('set')}`, {data.get('shots')} shots from "
            f"{data.get('n_examples')} examples.\n\n")
    return head + md(rows, columns)


def set_speed(data: dict) -> str:
    """`comdrive bench set-speed`: the planned speed of each held-out scene at each set speed."""
    block = data["set_speed"]
    speeds = block["set_speeds_mps"]
    rows = [{**row, **{f"v{i}": v for i, v in enumerate(row["planned_mps"])}} for row in block["rows"]]
    columns: Columns = [("scenario", "scenario", "s"), ("seed", "seed", "d"), ("step", "step", "d"),
                        ("speed_mps", "ego m/s", ".2f"),
                        *[(f"v{i}", f"planned @ {s:g}", ".2f") for i, s in enumerate(speeds)],
                        ("spread_mps", "spread m/s", ".2f")]
    spread = block["spread_mps"]
    return (md(rows, columns) + f"\n\nSpread of the mean planned speed over the set speeds: min {spread['min']:.2f}, "
            f"median {spread['median']:.2f}, max {spread['max']:.2f} m/s.")


def closed_loop_steps(data: dict) -> str:
    """Closed-loop figures of successive planner configurations (``what`` each), three highways."""
    rows = []
    for key, step in data.items():
        if not isinstance(step, dict) or "results" not in step:
            continue
        for scenario, res in step["results"].items():
            model, expert = res.get("model", {}), res.get("expert", {})
            ratio = (model["mean_speed_mps"] / expert["mean_speed_mps"]
                     if model.get("mean_speed_mps") and expert.get("mean_speed_mps") else None)
            rows.append({"what": step["what"], "scenario": scenario, **model, "ratio": ratio})
    columns: Columns = [("what", "configuration", "s"), ("scenario", "scenario", "s"),
                        ("success_rate", "success", ".2f"), ("mean_speed_mps", "speed m/s", ".1f"),
                        ("ratio", "× expert", ".2f"), ("comfort_rate_executed", "comfort exec", ".3f"),
                        ("temporal_consistency_m", "consistency m", ".3f"), ("fallback_rate", "fallback", ".3f")]
    return (f"{data['_how']}\n\n" if data.get("_how") else "") + md(rows, present(rows, columns))


def planner_bench(data: dict) -> str:
    """`comdrive bench planner` (or `all`): wall time per planner path, p50 / p99."""
    bench = data["planner_bench"]
    names = {"ddim10": "cycle DDIM-10 × 8 (featurize + network + DATS + tracker)",
             "truncated2": "cycle truncated-2 × 8", "eager_reference": "DDIM-10 × 8, eager reference",
             "eager_reference_truncated": "truncated-2 × 8, eager reference", "fts_cycle": "FTS cycle",
             "scorer": "DATS scorer alone", "featurize": "featurize alone"}
    rows = [{"what": names.get(k, k), **v} for k, v in bench["wall_ms"].items()]
    model = str(bench.get("model", "")).replace("checkpoint ", "")
    head = (f"Checkpoint `{repo_path(model)}`; {bench.get('iters')} cycles, {bench.get('threads')} torch thread(s), "
            f"scenes: {bench.get('scenes')}. Fast path over eager reference: DDIM-10 "
            f"{data.get('speedup_vs_eager', float('nan')):.2f}×, truncated-2 {data.get('speedup_vs_eager_truncated', float('nan')):.2f}×.\n\n")
    return head + md(rows, [("what", "what", "s"), ("p50", "p50 ms", ".2f"), ("p99", "p99 ms", ".2f")])


def bench(data: dict) -> str:
    """`comdrive bench all|bus|style`: its figures, and the planner table where it ran."""
    out = scalars({k: v for k, v in data.items() if not k.startswith(("ddim", "truncated", "eager", "scorer", "fts_", "featurize", "speedup"))})
    if "planner_bench" in data:
        out = "\n\n".join(part for part in (out, planner_bench(data)) if part)
    return out


def realtime(data: dict) -> str:
    """`comdrive bench realtime`: each scenario in real time against the same seeds in lockstep."""
    rows = []
    for row in data["realtime_bench"]:
        samplers = ", ".join(f"{k} {v}" for k, v in row.get("samplers", {}).items())
        rows.append({**row, "samplers_text": samplers})
    columns: Columns = [("scenario", "scenario", "s"), ("steps", "steps", "d"), ("deadline_misses", "deadline misses", "d"),
                        ("stale_plans", "stale plans", "d"), ("control_age_ms.p50", "control age p50 ms", ".1f"),
                        ("control_age_ms.p99", "control age p99 ms", ".1f"),
                        ("cycle_stack_ms.p50", "cycle in stack p50 ms", ".1f"),
                        ("cycle_stack_ms.p99", "cycle in stack p99 ms", ".1f"),
                        ("cycle_isolation_ms.p50", "cycle alone p50 ms", ".1f"),
                        ("cycle_isolation_ms.p99", "cycle alone p99 ms", ".1f"),
                        ("speed_realtime_mps", "speed real time m/s", ".2f"),
                        ("speed_lockstep_mps", "speed lockstep m/s", ".2f"), ("speed_ratio", "ratio", ".3f"),
                        ("success_realtime", "success real time", ".2f"), ("success_lockstep", "success lockstep", ".2f"),
                        ("samplers_text", "plans per sampler", "s")]
    return md(rows, present(rows, columns))


def sim_bench(data: dict) -> str:
    """`comdrive bench sim`: highway-env's traffic step against ours, and the episodes that matched."""
    from services.bench.sim import COLUMNS

    return md(data["sim"]["rows"], COLUMNS)


def episode_profile(data: dict) -> str:
    """`comdrive bench episode-profile`: each part of an episode's CPU time."""
    from services.bench.sim import PROFILE_COLUMNS

    prof = data["episode_profile"]
    head = (f"{prof['planner']} on {prof['scenario']}, seeds {prof['seeds'][0]}–{prof['seeds'][-1]}: "
            f"{prof['cpu_s']:.1f} CPU s over {prof['steps']} steps; the expert's reference episodes "
            f"{prof['expert_reference_cpu_s']:.1f} CPU s more.\n\n")
    return head + md(prof["rows"], PROFILE_COLUMNS)


def fallbacks(data: dict) -> str:
    """`comdrive bench fallbacks`: the cycles without a learned plan, their causes and scenes."""
    from services.bench.fallbacks import BAND_COLUMNS, CAUSE_COLUMNS, band_rows, cause_rows

    return (md(cause_rows(data), CAUSE_COLUMNS) + "\n\nHow often in each kind of scene (cycles without a "
            "learned plan / cycles in that scene):\n\n" + md(band_rows(data), BAND_COLUMNS))


def soak(data: dict) -> str:
    """`comdrive bench soak`: memory and file descriptors per process after the warm-up."""
    block = data["soak"]
    rows = [{"service": name, **row} for name, row in block["services"].items()]
    columns: Columns = [("service", "process", "s"), ("rss_start_mb", "RSS after warm-up MB", ".1f"),
                        ("rss_end_mb", "RSS end MB", ".1f"), ("rss_max_mb", "RSS max MB", ".1f"),
                        ("rss_growth_pct", "growth %", ".1f"), ("rss_trend_mb_per_min", "trend MB/min", ".2f"),
                        ("fds_start", "fds start", "d"), ("fds_end", "fds end", "d")]
    return md(rows, columns) + "\n\n" + scalars({k: v for k, v in block.items() if k not in ("services", "samples")})


RENDERERS: dict[str, Callable[[dict], str]] = {
    "sim-bench": sim_bench, "episode-profile": episode_profile, "fallbacks": fallbacks,
    "eval": eval_runs, "ablation-closed": ablation_closed, "open-loop": open_loop, "ablation-open": ablation_open,
    "style-authority": style_authority, "style-stream": style_stream, "prompts-eval": prompts_eval,
    "set-speed": set_speed, "closed-loop-steps": closed_loop_steps, "bench": bench, "realtime": realtime,
    "soak": soak, "scalars": scalars,
}
