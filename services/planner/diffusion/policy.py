"""``DiffusionPlanner``: conditional DDPM over 3 s ego trajectories (paper §III-B).

    C = [Θ, H, K]  --ConditionEncoder-->  (B, cond_dim)  --FiLM-->  ConditionalUnet1D ε_θ
    training : DDPM, 100 steps, squared-cosine betas, ε-prediction MSE on targets in [-1, 1]
    inference: DDIM-10 from N_a = 8 Gaussian samples per scene, batched        (mode="ddim")
               k-means anchors noised to t = 20, then 2 DDIM steps (DiffusionDrive) (mode="truncated")

The public surface is small: :meth:`DiffusionPlanner.compute_loss` for training,
:meth:`DiffusionPlanner.predict` for planning (fast path), and
:meth:`DiffusionPlanner.predict_eager_reference` (the naive loop with diffusers' scheduler, for
tests and the benchmark). The normaliser and the anchors live in the module state, so a state
dict plus the config is a complete, self-contained checkpoint (``checkpoint.py``).

Batches are dicts of tensors keyed like ``features.featurize`` (with a leading batch axis), plus
``target`` (B, 6, 2) ego frame metres for training.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Literal

import numpy as np
import torch
import torch.nn.functional as F
from diffusers import DDIMScheduler, DDPMScheduler
from torch import nn

from services.planner.diffusion.config import PlannerConfig
from services.planner.diffusion.encoder import ConditionEncoder
from services.planner.diffusion.fast import FastEncoder, FastSampler, ddim_coefficients
from services.planner.diffusion.features import FEATURE_KEYS
from services.planner.diffusion.normalizer import Normalizer
from services.planner.diffusion.unet import ConditionalUnet1D

Mode = Literal["ddim", "truncated"]
GeneratorLike = torch.Generator | int | None


def _generator(gen: GeneratorLike) -> torch.Generator | None:
    if isinstance(gen, int):
        return torch.Generator().manual_seed(gen)
    return gen


def kmeans(points: torch.Tensor, k: int, iters: int = 50, seed: int = 0,
           max_points: int = 20_000) -> torch.Tensor:
    """Deterministic k-means (k-means++ init): points (N, D) -> centres (k, D).

    Fits on a seeded random subset of at most ``max_points`` points.
    """
    n = points.shape[0]
    if n < k:
        raise ValueError(f"k-means needs at least k={k} points, got {n}")
    gen = torch.Generator().manual_seed(seed)
    if n > max_points:
        points = points[torch.randperm(n, generator=gen)[:max_points]]
        n = max_points
    centres = points[torch.randint(n, (1,), generator=gen)]
    for _ in range(1, k):
        d2 = torch.cdist(points, centres).min(dim=1).values ** 2
        probs = d2 / d2.sum() if d2.sum() > 0 else torch.full_like(d2, 1.0 / n)
        centres = torch.cat([centres, points[torch.multinomial(probs, 1, generator=gen)]])
    for _ in range(iters):
        dist = torch.cdist(points, centres)  # (N, k)
        assign = dist.argmin(dim=1)
        new = centres.clone()
        for j in range(k):
            members = points[assign == j]
            if len(members):
                new[j] = members.mean(dim=0)
            else:  # empty cluster: take the point farthest from its centre
                new[j] = points[dist.min(dim=1).values.argmax()]
        if torch.allclose(new, centres):
            break
        centres = new
    return centres


class DiffusionPlanner(nn.Module):
    def __init__(self, config: PlannerConfig | None = None):
        super().__init__()
        self.config = config = config or PlannerConfig()
        self.spec = config.feature_spec()
        self.normalizer = Normalizer(self.spec)
        self.encoder = ConditionEncoder(config)
        self.unet = ConditionalUnet1D(
            input_dim=2, cond_dim=self.encoder.cond_dim, down_dims=tuple(config.down_dims),
            time_embed_dim=config.time_embed_dim, kernel_size=config.kernel_size,
            n_groups=config.n_groups,
        )
        # truncated-mode anchors: k-means centres of the training targets, metres, ego frame
        self.register_buffer("anchors", torch.zeros(config.n_anchors, config.horizon, 2))
        self.register_buffer("anchors_fitted", torch.tensor(False))

        sched = dict(num_train_timesteps=config.ddpm_steps, beta_schedule=config.beta_schedule,
                     clip_sample=config.clip_sample, prediction_type=config.prediction_type)
        self.noise_scheduler = DDPMScheduler(**sched)
        self.ddim_scheduler = DDIMScheduler(**sched, set_alpha_to_one=True, steps_offset=0)
        self.register_buffer("alphas_cumprod", self.noise_scheduler.alphas_cumprod.clone(),
                             persistent=False)
        self._fast_cache: dict = {}  # mode -> FastSampler, ("anchors", n) -> noised-anchor terms
        self._fast_key: tuple | None = None
        self._tracked: list[torch.Tensor] | None = None

    # ------------------------------------------------------------------ schedules
    def step_pairs(self, mode: Mode) -> list[tuple[int, int]]:
        """(t, t_prev) of every DDIM step of ``mode``; t_prev = -1 means 'to the clean sample'."""
        if mode == "ddim":
            self.ddim_scheduler.set_timesteps(self.config.ddim_steps)
            ts = [int(t) for t in self.ddim_scheduler.timesteps]
            gap = self.config.ddpm_steps // self.config.ddim_steps
            return [(t, t - gap if t - gap >= 0 else -1) for t in ts]
        if mode == "truncated":
            ts = self.config.truncated_timesteps()
            return list(zip(ts, [*ts[1:], -1]))
        raise ValueError(f"mode must be 'ddim' or 'truncated', got {mode!r}")

    # ------------------------------------------------------------------ fitting helpers
    @torch.no_grad()
    def fit_normalizer(self, arrays: Mapping[str, np.ndarray]) -> None:
        self.normalizer.fit(dict(arrays))

    @torch.no_grad()
    def fit_anchors(self, targets: np.ndarray | torch.Tensor, k: int | None = None,
                    seed: int = 0) -> torch.Tensor:
        """k-means trajectory anchors from training targets (N, 6, 2) metres -> stored (k, 6, 2)."""
        k = self.config.n_anchors if k is None else k
        if k != self.config.n_anchors:
            raise ValueError(f"k={k} must equal config.n_anchors={self.config.n_anchors} "
                             "(the anchors buffer is sized by the config)")
        pts = torch.as_tensor(np.asarray(targets), dtype=torch.float32).reshape(len(targets), -1)
        centres = kmeans(pts, k, seed=seed).view(k, self.config.horizon, 2)
        self.anchors.copy_(centres)
        self.anchors_fitted.fill_(True)
        return centres

    # ------------------------------------------------------------------ batches
    def as_batch(self, cond: Mapping[str, np.ndarray | torch.Tensor]) -> dict[str, torch.Tensor]:
        """Feature dict (one sample from ``featurize`` or a batch) -> float tensors (B, ...)."""
        shapes = self.spec.shapes()
        out = {}
        for key in FEATURE_KEYS:
            if key not in cond:
                raise KeyError(f"condition dict lacks {key!r} (expected keys: {', '.join(FEATURE_KEYS)})")
            x = torch.as_tensor(cond[key], dtype=torch.float32)
            if x.shape == shapes[key]:
                x = x.unsqueeze(0)
            if tuple(x.shape[1:]) != shapes[key]:
                raise ValueError(f"condition {key!r}: expected (B, {shapes[key]}), got {tuple(x.shape)}")
            out[key] = x
        return out

    def encode(self, cond: Mapping[str, torch.Tensor]) -> torch.Tensor:
        """Raw batched features -> global condition C (B, cond_dim)."""
        return self.encoder(self.normalizer.normalize_conditions(dict(cond)))

    # ------------------------------------------------------------------ training
    def compute_loss(self, batch: Mapping[str, torch.Tensor],
                     generator: torch.Generator | None = None) -> torch.Tensor:
        """DDPM ε-prediction MSE. batch: feature tensors (B, ...) + ``target`` (B, 6, 2) metres."""
        cond = self.encode({k: batch[k] for k in FEATURE_KEYS})  # (B, D)
        x0 = self.normalizer.normalize_target(batch["target"])  # (B, 6, 2) in [-1, 1]
        b = x0.shape[0]
        noise = torch.randn(x0.shape, generator=generator, device=x0.device)
        t = torch.randint(0, self.config.ddpm_steps, (b,), generator=generator, device=x0.device)
        a = self.alphas_cumprod[t].view(b, 1, 1)
        x_t = a.sqrt() * x0 + (1 - a).sqrt() * noise  # == DDPMScheduler.add_noise
        eps = self.unet(x_t, t, cond)
        return F.mse_loss(eps, noise)

    # ------------------------------------------------------------------ sampling set-up
    def _initial_sample(self, batch: int, n_anchors: int, mode: Mode,
                        gen: torch.Generator | None, cache: dict | None = None,
                        noise_scale: float = 1.0) -> torch.Tensor:
        """Normalised start (batch · n_anchors, 6, 2): noise, or noised k-means anchors; the
        noise is scaled by ``noise_scale`` (the sampling temperature, see :meth:`predict`)."""
        noise = torch.randn((batch * n_anchors, self.config.horizon, 2), generator=gen)
        if noise_scale != 1.0:
            noise = noise.mul_(noise_scale)
        if mode == "ddim":
            return noise
        if not bool(self.anchors_fitted):
            raise RuntimeError("truncated mode needs anchors: call fit_anchors(targets) first")
        # the anchors noised to trunc_start_timestep: a·anchor + b·noise; the fast path keeps
        # a·anchor in its cache (``_cache``: dropped whenever a parameter or buffer changes)
        key = ("anchors", n_anchors)
        cached = cache.get(key) if cache is not None else None
        if cached is None:
            idx = torch.arange(n_anchors) % self.anchors.shape[0]
            a = self.alphas_cumprod[self.config.trunc_start_timestep]
            cached = (a.sqrt() * self.normalizer.normalize_target(self.anchors[idx]), float((1 - a).sqrt()))
            if cache is not None:
                cache[key] = cached
        scaled, b = cached
        return torch.add(scaled.repeat(batch, 1, 1), noise, alpha=b)

    def __getstate__(self):  # deepcopy / pickle: the caches are rebuilt on demand
        state = super().__getstate__().copy()
        state.update(_fast_cache={}, _fast_key=None, _tracked=None)
        return state

    # The fast sampler holds copies of the weights. It is rebuilt when any parameter or buffer
    # was modified in place (optimizer step, load_state_dict, EMA copy: each bumps the tensor's
    # version counter) or replaced (``.to()`` and friends go through ``_apply``).
    def _apply(self, fn, *args, **kwargs):
        self._fast_cache.clear()
        self._tracked = None
        return super()._apply(fn, *args, **kwargs)

    def _state_key(self) -> tuple:
        if getattr(self, "_tracked", None) is None:
            self._tracked = [*self.parameters(), *self.buffers()]
        return tuple(t._version for t in self._tracked)

    def _cache(self) -> dict:
        """The fast path's cache (samplers, noised anchors), emptied when the weights changed."""
        key = self._state_key()
        if key != self._fast_key:
            self._fast_cache.clear()
            self._fast_key = key
        return self._fast_cache

    def _sampler(self, mode: Mode, cache: dict | None = None) -> FastSampler:
        cache = self._cache() if cache is None else cache
        if mode not in cache:
            steps = ddim_coefficients(self.alphas_cumprod, self.step_pairs(mode))
            cache[mode] = FastSampler(self.unet, steps, self.config.horizon, self.config.clip_sample)
        return cache[mode]

    def _fast_encoder(self, cache: dict) -> FastEncoder:
        if "encoder" not in cache:
            cache["encoder"] = FastEncoder(self.encoder, self.normalizer)
        return cache["encoder"]

    # ------------------------------------------------------------------ inference
    @torch.inference_mode()
    def predict(self, cond: Mapping[str, np.ndarray | torch.Tensor], n_anchors: int | None = None,
                mode: Mode = "ddim", generator: GeneratorLike = None,
                noise_scale: float = 1.0) -> torch.Tensor:
        """Candidate plans (B, n_anchors, 6, 2), ego frame metres (fast path).

        ``cond``: features of one scene (``featurize`` output) or a batch of them.
        ``generator``: a ``torch.Generator`` or an int seed for the start noise (None: global RNG).
        ``noise_scale``: the start noise's standard deviation (1: the trained prior). Below 1 the
        deterministic DDIM sampler lands nearer the condition's main mode: the candidates spread
        less (a sampling temperature; the candidates stay distinct).
        """
        n_anchors = self.config.n_anchors if n_anchors is None else n_anchors
        batch = self.as_batch(cond)
        b = batch["agents"].shape[0]
        cache = self._cache()
        sampler = self._sampler(mode, cache)
        x = self._initial_sample(b, n_anchors, mode, _generator(generator), cache, noise_scale)
        x0 = sampler(self._fast_encoder(cache)(batch), x)  # the condition is encoded once per cycle
        return self.normalizer.unnormalize_target(x0).view(b, n_anchors, self.config.horizon, 2)

    @torch.inference_mode()
    def predict_eager_reference(self, cond: Mapping[str, np.ndarray | torch.Tensor],
                                n_anchors: int | None = None, mode: Mode = "ddim",
                                generator: GeneratorLike = None, noise_scale: float = 1.0) -> torch.Tensor:
        """Same result as :meth:`predict`, computed the naive way (for tests and benchmarks).

        Every step re-normalises and re-encodes the condition, runs the full U-Net forward (FiLM
        from the time embedding each block) and calls diffusers' ``DDIMScheduler.step``.
        """
        n_anchors = self.config.n_anchors if n_anchors is None else n_anchors
        batch = self.as_batch(cond)
        b = batch["agents"].shape[0]
        x = self._initial_sample(b, n_anchors, mode, _generator(generator), noise_scale=noise_scale)
        sched = self.ddim_scheduler
        for t, t_prev in self.step_pairs(mode):
            c = self.encode(batch).repeat_interleave(n_anchors, dim=0)
            eps = self.unet(x, torch.tensor(t), c)
            _set_step_gap(sched, self.config.ddpm_steps, t, t_prev)
            x = sched.step(eps, t, x).prev_sample
        return self.normalizer.unnormalize_target(x).view(b, n_anchors, self.config.horizon, 2)


def _set_step_gap(sched: DDIMScheduler, ddpm_steps: int, t: int, t_prev: int) -> None:
    """Make diffusers' ``step`` go from t to t_prev (it derives t_prev from num_inference_steps)."""
    n = 1 if t_prev < 0 else ddpm_steps // (t - t_prev)
    if (t - ddpm_steps // n >= 0) != (t_prev >= 0) or (t_prev >= 0 and t - ddpm_steps // n != t_prev):
        raise ValueError(f"step {t} -> {t_prev} is not expressible with diffusers' DDIM step")
    sched.num_inference_steps = n
