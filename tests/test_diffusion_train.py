"""Training on synthetic data, EMA, checkpoints (round trip, tampering) and the dataset format."""

from __future__ import annotations

import io
import zipfile

import numpy as np
import pytest
import torch

from services.planner.diffusion.checkpoint import CheckpointError, load_checkpoint, save_checkpoint
from services.planner.diffusion.config import PlannerConfig
from services.planner.diffusion.dataset import (
    DatasetError,
    dataset_hash,
    load_npz_dataset,
    save_npz_dataset,
)
from services.planner.diffusion.ema import EMA
from services.planner.diffusion.features import FEATURE_KEYS, FeatureSpec
from services.planner.diffusion.train import TrainConfig, train

# a small planner that learns "drive straight at the speed K says" in a few hundred steps
CONFIG = PlannerConfig(down_dims=(16, 32), time_embed_dim=32, history_dim=16, kinematics_dim=16,
                       use_scene=False)


pytestmark = pytest.mark.usefixtures("one_torch_thread")


def straight_line_data(n: int, seed: int, spec: FeatureSpec = FeatureSpec()) -> dict[str, np.ndarray]:
    """Dataset-format arrays whose target is a straight line at the speed in ``kinematics``."""
    rng = np.random.default_rng(seed)
    out = {k: rng.normal(size=(n, *s)).astype(np.float32) for k, s in spec.shapes().items()}
    out["agents"][..., 8] = rng.random((n, spec.n_agents)) < 0.5
    out["history"][:] = 0
    out["history_mask"][:] = 0
    speed = rng.uniform(5, 25, n).astype(np.float32)
    out["kinematics"][:, 0] = speed
    t = 0.5 * np.arange(1, 7)
    out["target"] = np.stack([speed[:, None] * t, np.zeros((n, 6))], -1).astype(np.float32)
    out["agents_future"] = rng.normal(size=(n, spec.n_agents, 6, 2)).astype(np.float32)
    out["agents_future_mask"] = rng.random((n, spec.n_agents, 6)) < 0.5
    out["seed"] = np.full(n, seed, np.int64)
    out["step"] = np.arange(n, dtype=np.int64)
    return out


@pytest.fixture(scope="module")
def trained():
    prev = torch.get_num_threads()
    torch.set_num_threads(1)
    train_arrays, val_arrays = straight_line_data(512, 0), straight_line_data(128, 1)
    model, metrics = train(train_arrays, CONFIG, TrainConfig(epochs=60, batch_size=128, lr=2e-3),
                           val_arrays=val_arrays, progress=False)
    torch.set_num_threads(prev)
    return model, metrics, train_arrays, val_arrays


@pytest.fixture(scope="module")
def briefly_trained():
    """A model after 2 short epochs (well under a second): enough for the checkpoint tests,
    which need a real model and normaliser, not a good one."""
    prev = torch.get_num_threads()
    torch.set_num_threads(1)
    train_arrays = straight_line_data(64, 0)
    model, metrics = train(train_arrays, CONFIG, TrainConfig(epochs=2, batch_size=32), progress=False)
    torch.set_num_threads(prev)
    return model, metrics, train_arrays, None


@pytest.mark.slow  # 60 epochs of training
def test_training_reduces_loss_and_plans_follow_the_speed_condition(trained):
    model, metrics, _, val_arrays = trained
    assert len(metrics["train_loss"]) == len(metrics["val_loss"]) == 60
    assert metrics["steps"] == 240
    assert metrics["final_train_loss"] < 0.2 * metrics["train_loss"][0]
    assert metrics["final_val_loss"] < 0.2 * metrics["val_loss"][0]
    assert not model.training

    speeds = np.array([8.0, 12.0, 16.0, 20.0], dtype=np.float32)
    cond = {k: val_arrays[k][:4].copy() for k in FEATURE_KEYS}
    cond["kinematics"][:, 0] = speeds
    # truncated: 2 steps from noised k-means anchors keep some pull towards the anchors
    for mode, tol_m in (("ddim", 6.0), ("truncated", 12.0)):
        plans = model.predict(cond, mode=mode, generator=0).numpy()  # (4, 8, 6, 2)
        end_x = np.median(plans[:, :, -1, 0], axis=1)
        assert np.all(np.abs(end_x - 3.0 * speeds) < tol_m), (mode, end_x)
        assert np.all(np.diff(end_x) > 0), (mode, end_x)  # faster kinematics -> longer plans
        assert np.median(np.abs(plans[..., 1])) < 0.5  # straight


