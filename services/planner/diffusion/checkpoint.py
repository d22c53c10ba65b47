"""Self-contained planner checkpoints: state dicts and a plain config dict, nothing pickled.

File layout (a ``torch.save`` dict, read back with ``torch.load(weights_only=True)``)::

    format          "comdrive.diffusion_planner"
    format_version  3   (3: ``lane_route`` in the config; a version-2 file loads with the
                        centreline ahead running straight on past the lane's end, as its data
                        had it; 2: the set_speed condition, a version-1 file must be retrained)
    config          PlannerConfig.to_dict()  (ints, floats, bools, strings, lists)
    model           state dict of the planner without the normaliser (incl. the k-means anchors)
    normalizer      state dict of the Normalizer (target min/max, condition mean/std)
    data_hash       sha256 of the training data (dataset.dataset_hash)
    metrics         {name: number | string | list of numbers}
    content_sha256  sha256 over config, data_hash, metrics and every tensor: detects a file
                    edited after saving (a flipped weight, a changed config value)
    torch_version   informative

:func:`load_checkpoint` checks every one of these and raises ONE ``CheckpointError`` line naming
the problem (unreadable file, missing key, bad config field, missing/unexpected tensor, wrong
shape or dtype, non-finite weights, hash mismatch).
"""

from __future__ import annotations

import hashlib
import json
import re
import os
from pathlib import Path
from typing import Any

import torch

from services.planner.diffusion.config import ConfigError, PlannerConfig
from services.planner.diffusion.normalizer import Normalizer
from services.planner.diffusion.policy import DiffusionPlanner

FORMAT = "comdrive.diffusion_planner"
FORMAT_VERSION = 3
#: Older versions still read, and the config fields they lack, with the value their data had.
READABLE_VERSIONS = {2: {"lane_route": False}, 3: {}}
REQUIRED = ("format", "format_version", "config", "model", "normalizer", "data_hash", "metrics",
            "content_sha256")


class CheckpointError(ValueError):
    """A checkpoint file is unreadable, incomplete, inconsistent or modified (one line)."""


def _plain_metrics(metrics: dict[str, Any] | None) -> dict[str, Any]:
    out: dict[str, Any] = {}
    for key, value in (metrics or {}).items():
        if isinstance(value, (list, tuple)):
            out[str(key)] = [float(v) for v in value]
        elif isinstance(value, (bool, int, float, str)):
            out[str(key)] = value
        else:
            raise ValueError(f"metric {key!r}: expected a number, string or list, got {type(value).__name__}")
    return out


def _content_hash(config: dict, data_hash: str, metrics: dict,
                  tensors: dict[str, dict[str, torch.Tensor]]) -> str:
    h = hashlib.sha256()
    h.update(json.dumps({"config": config, "data_hash": data_hash, "metrics": metrics},
                        sort_keys=True, default=str).encode())
    for group in sorted(tensors):
        for key in sorted(tensors[group]):
            t = tensors[group][key].detach().cpu().contiguous()
            h.update(f"{group}.{key}|{t.dtype}|{tuple(t.shape)}|".encode())
            h.update(t.view(torch.uint8).numpy().tobytes() if t.numel() else b"")
    return h.hexdigest()


def save_checkpoint(path: str | os.PathLike, model: DiffusionPlanner, config: PlannerConfig | None = None,
                    normalizer: Normalizer | None = None, data_hash: str = "",
                    metrics: dict[str, Any] | None = None) -> None:
    """Write ``model`` (with ``normalizer``, default its own) and ``config`` (default its own)."""
    config = config or model.config
    if config != model.config:
        raise ValueError("save_checkpoint: config differs from the model's config")
    normalizer = normalizer if normalizer is not None else model.normalizer
    state = {k: v.detach().cpu().clone() for k, v in model.state_dict().items()
             if not k.startswith("normalizer.")}
    norm_state = {k: v.detach().cpu().clone() for k, v in normalizer.state_dict().items()}
    cfg = config.to_dict()
    plain_metrics = _plain_metrics(metrics)
    payload = {
        "format": FORMAT,
        "format_version": FORMAT_VERSION,
        "config": cfg,
        "model": state,
        "normalizer": norm_state,
        "data_hash": str(data_hash),
        "metrics": plain_metrics,
        "content_sha256": _content_hash(cfg, str(data_hash), plain_metrics,
                                        {"model": state, "normalizer": norm_state}),
        "torch_version": str(torch.__version__),
    }
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_suffix(path.suffix + ".tmp")
    torch.save(payload, tmp)
    os.replace(tmp, path)  # never leave a half-written checkpoint under the real name


