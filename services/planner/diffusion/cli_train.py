"""``comdrive train``: train the diffusion planner on collected expert data, write a checkpoint.

    comdrive collect --out data/expert                 # DIR/{train,val,test}.npz + meta.json
    comdrive train --data data/expert --out runs/planner.pt [--epochs 50] [--batch-size 256]
    comdrive train --data data/expert --out /tmp/t.pt --tiny   # CI smoke run: small net, 2 epochs

Reads ``DIR/train.npz`` and ``DIR/val.npz`` (``dataset.load_npz_dataset``), trains with a progress
bar and a validation loss per epoch (``train.train``), and saves a self-contained checkpoint
(``checkpoint.save_checkpoint``): config, EMA weights, normaliser, k-means anchors, the sha256 of
the training arrays as ``data_hash`` (``dataset.dataset_hash`` of the samples actually used), and
the training metrics plus where the data came from (the collector's own sha256 from
``meta.json`` when there is one). Ends with a table of the results. Ablations: ``--no-scene``,
``--no-history``, ``--no-kinematics`` switch a condition off (it is then not even encoded).

Imports nothing heavy at module level: ``comdrive`` builds every subcommand's parser at start-up.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import logging
import sys
import time
from pathlib import Path

log = logging.getLogger(__name__)

DEFAULT_EPOCHS = 50
TINY_EPOCHS = 2
TINY_MAX_SAMPLES = 2000
#: The ``--tiny`` network: a few channels per layer, for smoke runs (seconds on a CPU).
TINY_OVERRIDES = dict(down_dims=(16, 32), time_embed_dim=32, agent_embed_dim=16, attn_heads=2,
                      scene_dim=32, history_dim=16, kinematics_dim=16)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--data", required=True, help="directory with train.npz and val.npz (comdrive collect)")
    parser.add_argument("--out", required=True, help="checkpoint to write (FILE.pt)")
    parser.add_argument("--epochs", type=int, default=None,
                        help=f"passes over the training split (default {DEFAULT_EPOCHS}; --tiny: {TINY_EPOCHS})")
    parser.add_argument("--batch-size", type=int, default=256)
    parser.add_argument("--lr", type=float, default=5e-4, help="AdamW learning rate (paper: 5e-4)")
    parser.add_argument("--no-scene", action="store_true", help="ablation: no scene encoding Θ")
    parser.add_argument("--no-history", action="store_true", help="ablation: no history H")
    parser.add_argument("--no-kinematics", action="store_true", help="ablation: no kinematics K")
    parser.add_argument("--no-augment", action="store_true",
                        help="train on the raw history and kinematics (no corruption; the model "
                             "then copies H and oscillates in closed loop, see augment.py)")
    parser.add_argument("--history-noise", type=float, default=1.0,
                        help="scale of the history corruption (the acceleration errors bending each "
                             "history slot; 1: the default recipe, 0: exact history, still dropped at random)")
    parser.add_argument("--channels", default=None,
                        help="U-Net channels per level, e.g. 48,96 (default: the config's 64,128)")
    parser.add_argument("--tiny", action="store_true",
                        help=f"small fast network for smoke tests ({TINY_EPOCHS} epochs, "
                             f"at most {TINY_MAX_SAMPLES} samples unless told otherwise)")
    parser.add_argument("--max-samples", type=int, default=None,
                        help="train on a seeded random subset of at most N samples (val: N/4)")
    parser.add_argument("--seed", type=int, default=0, help="shuffling, noise and subset seed")
    parser.add_argument("--threads", type=int, default=1, help="torch threads")
    parser.add_argument("--no-progress", action="store_true", help="no progress bar")


def _fail(msg: str) -> SystemExit:
    return SystemExit(f"comdrive train: {msg}")


def _subset(arrays: dict, n_max: int, seed: int) -> dict:
    import numpy as np

    n = len(arrays["target"])
    if n <= n_max:
        return arrays
    keep = np.sort(np.random.default_rng(seed).permutation(n)[:n_max])
    return {k: v[keep] for k, v in arrays.items()}


def _meta(data: Path) -> dict:
    try:
        return json.loads((data / "meta.json").read_text())
    except (OSError, ValueError):
        return {}


def _provenance(data: Path, n_total: int, tiny: bool) -> dict:
    """What the checkpoint records of its data: the directory, its size, the collector's hashes
    and scenarios (from ``meta.json``), and when it was trained."""
    meta = _meta(data)
    return dict(
        data_dir=str(data.resolve()),
        data_samples_total=n_total,
        tiny=tiny,
        collect_sha256_train=str(meta.get("splits", {}).get("train", {}).get("sha256", "")),
        collect_sha256_val=str(meta.get("splits", {}).get("val", {}).get("sha256", "")),
        scenarios=",".join(meta.get("scenarios", [])),
        trained_at_unix_s=time.time(),
    )


def _print_result(metrics: dict, params: int, out: Path) -> None:
    """The training's figures as a one-row table, and the checkpoint written."""
    from services.common.table import table

    row = {
        "epochs": metrics["epochs"],
        "samples": metrics["train_samples"],
        "val_samples": metrics["val_samples"],
        "final_val_loss": metrics.get("final_val_loss", float("nan")),
        "best_val_loss": metrics.get("best_val_loss", float("nan")),
        "seconds": metrics["seconds"],
        "params": params,
        "size_kib": out.stat().st_size / 1024,
    }
    print(table([row], [("epochs", "epochs", "d"), ("samples", "samples", "d"),
                        ("val_samples", "val samples", "d"), ("final_val_loss", "final val loss", ".4f"),
                        ("best_val_loss", "best val loss", ".4f"), ("seconds", "seconds", ".1f"),
                        ("params", "params", "d"), ("size_kib", "file KiB", ".0f")]))
    print(f"wrote {out}")


