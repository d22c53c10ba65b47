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

``Augment()`` holds the defaults the shipped checkpoint was trained with; ``Augment.off()``
disables all of it (the original recipe). The recipe is recorded in the checkpoint's metrics.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping, Sequence

import torch

from services.planner.diffusion.features import HISTORY_OFFSETS_STEPS, SIM_STEP_S


@dataclasses.dataclass(frozen=True)
class Augment:
    """Per-sample corruption of H and K during training (see the module docstring)."""

    history_accel_lon_mps2: float = 0.8  # σ of the along-heading acceleration error of a slot
    history_accel_lat_mps2: float = 0.25  # σ of the across-heading acceleration error
    history_dropout: float = 0.3  # probability that a slot is dropped
    kinematics_accel_mps2: float = 0.5  # σ of the noise on K's acceleration
    kinematics_yaw_rate_radps: float = 0.02  # σ of the noise on K's yaw rate
    # age of each slot's plan: the history offsets in seconds (0.5 s, 1.0 s)
    history_offsets_s: tuple[float, ...] = tuple(k * SIM_STEP_S for k in HISTORY_OFFSETS_STEPS)
    dt_s: float = 0.5

    def __post_init__(self) -> None:
        for f in dataclasses.fields(self):
            value = getattr(self, f.name)
            values = value if isinstance(value, tuple) else (value,)
            if any(not isinstance(v, (int, float)) or v < 0 for v in values):
                raise ValueError(f"augment {f.name} must be >= 0, got {value!r}")
        if not 0.0 <= self.history_dropout <= 1.0:
            raise ValueError(f"augment history_dropout must be in [0, 1], got {self.history_dropout}")

    @classmethod
    def off(cls) -> Augment:
        return cls(0.0, 0.0, 0.0, 0.0, 0.0)

    @property
    def enabled(self) -> bool:
        return any((self.history_accel_lon_mps2, self.history_accel_lat_mps2, self.history_dropout,
                    self.kinematics_accel_mps2, self.kinematics_yaw_rate_radps))

    def to_dict(self) -> dict:
        out = dataclasses.asdict(self)
        return {k: list(v) if isinstance(v, tuple) else v for k, v in out.items()}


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
    return out
