"""Training-time corruption of the history H and kinematics K conditions (against copycat).

Why: in the expert data, history slot i is the expert's future logged ``HISTORY_OFFSETS_STEPS[i]``
steps earlier, time-shifted to now, so its first five waypoints ARE the label's first five. A
model trained on that learns to copy H (open-loop L2 0.47 m) and, in closed loop, where H is its
own previous selection, it copies its own mistakes: plans oscillate between braking to a stop and
full speed with the period of the history offsets. K's acceleration feeds the tracker's command
back the same way.

So each training sample sees a history that a planner could really have made: every slot is
bent by a random constant-acceleration error that grows with the time since the plan was made
(``δ = ½·a·τ²``, ``a`` drawn per slot along and across the heading), and slots are dropped at
random (mask 0, zeros), which also teaches the no-history mode the first cycles need. K's
acceleration and yaw rate get Gaussian noise. Speed is left exact: it is measured, not planned.

Recovery (lateral perturbation, as in ChauffeurNet): the expert always drives on the lane centre,
so a planner that has drifted half a metre off it is out of the data's distribution and keeps
drifting (in closed loop the candidates ran on towards the road edge until every one of them broke
the edge margin and a braking fallback was taken, again and again). A share of the samples is
therefore re-expressed as if the ego stood ``δ`` metres to the side (everything the planner sees
moves by -δ in its frame: agents, lane centreline, target point, history; the lane's lateral offset
and edge distances change by δ), and the label bends from the shifted start back onto the expert's
path over ``recovery_time_s`` (a smooth quintic blend). A shift that would leave the lane is not made.

``Augment()`` holds the defaults the shipped checkpoint was trained with; ``Augment.off()``
disables all of it (the original recipe). The recipe is recorded in the checkpoint's metrics.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping, Sequence

import torch

from services.planner.diffusion.features import (
    AGENT_PRESENT,
    HISTORY_OFFSETS_STEPS,
    LANE_FEATURES,
    SIM_STEP_S,
)

_LANE = {name: i for i, name in enumerate(LANE_FEATURES)}


@dataclasses.dataclass(frozen=True)
class Augment:
    """Per-sample corruption of H and K during training (see the module docstring)."""

    history_accel_lon_mps2: float = 0.8  # σ of the along-heading acceleration error of a slot
    history_accel_lat_mps2: float = 0.25  # σ of the across-heading acceleration error
    history_dropout: float = 0.3  # probability that a slot is dropped
    kinematics_accel_mps2: float = 0.5  # σ of the noise on K's acceleration
    kinematics_yaw_rate_radps: float = 0.02  # σ of the noise on K's yaw rate
    recovery_prob: float = 0.5  # share of the samples shifted sideways (recovery labels)
    recovery_offset_m: float = 0.5  # σ of the sideways shift δ (clipped at ±2.5 σ)
    recovery_time_s: float = 3.0  # the label is back on the expert's path after this
    # age of each slot's plan: the history offsets in seconds (0.5 s, 1.0 s)
    history_offsets_s: tuple[float, ...] = tuple(k * SIM_STEP_S for k in HISTORY_OFFSETS_STEPS)
    dt_s: float = 0.5

    def __post_init__(self) -> None:
        for f in dataclasses.fields(self):
            value = getattr(self, f.name)
            values = value if isinstance(value, tuple) else (value,)
            if any(not isinstance(v, (int, float)) or v < 0 for v in values):
                raise ValueError(f"augment {f.name} must be >= 0, got {value!r}")
        for name in ("history_dropout", "recovery_prob"):
            if not 0.0 <= getattr(self, name) <= 1.0:
                raise ValueError(f"augment {name} must be in [0, 1], got {getattr(self, name)}")
        if self.recovery_time_s <= 0:
            raise ValueError(f"augment recovery_time_s must be > 0, got {self.recovery_time_s}")

    @classmethod
    def off(cls) -> Augment:
        return cls(0.0, 0.0, 0.0, 0.0, 0.0, recovery_prob=0.0)

    @property
    def enabled(self) -> bool:
        return any((self.history_accel_lon_mps2, self.history_accel_lat_mps2, self.history_dropout,
                    self.kinematics_accel_mps2, self.kinematics_yaw_rate_radps,
                    self.recovery_prob * self.recovery_offset_m))

    def to_dict(self) -> dict:
        out = dataclasses.asdict(self)
        return {k: list(v) if isinstance(v, tuple) else v for k, v in out.items()}


def history_scaled(scale: float) -> Augment:
    """The default recipe with the history slots' acceleration errors multiplied by ``scale``."""
    if not isinstance(scale, (int, float)) or not 0.0 <= scale <= 10.0:
        raise ValueError(f"history noise scale must be in [0, 10], got {scale!r}")
    base = Augment()
    return dataclasses.replace(base, history_accel_lon_mps2=base.history_accel_lon_mps2 * scale,
                               history_accel_lat_mps2=base.history_accel_lat_mps2 * scale)