def run(args: argparse.Namespace) -> int:
    if args.epochs is not None and args.epochs < 1:
        raise _fail(f"--epochs must be >= 1, got {args.epochs}")
    if args.batch_size < 1:
        raise _fail(f"--batch-size must be >= 1, got {args.batch_size}")
    if args.max_samples is not None and args.max_samples < 1:
        raise _fail(f"--max-samples must be >= 1, got {args.max_samples}")
    if args.no_scene and args.no_history and args.no_kinematics:
        raise _fail("--no-scene, --no-history and --no-kinematics together leave no condition")
    data = Path(args.data)
    if not data.is_dir():
        raise _fail(f"--data {data}: not a directory (make one with `comdrive collect --out {data}`)")
    for split in ("train", "val"):
        if not (data / f"{split}.npz").is_file():
            raise _fail(f"--data {data}: no {split}.npz (make the splits with `comdrive collect --out {data}`)")
    out = Path(args.out)
    if not 0.0 <= args.history_noise <= 10.0:
        raise _fail(f"--history-noise must be in [0, 10], got {args.history_noise}")

    import torch

    from services.planner.diffusion.augment import Augment, history_scaled
    from services.planner.diffusion.checkpoint import save_checkpoint
    from services.planner.diffusion.config import ConfigError, PlannerConfig
    from services.planner.diffusion.dataset import DatasetError, dataset_hash, load_npz_dataset
    from services.planner.diffusion.train import TrainConfig, train

    torch.set_num_threads(max(args.threads, 1))
    overrides = dict(TINY_OVERRIDES) if args.tiny else {}
    overrides.update(use_scene=not args.no_scene, use_history=not args.no_history,
                     use_kinematics=not args.no_kinematics,
                     # the centreline ahead as the data has it: a collection before `lane_route`
                     # (or without a meta.json) ran it straight on past the lane's end
                     lane_route=bool(_meta(data).get("lane_route", False)))
    if args.channels:
        try:
            overrides["down_dims"] = tuple(int(c) for c in args.channels.split(","))
        except ValueError:
            raise _fail(f"--channels must be comma-separated integers, got {args.channels!r}") from None
    try:
        config = PlannerConfig(**overrides)
    except ConfigError as exc:
        raise _fail(str(exc)) from None
    spec = config.feature_spec()
    try:
        train_arrays = load_npz_dataset(data / "train.npz", spec)
        val_arrays = load_npz_dataset(data / "val.npz", spec)
    except DatasetError as exc:
        raise _fail(str(exc)) from None
    n_total = len(train_arrays["target"])
    max_samples = args.max_samples or (TINY_MAX_SAMPLES if args.tiny else None)
    if max_samples:
        train_arrays = _subset(train_arrays, max_samples, args.seed)
        val_arrays = _subset(val_arrays, max(max_samples // 4, 1), args.seed)
    if len(train_arrays["target"]) < config.n_anchors:
        raise _fail(f"{data / 'train.npz'}: {len(train_arrays['target'])} samples, need at least "
                    f"{config.n_anchors} (one per k-means anchor)")
    epochs = args.epochs or (TINY_EPOCHS if args.tiny else DEFAULT_EPOCHS)

    log.info("training on %d of %d samples (%d val), %d epochs, config %s", len(train_arrays["target"]),
             n_total, len(val_arrays["target"]), epochs,
             {k: v for k, v in dataclasses.asdict(config).items() if k in overrides})
    training = TrainConfig(epochs=epochs, batch_size=args.batch_size, lr=args.lr, seed=args.seed,
                           augment=Augment.off() if args.no_augment else history_scaled(args.history_noise))
    model, metrics = train(train_arrays, config, training, val_arrays=val_arrays, progress=not args.no_progress)
    params = sum(p.numel() for p in model.parameters())
    metrics.update(params=params, **_provenance(data, n_total, bool(args.tiny)))
    try:
        save_checkpoint(out, model, data_hash=dataset_hash(train_arrays), metrics=metrics)
    except OSError as exc:
        raise _fail(f"cannot write {out}: {exc}") from None

    _print_result(metrics, params, out)
    return 0


if __name__ == "__main__":
    parser = argparse.ArgumentParser(prog="comdrive train", description=__doc__.splitlines()[0])
    add_arguments(parser)
    logging.basicConfig(level=logging.INFO)
    sys.exit(run(parser.parse_args()))
