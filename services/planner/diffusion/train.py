"""Training loop of the diffusion planner (DDPM ε-prediction; AdamW lr 5e-4, wd 0.01; EMA).

    # load_npz_dataset, dataset_hash: services.planner.diffusion.dataset
    model, metrics = train(load_npz_dataset("data/train.npz"), PlannerConfig(), TrainConfig(epochs=50),
                           val_arrays=load_npz_dataset("data/val.npz"))
    save_checkpoint("runs/planner.pt", model, data_hash=dataset_hash(train_arrays), metrics=metrics)

Deterministic for a given seed, data and thread count: one ``torch.Generator`` drives the
shuffling, the diffusion timesteps and the noise; validation uses a fixed generator of its own,
so the per-epoch validation losses are comparable. The normaliser and the k-means anchors are
fitted on the training split before the first step. The returned model is the EMA model (what
should ship), in eval mode. The dataset format is documented in ``dataset.py``.
"""

from __future__ import annotations

import dataclasses
import logging
import math
import time
from typing import Any

import numpy as np
import torch
from tqdm.auto import tqdm

from services.planner.diffusion.augment import Augment, augment_batch
from services.planner.diffusion.config import PlannerConfig
from services.planner.diffusion.dataset import validate_dataset
from services.planner.diffusion.ema import EMA
from services.planner.diffusion.features import FEATURE_KEYS
from services.planner.diffusion.policy import DiffusionPlanner

log = logging.getLogger(__name__)

TRAIN_KEYS = (*FEATURE_KEYS, "target")


def _tensors(arrays: dict[str, np.ndarray]) -> dict[str, torch.Tensor]:
    return {k: torch.from_numpy(np.ascontiguousarray(arrays[k], dtype=np.float32)) for k in TRAIN_KEYS}


@torch.no_grad()
def evaluate_loss(model: DiffusionPlanner, tensors: dict[str, torch.Tensor], batch_size: int,
                  seed: int = 12345, augment: Augment | None = None) -> float:
    """Mean denoising loss over a split with fixed noise/timesteps (comparable across epochs);
    with ``augment`` the conditions are corrupted as in training (with the same fixed seed)."""
    was_training = model.training
    model.eval()
    gen = torch.Generator().manual_seed(seed)
    n = len(tensors["target"])
    total = 0.0
    for start in range(0, n, batch_size):
        batch = {k: v[start:start + batch_size] for k, v in tensors.items()}
        if augment is not None:
            batch = augment_batch(batch, augment, gen)
        total += float(model.compute_loss(batch, generator=gen)) * len(batch["target"])
    model.train(was_training)
    return total / n


def _lr_lambda(total_steps: int, warmup_steps: int):
    def f(step: int) -> float:
        if step < warmup_steps:
            return (step + 1) / warmup_steps
        progress = (step - warmup_steps) / max(1, total_steps - warmup_steps)
        return 0.5 * (1 + math.cos(math.pi * min(1.0, progress)))
    return f


@dataclasses.dataclass(frozen=True)
class TrainConfig:
    """How the planner is trained (the network itself is :class:`PlannerConfig`).

    LR: AdamW at ``lr`` with ``weight_decay``, a linear warm-up over ``warmup_steps`` (None: 5 %
    of the steps, at most 500), then cosine decay; gradients clipped to norm ``grad_clip`` (0:
    not clipped). ``seed`` drives the shuffling, the diffusion timesteps and the noise.
    ``augment``: the corruption of H and K (``Augment.off()`` for none), applied to training and
    validation batches alike.
    """

    epochs: int = 50
    batch_size: int = 256
    lr: float = 5e-4
    weight_decay: float = 0.01
    warmup_steps: int | None = None
    grad_clip: float = 1.0
    seed: int = 0
    augment: Augment = dataclasses.field(default_factory=Augment)

    def __post_init__(self) -> None:
        if self.epochs < 1 or self.batch_size < 1:
            raise ValueError(f"epochs and batch_size must be >= 1, got {self.epochs}, {self.batch_size}")


