"""Stage-1 and stage-2 training, resumable and deterministic on CPU: the training loop.

The pieces live beside it: :mod:`.config` (:class:`TrainConfig`, shipped configs, which
settings each stage uses), :mod:`.stages` (what differs between the stages: samples, epoch
order, items, loss, rotations), :mod:`.checkpoints` (the run folder: ``config.json``,
``last.pt``, ``model.pt``, binding and resuming a run, :func:`load_checkpoint`) and
:mod:`.inference` (:func:`predict_images`). Their public names are importable from here too.

A run folder holds ``config.json``, ``metrics.csv``, ``last.pt`` while the run is under way
(written atomically every ``checkpoint_every`` steps and at every epoch end), ``model.pt`` once
it is complete and, when the ``tensorboard`` package is installed, TensorBoard events. The run
folder must be new, empty or a run of ours, and never inside or above the release. A run of
ours is continued only when asked (``resume=True``, ``acciturn train --resume``) and only with
the same stage, release (by manifest sha256) and configuration (``num_workers`` and
``checkpoint_every`` may change); any difference is refused and named. The data order of an
epoch is a function of ``(seed, epoch, rank)`` and augmentation of ``(seed, epoch, sample)``, so
a run killed mid-epoch and resumed ends with the same weights as an uninterrupted run.
An epoch is ``steps_per_epoch`` optimiser steps when that is set (the epoch's items are
repeated in order when they are fewer than ``steps_per_epoch × batch_size``), otherwise one pass
over the items (a last partial batch is dropped, unless it is the only one).

Multi-process: start with ``torchrun``; each rank reads its own share of the epoch and
gradients are averaged by DDP (gloo on CPU, nccl on GPU).
"""

from __future__ import annotations

import csv
import json
import math
import os
import time
from pathlib import Path
from typing import Any, Optional, Tuple

import torch
import torch.distributed as dist

from ..atomic import write_atomic
from ..partition import equal_share
from ..progress import bar as progress_bar
from .checkpoints import (FINAL, LAST, METRICS, RUN_CONFIG, Progress, RunState, atomic_save, bind_run, load_checkpoint,
                          run_differences, run_record)
from .config import (CONFIG_DIR, RESUMABLE_CHANGES, STAGE_ONLY_FIELDS, TrainConfig, changes_appearance, shipped_configs,
                     stage_fields)
from .inference import predict_images
from .stages import STAGES, EulerItems, PairItems, Stage, Stage1, Stage2, get_stage

__all__ = ["TrainConfig", "shipped_configs", "CONFIG_DIR", "STAGE_ONLY_FIELDS", "RESUMABLE_CHANGES", "stage_fields",
           "Stage", "Stage1", "Stage2", "STAGES", "get_stage", "RUN_CONFIG", "FINAL", "LAST", "METRICS", "run_record",
           "run_differences", "epoch_steps", "cosine_lr", "train", "load_checkpoint", "predict_images"]

# the names these pieces had when they lived in this module
_changes_appearance, _PairBatches, _EulerItems = changes_appearance, PairItems, EulerItems
_atomic_save, _bind_run, _Progress, _Run = atomic_save, bind_run, Progress, RunState


def _dist() -> Tuple[int, int]:
    if int(os.environ.get("WORLD_SIZE", 1)) > 1 and not dist.is_initialized():
        dist.init_process_group("nccl" if torch.cuda.is_available() else "gloo")
    if dist.is_initialized():
        return dist.get_rank(), dist.get_world_size()
    return 0, 1


class _RunLog:
    """``metrics.csv`` (appended to on resume) and TensorBoard events when installed; rank 0 only."""

    def __init__(self, out: Path, stage: str, rank: int) -> None:
        self.stage, self.file, self.csv, self.tb = stage, None, None, None
        if rank != 0:
            return
        path = out / METRICS
        new_file = not path.exists()
        self.file = open(path, "a", newline="")
        self.csv = csv.writer(self.file)
        if new_file:
            self.csv.writerow(["epoch", "step", "global_step", "loss", "images_per_s"])
        try:
            from torch.utils.tensorboard import SummaryWriter

            self.tb = SummaryWriter(str(out / "tb"))
        except Exception:  # tensorboard not installed: CSV only
            self.tb = None

    def step(self, epoch: int, step: int, global_step: int, loss: float, rate: float) -> None:
        if self.csv:
            self.csv.writerow([epoch, step, global_step, f"{loss:.6f}", f"{rate:.1f}"])
            self.file.flush()
        if self.tb:
            self.tb.add_scalar(f"{self.stage}/loss", loss, global_step)

    def close(self) -> None:
        if self.file:
            self.file.close()
        if self.tb:
            self.tb.close()


def cosine_lr(lr: float, step: int, total: int) -> float:
    """The learning rate of optimiser step ``step`` (0-based) of ``total``: ``lr`` at the start,
    falling along half a cosine to 0 at the end."""
    return lr * 0.5 * (1.0 + math.cos(math.pi * min(step, total) / max(total, 1)))


