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

What differs between the stages is a :class:`Stage` (:class:`Stage1`, :class:`Stage2`), chosen
once per run; :func:`train` binds the run folder, restores or starts the model (:class:`_Run`)
and runs the epochs from where it stands.

Multi-process: start with ``torchrun``; each rank reads its own share of the epoch and
gradients are averaged by DDP (gloo on CPU, nccl on GPU).
"""

from __future__ import annotations

import csv
import json
import os
import time
import typing
from dataclasses import MISSING, asdict, dataclass, field, fields
from pathlib import Path
from typing import Any, Dict, List, Optional, Tuple

import numpy as np
import torch
import torch.distributed as dist
from tqdm import tqdm

from .. import load
from ..errors import CheckpointError, ConfigError, RunMismatchError, SelectionError
from ..loader import IndexSampler, open_release
from ..pairs import PairOptions, PairSampler
from ..atomic import read_json_dict, write_atomic, write_atomic_with
from ..hashing import sha256_bytes
from ..partition import equal_share
from ..outputs import OutputError, check_output
from .bins import encode
from .data import appearance, augment, flip_pair, to_tensor
from .losses import bin_loss, relative_loss, rotation_from_6d
from .models import load_into, build_model, read_weights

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
    pair_flip: bool = False  # stage 1: mirror both crops of a pair (rotations M R M)
    color_jitter: float = 0.0  # both stages: brightness/contrast/saturation ±s, hue ±s/2
    background: str = "keep"  # both stages: "random" replaces the background outside the mask
    pairs: PairOptions = field(default_factory=PairOptions)  # stage 1; a JSON object of its keys in configs

    def __post_init__(self) -> None:
        if not isinstance(self.pairs, PairOptions):  # the JSON form: missing keys keep their defaults
            self.pairs = PairOptions.from_dict(self.pairs)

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
            problem = _type_problem(dict if key == "pairs" else hints[key], value)
            if problem:
                raise ConfigError(f"{where}: {key}={value!r}: {problem}")
        if "pairs" in data:
            data = dict(data, pairs=PairOptions.from_dict(data["pairs"], where=f"{where}: pairs"))
        cfg = cls(**data)
        for key in ("epochs", "batch_size", "image_size"):
            if getattr(cfg, key) < 1:
                raise ConfigError(f"{where}: {key}={getattr(cfg, key)}: must be at least 1")
        if cfg.background not in ("keep", "random"):
            raise ConfigError(f"{where}: background={cfg.background!r}: must be 'keep' or 'random'")
        if not 0.0 <= cfg.color_jitter < 1.0:
            raise ConfigError(f"{where}: color_jitter={cfg.color_jitter}: must lie in [0, 1)")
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


def _changes_appearance(cfg: TrainConfig) -> bool:
    """Whether :func:`~.data.appearance` changes a crop under ``cfg`` (colour jitter or background)."""
    return cfg.color_jitter > 0 or cfg.background != "keep"


class _PairBatches(torch.utils.data.Dataset):
    """Item k: the two crops of pair k and their SfM rotations, augmented (``pair_flip``,
    ``color_jitter``, ``background``) from ``(seed, epoch, k)``."""

    def __init__(self, ds: Any, pairs: np.ndarray, cfg: TrainConfig, epoch: int) -> None:
        self.ds, self.pairs, self.cfg, self.epoch = ds, pairs, cfg, epoch

    def __len__(self) -> int:
        return len(self.pairs)

    def __getitem__(self, k: int):
        i, j = (int(v) for v in self.pairs[k])
        a, b = self.ds[i], self.ds[j]
        ia, ib, Ra, Rb = a["image"], b["image"], a["R_sfm"], b["R_sfm"]
        cfg = self.cfg
        if cfg.pair_flip or _changes_appearance(cfg):
            rng = np.random.default_rng([cfg.seed, self.epoch, k, 1])
            ia = appearance(ia, a.get("mask"), rng, cfg.color_jitter, cfg.background)
            ib = appearance(ib, b.get("mask"), rng, cfg.color_jitter, cfg.background)
            if cfg.pair_flip and rng.random() < 0.5:
                ia, ib, Ra, Rb = flip_pair(ia, ib, Ra, Rb)
        return (to_tensor(ia, cfg.image_size), to_tensor(ib, cfg.image_size),
                torch.from_numpy(np.ascontiguousarray(Ra)).float(), torch.from_numpy(np.ascontiguousarray(Rb)).float())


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
        image = s["image"]
        if _changes_appearance(self.cfg):
            image = appearance(image, s.get("mask"), np.random.default_rng([self.cfg.seed, self.epoch, i, 1]),
                               self.cfg.color_jitter, self.cfg.background)
        image, angles = augment(image, angles, rng, self.cfg.flip, self.cfg.max_inplane_deg)
        idx, off = encode(angles[None])
        return to_tensor(image, self.cfg.image_size), torch.from_numpy(idx[0]), torch.from_numpy(off[0]).float()


class Stage:
    """What differs between the two stages, chosen once per run (:func:`get_stage`): the samples
    trained on, the order of an epoch, its items, the loss of a batch and how network outputs
    become camera-from-object rotations ``(B, 3, 3)``."""

    name: str = ""

    def samples(self, release: str, cfg: TrainConfig) -> Any:
        """The dataset trained on; :class:`~acciturn_data.errors.SelectionError` when empty."""
        raise NotImplementedError

    def sampler(self, ds: Any, cfg: TrainConfig) -> Any:
        """The seeded sampler whose ``epoch`` order all ranks share."""
        raise NotImplementedError

    def epoch_order(self, sampler: Any, epoch: int) -> np.ndarray:
        """Everything of ``epoch`` in order, across ranks (pairs or dataset positions)."""
        sampler.set_epoch(epoch)
        return sampler.indices()

    def items(self, ds: Any, share: np.ndarray, cfg: TrainConfig, epoch: int) -> torch.utils.data.Dataset:
        raise NotImplementedError

    def loss(self, net: torch.nn.Module, data: List[torch.Tensor]) -> Tuple[torch.Tensor, int]:
        """The batch's loss and its number of images."""
        raise NotImplementedError

    def rotations(self, output: Any) -> np.ndarray:
        raise NotImplementedError

    @staticmethod
    def _nonempty(ds: Any, release: str, selection: str) -> Any:
        if len(ds) == 0:
            raise SelectionError(f"{release}: no training samples for {selection}")
        return ds


