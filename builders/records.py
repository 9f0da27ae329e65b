"""Frame and clip records for :func:`acciturn_data.writer.write_release`, rebuilt from what a
step holds: a clip's ``result.json`` and crops in a build work folder, or the samples of an
existing release (a new version of it, e.g. the calibrated one).

A frame record is the JSON object ``{frame_index, R_sfm, R_gt, K, bbox_xyxy}`` of a sample's
``.json`` member (and of each frame in ``result.json``): ``R_sfm``/``R_gt`` camera-from-object
3×3 (OpenCV axes), ``K`` the crop's 3×3 intrinsics in pixels, ``bbox_xyxy`` the crop box in
source-frame pixels; ``R_gt`` and ``K`` may be null.
"""

from __future__ import annotations

import json
from dataclasses import fields
from typing import Any, Dict, List, Mapping, Optional, Sequence

import numpy as np

from acciturn_data.writer import FrameSample, VideoEntry

# the clip record's fields a new version of a release carries over (not its frames or calibration)
CLIP_FIELDS = tuple(f.name for f in fields(VideoEntry) if f.name not in ("frames", "delta_R", "cali_err_deg"))


def _matrix(value: Any) -> Optional[np.ndarray]:
    return None if value is None else np.asarray(value)


def frame_sample(record: Mapping[str, Any], jpeg: bytes, mask_png: Optional[bytes]) -> FrameSample:
    """The frame of ``record`` (a frame record, see the module docstring) with its crop's JPEG
    bytes and optional mask PNG bytes."""
    return FrameSample(frame_index=record["frame_index"], jpeg=jpeg, mask_png=mask_png, R_sfm=np.asarray(record["R_sfm"]),
                       R_gt=_matrix(record.get("R_gt")), K=_matrix(record.get("K")), bbox_xyxy=record.get("bbox_xyxy"))


def release_frames(ds: Any, positions: Sequence[int]) -> List[FrameSample]:
    """The frames at ``positions`` of a loaded release (:func:`acciturn_data.load`), from their
    verified raw members, as the writer takes them."""
    frames = []
    for i in positions:
        raw = ds.raw(int(i))
        frames.append(frame_sample(json.loads(raw["json"]), raw["jpg"], raw.get("mask.png")))
    return frames


def clip_fields(video: Mapping[str, Any]) -> Dict[str, Any]:
    """The :data:`CLIP_FIELDS` of a clip's ``videos.parquet`` row (missing ones as ``None``)."""
    return {k: video.get(k) for k in CLIP_FIELDS}
