"""Conditional 1-D temporal U-Net, the denoiser ε_θ (after Diffusion Policy's ``conditional_unet1d``).

The network maps a noisy trajectory ``sample`` (B, T=6, 2), the diffusion step ``k`` and the
global condition C (B, cond_dim) to the predicted noise (B, 6, 2). Time runs along the
convolution axis, the two coordinates are the input channels.

Shape walk for ``down_dims=(c1, c2)`` (two levels: 6 → 3 → 6; a third level would halve 3 to 2
and the upsampled 4 would no longer match the skip of length 3)::

    (B, 2, 6) ─ down0: Res(2→c1), Res(c1→c1) ─ skip0 ─ Downsample ──▶ (B, c1, 3)
              ─ down1: Res(c1→c2), Res(c2→c2) ─ skip1 ───────────────▶ (B, c2, 3)
              ─ mid:   Res(c2→c2) ×2 ────────────────────────────────▶ (B, c2, 3)
              ─ up0:   cat skip1, Res(2·c2→c1), Res(c1→c1) ─ Upsample ▶ (B, c1, 6)
              ─ up1:   cat skip0, Res(2·c1→c1), Res(c1→c1) ───────────▶ (B, c1, 6)
              ─ final: Conv1dBlock(c1), Conv1d(c1→2) ─────────────────▶ (B, 2, 6)

FiLM (Perez et al.) in EVERY residual block: the block's ``cond_encoder`` maps
``[time embedding; C]`` to a per-channel scale AND bias applied after its first convolution.

``cond_encoder`` is ``Mish → Linear`` on the concatenation ``[e(k); C]``. Mish acts elementwise,
so the FiLM of a block splits exactly into a time part and a condition part::

    film(k, C) = W_t · Mish(e(k)) + W_c · Mish(C) + b

which the fast sampler exploits: the time parts of the (few, known) DDIM steps are tabulated once,
the condition part is computed once per planning cycle (see :meth:`ConditionalUnet1D.film_parts`).
"""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F
from torch import nn


class SinusoidalPosEmb(nn.Module):
    """Transformer-style sinusoidal embedding of the diffusion step: (B,) -> (B, dim)."""

    def __init__(self, dim: int):
        super().__init__()
        if dim % 2:
            raise ValueError(f"timestep embedding dim must be even, got {dim}")
        half = dim // 2
        freqs = torch.exp(torch.arange(half, dtype=torch.float32) * -(math.log(10000.0) / (half - 1)))
        self.register_buffer("freqs", freqs, persistent=False)

    def forward(self, timestep: torch.Tensor) -> torch.Tensor:
        arg = timestep.float()[:, None] * self.freqs[None, :]
        return torch.cat([arg.sin(), arg.cos()], dim=-1)


