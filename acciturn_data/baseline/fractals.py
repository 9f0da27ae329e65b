"""Formula-driven pretraining without labels or downloads (FractalDB, Kataoka et al., ACCV 2020):
classify images of iterated function systems (IFS) by the system that drew them, and keep the
backbone as an ``init=`` of stage 1 or stage 2.

A *category* is one IFS in the plane: ``n`` affine maps ``x ↦ A_k x + b_k`` (2 ≤ n ≤ 8, the six
parameters of each drawn uniformly from [-1, 1]), map ``k`` chosen with probability ∝ |det A_k|.
A system is kept when every ``A_k`` contracts (spectral norm < 1, so the chaos game converges to
the attractor) and its attractor fills at least ``min_fill`` of its bounding box at 32 px (no
degenerate dust or line). An *instance* of a category scales one of its parameters by a factor in
[0.8, 1.2] (FractalDB's intra-category variation). Images ``(3, S, S)`` float32 are normalised
as the pose networks' inputs (:data:`.data.MEAN`, :data:`.data.STD`): the attractor's points,
each coloured by the map that drew it, on a dark background, placed at a random scale and offset.
"""

from __future__ import annotations

import json
import math
import time
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any, Dict, Optional

import numpy as np
import torch
from torch import nn

from ..errors import ConfigError
from .checkpoints import atomic_save
from .data import MEAN, STD
from .models import BACKBONES, make_backbone


@dataclass(frozen=True)
class FractalOptions:
    """One pretraining: ``classes`` IFS categories (seeded by ``seed``), ``instances`` images of
    each in the image bank, ``steps`` of ``batch_size`` images at ``image_size`` px, Adam at ``lr``
    with a cosine decay."""

    backbone: str = "resnet18-narrow"
    image_size: int = 48
    classes: int = 100
    instances: int = 100
    points: int = 3000
    min_fill: float = 0.15
    steps: int = 2000
    batch_size: int = 64
    lr: float = 1e-3
    weight_decay: float = 5e-4
    seed: int = 0

    def __post_init__(self) -> None:
        if self.backbone not in BACKBONES:
            raise ConfigError(f"backbone: unknown {self.backbone!r}; choose one of {sorted(BACKBONES)}")
        for key in ("image_size", "classes", "instances", "points", "steps", "batch_size"):
            if not int(getattr(self, key)) >= 1:
                raise ConfigError(f"{key}: {getattr(self, key)} must be a positive integer")
        if not 0.0 <= self.min_fill < 1.0:
            raise ConfigError(f"min_fill: {self.min_fill} must lie in [0, 1)")


def _map_probabilities(system: np.ndarray) -> np.ndarray:
    det = np.abs(system[:, 0] * system[:, 3] - system[:, 1] * system[:, 2]) + 1e-3
    return det / det.sum()


def attractor_points(system: np.ndarray, points: int, rng: np.random.Generator) -> "tuple[np.ndarray, np.ndarray]":
    """``(xy (P, 2), map index (P,))``: the chaos game on ``system`` ``(n, 6)`` (rows ``a b c d e
    f`` for ``A = [[a, b], [c, d]]``, ``b = (e, f)``), 64 chains from the origin, the first 20
    iterations of each left out."""
    A = system[:, :4].reshape(-1, 2, 2)
    t = system[:, 4:]
    chains, burn = 64, 20
    iters = burn + int(math.ceil(points / chains))
    pick = rng.choice(len(system), size=(iters, chains), p=_map_probabilities(system))
    x = np.zeros((chains, 2))
    xs, ks = [], []
    for i in range(iters):
        k = pick[i]
        x = np.einsum("cij,cj->ci", A[k], x) + t[k]
        if i >= burn:
            xs.append(x)
            ks.append(k)
    return np.concatenate(xs)[:points], np.concatenate(ks)[:points]


def _raster(xy: np.ndarray, size: int, box: "tuple[float, float, float]") -> np.ndarray:
    """Pixel indices ``(P, 2)`` (row, col) of points ``xy`` scaled to their bounding box, the box
    drawn at ``scale`` of the image with its corner at ``(oy, ox)`` (fractions of the image)."""
    scale, oy, ox = box
    lo, hi = xy.min(axis=0), xy.max(axis=0)
    unit = (xy - lo) / max(float((hi - lo).max()), 1e-9)  # aspect kept
    px = unit * (scale * (size - 1))
    col = np.clip(np.round(px[:, 0] + ox * size), 0, size - 1).astype(int)
    row = np.clip(np.round(px[:, 1] + oy * size), 0, size - 1).astype(int)
    return np.stack([row, col], axis=1)


def fill_rate(system: np.ndarray, rng: np.random.Generator, size: int = 32, points: int = 3000) -> float:
    """Share of a ``size`` px square, fitted to the attractor's bounding box, that its points cover."""
    xy, _ = attractor_points(system, points, rng)
    if not np.isfinite(xy).all():
        return 0.0
    rc = _raster(xy, size, (1.0, 0.0, 0.0))
    cover = np.zeros((size, size), dtype=bool)
    cover[rc[:, 0], rc[:, 1]] = True
    return float(cover.mean())


