"""Condition encoders: C = [Θ scene, H history, K kinematics] -> the global vector fed to FiLM.

* :class:`SceneEncoder` (Θ, our stand-in for SparseDrive's sparse perception): each agent token
  (8 features) through a shared MLP; a query made from the lane/target context attends over the
  tokens plus one learned "nothing there" token (so an empty road is well defined), with absent
  agents masked out; a masked max-pool is concatenated. Lane context + navigation target + set
  speed go through their own MLP.
* :class:`HistoryEncoder` (H): the previous plans (already in the current ego frame, normalised
  like targets, zeroed where absent) flattened with their mask, then an MLP.
* :class:`KinematicsEncoder` (K): (v, a, yaw rate) MLP.

A condition switched off in the config is not built at all; :class:`ConditionEncoder` then never
reads its inputs, so the output is invariant to them (the ablations rely on this).
All inputs are the normalised tensors from ``Normalizer.normalize_conditions``.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn

from services.planner.diffusion.config import PlannerConfig
from services.planner.diffusion.features import AGENT_PRESENT, LANE_FEATURES


def mlp(d_in: int, d_hidden: int, d_out: int) -> nn.Sequential:
    return nn.Sequential(nn.Linear(d_in, d_hidden), nn.Mish(), nn.Linear(d_hidden, d_out))


class SceneEncoder(nn.Module):
    """Θ: agents (B, N, 9), lane (B, 8), lane_centerline (B, P, 2), target_point (B, 2),
    set_speed (B, 1) -> (B, scene_dim)."""

    def __init__(self, config: PlannerConfig):
        super().__init__()
        d = config.agent_embed_dim
        self.heads = config.attn_heads
        self.agent_mlp = mlp(AGENT_PRESENT, d, d)
        ctx_in = len(LANE_FEATURES) + 2 * len(config.lane_lookahead_m) + 2 + 1
        self.context_mlp = mlp(ctx_in, d, d)
        self.query = nn.Linear(d, d)
        self.key_value = nn.Linear(d, 2 * d)
        self.null_token = nn.Parameter(torch.zeros(1, 1, d))
        self.out = mlp(3 * d, config.scene_dim, config.scene_dim)

    def forward(self, agents: torch.Tensor, lane: torch.Tensor, lane_centerline: torch.Tensor,
                target_point: torch.Tensor, set_speed: torch.Tensor) -> torch.Tensor:
        b = agents.shape[0]
        present = agents[..., AGENT_PRESENT] > 0.5  # (B, N)
        tokens = self.agent_mlp(agents[..., :AGENT_PRESENT])  # (B, N, d)
        ctx = self.context_mlp(torch.cat([lane, lane_centerline.flatten(1), target_point, set_speed],
                                             dim=-1))

        # attention pooling: one query from the context over [null; agents]
        tok = torch.cat([self.null_token.expand(b, -1, -1), tokens], dim=1)  # (B, 1 + N, d)
        valid = torch.cat([present.new_ones(b, 1), present], dim=1)  # (B, 1 + N)
        k, v = self.key_value(tok).chunk(2, dim=-1)
        q = self.query(ctx)[:, None]  # (B, 1, d)

        def split(x: torch.Tensor) -> torch.Tensor:  # (B, L, d) -> (B, heads, L, d / heads)
            return x.unflatten(-1, (self.heads, -1)).transpose(1, 2)

        pooled = F.scaled_dot_product_attention(split(q), split(k), split(v),
                                                attn_mask=valid[:, None, None, :])
        pooled = pooled.transpose(1, 2).flatten(2)[:, 0]  # (B, d)

        # masked max-pool (zeros when no agent is present)
        neg = torch.finfo(tokens.dtype).min
        maxed = tokens.masked_fill(~present[..., None], neg).amax(dim=1)
        maxed = torch.where(present.any(dim=1, keepdim=True), maxed, torch.zeros_like(maxed))
        return self.out(torch.cat([pooled, maxed, ctx], dim=-1))


class HistoryEncoder(nn.Module):
    """H: history (B, K_h, T, 2) normalised + history_mask (B, K_h) -> (B, history_dim)."""

    def __init__(self, config: PlannerConfig):
        super().__init__()
        d_in = config.n_history * (config.horizon * 2 + 1)
        self.net = mlp(d_in, 2 * config.history_dim, config.history_dim)

    def forward(self, history: torch.Tensor, history_mask: torch.Tensor) -> torch.Tensor:
        x = torch.cat([history.flatten(2), history_mask[..., None]], dim=-1)  # (B, K_h, 2T + 1)
        return self.net(x.flatten(1))


class KinematicsEncoder(nn.Module):
    """K: kinematics (B, 3) normalised -> (B, kinematics_dim)."""

    def __init__(self, config: PlannerConfig):
        super().__init__()
        self.net = mlp(3, 2 * config.kinematics_dim, config.kinematics_dim)

    def forward(self, kinematics: torch.Tensor) -> torch.Tensor:
        return self.net(kinematics)


class ConditionEncoder(nn.Module):
    """Concatenates the enabled encodings: normalised feature dict -> C (B, cond_dim)."""

    def __init__(self, config: PlannerConfig):
        super().__init__()
        self.scene = SceneEncoder(config) if config.use_scene else None
        self.history = HistoryEncoder(config) if config.use_history else None
        self.kinematics = KinematicsEncoder(config) if config.use_kinematics else None
        self.cond_dim = (
            config.scene_dim * config.use_scene
            + config.history_dim * config.use_history
            + config.kinematics_dim * config.use_kinematics
        )

    def forward(self, cond: dict[str, torch.Tensor]) -> torch.Tensor:
        parts = []
        if self.scene is not None:
            parts.append(self.scene(cond["agents"], cond["lane"], cond["lane_centerline"],
                                    cond["target_point"], cond["set_speed"]))
        if self.history is not None:
            parts.append(self.history(cond["history"], cond["history_mask"]))
        if self.kinematics is not None:
            parts.append(self.kinematics(cond["kinematics"]))
        if not parts:  # every condition off: an unconditional model
            batch = next(iter(cond.values())).shape[0]
            return torch.zeros(batch, 0)
        return torch.cat(parts, dim=-1)
