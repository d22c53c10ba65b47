import cv2
import numpy as np
import pytest

from services.common.contract.scene import Control
from services.sim.adapter import HighwaySim
from services.sim.scenarios import SCENARIOS, ScenarioError, get_scenario


def test_presets_exist_with_benchmark_settings():
    assert set(SCENARIOS) == {"highway-4-2.0", "highway-5-2.5", "highway-5-3.0", "merge", "roundabout",
                              "highway-commute"}
    cfg = get_scenario("highway-5-3.0").env_config()
    assert cfg["lanes_count"] == 5 and cfg["vehicles_density"] == 3.0
    assert cfg["duration"] == 30 and cfg["ego_spacing"] == 4 and cfg["policy_frequency"] == 10
    assert cfg["action"]["type"] == "ContinuousAction"


def test_unknown_scenario_and_bad_values_fail_with_one_line():
    with pytest.raises(ScenarioError, match="unknown scenario 'highway-9'.*valid: highway-4-2.0"):
        get_scenario("highway-9")
    with pytest.raises(ScenarioError, match="vehicles_density"):
        get_scenario("highway-4-2.0", vehicles_density=-1.0)
    with pytest.raises(ScenarioError, match="unknown scenario option 'colour'"):
        get_scenario("highway-4-2.0", colour=3)


@pytest.mark.parametrize("name", ["highway-4-2.0", "merge", "roundabout"])
def test_scene_extraction(name):
    sim = HighwaySim(name, seed=1000, render=False)
    scene = sim.reset()
    assert scene.dt_s == pytest.approx(0.1)
    assert scene.lanes and 0 <= scene.ego_lane < len(scene.lanes)
    assert scene.agents, "some traffic near the ego"
    # the target lies ahead of the ego
    heading = np.array([np.cos(scene.ego.heading_rad), np.sin(scene.ego.heading_rad)])
    to_target = np.array([scene.target_x_m - scene.ego.x_m, scene.target_y_m - scene.ego.y_m])
    assert heading @ to_target > 10.0
    assert scene.speed_min_mps < scene.speed_max_mps
    sim.close()


def test_control_is_applied_through_continuous_action():
    sim = HighwaySim("highway-4-2.0", seed=1000, render=False)
    scene = sim.reset()
    v0 = scene.ego.speed_mps
    for _ in range(5):
        scene = sim.step(Control(step=scene.step, accel_mps2=-3.0, steering_rad=0.0))
    assert scene.ego.speed_mps == pytest.approx(v0 - 1.5, abs=0.05)
    assert scene.ego.accel_mps2 == pytest.approx(-3.0, abs=0.05)
    assert np.allclose(sim.control_to_action(Control(0, 5.0, np.pi / 4)), [1.0, 1.0])
    sim.close()


def test_each_agent_reports_its_yaw_rate_over_the_last_step():
    sim = HighwaySim("merge", seed=1000, render=False)
    scene = sim.reset()
    assert all(a.yaw_rate_radps == 0.0 for a in scene.agents)  # nothing measured yet
    turned = 0
    for _ in range(40):
        before = {a.id: a.heading_rad for a in scene.agents}
        scene = sim.step(Control(step=scene.step, accel_mps2=0.0, steering_rad=0.0))
        for a in scene.agents:
            if a.id in before:
                assert a.yaw_rate_radps == pytest.approx((a.heading_rad - before[a.id]) / scene.dt_s, abs=1e-9)
                turned += abs(a.yaw_rate_radps) > 1e-3
    assert turned, "some car turned (the merge lane's cars join the road)"
    sim.close()


def test_expert_mode_drives_itself():
    sim = HighwaySim("highway-4-2.0", seed=1000, expert=True, render=False)
    scene = sim.reset()
    x0 = scene.ego.x_m
    for _ in range(20):
        scene = sim.step(None)
    assert scene.ego.x_m - x0 > 20.0
    sim.close()


def test_camera_frame_is_a_560_jpeg_with_content():
    sim = HighwaySim("highway-4-2.0", seed=1000, render=True)
    sim.reset()
    jpeg = sim.camera_jpeg()
    img = cv2.imdecode(np.frombuffer(jpeg, np.uint8), cv2.IMREAD_COLOR)
    assert img.shape == (560, 560, 3)
    assert img.reshape(-1, 3).std(axis=0).max() > 10, "not one flat colour"
    sim.close()
