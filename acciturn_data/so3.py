"""Rotation math for the whole project (numpy only, batched over leading axes).

Conventions (see docs/conventions.md):

* A rotation ``R`` is **camera-from-object**, ``X_cam = R @ X_obj``, in OpenCV camera axes
  (x right, y down, z forward): shape ``(..., 3, 3)``, float64, det +1.
* SfM rotations carry an unknown per-clip world frame on the **right**:
  ``R_sfm_i = R_true_i @ S``. Calibration therefore solves ``R_pred_i ≈ R_ref_i @ delta``.
* Euler angles are the PASCAL3D+ viewpoint (azimuth ``a``, elevation ``e``, in-plane ``θ``):
  ``R = diag(1, -1, -1) @ Rz(θ) @ Rx(e - π/2) @ Rz(-a)``, radians unless ``degrees=True``,
  with ``a, θ ∈ [-π, π]`` and ``e ∈ [-π/2, π/2]``.
* Angles returned by distance functions are in **degrees**.
* The 6D representation (Zhou et al. 2019) is the first two *columns* of ``R``,
  concatenated: ``(R[:, 0], R[:, 1])``, shape ``(..., 6)``.
* Quaternions are ``(w, x, y, z)``, scalar first.
"""

from __future__ import annotations

from typing import Tuple

import numpy as np

_FLIP_YZ = np.diag([1.0, -1.0, -1.0])


def _as_matrices(R: np.ndarray) -> np.ndarray:
    R = np.asarray(R, dtype=np.float64)
    if R.shape[-2:] != (3, 3):
        raise ValueError(f"expected rotation matrices of shape (..., 3, 3), got {R.shape}")
    return R


_PLANE = {0: (1, 2), 1: (2, 0), 2: (0, 1)}  # the plane a rotation about each axis turns: (i, j), i → j


def _rot_about(axis: int, angle: np.ndarray) -> np.ndarray:
    """Right-handed rotation about coordinate ``axis`` by ``angle`` radians."""
    angle = np.asarray(angle, dtype=np.float64)
    c, s = np.cos(angle), np.sin(angle)
    R = np.zeros(angle.shape + (3, 3))
    i, j = _PLANE[axis]
    R[..., axis, axis] = 1.0
    R[..., i, i], R[..., j, j] = c, c
    R[..., i, j], R[..., j, i] = -s, s
    return R


def rot_x(angle: np.ndarray) -> np.ndarray:
    """Right-handed rotation about x by ``angle`` radians, shape ``angle.shape + (3, 3)``."""
    return _rot_about(0, angle)


def rot_y(angle: np.ndarray) -> np.ndarray:
    """Right-handed rotation about y by ``angle`` radians, shape ``angle.shape + (3, 3)``."""
    return _rot_about(1, angle)


def rot_z(angle: np.ndarray) -> np.ndarray:
    """Right-handed rotation about z by ``angle`` radians, shape ``angle.shape + (3, 3)``."""
    return _rot_about(2, angle)


def angle_of(R: np.ndarray) -> np.ndarray:
    """Rotation angle of ``R`` in degrees, in [0, 180], shape ``R.shape[:-2]``.

    Uses ``atan2(|vee(R - Rᵀ)| / 2, (tr R - 1) / 2)``, accurate near 0° and 180°.
    """
    R = _as_matrices(R)
    cos = (np.trace(R, axis1=-2, axis2=-1) - 1.0) / 2.0
    skew = np.stack(
        [R[..., 2, 1] - R[..., 1, 2], R[..., 0, 2] - R[..., 2, 0], R[..., 1, 0] - R[..., 0, 1]], -1
    )
    sin = np.linalg.norm(skew, axis=-1) / 2.0
    return np.degrees(np.arctan2(sin, cos))


def geodesic_deg(R1: np.ndarray, R2: np.ndarray) -> np.ndarray:
    """Geodesic distance ``‖log(R1ᵀ R2)‖_F / √2`` in degrees; broadcasts over leading axes."""
    R1, R2 = _as_matrices(R1), _as_matrices(R2)
    return angle_of(np.swapaxes(R1, -1, -2) @ R2)


def relative(R_i: np.ndarray, R_j: np.ndarray) -> np.ndarray:
    """Relative rotation ``R_i @ R_jᵀ`` (camera j to camera i), free of the SfM world frame."""
    return _as_matrices(R_i) @ np.swapaxes(_as_matrices(R_j), -1, -2)


