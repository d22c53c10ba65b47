"""DiffusionProposer: shapes, determinism, history offsets, checkpoint errors (tiny checkpoint)."""

from __future__ import annotations

import msgspec
import numpy as np
import pytest
import torch

from services.planner import context
from services.planner import collision
from services.planner import diffusion_proposer as dp
from services.planner import fts
from services.planner import scorer
from services.planner.core import PlanningCycle, make_proposer
from services.common.contract.scene import AgentState
from services.planner.diffusion.demo import demo_scene
from services.planner.diffusion.checkpoint import CheckpointError
from services.planner.diffusion_proposer import DiffusionProposer
from tests.conftest import train_tiny_checkpoint

pytestmark = pytest.mark.usefixtures("one_torch_thread")


@pytest.fixture(scope="module")
def checkpoint(tmp_path_factory):
    prev = torch.get_num_threads()
    torch.set_num_threads(1)
    path = tmp_path_factory.mktemp("ckpt") / "tiny.pt"
    train_tiny_checkpoint(path)
    torch.set_num_threads(prev)
    return path


def scenes(n: int, seed: int = 0):
    """A short sequence of scenes of one episode (steps 0 … n-1, 10 Hz)."""
    return [msgspec.structs.replace(demo_scene(step=k), seed=seed) for k in range(n)]


def test_propose_shapes_dtype_and_modes(checkpoint):
    scene = demo_scene()
    for mode, n in (("ddim", 8), ("truncated", 3)):
        p = DiffusionProposer(checkpoint, n_anchors=n, mode=mode)
        plans = p.propose(scene, None)
        assert (p.escape_count, p.fallback_count) == (2, 3)
        assert plans.shape == (n + 5, 6, 2) and plans.dtype == np.float64
        assert np.all(np.isfinite(plans))
        bare = DiffusionProposer(checkpoint, n_anchors=n, mode=mode, safety_candidates=False)
        assert (bare.escape_count, bare.fallback_count) == (0, 0)
        assert np.array_equal(bare.propose(scene, None), plans[:n])  # same model candidates
        no_escapes = DiffusionProposer(checkpoint, n_anchors=n, mode=mode, escape_candidates=False)
        assert (no_escapes.escape_count, no_escapes.fallback_count) == (0, 3)
        assert np.array_equal(no_escapes.propose(scene, None), np.concatenate([plans[:n], plans[-3:]]))
    assert DiffusionProposer.name == "diffusion"


def test_fallback_members_brake_along_the_lane(checkpoint):
    scene = demo_scene()
    plans = DiffusionProposer(checkpoint).propose(scene, None)
    v = scene.ego.speed_mps
    assert len(plans) == 8 + 2 + 3
    for plan, decel in zip(plans[-3:], (1.5, 4.0, 8.0), strict=True):  # fts.SAFETY_PROFILES
        steps = np.linalg.norm(np.diff(np.vstack([[0.0, 0.0], plan]), axis=0), axis=1)
        t = 0.5 * np.arange(1, 7)
        v_mid = np.clip(v - decel * (t - 0.25), 0.0, None)  # mean speed over each 0.5 s
        assert steps == pytest.approx(v_mid * 0.5, abs=0.6)


def test_a_start_member_joins_the_own_candidates_near_standstill(checkpoint):
    """Nearly stopped with its lane open, the set gets a start member after the model's candidates
    (an own one); the escapes and fallbacks follow it, and an escape taken there is tracked as one."""
    scene = demo_scene(n_agents=0)
    stopped = msgspec.structs.replace(scene, ego=msgspec.structs.replace(scene.ego, speed_mps=0.4))
    p = DiffusionProposer(checkpoint)
    plans = p.propose(stopped, None)
    assert len(plans) == 8 + 1 + 2 + 3
    ctx = context.ScoringContext.from_scene(stopped)
    assert np.array_equal(plans[8], fts.start_members(ctx, 0.4, lane_width_m=4.0)[0])
    assert np.array_equal(plans[9:11], fts.propose_escapes(ctx, 0.4, lane_width_m=4.0))
    p.observe_selected(stopped, plans[9], index=9)
    assert p.escape_side == fts.ESCAPE_PROFILES[0][1]
    assert len(DiffusionProposer(checkpoint).propose(scene, None)) == 8 + 2 + 3  # at 25 m/s: none


