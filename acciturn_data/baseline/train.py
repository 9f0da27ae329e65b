"""Stage-1 and stage-2 training, resumable and deterministic on CPU.

A run folder holds ``config.json``, ``last.pt`` (model, optimiser, epoch and step; written
atomically every ``checkpoint_every`` steps and at every epoch end), ``epoch_NNN.pt``,
``metrics.csv`` and, when the ``tensorboard`` package is installed, TensorBoard events. The run
folder must be new, empty or a run of ours (``config.json`` with ``stage`` and ``release``),
and never inside or above the release; a folder holding anything else is refused.
Rerunning the same command resumes from ``last.pt``: the data order of an epoch is a function
of ``(seed, epoch, rank)`` and augmentation of ``(seed, epoch, sample)``, so a run killed
mid-epoch and resumed ends with the same weights as an uninterrupted run.

Multi-process: start with ``torchrun``; each rank reads its own share of the epoch and
gradients are averaged by DDP (gloo on CPU, nccl on GPU).
"""

from __future__ import annotations

import csv
import json
import os
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any, Dict, List, Optional, Tuple

import numpy as np
import torch
import torch.distributed as dist
from tqdm import tqdm

from .. import load
from ..loader import IndexSampler
from ..pairs import PairSampler
from ..writer import check_output, write_atomic
from .bins import encode
from .data import augment, to_tensor
from .losses import bin_loss, relative_loss, rotation_from_6d
from .models import build_model

CONFIG_DIR = Path(__file__).resolve().parent / "configs"


@dataclass
class TrainConfig:
    """Training settings; the JSON configs in ``acciturn_data/baseline/configs`` set these."""

    backbone: str = "resnet50"
    init: str = "imagenet"
    weights_path: Optional[str] = None
    image_size: int = 224
    batch_size: int = 32
    lr: float = 1e-4
    weight_decay: float = 5e-4
    epochs: int = 10
    seed: int = 0
    num_workers: int = 4
    split: str = "train"
    max_cali_err: Optional[float] = 7.0  # stage 2 only
    steps_per_epoch: Optional[int] = None  # cap (smoke runs)
    checkpoint_every: int = 200
    flip: bool = True  # stage 2 augmentation
    max_inplane_deg: float = 15.0  # stage 2 augmentation
    pairs: Dict[str, Any] = field(default_factory=lambda: {"min_gap": 1, "max_gap": None, "min_angle_deg": 0.0,
                                                            "max_angle_deg": 180.0, "pairs_per_video": None})

    @classmethod
    def from_file(cls, path: Optional[str], overrides: Optional[Dict[str, Any]] = None) -> "TrainConfig":
        data: Dict[str, Any] = {}
        if path:
            p = Path(path)
            if not p.is_file() and (CONFIG_DIR / f"{path}.json").is_file():
                p = CONFIG_DIR / f"{path}.json"
            data = json.loads(p.read_text())
        data.update(overrides or {})
        unknown = set(data) - set(cls.__dataclass_fields__)
        if unknown:
            raise ValueError(f"unknown config keys {sorted(unknown)}")
        return cls(**data)


def _dist() -> Tuple[int, int]:
    if int(os.environ.get("WORLD_SIZE", 1)) > 1 and not dist.is_initialized():
        dist.init_process_group("nccl" if torch.cuda.is_available() else "gloo")
    if dist.is_initialized():
        return dist.get_rank(), dist.get_world_size()
    return 0, 1


class _PairBatches(torch.utils.data.Dataset):
    """Item k: the two crops of pair k and their SfM rotations."""

    def __init__(self, ds: Any, pairs: np.ndarray, size: int) -> None:
        self.ds, self.pairs, self.size = ds, pairs, size

    def __len__(self) -> int:
        return len(self.pairs)

    def __getitem__(self, k: int):
        i, j = (int(v) for v in self.pairs[k])
        a, b = self.ds[i], self.ds[j]
        return (to_tensor(a["image"], self.size), to_tensor(b["image"], self.size),
                torch.from_numpy(a["R_sfm"]).float(), torch.from_numpy(b["R_sfm"]).float())


class _EulerItems(torch.utils.data.Dataset):
    """Item k: an augmented crop and its (azimuth, elevation, in-plane) labels in degrees."""

    def __init__(self, ds: Any, order: np.ndarray, cfg: TrainConfig, epoch: int) -> None:
        self.ds, self.order, self.cfg, self.epoch = ds, order, cfg, epoch

    def __len__(self) -> int:
        return len(self.order)

    def __getitem__(self, k: int):
        i = int(self.order[k])
        s = self.ds[i]
        rng = np.random.default_rng([self.cfg.seed, self.epoch, i])
        angles = np.array([s["azimuth_deg"], s["elevation_deg"], s["inplane_deg"]])
        image, angles = augment(s["image"], angles, rng, self.cfg.flip, self.cfg.max_inplane_deg)
        idx, off = encode(angles[None])
        return to_tensor(image, self.cfg.image_size), torch.from_numpy(idx[0]), torch.from_numpy(off[0]).float()


