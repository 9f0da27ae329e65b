"""Geometric quality checks of a clip's SfM rotations (a full registration count can hide
wrong poses).

Before the checks, :func:`consistent_frames` cuts the registered rotations at every *break*: a
step whose rotation vector fits none of its neighbours' (two right runs of poses joined by a
wrong relative pose, which would put an error into every relative rotation across it); only the
largest run goes on, the other frames are dropped and counted. A stop (the object standing
still for a while: a car yielding, a plane at a holding point) is no break: its *still steps*
(:func:`still_steps`: turning less than ``still_step_share`` of the clip's rate while the images
barely move, in runs that hold one pose in the rotations and in the images) are left out of the
rate comparison and of the turn statistics below. Then:

* registered share (of the run kept) ≥ ``min_registered_share``, or else a turn of at least
  ``min_partial_turn_deg`` (a partial clip);
* mean reprojection error ≤ ``max_reproj_error_px``;
* rotation steps between consecutive registered frames agree with their neighbours: the share
  of steps differing from the median of the 11-step window around them by more than ``max(step_abs_tol_deg,
  step_rel_tol · median)`` must stay ≤ ``max_step_outlier_share``;
* no step between consecutive frames exceeds ``max(max_jump_deg, max_jump_ratio · median)``
  (a jump is the signature of a front/rear flip);
* for turning clips (median step ≥ 0.5°), the rotation axes of consecutive steps agree: the mean
  resultant length of the sign-aligned unit axes ≥ ``min_axis_consistency``;
* for turning clips, the median steps of the first and the second half of the clip agree within a
  factor ``max_step_half_ratio`` (a reconstruction bent or split between its halves; real speed
  changes of a turning car stay well within it);
* for turning clips, the relative angle grows with frame distance as the turn adds up
  (:func:`turn_path_ratio` ≥ ``min_turn_path_ratio``; a drifting or folded reconstruction).

Camera checks (:class:`CameraChecks`, measured by :func:`builders.sfm.camera_checks`; a wrong focal length gives a
smooth, consistent turn of the wrong size that the checks above accept):

* the refined focal's horizontal field of view lies in [``min_fov_deg``, ``max_fov_deg``] and is
  not pinned at COLMAP's focal bounds;
* unknown camera, turning clip: bundle adjustment restarted from the focal perturbed by ±20%
  returns to it (within ``max_focal_perturb_focal_change``) and changes the per-frame turn by at
  most ``max_focal_perturb_turn_change`` (relative; changes below
  ``min_focal_perturb_turn_change_deg`` always pass); otherwise the images do not determine the
  rotation;
* unknown camera, turning clip: bundle adjustment with the focal *fixed* ``fixed_focal_factor``
  away explains the images as well (``fixed_focal_chi2`` ≤ ``max_ambiguous_chi2``, a
  likelihood-ratio test over the model's observations) with a turn per frame at least
  ``min_ambiguous_turn_change`` different: the images do not determine the rotations;
* given camera: with its focal set free, bundle adjustment keeps it within
  ``max_given_focal_disagreement`` (relative) of the given value; or the move explains the images
  hardly better (the relative drop of the reprojection error per unit of ``|ln(focal ratio)|``
  stays below ``min_given_focal_error_slope``) *and* either leaves the rotations as they were (the
  turn per frame changes by at most ``max_given_focal_free_turn_change``) or lowers the error by
  less than ``min_given_focal_error_gain`` (a free focal that drifts on a flat cost). Otherwise the
  given intrinsics disagree with the images and the rotations depend on them. A free focal more
  than ``max_given_focal_free_ratio`` away either way is disagreement whatever the error: on the
  nearly orthographic views of a small object, a depth-reversed model (the object turning the
  other way, 90° off on synthetic-cars) fits the tracks about as well, and only with a focal 5-10x
  the given one; right clips of the same builds moved it at most 3.3x, so the bound is 4. Measured on renders
  and templeSparseRing: true focals that drift when freed gave error drops of 0.2-2.8%, slopes
  0.005-0.03 and, where the drop exceeded 1%, turn changes of 1%; focals given at half the truth
  gave drops of 2.8-65%, slopes 0.04-1.0 and turn changes of 5.4-26%.
* a model cut at breaks: adjusted again without the cut frames, the kept frames' relative
  rotations move by at most ``max_cut_refit_change_deg`` (median over pairs,
  ``cut_refit_change_deg``); a larger move means wrong frames held the kept ones where they are.
  Judged last: a camera that disagrees with the images moves them too, and is named instead.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, fields
from typing import Any, Dict, Optional, Sequence, Tuple

import numpy as np
from scipy.spatial.transform import Rotation

from acciturn_data import so3

from .intrinsics import MAX_FOV_WITH_DISTORTION_DEG, PLAUSIBLE_FOV_DEG


@dataclass
class QAOptions:
    min_registered_share: float = 0.8
    max_reproj_error_px: float = 2.0
    step_abs_tol_deg: float = 2.0
    step_rel_tol: float = 0.5
    max_step_outlier_share: float = 0.15
    min_axis_consistency: float = 0.8
    max_jump_deg: float = 30.0
    max_jump_ratio: float = 8.0
    max_step_half_ratio: float = 3.0
    min_fov_deg: float = PLAUSIBLE_FOV_DEG[0]
    max_fov_deg: float = PLAUSIBLE_FOV_DEG[1]
    max_focal_perturb_turn_change: float = 0.05
    min_focal_perturb_turn_change_deg: float = 0.02  # below this absolute change the turn counts as stable
    max_focal_perturb_focal_change: float = 0.1  # relative; a focal that does not return is not determined
    max_given_focal_disagreement: float = 0.25
    # a given focal that, set free, moves further than this factor either way is not the model's
    # camera, whatever the error says (a depth-reversed model fits only a far longer focal)
    max_given_focal_free_ratio: float = 4.0
    # reprojection-error drop per unit of |ln(focal ratio)| that makes a moved free focal evidence
    min_given_focal_error_slope: float = 0.06
    max_given_focal_free_turn_change: float = 0.045  # relative change of the turn per frame, focal set free
    min_given_focal_error_gain: float = 0.01  # ... counted only with at least this drop of the reprojection error
    max_fov_with_distortion_deg: float = MAX_FOV_WITH_DISTORTION_DEG  # the upper bound when a radial term is fitted
    # unknown camera: bundle adjustment with the focal fixed at f·factor and f/factor; a refit that
    # explains the images as well (its rise of the squared error, in units of the model's own noise
    # per observation, ≤ this: the 99% quantile of χ² with one degree of freedom) but turns them
    # differently is ambiguity
    fixed_focal_factor: float = 1.5
    max_ambiguous_chi2: float = 6.63
    min_ambiguous_turn_change: float = 0.05
    # a model cut at breaks, adjusted again without the cut frames: the kept frames' relative
    # rotations may move by at most this (degrees, median over pairs), the order of a right
    # clip's median error; on the synthetic-cars builds 31 of 40 cut clips moved 0.01-1.33°, the
    # others 1.66° and 2.26-7.55° (docs/benchmarks.md)
    max_cut_refit_change_deg: float = 2.0
    # steps between registered frames further apart than this many frames are not steps
    max_step_gap: int = 3
    # direct over summed turn between frames whose summed turn is 20-150°: the 5th percentile must reach 0.85
    # (the turn summed over chords of about 20°, see turn_path_ratio)
    path_ratio_min_deg: float = 20.0
    path_ratio_chord_deg: float = 20.0
    path_ratio_quantile: float = 0.05
    min_turn_path_ratio: float = 0.85
    # a clip with fewer than min_registered_share of its frames registered ships them when they pass
    # every check and span at least this turn (degrees, over linked steps)
    min_partial_turn_deg: float = 90.0
    # a step across g frames whose rotation vector differs from g times its neighbours' median
    # per-frame vector by more than max(break_step_deg, break_step_ratio · median step per frame)
    # degrees breaks the chain of poses (see consistent_frames)
    break_step_deg: float = 10.0
    break_step_ratio: float = 2.0
    break_max_bridged_frames: int = 3  # misregistered frames dropped alone when the step across them fits
    # a step where the turn per frame (median over the break_rate_window judged steps before it
    # against the same after it) changes by more than this factor breaks the chain as well: a
    # turning object's rate changes over many frames, a model whose far side turns at half the
    # rate from one step on joined a right run to a wrong one (see consistent_frames)
    break_rate_ratio: float = 2.0
    break_rate_window: int = 5
    # a step turning less than this share of the clip's turn per frame, while its images move less
    # than this share of the turning steps', is *still* (see still_steps): the object stopped. A
    # wrong model's far side turns at half the rate or more; a stop measures only the poses' jitter
    still_step_share: float = 0.25


# a clip whose steps turn less than this per frame (degrees) is not turning: its steps are noise
MIN_TURN_DEG = 0.5


def still_steps(R: np.ndarray, frame_indices: np.ndarray, pair: np.ndarray,
                opts: QAOptions = QAOptions(), motion_px: Optional[np.ndarray] = None) -> np.ndarray:
    """Which steps ``pair`` (the earlier registered frame of each, as :func:`_steps` gives them)
    of the rotations ``R`` ``(K, 3, 3)`` at ``frame_indices`` are *still*, as a boolean mask over
    ``pair``: the object stopped (a car yielding at a roundabout, a plane at a holding point).

    ``motion_px`` ``(K, W)``: how far the object moved in the images, ``motion_px[k, d]`` from
    registered frame ``k - 1 - d`` to ``k`` (the median displacement of their shared points,
    :func:`builders.sfm.mapping.image_motion_px`, any pixel unit; NaN where not measured). With
    ``m`` the clip's turn per frame (the median of the steps turning at least
    :data:`MIN_TURN_DEG`), ``s = still_step_share`` and ``p`` the median image motion per frame
    of those steps, a step is still when it turns less than ``2 s m`` and less than ``s m`` by
    its own turn or by the turn per frame from the frame before it to the frame after (the
    three-step chord averages the poses' jitter down), and its images moved less than ``s p``
    per frame; and the run of still steps it belongs to, from its first frame to its last,
    turns at most ``max(step_abs_tol_deg, s m)`` and moves in the images less than ``s p`` over
    every stretch of at most ``W`` frames. A stop is one pose held: small steps that add up,
    in the rotations (a drift) or in the images (a model frozen while the object turned on), are
    no stop.

    The rotations alone cannot tell a stop from a model whose far side collapsed onto nearly one
    pose while the object turned: the images can. So none is still without ``motion_px``, where
    it is NaN, or when no step turns :data:`MIN_TURN_DEG`; the turn statistics, the rate
    comparison and the turn span leave still steps out, so that a stop neither lowers the
    clip's turn per frame nor reads as a change of its rate."""
    pair, idx = np.asarray(pair, dtype=int), np.asarray(frame_indices)
    none = np.zeros(len(pair), dtype=bool)
    if not len(pair) or motion_px is None:
        return none
    motion = np.asarray(motion_px, dtype=np.float64)
    if motion.ndim != 2 or len(motion) != len(R) or motion.shape[1] < 1:
        raise ValueError(f"motion_px must be ({len(R)}, W), one row per registered frame; got {motion.shape}")
    gap = idx[pair + 1] - idx[pair]
    own = so3.angle_of(so3.relative(R[pair + 1], R[pair])) / gap
    moved = motion[pair + 1, 0] / gap
    moving = (own >= MIN_TURN_DEG) & np.isfinite(moved) & np.isfinite(own)
    if not moving.any():
        return none
    linked = np.zeros(len(R), dtype=bool)
    linked[pair] = True
    a = np.where(linked[np.maximum(pair - 1, 0)] & (pair > 0), pair - 1, pair)
    b = np.where(linked[np.minimum(pair + 1, len(R) - 1)] & (pair + 2 < len(R)), pair + 2, pair + 1)
    chord = so3.angle_of(so3.relative(R[b], R[a])) / (idx[b] - idx[a])
    share, rate, pixels = opts.still_step_share, float(np.median(own[moving])), float(np.median(moved[moving]))
    with np.errstate(invalid="ignore"):  # NaN: not measured, not still
        still = (own < 2 * share * rate) & (np.minimum(own, chord) < share * rate) & (moved < share * pixels)
    held_deg = max(opts.step_abs_tol_deg, share * rate)
    k = 0
    while k < len(pair):  # every run of still steps: one pose held, in the rotations and the images
        if not still[k]:
            k += 1
            continue
        end = k
        while end + 1 < len(pair) and still[end + 1] and pair[end + 1] == pair[end] + 1:
            end += 1
        first, last = pair[k], pair[end] + 1  # registered frames
        held = so3.angle_of(so3.relative(R[last], R[first])) <= held_deg
        for start in range(first, last, motion.shape[1]):  # stretches of at most W frames
            stop = min(start + motion.shape[1], last)
            held = held and bool(motion[stop, stop - start - 1] < share * pixels)
        if not held:
            still[k:end + 1] = False
        k = end + 1
    return still if not still.all() else none


def motion_matrix(rows: Sequence[Optional[Sequence[Optional[float]]]]) -> np.ndarray:
    """The ``motion_px`` ``(K, W)`` of :func:`still_steps` from one row per registered frame as
    :func:`builders.sfm.mapping.image_motion_px` gives them (nearest earlier frame first, None or
    a missing row where not measured), NaN-padded to the longest row."""
    width = max([1] + [len(r) for r in rows if r])
    out = np.full((len(rows), width), np.nan)
    for k, row in enumerate(rows):
        if row:
            out[k, : len(row)] = [np.nan if v is None else v for v in row]
    return out


def per_frame_turn_deg(R: np.ndarray) -> float:
    """The clip's turn per frame: the median angle (degrees) of the steps ``R_k R_{k-1}ᵀ`` between
    consecutive rotations ``(K, 3, 3)``; 0 for fewer than two rotations."""
    steps = so3.angle_of(so3.relative(R[1:], R[:-1]))
    return float(np.median(steps)) if len(steps) else 0.0


def sign_aligned(v: np.ndarray) -> np.ndarray:
    """Rows of ``v`` ``(N, 3)`` (rotation vectors or unit axes) with their signs flipped to agree
    with the longest row: ``v_i · sign(v_i · v_max)``; a row orthogonal to it becomes zero. An
    axis and its negative describe the same turn; aligned, they can be averaged."""
    ref = v[np.argmax(np.linalg.norm(v, axis=1))]
    return v * np.sign(v @ ref)[:, None]


def _steps(R: np.ndarray, frame_indices: np.ndarray, max_gap: int
           ) -> Tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """``(pair, angle_deg, gap, rel)`` for consecutive registered frames at most ``max_gap``
    frame indices apart: the index of the earlier frame of each pair, the step angle, the gap in
    frames, and the relative rotations ``R_k R_{k-1}ᵀ``. Wider gaps are left out: across them the
    turn may have passed half a revolution, so the angle no longer measures it."""
    gaps = np.diff(frame_indices)
    pair = np.nonzero((gaps >= 1) & (gaps <= max_gap))[0]
    rel = so3.relative(R[pair + 1], R[pair])  # camera k-1 to camera k
    return pair, so3.angle_of(rel), gaps[pair], rel


def _local_median(v: np.ndarray, k: int, usable: np.ndarray, half_window: int = 5) -> Optional[np.ndarray]:
    """Component-wise median of the usable rows of ``v`` within ``half_window`` rows of row ``k``,
    row ``k`` left out; None when there are none."""
    window = [j for j in range(max(0, k - half_window), min(len(v), k + half_window + 1)) if j != k and usable[j]]
    return np.median(v[window], axis=0) if window else None


def consistent_frames(R: np.ndarray, frame_indices: Optional[np.ndarray] = None,
                      opts: QAOptions = QAOptions(),
                      motion_px: Optional[np.ndarray] = None) -> Tuple[np.ndarray, Dict[str, Any]]:
    """``(keep, stats)``: which of the registered rotations ``(K, 3, 3)`` (frame order) form the
    clip's largest run of poses that hang together, as a boolean mask ``(K,)``.

    An object turning about one axis before a still camera (or a camera orbiting a still object)
    turns each frame by nearly the same rotation in the camera's frame, so the rotation vectors of
    consecutive steps change slowly. A step across ``g`` frames whose rotation vector differs from
    ``g`` times the median per-frame vector of its ±5 neighbours by more than ``max(break_step_deg,
    break_step_ratio · median step)`` is no motion of a rigid object: the mapper joined two runs of
    poses with a wrong relative pose (a front/rear flip, misregistered frames). A wrong relative
    pose is one angle whatever the gap, so the difference is in degrees, not per frame. Poses on
    either side are each right; together they are off by the break. Steps across more than
    ``max_step_gap`` frames are not judged (the turn may pass half a revolution there), nor is a
    step with no judged step among its ±5 neighbours (nothing to compare it with).

    A *rate jump* breaks the chain too (:func:`_rate_jumps`): in a turning clip, the step where
    the turn per frame over the ``break_rate_window`` judged steps before it and over as many
    after it differ by more than ``break_rate_ratio`` (placed where the steps around it split
    into two runs of the most uniform rates; a cut across it is never bridged). A car's rate of
    turn changes over many frames; a model whose far side turns at half the rate from one step
    on, each side smooth, has no single step out of line with its neighbours, yet joins a right
    run to a wrong one. Still steps (:func:`still_steps`: the object stopped, by its rotations and
    by ``motion_px``, the images' motion per registered frame) are left out of the windows, so a
    clip that stops and turns on at its rate is not cut at the stop.

    The rotations are cut at every break into runs. A run of at most
    ``break_max_bridged_frames`` frames between two others is dropped when the step from the run
    before it to the run after it fits (misregistered frames in a right clip); the run with the
    most frames is kept. The others would poison every relative rotation across the break.

    ``stats``: ``break_steps`` (steps that broke the chain, rate jumps included),
    ``max_step_residual_deg`` (the largest step's difference from its neighbours, degrees),
    ``max_rate_ratio`` (the largest change of the turn per frame across a step, as a factor ≥ 1)
    and ``frames_inconsistent`` (frames not kept)."""
    K = len(R)
    idx = np.arange(K) if frame_indices is None else np.asarray(frame_indices)
    keep = np.ones(K, dtype=bool)
    stats: Dict[str, Any] = {"break_steps": 0, "max_step_residual_deg": 0.0, "max_rate_ratio": 1.0,
                             "frames_inconsistent": 0}
    if K < 4:
        return keep, stats
    pair, _, pair_gaps, rel = _steps(R, idx, opts.max_step_gap)  # the steps judged; the others are not
    judged = np.zeros(K - 1, dtype=bool)
    judged[pair] = True
    v, gaps = np.zeros((K - 1, 3)), np.ones(K - 1, dtype=int)
    v[pair], gaps[pair] = np.degrees(so3.axis_angle_from_matrix(rel)), pair_gaps  # rotation vectors, degrees
    per_frame = v / gaps[:, None]

    def residual(step: np.ndarray, gap: int, k: int, usable: np.ndarray) -> float:
        m = _local_median(per_frame, k, usable)
        return math.inf if m is None else float(np.linalg.norm(step - gap * m))

    res = np.array([residual(v[k], gaps[k], k, judged) if judged[k] else 0.0 for k in range(len(v))])
    judged &= np.isfinite(res)  # a step with no judged neighbour has nothing to be judged against
    res[~judged] = 0.0
    calm = judged & (res <= opts.break_step_deg)  # the turn per frame from steps that are no break
    norms = np.linalg.norm(per_frame[calm if calm.any() else judged], axis=1) if judged.any() else np.zeros(1)
    tol = max(opts.break_step_deg, opts.break_step_ratio * float(np.median(norms)))
    broken = judged & (res > tol)
    rate, usable = np.linalg.norm(per_frame, axis=1), judged & ~broken
    usable[usable] = ~still_steps(R, idx, np.flatnonzero(usable), opts, motion_px)  # a stop is no change of the rate
    jumps, max_rate_ratio = _rate_jumps(rate, usable, opts)
    broken |= jumps
    stats.update(break_steps=int(broken.sum()), max_step_residual_deg=float(res.max()), max_rate_ratio=max_rate_ratio)
    if not broken.any():
        return keep, stats
    cuts = np.flatnonzero(broken) + 1  # a run starts after every broken step
    runs = [list(r) for r in np.split(np.arange(K), cuts)]
    fine = judged & ~broken

    def bridges(a: int, c: int) -> bool:
        """Whether the step from frame ``a`` to frame ``c`` (positions) fits the turn around ``a``."""
        gap = int(idx[c] - idx[a])
        if gap > opts.max_step_gap + opts.break_max_bridged_frames or jumps[a:c].any():
            return False  # too far, or across a change of the rate: the runs do not turn alike
        step = np.degrees(so3.axis_angle_from_matrix(so3.relative(R[c], R[a])))
        return residual(step, gap, min(a, len(v) - 1), fine) <= tol

    joined = [runs[0]]
    i = 1
    while i < len(runs):
        skipped, nxt = 0, None
        for j in range(i + 1, len(runs)):  # drop runs[i:j] if the step across them fits
            skipped += len(runs[j - 1])
            if skipped > opts.break_max_bridged_frames:
                break
            if bridges(joined[-1][-1], runs[j][0]):
                nxt = j
                break
        if nxt is None:
            joined.append(runs[i])
            i += 1
        else:
            joined[-1] = joined[-1] + runs[nxt]
            i = nxt + 1
    best = max(joined, key=len)  # the first of the largest
    keep[:] = False
    keep[best] = True
    stats["frames_inconsistent"] = int(K - keep.sum())
    return keep, stats


def _rate_jumps(rate: np.ndarray, usable: np.ndarray, opts: "QAOptions") -> Tuple[np.ndarray, float]:
    """``(jumps, max_ratio)``: the steps (boolean over ``rate``, the turn per frame of each step in
    degrees) where the turn per frame jumps, and the largest ratio seen. For each usable step with
    ``w = break_rate_window`` usable steps on either side, the ratio of the larger to the smaller
    of the two sides' median rates. Where consecutive usable steps exceed ``break_rate_ratio``
    (windows that straddle the change all do; a dip under it of fewer than ``w`` steps does not
    part them), the jump is the step, within ``w`` of them, that splits the steps around
    them into two runs of the most uniform rates (least absolute deviation of the log rates from
    each side's median). Clips turning less than 0.5° per frame (still ones,
    whose steps are noise) have none."""
    jumps = np.zeros(len(rate), dtype=bool)
    u, w = np.flatnonzero(usable), opts.break_rate_window
    if w < 1 or len(u) < 2 * w + 1 or float(np.median(rate[u])) < MIN_TURN_DEG:  # no window, or not turning
        return jumps, 1.0
    ratios = np.ones(len(u))
    for p in range(w, len(u) - w):
        a, b = float(np.median(rate[u[p - w:p]])), float(np.median(rate[u[p + 1:p + 1 + w]]))
        ratios[p] = max(a, b) / max(min(a, b), 1e-9)
    over = ratios > opts.break_rate_ratio
    for p in np.flatnonzero(over[1:] < over[:-1]):  # windows dipping under the ratio between two that
        nxt = np.flatnonzero(over[p + 1:p + 1 + w])  # exceed it straddle one change, not two
        if nxt.size:
            over[p + 1:p + 1 + nxt[0]] = True
    log_rate = np.log(np.maximum(rate, 1e-3))
    for segment in np.split(np.arange(len(u)), np.flatnonzero(np.diff(over.astype(int))) + 1):
        if not over[segment[0]]:
            continue
        lo, hi = max(segment[0] - w, 0), min(segment[-1] + w, len(u) - 1)  # the change lies within w steps
        region = u[lo:hi + 1]

        def misfit(p: int) -> float:  # steps of the region on either side of u[p] about their side's median
            sides = (log_rate[region[region < u[p]]], log_rate[region[region > u[p]]])
            return sum(float(np.abs(x - np.median(x)).sum()) for x in sides)

        jumps[u[min(range(lo + 1, hi), key=misfit)]] = True
    return jumps, float(ratios.max())


def turn_path_ratio(R: np.ndarray, pair: np.ndarray, step_deg: float, opts: "QAOptions",
                    still: Optional[np.ndarray] = None) -> Optional[float]:
    """How well the turn adds up along the clip: for pairs of registered frames joined by a chain
    of the steps of :func:`_steps` (``pair``; ``step_deg`` their typical angle) whose path lies in
    [``path_ratio_min_deg``, 150°], the direct relative angle over the path; the
    ``path_ratio_quantile`` of that ratio. About 1 for an object turning about one axis (the
    relative angle grows with frame distance until the turn's half); well below 1 when the
    reconstruction drifts or folds back. None when no pair qualifies.

    The path is summed over chords of about ``path_ratio_chord_deg`` (``s`` registered steps,
    from ``step_deg``), each counted per step: the angle from registered frame ``k`` to
    the frame ``s`` turning steps on (within its chain), over ``s``. Still steps (``still``,
    boolean over ``pair``; see :func:`still_steps`) add nothing to the path and count for nothing
    in a chord: a stop is time without a turn, and its jitter would lengthen the path.
    Summing single steps instead lets every pose's jitter lengthen its two steps, so a right clip
    of 4-6° steps with 1-2° of jitter sums to 10-25% more than it turned and scores like a
    folded one; along a chord the jitter is a small part of the angle."""
    if len(pair) < 2:
        return None
    K = len(R)
    linked = np.zeros(K - 1, dtype=bool)
    linked[pair] = True
    chain = np.concatenate([[0], np.cumsum(~linked)])  # frames with the same chain id are linked
    s = max(1, int(round(opts.path_ratio_chord_deg / max(step_deg, 1e-6))))
    turning = np.zeros(K - 1, dtype=bool)
    turning[pair if still is None else pair[~still]] = True
    per_step = np.zeros(K - 1)  # the turn per turning step of the chord starting at each turning step
    for k in np.flatnonzero(turning):
        end, n = k, 0
        while n < s and end < K - 1 and linked[end]:  # a chord stays within its chain
            n += int(turning[end])
            end += 1
        per_step[k] = so3.angle_of(so3.relative(R[end], R[k])) / n
    path = np.concatenate([[0.0], np.cumsum(per_step)])
    ratios = []
    for a in range(K):
        b = np.arange(a + 1, K)
        b = b[(chain[b] == chain[a]) & (path[b] - path[a] >= opts.path_ratio_min_deg) & (path[b] - path[a] <= 150.0)]
        if len(b):
            direct = so3.angle_of(so3.relative(R[b], np.broadcast_to(R[a], R[b].shape)))
            ratios.append(direct / (path[b] - path[a]))
    if not ratios:
        return None
    return float(np.quantile(np.concatenate(ratios), opts.path_ratio_quantile))


def geometry_stats(R: np.ndarray, opts: QAOptions = QAOptions(), frame_indices: Optional[np.ndarray] = None,
                   motion_px: Optional[np.ndarray] = None) -> Dict[str, float]:
    """Step angles, axis consistency and turn statistics of registered rotations ``(K, 3, 3)``
    in frame order; ``frame_indices`` (default ``0..K-1``) let a partial registration be judged
    per frame of the clip (see :func:`_steps`). The statistics of the turn (median step, step
    outliers, axes, halves, span, path) are those of the steps that are not still
    (:func:`still_steps` with the images' motion ``motion_px``, counted in ``still_steps``): a
    stop is time without a turn."""
    idx = np.arange(len(R)) if frame_indices is None else np.asarray(frame_indices)
    pair, angle, gap, rel = _steps(R, idx, opts.max_step_gap)
    still = still_steps(R, idx, pair, opts, motion_px)
    max_step = float((angle / gap).max()) if len(angle) else 0.0
    turn_span = float(angle[~still].sum())
    step_angle = float(np.median(angle[~still])) if len(angle) else 0.0
    path_ratio = turn_path_ratio(R, pair, step_angle, opts, still)
    angle, gap, rel = angle[~still], gap[~still], rel[~still]
    steps = angle / gap  # degrees per frame
    med = float(np.median(steps)) if len(steps) else 0.0
    outliers = 0.0
    if len(steps) >= 3:
        dev = []
        for k in range(len(steps)):  # against the median of an 11-step window around it
            dev.append(abs(steps[k] - np.median(steps[max(0, k - 5):k + 6])))
        tol = np.maximum(opts.step_abs_tol_deg, opts.step_rel_tol * med)
        outliers = float(np.mean(np.asarray(dev) > tol))
    consistency = 1.0
    if len(rel):
        axes = Rotation.from_matrix(rel).as_rotvec()
        norms = np.linalg.norm(axes, axis=1)
        ok = norms > 1e-6
        if ok.sum() >= 2:
            u = sign_aligned(axes[ok]) / norms[ok, None]  # unit axes, aligned to the largest step's
            consistency = float(np.linalg.norm(u.mean(0)))
    half_ratio = 1.0
    if len(steps) >= 6:
        m1, m2 = float(np.median(steps[: len(steps) // 2])), float(np.median(steps[len(steps) // 2:]))
        half_ratio = max(m1, m2) / max(min(m1, m2), 1e-9)
    return {"median_step_deg": med, "max_step_deg": max_step, "step_outlier_share": outliers,
            "axis_consistency": consistency, "step_half_ratio": half_ratio, "turn_span_deg": turn_span,
            "turn_path_ratio": path_ratio, "still_steps": int(still.sum())}


@dataclass
class CameraChecks:
    """Statistics that tell whether a model's rotations are determined by the images.

    * ``fov_deg``: horizontal field of view of the model's focal (source frame);
      ``focal_at_bound``: the focal is pinned at COLMAP's bounds; ``turn_per_frame_deg``: the
      median angle between consecutive registered frames.
    * unknown camera, bundle adjustment restarted from ``f·(1 ± p)``:
      ``focal_perturb_turn_change`` is the largest relative change of the per-frame turn and
      ``focal_perturb_focal_change`` the largest relative distance of the re-adjusted focal from
      ``f`` (small when the focal is pinned by the data; about ``p`` when the cost is flat).
    * given camera, bundle adjustment with the focal set free: ``given_focal_free_ratio`` is the
      free focal over the given one (far from 1: the given intrinsics disagree with the images),
      ``given_focal_free_turn_change`` the relative change of the per-frame turn and
      ``given_focal_free_error_gain`` the relative drop of the reprojection error.
    * unknown camera, bundle adjustment with the focal *fixed* at ``f·a`` and ``f/a``
      (``fixed_focal_factor``, kept in the plausible range): of the two refits, the one that
      explains the images best gives ``fixed_focal_px`` (source frame), ``fixed_focal_error_ratio``
      (its mean reprojection error over the model's, each point's error capped at the mapper's
      filter threshold: ``builders.sfm.refine.fit_error_px``) and ``fixed_focal_turn_change``
      (the relative change of the turn per frame). ``num_observations`` is the model's count of 2D
      observations ``n``; :attr:`fixed_focal_chi2` ``= 2 n (ratio² - 1)`` is the rise of the
      squared reprojection error in units of the model's own noise per coordinate (the mean
      squared error over two), the likelihood-ratio statistic of the two focals under independent
      residuals. A rise that one degree of freedom of noise explains, with a different turn,
      means the images do not pin the rotations down, however well the refined focal came back
      from ±20%. A ratio alone would not say it: the same ratio is decisive over 5000
      observations and noise over 300.
    * a model QA cuts at breaks: ``cut_refit_change_deg``, the median change of the kept frames'
      relative rotations when the model is adjusted again without the cut frames
      (:func:`builders.sfm.checks.cut_refit_change_deg`); None when nothing was cut.

    Statistics not measured are None and left out of :meth:`to_dict`.
    """

    fov_deg: Optional[float] = None
    focal_at_bound: bool = False
    turn_per_frame_deg: float = 0.0
    given_focal_free_ratio: Optional[float] = None
    given_focal_free_turn_change: Optional[float] = None
    given_focal_free_error_gain: Optional[float] = None
    focal_perturb_turn_change: Optional[float] = None
    focal_perturb_focal_change: Optional[float] = None
    fixed_focal_px: Optional[float] = None
    fixed_focal_error_ratio: Optional[float] = None
    fixed_focal_turn_change: Optional[float] = None
    num_observations: Optional[int] = None
    cut_refit_change_deg: Optional[float] = None

    @property
    def fixed_focal_chi2(self) -> Optional[float]:
        """``2 n (ratio² - 1)`` (see above), 0 when the refit fits better; None when either is not
        measured."""
        if self.fixed_focal_error_ratio is None or self.num_observations is None:
            return None
        return max(0.0, 2.0 * self.num_observations * (self.fixed_focal_error_ratio ** 2 - 1.0))

    def to_dict(self) -> Dict[str, Any]:
        return {k: v for k, v in asdict(self).items() if v is not None}

    @classmethod
    def from_dict(cls, d: Optional[Dict[str, Any]]) -> "CameraChecks":
        names = {f.name for f in fields(cls)}
        return cls(**{k: v for k, v in (d or {}).items() if k in names})


@dataclass
class CameraFit:
    """What QA judges of a clip's camera: whether it was ``given``, the focal of the model
    (source-frame pixels) and its :class:`CameraChecks`."""

    given: bool
    focal_refined_px: float
    checks: CameraChecks
    distortion: bool = False  # a radial distortion term was fitted (SIMPLE_RADIAL)

    @classmethod
    def from_record(cls, camera: Dict[str, Any]) -> "CameraFit":
        """From :attr:`builders.sfm.SfmResult.camera` (as stored in a clip's ``result.json``)."""
        return cls(bool(camera.get("given")), float(camera.get("focal_refined_px") or float("nan")),
                   CameraChecks.from_dict(camera.get("checks")), camera.get("model") == "SIMPLE_RADIAL")


def camera_problem(camera: CameraFit, opts: QAOptions = QAOptions()) -> Optional[Tuple[str, str]]:
    """``(statistic, why)`` when the clip's camera makes its rotations untrustworthy, else None
    (see the module docstring)."""
    c, focal = camera.checks, camera.focal_refined_px
    if c.fov_deg is not None and not camera.given:
        max_fov = opts.max_fov_with_distortion_deg if camera.distortion else opts.max_fov_deg
        if c.focal_at_bound:
            return "focal_at_bound", f"refined focal {focal:.0f} px is pinned at a bound of bundle adjustment"
        if not opts.min_fov_deg <= c.fov_deg <= max_fov:
            return "fov_deg", (f"refined focal {focal:.0f} px gives an implausible field of view "
                               f"{c.fov_deg:.1f}° (outside {opts.min_fov_deg:g}-{max_fov:g}° for a "
                               f"{'radial' if camera.distortion else 'pinhole'} camera)")
    change, turn = c.focal_perturb_turn_change, c.turn_per_frame_deg or 0.0
    if change is not None and turn >= 0.5:
        if change > opts.max_focal_perturb_turn_change and change * turn > opts.min_focal_perturb_turn_change_deg:
            return "focal_perturb_turn_change", (
                f"the images do not determine the focal length: restarting bundle adjustment from it ±20% "
                f"changes the turn per frame by {change:.0%} (> {opts.max_focal_perturb_turn_change:.0%})")
        back = c.focal_perturb_focal_change
        if back is not None and back > opts.max_focal_perturb_focal_change:
            return "focal_perturb_focal_change", (
                f"the images do not determine the focal length: bundle adjustment restarted from it ±20% "
                f"ends {back:.0%} away from it (> {opts.max_focal_perturb_focal_change:.0%})")
    chi2, fixed_change = c.fixed_focal_chi2, c.fixed_focal_turn_change
    if (chi2 is not None and fixed_change is not None and turn >= 0.5 and chi2 <= opts.max_ambiguous_chi2
            and fixed_change >= opts.min_ambiguous_turn_change):
        return "fixed_focal_chi2", (
            f"the images do not determine the rotations: with the focal fixed at {c.fixed_focal_px:.0f} px "
            f"(refined {focal:.0f} px) bundle adjustment explains them as well (reprojection error "
            f"x{c.fixed_focal_error_ratio:.4f} over {c.num_observations} observations: χ² {chi2:.1f} ≤ "
            f"{opts.max_ambiguous_chi2:g}) with a turn per frame {fixed_change:.0%} different")
    ratio = c.given_focal_free_ratio
    gain = c.given_focal_free_error_gain if c.given_focal_free_error_gain is not None else 1.0
    if ratio is not None and gain < -0.5:
        return "given_focal_free_error_gain", (
            f"the given intrinsics could not be checked: with the focal set free, bundle adjustment "
            f"diverged (reprojection error x{1 - gain:.1f})")
    if ratio is not None and abs(math.log(ratio)) > math.log(opts.max_given_focal_free_ratio):
        return "given_focal_free_ratio", (
            f"the given intrinsics disagree with the model: set free, bundle adjustment moves the focal "
            f"from {focal:.0f} px to {ratio * focal:.0f} px (x{ratio:.2f}; beyond x{opts.max_given_focal_free_ratio:g} "
            f"either way the model fits another camera)")
    turn_change = c.given_focal_free_turn_change if c.given_focal_free_turn_change is not None else 1.0
    if (ratio is not None and abs(ratio - 1) > opts.max_given_focal_disagreement
            and (gain / abs(math.log(ratio)) >= opts.min_given_focal_error_slope
                 or (turn_change > opts.max_given_focal_free_turn_change and gain >= opts.min_given_focal_error_gain))):
        return "given_focal_free_ratio", (
            f"the given intrinsics disagree with the images: set free, bundle adjustment moves the focal "
            f"from {focal:.0f} px to {ratio * focal:.0f} px "
            f"(x{ratio:.2f}; limit ±{opts.max_given_focal_disagreement:.0%}), the reprojection error "
            f"drops by {gain:.1%} and the turn per frame changes by {turn_change:.1%}")
    # last: a camera that disagrees with the images also moves the kept frames, and is the cause
    moved = c.cut_refit_change_deg
    if moved is not None and moved > opts.max_cut_refit_change_deg:
        return "cut_refit_change_deg", (
            f"the frames kept depend on the frames cut at breaks: adjusted without them, their relative "
            f"rotations move by {moved:.1f}° (median over pairs; > {opts.max_cut_refit_change_deg:g}°)")
    return None


def camera_reason(camera: CameraFit, opts: QAOptions = QAOptions()) -> Optional[str]:
    """:func:`camera_problem` as a rejection reason ("QA: ..."), or None."""
    found = camera_problem(camera, opts)
    return None if found is None else f"QA: {found[1]}"


def camera_stats(camera: CameraFit) -> Dict[str, Any]:
    """The camera statistics QA records beside the geometric ones (None when not measured)."""
    c = camera.checks
    return {"fov_deg": c.fov_deg, "focal_at_bound": c.focal_at_bound,
            "focal_perturb_turn_change": c.focal_perturb_turn_change,
            "focal_perturb_focal_change": c.focal_perturb_focal_change,
            "given_focal_free_ratio": c.given_focal_free_ratio, "given_focal_free_error_gain": c.given_focal_free_error_gain,
            "fixed_focal_error_ratio": c.fixed_focal_error_ratio, "fixed_focal_turn_change": c.fixed_focal_turn_change,
            "fixed_focal_chi2": c.fixed_focal_chi2, "cut_refit_change_deg": c.cut_refit_change_deg}


def _rotations(R: np.ndarray) -> np.ndarray:
    """``R`` as a float ``(K, 3, 3)`` array of finite rotations, or a ValueError naming the first
    registered frame that is not one: a registered frame has a pose, and QA judges poses."""
    R = np.asarray(R, dtype=np.float64)
    if R.ndim != 3 or R.shape[1:] != (3, 3):
        raise ValueError(f"rotations must be (K, 3, 3); got {R.shape}")
    bad = np.flatnonzero(~np.isfinite(R).all(axis=(1, 2)))
    if bad.size:
        raise ValueError(f"rotation {bad[0]} of {len(R)} (registered frame order) is not finite: {R[bad[0]].tolist()}")
    return R


def _failed(stat: str, message: str, stats: Dict[str, Any]) -> Tuple[str, Dict[str, Any]]:
    """A rejection: ``stats["failed_check"]`` names the statistic, the message starts "QA: "."""
    stats["failed_check"] = stat
    return f"QA: {message}", stats


def check(registered: int, total: int, reproj_px: Optional[float], R: np.ndarray,
          opts: QAOptions = QAOptions(), camera: Optional[CameraFit] = None,
          frame_indices: Optional[np.ndarray] = None,
          motion_px: Optional[np.ndarray] = None) -> Tuple[Optional[str], Dict[str, Any]]:
    """``(reason or None, stats)``: the first failed check's reason, with every statistic;
    ``stats["failed_check"]`` names the statistic that failed.

    ``R``: the registered frames' rotations ``(K, 3, 3)`` in frame order, ``frame_indices`` their
    frame numbers (default consecutive), ``total`` the clip's usable frames. A partial registration
    (share below ``min_registered_share``) passes when its frames pass every check and span at
    least ``min_partial_turn_deg``. ``camera``: the clip's :class:`CameraFit` (omit it to skip the
    camera checks)."""
    R = _rotations(R)
    share = registered / max(total, 1)
    stats: Dict[str, Any] = {"registered_share": share,
                             "mean_reproj_error_px": reproj_px if reproj_px is not None else float("nan")}
    if len(R) >= 3:
        stats.update(geometry_stats(R, opts, frame_indices, motion_px))
    if camera is not None:
        stats.update(camera_stats(camera))
    partial = share < opts.min_registered_share
    if partial and (len(R) < 3 or stats["turn_span_deg"] < opts.min_partial_turn_deg):
        span = stats.get("turn_span_deg", 0.0)
        return _failed("turn_span_deg", f"only {registered} of {total} frames registered in one consistent run ({share:.0%} < "
                       f"{opts.min_registered_share:.0%}) and they span a turn of {span:.0f}° "
                       f"(< {opts.min_partial_turn_deg:g}°)", stats)
    if reproj_px is not None and reproj_px > opts.max_reproj_error_px:
        return _failed("mean_reproj_error_px", f"mean reprojection error {reproj_px:.2f} px > {opts.max_reproj_error_px} px", stats)
    jump_limit = max(opts.max_jump_deg, opts.max_jump_ratio * stats.get("median_step_deg", 0.0))
    if stats.get("max_step_deg", 0.0) > jump_limit:
        return _failed("max_step_deg", f"a rotation step of {stats['max_step_deg']:.1f}° between consecutive frames "
                       f"(limit {jump_limit:.1f}°; typical of front/rear confusion)", stats)
    if stats.get("step_outlier_share", 0.0) > opts.max_step_outlier_share:
        return _failed("step_outlier_share", f"{stats['step_outlier_share']:.0%} of rotation steps disagree with their "
                       f"neighbours (> {opts.max_step_outlier_share:.0%})", stats)
    turning = stats.get("median_step_deg", 0.0) >= MIN_TURN_DEG
    if turning and stats.get("axis_consistency", 1.0) < opts.min_axis_consistency:
        return _failed("axis_consistency", f"rotation axes inconsistent (consistency {stats['axis_consistency']:.2f} "
                       f"< {opts.min_axis_consistency})", stats)
    if turning and stats.get("step_half_ratio", 1.0) > opts.max_step_half_ratio:
        return _failed("step_half_ratio", f"the turn per frame differs between the clip's halves by "
                       f"x{stats['step_half_ratio']:.2f} (> x{opts.max_step_half_ratio:g})", stats)
    path_ratio = stats.get("turn_path_ratio")
    if turning and path_ratio is not None and path_ratio < opts.min_turn_path_ratio:
        return _failed("turn_path_ratio", f"the relative rotation does not grow with frame distance as the steps add up "
                       f"(direct over summed turn {path_ratio:.2f} < {opts.min_turn_path_ratio}; a drifting or "
                       f"folded reconstruction)", stats)
    if camera is not None:
        found = camera_problem(camera, opts)
        if found:
            stat, message = found
            return _failed(stat, message, stats)
    return None, stats


@dataclass
class Judgement:
    """QA's verdict on one model of a clip: ``keep`` (boolean ``(K,)`` over the registered frames
    given, the largest run of poses that hang together), the break statistics of
    :func:`consistent_frames`, and the ``reason`` (None: it passes) and ``stats`` of :func:`check`
    on the frames kept (with ``break_steps``, ``max_step_residual_deg`` and ``max_rate_ratio`` added)."""

    keep: np.ndarray
    frames_inconsistent: int
    reason: Optional[str]
    stats: Dict[str, Any]


def _motion_among(motion_px: np.ndarray, keep: np.ndarray) -> np.ndarray:
    """The images' motion ``(K, W)`` of :func:`still_steps` restricted to the frames ``keep``
    (boolean ``(K,)``): entry ``[k, d]`` of the result is from the ``d + 1``-th kept frame
    before kept frame ``k``, NaN where that lies more than ``W`` registered frames back."""
    rows = np.flatnonzero(keep)
    out = np.full((len(rows), motion_px.shape[1]), np.nan)
    for k, row in enumerate(rows):
        for d, earlier in enumerate(rows[:k][::-1][: motion_px.shape[1]]):
            if row - earlier - 1 < motion_px.shape[1]:
                out[k, d] = motion_px[row, row - earlier - 1]
    return out


def judge(R: np.ndarray, frame_indices: np.ndarray, total: int, reproj_px: Optional[float],
          opts: QAOptions = QAOptions(), camera: Optional[CameraFit] = None,
          motion_px: Optional[np.ndarray] = None) -> Judgement:
    """:func:`consistent_frames`, then :func:`check` on the run kept: what a clip's model ships as.
    ``R``: the registered frames' rotations ``(K, 3, 3)`` in frame order, ``frame_indices`` their
    positions in the clip's frames as sampled (after ``stride`` and ``max_frames``: a step between
    neighbours is 1, whatever the source frame numbers are; the frames dropped before SfM still
    count), ``total`` the clip's usable frames, ``motion_px`` ``(K, W)`` the images' motion from
    the ``W`` registered frames before each (see :func:`still_steps`; without it no step is still)."""
    R, idx = _rotations(R), np.asarray(frame_indices)
    motion = None if motion_px is None else np.asarray(motion_px, dtype=np.float64)
    keep, breaks = consistent_frames(R, idx, opts, motion)
    if motion is not None:
        motion = _motion_among(motion, keep)
    reason, stats = check(int(keep.sum()), total, reproj_px, R[keep], opts, camera, idx[keep], motion)
    stats.update(break_steps=breaks["break_steps"], max_step_residual_deg=breaks["max_step_residual_deg"],
                 max_rate_ratio=breaks["max_rate_ratio"])
    return Judgement(keep, breaks["frames_inconsistent"], reason, stats)