def epoch_steps(n_items: int, cfg: TrainConfig) -> Tuple[int, int]:
    """``(steps, end)`` of an epoch of ``n_items`` items: ``steps_per_epoch`` steps when set (the
    items repeat in order up to ``end = steps × batch_size``), else full batches over the items
    (one partial batch when there are fewer items than a batch)."""
    batch = cfg.batch_size
    if cfg.steps_per_epoch and n_items:
        return cfg.steps_per_epoch, cfg.steps_per_epoch * batch
    n_steps = n_items // batch if n_items >= batch else (1 if n_items else 0)
    return n_steps, min(n_steps * batch, n_items)


def _epoch_loader(items: torch.utils.data.Dataset, first: int, end: int, cfg: TrainConfig) -> torch.utils.data.DataLoader:
    """Batches of ``items`` from step ``first`` on (positions past the end wrap around)."""
    batch_ids = [k % len(items) for k in range(first * cfg.batch_size, end)]
    return torch.utils.data.DataLoader(items, batch_size=cfg.batch_size, sampler=batch_ids, num_workers=cfg.num_workers,
                                       drop_last=False, persistent_workers=False)


def train(stage: str, release: str, out: "str | Path", cfg: TrainConfig, *, resume: bool = False,
          stop_after_steps: Optional[int] = None) -> Path:
    """Train ``stage`` (``stage1`` | ``stage2``) on ``release`` into the run folder ``out``;
    returns the path of the final checkpoint (``out/model.pt``). An existing run in ``out`` is
    continued only with ``resume`` and only when its stage, release and config match (see the
    module docstring); a complete one is then returned as it is. ``stop_after_steps`` ends the
    process's work after that many optimiser steps (used to test resuming)."""
    steps = get_stage(stage)
    rank, world = _dist()
    out = Path(out)
    record = run_record(stage, release, cfg)
    continuing = bind_run(out, record, resume, release, rank)  # only rank 0 writes into the run folder
    if continuing and (out / FINAL).is_file():
        return out / FINAL
    ds = steps.samples(release, cfg)
    sampler = steps.sampler(ds, cfg)
    run = RunState(out, steps, cfg, record, rank)  # the model first: a bad init file leaves no run folder
    out.mkdir(parents=True, exist_ok=True)
    if continuing and (out / LAST).exists():
        run.restore()
    elif rank == 0:
        write_atomic(out / RUN_CONFIG, json.dumps(record, indent=2))
    net = torch.nn.parallel.DistributedDataParallel(run.model) if world > 1 else run.model
    log = _RunLog(out, stage, rank)
    try:
        done = _train_epochs(run, net, log, ds, sampler, rank, world, stop_after_steps)
    finally:
        log.close()
    if not done:
        return out / LAST
    final = run.save_final()
    if world > 1:
        dist.barrier()
    return final


def _train_epochs(run: RunState, net: torch.nn.Module, log: _RunLog, ds: Any, sampler: Any, rank: int, world: int,
                  stop_after_steps: Optional[int]) -> bool:
    """The epochs from where ``run`` stands; False when ``stop_after_steps`` ended the work early."""
    cfg, stage, p = run.cfg, run.stage, run.progress
    start_epoch, start_step, done_steps = p.epoch, p.step, 0
    for epoch in range(start_epoch, cfg.epochs):
        items = stage.items(ds, equal_share(stage.epoch_order(sampler, epoch), rank, world), cfg, epoch)
        n_steps, end = epoch_steps(len(items), cfg)
        first = start_step if epoch == start_epoch else 0
        if first >= n_steps:
            continue
        net.train()
        bar = progress_bar(_epoch_loader(items, first, end, cfg), total=n_steps, initial=first, unit="step",
                           desc=f"{stage.name} epoch {epoch + 1}/{cfg.epochs}", disable=rank != 0)
        for step, data in enumerate(bar, start=first):
            t0 = time.perf_counter()
            if cfg.lr_schedule == "cosine":  # a function of the global step: a resumed run continues it
                for group in run.opt.param_groups:
                    group["lr"] = cosine_lr(cfg.lr, p.global_step, n_steps * cfg.epochs)
            loss, n_images = stage.loss(net, [d.to(run.device) for d in data], cfg)
            run.opt.zero_grad(set_to_none=True)
            loss.backward()
            run.opt.step()
            p.global_step += 1
            done_steps += 1
            log.step(epoch, step + 1, p.global_step, loss.item(), n_images * world / (time.perf_counter() - t0))
            bar.set_postfix(loss=f"{loss.item():.4f}", refresh=False)  # drawn at the bar's own interval
            if step + 1 < n_steps and cfg.checkpoint_every and (step + 1) % cfg.checkpoint_every == 0:
                run.save_resume_state(epoch, step + 1)
            if stop_after_steps is not None and done_steps >= stop_after_steps:
                return False
        if epoch + 1 < cfg.epochs:
            run.save_resume_state(epoch + 1, 0)
    return True