@pytest.mark.parametrize("speed", [0.0, 4.0, 15.0])
def test_escape_members_change_lane_to_either_side_within_the_cars_reach(checkpoint, speed):
    scene = demo_scene()
    scene = msgspec.structs.replace(scene, ego=msgspec.structs.replace(scene.ego, speed_mps=speed))
    plans = DiffusionProposer(checkpoint).propose(scene, None)
    left, right = plans[-5], plans[-4]  # fts.ESCAPE_PROFILES, before the braking members
    assert left[-1, 1] < -0.5 and right[-1, 1] > 0.5  # moving towards the lane on each side
    assert np.all(np.diff(left[:, 0]) > 0) and np.all(np.diff(right[:, 0]) > 0)  # and forwards
    assert not collision.inside_turning_circle(plans[-5:-3]).any()  # no sideways slide at low speed
    assert [fts.escape_change_distance_m(v) for v in (0.0, 5.0, 20.0)] == [15.0, 15.0, 60.0]


def test_cycle_takes_an_escape_around_a_stopped_car_and_reports_it(checkpoint):
    """A car stands 55 m ahead in the ego's lane, the lanes beside it are free: whatever the
    (tiny) model proposes, the MOBIL-gated lane change is taken and reported as an escape."""
    scene = demo_scene(n_agents=0)
    ego = msgspec.structs.replace(scene.ego, speed_mps=15.0, y_m=4.0, heading_rad=0.0)
    stopped = AgentState(id=1, x_m=ego.x_m + 55.0, y_m=4.0, heading_rad=0.0, speed_mps=0.0, vx_mps=0.0, vy_mps=0.0)
    scene = msgspec.structs.replace(scene, ego=ego, agents=[stopped])
    result = PlanningCycle(DiffusionProposer(checkpoint)).run(scene)
    assert result.escape and not result.fallback and result.result.selected in (8, 9)
    plain = PlanningCycle(DiffusionProposer(checkpoint, escape_candidates=False)).run(scene)
    assert not plain.escape and len(plain.candidates) == 8 + 3


def test_an_escape_under_way_is_remembered_until_the_lane_changes(checkpoint):
    scene = demo_scene(n_agents=0)
    ego = msgspec.structs.replace(scene.ego, speed_mps=15.0, y_m=4.0, heading_rad=0.0)
    stopped = AgentState(id=1, x_m=ego.x_m + 55.0, y_m=4.0, heading_rad=0.0, speed_mps=0.0, vx_mps=0.0, vy_mps=0.0)
    scene = msgspec.structs.replace(scene, ego=ego, agents=[stopped])
    p = DiffusionProposer(checkpoint)
    cycle = PlanningCycle(p)
    result = cycle.run(scene)
    side = fts.ESCAPE_PROFILES[result.result.selected - 8][1]
    assert result.escape and p.escape_side == side
    later = msgspec.structs.replace(scene, step=1, sim_time_s=0.1)
    p.propose(later, None)
    assert p.escape_side == side  # still in its lane: under way
    p.observe_selected(later, np.zeros((6, 2)))  # something else was selected for a moment
    grace = msgspec.structs.replace(scene, step=dp.ESCAPE_GRACE_STEPS, sim_time_s=1.0)
    p.propose(grace, None)
    assert p.escape_side == side  # not taken for a few cycles: still under way
    p.observe_selected(grace, np.zeros((6, 2)))
    p.propose(msgspec.structs.replace(scene, step=dp.ESCAPE_GRACE_STEPS + 1, sim_time_s=1.1), None)
    assert p.escape_side == 0  # not taken for longer: given up
    p.reset()
    cycle.run(scene)
    arrived = msgspec.structs.replace(scene, step=2, sim_time_s=0.2, ego_lane=scene.ego_lane + side)
    p.propose(arrived, None)
    assert p.escape_side == 0
    cycle.run(scene)
    p.reset()
    assert p.escape_side == 0


def test_same_seed_same_candidates_different_seed_differs(checkpoint):
    seq = scenes(12)

    def run(seed: int) -> list[np.ndarray]:
        cycle = PlanningCycle(DiffusionProposer(checkpoint, seed=seed))
        cycle.reset()
        return [cycle.run(s).candidates for s in seq]

    a, b, c = run(0), run(0), run(1)
    assert all(np.array_equal(x, y) for x, y in zip(a, b))  # two processes in lockstep agree
    assert not np.allclose(a[0], c[0])
    # the noise depends on (seed, episode seed, step) only, not on the call history
    p = DiffusionProposer(checkpoint)
    assert np.array_equal(p.propose(seq[11], None), DiffusionProposer(checkpoint).propose(seq[11], None))
    assert dp.cycle_seed(0, 1, 2) != dp.cycle_seed(0, 2, 1)