def test_training_is_deterministic():
    arrays = straight_line_data(64, 3)
    _, m1 = train(arrays, CONFIG, TrainConfig(epochs=2, batch_size=32), progress=False)
    _, m2 = train(arrays, CONFIG, TrainConfig(epochs=2, batch_size=32), progress=False)
    assert m1["train_loss"] == m2["train_loss"]


def test_ema_schedule_and_update():
    lin = torch.nn.Linear(2, 2)
    ema = EMA(lin)
    assert ema.decay(0) == 0.0 and 0.96 < ema.decay(100) < 0.98 and ema.decay(10**9) == 0.9999
    with torch.no_grad():
        lin.weight.add_(1.0)
    ema.update(lin)  # decay 0 at step 0: copies
    torch.testing.assert_close(ema.averaged.weight, lin.weight)
    before = ema.averaged.weight.clone()
    with torch.no_grad():
        lin.weight.add_(1.0)
    ema.update(lin)
    assert torch.all(ema.averaged.weight > before) and torch.all(ema.averaged.weight < lin.weight)


# ----------------------------------------------------------------------------- checkpoints
def test_checkpoint_round_trip(briefly_trained, tmp_path):
    model, metrics, train_arrays, _ = briefly_trained
    path = tmp_path / "planner.pt"
    save_checkpoint(path, model, model.config, model.normalizer, dataset_hash(train_arrays), metrics)
    loaded = load_checkpoint(path)
    assert loaded.config == model.config and not loaded.training
    assert loaded.checkpoint_info["data_hash"] == dataset_hash(train_arrays)
    assert loaded.checkpoint_info["metrics"]["train_loss"] == pytest.approx(metrics["train_loss"])
    cond = {k: v[:2] for k, v in train_arrays.items() if k in FEATURE_KEYS}
    for mode in ("ddim", "truncated"):
        torch.testing.assert_close(loaded.predict(cond, mode=mode, generator=3),
                                   model.predict(cond, mode=mode, generator=3))


def _resave(path, edit):
    payload = torch.load(path, weights_only=True)
    edit(payload)
    torch.save(payload, path)


def _bump_weight(p):
    p["model"]["unet.final.1.bias"] = p["model"]["unet.final.1.bias"] + 1e-3


def _set_config(p, **kw):
    p["config"] = {**p["config"], **kw}


TAMPERS = {
    "content hash mismatch": _bump_weight,
    "has shape": lambda p: p["model"].__setitem__("anchors", torch.zeros(5, 6, 2)),
    "lacks tensor": lambda p: p["model"].pop("unet.downsample.weight"),
    "unexpected tensor": lambda p: p["normalizer"].__setitem__("extra", torch.zeros(1)),
    "missing key": lambda p: p.pop("normalizer"),
    "expected int": lambda p: _set_config(p, ddim_steps="10"),
    "unknown config field": lambda p: _set_config(p, secret=1),
    "NaN": lambda p: p["model"]["unet.final.1.bias"].fill_(float("nan")),
    "format is": lambda p: p.__setitem__("format", "other"),
}


@pytest.mark.parametrize("problem", list(TAMPERS))
def test_tampered_checkpoint_rejected_with_one_line(briefly_trained, tmp_path, problem):
    model = briefly_trained[0]
    path = tmp_path / "planner.pt"
    save_checkpoint(path, model, data_hash="abc", metrics={"loss": 0.1})
    _resave(path, TAMPERS[problem])
    with pytest.raises(CheckpointError) as err:
        load_checkpoint(path)
    assert problem in str(err.value) and "\n" not in str(err.value)


