"""The fast traffic step (services/sim/traffic.py) against highway-env's own code.

Unit level: every neighbour query on crowded roads with ties, and every collision of vehicles
packed closer than their size, each against highway-env's :class:`Road` on the same state.
Episode level: the same vehicle states after every step, expert and FTS, on every scenario; and
a fast step that misses a neighbour is caught by the same comparison.
"""

from __future__ import annotations

import itertools
import numpy as np
import pytest
from highway_env.road.road import Road

from services.eval.closed_loop import run_episode
from services.sim import floats, idm, lanes, traffic
from services.sim.adapter import HighwaySim, _centreline
from services.sim.scenarios import SCENARIOS, get_scenario


def _lanes(road: Road) -> list[tuple]:
    return [(f, t, i) for f, tos in road.network.graph.items() for t, lanes in tos.items() for i in range(len(lanes))]


def _crowd(sim: HighwaySim, rng: np.random.Generator) -> None:
    """Put every vehicle at a random place near the ego, a third of them exactly on another's
    longitudinal coordinate (ties), with random headings and speeds."""
    road = sim.unwrapped.road
    ego = sim.ego_vehicle
    vehicles = road.vehicles
    for k, v in enumerate(vehicles):
        if k and rng.random() < 0.35:
            other = vehicles[rng.integers(k)]
            v.position[:] = other.position + np.array([0.0, rng.choice([0.0, 4.0, -4.0])])
        else:
            v.position[:] = ego.position + rng.uniform([-60.0, -6.0], [60.0, 16.0])
        v.heading = float(rng.normal(0.0, 0.2))
        v.speed = float(rng.uniform(-2.0, 30.0))
        v.lane_index = road.network.get_closest_lane_index(v.position, v.heading)
        v.lane = road.network.get_lane(v.lane_index)


@pytest.mark.parametrize("name", sorted(SCENARIOS))
def test_every_neighbour_query_equals_highway_env(name):
    rng = np.random.default_rng(7)
    sim = HighwaySim(name, 1000, render=False, reference_sim=True)
    try:
        sim.reset()
        road = sim.unwrapped.road
        lanes = _lanes(road)
        queries = 0
        for _ in range(6):
            _crowd(sim, rng)
            road._comdrive_phase = traffic._ActPhase(road)
            try:
                for vehicle in road.vehicles:
                    for lane_index in [None] + lanes:
                        want = Road.neighbour_vehicles(road, vehicle, lane_index)
                        got = traffic._neighbour_vehicles(road, vehicle, lane_index)
                        assert got[0] is want[0] and got[1] is want[1], (lane_index, vehicle)
                        queries += 1
            finally:
                road._comdrive_phase = None
        assert queries > 200
    finally:
        sim.close()


@pytest.mark.parametrize("min_entities", [0, 10**6], ids=["arrays", "scan"])
@pytest.mark.parametrize("name", ["highway-5-3.0", "merge", "roundabout"])
def test_collisions_in_a_packed_crowd_equal_highway_env(name, min_entities, monkeypatch):
    monkeypatch.setattr(traffic, "MIN_ENTITIES", min_entities)  # either pre-check on every road
    rng = np.random.default_rng(11)
    crashes = 0
    for trial in range(8):
        states = []
        crowd_seed = int(rng.integers(1 << 30))
        for reference in (True, False):
            sim = HighwaySim(name, 1000 + trial, render=False, reference_sim=reference)
            sim.reset()
            _crowd(sim, np.random.default_rng(crowd_seed))
            road = sim.unwrapped.road
            (Road.step if reference else traffic._step)(road, 0.1)
            states.append([(tuple(v.position), v.crashed, None if v.impact is None else tuple(v.impact))
                           for v in road.vehicles])
            sim.close()
        assert states[0] == states[1]
        crashes += sum(crashed for _, crashed, _ in states[0])
    assert crashes > 0, "the crowd should hold some collisions"


def _vehicle_states(sim: HighwaySim) -> list[tuple]:
    return [(tuple(v.position), v.speed, v.heading, v.lane_index, v.crashed) for v in sim.unwrapped.road.vehicles]


def _episode_states(scenario, seed: int, planner: str, reference: bool) -> list[list[tuple]]:
    """Every vehicle's state after every step of one episode."""
    states, sims = [], []
    run_episode(scenario, seed, planner, reference_sim=reference, on_sim=sims.append,
                on_step=lambda scene: states.append(_vehicle_states(sims[0])))
    return states