def _ages(offsets_s: Sequence[float], n_slots: int, horizon: int, dt_s: float) -> torch.Tensor:
    """(K_h, T): time since slot i's plan was made, at each of its (time-shifted) waypoints."""
    offsets = list(offsets_s)[:n_slots]
    offsets += [offsets[-1] if offsets else 0.0] * (n_slots - len(offsets))
    t = dt_s * torch.arange(1, horizon + 1, dtype=torch.float32)
    return torch.tensor(offsets, dtype=torch.float32)[:, None] + t[None, :]


def augment_batch(batch: Mapping[str, torch.Tensor], aug: Augment,
                  generator: torch.Generator | None = None) -> dict[str, torch.Tensor]:
    """A corrupted copy of a raw (un-normalised) batch; the inputs are not modified."""
    out = dict(batch)
    if not aug.enabled:
        return out
    hist, mask = batch["history"], batch["history_mask"]  # (B, K_h, T, 2), (B, K_h)
    b, k_h, horizon = hist.shape[:3]
    sigma = torch.tensor([aug.history_accel_lon_mps2, aug.history_accel_lat_mps2])
    accel = torch.randn((b, k_h, 1, 2), generator=generator) * sigma  # (B, K_h, 1, 2)
    tau = _ages(aug.history_offsets_s, k_h, horizon, aug.dt_s)[None, :, :, None]  # (1, K_h, T, 1)
    keep = (torch.rand((b, k_h), generator=generator) >= aug.history_dropout).float() * mask
    out["history"] = (hist + 0.5 * accel * tau**2) * keep[..., None, None]
    out["history_mask"] = keep
    kin = batch["kinematics"].clone()  # (B, 3): speed, accel, yaw rate
    noise = torch.randn((b, 2), generator=generator)
    kin[:, 1] += aug.kinematics_accel_mps2 * noise[:, 0]
    kin[:, 2] += aug.kinematics_yaw_rate_radps * noise[:, 1]
    out["kinematics"] = kin
    if aug.recovery_prob > 0 and aug.recovery_offset_m > 0:
        out.update(_recovery(out, aug, generator))
    return out


def _recovery(batch: Mapping[str, torch.Tensor], aug: Augment,
              generator: torch.Generator | None) -> dict[str, torch.Tensor]:
    """Shift a share of the samples sideways by δ and bend their labels back (module docstring)."""
    lane = batch["lane"]
    b = lane.shape[0]
    delta = (torch.randn(b, generator=generator) * aug.recovery_offset_m).clamp(
        -2.5 * aug.recovery_offset_m, 2.5 * aug.recovery_offset_m)
    chosen = torch.rand(b, generator=generator) < aug.recovery_prob
    has_lane = lane[:, _LANE["has_lane"]] > 0.5
    half = lane[:, _LANE["lane_width_m"]] / 2
    stays = (lane[:, _LANE["lateral_offset_m"]] + delta).abs() < half - 0.2  # still in its lane
    delta = torch.where(chosen & has_lane & stays, delta, torch.zeros_like(delta))  # (B,)
    d = delta[:, None]
    out: dict[str, torch.Tensor] = {}
    lane = lane.clone()
    lane[:, _LANE["lateral_offset_m"]] += delta
    lane[:, _LANE["dist_left_edge_m"]] += delta
    lane[:, _LANE["dist_right_edge_m"]] -= delta
    out["lane"] = lane
    agents = batch["agents"].clone()
    agents[..., 1] -= d * agents[..., AGENT_PRESENT]  # absent rows stay zero
    out["agents"] = agents
    for key in ("lane_centerline", "target_point"):
        x = batch[key].clone()
        x[..., 1] -= d.view((b,) + (1,) * (x.dim() - 2))
        out[key] = x
    hist = batch["history"].clone()
    hist[..., 1] -= d[:, :, None] * batch["history_mask"][..., None]
    out["history"] = hist
    target = batch["target"].clone()
    horizon = target.shape[1]
    tau = (aug.dt_s * torch.arange(1, horizon + 1, dtype=target.dtype) / aug.recovery_time_s).clamp(max=1.0)
    blend = 10 * tau**3 - 15 * tau**4 + 6 * tau**5  # 0 at the start, 1 once back on the path
    target[..., 1] -= d * blend[None, :]
    out["target"] = target
    return out