def rank_share(items: np.ndarray, rank: int, world: int) -> np.ndarray:
    """Rank ``rank``'s contiguous share of an epoch's items; shares are disjoint and of equal
    length (DDP needs the same number of steps on every rank), so up to ``world - 1`` items of
    the epoch are left out."""
    per_rank = len(items) // world
    return items[rank * per_rank : (rank + 1) * per_rank]


def _atomic_save(obj: Dict[str, Any], path: Path) -> None:
    tmp = path.with_suffix(".tmp")
    torch.save(obj, tmp)
    os.replace(tmp, path)


def train(stage: str, release: str, out: "str | Path", cfg: TrainConfig, *, stop_after_steps: Optional[int] = None) -> Path:
    """Train ``stage`` (``stage1`` | ``stage2``) on ``release`` into the run folder ``out``;
    returns the path of the final checkpoint. ``stop_after_steps`` ends the process's work after
    that many optimiser steps (used to test resuming)."""
    if stage not in ("stage1", "stage2"):
        raise ValueError(f"stage must be stage1 or stage2, not {stage!r}")
    rank, world = _dist()
    out = Path(out)
    if rank == 0:  # only rank 0 writes into the run folder
        check_output(out, "run", resume=True, inputs=[release] if Path(str(release)).exists() else [])
    out.mkdir(parents=True, exist_ok=True)
    torch.manual_seed(cfg.seed)
    torch.use_deterministic_algorithms(True, warn_only=True)
    device = torch.device("cuda", int(os.environ.get("LOCAL_RANK", 0))) if torch.cuda.is_available() else torch.device("cpu")
    model = build_model(stage, cfg.backbone, cfg.init, cfg.weights_path).to(device)
    opt = torch.optim.Adam(model.parameters(), lr=cfg.lr, weight_decay=cfg.weight_decay)
    start_epoch, start_step, global_step = 0, 0, 0
    last = out / "last.pt"
    if last.exists():
        state = torch.load(last, map_location="cpu", weights_only=True)
        model.load_state_dict(state["model"])
        opt.load_state_dict(state["optimizer"])
        start_epoch, start_step, global_step = state["epoch"], state["step"], state["global_step"]
    elif rank == 0:
        write_atomic(out / "config.json", json.dumps(dict(asdict(cfg), stage=stage, release=str(release)), indent=2))
    net = torch.nn.parallel.DistributedDataParallel(model) if world > 1 else model

    if stage == "stage1":
        ds = load(split=cfg.split, source=release)
        sampler = PairSampler.from_dataset(ds, seed=cfg.seed, rank=0, world_size=1,
                                           **{k: v for k, v in cfg.pairs.items() if v is not None})
    else:
        ds = load(split=cfg.split, max_cali_err=cfg.max_cali_err, source=release)
        sampler = IndexSampler(len(ds), rank=0, world_size=1, shuffle=True, seed=cfg.seed)
    if len(ds) == 0:
        raise ValueError(f"{release}: no training samples for split={cfg.split!r}"
                         + (f", max_cali_err={cfg.max_cali_err}" if stage == "stage2" else ""))

    def epoch_items(epoch: int) -> torch.utils.data.Dataset:
        sampler.set_epoch(epoch)
        if stage == "stage1":
            everything = sampler.epoch_pairs()
        else:
            everything = sampler.indices()
        share = rank_share(everything, rank, world)
        return _PairBatches(ds, share, cfg.image_size) if stage == "stage1" else _EulerItems(ds, share, cfg, epoch)

    metrics_path = out / "metrics.csv"
    new_file = not metrics_path.exists()
    metrics = open(metrics_path, "a", newline="") if rank == 0 else None
    writer = csv.writer(metrics) if metrics else None
    if writer and new_file:
        writer.writerow(["epoch", "step", "global_step", "loss", "images_per_s"])
    tb = None
    if rank == 0:
        try:
            from torch.utils.tensorboard import SummaryWriter

            tb = SummaryWriter(str(out / "tb"))
        except Exception:  # tensorboard not installed: CSV only
            tb = None

    def save(epoch: int, step: int) -> None:
        if rank == 0:
            _atomic_save({"model": model.state_dict(), "optimizer": opt.state_dict(), "epoch": epoch, "step": step,
                          "global_step": global_step, "stage": stage, "config": asdict(cfg)}, last)

    done_steps = 0
    for epoch in range(start_epoch, cfg.epochs):
        items = epoch_items(epoch)
        batch = cfg.batch_size
        n_steps = len(items) // batch if len(items) >= batch else (1 if len(items) else 0)
        if cfg.steps_per_epoch:
            n_steps = min(n_steps, cfg.steps_per_epoch)
        first = start_step if epoch == start_epoch else 0
        if first >= n_steps:
            continue
        batch_ids = list(range(first * batch, min(n_steps * batch, len(items))))
        loader = torch.utils.data.DataLoader(items, batch_size=batch, sampler=batch_ids, num_workers=cfg.num_workers,
                                             drop_last=False, persistent_workers=False)
        net.train()
        bar = tqdm(loader, total=n_steps - first, desc=f"{stage} epoch {epoch}", disable=rank != 0 or None)
        for step, data in enumerate(bar, start=first):
            t0 = time.perf_counter()
            data = [d.to(device) for d in data]
            if stage == "stage1":
                xi, xj, Ri, Rj = data
                R_hat = rotation_from_6d(net(torch.cat([xi, xj])).double())
                loss = relative_loss(R_hat[: len(xi)], R_hat[len(xi):], Ri.double(), Rj.double())
                n_images = 2 * len(xi)
            else:
                x, idx, off = data
                loss = bin_loss(net(x), idx, off)
                n_images = len(x)
            opt.zero_grad(set_to_none=True)
            loss.backward()
            opt.step()
            global_step += 1
            done_steps += 1
            rate = n_images * world / (time.perf_counter() - t0)
            if writer:
                writer.writerow([epoch, step + 1, global_step, f"{loss.item():.6f}", f"{rate:.1f}"])
                metrics.flush()
            if tb:
                tb.add_scalar(f"{stage}/loss", loss.item(), global_step)
            bar.set_postfix(loss=f"{loss.item():.4f}")
            if step + 1 < n_steps and cfg.checkpoint_every and (step + 1) % cfg.checkpoint_every == 0:
                save(epoch, step + 1)
            if stop_after_steps is not None and done_steps >= stop_after_steps:
                return last
        save(epoch + 1, 0)
        if rank == 0:
            torch.save({"model": model.state_dict(), "stage": stage, "config": asdict(cfg), "epoch": epoch + 1},
                       out / f"epoch_{epoch + 1:03d}.pt")
    if metrics:
        metrics.close()
    if world > 1:
        dist.barrier()
    return last