class Stage1(Stage):
    """Relative pose: seeded same-clip pairs (``cfg.pairs``), the relative-rotation loss on the
    6D outputs; rotations are in the network's own frame."""

    name = "stage1"

    def samples(self, release: str, cfg: TrainConfig) -> Any:
        ds = load(split=cfg.split, source=release, decode_mask=cfg.background != "keep")
        return self._nonempty(ds, release, f"split={cfg.split!r}")

    def sampler(self, ds: Any, cfg: TrainConfig) -> PairSampler:
        return PairSampler.from_dataset(ds, options=cfg.pairs, seed=cfg.seed, rank=0, world_size=1)

    def epoch_order(self, sampler: PairSampler, epoch: int) -> np.ndarray:
        sampler.set_epoch(epoch)
        return sampler.epoch_pairs()

    def items(self, ds: Any, share: np.ndarray, cfg: TrainConfig, epoch: int) -> torch.utils.data.Dataset:
        return _PairBatches(ds, share, cfg, epoch)

    def loss(self, net: torch.nn.Module, data: List[torch.Tensor]) -> Tuple[torch.Tensor, int]:
        xi, xj, Ri, Rj = data
        R_hat = rotation_from_6d(net(torch.cat([xi, xj])).double())
        return relative_loss(R_hat[: len(xi)], R_hat[len(xi):], Ri.double(), Rj.double()), 2 * len(xi)

    def rotations(self, output: Any) -> np.ndarray:
        return rotation_from_6d(output.double()).numpy()