def test_history_is_own_plans_from_5_and_10_steps_back(checkpoint, monkeypatch):
    p = DiffusionProposer(checkpoint, history_hold_steps=1)  # refreshed every cycle
    seq = scenes(13)
    seen: list[list] = []
    real = dp.featurize

    def spy(scene, history, spec):
        seen.append(list(history))
        return real(scene, history, spec)

    monkeypatch.setattr(dp, "featurize", spy)
    for s in seq:
        p.propose(s, None)
        p.observe_selected(s, np.full((6, 2), float(s.step)))  # plan k is all k
    hist = seen[12]  # the cycle at step 12 sees the plans of steps 7 and 2
    assert [float(h.points[0, 0]) for h in hist] == [7.0, 2.0]
    assert hist[0].pose == (seq[7].ego.x_m, seq[7].ego.y_m, seq[7].ego.heading_rad)
    assert hist[0].sim_time_s == pytest.approx(seq[7].sim_time_s)
    assert seen[7][0].points[0, 0] == 2.0 and seen[7][1] is None
    assert seen[4] == [None, None]

    # a skipped cycle: the latest plan up to 2 steps older fills the slot
    p.reset()
    for s in seq[:6]:
        p.observe_selected(s, np.full((6, 2), float(s.step)))
    later = msgspec.structs.replace(seq[12], step=13, sim_time_s=1.3)
    slots = p.history_for(later)  # wants 8 and 3: nothing within 2 steps of 8
    assert slots[0] is None and float(slots[1].points[0, 0]) == 3.0
    assert float(p.history_for(seq[11])[0].points[0, 0]) == 5.0  # wants 6, takes 5
    # steps going back within the episode keep the history; a new episode id forgets it
    # without being told
    p.propose(seq[0], None)
    assert float(p.history_for(seq[11])[0].points[0, 0]) == 5.0
    p.propose(msgspec.structs.replace(seq[0], episode_id="next"), None)
    assert p.history_for(seq[10]) == [None, None]


def test_history_slots_are_held_for_five_cycles(checkpoint):
    p = DiffusionProposer(checkpoint)
    assert p.history_hold_steps == dp.HISTORY_HOLD_STEPS == 5
    seq = scenes(22)
    held = {}
    for s in seq:
        held[s.step] = [None if h is None else float(h.points[0, 0]) for h in p.history_for(s)]
        p.observe_selected(s, np.full((6, 2), float(s.step)))  # plan k is all k
    # slot 1 holds the plan of the latest multiple of 5 at least 5 steps back, slot 2 of 10 back
    assert [held[k] for k in (4, 5, 9, 10, 14, 15, 19, 21)] == [
        [None, None], [0.0, None], [0.0, None], [5.0, 0.0], [5.0, 0.0], [10.0, 5.0], [10.0, 5.0], [15.0, 10.0]]
    # the held plan is the one made then, with that cycle's pose and time (featurize shifts it)
    slot = p.history_for(seq[21])[0]
    assert slot.pose == (seq[15].ego.x_m, seq[15].ego.y_m, seq[15].ego.heading_rad)
    assert slot.sim_time_s == pytest.approx(seq[15].sim_time_s)
    # nothing the slots can still need was pruned, nothing older kept
    assert min(p._plans) == 21 - 10 - 4 - dp.HISTORY_TOLERANCE_STEPS
    # a skipped cycle at the refresh step (real time): the latest plan up to 2 steps older holds instead
    del p._plans[15]
    assert float(p.history_for(seq[21])[0].points[0, 0]) == 14.0
    with pytest.raises(ValueError, match="history hold"):
        DiffusionProposer(checkpoint, history_hold_steps=0)


def test_reset_clears_history_and_replays_identically(checkpoint):
    seq = scenes(12)
    cycle = PlanningCycle(DiffusionProposer(checkpoint))
    first = [cycle.run(s).candidates for s in seq]
    cycle.reset()
    assert cycle.proposer.history_for(seq[11]) == [None, None]
    again = [cycle.run(s).candidates for s in seq]
    assert all(np.array_equal(x, y) for x, y in zip(first, again))


