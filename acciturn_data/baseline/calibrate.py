"""Per-clip calibration of a release with stage-1 predictions, written as a new version.

For every ok clip: ``delta, err = so3.calibrate(R_sfm, R_pred)`` (``R_pred ≈ R_sfm @ delta``);
the new release carries ``R_cali = R_sfm @ delta``, its Euler angles and ``cali_err_deg``,
``calibrated: true``, the stage-1 checkpoint's sha256 and the input as ``parent`` (its name,
version and manifest sha256). The input release is not modified. The numpy part needs no torch.

Versions: a version names one content, so the calibrated release never reuses its parent's
version. By default it is the parent's with the minor number bumped (``0.1.0`` → ``0.2.0``,
:func:`calibrated_version`); an explicit ``version`` must differ from the parent's.
"""

from __future__ import annotations

import hashlib
import json
from pathlib import Path
from typing import Any, Dict, Mapping, Optional

import numpy as np

from .. import so3
from ..errors import CheckpointError, ConfigError
from ..eval.formats import PredictionFormatError
from ..loader import load, open_release
from ..writer import FrameSample, VideoEntry, check_output, write_release


def calibrated_version(parent_version: str) -> str:
    """The default version of a release calibrated from one at ``parent_version``: the minor
    number bumped (``0.1.0`` → ``0.2.0``)."""
    major, minor, _ = (int(v) for v in parent_version.split("."))
    return f"{major}.{minor + 1}.0"


def _check_version(version: str, parent_version: str) -> str:
    if version == parent_version:
        raise ConfigError(f"version {version} is the uncalibrated parent's version; a calibrated release needs its "
                          f"own version (default {calibrated_version(parent_version)})")
    return version


def calibrate_release(
    source: str,
    out_dir: "str | Path",
    predictions: Mapping[str, np.ndarray],
    *,
    version: Optional[str] = None,
    checkpoint_sha256: Optional[str] = None,
    refine: bool = False,
    shard_target_bytes: int = 256 * 1024 * 1024,
    overwrite: bool = False,
) -> Path:
    """Write the calibrated version of release ``source`` to ``out_dir``.

    ``predictions`` maps every sample key to its stage-1 rotation (3×3, camera-from-object in
    the network's frame). ``version`` defaults to :func:`calibrated_version` of the input's and
    may not equal it.
    ``out_dir`` follows :func:`acciturn_data.writer.check_output` (a release of ours is replaced
    only with ``overwrite``; never the input or a folder around it).
    """
    check_output(out_dir, "release", overwrite=overwrite, inputs=[source] if Path(str(source)).exists() else [])
    release = open_release(source)
    version = _check_version(version or calibrated_version(release.version), release.version)
    ds = load(split=None, source=source)
    missing = [k for k in ds.keys if k not in predictions]
    if missing:
        raise PredictionFormatError(f"predictions for {source}", [f"no prediction for sample {k}" for k in missing])
    by_video: Dict[str, list] = {}
    for i, vid in enumerate(ds.video_ids):
        by_video.setdefault(vid, []).append(i)
    R_sfm_all = ds.R_sfm()
    entries = []
    for video in release.videos.to_pylist():
        base = {k: video.get(k) for k in ("video_id", "split", "category", "status", "failure_reason", "source_url", "license",
                                      "num_source_frames", "sfm_registered", "sfm_num_points3d", "sfm_mean_reproj_error_px",
                                      "intrinsics_estimated", "focal_source", "focal_prior_px", "focal_refined_px",
                                      "qa_fov_deg", "qa_step_half_ratio", "qa_focal_perturb_turn_change",
                                      "qa_given_focal_free_ratio")}
        if video["status"] != "ok":
            entries.append(VideoEntry(**base))
            continue
        idx = by_video[video["video_id"]]
        R_pred = np.stack([so3.project_to_so3(np.asarray(predictions[ds.keys[i]], dtype=np.float64)) for i in idx])
        delta, err = so3.calibrate(R_sfm_all[idx], R_pred, refine=refine)
        frames = []
        for i in idx:
            raw = ds.raw(i)
            rec = json.loads(raw["json"])
            frames.append(FrameSample(frame_index=rec["frame_index"], jpeg=raw["jpg"], R_sfm=np.asarray(rec["R_sfm"]),
                                      mask_png=raw.get("mask.png"), R_gt=None if rec["R_gt"] is None else np.asarray(rec["R_gt"]),
                                      K=None if rec["K"] is None else np.asarray(rec["K"]), bbox_xyxy=rec["bbox_xyxy"]))
        entries.append(VideoEntry(**base, frames=frames, delta_R=delta, cali_err_deg=err))
    manifest_sha = hashlib.sha256(release.manifest_raw).hexdigest()
    config = dict(release.manifest["build"]["config"], calibration={"parent_manifest_sha256": manifest_sha, "refine": refine,
                                                                     "stage1_checkpoint_sha256": checkpoint_sha256})
    return write_release(out_dir, entries, name=release.name, version=version,
                         build_config=config, license=release.manifest.get("license"), shard_target_bytes=shard_target_bytes,
                         stage1_checkpoint_sha256=checkpoint_sha256, overwrite=overwrite,
                         parent={"name": release.name, "version": release.version, "manifest_sha256": manifest_sha})


def predict_release(checkpoint: "str | Path", source: str, split: Any = None, batch_size: int = 64,
                    require_stage: Optional[str] = None) -> Dict[str, np.ndarray]:
    """Stage-1 (or stage-2) predictions for every selected sample of a release, by key.
    ``require_stage`` refuses a checkpoint of another stage (calibration needs stage 1)."""
    from tqdm import tqdm

    from .train import load_checkpoint, predict_images

    model, state = load_checkpoint(checkpoint)
    if require_stage and state["stage"] != require_stage:
        raise CheckpointError(f"{checkpoint}: is a {state['stage']} checkpoint; this needs a {require_stage} checkpoint "
                         f"(acciturn train {require_stage})")
    ds = load(split=split, source=source)
    out: Dict[str, np.ndarray] = {}
    for start in tqdm(range(0, len(ds), batch_size), desc="predicting", unit="batch", disable=None):
        idx = range(start, min(start + batch_size, len(ds)))
        R = predict_images(model, state["stage"], [ds[i]["image"] for i in idx], state["config"]["image_size"], batch_size)
        out.update({ds.keys[i]: r for i, r in zip(idx, R)})
    return out
