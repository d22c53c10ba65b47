"""The planner's normaliser, kept inside the module state so a checkpoint is self-contained.

* Trajectories (the diffusion target, and the history plans H, which live in the same space):
  min/max per coordinate (x, y) over all waypoints of the training targets, widened by a margin,
  mapped to [-1, 1] (the DDIM sampler clips its x0 estimate to that range).
* Continuous condition features: mean/std per feature (agents: over present agents only),
  clamped to ±``COND_CLAMP`` after scaling so that a far-out-of-distribution value (a target point
  1 km away) cannot blow up the encoder. Flags (agent presence, history mask) pass through.

Before :meth:`Normalizer.fit` the normaliser is the identity (``fitted`` is False).
"""

from __future__ import annotations

import numpy as np
import torch
from torch import nn

from services.planner.diffusion.features import AGENT_PRESENT, FeatureSpec

#: Condition keys normalised with mean/std (the rest are masks or use the trajectory scaling).
COND_STAT_KEYS = ("agents", "lane", "lane_centerline", "target_point", "set_speed", "kinematics")
COND_CLAMP = 5.0


class Normalizer(nn.Module):
    def __init__(self, spec: FeatureSpec):
        super().__init__()
        shapes = spec.shapes()
        self.register_buffer("target_min", -torch.ones(2))
        self.register_buffer("target_max", torch.ones(2))
        for key in COND_STAT_KEYS:
            shape = (AGENT_PRESENT,) if key == "agents" else shapes[key]
            self.register_buffer(f"{key}_mean", torch.zeros(shape))
            self.register_buffer(f"{key}_std", torch.ones(shape))
        self.register_buffer("fitted", torch.tensor(False))

    # ------------------------------------------------------------------ fitting
    @torch.no_grad()
    def fit(self, arrays: dict[str, np.ndarray], margin: float = 0.05,
            min_half_range_m: float = 1.0) -> None:
        """Fit from dataset arrays (keys of ``features`` plus ``target`` (N, 6, 2))."""
        target = np.asarray(arrays["target"], dtype=np.float64).reshape(-1, 2)
        lo, hi = target.min(axis=0), target.max(axis=0)
        centre, half = (lo + hi) / 2, np.maximum((hi - lo) / 2 * (1 + margin), min_half_range_m)
        self.target_min.copy_(torch.as_tensor(centre - half))
        self.target_max.copy_(torch.as_tensor(centre + half))
        for key in COND_STAT_KEYS:
            x = np.asarray(arrays[key], dtype=np.float64)
            if key == "agents":
                present = x[..., AGENT_PRESENT] > 0.5
                x = x[present][:, :AGENT_PRESENT]  # (M, 8) present agents only
            if x.shape[0] == 0:
                mean, std = np.zeros(x.shape[1:]), np.ones(x.shape[1:])
            else:
                mean, std = x.mean(axis=0), x.std(axis=0)
                std = np.where(std < 1e-4, 1.0, std)  # a constant feature: keep its unit scale
            getattr(self, f"{key}_mean").copy_(torch.as_tensor(mean))
            getattr(self, f"{key}_std").copy_(torch.as_tensor(std))
        self.fitted.fill_(True)

    # ------------------------------------------------------------------ trajectories
    def normalize_target(self, x: torch.Tensor) -> torch.Tensor:
        """(..., 2) metres -> [-1, 1]."""
        return (x - self.target_min) / (self.target_max - self.target_min) * 2 - 1

    def unnormalize_target(self, x: torch.Tensor) -> torch.Tensor:
        """(..., 2) in [-1, 1] -> metres."""
        return (x + 1) / 2 * (self.target_max - self.target_min) + self.target_min

    # ------------------------------------------------------------------ conditions
    def normalize_conditions(self, cond: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
        """Batched feature tensors (B, ...) -> the encoder's inputs (same keys and shapes)."""
        out = dict(cond)
        for key in COND_STAT_KEYS:
            if key not in cond:
                continue
            mean, std = getattr(self, f"{key}_mean"), getattr(self, f"{key}_std")
            if key == "agents":
                agents = cond["agents"]
                present = agents[..., AGENT_PRESENT:AGENT_PRESENT + 1]
                feats = ((agents[..., :AGENT_PRESENT] - mean) / std).clamp(-COND_CLAMP, COND_CLAMP)
                out[key] = torch.cat([feats * present, present], dim=-1)
            else:
                out[key] = ((cond[key] - mean) / std).clamp(-COND_CLAMP, COND_CLAMP)
        if "history" in cond:
            mask = cond["history_mask"][..., None, None]
            out["history"] = self.normalize_target(cond["history"]).clamp(
                -COND_CLAMP, COND_CLAMP) * mask
        return out
