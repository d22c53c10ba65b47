"""Training-time corruption of H and K and the recovery shift (services/planner/diffusion/augment.py)."""

from __future__ import annotations

import pytest
import torch

from services.planner.diffusion.augment import Augment, augment_batch


def batch(b: int = 4000, lateral_m: float = 0.0, lane_width_m: float = 4.0) -> dict[str, torch.Tensor]:
    """Ego on lane 1 of 3 (``lateral_m`` off its centre), one agent 30 m ahead in lane 2, straight
    plans at 20 m/s."""
    t = 0.5 * torch.arange(1, 7, dtype=torch.float32)
    plan = torch.stack([20.0 * t, torch.zeros_like(t)], dim=-1)  # (6, 2) straight at 20 m/s
    agents = torch.zeros(b, 12, 9)
    agents[:, 0, :2] = torch.tensor([30.0, lane_width_m - lateral_m])
    agents[:, 0, 4], agents[:, 0, 6], agents[:, 0, 7], agents[:, 0, 8] = 1.0, 5.0, 2.0, 1.0
    w = lane_width_m
    lane = torch.tensor([1.0, lateral_m, 1.0, 3.0, 1.5 * w + lateral_m, 1.5 * w - lateral_m, w, 30.0])
    ahead = torch.tensor([5.0, 15.0, 30.0, 50.0, 80.0])
    return {
        "agents": agents,
        "lane": lane.expand(b, 8).clone(),
        "lane_centerline": torch.stack([ahead, torch.full_like(ahead, -lateral_m)], -1).expand(b, 5, 2).clone(),
        "target_point": torch.tensor([90.0, -lateral_m]).expand(b, 2).clone(),
        "set_speed": torch.full((b, 1), 30.0),
        "history": plan.expand(b, 2, 6, 2).clone(),
        "history_mask": torch.ones(b, 2),
        "kinematics": torch.tensor([20.0, 0.0, 0.0]).expand(b, 3).clone(),
        "target": plan.expand(b, 6, 2).clone(),
    }


def test_off_is_the_identity_and_inputs_are_never_modified():
    raw = batch(8)
    copy = {k: v.clone() for k, v in raw.items()}
    out = augment_batch(raw, Augment.off())
    assert all(torch.equal(out[k], copy[k]) for k in raw)
    augment_batch(raw, Augment(), torch.Generator().manual_seed(0))
    assert all(torch.equal(raw[k], copy[k]) for k in raw)  # a copy was corrupted, not the batch


def test_dropout_zeroes_whole_slots_and_their_mask():
    out = augment_batch(batch(), Augment(history_dropout=0.3), torch.Generator().manual_seed(1))
    dropped = out["history_mask"] == 0
    assert 0.25 < dropped.float().mean() < 0.35
    assert torch.all(out["history"][dropped] == 0)
    kept = ~dropped
    assert torch.all(out["history"][kept].abs().sum(dim=(-1, -2)) > 0)
    # an absent slot stays absent
    raw = batch(100)
    raw["history_mask"][:, 1] = 0
    raw["history"][:, 1] = 0
    out = augment_batch(raw, Augment(history_dropout=0.0), torch.Generator().manual_seed(2))
    assert torch.all(out["history_mask"][:, 1] == 0) and torch.all(out["history"][:, 1] == 0)


def test_history_error_grows_with_the_age_of_the_plan():
    aug = Augment(history_dropout=0.0, kinematics_accel_mps2=0.0, kinematics_yaw_rate_radps=0.0,
                  recovery_prob=0.0)
    raw = batch()
    out = augment_batch(raw, aug, torch.Generator().manual_seed(3))
    err = out["history"] - raw["history"]  # (B, 2, 6, 2)
    std = err.std(dim=0)  # (2, 6, 2)
    # slot 0's plan is 0.5 s old at its first waypoint's time 0.5 s: age 1.0 s -> ½·σ·1²
    assert std[0, 0, 0] == pytest.approx(0.5 * 0.8 * 1.0**2, rel=0.1)
    assert std[1, 5, 0] == pytest.approx(0.5 * 0.8 * 4.0**2, rel=0.1)  # slot 1 at 3 s: age 4 s
    assert std[0, 5, 1] == pytest.approx(0.5 * 0.25 * 3.5**2, rel=0.1)  # lateral, slot 0 at 3 s
    assert torch.all(std[:, 1:, 0] > std[:, :-1, 0])
    assert torch.equal(out["kinematics"], raw["kinematics"])


