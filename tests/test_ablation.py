"""`comdrive ablate`: variant specs and the shared open-loop pass (same samples as `eval --open-loop`)."""

from __future__ import annotations

import json

import pytest

from services.eval.ablation import Variant, open_loop
from services.eval.open_loop import run_open_loop


def test_variant_specs_parse_and_bad_ones_are_refused():
    v = Variant.parse("nohist=diffusion:ck/nohist.pt@4+truncated")
    assert (v.name, v.planner, v.checkpoint, v.n_anchors, v.mode) == ("nohist", "diffusion", "ck/nohist.pt", 4, "truncated")
    assert Variant.parse("fts=fts") == Variant("fts", "fts")
    assert Variant.parse("cool=diffusion@6~0.5").noise_scale == 0.5
    assert Variant.parse("x=diffusion").noise_scale is None
    assert Variant.parse("x=diffusion").noise_per is None  # the proposer's default (per episode)
    fresh = Variant.parse("x=diffusion:a.pt@4+fresh-noise+truncated")
    assert (fresh.noise_per, fresh.mode, fresh.checkpoint, fresh.n_anchors) == ("cycle", "truncated", "a.pt", 4)
    assert Variant.parse("x=diffusion+truncated+fresh-noise") == Variant("x", "diffusion", mode="truncated",
                                                                         noise_per="cycle")
    assert Variant.parse("x=diffusion").escapes
    plain = Variant.parse("x=diffusion:a.pt+no-escapes+truncated")
    assert (plain.escapes, plain.mode, plain.checkpoint) == (False, "truncated", "a.pt")
    assert Variant.parse("x=diffusion+truncated+no-escapes+fresh-noise") == Variant(
        "x", "diffusion", mode="truncated", noise_per="cycle", escapes=False)
    assert Variant.parse("x=diffusion+no-escapes").proposer().escape_count == 0
    with pytest.raises(ValueError, match="noise scale"):
        Variant.parse("x=diffusion~0")
    with pytest.raises(ValueError, match="NAME=PLANNER"):
        Variant.parse("diffusion")
    with pytest.raises(ValueError, match="unknown planner"):
        Variant.parse("x=expert")


@pytest.mark.slow  # drives episodes in the sim
def test_open_loop_pass_matches_the_eval_runner_and_splits_off_the_cold_start(tmp_path):
    meta = {"scenarios": ["merge"], "splits": {"test": {"seeds": [900, 900], "episodes": 1}}}
    (tmp_path / "meta.json").write_text(json.dumps(meta))
    [row] = open_loop([Variant("fts", "fts")], str(tmp_path), stride=20)
    ref = run_open_loop("fts", tmp_path, stride=20)
    assert row["samples"] == ref["samples"] > 0
    assert row["l2_m"] == pytest.approx(ref["l2_m"])
    assert row["cold_start"]["samples"] == ref["cold_start"]["samples"] == 1  # step 0
    [every] = open_loop([Variant("fts", "fts")], str(tmp_path), stride=20, warmup_steps=0)
    assert every["samples"] == row["samples"] + 1