@pytest.mark.slow
@pytest.mark.parametrize("min_entities", [0, traffic.MIN_ENTITIES], ids=["shared", "default"])
@pytest.mark.parametrize("name", sorted(SCENARIOS))
@pytest.mark.parametrize("planner", ["expert", "fts"])
def test_episodes_equal_highway_env_step_for_step(name, planner, min_entities, monkeypatch):
    monkeypatch.setattr(traffic, "MIN_ENTITIES", min_entities)  # shared projections on the small roads too, or not
    scenario = get_scenario(name, duration=5.0)
    for seed in (1000, 1001):
        reference = _episode_states(scenario, seed, planner, reference=True)
        fast = _episode_states(scenario, seed, planner, reference=False)
        assert len(reference) > 10
        assert fast == reference, f"{name} {planner} seed {seed}"


def test_a_fast_step_that_misses_a_neighbour_is_caught(monkeypatch):
    """The comparison above can fail: a neighbour search that drops the farthest car on each lane
    changes the episode."""
    scenario = get_scenario("highway-4-2.0", duration=3.0)
    reference = _episode_states(scenario, 1000, "expert", reference=True)
    on = traffic._ActPhase.on

    def missing_one(self, lane):
        s_all, on_lane = on(self, lane)
        return s_all, on_lane[:-1]

    monkeypatch.setattr(traffic._ActPhase, "on", missing_one)
    assert _episode_states(scenario, 1000, "expert", reference=False) != reference


def test_the_environment_variable_selects_highway_envs_code(monkeypatch):
    monkeypatch.setenv(traffic.REFERENCE_ENV, "1")
    sim = HighwaySim("highway-4-2.0", 1000, render=False)
    sim.reset()
    assert sim.reference_sim and "step" not in vars(sim.unwrapped.road)
    sim.close()
    monkeypatch.delenv(traffic.REFERENCE_ENV)
    sim = HighwaySim("highway-4-2.0", 1000, render=False)
    sim.reset()
    assert not sim.reference_sim and "step" in vars(sim.unwrapped.road)
    sim.close()


@pytest.mark.parametrize("name", ["highway-4-2.0", "merge", "roundabout"])
def test_lane_samples_equal_lane_position(name):
    sim = HighwaySim(name, 1000, render=False)
    sim.reset()
    road = sim.unwrapped.road
    for index in _lanes(road):
        lane = road.network.get_lane(index)
        s = np.linspace(-13.7, lane.length + 3.3, 97)
        assert np.array_equal(_centreline(lane, s), np.array([lane.position(x, 0.0) for x in s]))
    sim.close()


@pytest.mark.parametrize("name", ["highway-4-2.0", "highway-5-3.0", "merge", "roundabout"])
def test_every_closest_lane_query_equals_highway_env(name):
    """The closest-lane search and the lane coordinates (straight, sine and circular lanes) give
    highway-env's for every position and heading: on and between lanes (exact ties halfway), past
    either end, headings wrapped several turns, a NaN coordinate."""
    sim, ref_sim = (HighwaySim(name, 1000, render=False, reference_sim=r) for r in (False, True))
    sim.reset()
    ref_sim.reset()
    network, ref_network = sim.unwrapped.road.network, ref_sim.unwrapped.road.network
    assert "get_closest_lane_index" in vars(network) and "get_closest_lane_index" not in vars(ref_network)
    fast, reference = network.get_closest_lane_index, ref_network.get_closest_lane_index
    lanes = [ref_network.get_lane(index) for index in _lanes(ref_sim.unwrapped.road)]
    fast_lanes = [network.get_lane(index) for index in _lanes(sim.unwrapped.road)]
    rng = np.random.default_rng(3)
    queries = []
    for _ in range(3000):
        lane = lanes[rng.integers(len(lanes))]
        s = rng.uniform(-50.0, lane.length + 50.0)
        r = rng.choice([rng.uniform(-8.0, 8.0), lane.width / 2.0, -lane.width / 2.0, 0.0])
        heading = rng.choice([rng.normal(0.0, 0.3), rng.uniform(-20.0, 20.0), np.pi, -np.pi, 0.0])
        queries.append((lane.position(s, r), float(heading)))
    queries += [(np.array([np.nan, 4.0]), 0.0), (np.array([10.0, 4.0]), float("nan")), (np.array([5.0, 2.0]), None)]
    ties = 0
    for position, heading in queries:
        assert fast(position, heading) == reference(position, heading), (position, heading)
        for lane, fast_lane in zip(lanes, fast_lanes):
            assert "local_coordinates" in vars(fast_lane)
            got, want = fast_lane.local_coordinates(position), lane.local_coordinates(position)
            assert np.array_equal(got, want, equal_nan=True) and list(map(type, got)) == list(map(type, want))
            assert fast_lane.heading_at(want[0]) == lane.heading_at(want[0]) or np.isnan(want[0])
        if heading is not None:
            d = sorted(lane.distance_with_heading(position, heading) for lane in lanes)
            ties += d[0] == d[1]
    assert ties > (100 if name.startswith("highway") else 10)  # the halfway points and zero headings did tie
    sim.close()
    ref_sim.close()