class Stage2(Stage):
    """Absolute pose: clips with ``cali_err_deg <= cfg.max_cali_err``, shuffled and augmented
    crops, the bin + offset loss; rotations from the decoded Euler angles (degrees)."""

    name = "stage2"

    def samples(self, release: str, cfg: TrainConfig) -> Any:
        ds = load(split=cfg.split, max_cali_err=cfg.max_cali_err, source=release, decode_mask=cfg.background != "keep")
        return self._nonempty(ds, release, f"split={cfg.split!r}, max_cali_err={cfg.max_cali_err}")

    def sampler(self, ds: Any, cfg: TrainConfig) -> IndexSampler:
        return IndexSampler(len(ds), rank=0, world_size=1, shuffle=True, seed=cfg.seed)

    def items(self, ds: Any, share: np.ndarray, cfg: TrainConfig, epoch: int) -> torch.utils.data.Dataset:
        return _EulerItems(ds, share, cfg, epoch)

    def loss(self, net: torch.nn.Module, data: List[torch.Tensor]) -> Tuple[torch.Tensor, int]:
        x, idx, off = data
        return bin_loss(net(x), idx, off), len(x)

    def rotations(self, output: Any) -> np.ndarray:
        from .. import so3
        from .losses import decode_angles

        ang = decode_angles(output).double().numpy()
        return so3.euler_to_matrix(ang[:, 0], ang[:, 1], ang[:, 2], degrees=True)


STAGES: Dict[str, Stage] = {"stage1": Stage1(), "stage2": Stage2()}


def get_stage(name: str) -> Stage:
    """The :class:`Stage` called ``name`` (``stage1`` | ``stage2``)."""
    if name not in STAGES:
        raise ConfigError(f"stage must be stage1 or stage2, not {name!r}")
    return STAGES[name]


def _atomic_save(obj: Dict[str, Any], path: Path) -> None:
    write_atomic_with(path, lambda f: torch.save(obj, f))


# settings that may change when a run is resumed: they do not change what is trained
RESUMABLE_CHANGES = ("num_workers", "checkpoint_every")
RUN_CONFIG = "config.json"
FINAL = "model.pt"
LAST = "last.pt"
METRICS = "metrics.csv"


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
            if now[f.name] != _default(f):  # a setting newer than the run: fine while it keeps its default
                out.append(f"{f.name}: (not recorded) -> {now[f.name]!r}")
        elif _recorded_value(f.name, recorded[f.name]) != now[f.name]:
            out.append(f"{f.name}: {recorded[f.name]!r} -> {now[f.name]!r}")
    return out


def _default(f: Any) -> Any:
    value = f.default_factory() if f.default_factory is not MISSING else f.default
    return value.to_dict() if isinstance(value, PairOptions) else value


def _recorded_value(key: str, value: Any) -> Any:
    """A recorded config value as :func:`run_record` writes it now: a ``pairs`` object recorded
    with some keys only is completed with the defaults."""
    if key == "pairs" and isinstance(value, dict):
        try:
            return PairOptions.from_dict(value).to_dict()
        except ConfigError:
            return value
    return value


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


@dataclass
class _Progress:
    """Where a run stands: the next epoch and step in it, and the optimiser steps done so far."""

    epoch: int = 0
    step: int = 0
    global_step: int = 0


