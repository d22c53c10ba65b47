"""Diffusion planner model: U-Net structure, FiLM, fast sampler vs diffusers, condition switches."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
import torch
from diffusers import DDIMScheduler

from services.planner.diffusion.config import ConfigError, PlannerConfig
from services.planner.diffusion.encoder import ConditionEncoder
from services.planner.diffusion.fast import FastEncoder, GemmUnet, ddim_coefficients, ddim_update
from services.planner.diffusion.features import FEATURE_KEYS, FeatureSpec
from services.planner.diffusion.policy import DiffusionPlanner, kmeans
from services.planner.diffusion.unet import ConditionalResidualBlock1D, ConditionalUnet1D

TINY = dict(down_dims=(16, 32), time_embed_dim=16, scene_dim=16, history_dim=16, kinematics_dim=8,
            agent_embed_dim=16, attn_heads=2)


pytestmark = pytest.mark.usefixtures("one_torch_thread")


def random_arrays(n: int, seed: int = 0, spec: FeatureSpec = FeatureSpec()) -> dict[str, np.ndarray]:
    rng = np.random.default_rng(seed)
    out = {k: rng.normal(size=(n, *s)).astype(np.float32) * 3 for k, s in spec.shapes().items()}
    out["agents"][..., 8] = rng.random((n, spec.n_agents)) < 0.6
    out["history_mask"] = (rng.random((n, spec.n_history)) < 0.7).astype(np.float32)
    speed = rng.uniform(5, 30, (n, 1, 1))
    out["target"] = np.concatenate([speed * 0.5 * np.arange(1, 7)[None, :, None],
                                    rng.normal(0, 1, (n, 6, 1))], -1).astype(np.float32)
    return out


def randomize(module: torch.nn.Module, seed: int = 0) -> None:
    """Non-trivial weights everywhere (GroupNorm affine and biases included)."""
    gen = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        for p in module.parameters():
            p.copy_(torch.randn(p.shape, generator=gen) * (0.3 if p.ndim > 1 else 0.5) + (p.ndim == 1) * 0.5)


def fitted_planner(config: PlannerConfig | None = None, seed: int = 0) -> DiffusionPlanner:
    torch.manual_seed(seed)
    model = DiffusionPlanner(config or PlannerConfig(**TINY))
    arrays = random_arrays(64, seed)
    model.fit_normalizer(arrays)
    model.fit_anchors(arrays["target"])
    return model.eval()


def one_cond(seed: int = 1) -> dict[str, np.ndarray]:
    return {k: v[0] for k, v in random_arrays(1, seed).items() if k in FEATURE_KEYS}


# ----------------------------------------------------------------------------- U-Net
def test_unet_shapes_and_two_levels():
    unet = ConditionalUnet1D(cond_dim=24, down_dims=(16, 32), time_embed_dim=16)
    lengths = {}
    unet.downsample.register_forward_hook(lambda m, i, o: lengths.__setitem__("down", o.shape[-1]))
    unet.upsample.register_forward_hook(lambda m, i, o: lengths.__setitem__("up", o.shape[-1]))
    out = unet(torch.randn(5, 6, 2), torch.tensor([3, 10, 50, 0, 99]), torch.randn(5, 24))
    assert out.shape == (5, 6, 2)
    assert lengths == {"down": 3, "up": 6}  # 6 -> 3 -> 6
    assert unet(torch.randn(2, 6, 2), 7, torch.randn(2, 24)).shape == (2, 6, 2)  # scalar step
    with pytest.raises(ValueError, match="two levels"):
        ConditionalUnet1D(cond_dim=24, down_dims=(16, 32, 64))


def test_default_size_is_about_1_5_million_parameters():
    n = sum(p.numel() for p in DiffusionPlanner().parameters())
    assert 1.0e6 <= n <= 2.0e6


def test_film_scale_and_bias_in_every_residual_block():
    unet = ConditionalUnet1D(cond_dim=24, down_dims=(16, 32), time_embed_dim=16)
    randomize(unet)
    all_res = [m for m in unet.modules() if isinstance(m, ConditionalResidualBlock1D)]
    assert len(all_res) == 10 and all_res == unet.residual_blocks()
    for blk in all_res:
        lin = blk.cond_encoder[-1]
        assert isinstance(lin, torch.nn.Linear) and lin.out_features == 2 * blk.out_channels
    x, t, c = torch.randn(3, 6, 2), torch.tensor([5, 40, 80]), torch.randn(3, 24)
    films = unet.film(t, c)
    base = unet.forward_film(x, films)
    with torch.no_grad():
        for i, blk in enumerate(all_res):  # the output depends on each block's scale AND bias
            for half in (slice(0, blk.out_channels), slice(blk.out_channels, None)):
                changed = [f.clone() for f in films]
                changed[i][:, half] += 0.5
                assert not torch.allclose(unet.forward_film(x, changed), base, atol=1e-6), (i, half)


def test_film_splits_into_time_and_condition_parts():
    unet = ConditionalUnet1D(cond_dim=24, down_dims=(16, 32), time_embed_dim=16)
    randomize(unet)
    t, c = torch.tensor([90, 40, 0]), torch.randn(4, 24)
    parts = unet.film_parts(t, c)
    for k in range(3):
        ref = unet.film(t[k].expand(4), c)
        for (time_part, cond_part), r in zip(parts, ref):
            torch.testing.assert_close(time_part[k] + cond_part, r, atol=1e-5, rtol=1e-5)


def test_gemm_trunk_equals_unet():
    unet = ConditionalUnet1D(cond_dim=24, down_dims=(16, 32), time_embed_dim=16).eval()
    randomize(unet, seed=3)
    trunk = GemmUnet(unet, 6)
    with torch.inference_mode():
        for b in (1, 8, 3):  # per-batch-size scratch buffers
            x, t, c = torch.randn(b, 6, 2), torch.full((b,), 30), torch.randn(b, 24)
            films = unet.film(t, c)
            ref = unet.forward_film(x, films)
            cl = [tuple(z.transpose(1, 2) for z in f.unsqueeze(-1).chunk(2, 1)) for f in films]
            torch.testing.assert_close(trunk(x, cl), ref, atol=1e-5, rtol=1e-4)


@pytest.mark.parametrize("switch", [None, "use_scene", "use_history", "use_kinematics"])
def test_fast_encoder_equals_encode(switch):
    cfg = PlannerConfig(**TINY) if switch is None else dataclasses.replace(PlannerConfig(**TINY), **{switch: False})
    model = fitted_planner(cfg)
    randomize(model.encoder, seed=4)
    arrays = random_arrays(5, seed=2)
    arrays["agents"][3, :, 8] = 0.0  # a scene with no agent at all
    arrays["history"] = arrays["target"][:, None].repeat(2, axis=1) * 1.5  # some beyond the clamp
    batch = model.as_batch({k: arrays[k] for k in FEATURE_KEYS})
    fast = FastEncoder(model.encoder, model.normalizer)
    before = {k: v.clone() for k, v in batch.items()}
    with torch.inference_mode():
        ref = model.encode(batch)
        out = fast(batch)
    assert out.shape == ref.shape == (5, model.encoder.cond_dim)
    torch.testing.assert_close(out, ref, atol=1e-5, rtol=1e-5)
    assert all(torch.equal(batch[k], before[k]) for k in batch)  # the inputs are left untouched


# ----------------------------------------------------------------------------- DDIM maths
@pytest.mark.parametrize("mode", ["ddim", "truncated"])
def test_fast_ddim_update_equals_diffusers_step(mode):
    model = DiffusionPlanner(PlannerConfig(**TINY))
    pairs = model.step_pairs(mode)
    if mode == "ddim":
        assert [t for t, _ in pairs] == list(range(90, -1, -10)) and pairs[-1] == (0, -1)
    else:
        assert pairs == [(20, 10), (10, -1)]
    steps = ddim_coefficients(model.alphas_cumprod, pairs)
    sched = DDIMScheduler(num_train_timesteps=100, beta_schedule="squaredcos_cap_v2", clip_sample=True,
                          set_alpha_to_one=True, steps_offset=0, prediction_type="epsilon")
    gen = torch.Generator().manual_seed(0)
    for step, (t, t_prev) in zip(steps, pairs):
        sched.set_timesteps(1 if t_prev < 0 else 100 // (t - t_prev))
        x, eps = torch.randn(8, 6, 2, generator=gen) * 1.5, torch.randn(8, 6, 2, generator=gen)
        ref = sched.step(eps, t, x).prev_sample
        torch.testing.assert_close(ddim_update(x, eps, step), ref, atol=1e-5, rtol=0)


@pytest.mark.parametrize("mode", ["ddim", "truncated"])
def test_fast_predict_equals_eager_reference(mode):
    model = fitted_planner()
    randomize(model.unet, seed=1)
    cond = one_cond()
    fast = model.predict(cond, mode=mode, generator=7)
    ref = model.predict_eager_reference(cond, mode=mode, generator=7)
    assert fast.shape == (1, 8, 6, 2)
    torch.testing.assert_close(fast, ref, atol=1e-3, rtol=1e-4)  # metres
    # batched scenes and other anchor counts
    batch = {k: np.stack([v, v * 0.5]) for k, v in cond.items()}
    out = model.predict(batch, n_anchors=3, mode=mode, generator=1)
    assert out.shape == (2, 3, 6, 2)
    torch.testing.assert_close(out, model.predict_eager_reference(batch, n_anchors=3, mode=mode, generator=1),
                               atol=1e-3, rtol=1e-4)


def test_fast_path_follows_weight_changes():
    model = fitted_planner()
    cond = one_cond()
    before = model.predict(cond, generator=0)
    with torch.no_grad():
        model.unet.final[1].bias.add_(0.3)  # in-place, like an optimizer step
    after = model.predict(cond, generator=0)
    assert not torch.allclose(before, after)
    torch.testing.assert_close(after, model.predict_eager_reference(cond, generator=0), atol=1e-3, rtol=1e-4)


# ----------------------------------------------------------------------------- conditions
SWITCHED = {
    "use_scene": ("agents", "lane", "lane_centerline", "target_point", "set_speed"),
    "use_history": ("history", "history_mask"),
    "use_kinematics": ("kinematics",),
}


@pytest.mark.parametrize("switch", list(SWITCHED))
def test_switched_off_condition_is_ignored(switch):
    on = fitted_planner(PlannerConfig(**TINY))
    off = fitted_planner(dataclasses.replace(PlannerConfig(**TINY), **{switch: False}))
    assert off.encoder.cond_dim < on.encoder.cond_dim
    assert getattr(off.encoder, switch.removeprefix("use_")) is None
    cond = one_cond()
    changed = dict(cond)
    for key in SWITCHED[switch]:
        changed[key] = cond[key] * -2 + 1
    for model, invariant in ((off, True), (on, False)):
        a = model.predict(cond, generator=0)
        b = model.predict(changed, generator=0)
        assert torch.allclose(a, b) == invariant, (switch, invariant)


def test_all_conditions_off_is_unconditional():
    cfg = PlannerConfig(**TINY, use_scene=False, use_history=False, use_kinematics=False)
    model = fitted_planner(cfg)
    assert ConditionEncoder(cfg).cond_dim == 0
    cond = one_cond()
    torch.testing.assert_close(model.predict(cond, generator=0),
                               model.predict_eager_reference(cond, generator=0), atol=1e-3, rtol=1e-4)


def test_empty_scene_encodes_finite():
    model = fitted_planner()
    cond = one_cond()
    cond["agents"] = np.zeros_like(cond["agents"])
    assert torch.isfinite(model.predict(cond, generator=0)).all()


# ----------------------------------------------------------------------------- anchors, inputs
def test_kmeans_recovers_clusters_and_truncated_needs_anchors():
    rng = np.random.default_rng(0)
    centres = np.array([[0.0, 0.0], [20.0, 0.0], [0.0, 20.0]])
    pts = np.concatenate([c + rng.normal(0, 0.5, (40, 2)) for c in centres])
    pts = torch.tensor(pts, dtype=torch.float32)
    found = kmeans(pts, 3, seed=0).numpy()
    for c in centres:
        assert np.min(np.linalg.norm(found - c, axis=1)) < 0.5
    model = DiffusionPlanner(PlannerConfig(**TINY)).eval()
    with pytest.raises(RuntimeError, match="fit_anchors"):
        model.predict(one_cond(), mode="truncated")
    with pytest.raises(ValueError, match="n_anchors"):
        model.fit_anchors(random_arrays(20)["target"], k=4)


def test_bad_inputs_and_config_are_clear():
    model = DiffusionPlanner(PlannerConfig(**TINY)).eval()
    cond = one_cond()
    with pytest.raises(KeyError, match="kinematics"):
        model.predict({k: v for k, v in cond.items() if k != "kinematics"})
    with pytest.raises(ValueError, match="'agents'"):
        model.predict({**cond, "agents": np.zeros((3, 9), np.float32)})
    with pytest.raises(ValueError, match="mode"):
        model.predict(cond, mode="ddpm")
    with pytest.raises(ConfigError, match="ddim_steps"):
        PlannerConfig(ddim_steps=7)
    with pytest.raises(ConfigError, match="horizon"):
        PlannerConfig(horizon=8)
    with pytest.raises(ConfigError, match="down_dims"):
        PlannerConfig.from_dict({**PlannerConfig().to_dict(), "down_dims": [64, "x"]})
    assert PlannerConfig.from_dict(PlannerConfig().to_dict()) == PlannerConfig()


def test_default_config_fast_equals_reference():
    model = fitted_planner(PlannerConfig())
    cond = one_cond()
    torch.testing.assert_close(model.predict(cond, generator=2),
                               model.predict_eager_reference(cond, generator=2), atol=1e-3, rtol=1e-4)


def test_training_noise_matches_diffusers_add_noise():
    model = DiffusionPlanner(PlannerConfig(**TINY))
    x0, noise, t = torch.rand(4, 6, 2) * 2 - 1, torch.randn(4, 6, 2), torch.tensor([0, 17, 50, 99])
    a = model.alphas_cumprod[t].view(4, 1, 1)
    torch.testing.assert_close(a.sqrt() * x0 + (1 - a).sqrt() * noise,
                               model.noise_scheduler.add_noise(x0, noise, t), atol=1e-6, rtol=1e-6)


@pytest.mark.slow  # runs the planner bench
def test_bench_runs_and_reports_every_case():
    from services.bench.planner import run_planner_bench
    from services.planner.diffusion.demo import demo_scene

    res = run_planner_bench(n_iters=2, scenes=[demo_scene(step=k) for k in range(3)])
    wall = res["planner_bench"]["wall_ms"]
    assert set(wall) == {"ddim10", "truncated2", "eager_reference", "eager_reference_truncated", "fts_cycle",
                         "network_ddim10", "network_truncated2", "scorer", "featurize"}
    assert all(w["p50"] > 0 for w in wall.values())
    assert res["network_ddim10_p50_ms"] == wall["network_ddim10"]["p50"]
    assert res["planner_bench"]["scenes"] == "3 given scenes"
