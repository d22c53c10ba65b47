"""Which result goes on which page of docs/results/, under what title, and how to re-make it.

``reproduce`` is the command that makes the file today; it is shown only where the JSON does not
record the command it was made with (then marked "to reproduce", next to "command: not recorded").
"""

from __future__ import annotations

from dataclasses import dataclass, field


@dataclass(frozen=True)
class Section:
    file: str  # relative to the results directory
    title: str
    kind: str  # a key of render.RENDERERS
    reproduce: str | None = None
    note: str = ""
    #: Results files of base-weight runs on the same code and seeds (one name or several): each
    #: style regime of this one is shown against them as paired differences
    #: (``render.regimes_against_base``).
    baseline: str | tuple[str, ...] | None = None


#: The note of a style result whose stream rows were measured before the stream's dwell.
BEFORE_DWELL = "Its stream rows: the stream before the dwell (the commit above)."


@dataclass(frozen=True)
class Page:
    name: str  # file name under the output directory
    title: str
    intro: str
    sections: tuple[Section, ...] = field(default_factory=tuple)
    images: tuple[str, ...] = ()  # non-JSON artefacts under results/ that the page shows


_HW3 = "highway-4-2.0,highway-5-2.5,highway-5-3.0"
_10EP = ("Measured with the 10-epoch checkpoint that was shipped before d1bf4f9 (same data and recipe as "
         "the shipped 30-epoch one), before the back-off and the margin tiers.")