class _Run:
    """The model, optimiser and progress of one run, and the checkpoints it writes (rank 0 only)."""

    def __init__(self, out: Path, stage: Stage, cfg: TrainConfig, record: Dict[str, Any], rank: int) -> None:
        self.out, self.stage, self.cfg, self.rank = out, stage, cfg, rank
        self.identity = {k: record[k] for k in ("release_name", "release_version", "release_manifest_sha256")}
        torch.manual_seed(cfg.seed)
        torch.use_deterministic_algorithms(True, warn_only=True)
        cuda = torch.cuda.is_available()
        self.device = torch.device("cuda", int(os.environ.get("LOCAL_RANK", 0))) if cuda else torch.device("cpu")
        self.model = build_model(stage.name, cfg.backbone, cfg.init, cfg.weights_path).to(self.device)
        self.opt = torch.optim.Adam(self.model.parameters(), lr=cfg.lr, weight_decay=cfg.weight_decay)
        self.progress = _Progress()

    def restore(self) -> None:
        """Continue from ``last.pt`` (a damaged file or weights of another model are refused)."""
        last = self.out / LAST
        try:
            state = torch.load(last, map_location="cpu", weights_only=True)
            self.model.load_state_dict(state["model"])
            self.opt.load_state_dict(state["optimizer"])
            self.progress = _Progress(state["epoch"], state["step"], state["global_step"])
        except Exception as exc:
            first = (str(exc).strip().splitlines() or [""])[0][:160]
            raise CheckpointError(f"{last}: cannot resume from it ({type(exc).__name__}: {first}); "
                                  "choose another --out to train anew") from None

    def save_resume_state(self, epoch: int, step: int) -> None:
        """``last.pt``: what resuming at ``(epoch, step)`` needs."""
        if self.rank == 0:
            _atomic_save({"model": self.model.state_dict(), "optimizer": self.opt.state_dict(), "epoch": epoch,
                          "step": step, "global_step": self.progress.global_step, "stage": self.stage.name,
                          "config": asdict(self.cfg), **self.identity}, self.out / LAST)

    def save_final(self) -> Path:
        """``model.pt`` (weights, no optimiser); the resume state is then removed."""
        final, last = self.out / FINAL, self.out / LAST
        if self.rank == 0:
            _atomic_save({"model": self.model.state_dict(), "stage": self.stage.name, "config": asdict(self.cfg),
                          "epoch": self.cfg.epochs, "global_step": self.progress.global_step, **self.identity}, final)
            if last.exists():
                last.unlink()
        return final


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
    continuing = _bind_run(out, record, resume, release, rank)  # only rank 0 writes into the run folder
    if continuing and (out / FINAL).is_file():
        return out / FINAL
    ds = steps.samples(release, cfg)
    sampler = steps.sampler(ds, cfg)
    run = _Run(out, steps, cfg, record, rank)  # the model first: a bad init file leaves no run folder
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


def _train_epochs(run: _Run, net: torch.nn.Module, log: _RunLog, ds: Any, sampler: Any, rank: int, world: int,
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
        bar = tqdm(_epoch_loader(items, first, end, cfg), total=n_steps - first, desc=f"{stage.name} epoch {epoch}",
                   disable=rank != 0 or None)
        for step, data in enumerate(bar, start=first):
            t0 = time.perf_counter()
            loss, n_images = stage.loss(net, [d.to(run.device) for d in data])
            run.opt.zero_grad(set_to_none=True)
            loss.backward()
            run.opt.step()
            p.global_step += 1
            done_steps += 1
            log.step(epoch, step + 1, p.global_step, loss.item(), n_images * world / (time.perf_counter() - t0))
            bar.set_postfix(loss=f"{loss.item():.4f}")
            if step + 1 < n_steps and cfg.checkpoint_every and (step + 1) % cfg.checkpoint_every == 0:
                run.save_resume_state(epoch, step + 1)
            if stop_after_steps is not None and done_steps >= stop_after_steps:
                return False
        if epoch + 1 < cfg.epochs:
            run.save_resume_state(epoch + 1, 0)
    return True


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
    state = read_weights(path, "not a checkpoint written by acciturn train")
    missing = [k for k in ("model", "stage", "config") if not isinstance(state, dict) or k not in state]
    if missing:
        raise CheckpointError(f"{path}: not a checkpoint written by acciturn train (no {', '.join(missing)})")
    if state["stage"] not in ("stage1", "stage2"):
        raise CheckpointError(f"{path}: unknown stage {state['stage']!r} (expected stage1 or stage2)")
    cfg = state["config"]
    if not isinstance(cfg, dict) or cfg.get("backbone") not in ("resnet18", "resnet34", "resnet50"):
        raise CheckpointError(f"{path}: not a checkpoint written by acciturn train (no known backbone in its config)")
    model = build_model(state["stage"], cfg["backbone"], "random")
    load_into(model, state["model"], path, f"a {state['stage']} {cfg['backbone']} model")
    model.eval()
    return model, state


def predict_images(model: torch.nn.Module, stage: str, images: List[Any], size: int, batch_size: int = 64) -> np.ndarray:
    """Camera-from-object rotations ``(N, 3, 3)`` for PIL images (stage 1: the network's own
    frame; stage 2: from the decoded Euler angles)."""
    steps = get_stage(stage)
    out = []
    with torch.no_grad():
        for start in range(0, len(images), batch_size):
            x = torch.stack([to_tensor(im, size) for im in images[start : start + batch_size]])
            out.append(steps.rotations(model(x)))
    return np.concatenate(out) if out else np.zeros((0, 3, 3))
