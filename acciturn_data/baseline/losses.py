"""Losses and decoding in torch. Rotations are ``(B, 3, 3)`` camera-from-object matrices.

The stage-1 turn-axis prior puts the network's object frame's z axis on the clip's turn axis
(the vehicle convention of docs/conventions.md: x forward, y left, z up).
"""

from __future__ import annotations

from typing import Dict, List

import torch
import torch.nn.functional as F

from .bins import BIN_DEG, LOWER


def rotation_from_6d(x: torch.Tensor) -> torch.Tensor:
    """Gram-Schmidt of ``(B, 6)`` into ``(B, 3, 3)`` (columns), as :func:`so3.matrix_from_6d`."""
    a1, a2 = x[:, :3], x[:, 3:]
    b1 = F.normalize(a1, dim=1)
    b2 = F.normalize(a2 - (b1 * a2).sum(1, keepdim=True) * b1, dim=1)
    return torch.stack([b1, b2, torch.cross(b1, b2, dim=1)], dim=2)


def geodesic(R1: torch.Tensor, R2: torch.Tensor, eps: float = 1e-6) -> torch.Tensor:
    """Geodesic distance in radians, ``(B,)``; clamped away from ±1 so the gradient is finite."""
    cos = ((R1.transpose(1, 2) @ R2).diagonal(dim1=1, dim2=2).sum(1) - 1) / 2
    return torch.acos(cos.clamp(-1 + eps, 1 - eps))


def relative_loss(R_hat_i: torch.Tensor, R_hat_j: torch.Tensor, R_i: torch.Tensor, R_j: torch.Tensor) -> torch.Tensor:
    """Mean over pairs of ``dist(R_i R_jᵀ, R̂_i R̂_jᵀ)`` (radians): free of the SfM frame."""
    return geodesic(R_i @ R_j.transpose(1, 2), R_hat_i @ R_hat_j.transpose(1, 2)).mean()


def upright_loss(R_hat: torch.Tensor, up_cam: torch.Tensor) -> torch.Tensor:
    """Mean angle (radians) between the object's z axis seen from the camera (``R̂ e_z``, the
    third column) and ``up_cam`` ``(B, 3)``, the unit turn axis of the crop's clip in camera
    axes (``R_sfm_i @ so3.turn_axis(R_sfm)``, pointing up in the image); rows of ``up_cam``
    that are NaN (a clip that hardly turns) are left out, and no valid row gives 0."""
    ok = torch.isfinite(up_cam).all(1)
    if not bool(ok.any()):
        return R_hat.sum() * 0.0
    cos = (R_hat[ok, :, 2] * up_cam[ok].to(R_hat)).sum(1)
    return torch.acos(cos.clamp(-1 + 1e-6, 1 - 1e-6)).mean()


def bin_loss(out: Dict[str, List[torch.Tensor]], idx: torch.Tensor, offset: torch.Tensor) -> torch.Tensor:
    """Σ over the three angles of cross-entropy on the bin plus SmoothL1(5·δ̂, 5·δ) at the true bin."""
    total = torch.zeros((), device=idx.device)
    for k in range(3):
        total = total + F.cross_entropy(out["logits"][k], idx[:, k])
        pred = out["offsets"][k].gather(1, idx[:, k : k + 1]).squeeze(1)
        total = total + F.smooth_l1_loss(5 * pred, 5 * offset[:, k])
    return total


def decode_angles(out: Dict[str, List[torch.Tensor]]) -> torch.Tensor:
    """``(B, 3)`` degrees: ``lower + (j + δ̂_j)·15`` with ``j`` the most likely bin."""
    angles = []
    for k in range(3):
        j = out["logits"][k].argmax(1, keepdim=True)
        delta = out["offsets"][k].gather(1, j).squeeze(1).clamp(0, 1)
        angles.append(LOWER[k] + (j.squeeze(1).to(delta.dtype) + delta) * BIN_DEG)
    return torch.stack(angles, 1)
