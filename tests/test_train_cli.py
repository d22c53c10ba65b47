"""``comdrive train`` end to end on a tiny real dataset (one short merge episode per split)."""

from __future__ import annotations

import argparse
import json

import numpy as np
import pytest

from services.cli import main
from services.eval.collect import collect_episode
from services.planner.diffusion import cli_train
from services.planner.diffusion.checkpoint import load_checkpoint
from services.planner.diffusion.dataset import dataset_hash, load_npz_dataset
from services.planner.diffusion.features import FEATURE_KEYS


pytestmark = pytest.mark.usefixtures("one_torch_thread")


@pytest.fixture(scope="module")
def data_dir(tmp_path_factory):
    """DIR/{train,val}.npz + meta.json: one 6 s merge episode each (~30 samples)."""
    out = tmp_path_factory.mktemp("expert")
    meta = {"scenarios": ["merge"], "lane_route": True, "splits": {}}  # as `comdrive collect` writes it
    for split, seed in (("train", 0), ("val", 800)):
        arrays = collect_episode("merge", seed, duration_s=6.0)
        np.savez_compressed(out / f"{split}.npz", **arrays)
        meta["splits"][split] = {"seeds": [seed, seed], "episodes": 1, "samples": len(arrays["target"]),
                                 "sha256": f"collector-{split}"}
    (out / "meta.json").write_text(json.dumps(meta))
    return out


def _run(argv: list[str]) -> int:
    parser = argparse.ArgumentParser()
    cli_train.add_arguments(parser)
    return cli_train.run(parser.parse_args(argv))


def test_tiny_training_end_to_end(data_dir, tmp_path, capsys):
    out = tmp_path / "planner.pt"
    assert main(["train", "--data", str(data_dir), "--out", str(out), "--tiny", "--no-progress"]) == 0
    printed = capsys.readouterr().out
    for column in ("epochs", "samples", "final val loss", "best val loss", "seconds", "params", "file KiB"):
        assert column in printed
    model = load_checkpoint(out)
    info = model.checkpoint_info
    train_arrays = load_npz_dataset(data_dir / "train.npz")
    assert info["data_hash"] == dataset_hash(train_arrays)
    m = info["metrics"]
    assert m["epochs"] == cli_train.TINY_EPOCHS and len(m["val_loss"]) == cli_train.TINY_EPOCHS
    assert m["train_samples"] == len(train_arrays["target"])
    assert m["collect_sha256_train"] == "collector-train" and m["tiny"] is True
    assert model.config.down_dims == (16, 32) and bool(model.anchors_fitted)
    assert model.config.lane_route is True  # the centreline ahead as the data's meta.json says
    plans = model.predict({k: train_arrays[k][0] for k in FEATURE_KEYS}, generator=0)
    assert plans.shape == (1, 8, 6, 2)


def test_ablation_switches_and_subset(data_dir, tmp_path, capsys):
    out = tmp_path / "ablation.pt"
    assert _run(["--data", str(data_dir), "--out", str(out), "--tiny", "--no-progress", "--epochs", "1",
                 "--no-history", "--no-kinematics", "--max-samples", "16", "--seed", "3"]) == 0
    model = load_checkpoint(out)
    cfg = model.config
    assert (cfg.use_scene, cfg.use_history, cfg.use_kinematics) == (True, False, False)
    assert model.checkpoint_info["metrics"]["train_samples"] == 16


def test_history_noise_scales_the_recorded_recipe(data_dir, tmp_path):
    out = tmp_path / "hn.pt"
    assert _run(["--data", str(data_dir), "--out", str(out), "--tiny", "--no-progress", "--epochs", "1",
                 "--max-samples", "16", "--history-noise", "0.5"]) == 0
    metrics = load_checkpoint(out).checkpoint_info["metrics"]
    assert metrics["augment_history_accel_lon_mps2"] == pytest.approx(0.4)
    assert metrics["augment_history_accel_lat_mps2"] == pytest.approx(0.125)
    assert metrics["augment_history_dropout"] == pytest.approx(0.3)  # the rest of the recipe as it was
    with pytest.raises(SystemExit, match="history-noise"):
        _run(["--data", str(data_dir), "--out", str(out), "--tiny", "--history-noise", "-1"])


@pytest.mark.parametrize("problem", ["no_dir", "no_val", "corrupt", "no_condition", "bad_epochs"])
def test_bad_input_is_one_line(data_dir, tmp_path, problem):
    data, extra = tmp_path / "d", []
    data.mkdir()
    if problem == "no_dir":
        data = tmp_path / "missing"
    elif problem == "no_val":
        (data / "train.npz").write_bytes((data_dir / "train.npz").read_bytes())
    elif problem == "corrupt":
        (data / "train.npz").write_bytes(b"junk")
        (data / "val.npz").write_bytes(b"junk")
    else:
        data = data_dir
        extra = (["--no-scene", "--no-history", "--no-kinematics"] if problem == "no_condition"
                 else ["--epochs", "0"])
    with pytest.raises(SystemExit) as err:
        _run(["--data", str(data), "--out", str(tmp_path / "x.pt"), "--tiny", *extra])
    msg = str(err.value)
    assert msg.startswith("comdrive train:") and "\n" not in msg
    assert not (tmp_path / "x.pt").exists()
