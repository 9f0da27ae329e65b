"""``acciturn calibrate``: per-clip calibration of a release with stage-1 predictions, written
as a new version of the release.

For every ok clip: ``delta, err = so3.calibrate(R_sfm, R_pred)`` (``R_pred ≈ R_sfm @ delta``);
the new release carries ``R_cali = R_sfm @ delta``, its Euler angles and ``cali_err_deg``,
``calibrated: true``, the stage-1 checkpoint's sha256 and the input as ``parent`` (its name,
version and manifest sha256). The input release is not modified. :func:`calibrate_release`
needs no torch; the predictions of a checkpoint come from
:func:`acciturn_data.baseline.predict.predict_release`.

Versions: a version names one content, so the calibrated release never reuses its parent's
version. By default it is the parent's with the minor number bumped (``0.1.0`` → ``0.2.0``,
:func:`calibrated_version`); an explicit ``version`` must differ from the parent's.
"""

from __future__ import annotations

import argparse
from pathlib import Path
from typing import Any, Mapping, Optional

import numpy as np

from acciturn_data import load, open_release, so3
from acciturn_data.errors import ConfigError
from acciturn_data.hashing import sha256_bytes, sha256_file
from acciturn_data.partition import group_positions
from acciturn_data.outputs import check_output
from acciturn_data.writer import VideoEntry, write_release

from .records import clip_fields, release_frames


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
    ``out_dir`` follows :func:`acciturn_data.outputs.check_output` (a release of ours is replaced
    only with ``overwrite``; never the input or a folder around it).
    """
    check_output(out_dir, "release", overwrite=overwrite, inputs=[source] if Path(str(source)).exists() else [])
    release = open_release(source)
    version = _check_version(version or calibrated_version(release.version), release.version)
    ds = load(split=None, source=source)
    missing = [k for k in ds.keys if k not in predictions]
    if missing:
        from acciturn_data.eval.formats import PredictionFormatError

        raise PredictionFormatError(f"predictions for {source}", [f"no prediction for sample {k}" for k in missing])
    by_video = group_positions(ds.video_ids)
    R_sfm_all = ds.R_sfm()
    entries = []
    for video in release.videos.to_pylist():
        base = clip_fields(video)
        if video["status"] != "ok":
            entries.append(VideoEntry(**base))
            continue
        idx = by_video[video["video_id"]]
        R_pred = np.stack([so3.project_to_so3(np.asarray(predictions[ds.keys[i]], dtype=np.float64)) for i in idx])
        delta, err = so3.calibrate(R_sfm_all[idx], R_pred, refine=refine)
        entries.append(VideoEntry(**base, frames=release_frames(ds, idx), delta_R=delta, cali_err_deg=err))
    manifest_sha = sha256_bytes(release.manifest_raw)
    config = dict(release.manifest["build"]["config"], calibration={"parent_manifest_sha256": manifest_sha, "refine": refine,
                                                                     "stage1_checkpoint_sha256": checkpoint_sha256})
    return write_release(out_dir, entries, name=release.name, version=version,
                         build_config=config, license=release.manifest.get("license"), shard_target_bytes=shard_target_bytes,
                         stage1_checkpoint_sha256=checkpoint_sha256, overwrite=overwrite,
                         parent={"name": release.name, "version": release.version, "manifest_sha256": manifest_sha})


def calibrate_with_checkpoint(source: str, out_dir: "str | Path", checkpoint: "str | Path", *,
                              version: Optional[str] = None, refine: bool = False, overwrite: bool = False) -> Path:
    """Predict every sample of ``source`` with the stage-1 ``checkpoint`` (needs torch; another
    stage's checkpoint is refused) and write the calibrated release to ``out_dir``. The output
    is checked before anything is predicted."""
    check_output(out_dir, "release", overwrite=overwrite, inputs=[source, checkpoint])
    from acciturn_data.baseline.predict import predict_release

    preds = predict_release(checkpoint, source, split=None, require_stage="stage1")
    return calibrate_release(source, out_dir, preds, version=version, checkpoint_sha256=sha256_file(checkpoint),
                             refine=refine, overwrite=overwrite)


def register(sub: Any) -> None:
    """``acciturn calibrate`` (entry point ``acciturn.commands``)."""
    p = sub.add_parser("calibrate", help="calibrate a release with a stage-1 checkpoint (writes a new version)")
    p.add_argument("--release", required=True, metavar="SOURCE", help="the uncalibrated release")
    p.add_argument("--checkpoint", required=True, metavar="FILE", help="a stage-1 model.pt of acciturn train")
    p.add_argument("--out", required=True, metavar="DIR", help="folder of the calibrated release")
    p.add_argument("--version", default=None,
                   help="version of the calibrated release (default: the input's with the minor number bumped; "
                        "never the input's own)")
    p.add_argument("--refine", action="store_true", help="Procrustes refinement after the candidate search")
    p.add_argument("--overwrite", action="store_true", help="replace a release written earlier at --out")

    def run(args: argparse.Namespace) -> int:
        from acciturn_data.summary import release_summary

        out = calibrate_with_checkpoint(args.release, args.out, args.checkpoint, version=args.version, refine=args.refine,
                                        overwrite=args.overwrite)
        print(f"calibrated release written to {out}")
        print(release_summary(str(out)))
        return 0

    p.set_defaults(func=run)
