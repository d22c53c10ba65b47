"""`comdrive ablate`: the paper's ablation tables in our simulator, in one run.

Open loop: the test samples are regenerated once (as in ``open_loop``, with its warm-up: the
first ``WARMUP_STEPS`` of an episode are reported apart as ``cold_start``) and every variant is
scored on exactly the same samples. Closed loop (optional, ``--closed-loop-seeds N``): each
variant drives the same evaluation seeds of one scenario. Variants are given as
``NAME=PLANNER[:CHECKPOINT][@ANCHORS][~NOISE_SCALE][+truncated][+fresh-noise][+no-escapes]``, e.g. ``full=diffusion``,
``no-history=diffusion:ckpt/nohist.pt``, ``fts=fts``, ``avg=diffusion-avg``,
``anchors-4=diffusion@4``, ``noise-1=diffusion~1.0``, ``trunc-2=diffusion+truncated``,
``fresh=diffusion+fresh-noise`` (start noise drawn every cycle instead of once per episode; the
open-loop pass draws one per sample for every variant, as ``open_loop`` does), ``plain=diffusion+no-escapes``
(no MOBIL-gated lane changes beside the candidates). A PNG plots L2 and
comfort per variant.
"""

from __future__ import annotations

import argparse
import dataclasses
import logging
import sys
import time
from pathlib import Path


from services.common import jsonio
from services.eval.collect import expert_samples
from services.eval.open_loop import (OPEN_LOOP_NOISE_PER, WARMUP_STEPS, _Totals, plan_for_sample, read_test_split,
                                     sample_metrics)

log = logging.getLogger(__name__)


@dataclasses.dataclass(frozen=True)
class Variant:
    name: str
    planner: str  # fts | diffusion | diffusion-avg
    checkpoint: str | None = None
    n_anchors: int = 8
    mode: str = "ddim"
    noise_scale: float | None = None  # None: the proposer's default
    noise_per: str | None = None  # "cycle" with +fresh-noise; None: the proposer's default
    escapes: bool = True  # False with +no-escapes: no MOBIL-gated lane changes beside the candidates

    #: The flags a variant may end with, in any order, and the field each one sets.
    FLAGS = {"+truncated": ("mode", "truncated"), "+fresh-noise": ("noise_per", "cycle"),
             "+no-escapes": ("escapes", False)}

    @classmethod
    def parse(cls, text: str) -> Variant:
        if "=" not in text:
            raise ValueError(f"variant {text!r} must look like "
                             "NAME=PLANNER[:CHECKPOINT][@ANCHORS][~NOISE][+truncated][+fresh-noise][+no-escapes]")
        name, spec = text.split("=", 1)
        flags = {"mode": "ddim", "noise_per": None, "escapes": True}
        while (flag := next((f for f in cls.FLAGS if spec.endswith(f)), None)) is not None:
            spec = spec[: -len(flag)]
            field, value = cls.FLAGS[flag]
            flags[field] = value
        noise = None
        head, _, tail = spec.rpartition("~")
        if head and "/" not in tail:  # a '~' inside a checkpoint path is left alone
            try:
                noise = float(tail)
            except ValueError:
                raise ValueError(f"variant {name!r}: noise scale {tail!r} is not a number") from None
            if not 0.0 < noise <= 2.0:
                raise ValueError(f"variant {name!r}: noise scale must be in (0, 2], got {noise}")
            spec = head
        anchors = 8
        if "@" in spec:
            spec, a = spec.rsplit("@", 1)
            anchors = int(a)
        checkpoint = None
        if ":" in spec:
            spec, checkpoint = spec.split(":", 1)
        if spec not in ("fts", "diffusion", "diffusion-avg"):
            raise ValueError(f"variant {name!r}: unknown planner {spec!r} (fts, diffusion, diffusion-avg)")
        return cls(name, spec, checkpoint, anchors, flags["mode"], noise, flags["noise_per"], flags["escapes"])

    def proposer(self, noise_per: str | None = None):
        """The variant's proposer; ``noise_per``: the start-noise draw when the variant sets none
        (None: the proposer's default)."""
        from services.planner.core import make_proposer

        if self.planner == "fts":
            return make_proposer("fts")
        from services.planner.diffusion_proposer import SamplingOptions

        options = SamplingOptions().replace(n_anchors=self.n_anchors, mode=self.mode, noise_scale=self.noise_scale,
                                            noise_per=self.noise_per or noise_per, escape_candidates=self.escapes)
        return make_proposer(self.planner, options, checkpoint=self.checkpoint)


def open_loop(variants: list[Variant], data_dir: str, stride: int, progress=None,
              warmup_steps: int = WARMUP_STEPS) -> list[dict]:
    scenarios, seeds = read_test_split(data_dir)
    jobs = [(sc, seed) for seed in seeds for sc in scenarios]
    proposers = {v.name: v.proposer(OPEN_LOOP_NOISE_PER) for v in variants}  # one draw per sample
    totals = {v.name: _Totals() for v in variants}
    cold = {v.name: _Totals() for v in variants}
    # the samples featurized as each checkpoint's data was (``FeatureSpec``): the same scenes for
    # every variant, the expert's episode re-run once per distinct spec
    by_spec: dict = {}
    for v in variants:
        by_spec.setdefault(getattr(proposers[v.name], "spec", None), []).append(v)
    for done, (scenario, seed) in enumerate(jobs, start=1):
        for p in proposers.values():
            p.reset()
        for spec, group in by_spec.items():
            _score_samples(group, proposers, expert_samples(scenario, seed, spec=spec), stride, warmup_steps,
                           totals, cold)
        if progress:
            progress(done, len(jobs))
    return [{"variant": v.name, **dataclasses.asdict(v), "noise_per": getattr(proposers[v.name], "noise_per", None),
             **totals[v.name].report(), "warmup_steps": warmup_steps, "cold_start": cold[v.name].report()}
            for v in variants]


