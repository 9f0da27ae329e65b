"""Stage-1 and stage-2 training, resumable and deterministic on CPU.

A run folder holds ``config.json`` (the effective configuration after overrides, the stage, and
the release it trains on: its path, name, version and the sha256 of its manifest),
``metrics.csv``, ``last.pt`` while the run is under way (model, optimiser, epoch and step:
what resuming needs; written atomically every ``checkpoint_every`` steps and at every epoch
end), ``model.pt`` once it is complete (the final weights, ``last.pt`` is then removed) and,
when the ``tensorboard`` package is installed, TensorBoard events.

The run folder must be new, empty or a run of ours, and never inside or above the release. A
run of ours is continued only when asked (``resume=True``, ``acciturn train --resume``) and only
with the same stage, release (by manifest sha256) and configuration (``num_workers`` and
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
import os
import pickle
import time
import typing
import warnings
from dataclasses import asdict, dataclass, field, fields
from pathlib import Path
from typing import Any, Dict, List, Optional, Tuple

import numpy as np
import torch
import torch.distributed as dist
from tqdm import tqdm

from .. import load
from ..errors import CheckpointError, ConfigError, RunMismatchError, SelectionError
from ..loader import IndexSampler, open_release
from ..pairs import PairSampler
from ..atomic import read_json_dict, write_atomic, write_atomic_with
from ..hashing import sha256_bytes
from ..partition import equal_share
from ..writer import OutputError, check_output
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
        """The config in JSON file ``path`` or the shipped config of that name (see
        :func:`shipped_configs`), with ``overrides`` applied; every value is checked against
        its field's type. Raises :class:`~acciturn_data.errors.ConfigError` naming the file or key."""
        data: Dict[str, Any] = {}
        if path:
            p = Path(path)
            if not p.is_file():
                if (CONFIG_DIR / f"{path}.json").is_file():
                    p = CONFIG_DIR / f"{path}.json"
                else:
                    raise ConfigError(f"unknown config {path!r}: not a file, and the shipped configs are "
                                      f"{', '.join(shipped_configs())}")
            try:
                data = json.loads(p.read_text(encoding="utf-8"))
            except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
                raise ConfigError(f"{p}: not a readable JSON config ({exc})") from None
            if not isinstance(data, dict):
                raise ConfigError(f"{p}: a config is a JSON object of settings, not {type(data).__name__}")
        data.update(overrides or {})
        return cls.checked(data, where=str(path) if path else "config")

    @classmethod
    def checked(cls, data: Dict[str, Any], where: str = "config") -> "TrainConfig":
        """A config from ``data`` after checking its keys and the type of every value."""
        known = {f.name: f for f in fields(cls)}
        unknown = sorted(set(data) - set(known))
        if unknown:
            raise ConfigError(f"{where}: unknown config key(s) {unknown}; keys are {', '.join(sorted(known))}")
        hints = typing.get_type_hints(cls)
        for key, value in data.items():
            problem = _type_problem(hints[key], value)
            if problem:
                raise ConfigError(f"{where}: {key}={value!r}: {problem}")
        pairs = data.get("pairs")
        if pairs is not None:
            allowed = set(cls().pairs)
            bad = sorted(set(pairs) - allowed)
            if bad:
                raise ConfigError(f"{where}: pairs: unknown key(s) {bad}; keys are {', '.join(sorted(allowed))}")
            data = dict(data, pairs=dict(cls().pairs, **pairs))
        cfg = cls(**data)
        for key in ("epochs", "batch_size", "image_size"):
            if getattr(cfg, key) < 1:
                raise ConfigError(f"{where}: {key}={getattr(cfg, key)}: must be at least 1")
        return cfg


def shipped_configs() -> List[str]:
    """Names of the configs shipped in ``acciturn_data/baseline/configs``."""
    return sorted(p.stem for p in CONFIG_DIR.glob("*.json"))


_TYPE_WORDS = {int: "an integer", float: "a number", str: "a string", bool: "true or false", dict: "a JSON object"}


def _type_problem(hint: Any, value: Any) -> Optional[str]:
    """Why ``value`` does not fit the annotation ``hint`` (None when it fits)."""
    args = typing.get_args(hint) if typing.get_origin(hint) is typing.Union else ()
    optional = type(None) in args
    base = next((a for a in args if a is not type(None)), hint) if args else hint
    base = typing.get_origin(base) or base  # Dict[str, Any] -> dict
    if value is None:
        return None if optional else f"expected {_TYPE_WORDS.get(base, base)}, not null"
    if base is bool:
        ok = isinstance(value, bool)
    elif base is int:
        ok = isinstance(value, int) and not isinstance(value, bool)
    elif base is float:
        ok = isinstance(value, (int, float)) and not isinstance(value, bool)
    else:
        ok = isinstance(value, base)
    if ok:
        return None
    return f"expected {_TYPE_WORDS.get(base, base)}{' or null' if optional else ''}, got {type(value).__name__}"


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


