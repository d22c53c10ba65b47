"""Scenario presets by name (docs/design/evaluation.md, "Benchmark scenarios").

A preset is a highway-env environment id plus the config overrides that make it one of our
benchmark scenarios. Every preset runs at 10 Hz (policy) with continuous actions.
"""

from __future__ import annotations

import dataclasses
from typing import Any

POLICY_FREQUENCY_HZ = 10
SIMULATION_FREQUENCY_HZ = 10  # one integration step per policy step: the scene is exact at 10 Hz

#: Camera frame size sent to the style service (Llama 3.2 Vision tile: 560x560).
ACCEL_RANGE_MPS2 = (-8.0, 5.0)
CAMERA_SIZE_PX = 560
CAMERA_SCALING_PX_PER_M = 5.5


class ScenarioError(ValueError):
    """Unknown scenario name or bad config value; the message is one line."""


@dataclasses.dataclass(frozen=True)
class SlowZone:
    """A stretch of the road, from ``start_m`` to ``end_m`` ahead of the ego's start, where the
    traffic drives at ``speed_mps``, with a queue on every lane every ``spacing_m`` when the episode
    starts (:mod:`services.sim.zones`)."""

    start_m: float
    end_m: float
    speed_mps: float
    spacing_m: float


@dataclasses.dataclass(frozen=True)
class Scenario:
    """One benchmark scenario."""

    name: str
    env_id: str
    kind: str  # highway | merge | roundabout (used by the style prompt)
    overrides: dict[str, Any]
    speed_band_mps: tuple[float, float]  # (v_min, v_max) for the style speed cost
    destination: str | None = None  # route goal node, where the road has one
    zone: SlowZone | None = None  # a part of the road whose traffic differs (highway-commute)

    def env_config(self) -> dict[str, Any]:
        config: dict[str, Any] = {
            # emergency braking down to -8 m/s² (highway-env's default range stops at -5,
            # while its IDM traffic and expert brake without limit)
            "action": {"type": "ContinuousAction", "acceleration_range": list(ACCEL_RANGE_MPS2)},
            "observation": {"type": "Kinematics"},
            "policy_frequency": POLICY_FREQUENCY_HZ,
            "simulation_frequency": SIMULATION_FREQUENCY_HZ,
            "screen_width": CAMERA_SIZE_PX,
            "screen_height": CAMERA_SIZE_PX,
            "scaling": CAMERA_SCALING_PX_PER_M,
            "centering_position": [0.3, 0.5],
            "offroad_terminal": False,
            "other_vehicles_type": "highway_env.vehicle.behavior.IDMVehicle",
        }
        config.update(self.overrides)
        return config


def _highway(lanes: int, density: float) -> Scenario:
    return Scenario(
        name=f"highway-{lanes}-{density:.1f}",
        env_id="highway-v0",
        kind="highway",
        overrides={
            "lanes_count": lanes,
            "vehicles_density": density,
            "vehicles_count": 50,
            "duration": 30,
            "ego_spacing": 4,
        },
        speed_band_mps=(20.0, 30.0),
    )


SCENARIOS: dict[str, Scenario] = {
    s.name: s
    for s in (
        _highway(4, 2.0),
        _highway(5, 2.5),
        _highway(5, 3.0),
        # free road, a queue of slow cars on every lane, free road again: the right style changes
        # within the episode (docs/design/evaluation.md, "Changing traffic")
        Scenario(
            name="highway-commute",
            env_id="highway-v0",
            kind="highway",
            overrides={"lanes_count": 4, "vehicles_density": 1.0, "vehicles_count": 12, "duration": 45,
                       "ego_spacing": 4},
            speed_band_mps=(20.0, 30.0),
            zone=SlowZone(start_m=150.0, end_m=260.0, speed_mps=8.0, spacing_m=20.0),
        ),
        Scenario(
            name="merge",
            env_id="merge-v0",
            kind="merge",
            overrides={"duration": 20},
            speed_band_mps=(20.0, 30.0),
        ),
        Scenario(
            name="roundabout",
            env_id="roundabout-v0",
            kind="roundabout",
            overrides={"duration": 15},
            speed_band_mps=(6.0, 12.0),
            destination="nxs",
        ),
    )
}

#: What ``--scenario all`` runs (and expert data is collected on): the roads of one character each.
BENCHMARK_SCENARIOS: tuple[str, ...] = ("highway-4-2.0", "highway-5-2.5", "highway-5-3.0", "merge", "roundabout")
#: The roads whose traffic changes within an episode (a :class:`SlowZone`), run by name.
CHANGING_SCENARIOS: tuple[str, ...] = tuple(name for name, s in SCENARIOS.items() if s.zone is not None)

#: Validated config keys a user may override (name -> (type, minimum, maximum)).
TUNABLE: dict[str, tuple[type, float, float]] = {
    "vehicles_density": (float, 0.1, 10.0),
    "vehicles_count": (int, 0, 200),
    "duration": (float, 1.0, 3600.0),
    "lanes_count": (int, 1, 8),
    "ego_spacing": (float, 0.1, 20.0),
}


def get_scenario(name: str, **overrides: Any) -> Scenario:
    """Look up a preset; ``overrides`` (TUNABLE keys only) are validated and applied."""
    if name not in SCENARIOS:
        raise ScenarioError(
            f"unknown scenario {name!r}; valid: {', '.join(sorted(SCENARIOS))}"
        )
    scenario = SCENARIOS[name]
    if not overrides:
        return scenario
    merged = dict(scenario.overrides)
    for key, value in overrides.items():
        if key not in TUNABLE:
            raise ScenarioError(
                f"unknown scenario option {key!r}; valid: {', '.join(sorted(TUNABLE))}"
            )
        kind, low, high = TUNABLE[key]
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise ScenarioError(f"{key}={value!r} is not a number")
        if not low <= value <= high:  # before int(): int(inf) and int(nan) raise
            raise ScenarioError(f"{key}={value!r} out of range [{low}, {high}]")
        if kind is int and int(value) != value:
            raise ScenarioError(f"{key}={value!r} must be an integer")
        merged[key] = kind(value)
    return dataclasses.replace(scenario, overrides=merged)
