"""The run folder of ``acciturn train`` and the checkpoints in it.

A run folder holds ``config.json`` (:func:`run_record`: the effective configuration of the
settings its stage uses, the stage and the release's identity), ``metrics.csv``, ``last.pt``
while the run is under way (model, optimiser, epoch and step: what resuming needs; written
atomically) and ``model.pt`` once it is complete (the final weights; ``last.pt`` is then
removed). A run is continued only with the same stage, release (by manifest sha256) and
configuration (:data:`~.config.RESUMABLE_CHANGES` may change): :func:`bind_run`.

Every checkpoint is read with ``torch.load(weights_only=True)`` (:func:`~.models.read_weights`):
tensors and plain containers, nothing else is ever unpickled.
"""

from __future__ import annotations

import os
from dataclasses import asdict, dataclass, fields
from pathlib import Path
from typing import Any, Dict, List, Tuple

import torch

from ..atomic import read_json_dict, write_atomic_with
from ..errors import CheckpointError, ConfigError, RunMismatchError
from ..hashing import sha256_bytes
from ..loader import open_release
from ..outputs import OutputError, check_output
from ..pairs import PairOptions
from .config import RESUMABLE_CHANGES, TrainConfig, field_default, stage_fields
from .models import build_model, load_into, read_weights

RUN_CONFIG = "config.json"
FINAL = "model.pt"
LAST = "last.pt"
METRICS = "metrics.csv"
BACKBONE_NAMES = ("resnet18", "resnet34", "resnet50", "resnet18-narrow")


def atomic_save(obj: Dict[str, Any], path: Path) -> None:
    """``torch.save(obj)`` to ``path`` through a temporary file (never a half-written file)."""
    write_atomic_with(path, lambda f: torch.save(obj, f))


def run_record(stage: str, release: str, cfg: TrainConfig) -> Dict[str, Any]:
    """What ``config.json`` records: the effective config of the fields ``stage`` uses
    (:func:`~.config.stage_fields`), the stage and the release's identity."""
    opened = open_release(release)
    config = asdict(cfg)
    return dict({k: config[k] for k in stage_fields(stage)}, stage=stage, release=str(release), release_name=opened.name,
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
        if f.name in RESUMABLE_CHANGES or f.name not in now:  # not a setting of this stage
            continue
        if f.name not in recorded:
            if now[f.name] != field_default(f):  # a setting newer than the run: fine while it keeps its default
                out.append(f"{f.name}: (not recorded) -> {now[f.name]!r}")
        elif _recorded_value(f.name, recorded[f.name]) != now[f.name]:
            out.append(f"{f.name}: {recorded[f.name]!r} -> {now[f.name]!r}")
    return out


def _recorded_value(key: str, value: Any) -> Any:
    """A recorded config value as :func:`run_record` writes it now: a ``pairs`` object recorded
    with some keys only is completed with the defaults."""
    if key == "pairs" and isinstance(value, dict):
        try:
            return PairOptions.from_dict(value).to_dict()
        except ConfigError:
            return value
    return value


def bind_run(out: Path, record: Dict[str, Any], resume: bool, release: str, rank: int) -> bool:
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
class Progress:
    """Where a run stands: the next epoch and step in it, and the optimiser steps done so far."""

    epoch: int = 0
    step: int = 0
    global_step: int = 0


class RunState:
    """The model, optimiser and progress of one run, and the checkpoints it writes (rank 0 only).
    The model is built right after ``torch.manual_seed(cfg.seed)``, so its initial weights are a
    function of the seed."""

    def __init__(self, out: Path, stage: Any, cfg: TrainConfig, record: Dict[str, Any], rank: int) -> None:
        self.out, self.stage, self.cfg, self.rank = out, stage, cfg, rank
        self.identity = {k: record[k] for k in ("release_name", "release_version", "release_manifest_sha256")}
        torch.manual_seed(cfg.seed)
        torch.use_deterministic_algorithms(True, warn_only=True)
        cuda = torch.cuda.is_available()
        self.device = torch.device("cuda", int(os.environ.get("LOCAL_RANK", 0))) if cuda else torch.device("cpu")
        self.model = build_model(stage.name, cfg.backbone, cfg.init, cfg.weights_path).to(self.device)
        self.opt = torch.optim.Adam(self.model.parameters(), lr=cfg.lr, weight_decay=cfg.weight_decay)
        self.progress = Progress()

    def restore(self) -> None:
        """Continue from ``last.pt`` (a damaged file or weights of another model are refused)."""
        last = self.out / LAST
        try:
            state = torch.load(last, map_location="cpu", weights_only=True)
            self.model.load_state_dict(state["model"])
            self.opt.load_state_dict(state["optimizer"])
            self.progress = Progress(state["epoch"], state["step"], state["global_step"])
        except Exception as exc:
            first = (str(exc).strip().splitlines() or [""])[0][:160]
            raise CheckpointError(f"{last}: cannot resume from it ({type(exc).__name__}: {first}); "
                                  "choose another --out to train anew") from None

    def save_resume_state(self, epoch: int, step: int) -> None:
        """``last.pt``: what resuming at ``(epoch, step)`` needs."""
        if self.rank == 0:
            atomic_save({"model": self.model.state_dict(), "optimizer": self.opt.state_dict(), "epoch": epoch,
                         "step": step, "global_step": self.progress.global_step, "stage": self.stage.name,
                         "config": asdict(self.cfg), **self.identity}, self.out / LAST)

    def save_final(self) -> Path:
        """``model.pt`` (weights, no optimiser); the resume state is then removed."""
        final, last = self.out / FINAL, self.out / LAST
        if self.rank == 0:
            atomic_save({"model": self.model.state_dict(), "stage": self.stage.name, "config": asdict(self.cfg),
                         "epoch": self.cfg.epochs, "global_step": self.progress.global_step, **self.identity}, final)
            if last.exists():
                last.unlink()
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
    state = read_weights(path, "not a checkpoint written by acciturn train")
    missing = [k for k in ("model", "stage", "config") if not isinstance(state, dict) or k not in state]
    if missing:
        raise CheckpointError(f"{path}: not a checkpoint written by acciturn train (no {', '.join(missing)})")
    if state["stage"] not in ("stage1", "stage2"):
        raise CheckpointError(f"{path}: unknown stage {state['stage']!r} (expected stage1 or stage2)")
    cfg = state["config"]
    if not isinstance(cfg, dict) or cfg.get("backbone") not in BACKBONE_NAMES:
        raise CheckpointError(f"{path}: not a checkpoint written by acciturn train (no known backbone in its config)")
    model = build_model(state["stage"], cfg["backbone"], "random")
    load_into(model, state["model"], path, f"a {state['stage']} {cfg['backbone']} model")
    model.eval()
    return model, state