def _atomic_save(obj: Dict[str, Any], path: Path) -> None:
    write_atomic_with(path, lambda f: torch.save(obj, f))


# settings that may change when a run is resumed: they do not change what is trained
RESUMABLE_CHANGES = ("num_workers", "checkpoint_every")
RUN_CONFIG = "config.json"
FINAL = "model.pt"
LAST = "last.pt"


def run_record(stage: str, release: str, cfg: TrainConfig) -> Dict[str, Any]:
    """What ``config.json`` records: the effective config, the stage and the release's identity."""
    opened = open_release(release)
    return dict(asdict(cfg), stage=stage, release=str(release), release_name=opened.name,
                release_version=opened.version, release_manifest_sha256=sha256_bytes(opened.manifest_raw))


def run_differences(recorded: Dict[str, Any], now: Dict[str, Any]) -> List[str]:
    """The differences that forbid resuming a run recorded as ``recorded`` with ``now``, each
    as ``key: <in the run> -> <now>``."""
    out = []
    if recorded.get("stage") != now["stage"]:
        out.append(f"stage: {recorded.get('stage')} -> {now['stage']}")
    if recorded.get("release_manifest_sha256") != now["release_manifest_sha256"]:
        was = f"{recorded.get('release_name', '?')} {recorded.get('release_version', '?')} ({recorded.get('release', '?')}, " \
              f"manifest sha256 {str(recorded.get('release_manifest_sha256'))[:12]})"
        out.append(f"release: {was} -> {now['release_name']} {now['release_version']} ({now['release']}, "
                   f"manifest sha256 {now['release_manifest_sha256'][:12]})")
    for f in fields(TrainConfig):
        if f.name in RESUMABLE_CHANGES:
            continue
        if f.name not in recorded:
            out.append(f"{f.name}: (not recorded) -> {now[f.name]!r}")
        elif recorded[f.name] != now[f.name]:
            out.append(f"{f.name}: {recorded[f.name]!r} -> {now[f.name]!r}")
    return out


def _bind_run(out: Path, record: Dict[str, Any], resume: bool, release: str, rank: int) -> bool:
    """Check the run folder against ``record``; True when a run of ours is there to continue."""
    if rank == 0:
        check_output(out, "run", resume=True, inputs=[release] if Path(str(release)).exists() else [])
    recorded = read_json_dict(out / RUN_CONFIG)
    if recorded is None:
        return False
    if not resume:
        raise OutputError(f"{out}: already holds a training run ({recorded.get('stage')} on "
                          f"{recorded.get('release_name', recorded.get('release'))} {recorded.get('release_version', '')}); "
                          "pass --resume (resume=True in Python) to continue it, or choose another --out")
    diffs = run_differences(recorded, record)
    if diffs:
        raise RunMismatchError(f"{out}: cannot resume: the run differs in " + "; ".join(diffs)
                               + " (choose another --out to train anew)")
    return True