def pairwise_relative_errors_deg(R_est: np.ndarray, R_gt: np.ndarray) -> np.ndarray:
    """Errors of all relative rotations ``R_i R_jᵀ`` (i < j) between two pose sets, degrees.

    ``R_est`` and ``R_gt`` have shape ``(K, 3, 3)`` and describe the same K views, each in its
    own arbitrary world frame (right-multiplied), which the relative rotations cancel.
    Returns a vector of ``K (K - 1) / 2`` errors.
    """
    R_est, R_gt = _as_matrices(R_est), _as_matrices(R_gt)
    if R_est.shape != R_gt.shape or R_est.ndim != 3:
        raise ValueError(f"expected two (K, 3, 3) arrays, got {R_est.shape} and {R_gt.shape}")
    i, j = np.triu_indices(len(R_est), k=1)
    return geodesic_deg(relative(R_est[i], R_est[j]), relative(R_gt[i], R_gt[j]))


def project_to_so3(M: np.ndarray) -> np.ndarray:
    """Closest rotation to ``M`` in the Frobenius norm (SVD with a det +1 correction)."""
    M = _as_matrices(M)
    U, _, Vt = np.linalg.svd(M)
    d = np.sign(np.linalg.det(U @ Vt))
    d = np.where(d == 0, 1.0, d)
    D = np.zeros(M.shape[:-2] + (3, 3))
    D[..., 0, 0] = 1.0
    D[..., 1, 1] = 1.0
    D[..., 2, 2] = d
    return U @ D @ Vt


def is_rotation(R: np.ndarray, atol: float = 1e-6) -> np.ndarray:
    """True where ``RᵀR ≈ I`` (max abs deviation ≤ ``atol``) and ``det R > 0``."""
    R = _as_matrices(R)
    dev = np.abs(np.swapaxes(R, -1, -2) @ R - np.eye(3)).max(axis=(-2, -1))
    return (dev <= atol) & (np.linalg.det(R) > 0)


def matrix_from_6d(x: np.ndarray) -> np.ndarray:
    """Rotation from the 6D representation by Gram-Schmidt: ``x[..., :3]`` is the first column,
    ``x[..., 3:]`` the (un-normalised) second column. Shape ``(..., 6) -> (..., 3, 3)``."""
    x = np.asarray(x, dtype=np.float64)
    if x.shape[-1] != 6:
        raise ValueError(f"expected 6D vectors of shape (..., 6), got {x.shape}")
    a1, a2 = x[..., :3], x[..., 3:]
    b1 = a1 / np.linalg.norm(a1, axis=-1, keepdims=True)
    a2 = a2 - np.sum(b1 * a2, axis=-1, keepdims=True) * b1
    b2 = a2 / np.linalg.norm(a2, axis=-1, keepdims=True)
    b3 = np.cross(b1, b2)
    return np.stack([b1, b2, b3], axis=-1)


def matrix_to_6d(R: np.ndarray) -> np.ndarray:
    """The first two columns of ``R`` concatenated, shape ``(..., 3, 3) -> (..., 6)``."""
    R = _as_matrices(R)
    return np.concatenate([R[..., :, 0], R[..., :, 1]], axis=-1)


def euler_to_matrix(
    azimuth: np.ndarray, elevation: np.ndarray, inplane: np.ndarray, *, degrees: bool
) -> np.ndarray:
    """PASCAL3D+ viewpoint to camera-from-object rotation in OpenCV axes.

    ``R = diag(1, -1, -1) @ Rz(inplane) @ Rx(elevation - π/2) @ Rz(-azimuth)``.
    ``degrees`` has no default: every caller says whether the angles are degrees (``True``, the
    unit of every ``*_deg`` field and of ``acciturn eval``) or radians (``False``).
    """
    a, e, t = (np.asarray(v, dtype=np.float64) for v in (azimuth, elevation, inplane))
    if degrees:
        a, e, t = np.radians(a), np.radians(e), np.radians(t)
    a, e, t = np.broadcast_arrays(a, e, t)
    return _FLIP_YZ @ rot_z(t) @ rot_x(e - np.pi / 2) @ rot_z(-a)


def _wrap_pi(x: np.ndarray) -> np.ndarray:
    """Wrap angles (radians) into [-π, π)."""
    return (x + np.pi) % (2 * np.pi) - np.pi


def wrap_deg(x: "np.ndarray | float") -> np.ndarray:
    """Wrap angles in degrees into [-180, 180)."""
    return (np.asarray(x, dtype=np.float64) + 180.0) % 360.0 - 180.0


