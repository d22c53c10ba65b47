"""Exponential moving average of the weights (Diffusion Policy's ``EMAModel`` schedule).

decay(step) = clamp(1 − (1 + step / inv_gamma) ** −power, min_decay, max_decay): short runs
average over few steps (decay 0.97 at step 100), long runs approach ``max_decay`` (0.994 at
step 1000 with power 0.75). Buffers (normaliser, anchors) are copied, not averaged.
"""

from __future__ import annotations

import copy

import torch
from torch import nn


class EMA:
    def __init__(self, model: nn.Module, power: float = 0.75, inv_gamma: float = 1.0,
                 min_decay: float = 0.0, max_decay: float = 0.9999):
        self.averaged = copy.deepcopy(model).eval().requires_grad_(False)
        self.power, self.inv_gamma = power, inv_gamma
        self.min_decay, self.max_decay = min_decay, max_decay
        self.step = 0

    def decay(self, step: int) -> float:
        value = 1 - (1 + step / self.inv_gamma) ** -self.power
        return max(self.min_decay, min(value, self.max_decay))

    @torch.no_grad()
    def update(self, model: nn.Module) -> None:
        """Fold the current weights of ``model`` (same architecture) into the average."""
        weight = 1 - self.decay(self.step)
        ema_params = list(self.averaged.parameters())
        params = [p.detach() for p in model.parameters()]
        torch._foreach_lerp_(ema_params, params, weight)  # ema += weight · (p − ema)
        for ema_b, b in zip(self.averaged.buffers(), model.buffers()):
            ema_b.copy_(b)
        self.step += 1