def test_kinematics_noise_leaves_speed_exact_and_is_reproducible():
    aug = Augment(history_dropout=0.0)
    a = augment_batch(batch(), aug, torch.Generator().manual_seed(4))
    b = augment_batch(batch(), aug, torch.Generator().manual_seed(4))
    assert all(torch.equal(a[k], b[k]) for k in a)
    kin = a["kinematics"]
    assert torch.all(kin[:, 0] == 20.0)
    assert kin[:, 1].std() == pytest.approx(0.5, rel=0.1)
    assert kin[:, 2].std() == pytest.approx(0.02, rel=0.1)


def test_recovery_shifts_the_whole_scene_and_bends_the_label_back_onto_the_path():
    aug = Augment(0.0, 0.0, 0.0, 0.0, 0.0, recovery_prob=0.5, recovery_offset_m=0.5)
    raw = batch()
    out = augment_batch(raw, aug, torch.Generator().manual_seed(5))
    delta = out["lane"][:, 1] - raw["lane"][:, 1]  # the ego's sideways shift
    shifted = delta != 0
    assert 0.45 < shifted.float().mean() < 0.55 and delta.std() > 0.2
    assert delta.abs().max() <= 1.25 + 1e-6  # clipped at 2.5 sigma
    d = delta[:, None]
    # everything the planner sees moves the other way, in its own frame
    assert torch.allclose(out["agents"][:, 0, 1], raw["agents"][:, 0, 1] - delta)
    assert torch.all(out["agents"][:, 1:] == 0)  # absent agents stay absent (zero rows)
    assert torch.allclose(out["lane_centerline"][..., 1], raw["lane_centerline"][..., 1] - d)
    assert torch.allclose(out["target_point"][:, 1], raw["target_point"][:, 1] - delta)
    assert torch.allclose(out["history"][..., 1], raw["history"][..., 1] - d[:, :, None])
    assert torch.allclose(out["lane"][:, 4] - out["lane"][:, 5], raw["lane"][:, 4] - raw["lane"][:, 5] + 2 * delta,
                          atol=1e-5)
    assert torch.equal(out["history"][..., 0], raw["history"][..., 0])
    assert torch.equal(out["set_speed"], raw["set_speed"]) and torch.equal(out["kinematics"], raw["kinematics"])
    # the label starts at the shifted ego (no jump) and is back on the expert's path at 3 s
    y = out["target"][..., 1]
    assert torch.all(y[:, 0].abs() <= 0.04 * delta.abs() + 1e-6)  # blend(1/6) = 0.036
    assert torch.allclose(y[:, -1], -delta, atol=1e-6)
    assert torch.all((y[shifted] * -delta[shifted, None].sign()).diff(dim=1) >= -1e-6)  # monotone
    assert torch.equal(out["target"][..., 0], raw["target"][..., 0])


def test_recovery_never_shifts_the_ego_out_of_its_lane():
    raw = batch(lateral_m=0.9, lane_width_m=2.4)  # 0.3 m from the lane's edge
    out = augment_batch(raw, Augment(0.0, 0.0, 0.0, 0.0, 0.0, recovery_prob=1.0, recovery_offset_m=0.5),
                        torch.Generator().manual_seed(6))
    assert torch.all(out["lane"][:, 1].abs() < 1.0)  # half a width minus 0.2 m
    moved = out["lane"][:, 1] != raw["lane"][:, 1]
    assert 0.3 < moved.float().mean() < 0.7  # the shifts towards the edge were not made


@pytest.mark.parametrize("field,value", [("history_dropout", 1.5), ("history_accel_lon_mps2", -1.0),
                                         ("recovery_prob", 2.0), ("recovery_time_s", 0.0)])
def test_bad_settings_are_rejected(field, value):
    with pytest.raises(ValueError, match=field):
        Augment(**{field: value})