def matrix_to_euler(
    R: np.ndarray, degrees: bool = False, gimbal_eps: float = 1e-9
) -> Tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Inverse of :func:`euler_to_matrix`: ``(azimuth, elevation, inplane)``.

    Ranges: azimuth and in-plane in [-π, π), elevation in [-π/2, π/2]. At the poles
    (``e = ±π/2``) only ``inplane ∓ azimuth`` is defined; azimuth is set to 0 there.
    """
    M = _FLIP_YZ @ _as_matrices(R)  # = Rz(θ) Rx(β) Rz(γ), β = e - π/2 ∈ [-π, 0], γ = -a
    s_beta = -np.hypot(M[..., 2, 0], M[..., 2, 1])  # sin β ≤ 0
    beta = np.arctan2(s_beta, M[..., 2, 2])
    regular = s_beta < -gimbal_eps
    gamma = np.where(regular, np.arctan2(-M[..., 2, 0], -M[..., 2, 1]), 0.0)
    theta = np.where(
        regular, np.arctan2(-M[..., 0, 2], M[..., 1, 2]), np.arctan2(M[..., 1, 0], M[..., 0, 0])
    )
    azimuth = _wrap_pi(-gamma)
    elevation = beta + np.pi / 2
    inplane = _wrap_pi(theta)
    if degrees:
        return np.degrees(azimuth), np.degrees(elevation), np.degrees(inplane)
    return azimuth, elevation, inplane


def matrix_from_quat(q: np.ndarray) -> np.ndarray:
    """Rotation from unit quaternions ``(w, x, y, z)``, shape ``(..., 4) -> (..., 3, 3)``.

    Quaternions are normalised first; a zero quaternion raises ``ValueError``.
    """
    q = np.asarray(q, dtype=np.float64)
    if q.shape[-1] != 4:
        raise ValueError(f"expected quaternions of shape (..., 4), got {q.shape}")
    n = np.linalg.norm(q, axis=-1, keepdims=True)
    if np.any(n == 0):
        raise ValueError("zero quaternion")
    w, x, y, z = np.moveaxis(q / n, -1, 0)
    return np.stack(
        [
            np.stack([1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)], -1),
            np.stack([2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)], -1),
            np.stack([2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)], -1),
        ],
        -2,
    )


def matrix_from_axis_angle(rotvec: np.ndarray) -> np.ndarray:
    """Rodrigues: rotation vectors (axis × angle in radians), ``(..., 3) -> (..., 3, 3)``."""
    v = np.asarray(rotvec, dtype=np.float64)
    theta = np.linalg.norm(v, axis=-1)[..., None, None]
    K = np.zeros(v.shape[:-1] + (3, 3))
    K[..., 0, 1], K[..., 0, 2], K[..., 1, 2] = -v[..., 2], v[..., 1], -v[..., 0]
    K = K - np.swapaxes(K, -1, -2)
    safe = np.where(theta > 1e-12, theta, 1.0)
    a = np.where(theta > 1e-12, np.sin(safe) / safe, 1.0)
    b = np.where(theta > 1e-12, (1 - np.cos(safe)) / safe**2, 0.5)
    return np.eye(3) + a * K + b * (K @ K)


def axis_angle_from_matrix(R: np.ndarray) -> np.ndarray:
    """Rotation vectors (unit axis × angle in radians, angle in [0, π]) of ``R``,
    ``(..., 3, 3) -> (..., 3)``: the inverse of :func:`matrix_from_axis_angle`. Accurate near 0
    and π (near π the axis comes from the symmetric part ``(R + Rᵀ)/2``, its sign from the skew part)."""
    R = _as_matrices(R)
    skew = np.stack([R[..., 2, 1] - R[..., 1, 2], R[..., 0, 2] - R[..., 2, 0], R[..., 1, 0] - R[..., 0, 1]], -1)
    theta = np.radians(angle_of(R))[..., None]
    sin = np.sin(theta)
    near_pi = (theta[..., 0] > np.pi - 1e-3)
    axis = np.where(sin > 1e-9, skew / np.where(sin > 1e-9, 2.0 * sin, 1.0), 0.0)
    if np.any(near_pi):
        B = (R[near_pi] + np.swapaxes(R[near_pi], -1, -2)) / 2.0 - np.eye(3) * np.cos(theta[near_pi])[..., None]
        col = np.argmax(np.linalg.norm(B, axis=-2), axis=-1)  # R ≈ 2aaᵀ - I: any non-zero column ∝ a
        a = B[np.arange(len(B)), :, col]
        a = a / np.linalg.norm(a, axis=-1, keepdims=True)
        s = skew[near_pi]
        a = np.where((np.sum(a * s, -1) < 0)[..., None], -a, a)  # the skew part keeps the sign below π
        axis[near_pi] = a
    return axis * theta


def turn_axis(R: np.ndarray) -> np.ndarray:
    """The unit axis a clip turns about, in its own object (SfM world) frame, from its
    camera-from-object rotations ``R`` ``(N, 3, 3)``: the principal direction of the rotation
    vectors of ``R_0ᵀ R_i`` (each ∝ the axis for a turntable, weighted by its angle; the sign of a
    rotation vector does not matter). Oriented so that it points **up in the images**: the mean
    camera-y (OpenCV, y down) of ``R_i @ axis`` is negative. ``(0, 0, 1)`` when there is no turn."""
    R = _as_matrices(R)
    rv = axis_angle_from_matrix(np.swapaxes(R[0], -1, -2) @ R)
    if np.linalg.norm(rv, axis=-1).max() < 1e-9:
        return np.array([0.0, 0.0, 1.0])
    w, v = np.linalg.eigh(rv.T @ rv)
    axis = v[:, -1]
    return -axis if (R @ axis)[:, 1].mean() > 0 else axis


def random_rotations(n: int, rng: np.random.Generator) -> np.ndarray:
    """``n`` rotations drawn uniformly (Haar measure), shape ``(n, 3, 3)``."""
    q = rng.normal(size=(n, 4))
    return matrix_from_quat(q)


def _mean_errors_per_candidate(C: np.ndarray, chunk: int = 2048) -> np.ndarray:
    """For candidates ``C_j`` (K, 3, 3), the mean over i of ``angle(C_jᵀ C_i)`` in degrees.

    ``trace(C_jᵀ C_i)`` is the inner product of the flattened matrices, so each chunk of
    candidates is one (chunk × 9) @ (9 × K) product; memory stays O(chunk · K).
    """
    flat = C.reshape(len(C), 9)
    out = np.empty(len(C))
    for start in range(0, len(C), chunk):
        tr = flat[start : start + chunk] @ flat.T
        cos = np.clip((tr - 1.0) / 2.0, -1.0, 1.0)
        out[start : start + chunk] = np.degrees(np.arccos(cos)).mean(axis=1)
    return out


def calibrate(
    R_ref: np.ndarray, R_pred: np.ndarray, refine: bool = False
) -> Tuple[np.ndarray, float]:
    """One global right-multiplied rotation aligning a clip's reference poses to predictions.

    Finds ``delta`` with ``R_pred_i ≈ R_ref_i @ delta`` for all frames i of one clip
    (``R_ref`` = SfM rotations, ``R_pred`` = network predictions, both ``(K, 3, 3)``,
    camera-from-object). The candidates are ``delta_j = R_ref_jᵀ @ R_pred_j`` (one per frame,
    the paper's search); the winner minimises the mean geodesic error
    ``mean_i dist(R_pred_i, R_ref_i @ delta_j)``. With ``refine=True`` the winner is refined
    by Procrustes (chordal mean of the candidates within twice the median error) and the
    refinement is kept only if it lowers the mean error.

    Returns ``(delta (3, 3), error_deg)``; ``error_deg`` is the clip's calibration error.
    """
    R_ref, R_pred = _as_matrices(R_ref), _as_matrices(R_pred)
    if R_ref.shape != R_pred.shape or R_ref.ndim != 3 or len(R_ref) == 0:
        raise ValueError(
            f"calibrate expects two non-empty (K, 3, 3) arrays, got {R_ref.shape} and {R_pred.shape}"
        )
    C = np.swapaxes(R_ref, -1, -2) @ R_pred  # candidate j aligns frame j exactly
    errors = _mean_errors_per_candidate(C)
    best = int(np.argmin(errors))
    delta = C[best]
    err = float(geodesic_deg(R_ref @ delta, R_pred).mean())  # arccos in the search is coarse near 0°
    if refine:
        per_frame = geodesic_deg(R_ref @ delta, R_pred)
        keep = per_frame <= max(2.0 * float(np.median(per_frame)), 1e-9)
        refined = project_to_so3(C[keep].sum(axis=0))
        refined_err = float(geodesic_deg(R_ref @ refined, R_pred).mean())
        if refined_err < err:
            delta, err = refined, refined_err
    return delta, err