def _one_line(exc: BaseException) -> str:
    """The informative part of a (possibly multi-line, ANSI-coloured) exception message."""
    text = " ".join(re.sub(r"\x1b\[[0-9;]*m", "", str(exc)).split())
    marker = "WeightsUnpickler error:"
    if marker in text:  # torch's weights_only refusal: keep the reason, drop the allow-list advice
        text = "refused by weights_only: " + text.split(marker, 1)[1].split(" Please use", 1)[0].strip()
        text = text.split(" Check the documentation", 1)[0]
    return f"{type(exc).__name__}: {text[:300]}"


def _check_tensors(where: str, group: str, got: Any, expected: dict[str, torch.Tensor]) -> None:
    if not isinstance(got, dict):
        raise CheckpointError(f"{where}: '{group}' must be a dict of tensors, got {type(got).__name__}")
    missing = sorted(set(expected) - set(got))
    if missing:
        raise CheckpointError(f"{where}: '{group}' lacks tensor(s) {', '.join(missing[:5])}"
                              + (" …" if len(missing) > 5 else ""))
    unexpected = sorted(set(got) - set(expected))
    if unexpected:
        raise CheckpointError(f"{where}: '{group}' has unexpected tensor(s) {', '.join(unexpected[:5])}"
                              + (" …" if len(unexpected) > 5 else ""))
    for key, ref in expected.items():
        t = got[key]
        if not isinstance(t, torch.Tensor):
            raise CheckpointError(f"{where}: {group}.{key} is a {type(t).__name__}, not a tensor")
        if tuple(t.shape) != tuple(ref.shape):
            raise CheckpointError(f"{where}: {group}.{key} has shape {tuple(t.shape)}, "
                                  f"the config needs {tuple(ref.shape)}")
        if t.dtype != ref.dtype:
            raise CheckpointError(f"{where}: {group}.{key} has dtype {t.dtype}, expected {ref.dtype}")
        if t.is_floating_point() and not torch.isfinite(t).all():
            raise CheckpointError(f"{where}: {group}.{key} contains NaN or inf")


def load_checkpoint(path: str | os.PathLike) -> DiffusionPlanner:
    """Rebuild a planner (eval mode) from a checkpoint, validating everything first.

    The returned model carries ``model.checkpoint_info`` = {path, data_hash, metrics, torch_version}.
    """
    where = str(path)
    try:
        payload = torch.load(path, map_location="cpu", weights_only=True)
    except FileNotFoundError:
        raise CheckpointError(f"{where}: no such file") from None
    except Exception as exc:  # unpickling refused (weights_only), truncated zip, not a torch file
        raise CheckpointError(f"{where}: not a readable checkpoint ({_one_line(exc)})") from None
    if not isinstance(payload, dict):
        raise CheckpointError(f"{where}: expected a dict, got {type(payload).__name__}")
    missing = [k for k in REQUIRED if k not in payload]
    if missing:
        raise CheckpointError(f"{where}: missing key(s) {', '.join(missing)}")
    if payload["format"] != FORMAT:
        raise CheckpointError(f"{where}: format is {payload['format']!r}, expected {FORMAT!r}")
    version = payload["format_version"]
    if not isinstance(version, int) or isinstance(version, bool) or version not in READABLE_VERSIONS:
        raise CheckpointError(f"{where}: format_version {version!r} "
                              f"is not supported (expected {', '.join(map(str, READABLE_VERSIONS))}; retrain it with "
                              "`comdrive train` on data from this version's `comdrive collect`)")
    config_fields = payload["config"]
    if isinstance(config_fields, dict):
        config_fields = {**READABLE_VERSIONS[version], **config_fields}
    try:
        config = PlannerConfig.from_dict(config_fields)
    except ConfigError as exc:
        raise CheckpointError(f"{where}: {exc}") from None
    if not isinstance(payload["data_hash"], str):
        raise CheckpointError(f"{where}: data_hash must be a string")
    metrics = payload["metrics"]
    if not isinstance(metrics, dict) or any(
        not isinstance(v, (bool, int, float, str, list)) for v in metrics.values()
    ):
        raise CheckpointError(f"{where}: metrics must be a dict of numbers, strings or lists")

    model = DiffusionPlanner(config)
    expected = model.state_dict()
    _check_tensors(where, "model", payload["model"],
                   {k: v for k, v in expected.items() if not k.startswith("normalizer.")})
    _check_tensors(where, "normalizer", payload["normalizer"], model.normalizer.state_dict())
    digest = _content_hash(payload["config"], payload["data_hash"], metrics,
                           {"model": payload["model"], "normalizer": payload["normalizer"]})
    if digest != payload["content_sha256"]:
        raise CheckpointError(f"{where}: content hash mismatch (the file was modified after saving)")

    model.load_state_dict({**payload["model"],
                           **{f"normalizer.{k}": v for k, v in payload["normalizer"].items()}})
    model.eval()
    model.checkpoint_info = {
        "path": where,
        "data_hash": payload["data_hash"],
        "metrics": metrics,
        "torch_version": payload.get("torch_version", ""),
    }
    return model
