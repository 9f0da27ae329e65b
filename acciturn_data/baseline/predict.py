"""Predictions of a checkpoint of ``acciturn train``: over a release's samples or a folder of
images, as camera-from-object rotations ``(3, 3)`` (stage 1: the network's own frame; stage 2:
from the decoded Euler angles). Torch is imported when a function runs, not with the module."""

from __future__ import annotations

from pathlib import Path
from typing import Any, Callable, Dict, List, Optional, Tuple

import numpy as np

from .. import load
from ..errors import CheckpointError, ConfigError, MissingDataError

IMAGE_SUFFIXES = (".jpg", ".jpeg", ".png")


Predictor = Callable[[List[Any]], np.ndarray]


def predictor(checkpoint: "str | Path", require_stage: Optional[str] = None,
              batch_size: int = 64) -> Tuple[Predictor, str]:
    """The checkpoint as a function of PIL images → rotations ``(B, 3, 3)`` (inputs letterboxed
    to the checkpoint's training size), and its stage. ``require_stage`` refuses a checkpoint of
    another stage (calibration needs stage 1)."""
    from .inference import load_checkpoint, predict_images

    model, state = load_checkpoint(checkpoint)
    if require_stage and state["stage"] != require_stage:
        raise CheckpointError(f"{checkpoint}: is a {state['stage']} checkpoint; this needs a {require_stage} checkpoint "
                              f"(acciturn train {require_stage})")
    stage, size = state["stage"], state["config"]["image_size"]
    return (lambda images: predict_images(model, stage, images, size, batch_size)), stage


def predict_release(checkpoint: "str | Path", source: str, split: Any = None, batch_size: int = 64,
                    require_stage: Optional[str] = None) -> Dict[str, np.ndarray]:
    """Stage-1 (or stage-2) predictions for every selected sample of a release, by key.
    ``require_stage`` refuses a checkpoint of another stage (calibration needs stage 1)."""
    from ..progress import bar

    fn, _ = predictor(checkpoint, require_stage, batch_size)
    ds = load(split=split, source=source)
    out: Dict[str, np.ndarray] = {}
    for start in bar(range(0, len(ds), batch_size), desc="predicting", unit="batch"):
        idx = range(start, min(start + batch_size, len(ds)))
        out.update({ds.keys[i]: r for i, r in zip(idx, fn([ds[i]["image"] for i in idx]))})
    return out


def image_files(folder: "str | Path") -> List[Path]:
    """The images (``.jpg``, ``.jpeg``, ``.png``, any case) directly in ``folder``, sorted;
    :class:`~acciturn_data.errors.MissingDataError` when it is not a folder."""
    folder = Path(folder)
    if not folder.is_dir():
        raise MissingDataError(f"{folder}: no such folder of images")
    return sorted(p for p in folder.iterdir() if p.suffix.lower() in IMAGE_SUFFIXES)


def predict_folder(checkpoint: "str | Path", folder: "str | Path") -> Tuple[List[str], np.ndarray]:
    """Predictions for the images of ``folder`` (:func:`image_files`): their file stems as ids
    and the rotations ``(N, 3, 3)``."""
    from PIL import Image

    files = image_files(folder)
    fn, _ = predictor(checkpoint)
    return [p.stem for p in files], fn([Image.open(p).convert("RGB") for p in files])


def write_predictions(checkpoint: "str | Path", out: "str | Path", *, images: Optional["str | Path"] = None,
                      release: Optional[str] = None, split: Any = "test") -> int:
    """Predict the images of folder ``images`` (ids: file stems) or the ``split`` of
    ``release`` (ids: sample keys), exactly one of the two, and write them to ``out`` in the
    evaluator's format (:func:`acciturn_data.eval.formats.write_rotations`); returns their number."""
    from ..eval.formats import write_rotations

    if (images is None) == (release is None):
        raise ConfigError("give either images (--images DIR) or release (--release SOURCE)")
    if release is not None:
        preds = predict_release(checkpoint, release, split=split)
        ids, R = list(preds), np.stack(list(preds.values())) if preds else np.zeros((0, 3, 3))
    else:
        ids, R = predict_folder(checkpoint, images)
    write_rotations(out, ids, R)
    return len(ids)