def load_checkpoint(path: "str | Path") -> Tuple[torch.nn.Module, Dict[str, Any]]:
    """Model (eval mode, CPU) and the checkpoint's metadata (``stage``, ``config``)."""
    if not Path(path).is_file():
        raise FileNotFoundError(f"{path}: checkpoint not found")
    try:  # weights_only: tensors and plain containers, never arbitrary pickled objects
        state = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as exc:
        first = str(exc).strip().splitlines()[0] if str(exc).strip() else ""
        raise ValueError(f"{path}: not a checkpoint written by acciturn train ({type(exc).__name__}: {first[:160]})") from None
    missing = [k for k in ("model", "stage", "config") if not isinstance(state, dict) or k not in state]
    if missing:
        raise ValueError(f"{path}: not a checkpoint written by acciturn train (no {', '.join(missing)})")
    if state["stage"] not in ("stage1", "stage2"):
        raise ValueError(f"{path}: unknown stage {state['stage']!r} (expected stage1 or stage2)")
    cfg = state["config"]
    model = build_model(state["stage"], cfg["backbone"], "random")
    try:
        model.load_state_dict(state["model"])
    except RuntimeError as exc:
        raise ValueError(f"{path}: weights do not fit a {state['stage']} {cfg['backbone']} model "
                         f"({str(exc).strip().splitlines()[0][:160]})") from None
    model.eval()
    return model, state


def predict_images(model: torch.nn.Module, stage: str, images: List[Any], size: int, batch_size: int = 64) -> np.ndarray:
    """Camera-from-object rotations ``(N, 3, 3)`` for PIL images (stage 1: the network's own
    frame; stage 2: from the decoded Euler angles)."""
    from .. import so3
    from .losses import decode_angles

    out = []
    with torch.no_grad():
        for start in range(0, len(images), batch_size):
            x = torch.stack([to_tensor(im, size) for im in images[start : start + batch_size]])
            y = model(x)
            if stage == "stage1":
                out.append(rotation_from_6d(y.double()).numpy())
            else:
                ang = decode_angles(y).double().numpy()
                out.append(so3.euler_to_matrix(ang[:, 0], ang[:, 1], ang[:, 2], degrees=True))
    return np.concatenate(out) if out else np.zeros((0, 3, 3))