def test_config_value_change_caught_by_hash(briefly_trained, tmp_path):
    path = tmp_path / "planner.pt"
    save_checkpoint(path, briefly_trained[0])
    _resave(path, lambda p: _set_config(p, ddim_steps=5))  # same shapes, different behaviour
    with pytest.raises(CheckpointError, match="content hash mismatch"):
        load_checkpoint(path)


class Evil:
    def __reduce__(self):
        return (print, ("pwned",))


def test_unreadable_or_unsafe_files_rejected(tmp_path):
    with pytest.raises(CheckpointError, match="no such file"):
        load_checkpoint(tmp_path / "missing.pt")
    garbage = tmp_path / "garbage.pt"
    garbage.write_bytes(b"not a checkpoint at all")
    with pytest.raises(CheckpointError, match="not a readable checkpoint"):
        load_checkpoint(garbage)
    evil = tmp_path / "evil.pt"
    torch.save({"format": Evil()}, evil)
    with pytest.raises(CheckpointError, match="not a readable checkpoint") as err:
        load_checkpoint(evil)
    assert "\n" not in str(err.value)


def test_truncated_file_rejected(briefly_trained, tmp_path):
    path = tmp_path / "planner.pt"
    save_checkpoint(path, briefly_trained[0])
    data = path.read_bytes()
    path.write_bytes(data[: len(data) // 2])
    with pytest.raises(CheckpointError, match="not a readable checkpoint"):
        load_checkpoint(path)


# ----------------------------------------------------------------------------- dataset format
def test_dataset_round_trip_and_hash(tmp_path):
    arrays = straight_line_data(16, 5)
    arrays["scenario"] = np.array(["highway-v0"] * 16)
    path = tmp_path / "train.npz"
    save_npz_dataset(path, arrays)
    loaded = load_npz_dataset(path)
    assert set(loaded) == set(arrays)
    for key in arrays:
        np.testing.assert_array_equal(loaded[key], arrays[key])
    assert loaded["agents_future_mask"].dtype == bool and loaded["seed"].dtype == np.int64
    assert dataset_hash(loaded) == dataset_hash(arrays)
    changed = dict(arrays, target=arrays["target"] + 1)
    assert dataset_hash(changed) != dataset_hash(arrays)


@pytest.mark.parametrize("problem, edit", [
    ("missing key(s) agents_future", lambda a: a.pop("agents_future")),
    ("'target' has shape", lambda a: a.__setitem__("target", np.zeros((16, 5, 2), np.float32))),
    ("'lane' contains NaN", lambda a: a["lane"].__setitem__((0, 0), np.nan)),
    ("'step' has (8,) samples", lambda a: a.__setitem__("step", np.arange(8))),
    ("'seed' has dtype", lambda a: a.__setitem__("seed", np.full(16, 0.5))),
])
def test_bad_dataset_rejected(tmp_path, problem, edit):
    arrays = straight_line_data(16, 5)
    edit(arrays)
    path = tmp_path / "bad.npz"
    np.savez(path, **arrays)
    with pytest.raises(DatasetError) as err:
        load_npz_dataset(path)
    assert problem in str(err.value)


def test_unreadable_dataset_rejected(tmp_path):
    with pytest.raises(DatasetError, match="cannot read"):
        load_npz_dataset(tmp_path / "missing.npz")
    obj = tmp_path / "obj.npz"
    buf = io.BytesIO()
    np.save(buf, np.array([{"a": 1}], dtype=object), allow_pickle=True)
    with zipfile.ZipFile(obj, "w") as zf:
        zf.writestr("target.npy", buf.getvalue())
    with pytest.raises(DatasetError, match="cannot read"):
        load_npz_dataset(obj)
