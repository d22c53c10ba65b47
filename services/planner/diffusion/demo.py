"""A synthetic scene: a straight 4-lane highway with traffic around the ego (for tests and
examples; the benchmarks replay recorded scenes, ``services.bench.planner``)."""

from __future__ import annotations

import numpy as np

from services.common.contract.scene import AgentState, EgoState, LaneGeometry, SceneState


def demo_scene(n_agents: int = 10, n_lanes: int = 4, step: int = 0) -> SceneState:
    """A straight 4-lane highway with traffic around the ego (for benchmarks and examples)."""
    width = 4.0
    rng = np.random.default_rng(step)
    lanes = [
        LaneGeometry.from_points(id=f"0>1#{i}", points=[(x, i * width) for x in (0.0, 250.0, 500.0, 1000.0)],
                     width_m=width, speed_limit_mps=30.0)
        for i in range(n_lanes)
    ]
    ego = EgoState(x_m=200.0 + step, y_m=width + 0.3, heading_rad=0.02, speed_mps=25.0,
                   accel_mps2=0.2, yaw_rate_radps=0.01)
    agents = [
        AgentState(id=i, x_m=float(200 + rng.uniform(-60, 60)), y_m=float(width * rng.integers(0, n_lanes)),
                   heading_rad=0.0, speed_mps=float(rng.uniform(20, 30)), vx_mps=25.0, vy_mps=0.0)
        for i in range(n_agents)
    ]
    return SceneState(scenario="highway-v0", seed=0, episode_id="demo", step=step, sim_time_s=step * 0.1, dt_s=0.1,
                      ego=ego, agents=agents, lanes=lanes, ego_lane=1, target_x_m=600.0,
                      target_y_m=width, speed_min_mps=20.0, speed_max_mps=30.0, lane_index=1,
                      lane_count=n_lanes)
