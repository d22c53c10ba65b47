"""``comdrive collect``'s split handling on real (short) expert episodes: a split asked with 0
episodes is skipped and an earlier collection of it stays listed; bad counts are refused."""

from __future__ import annotations

import json

import pytest

from services.eval import collect as C


@pytest.fixture
def short_episodes(monkeypatch):
    """Episodes of 6 s instead of the scenario's length (the samples are the full ones' first)."""
    full = C.collect_episode
    monkeypatch.setattr(C, "collect_episode", lambda scenario, seed: full(scenario, seed, duration_s=6.0))


@pytest.mark.slow  # drives episodes in the sim
def test_a_zero_split_is_skipped_and_an_earlier_one_stays(tmp_path, short_episodes):
    meta = C.collect(tmp_path, ["merge"], {"train": 1, "val": 0, "test": 1})
    assert set(meta["splits"]) == {"train", "test"}
    assert meta["lane_route"] is True  # how the centreline ahead was featurized (train follows it)
    assert (tmp_path / "train.npz").is_file() and not (tmp_path / "val.npz").exists()
    train_entry = meta["splits"]["train"]
    assert train_entry["seeds"] == [0, 0] and train_entry["samples"] > 0

    # now only val: train and test stay listed as they were (their files are untouched)
    again = C.collect(tmp_path, ["merge"], {"train": 0, "val": 1, "test": 0})
    assert again["splits"]["train"] == train_entry and again["splits"]["test"] == meta["splits"]["test"]
    assert again["splits"]["val"]["seeds"] == [800, 800]
    assert json.loads((tmp_path / "meta.json").read_text()) == again

    # a split whose file is gone, or a meta from another recipe, is not carried over
    (tmp_path / "test.npz").unlink()
    third = C.collect(tmp_path, ["merge"], {"train": 0, "val": 1, "test": 0})
    assert set(third["splits"]) == {"train", "val"}
    other = C.collect(tmp_path, ["roundabout"], {"train": 0, "val": 1, "test": 0})
    assert set(other["splits"]) == {"val"}


@pytest.mark.parametrize("counts, message", [
    ({"train": 0, "val": 0, "test": 0}, "nothing to collect"),
    ({"train": -1, "val": 1, "test": 1}, "train: episodes must be >= 0"),
    ({"holdout": 1}, "unknown split 'holdout'"),
])
def test_bad_counts_are_refused_before_anything_is_written(tmp_path, counts, message):
    with pytest.raises(ValueError, match=message):
        C.collect(tmp_path / "out", ["merge"], counts)
    assert not (tmp_path / "out").exists()
