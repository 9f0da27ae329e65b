"""What one clip's SfM is asked to do (:class:`SfmJob`, :class:`SfmOptions`) and what it returns
(:class:`SfmResult`)."""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Dict, List, Optional, Sequence, Tuple

import numpy as np

from ..intrinsics import SourceCamera
from ..qa import QAOptions

CropToSource = Tuple[float, float, float]  # (s, x0, y0): x_src = x_crop / s + x0, y_src = y_crop / s + y0


@dataclass
class SfmOptions:
    """SfM settings (defaults are the tuned ones from ENVIRONMENT.md)."""

    features: str = "sift"  # sift | aliked+lightglue
    overlap: int = 10
    exhaustive_max_frames: int = 150
    fallback_share: float = 0.9
    # the exhaustive fallback matches in full only the pairs whose samples of this many
    # largest-scale SIFT features agree on pair_screen_min_agreeing mutual nearest neighbours,
    # and each image's pair_screen_keep_per_image best (builders.sfm.pairs; 0 features: every
    # pair). On templeRing's exhaustive matches every pair that verifies with 50 inliers or
    # more agrees on 12 of 512 or more
    pair_screen_features: int = 512
    pair_screen_min_agreeing: int = 12
    pair_screen_keep_per_image: int = 5
    mapper: str = "incremental"  # incremental | global
    sift_peak_threshold: float = 0.002
    max_num_features: int = 8192
    # SIFT's pyramid: COLMAP's defaults, kept. Cheaper settings measured on templeRing (K withheld,
    # 47 views of 640 px, 1 thread): detection on images resized to 512 px (``sift_max_image_size``)
    # cut the SIFT time by a third, at 0.90° through the builder but 1.06° on the full frames
    # (0.95° native; the test's limit is 1.0°); starting at the native octave (``sift_first_octave``
    # 0 instead of the 2x upsampled -1) was 4x cheaper but 1.25°; one orientation per keypoint
    # (``sift_max_num_orientations`` 1) cut keypoints by 12% but moved a duck render from under
    # 1.0° to 1.10°. The finest, upsampled octave carries the accurate keypoints.
    sift_first_octave: int = -1
    sift_max_image_size: int = -1  # pycolmap's: no resizing
    sift_max_num_orientations: int = 2
    init_min_num_inliers: int = 30
    abs_pose_min_num_inliers: int = 15
    init_min_tri_angle: float = 6.0
    num_threads: int = 1  # one thread: COLMAP's result is then reproducible run to run
    max_keypoints_learned: int = 2048
    aliked_model: str = "aliked-n16"  # or aliked-n16rot (rotation-robust), both shipped
    seed: int = 0
    focal_perturbation: float = 0.2  # camera check: restart bundle adjustment from f·(1 ± this)
    # scale (work-frame pixels) of the Cauchy loss of the last bundle adjustment and of the camera
    # checks' refits (builders.sfm.refine); 0 keeps COLMAP's squared loss. On the synthetic-cars
    # sets 0.35-0.7 px (about the median residual) all cut the median rotation error by a third.
    robust_loss_px: float = 0.5
    # wall-clock seconds one clip's SfM may take; past it the clip is recorded "gave up: budget".
    # 240 s is 4x the 60 s worst case per 100 frames this stage is held to on 2 cores.
    time_budget_s: float = 240.0


@dataclass
class SfmJob:
    """One clip's SfM.

    ``image_dir``/``names``: the images features are detected on (crops, or the source frames
    themselves when ``to_source`` is None); ``to_source[name] = (s, x0, y0)`` maps crop pixels to
    source-frame pixels. ``camera`` is the clip's source camera; ``work`` the folder SfM writes
    (database, models, result); ``mask_dir`` COLMAP masks ``<mask_dir>/<name>.png`` (0 = ignore).
    ``qa``: the build's QA settings; SfM judges its camera by them when it decides to restart and
    where it refits the focal, as QA later judges the clip. ``positions``: each name's position in
    the clip's frames as sampled, the frame numbers QA judges steps by (:func:`builders.qa.judge`);
    None: their positions in ``names``.
    """

    image_dir: Path
    names: List[str]
    camera: SourceCamera
    work: Path
    opts: SfmOptions = field(default_factory=SfmOptions)
    mask_dir: Optional[Path] = None
    to_source: Optional[Dict[str, CropToSource]] = None
    qa: QAOptions = field(default_factory=QAOptions)
    positions: Optional[List[int]] = None

    def to_dict(self) -> Dict[str, Any]:
        """Plain JSON-able form (paths as strings), for the child process."""
        from dataclasses import asdict

        return {"image_dir": str(self.image_dir), "names": list(self.names), "camera": self.camera.to_dict(),
                "work": str(self.work), "opts": asdict(self.opts),
                "mask_dir": str(self.mask_dir) if self.mask_dir else None,
                "to_source": {k: list(v) for k, v in self.to_source.items()} if self.to_source else None,
                "qa": asdict(self.qa), "positions": list(self.positions) if self.positions is not None else None}

    @classmethod
    def from_dict(cls, d: Dict[str, Any]) -> "SfmJob":
        return cls(Path(d["image_dir"]), list(d["names"]), SourceCamera(**d["camera"]), Path(d["work"]),
                   SfmOptions(**d["opts"]), Path(d["mask_dir"]) if d["mask_dir"] else None,
                   {k: tuple(v) for k, v in d["to_source"].items()} if d["to_source"] else None,
                   QAOptions(**d["qa"]), d.get("positions"))


@dataclass
class SfmResult:
    """Outcome for one clip; ``R`` maps image name → 3×3 cam_from_world rotation.

    ``camera``: the source camera as used (``given``, ``focal_prior_px``, ``focal_source``),
    ``focal_refined_px`` (the focal of the returned model, = the given ``fx`` when fixed),
    ``K`` (3×3, source-frame pixels), ``attempts`` (one entry per mapping start) and ``checks``
    (:class:`builders.sfm.checks.CameraChecks` as a dict). ``motion_px`` maps each registered
    image to how far the object moved in the images since each of the registered frames before
    it, nearest first (work-frame pixels, None where not measured; :func:`builders.sfm.mapping.image_motion_px`).
    """

    ok: bool
    reason: Optional[str] = None
    registered: int = 0
    num_images: int = 0
    num_points3d: int = 0
    mean_reproj_error_px: Optional[float] = None
    matching: str = ""
    verified_pairs: int = 0
    R: Dict[str, List[List[float]]] = field(default_factory=dict)
    timings_s: Dict[str, float] = field(default_factory=dict)
    camera: Dict[str, Any] = field(default_factory=dict)
    motion_px: Dict[str, List[Optional[float]]] = field(default_factory=dict)

    def rotations(self, names: Sequence[str]) -> np.ndarray:
        return np.asarray([self.R[n] for n in names], dtype=np.float64)