def sample_category(rng: np.random.Generator, min_fill: float, max_tries: int = 10_000) -> np.ndarray:
    """One IFS category ``(n, 6)``: contractive maps whose attractor fills ``min_fill`` or more."""
    for _ in range(max_tries):
        n = int(rng.integers(2, 9))
        system = rng.uniform(-1.0, 1.0, size=(n, 6))
        if np.linalg.norm(system[:, :4].reshape(-1, 2, 2), ord=2, axis=(1, 2)).max() >= 1.0:
            continue
        if fill_rate(system, rng) >= min_fill:
            return system
    raise RuntimeError(f"no IFS with a fill rate of {min_fill} in {max_tries} draws")


def render_instance(system: np.ndarray, size: int, points: int, rng: np.random.Generator) -> np.ndarray:
    """One image ``(size, size, 3)`` uint8 of an instance of ``system``: one parameter scaled by
    a factor in [0.8, 1.2], points coloured per map, at 60-95% of the image, placed at random."""
    inst = system.copy()
    inst.flat[int(rng.integers(inst.size))] *= rng.uniform(0.8, 1.2)
    xy, k = attractor_points(inst, points, rng)
    image = np.zeros((size, size, 3), dtype=np.uint8)
    image[:] = rng.integers(0, 60, size=3)
    if not np.isfinite(xy).all():
        return image
    scale = float(rng.uniform(0.6, 0.95))
    rc = _raster(xy, size, (scale, rng.uniform(0, 1 - scale), rng.uniform(0, 1 - scale)))
    colours = rng.integers(80, 256, size=(len(inst), 3)).astype(np.uint8)
    image[rc[:, 0], rc[:, 1]] = colours[k]
    return image


def image_bank(opts: FractalOptions) -> "tuple[np.ndarray, np.ndarray]":
    """``(images (C·I, S, S, 3) uint8, labels (C·I,))``: ``instances`` renders of each of the
    ``classes`` categories, all drawn from ``seed``."""
    from tqdm.auto import tqdm

    rng = np.random.default_rng([opts.seed, 7])
    systems = [sample_category(rng, opts.min_fill) for _ in range(opts.classes)]
    images = np.zeros((opts.classes * opts.instances, opts.image_size, opts.image_size, 3), dtype=np.uint8)
    for c in tqdm(range(opts.classes), desc="fractal images", unit="class", leave=False):
        for i in range(opts.instances):
            images[c * opts.instances + i] = render_instance(systems[c], opts.image_size, opts.points, rng)
    return images, np.repeat(np.arange(opts.classes), opts.instances)


def _as_input(images: np.ndarray) -> torch.Tensor:
    x = torch.from_numpy(images).permute(0, 3, 1, 2).float() / 255.0
    return (x - torch.from_numpy(MEAN)[:, None, None]) / torch.from_numpy(STD)[:, None, None]


class FractalNet(nn.Module):
    """Backbone + a linear classifier over the IFS categories; only the backbone is kept."""

    def __init__(self, backbone: str, classes: int) -> None:
        super().__init__()
        self.backbone = make_backbone(backbone, "random")
        self.classifier = nn.Linear(BACKBONES[backbone], classes)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.classifier(self.backbone(x))


def pretrain(out: "str | Path", opts: FractalOptions = FractalOptions()) -> Path:
    """Train :class:`FractalNet` on :func:`image_bank` and write ``out/model.pt``: ``{"stage":
    "fractaldb", "config": asdict(opts), "model": state dict, "accuracy": last 100 steps}``, which
    ``init=`` of stage 1 or stage 2 takes the backbone from. A finished ``out`` is returned as it is."""
    from tqdm.auto import tqdm

    out = Path(out)
    done = out / "model.pt"
    if done.is_file():
        return done
    out.mkdir(parents=True, exist_ok=True)
    torch.manual_seed(opts.seed)
    t0 = time.perf_counter()
    images, labels = image_bank(opts)
    net = FractalNet(opts.backbone, opts.classes)
    optim = torch.optim.Adam(net.parameters(), lr=opts.lr, weight_decay=opts.weight_decay)
    rng = np.random.default_rng([opts.seed, 11])
    hits = []
    net.train()
    for step in tqdm(range(opts.steps), desc="fractal pretraining", unit="step", leave=False):
        for g in optim.param_groups:
            g["lr"] = 0.5 * opts.lr * (1.0 + math.cos(math.pi * step / opts.steps))
        pick = rng.integers(0, len(images), size=opts.batch_size)
        x, y = _as_input(images[pick]), torch.from_numpy(labels[pick])
        logits = net(x)
        loss = nn.functional.cross_entropy(logits, y)
        optim.zero_grad()
        loss.backward()
        optim.step()
        hits.append(float((logits.argmax(1) == y).float().mean()))
    accuracy = float(np.mean(hits[-100:]))
    atomic_save({"stage": "fractaldb", "config": asdict(opts), "model": net.state_dict(), "accuracy": accuracy}, done)
    (out / "pretrain.json").write_text(json.dumps({"accuracy_last_100_steps": accuracy,
                                                   "wall_s": time.perf_counter() - t0, **asdict(opts)}, indent=1))
    return done