PAGES: tuple[Page, ...] = (
    Page("closed-loop.md", "Closed loop", (
        "In-process closed-loop evaluation (`comdrive eval`, no bus), 30 s episodes, seeds from 1000 (50 for the "
        "shipped planner, 10 for the other tables). Success = no collision in the episode and on the road throughout; comfort exec / plans = share of the executed motion / "
        "of the selected plans inside nuPlan's comfort bounds; comfort metric = the paper's metric of the "
        "executed motion against the expert's on the same seed (lower is better); consistency = mean distance "
        "between consecutive plans over their overlap; fallback / escape / start / back-off / slower = share of the "
        "cycles that took a braking fallback, a lane-change escape, the start member, the back-off, a slower path "
        "(an own candidate's path driven slower); latency = one "
        "planner cycle."), (
        Section("closed_loop_diffusion_route.json",
                "Diffusion planner (shipped checkpoint: the centreline ahead follows the route) and the expert",
                "eval", "comdrive eval --scenario all --planner expert,diffusion --seeds 50 --workers 2 "
                "--out results/closed_loop_diffusion_route.json",
                "The shipped checkpoint (format 3), with the slower paths before the braking fallbacks. "
                "The tables below it: the format-2 checkpoint that was shipped before it."),
        Section("closed_loop_diffusion_latjerk8.json",
                "Diffusion planner (shipped checkpoint), the tracker's lateral-jerk limit at 8 m/s³", "eval",
                "comdrive eval --scenario all --planner diffusion --seeds 50 --workers 2 "
                "--out results/closed_loop_diffusion_latjerk8.json",
                "Measured on 0004068 with the limit's default changed from 5 to 8 m/s³ (the one-line change "
                "committed after it); pair it with the table above."),
        Section("closed_loop_diffusion.json", "Diffusion planner (format-2 checkpoint) and the expert", "eval",
                "comdrive eval --scenario all --planner expert,diffusion --seeds 50 --workers 2 "
                "--out results/closed_loop_diffusion.json",
                "DDIM-10 × 8 at noise scale 0.5, one start noise per episode, history held 5 cycles, escapes, "
                "3 braking fallbacks, back-off."),
        Section("closed_loop_diffusion_repeat.json",
                "Diffusion planner and the expert, the same evaluation repeated at a clean commit", "eval",
                note="The table above was measured on a tree with uncommitted changes (its commit ends in -dirty); "
                     "this one on a clean checkout. The style tables pair with the one above (the same tree)."),
        Section("closed_loop_diffusion_slower.json",
                "Diffusion planner with slower paths before the braking fallbacks, and the expert", "eval",
                "comdrive eval --scenario all --planner expert,diffusion --seeds 50 --workers 2 "
                "--out results/closed_loop_diffusion_slower.json",
                "The format-2 checkpoint; where no own candidate keeps the hard rule, their own paths driven "
                "0.5 / 1 / 2 / 4 m/s² slower come before a braking fallback (slower = share of the cycles that "
                "took one). The fallback, start and slower shares are means over episodes: a 5-3.0 episode "
                "lost at the spawn counts its one cycle as a whole episode's."),
        Section("closed_loop_fts.json", "Fixed trajectory set (FTS + DATS) and the expert", "eval",
                "comdrive eval --scenario all --planner expert,fts --seeds 10 --out results/closed_loop_fts.json",
                "Measured at f3e4280, before the turning-circle rule; the next table is FTS with it."),
        Section("closed_loop_fts_turning_circle.json", "FTS with the turning-circle rule", "eval",
                f"comdrive eval --scenario highway-5-3.0,highway-5-2.5,highway-4-2.0 --planner fts --seeds 10 "
                f"--out results/closed_loop_fts_turning_circle.json"),
        Section("closed_loop_diffusion_turning_circle.json", "Diffusion planner with the turning-circle rule", "eval",
                "comdrive eval --scenario highway-5-3.0,highway-5-2.5,highway-4-2.0 --planner diffusion --seeds 10 "
                "--noise-per cycle --history-hold 1 --out results/closed_loop_diffusion_turning_circle.json",
                _10EP + " Fresh start noise and history every cycle, no escapes."),
        Section("closed_loop_diffusion_nohist.json", "No-history twin of the shipped checkpoint", "eval",
                f"comdrive eval --scenario {_HW3} --planner diffusion --seeds 10 --checkpoint NOHIST30.pt "
                f"--out results/closed_loop_diffusion_nohist.json",
                "`NOHIST30.pt`: `comdrive train --data data/expert --out NOHIST30.pt --channels 48,96 --epochs 30 "
                "--no-history`. Measured at d1bf4f9."),
        Section("ablation_closed_loop.json", "Closed-loop ablations", "ablation-closed",
                "comdrive eval --scenario highway-5-2.5 --seeds 10 --planner diffusion [--checkpoint F.pt] "
                "[--n-anchors N] [--sampler truncated] [--no-escapes] --out F.json",
                "Each row's commit is in `measured_at`; rows at d1bf4f9 need checkpoints that were not re-made."),
        Section("closed_loop_diffusion_per_cycle.json", "Start noise and history every cycle (full model)", "eval",
                f"comdrive eval --scenario {_HW3} --planner diffusion --seeds 10 --noise-per cycle --history-hold 1 --no-escapes",
                _10EP),
        Section("closed_loop_diffusion_hold1.json", "One start noise per episode, history every cycle (full model)", "eval",
                f"comdrive eval --scenario {_HW3} --planner diffusion --seeds 10 --history-hold 1 --no-escapes", _10EP),
        Section("closed_loop_diffusion_no_escapes.json", "One start noise per episode, history held 5 cycles, no escapes",
                "eval", "comdrive eval --scenario all --planner expert,diffusion --seeds 10 --no-escapes", _10EP),
        Section("closed_loop_diffusion_nohist_per_cycle.json", "No-history twin, start noise every cycle", "eval",
                f"comdrive eval --scenario {_HW3} --planner diffusion --seeds 10 --checkpoint NOHIST10.pt "
                f"--noise-per cycle --history-hold 1 --no-escapes", _10EP),
        Section("closed_loop_diffusion_nohist_no_escapes.json", "No-history twin, one start noise per episode", "eval",
                f"comdrive eval --scenario {_HW3} --planner diffusion --seeds 10 --checkpoint NOHIST10.pt --no-escapes",
                _10EP),
        Section("closed_loop_diffusion_noise1.json", "Noise scale 1 (the trained prior)", "eval",
                f"comdrive eval --scenario {_HW3} --planner diffusion --seeds 10 --noise-scale 1.0 "
                f"--noise-per cycle --history-hold 1 --no-escapes", _10EP),
        Section("bench_fallbacks.json", "Cycles without a learned plan: which rule, how close, which scenes",
                "fallbacks", "comdrive bench fallbacks --seeds 10 --workers 2 --out results/bench_fallbacks.json",
                note="no learned plan = a braking fallback or the start member drives; rule columns: the rule that "
                     "rejects most of the model's 8 candidates first (none: most keep the hard rule, the start "
                     "member was cheaper); best fails at: median time of the best candidate's first violation; "
                     "best: margin: the agent margin is what the best breaks; >=0.5 s gap: of those, the share "
                     "that would keep a margin with half the time gap or more; no plan kept it: no candidate of the "
                     "cycle, the braking fallbacks too, kept the rule; a path N m/s² slower keeps it: one of the model's "
                     "paths driven that much slower along the same geometry would keep the rule "
                     "(docs/design/diffusion.md)."),
        Section("closed_loop_steps.json", "Successive planner configurations (set speed, recovery, fallbacks)",
                "closed-loop-steps", None,
                "Variant planning cycles built in code (`services.eval.closed_loop.evaluate`); no single command "
                "re-makes them."),
    )),
    Page("open-loop.md", "Open loop", (
        "Held-out expert data (test split, seeds 900–914, every 20th step): the plan DATS selects against the "
        "expert's next 3 s. L2 at 1/2/3 s and averaged; collisions of the plan with the agents' true futures; "
        "the first 10 steps of every episode are reported apart as a cold start."), (
        Section("open_loop_route.json", "Diffusion planner (shipped checkpoint), slower paths", "open-loop",
                "comdrive eval --open-loop --planner diffusion --data data/expert --stride 20 "
                "--out results/open_loop_route.json",
                "The shipped checkpoint (its centreline ahead follows the route) on a fresh collection of the "
                "test split (`comdrive collect --out data/expert --train 0 --val 0 --test 15`), choosing as the "
                "planning cycle does (slower paths before a braking fallback)."),
        Section("open_loop_diffusion.json", "Diffusion planner (format-2 checkpoint)", "open-loop",
                "comdrive eval --open-loop --planner diffusion --data data/expert --stride 20 "
                "--out results/open_loop_diffusion.json",
                "Data: `comdrive collect --out data/expert --train 110 --val 10 --test 15 --workers 2` (only the "
                "test split is read: `--train 0 --val 0 --test 15` makes the same one)."),
        Section("ablation_open_loop.json", "Open-loop ablations (same samples)", "ablation-open",
                "comdrive ablate NAME=PLANNER[:CKPT][@ANCHORS][~NOISE][+truncated][+no-escapes] … --data data/expert "
                "--stride 20 --out results/ablation_open_loop.json --plot results/ablation.png",
                "Each row's commit is in `measured_at`."),
    ), images=("ablation.png",)),
    Page("style.md", "Style stream and style authority", (
        "The same seeds under each style regime (1000–1049 on highway-commute, 1000–1019 on the steady "
        "scenarios, 1000–1009 for FTS): `base` (base weights, no style), the forced extreme updates "
        "`aggressive` / `conservative`, or the style stream with a backend URL. THW = time headway to the "
        "leader; lane ch./km = lane changes per km; RMS of the executed longitudinal acceleration and jerk."), (
        Section("style_highways_diffusion.json",
                "Diffusion planner on highway-4-2.0 and highway-5-2.5: base, the forced extremes and the stream",
                "style-authority",
                note=BEFORE_DWELL),
        Section("style_forced_route_diffusion.json",
                "The forced extremes with the shipped checkpoint (the route ahead, slower paths), highway-4-2.0",
                "style-authority",
                "comdrive bench style-authority --planners diffusion --scenarios highway-4-2.0 "
                "--regimes base,aggressive,conservative --seeds 20 --workers 1 "
                "--out results/style_forced_route_diffusion.json",
                "Run beside the open-loop evaluation (one worker each)."),
        Section("style_authority_fts.json", "FTS under each regime", "style-authority",
                note="10 seeds, at e38738a: before the rule that an episode off the road is no success."),
        Section("style_stream_diffusion.json", "Diffusion planner with the style stream (mock, oracle)", "style-stream",
                baseline="closed_loop_diffusion.json",
                note="The stream of e84bf75: every answer taken at once, no style in force told to the judge."),
        Section("style_commute_diffusion.json",
                "highway-commute: base, the forced extremes and the steady stream, per part of the road",
                "style-authority",
                note=BEFORE_DWELL),
        Section("style_commute_dwell_diffusion.json",
                "highway-commute: the stream with the 15-s dwell, per part of the road",
                "style-authority", baseline="style_commute_diffusion.json"),
        Section("style_steady_dwell_diffusion.json",
                "The stream with the 15-s dwell on the five steady scenarios",
                "style-authority",
                baseline=("style_highways_diffusion.json", "style_stream_steady_diffusion.json")),
        Section("style_hallucination_diffusion.json",
                "A wrong VLM: mock://?wrong=0.2 and mock://?adversarial on every scenario",
                "style-authority",
                baseline=("style_highways_diffusion.json", "style_stream_steady_diffusion.json",
                          "style_commute_diffusion.json")),
        Section("style_preference_diffusion.json", "A passenger's preference: \"relaxed\" and \"in a hurry\" (oracle)",
                "style-authority"),
        Section("style_stream_steady_diffusion.json",
                "The steady stream on highway-5-3.0, merge and the roundabout",
                "style-authority",
                note=BEFORE_DWELL),
        Section("set_speed.json", "Does the planned speed follow the set-speed condition?", "set-speed"),
        Section("prompts_eval_mock.json", "Prompt evaluation: mock://", "prompts-eval",
                "comdrive prompts eval --backend mock:// --set fewshot_dataset/heldout --out results/prompts_eval_mock.json"),
        Section("prompts_eval_oracle.json", "Prompt evaluation: oracle://", "prompts-eval",
                "comdrive prompts eval --backend oracle:// --set fewshot_dataset/heldout --out results/prompts_eval_oracle.json"),
    )),
    Page("performance.md", "Performance", (
        "Benchmarks print figures; nothing asserts a time. All on a shared 2-core CPU machine, one torch "
        "thread per process; the load average says how busy it was."), (
        Section("bench_planner.json", "Planner cycle", "bench", "comdrive bench planner --out results/bench_planner.json"),
        Section("bench.json", "Bus hop, lockstep stack vs in-process, planner, style", "bench",
                "comdrive bench all --out results/bench.json"),
        Section("bench_bus_raw_baseline.json", "Scene hop against raw zenoh", "bench",
                "comdrive bench bus --rounds 3 --hop-only --out results/bench_bus_raw_baseline.json"),
        Section("bench_bus_tls.json", "Scene hop over plain TCP and over mutual TLS with the access rules", "bench",
                "comdrive bench bus --hop-only --rounds 4 --messages 1000 --out results/bench_bus_tls.json",
                "Paired rounds: each round measures the plain transport, then every session (the raw ones too) over "
                "mutual TLS as `comdrive up` runs them; `tls_*` are the TLS figures, `tls_hop_vs_raw_p50` the bus "
                "against raw zenoh on the same TLS config. Measured on a loaded machine (see its load average)."),
        Section("bench_style.json", "Style decision end to end (mock backend)", "bench",
                "comdrive bench style --out results/bench_style.json"),
        Section("bench_sim.json", "Traffic step: highway-env's own against ours", "sim-bench",
                "comdrive bench sim --planners expert,fts --seeds 20 --out results/bench_sim.json",
                "Steps per CPU second; 'identical': the episodes whose every vehicle state matched after every "
                "step (docs/design/evaluation.md, \"A fast traffic step\")."),
        Section("bench_episode_profile.json", "Where a diffusion episode's time goes", "episode-profile",
                "comdrive bench episode-profile --scenarios highway-4-2.0 --seeds 2 --out results/bench_episode_profile.json"),
        Section("bench_realtime.json", "Real time against lockstep", "realtime",
                "comdrive bench realtime --seeds 3 --out results/bench_realtime.json"),
        Section("bench_realtime_highways.json", "Real time on the two dense highways, 3 seeds each", "realtime",
                "comdrive bench realtime --scenarios highway-4-2.0,highway-5-2.5 --seeds 3 "
                "--out results/bench_realtime_highways.json",
                "Measured beside a `nice -n 19` style-authority benchmark on both cores (see the load average): "
                "the stack's processes run at niceness 0 (planner, sim) and 10 (style, viz)."),
        Section("bench_realtime_route.json",
                "Real time on the two dense highways: the shipped checkpoint with the slower paths", "realtime",
                "comdrive bench realtime --scenarios highway-4-2.0,highway-5-2.5 --seeds 3 "
                "--out results/bench_realtime_route.json",
                "Run right after the next table, on the same idle machine."),
        Section("bench_realtime_route_baseline.json",
                "Real time on the two dense highways: the planner before the slower paths and the route ahead",
                "realtime", "comdrive bench realtime --scenarios highway-4-2.0,highway-5-2.5 --seeds 3 "
                "--out results/bench_realtime_route_baseline.json",
                "At cdca2a7 (the format-2 checkpoint, no slower paths), run just before the table above."),
        Section("bench_realtime_repeat.json", "Real time against lockstep, repeated at a higher load", "realtime",
                "comdrive bench realtime --seeds 3 --out results/bench_realtime_repeat.json"),
        Section("soak_lockstep_10min.json", "Soak, lockstep, 10 minutes", "soak",
                "comdrive bench soak --minutes 10 --out results/soak_lockstep_10min.json",
                "Measured before the viz batched its recording into 10 s chunks."),
        Section("soak_realtime_10min.json", "Soak, real time, 10 minutes (FTS)", "soak",
                "comdrive bench soak --minutes 10 --realtime --out results/soak_realtime_10min.json"),
        Section("soak_realtime_diffusion_10min.json", "Soak, real time, 10 minutes, diffusion planner", "soak",
                "comdrive bench soak --minutes 10 --realtime --planner diffusion "
                "--out results/soak_realtime_diffusion_10min.json"),
    )),
)