def _score_samples(variants: list[Variant], proposers: dict, samples, stride: int, warmup_steps: int,
                   totals: dict, cold: dict) -> None:
    """Add every ``stride``-th sample's open-loop figures of each variant to its totals."""
    for sample in samples:
        if sample.step % stride:
            continue
        expert = sample_metrics(sample.target, sample)["collision"]
        for v in variants:
            plan = plan_for_sample(proposers[v.name], v.planner, sample)
            (cold if sample.step < warmup_steps else totals)[v.name].add(sample_metrics(plan, sample), expert)


def closed_loop(variants: list[Variant], scenario: str, seeds: list[int], progress=None) -> list[dict]:
    from services.eval.closed_loop import evaluate
    from services.planner.core import PlanningCycle

    from services.eval.report import paired

    rows, first = [], None
    for v in variants:
        proposer = v.proposer()
        cycle = PlanningCycle(proposer, average_candidates=v.planner == "diffusion-avg")
        report = evaluate(scenario, v.planner, seeds, cycle_factory=lambda c=cycle: c)
        # each variant against the first on the same seeds, before the episodes are dropped
        first = first or {"per_episode": report["per_episode"]}
        vs_first = {"vs": rows[0]["variant"], **paired(first, report)} if rows else None
        report.pop("per_episode", None)
        rows.append({"variant": v.name, **report, **({"vs_first": vs_first} if vs_first else {})})
        if progress:
            progress(v.name)
    return rows


def plot(rows: list[dict], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    names = [r["variant"] for r in rows]
    l2 = [r["l2_m"]["avg"] for r in rows]
    comfort = [r["comfort_metric"] for r in rows]
    fig, axes = plt.subplots(1, 2, figsize=(11, 4))
    axes[0].bar(names, l2, color="#4c72b0")
    axes[0].set_ylabel("open-loop L2 avg (m)")
    axes[1].bar(names, comfort, color="#dd8452")
    axes[1].set_ylabel("comfort metric vs expert (lower is better)")
    for ax in axes:
        ax.tick_params(axis="x", rotation=45)
        for label in ax.get_xticklabels():
            label.set_horizontalalignment("right")
    fig.suptitle("ComDrive ablations (highway-env test split)")
    fig.tight_layout()
    fig.savefig(path, dpi=110)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("variants", nargs="+",
                        help="NAME=PLANNER[:CHECKPOINT][@ANCHORS][~NOISE_SCALE][+truncated][+fresh-noise][+no-escapes]")
    parser.add_argument("--data", default="data/expert")
    parser.add_argument("--stride", type=int, default=10, help="every K-th test step")
    parser.add_argument("--closed-loop-seeds", type=int, default=0)
    parser.add_argument("--scenario", default="highway-4-2.0", help="closed-loop scenario")
    parser.add_argument("--out", required=True, help="JSON report")
    parser.add_argument("--plot", default=None, help="PNG of L2 and comfort per variant")


def run(args: argparse.Namespace) -> int:
    from tqdm import tqdm

    from services.common.table import table
    from services.eval.report import EVAL_COLUMNS, PAIRED_COLUMNS, interval_rows

    try:
        variants = [Variant.parse(v) for v in args.variants]
    except ValueError as exc:
        raise SystemExit(f"comdrive ablate: {exc}") from None
    t0 = time.perf_counter()
    bar = tqdm(desc="open loop", unit="ep", file=sys.stderr)

    def ol_progress(done: int, total: int) -> None:
        bar.total = total
        bar.update(1)

    rows = open_loop(variants, args.data, args.stride, ol_progress)
    bar.close()
    columns = (
        ("variant", "variant", "s"), ("samples", "n", "d"),
        ("l2_m.1s", "L2 1s", ".3f"), ("l2_m.2s", "L2 2s", ".3f"), ("l2_m.3s", "L2 3s", ".3f"),
        ("l2_m.avg", "L2 avg", ".3f"), ("collision_rate_pct.avg", "coll% avg", ".2f"),
        ("comfort_metric", "comfort", ".2f"),
    )
    print("open loop (test split)")
    print(table(rows, columns))
    report = {"open_loop": rows, "seconds": 0.0}
    if args.closed_loop_seeds:
        seeds = list(range(1000, 1000 + args.closed_loop_seeds))
        cl = closed_loop(variants, args.scenario, seeds)
        print(f"closed loop ({args.scenario}, seeds {seeds[0]}-{seeds[-1]})")
        columns = (("variant", "variant", "s"),) + tuple(c for c in EVAL_COLUMNS if c[0] not in ("scenario", "planner"))
        print(table(*interval_rows(cl, columns)))  # each figure with its 95 % interval
        compared = [{"variant": r["variant"], **r["vs_first"]} for r in cl if "vs_first" in r]
        if compared:
            print("paired differences on the same seeds (variant − vs), 95 % bootstrap intervals")
            print(table(*interval_rows(compared, (("variant", "variant", "s"), ("vs", "vs", "s"),
                                                  ("seeds", "seeds", "d"), *PAIRED_COLUMNS))))
        report["closed_loop"] = cl
    report["seconds"] = time.perf_counter() - t0
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    jsonio.write_atomic(args.out, report)  # strict JSON: NaN -> null
    if args.plot:
        plot(rows, Path(args.plot))
        print(f"plot: {args.plot}")
    print(f"wrote {args.out}")
    return 0
