"""Training-time corruption of H and K (services/planner/diffusion/augment.py)."""

from __future__ import annotations

import pytest
import torch

from services.planner.diffusion.augment import Augment, augment_batch


def batch(b: int = 4000) -> dict[str, torch.Tensor]:
    t = 0.5 * torch.arange(1, 7, dtype=torch.float32)
    plan = torch.stack([20.0 * t, torch.zeros_like(t)], dim=-1)  # (6, 2) straight at 20 m/s
    return {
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
    aug = Augment(history_dropout=0.0, kinematics_accel_mps2=0.0, kinematics_yaw_rate_radps=0.0)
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


@pytest.mark.parametrize("field,value", [("history_dropout", 1.5), ("history_accel_lon_mps2", -1.0)])
def test_bad_settings_are_rejected(field, value):
    with pytest.raises(ValueError, match=field):
        Augment(**{field: value})