class Conv1dBlock(nn.Module):
    """Conv1d → GroupNorm → Mish, length preserved: (B, C_in, T) -> (B, C_out, T)."""

    def __init__(self, in_channels: int, out_channels: int, kernel_size: int, n_groups: int):
        super().__init__()
        self.conv = nn.Conv1d(in_channels, out_channels, kernel_size, padding=kernel_size // 2)
        self.norm = nn.GroupNorm(n_groups, out_channels)
        self.act = nn.Mish()

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.act(self.norm(self.conv(x)))


class ConditionalResidualBlock1D(nn.Module):
    """Two Conv1dBlocks with FiLM (scale and bias per channel) between them, plus a residual.

    ``film`` (B, 2·C_out) holds [scale; bias]; :meth:`forward` computes it from ``cond``.
    """

    def __init__(self, in_channels: int, out_channels: int, cond_dim: int,
                 kernel_size: int, n_groups: int):
        super().__init__()
        self.out_channels = out_channels
        self.block0 = Conv1dBlock(in_channels, out_channels, kernel_size, n_groups)
        self.block1 = Conv1dBlock(out_channels, out_channels, kernel_size, n_groups)
        # FiLM generator: Mish then Linear to per-channel scale and bias.
        self.cond_encoder = nn.Sequential(nn.Mish(), nn.Linear(cond_dim, 2 * out_channels))
        self.residual_conv = (
            nn.Conv1d(in_channels, out_channels, 1) if in_channels != out_channels else nn.Identity()
        )

    def forward(self, x: torch.Tensor, cond: torch.Tensor) -> torch.Tensor:
        return self.forward_film(x, self.cond_encoder(cond))

    def forward_film(self, x: torch.Tensor, film: torch.Tensor) -> torch.Tensor:
        """x (B, C_in, T), film (B, 2·C_out) -> (B, C_out, T)."""
        scale, bias = film.unsqueeze(-1).chunk(2, dim=1)  # each (B, C_out, 1)
        out = self.block0(x)
        out = torch.addcmul(bias, scale, out)
        out = self.block1(out)
        return out + self.residual_conv(x)


class ConditionalUnet1D(nn.Module):
    """ε_θ(sample, k, C): (B, T, 2), (B,) or scalar, (B, cond_dim) -> (B, T, 2).

    ``down_dims`` must have exactly two entries (two levels, 6 → 3 → 6).
    """

    def __init__(self, input_dim: int = 2, cond_dim: int = 256, down_dims: tuple[int, int] = (128, 256),
                 time_embed_dim: int = 128, kernel_size: int = 3, n_groups: int = 8):
        super().__init__()
        if len(down_dims) != 2:
            raise ValueError(
                f"down_dims must have two levels (6 → 3 → 6), got {tuple(down_dims)}: a third "
                "level on a 6-step horizon breaks the skip connections"
            )
        c1, c2 = down_dims
        for c in (c1, c2):
            if c % n_groups:
                raise ValueError(f"channels {c} not divisible by n_groups {n_groups}")
        self.input_dim = input_dim
        self.cond_dim = cond_dim
        self.time_embed_dim = time_embed_dim
        self.diffusion_step_encoder = nn.Sequential(
            SinusoidalPosEmb(time_embed_dim),
            nn.Linear(time_embed_dim, time_embed_dim * 4),
            nn.Mish(),
            nn.Linear(time_embed_dim * 4, time_embed_dim),
        )
        film_dim = time_embed_dim + cond_dim

        def res(cin: int, cout: int) -> ConditionalResidualBlock1D:
            return ConditionalResidualBlock1D(cin, cout, film_dim, kernel_size, n_groups)

        self.down = nn.ModuleList([
            nn.ModuleList([res(input_dim, c1), res(c1, c1)]),
            nn.ModuleList([res(c1, c2), res(c2, c2)]),
        ])
        self.downsample = nn.Conv1d(c1, c1, 3, stride=2, padding=1)  # 6 -> 3
        self.mid = nn.ModuleList([res(c2, c2), res(c2, c2)])
        self.up = nn.ModuleList([
            nn.ModuleList([res(2 * c2, c1), res(c1, c1)]),
            nn.ModuleList([res(2 * c1, c1), res(c1, c1)]),
        ])
        self.upsample = nn.ConvTranspose1d(c1, c1, 4, stride=2, padding=1)  # 3 -> 6
        self.final = nn.Sequential(Conv1dBlock(c1, c1, kernel_size, n_groups), nn.Conv1d(c1, input_dim, 1))

    # ------------------------------------------------------------------ structure
    def residual_blocks(self) -> list[ConditionalResidualBlock1D]:
        """All residual blocks in execution order (the order of FiLM lists)."""
        return [
            *self.down[0], *self.down[1], *self.mid, *self.up[0], *self.up[1],
        ]

    # ------------------------------------------------------------------ FiLM
    def film(self, timestep: torch.Tensor, global_cond: torch.Tensor) -> list[torch.Tensor]:
        """FiLM parameters per residual block, each (B, 2·C_block): the reference computation."""
        temb = self.diffusion_step_encoder(timestep)
        feat = torch.cat([temb, global_cond], dim=-1)
        return [blk.cond_encoder(feat) for blk in self.residual_blocks()]

    def film_parts(self, timesteps: torch.Tensor, global_cond: torch.Tensor
                   ) -> list[tuple[torch.Tensor, torch.Tensor]]:
        """Split FiLM: per block (time part (K, 2C) incl. bias, condition part (B, 2C)).

        ``film(k, C)[b] == time_part[k] + cond_part[b]`` exactly (up to float rounding).
        """
        temb = F.mish(self.diffusion_step_encoder(timesteps))  # (K, E)
        cond = F.mish(global_cond)  # (B, D)
        e = self.time_embed_dim
        parts = []
        for blk in self.residual_blocks():
            lin: nn.Linear = blk.cond_encoder[1]
            time_part = F.linear(temb, lin.weight[:, :e], lin.bias)
            cond_part = F.linear(cond, lin.weight[:, e:]) if cond.shape[-1] else time_part.new_zeros(
                (global_cond.shape[0], lin.out_features))
            parts.append((time_part, cond_part))
        return parts

    # ------------------------------------------------------------------ forward
    def forward(self, sample: torch.Tensor, timestep: torch.Tensor | int,
                global_cond: torch.Tensor) -> torch.Tensor:
        """sample (B, T, 2), timestep (B,) | scalar, global_cond (B, cond_dim) -> ε̂ (B, T, 2)."""
        if not torch.is_tensor(timestep):
            timestep = torch.tensor([timestep], dtype=torch.long, device=sample.device)
        if timestep.ndim == 0:
            timestep = timestep[None]
        timestep = timestep.expand(sample.shape[0])
        return self.forward_film(sample, self.film(timestep, global_cond))

    def forward_film(self, sample: torch.Tensor, films: list[torch.Tensor]) -> torch.Tensor:
        """The convolutional trunk with given FiLM parameters (list in ``residual_blocks`` order)."""
        x = sample.transpose(1, 2)  # (B, 2, T)
        f = iter(films)
        skips = []
        for level, blocks in enumerate(self.down):
            for blk in blocks:
                x = blk.forward_film(x, next(f))
            skips.append(x)
            if level == 0:
                x = self.downsample(x)  # (B, c1, 3)
        for blk in self.mid:
            x = blk.forward_film(x, next(f))
        for level, blocks in enumerate(self.up):
            x = torch.cat([x, skips.pop()], dim=1)
            for blk in blocks:
                x = blk.forward_film(x, next(f))
            if level == 0:
                x = self.upsample(x)  # (B, c1, 6)
        x = self.final(x)
        return x.transpose(1, 2)  # (B, T, 2)