def test_a_closest_lane_search_that_answers_the_next_lane_is_caught(monkeypatch):
    """The episode comparison fails if the closest-lane search answers a neighbouring lane."""
    scenario = get_scenario("highway-4-2.0", duration=3.0)
    reference = _episode_states(scenario, 1000, "expert", reference=True)
    closest = lanes.ClosestLane.closest

    def off_by_a_lane(self, position, heading=None):
        index = closest(self, position, heading)
        return self.indexes[(self.indexes.index(index) + 1) % len(self.indexes)]

    monkeypatch.setattr(lanes.ClosestLane, "closest", off_by_a_lane)
    assert _episode_states(scenario, 1000, "expert", reference=False) != reference


def _action_of(vehicle) -> tuple:
    steering, acceleration = vehicle.action.get("steering"), vehicle.action.get("acceleration")
    return (steering, acceleration, type(steering), type(acceleration),
            getattr(vehicle, "target_lane_index", None), getattr(vehicle, "timer", None))


@pytest.mark.parametrize("name", ["highway-5-3.0", "merge", "roundabout"])
def test_idm_cars_act_and_move_as_highway_env(name):
    """Every IDM car's action (steering, acceleration with MOBIL's lane choice) and its bicycle step
    equal highway-env's own, in random crowds: backwards, stopped, off every lane."""
    rng = np.random.default_rng(5)
    compared = 0
    for trial in range(6):
        crowd_seed = int(rng.integers(1 << 30))
        runs = []
        for reference in (True, False):
            sim = HighwaySim(name, 1000 + trial, render=False, reference_sim=reference)
            sim.reset()
            _crowd(sim, np.random.default_rng(crowd_seed))
            road = sim.unwrapped.road
            for v in road.vehicles:
                v.timer = 0.95  # MOBIL decides on this step
            road.act()
            acted = [_action_of(v) for v in road.vehicles]
            road.step(0.1)
            runs.append((acted, [(tuple(v.position), v.heading, v.speed, v.lane_index, type(v.heading), type(v.speed))
                                 for v in road.vehicles],
                         [type(v).__name__ for v in road.vehicles]))
            sim.close()
        assert runs[0] == runs[1]
        compared += runs[0][2].count("IDMVehicle")
    assert compared > 20


def test_np_clip_of_one_number():
    values = [-0.0, 0.0, 0, -1, 1, 0.5, -0.5, float("nan"), 2.0, -2.0, np.float64(-0.0), np.float64(1.5)]
    checked = 0
    for x, low, high in itertools.product(values, repeat=3):
        if not low <= high:
            continue
        got, want = floats.clip(x, low, high), np.clip(x, low, high)
        assert type(got) is type(want), (x, low, high)
        assert np.array_equal(got, want, equal_nan=True) and np.signbit(got) == np.signbit(want), (x, low, high)
        checked += 1
    assert checked > 500


def test_an_idm_car_that_brakes_a_little_more_is_caught(monkeypatch):
    """The episode comparison fails if the float IDM differs from highway-env's in the last digits."""
    scenario = get_scenario("merge", duration=3.0)
    reference = _episode_states(scenario, 1000, "expert", reference=True)
    acceleration = idm._acceleration
    monkeypatch.setattr(idm, "_acceleration", lambda *args: acceleration(*args) * (1 + 1e-12))
    assert _episode_states(scenario, 1000, "expert", reference=False) != reference


def test_the_box_test_of_one_pair_is_the_vectorised_one():
    sim = HighwaySim("highway-5-3.0", 1000, render=False)
    sim.reset()
    rng = np.random.default_rng(2)
    gaps = []
    for _ in range(20):
        _crowd(sim, rng)
        entities = sim.unwrapped.road.vehicles
        pairs = np.array([(i, j) for i in range(len(entities)) for j in range(i + 1, len(entities))])
        vectorised = traffic._swept_gaps(entities, pairs, 0.1)
        one_by_one = [traffic._swept_gap(traffic._box(entities[i]), traffic._box(entities[j]), 0.1) for i, j in pairs]
        assert np.allclose(one_by_one, vectorised, rtol=0, atol=1e-9)
        gaps += one_by_one
    sim.close()
    assert min(gaps) < 0 < max(gaps)  # overlapping boxes and separated ones