def _train_epoch(model: DiffusionPlanner, ema: EMA, optimizer: torch.optim.Optimizer,
                 scheduler: torch.optim.lr_scheduler.LRScheduler, data: dict[str, torch.Tensor],
                 perm: torch.Tensor, training: TrainConfig, gen: torch.Generator, bar: tqdm,
                 epoch: int) -> float:
    """Epoch ``epoch``: one pass over ``data`` in the order ``perm``, a batch of
    ``training.batch_size`` a step (augmented, then the loss, clipped gradients, optimiser,
    schedule and EMA), each step shown on ``bar``. Returns the epoch's mean training loss."""
    n, batch_size = len(perm), training.batch_size
    running = 0.0
    for start in range(0, n, batch_size):
        idx = perm[start:start + batch_size]
        batch = augment_batch({k: v[idx] for k, v in data.items()}, training.augment, gen)
        loss = model.compute_loss(batch, generator=gen)
        optimizer.zero_grad(set_to_none=True)
        loss.backward()
        if training.grad_clip:
            torch.nn.utils.clip_grad_norm_(model.parameters(), training.grad_clip)
        optimizer.step()
        scheduler.step()
        ema.update(model)
        running += loss.item() * len(idx)
        bar.update(1)
        bar.set_postfix(epoch=epoch + 1, loss=f"{loss.item():.4f}")
    return running / n


def train(
    dataset_arrays: dict[str, np.ndarray],
    config: PlannerConfig | None = None,
    training: TrainConfig | None = None,
    val_arrays: dict[str, np.ndarray] | None = None,
    progress: bool = True,
) -> tuple[DiffusionPlanner, dict[str, Any]]:
    """Train a planner of ``config`` (default :class:`PlannerConfig`) as ``training`` says (default
    :class:`TrainConfig`); returns (EMA model in eval mode, metrics).

    ``dataset_arrays`` / ``val_arrays``: dicts in the ``dataset.py`` format (only the feature keys
    and ``target`` are used here). metrics: per-epoch ``train_loss`` / ``val_loss`` lists, their
    final and best values, ``steps``, ``epochs``, sample counts and wall ``seconds``, the recipe
    (``batch_size``, ``seed``, ``lr``, ``weight_decay``) and the ``augment_*`` settings.
    """
    config = config or PlannerConfig()
    training = training or TrainConfig()
    epochs, batch_size, seed, aug = training.epochs, training.batch_size, training.seed, training.augment
    spec = config.feature_spec()
    arrays = validate_dataset(dataset_arrays, spec, name="train")
    val = validate_dataset(val_arrays, spec, name="val") if val_arrays is not None else None

    torch.manual_seed(seed)
    gen = torch.Generator().manual_seed(seed)
    model = DiffusionPlanner(config)
    model.fit_normalizer(arrays)
    model.fit_anchors(arrays["target"], seed=seed)
    model.train()
    ema = EMA(model)

    data = _tensors(arrays)
    val_data = _tensors(val) if val is not None else None
    n = len(data["target"])
    steps_per_epoch = math.ceil(n / batch_size)
    total_steps = epochs * steps_per_epoch
    warmup = training.warmup_steps if training.warmup_steps is not None else min(500, max(1, total_steps // 20))
    optimizer = torch.optim.AdamW(model.parameters(), lr=training.lr, weight_decay=training.weight_decay)
    scheduler = torch.optim.lr_scheduler.LambdaLR(optimizer, _lr_lambda(total_steps, warmup))

    metrics: dict[str, Any] = {"train_loss": [], "val_loss": []}
    t0 = time.perf_counter()
    bar = tqdm(total=total_steps, desc="train planner", unit="step", disable=not progress,
               dynamic_ncols=True)
    for epoch in range(epochs):
        perm = torch.randperm(n, generator=gen)
        train_loss = _train_epoch(model, ema, optimizer, scheduler, data, perm, training, gen, bar, epoch)
        metrics["train_loss"].append(train_loss)
        msg = f"epoch {epoch + 1}/{epochs}: train loss {train_loss:.4f}"
        if val_data is not None:
            val_loss = evaluate_loss(ema.averaged, val_data, batch_size, augment=aug)
            metrics["val_loss"].append(val_loss)
            msg += f", val loss (EMA) {val_loss:.4f}"
            bar.set_postfix(epoch=epoch + 1, loss=f"{train_loss:.4f}", val=f"{val_loss:.4f}")
        log.info(msg)
    bar.close()

    metrics.update(
        final_train_loss=metrics["train_loss"][-1],
        steps=total_steps,
        epochs=epochs,
        batch_size=batch_size,
        train_samples=n,
        val_samples=len(val_data["target"]) if val_data is not None else 0,
        seconds=time.perf_counter() - t0,
        seed=seed,
        lr=training.lr,
        weight_decay=training.weight_decay,
        **{f"augment_{k}": v for k, v in aug.to_dict().items()},
    )
    if metrics["val_loss"]:
        metrics.update(final_val_loss=metrics["val_loss"][-1], best_val_loss=min(metrics["val_loss"]))
    model = ema.averaged.eval()
    return model, metrics
