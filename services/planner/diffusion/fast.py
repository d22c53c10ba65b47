"""Fast inference path: the same network and the same DDIM maths, without the per-step overheads.

What the eager reference (``DiffusionPlanner.predict_eager_reference``) does per DDIM step, and
what this module does instead:

* condition encoding Θ/H/K: re-encoded each step -> encoded ONCE per cycle, all anchors batched;
* FiLM: ``Linear(Mish([e(k); C]))`` in each of the 10 residual blocks each step -> the time part
  of every block for every (known) step is tabulated when the sampler is built; the condition
  part of all blocks is ONE matrix product per cycle (see ``ConditionalUnet1D.film_parts``);
* convolutions: on a 6-step horizon oneDNN's Conv1d costs about the same whatever the channel
  count, far more than its arithmetic (docs/design/diffusion.md, "What it costs"). The trunk is exported (:class:`GemmUnet`) to channels-last activation rows
  (B·T, C): each convolution is one row gather (im2col through precomputed indices, the padding
  taps reading a zero row kept at the end of every scratch buffer) and one ``addmm``; the
  ConvTranspose upsampler is one ``addmm`` on width-3 windows whose weights are read off the
  layer's dense operator; GroupNorm and Mish run on channels-last views; ops write into
  per-batch-size scratch buffers (``out=``) instead of allocating;
* the condition encoders (:class:`FastEncoder`): a dozen ``nn.Module`` calls, the normaliser's
  dict rebuild and the "nothing there" token's key/value projection every cycle -> the same maths
  as direct ATen calls on weight copies, the null token's key/value precomputed;
* the scheduler: diffusers' ``DDIMScheduler.step`` (Python, tensor indexing) -> a fused update
  with the step's four coefficients precomputed from the same ``alphas_cumprod``
  (:func:`ddim_coefficients`, :func:`ddim_update`; a test checks it against diffusers to 1e-5).

The exported weights are copies: ``DiffusionPlanner`` rebuilds its sampler whenever any parameter
or buffer changed (it keys its cache on the tensors' version counters).
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass

import torch
import torch.nn.functional as F
from torch import nn

from services.planner.diffusion.encoder import ConditionEncoder
from services.planner.diffusion.features import AGENT_PRESENT
from services.planner.diffusion.normalizer import COND_CLAMP, COND_STAT_KEYS, Normalizer
from services.planner.diffusion.unet import ConditionalResidualBlock1D, ConditionalUnet1D


# ----------------------------------------------------------------------------- DDIM maths
@dataclass(frozen=True)
class DDIMStep:
    """One deterministic (η = 0) DDIM step t -> t_prev (t_prev < 0: to the clean sample)."""

    timestep: int
    prev_timestep: int
    sqrt_beta_t: float  # √(1 − ᾱ_t)
    sqrt_alpha_t: float  # √ᾱ_t
    sqrt_alpha_prev: float  # √ᾱ_prev
    sqrt_beta_prev: float  # √(1 − ᾱ_prev)


def ddim_coefficients(alphas_cumprod: torch.Tensor, pairs: list[tuple[int, int]],
                      final_alpha_cumprod: float = 1.0) -> list[DDIMStep]:
    """Coefficients of each (t, t_prev) step, computed exactly as diffusers does (float32)."""
    final = torch.tensor(final_alpha_cumprod, dtype=alphas_cumprod.dtype)
    steps = []
    for t, t_prev in pairs:
        a_t = alphas_cumprod[t]
        a_prev = alphas_cumprod[t_prev] if t_prev >= 0 else final
        steps.append(DDIMStep(
            int(t), int(t_prev),
            float((1 - a_t) ** 0.5), float(a_t ** 0.5),
            float(a_prev ** 0.5), float((1 - a_prev) ** 0.5),
        ))
    return steps


def ddim_update(sample: torch.Tensor, eps: torch.Tensor, step: DDIMStep,
                clip_sample: bool = True) -> torch.Tensor:
    """x_{t_prev} from x_t and ε̂ (DDIM eq. 12, η = 0, ε-prediction, x0 clipped to [-1, 1])."""
    x0 = (sample - step.sqrt_beta_t * eps) / step.sqrt_alpha_t
    if clip_sample:
        x0 = x0.clamp(-1.0, 1.0)
    return torch.add(x0 * step.sqrt_alpha_prev, eps, alpha=step.sqrt_beta_prev)


# ----------------------------------------------------------------------------- GEMM export
def dense_operator(conv: nn.Conv1d | nn.ConvTranspose1d, length: int
                   ) -> tuple[torch.Tensor, torch.Tensor, int]:
    """The linear map a 1-D (transposed) convolution is on inputs of ``length`` steps.

    Returns (M (C_in·L, C_out·L_out), b (C_out·L_out,), L_out), channel-major, such that
    ``x.flatten(1) @ M + b == conv(x).flatten(1)`` for x (B, C_in, L).
    """
    cin = conv.in_channels
    basis = torch.eye(cin * length, dtype=torch.float64).view(cin * length, cin, length)
    w = conv.weight.detach().double()
    if isinstance(conv, nn.ConvTranspose1d):
        y = F.conv_transpose1d(basis, w, None, conv.stride, conv.padding, conv.output_padding)
    else:
        y = F.conv1d(basis, w, None, conv.stride, conv.padding)
    l_out = y.shape[-1]
    m = y.reshape(cin * length, -1)
    bias = conv.bias.detach().double().repeat_interleave(l_out)
    return m.float().contiguous(), bias.float().contiguous(), l_out


def _im2col_index(n: int, length: int, k: int, stride: int) -> tuple[torch.Tensor, int]:
    """Row indices gathering the (tap-major) convolution windows of n·L activation rows.

    A padding tap points at row n·L: the zero row every :class:`_Workspace` buffer ends with.
    """
    pad = k // 2
    l_out = (length + 2 * pad - k) // stride + 1
    idx = []
    for i in range(n):
        for o in range(l_out):
            for j in range(k):
                pos = o * stride + j - pad
                idx.append(i * length + pos if 0 <= pos < length else n * length)
    return torch.tensor(idx, dtype=torch.long), l_out


class _Workspace:
    """Per-batch-size scratch buffers: activation rows (n·L, C) followed by one zero row.

    Ops write their output straight into a buffer (``out=``), so a convolution's im2col is a
    single ``index_select`` of that buffer (no padding copy). Each call site owns its buffer;
    the sampler is therefore not re-entrant (one planner, one thread).
    """

    def __init__(self) -> None:
        self.buffers: dict[tuple, torch.Tensor] = {}
        self.indices: dict[tuple, tuple[torch.Tensor, int]] = {}

    def rows(self, site: object, n: int, length: int, c: int) -> torch.Tensor:
        key = (id(site), n, length, c)
        buf = self.buffers.get(key)
        if buf is None:
            buf = self.buffers[key] = torch.zeros(n * length + 1, c)
        return buf

    def im2col(self, rows: torch.Tensor, n: int, length: int, k: int, stride: int = 1) -> torch.Tensor:
        """rows (n·L + 1, C) with a zero last row -> windows (n·L_out, k·C)."""
        key = (n, length, k, stride)
        if key not in self.indices:
            self.indices[key] = _im2col_index(n, length, k, stride)
        idx, l_out = self.indices[key]
        return rows.index_select(0, idx).view(n * l_out, -1)


_mish = torch._C._nn.mish  # F.mish without its Python wrapper


def _gemm_weight(conv: nn.Conv1d) -> tuple[torch.Tensor, torch.Tensor]:
    """Conv1d weight (O, C, k) -> (k·C, O) for tap-major windows, and its bias."""
    o, c, k = conv.weight.shape
    w = conv.weight.detach().permute(2, 1, 0).reshape(k * c, o)
    return w.contiguous().clone(), conv.bias.detach().clone()


class _NormMish:
    """GroupNorm + Mish on (n·L, C) rows, in channels-last layout (no copies): -> (n, L, C)."""

    def __init__(self, norm: nn.GroupNorm):
        self.groups, self.eps = norm.num_groups, norm.eps
        self.weight, self.bias = norm.weight.detach().clone(), norm.bias.detach().clone()
        self.c = norm.num_channels

    def __call__(self, h: torch.Tensor, n: int, length: int) -> torch.Tensor:
        # (n, L, 1, C) permuted to (n, C, L, 1) is a channels_last tensor: GroupNorm keeps it so
        h4 = h.view(n, length, 1, self.c).permute(0, 3, 1, 2)
        # the ATen ops directly: F.group_norm's Python-side checks cost as much as the op itself
        h4 = _mish(torch.group_norm(h4, self.groups, self.weight, self.bias, self.eps, False))
        return h4.permute(0, 2, 3, 1).view(n, length, self.c)


class _ResBlock:
    """ConditionalResidualBlock1D on workspace rows (n·L + 1, C_in) -> rows (n·L + 1, C).

    FiLM scale/bias are (n, 1, C).
    """

    def __init__(self, block: ConditionalResidualBlock1D, ws: _Workspace):
        self.ws = ws
        self.c = block.out_channels
        self.k = block.block0.conv.kernel_size[0]
        self.w0, self.b0 = _gemm_weight(block.block0.conv)
        self.has_res = isinstance(block.residual_conv, nn.Conv1d)
        if self.has_res:  # 1x1 residual conv: its own (small) GEMM on the rows themselves
            self.wr = block.residual_conv.weight.detach()[:, :, 0].t().contiguous().clone()
            self.br = block.residual_conv.bias.detach().clone()
        self.w1, self.b1 = _gemm_weight(block.block1.conv)
        self.norm0, self.norm1 = _NormMish(block.block0.norm), _NormMish(block.block1.norm)
        self.film_site, self.out_site = object(), object()

    def __call__(self, rows: torch.Tensor, n: int, length: int,
                 scale: torch.Tensor, bias: torch.Tensor) -> torch.Tensor:
        ws, c, nl = self.ws, self.c, n * length
        x = rows[:nl]
        h = torch.addmm(self.b0, ws.im2col(rows, n, length, self.k), self.w0)  # (n·L, C)
        res = torch.addmm(self.br, x, self.wr) if self.has_res else x
        filmed = ws.rows(self.film_site, n, length, c)
        torch.addcmul(bias, scale, self.norm0(h, n, length), out=filmed[:nl].view(n, length, c))
        h = torch.addmm(self.b1, ws.im2col(filmed, n, length, self.k), self.w1)
        out = ws.rows(self.out_site, n, length, c)
        torch.add(self.norm1(h, n, length).view(nl, c), res, out=out[:nl])
        return out


class GemmUnet:
    """Inference-only export of a :class:`ConditionalUnet1D` trunk (horizon 6 → 3 → 6).

    Activations are channels-last rows (n·T, C); every convolution is one ``addmm`` on its
    im2col windows (a row gather); GroupNorm/Mish run on channels-last views. Call with a
    sample (n, T, 2) and the FiLM (scale, bias) of every residual block, each (n, 1, C);
    returns ε̂ (n, T, 2) (a fresh tensor).
    """

    def __init__(self, unet: ConditionalUnet1D, horizon: int):
        self.horizon, self.half = horizon, (horizon + 1) // 2
        self.ws = ws = _Workspace()
        self.blocks = [_ResBlock(b, ws) for b in unet.residual_blocks()]
        self.c1 = unet.downsample.out_channels
        self.c2 = self.blocks[3].c
        self.down_w, self.down_b = _gemm_weight(unet.downsample)
        # transposed conv (k 4, stride 2, pad 1): outputs 2m and 2m+1 depend on inputs m-1, m, m+1,
        # so one GEMM on width-3 windows gives both; read its weights off the dense operator.
        up = unet.upsample
        m, _, up_len = dense_operator(up, self.half)
        if up_len != horizon or up.kernel_size[0] != 4 or up.stride[0] != 2:
            raise ValueError(f"unexpected upsampling layer {up} for horizon {horizon}")
        ci, co = up.in_channels, up.out_channels
        m4 = m.view(ci, self.half, co, horizon)[:, :3, :, 2:4]  # window around m = 1
        self.up_w = m4.permute(1, 0, 3, 2).reshape(3 * ci, 2 * co).contiguous()
        self.up_b = up.bias.detach().repeat(2)
        final_block = unet.final[0]
        self.final_k = final_block.conv.kernel_size[0]
        self.final_w, self.final_b = _gemm_weight(final_block.conv)
        self.final_norm = _NormMish(final_block.norm)
        self.out_w = unet.final[1].weight.detach()[:, :, 0].t().contiguous().clone()
        self.out_b = unet.final[1].bias.detach().clone()
        self.sites = [object() for _ in range(4)]  # input, downsampled, two concatenations

    def __call__(self, x: torch.Tensor, films: list[tuple[torch.Tensor, torch.Tensor]]) -> torch.Tensor:
        ws, blk = self.ws, self.blocks
        n, t, h = x.shape[0], self.horizon, self.half
        c1, c2 = self.c1, self.c2
        rows = ws.rows(self.sites[0], n, t, x.shape[-1])
        rows[: n * t].copy_(x.reshape(n * t, -1))
        x = blk[0](rows, n, t, *films[0])
        skip0 = x = blk[1](x, n, t, *films[1])
        down = ws.rows(self.sites[1], n, h, c1)  # 6 -> 3
        torch.addmm(self.down_b, ws.im2col(x, n, t, 3, stride=2), self.down_w, out=down[: n * h])
        x = blk[2](down, n, h, *films[2])
        skip1 = x = blk[3](x, n, h, *films[3])
        x = blk[4](x, n, h, *films[4])
        x = blk[5](x, n, h, *films[5])
        cat = ws.rows(self.sites[2], n, h, 2 * c2)
        torch.cat([x[: n * h], skip1[: n * h]], dim=-1, out=cat[: n * h])
        x = blk[6](cat, n, h, *films[6])
        x = blk[7](x, n, h, *films[7])
        up = torch.addmm(self.up_b, ws.im2col(x, n, h, 3), self.up_w)  # 3 -> 6: (n·3, 2·c1)
        cat = ws.rows(self.sites[3], n, t, 2 * c1)
        torch.cat([up.view(n * t, c1), skip0[: n * t]], dim=-1, out=cat[: n * t])
        x = blk[8](cat, n, t, *films[8])
        x = blk[9](x, n, t, *films[9])
        x = torch.addmm(self.final_b, ws.im2col(x, n, t, self.final_k), self.final_w)
        x = self.final_norm(x, n, t)
        return torch.addmm(self.out_b, x.view(n * t, -1), self.out_w).view(n, t, -1)


# ----------------------------------------------------------------------------- encoder
_linear = torch._C._nn.linear  # F.linear without its Python wrapper


def _copy(t: torch.Tensor) -> torch.Tensor:
    return t.detach().clone()


def _mlp_weights(seq: nn.Sequential) -> tuple[torch.Tensor, ...]:
    """``encoder.mlp`` (Linear, Mish, Linear) -> its four tensors."""
    first, last = seq[0], seq[2]
    return _copy(first.weight), _copy(first.bias), _copy(last.weight), _copy(last.bias)


def _mlp(x: torch.Tensor, w: tuple[torch.Tensor, ...]) -> torch.Tensor:
    return _linear(_mish(_linear(x, w[0], w[1])), w[2], w[3])


class FastEncoder:
    """Inference-only export of ``Normalizer.normalize_conditions`` + :class:`ConditionEncoder`.

    Call with the batched raw feature tensors (``DiffusionPlanner.as_batch``); returns C (B, D),
    equal to ``DiffusionPlanner.encode`` (a test checks it). The normalisation and every layer are
    the same operations in the same order; the "nothing there" token's key/value projection, a
    constant, is computed once here.
    """

    def __init__(self, encoder: ConditionEncoder, normalizer: Normalizer):
        self.stats = {key: (_copy(getattr(normalizer, f"{key}_mean")), _copy(getattr(normalizer, f"{key}_std")))
                      for key in COND_STAT_KEYS}
        self.target_min = _copy(normalizer.target_min)
        self.target_span = _copy(normalizer.target_max - normalizer.target_min)
        scene = encoder.scene
        self.use_scene = scene is not None
        if scene is not None:
            self.heads = scene.heads
            self.agent = _mlp_weights(scene.agent_mlp)
            self.context = _mlp_weights(scene.context_mlp)
            self.out = _mlp_weights(scene.out)
            self.query = (_copy(scene.query.weight), _copy(scene.query.bias))
            self.key_value = (_copy(scene.key_value.weight), _copy(scene.key_value.bias))
            self.null_kv = _linear(_copy(scene.null_token), *self.key_value)  # (1, 1, 2d)
        self.history = None if encoder.history is None else _mlp_weights(encoder.history.net)
        self.kinematics = None if encoder.kinematics is None else _mlp_weights(encoder.kinematics.net)

    def _normalized(self, cond: Mapping[str, torch.Tensor], key: str) -> torch.Tensor:
        mean, std = self.stats[key]
        return ((cond[key] - mean) / std).clamp_(-COND_CLAMP, COND_CLAMP)

    def _scene(self, cond: Mapping[str, torch.Tensor]) -> torch.Tensor:
        agents = cond["agents"]
        b = agents.shape[0]
        present_f = agents[..., AGENT_PRESENT:AGENT_PRESENT + 1]
        present = present_f[..., 0] > 0.5  # (B, N)
        mean, std = self.stats["agents"]
        feats = ((agents[..., :AGENT_PRESENT] - mean) / std).clamp_(-COND_CLAMP, COND_CLAMP).mul_(present_f)
        tokens = _mlp(feats, self.agent)  # (B, N, d)
        ctx = _mlp(torch.cat([self._normalized(cond, "lane"), self._normalized(cond, "lane_centerline").flatten(1),
                              self._normalized(cond, "target_point"), self._normalized(cond, "set_speed")],
                             dim=-1), self.context)
        kv = torch.cat([self.null_kv.expand(b, -1, -1), _linear(tokens, *self.key_value)], dim=1)
        k, v = kv.chunk(2, dim=-1)
        q = _linear(ctx, *self.query)[:, None]
        valid = torch.cat([present.new_ones(b, 1), present], dim=1)
        h = self.heads
        pooled = F.scaled_dot_product_attention(
            q.unflatten(-1, (h, -1)).transpose(1, 2), k.unflatten(-1, (h, -1)).transpose(1, 2),
            v.unflatten(-1, (h, -1)).transpose(1, 2), attn_mask=valid[:, None, None, :])
        pooled = pooled.transpose(1, 2).flatten(2)[:, 0]
        maxed = tokens.masked_fill(~present[..., None], torch.finfo(tokens.dtype).min).amax(dim=1)
        maxed = torch.where(present.any(dim=1, keepdim=True), maxed, torch.zeros_like(maxed))
        return _mlp(torch.cat([pooled, maxed, ctx], dim=-1), self.out)

    def __call__(self, cond: Mapping[str, torch.Tensor]) -> torch.Tensor:
        parts = []
        if self.use_scene:
            parts.append(self._scene(cond))
        if self.history is not None:
            mask = cond["history_mask"]
            hist = ((cond["history"] - self.target_min) / self.target_span * 2 - 1).clamp_(
                -COND_CLAMP, COND_CLAMP).mul_(mask[..., None, None])
            x = torch.cat([hist.flatten(2), mask[..., None]], dim=-1)
            parts.append(_mlp(x.flatten(1), self.history))
        if self.kinematics is not None:
            parts.append(_mlp(self._normalized(cond, "kinematics"), self.kinematics))
        if not parts:
            return torch.zeros(cond["agents"].shape[0], 0)
        return torch.cat(parts, dim=-1) if len(parts) > 1 else parts[0]


# ----------------------------------------------------------------------------- sampler
class FastSampler:
    """DDIM over a fixed list of steps with tabulated FiLM time parts and the GEMM trunk."""

    def __init__(self, unet: ConditionalUnet1D, steps: list[DDIMStep], horizon: int,
                 clip_sample: bool = True):
        self.steps = steps
        self.clip_sample = clip_sample
        self.horizon = horizon
        self.trunk = GemmUnet(unet, horizon)
        blocks = unet.residual_blocks()
        e = unet.time_embed_dim
        timesteps = torch.tensor([s.timestep for s in steps], dtype=torch.long)
        temb = F.mish(unet.diffusion_step_encoder(timesteps))  # (K, E)
        lins = [b.cond_encoder[1] for b in blocks]
        # time part of every block's FiLM, all blocks side by side: (K, Σ 2·C_b)
        self.time_film = torch.cat([F.linear(temb, lin.weight[:, :e], lin.bias) for lin in lins], dim=-1)
        # condition part: one product per cycle with (D, Σ 2·C_b)
        self.cond_weight = torch.cat([lin.weight[:, e:] for lin in lins], dim=0).t().contiguous()
        self.split_sizes = [c for b in blocks for c in (b.out_channels, b.out_channels)]

    def __call__(self, cond: torch.Tensor, sample: torch.Tensor) -> torch.Tensor:
        """cond (B, D) global condition per scene, sample (B·N, T, 2) normalised noisy starts, N
        per scene (consecutive rows) -> x0 (B·N, T, 2)."""
        n = sample.shape[0]
        if n % max(cond.shape[0], 1):
            raise ValueError(f"{n} samples do not split evenly over {cond.shape[0]} conditions")
        if cond.shape[-1]:
            film = torch.mm(F.mish(cond), self.cond_weight)  # (B, Σ 2C): once per scene, not per sample
            film = film.repeat_interleave(n // cond.shape[0], dim=0)  # (B·N, Σ 2C)
            film = film.unsqueeze(0) + self.time_film.unsqueeze(1)  # (K, B·N, Σ 2C)
        else:
            film = self.time_film.unsqueeze(1).expand(-1, n, -1)
        parts = [p.unsqueeze(-2).unbind(0) for p in film.split(self.split_sizes, dim=-1)]  # (B, 1, C)
        x = sample
        for k, step in enumerate(self.steps):
            films = [(parts[2 * i][k], parts[2 * i + 1][k]) for i in range(len(parts) // 2)]
            eps = self.trunk(x, films)
            x = ddim_update(x, eps, step, self.clip_sample)
        return x