def test_make_proposer_and_average(checkpoint):
    proposer = make_proposer("diffusion-avg", dp.SamplingOptions(n_anchors=4, mode="truncated"), checkpoint=checkpoint)
    result = PlanningCycle(proposer, average_candidates=True).run(demo_scene())
    assert result.candidates.shape == (4, 6, 2)
    assert np.allclose(result.plan, result.candidates.mean(axis=0))


def test_missing_checkpoint_names_path_and_how_to_train(tmp_path, monkeypatch):
    missing = tmp_path / "nope.pt"
    with pytest.raises(CheckpointError) as err:
        DiffusionProposer(missing)
    msg = str(err.value)
    assert "\n" not in msg and str(missing) in msg and "comdrive train" in msg
    monkeypatch.setenv(dp.CHECKPOINT_ENV, str(tmp_path / "env.pt"))
    with pytest.raises(CheckpointError, match="env.pt"):
        DiffusionProposer()


def test_default_path_from_environment(checkpoint, monkeypatch):
    monkeypatch.setenv(dp.CHECKPOINT_ENV, str(checkpoint))
    assert dp.default_checkpoint_path() == checkpoint
    assert DiffusionProposer().checkpoint_path == str(checkpoint)
    monkeypatch.delenv(dp.CHECKPOINT_ENV)
    assert dp.default_checkpoint_path() == dp.DEFAULT_CHECKPOINT


def test_tampered_checkpoint_is_one_clear_error(checkpoint, tmp_path):
    payload = torch.load(checkpoint, weights_only=True)
    key = next(k for k, v in payload["model"].items() if v.is_floating_point() and v.numel())
    payload["model"][key].view(-1)[0] += 1.0
    bad = tmp_path / "tampered.pt"
    torch.save(payload, bad)
    with pytest.raises(CheckpointError) as err:
        DiffusionProposer(bad)
    msg = str(err.value)
    assert "\n" not in msg and str(bad) in msg and "modified" in msg

    junk = tmp_path / "junk.pt"
    junk.write_bytes(b"not a checkpoint")
    with pytest.raises(CheckpointError) as err:
        DiffusionProposer(junk)
    assert "\n" not in str(err.value) and str(junk) in str(err.value)


def test_bad_options(checkpoint):
    with pytest.raises(ValueError, match="sampler"):
        DiffusionProposer(checkpoint, mode="ddpm")
    with pytest.raises(ValueError, match="n_anchors"):
        DiffusionProposer(checkpoint, n_anchors=0)
    with pytest.raises(ValueError, match="noise scale"):
        DiffusionProposer(checkpoint, noise_scale=0.0)
    with pytest.raises(ValueError, match="noise scale"):
        DiffusionProposer(checkpoint, noise_scale=float("nan"))
    with pytest.raises(ValueError, match="per episode or per cycle"):
        DiffusionProposer(checkpoint, noise_per="step")


def test_start_noise_is_drawn_once_per_episode_unless_per_cycle(checkpoint):
    scene = demo_scene()
    later = msgspec.structs.replace(scene, step=scene.step + 7)  # the same scene 0.7 s later
    other_episode = msgspec.structs.replace(scene, seed=scene.seed + 1)
    episode = DiffusionProposer(checkpoint, safety_candidates=False)
    assert episode.noise_per == dp.DEFAULT_NOISE_PER == "episode"
    first = episode.propose(scene, None)
    np.testing.assert_array_equal(episode.propose(later, None), first)  # no history yet: same input
    assert not np.allclose(episode.propose(other_episode, None), first)
    cycle = DiffusionProposer(checkpoint, safety_candidates=False, noise_per="cycle")
    np.testing.assert_array_equal(cycle.propose(scene, None), first)  # step 0: the same draw
    assert not np.allclose(cycle.propose(later, None), first)


def test_noise_scale_narrows_the_candidates_and_the_eager_path_agrees(checkpoint):
    scene = demo_scene()
    spread = {}
    for scale in (1.0, 0.3):
        p = DiffusionProposer(checkpoint, noise_scale=scale, safety_candidates=False)
        plans = p.propose(scene, None)
        spread[scale] = float(np.linalg.norm(plans - plans.mean(axis=0), axis=-1).mean())
        ref = DiffusionProposer(checkpoint, noise_scale=scale, safety_candidates=False, reference=True)
        np.testing.assert_allclose(ref.propose(scene, None), plans, rtol=1e-4, atol=1e-3)
    assert 0.0 < spread[0.3] < 0.8 * spread[1.0]
    # the default is the trained prior's unit noise
    assert DiffusionProposer(checkpoint).noise_scale == dp.DEFAULT_NOISE_SCALE
