"""On-disk dataset of the diffusion planner: one ``.npz`` per split (train / val / test).

Written by the data collector (expert rollouts), read by ``train.py`` and the open-loop eval.
Every array has the sample axis N first; every position is in the ego frame of that sample's
step (x along the ego heading, metres), every time axis is 0.5 s … 3 s::

    agents             float32 (N, 12, 9)    featurize() keys, see features.py for each column
    lane               float32 (N, 8)
    lane_centerline    float32 (N, 5, 2)
    target_point       float32 (N, 2)
    set_speed          float32 (N, 1)        the expert's set speed (data format 2; a dataset
                                             without it comes from an older collector: re-collect)
    kinematics         float32 (N, 3)
    history            float32 (N, 2, 6, 2)
    history_mask       float32 (N, 2)
    target             float32 (N, 6, 2)     the expert's future ego positions (the label)
    agents_future      float32 (N, 12, 6, 2) true future positions of the agents in ``agents``
                                             (same rows, same order), current ego frame
    agents_future_mask bool    (N, 12, 6)    True where that agent exists at that future time
                                             (0/1 numbers are accepted and read as bool)
    seed               int64   (N,)          episode seed (splits are by seed)
    step               int64   (N,)          sim step within the episode

Extra keys are allowed (e.g. ``scenario`` as a fixed-width unicode array) if they have the
leading N and are not object arrays (``np.load`` runs with ``allow_pickle=False``).
Sizes 12 / 2 / 5 follow ``FeatureSpec``; a dataset is validated against the spec it is used with.
"""

from __future__ import annotations

import hashlib
import os
from pathlib import Path

import numpy as np

from services.planner.diffusion.features import FEATURE_KEYS, FeatureSpec

LABEL_KEYS = ("target", "agents_future", "agents_future_mask", "seed", "step")
REQUIRED_KEYS = (*FEATURE_KEYS, *LABEL_KEYS)


class DatasetError(ValueError):
    """A dataset file or dict does not follow the format above (one line naming the problem)."""


def dataset_shapes(spec: FeatureSpec) -> dict[str, tuple[int, ...]]:
    """Per-sample shape of every required key."""
    shapes = dict(spec.shapes())
    shapes.update({
        "target": (spec.horizon, 2),
        "agents_future": (spec.n_agents, spec.horizon, 2),
        "agents_future_mask": (spec.n_agents, spec.horizon),
        "seed": (),
        "step": (),
    })
    return shapes


def _dtype_for(key: str) -> np.dtype:
    if key == "agents_future_mask":
        return np.dtype(bool)
    if key in ("seed", "step"):
        return np.dtype(np.int64)
    return np.dtype(np.float32)


def validate_dataset(arrays: dict[str, np.ndarray], spec: FeatureSpec = FeatureSpec(),
                     name: str = "dataset") -> dict[str, np.ndarray]:
    """Check keys, shapes, dtypes and finiteness; returns the arrays cast to their dtypes."""
    missing = [k for k in REQUIRED_KEYS if k not in arrays]
    if missing:
        hint = " (made by an older `comdrive collect`: collect it again)" if "set_speed" in missing else ""
        raise DatasetError(f"{name}: missing key(s) {', '.join(missing)}{hint}")
    n = len(arrays["target"])
    if n == 0:
        raise DatasetError(f"{name}: no samples")
    shapes = dataset_shapes(spec)
    out: dict[str, np.ndarray] = {}
    for key, value in arrays.items():
        arr = np.asarray(value)
        if arr.dtype == object:
            raise DatasetError(f"{name}: key {key!r} is an object array (not allowed)")
        if arr.ndim == 0 or arr.shape[0] != n:
            raise DatasetError(f"{name}: key {key!r} has {arr.shape[:1]} samples, expected {n}")
        if key in shapes:
            if arr.shape[1:] != shapes[key]:
                raise DatasetError(
                    f"{name}: key {key!r} has shape {arr.shape}, expected {(n, *shapes[key])}"
                )
            want = _dtype_for(key)
            if want.kind == "f":
                if arr.dtype.kind not in "fiu":
                    raise DatasetError(f"{name}: key {key!r} has dtype {arr.dtype}, expected {want}")
                arr = arr.astype(want, copy=False)
                if not np.all(np.isfinite(arr)):
                    raise DatasetError(f"{name}: key {key!r} contains NaN or inf")
            elif want.kind == "b":  # bool, or numbers that are all 0/1
                if arr.dtype.kind not in "biuf" or (
                    arr.dtype.kind != "b" and not np.all((arr == 0) | (arr == 1))
                ):
                    raise DatasetError(f"{name}: key {key!r} has dtype {arr.dtype}, expected bool (or 0/1)")
                arr = arr.astype(bool, copy=False)
            else:
                if arr.dtype.kind not in "iu":
                    raise DatasetError(f"{name}: key {key!r} has dtype {arr.dtype}, expected int64")
                arr = arr.astype(want, copy=False)
        out[key] = arr
    return out


def save_npz_dataset(path: str | os.PathLike, arrays: dict[str, np.ndarray],
                     spec: FeatureSpec = FeatureSpec()) -> None:
    """Validate and write one split (compressed)."""
    arrays = validate_dataset(arrays, spec, name=str(path))
    Path(path).parent.mkdir(parents=True, exist_ok=True)
    np.savez_compressed(path, **arrays)


def load_npz_dataset(path: str | os.PathLike, spec: FeatureSpec = FeatureSpec()) -> dict[str, np.ndarray]:
    """Read and validate one split; any problem is one ``DatasetError`` line."""
    try:
        with np.load(path, allow_pickle=False) as data:
            arrays = {k: data[k] for k in data.files}
    except (OSError, ValueError, EOFError) as exc:  # missing, not a zip, a pickled object, truncated
        raise DatasetError(f"{path}: cannot read dataset ({type(exc).__name__}: {exc})") from None
    except Exception as exc:  # zipfile.BadZipFile and friends
        raise DatasetError(f"{path}: cannot read dataset ({type(exc).__name__}: {exc})") from None
    return validate_dataset(arrays, spec, name=str(path))


def dataset_hash(arrays: dict[str, np.ndarray]) -> str:
    """sha256 over keys, dtypes, shapes and bytes (sorted keys): the checkpoint's ``data_hash``."""
    h = hashlib.sha256()
    for key in sorted(arrays):
        arr = np.ascontiguousarray(arrays[key])
        h.update(f"{key}|{arr.dtype.str}|{arr.shape}|".encode())
        h.update(arr.tobytes())
    return h.hexdigest()