def train(stage: str, release: str, out: "str | Path", cfg: TrainConfig, *, resume: bool = False,
          stop_after_steps: Optional[int] = None) -> Path:
    """Train ``stage`` (``stage1`` | ``stage2``) on ``release`` into the run folder ``out``;
    returns the path of the final checkpoint (``out/model.pt``). An existing run in ``out`` is
    continued only with ``resume`` and only when its stage, release and config match (see the
    module docstring); a complete one is then returned as it is. ``stop_after_steps`` ends the
    process's work after that many optimiser steps (used to test resuming)."""
    if stage not in ("stage1", "stage2"):
        raise ConfigError(f"stage must be stage1 or stage2, not {stage!r}")
    rank, world = _dist()
    out = Path(out)
    record = run_record(stage, release, cfg)
    continuing = _bind_run(out, record, resume, release, rank)  # only rank 0 writes into the run folder
    final = out / FINAL
    if continuing and final.is_file():
        return final
    if stage == "stage1":
        ds = load(split=cfg.split, source=release)
        sampler = PairSampler.from_dataset(ds, seed=cfg.seed, rank=0, world_size=1,
                                           **{k: v for k, v in cfg.pairs.items() if v is not None})
    else:
        ds = load(split=cfg.split, max_cali_err=cfg.max_cali_err, source=release)
        sampler = IndexSampler(len(ds), rank=0, world_size=1, shuffle=True, seed=cfg.seed)
    if len(ds) == 0:
        raise SelectionError(f"{release}: no training samples for split={cfg.split!r}"
                             + (f", max_cali_err={cfg.max_cali_err}" if stage == "stage2" else ""))

    out.mkdir(parents=True, exist_ok=True)
    torch.manual_seed(cfg.seed)
    torch.use_deterministic_algorithms(True, warn_only=True)
    device = torch.device("cuda", int(os.environ.get("LOCAL_RANK", 0))) if torch.cuda.is_available() else torch.device("cpu")
    model = build_model(stage, cfg.backbone, cfg.init, cfg.weights_path).to(device)
    opt = torch.optim.Adam(model.parameters(), lr=cfg.lr, weight_decay=cfg.weight_decay)
    start_epoch, start_step, global_step = 0, 0, 0
    last = out / LAST
    if continuing and last.exists():
        try:
            state = torch.load(last, map_location="cpu", weights_only=True)
            model.load_state_dict(state["model"])
            opt.load_state_dict(state["optimizer"])
            start_epoch, start_step, global_step = state["epoch"], state["step"], state["global_step"]
        except Exception as exc:  # a damaged file or weights of another model
            first = (str(exc).strip().splitlines() or [""])[0][:160]
            raise CheckpointError(f"{last}: cannot resume from it ({type(exc).__name__}: {first}); "
                                  "choose another --out to train anew") from None
    elif rank == 0:
        write_atomic(out / RUN_CONFIG, json.dumps(record, indent=2))
    net = torch.nn.parallel.DistributedDataParallel(model) if world > 1 else model

    def epoch_items(epoch: int) -> torch.utils.data.Dataset:
        sampler.set_epoch(epoch)
        if stage == "stage1":
            everything = sampler.epoch_pairs()
        else:
            everything = sampler.indices()
        share = equal_share(everything, rank, world)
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

    identity = {k: record[k] for k in ("release_name", "release_version", "release_manifest_sha256")}

    def save(epoch: int, step: int) -> None:
        if rank == 0:
            _atomic_save({"model": model.state_dict(), "optimizer": opt.state_dict(), "epoch": epoch, "step": step,
                          "global_step": global_step, "stage": stage, "config": asdict(cfg), **identity}, last)

    done_steps = 0
    for epoch in range(start_epoch, cfg.epochs):
        items = epoch_items(epoch)
        batch = cfg.batch_size
        if cfg.steps_per_epoch and len(items):
            n_steps, end = cfg.steps_per_epoch, cfg.steps_per_epoch * batch  # items repeat when fewer
        else:
            n_steps = len(items) // batch if len(items) >= batch else (1 if len(items) else 0)
            end = min(n_steps * batch, len(items))
        first = start_step if epoch == start_epoch else 0
        if first >= n_steps:
            continue
        batch_ids = [k % len(items) for k in range(first * batch, end)]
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
        if epoch + 1 < cfg.epochs:
            save(epoch + 1, 0)
    if metrics:
        metrics.close()
    if tb:
        tb.close()
    if rank == 0:  # the final weights, then the resume state is no longer needed
        _atomic_save({"model": model.state_dict(), "stage": stage, "config": asdict(cfg), "epoch": cfg.epochs,
                      "global_step": global_step, **identity}, final)
        if last.exists():
            last.unlink()
    if world > 1:
        dist.barrier()
    return final


def load_checkpoint(path: "str | Path") -> Tuple[torch.nn.Module, Dict[str, Any]]:
    """Model (eval mode, CPU) and the checkpoint's metadata (``stage``, ``config``); a file
    that is not a checkpoint of ``acciturn train`` (a folder, a pickle, other weights) raises
    :class:`~acciturn_data.errors.CheckpointError` naming it. Nothing is ever unpickled beyond
    tensors and plain containers (``weights_only``)."""
    path = Path(path)
    if path.is_dir():
        hint = f" (the run's checkpoint is {path / FINAL})" if (path / FINAL).is_file() else ""
        raise CheckpointError(f"{path}: is a folder, not a checkpoint file{hint}")
    if not path.is_file():
        raise CheckpointError(f"{path}: checkpoint not found")
    try:  # weights_only: tensors and plain containers, never arbitrary pickled objects
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")  # torch's notes on pickle protocols
            state = torch.load(path, map_location="cpu", weights_only=True)
    except pickle.UnpicklingError:
        raise CheckpointError(f"{path}: not a checkpoint written by acciturn train (it holds pickled Python objects "
                              "other than tensors, which are never loaded)") from None
    except Exception as exc:
        first = str(exc).strip().splitlines()[0] if str(exc).strip() else ""
        raise CheckpointError(f"{path}: not a checkpoint written by acciturn train ({type(exc).__name__}: {first[:160]})") from None
    missing = [k for k in ("model", "stage", "config") if not isinstance(state, dict) or k not in state]
    if missing:
        raise CheckpointError(f"{path}: not a checkpoint written by acciturn train (no {', '.join(missing)})")
    if state["stage"] not in ("stage1", "stage2"):
        raise CheckpointError(f"{path}: unknown stage {state['stage']!r} (expected stage1 or stage2)")
    cfg = state["config"]
    if not isinstance(cfg, dict) or cfg.get("backbone") not in ("resnet18", "resnet34", "resnet50"):
        raise CheckpointError(f"{path}: not a checkpoint written by acciturn train (no known backbone in its config)")
    model = build_model(state["stage"], cfg["backbone"], "random")
    try:
        model.load_state_dict(state["model"])
    except (RuntimeError, TypeError, AttributeError) as exc:
        raise CheckpointError(f"{path}: weights do not fit a {state['stage']} {cfg['backbone']} model "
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
