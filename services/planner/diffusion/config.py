"""``PlannerConfig``: every size and switch of the diffusion planner, read top to bottom.

A checkpoint stores :meth:`PlannerConfig.to_dict` (plain ints, floats, bools, strings and lists)
and rebuilds the config with :meth:`PlannerConfig.from_dict`, which checks every field's type.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from typing import Any

from services.planner.diffusion.features import FeatureSpec


class ConfigError(ValueError):
    """A planner configuration field is missing, unknown, of the wrong type or out of range."""


@dataclass(frozen=True)
class PlannerConfig:
    # --- trajectory (paper: 6 waypoints at 0.5 s … 3 s of (x, y), ego frame)
    horizon: int = 6
    dt_s: float = 0.5
    n_anchors: int = 8  # N_a candidates per cycle; also the number of k-means anchors

    # --- diffusion (DDPM training, DDIM inference)
    ddpm_steps: int = 100
    beta_schedule: str = "squaredcos_cap_v2"
    prediction_type: str = "epsilon"
    clip_sample: bool = True  # clip predicted x0 to [-1, 1] (targets are normalised to it)
    ddim_steps: int = 10
    # truncated mode (DiffusionDrive): k-means anchors noised to ``trunc_start_timestep``, then
    # ``truncated_steps`` DDIM steps evenly spaced down to clean (default 20 → 10 → clean).
    truncated_steps: int = 2
    trunc_start_timestep: int = 20

    # --- condition switches (ablations): a switched-off condition is not even encoded
    use_scene: bool = True  # Θ: agents + lane context + navigation target
    use_history: bool = True  # H: previous selected plans
    use_kinematics: bool = True  # K: (v, a, yaw rate)

    # --- features (must match the data: see features.FeatureSpec)
    n_agents: int = 12
    agent_radius_m: float = 80.0
    n_history: int = 2
    lane_lookahead_m: tuple[float, ...] = field(default=(5.0, 15.0, 30.0, 50.0, 80.0))
    lane_route: bool = True  # the centreline ahead follows the route past the lane's end

    # --- encoders
    agent_embed_dim: int = 64
    attn_heads: int = 4
    scene_dim: int = 128
    history_dim: int = 64
    kinematics_dim: int = 32

    # --- denoiser U-Net (two levels, 6 → 3 → 6)
    down_dims: tuple[int, ...] = field(default=(64, 128))
    kernel_size: int = 3
    n_groups: int = 8
    time_embed_dim: int = 128

    def __post_init__(self) -> None:
        def need(ok: bool, msg: str) -> None:
            if not ok:
                raise ConfigError(msg)

        need(self.horizon == 6, f"horizon must be 6 (two U-Net levels 6 → 3 → 6), got {self.horizon}")
        need(self.dt_s > 0, f"dt_s must be positive, got {self.dt_s}")
        need(self.n_anchors >= 1, f"n_anchors must be >= 1, got {self.n_anchors}")
        need(self.ddpm_steps >= 2, f"ddpm_steps must be >= 2, got {self.ddpm_steps}")
        need(self.prediction_type == "epsilon",
             f"prediction_type must be 'epsilon', got {self.prediction_type!r}")
        need(self.beta_schedule in ("squaredcos_cap_v2", "linear", "scaled_linear"),
             f"unknown beta_schedule {self.beta_schedule!r}")
        need(1 <= self.ddim_steps <= self.ddpm_steps and self.ddpm_steps % self.ddim_steps == 0,
             f"ddim_steps must divide ddpm_steps={self.ddpm_steps}, got {self.ddim_steps}")
        need(1 <= self.truncated_steps <= self.trunc_start_timestep < self.ddpm_steps,
             "need 1 <= truncated_steps <= trunc_start_timestep < ddpm_steps, got "
             f"{self.truncated_steps}, {self.trunc_start_timestep}, {self.ddpm_steps}")
        need(len(self.down_dims) == 2,
             f"down_dims must have two levels, got {tuple(self.down_dims)}")
        for c in self.down_dims:
            need(c > 0 and c % self.n_groups == 0,
                 f"down_dims channels {c} must be positive multiples of n_groups={self.n_groups}")
        need(self.agent_embed_dim % self.attn_heads == 0,
             f"agent_embed_dim {self.agent_embed_dim} not divisible by attn_heads {self.attn_heads}")
        need(self.kernel_size % 2 == 1, f"kernel_size must be odd, got {self.kernel_size}")
        need(self.time_embed_dim % 2 == 0, f"time_embed_dim must be even, got {self.time_embed_dim}")
        need(self.n_agents >= 1 and self.n_history >= 1 and len(self.lane_lookahead_m) >= 1,
             "n_agents, n_history and lane_lookahead_m must be non-empty")

    # ------------------------------------------------------------------ derived
    def feature_spec(self) -> FeatureSpec:
        """The feature sizes this planner expects (pass it to ``featurize``)."""
        return FeatureSpec(
            n_agents=self.n_agents, agent_radius_m=self.agent_radius_m, n_history=self.n_history,
            horizon=self.horizon, dt_s=self.dt_s, lane_lookahead_m=tuple(self.lane_lookahead_m),
            lane_route=self.lane_route,
        )

    def truncated_timesteps(self) -> list[int]:
        """Timesteps of the truncated mode, e.g. [20, 10] (then clean)."""
        start, n = self.trunc_start_timestep, self.truncated_steps
        return [round(start - i * start / n) for i in range(n)]

    # ------------------------------------------------------------------ plain dict
    def to_dict(self) -> dict[str, Any]:
        out = dataclasses.asdict(self)
        return {k: list(v) if isinstance(v, tuple) else v for k, v in out.items()}

    @classmethod
    def from_dict(cls, data: Any) -> PlannerConfig:
        """Rebuild from :meth:`to_dict`, checking names and types: one ``ConfigError`` line."""
        if not isinstance(data, dict):
            raise ConfigError(f"config must be a dict, got {type(data).__name__}")
        fields = {f.name: f for f in dataclasses.fields(cls)}
        unknown = sorted(set(data) - set(fields))
        if unknown:
            raise ConfigError(f"unknown config field(s): {', '.join(unknown)}")
        missing = sorted(set(fields) - set(data))
        if missing:
            raise ConfigError(f"missing config field(s): {', '.join(missing)}")
        kwargs: dict[str, Any] = {}
        defaults = cls()
        for name in fields:
            value, default = data[name], getattr(defaults, name)
            kwargs[name] = _coerce(name, value, default)
        return cls(**kwargs)


def _coerce(name: str, value: Any, default: Any) -> Any:
    def bad() -> ConfigError:
        return ConfigError(
            f"config field {name!r}: expected {type(default).__name__}, got {value!r}"
        )

    if isinstance(default, bool):
        if not isinstance(value, bool):
            raise bad()
        return value
    if isinstance(default, int):
        if isinstance(value, bool) or not isinstance(value, int):
            raise bad()
        return value
    if isinstance(default, float):
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise bad()
        return float(value)
    if isinstance(default, str):
        if not isinstance(value, str):
            raise bad()
        return value
    if isinstance(default, tuple):
        if not isinstance(value, (list, tuple)) or not value:
            raise bad()
        elem = default[0]
        return tuple(_coerce(f"{name}[{i}]", v, elem) for i, v in enumerate(value))
    raise bad()
