"""Networks: ResNet backbone + three fully connected layers, with a 6D rotation head (stage 1)
or the PoseContrast head (stage 2: per-angle bin classification and within-bin offsets).

Initialisation: ``imagenet`` (torchvision weights from ``weights_path`` or the torch hub cache,
never downloaded: a clear error when absent), ``random``, or a checkpoint path. Every weights
file is read by :func:`read_weights` (tensors and plain containers only; nothing else is ever
unpickled), and a file that cannot be used is a one-line
:class:`~acciturn_data.errors.CheckpointError` naming it.
"""

from __future__ import annotations

import os
import pickle
import warnings
from pathlib import Path
from typing import Any, Dict, Optional

import torch
import torchvision
from torch import nn

from ..errors import CheckpointError
from .bins import NUM_BINS

BACKBONES = {"resnet18": 512, "resnet34": 512, "resnet50": 2048}
_WEIGHTS = {"resnet18": "ResNet18_Weights", "resnet34": "ResNet34_Weights", "resnet50": "ResNet50_Weights"}


def imagenet_weights_file(backbone: str) -> Path:
    """Where torchvision's IMAGENET1K_V1 weights for ``backbone`` sit in the torch hub cache."""
    weights = getattr(torchvision.models, _WEIGHTS[backbone]).IMAGENET1K_V1
    return Path(torch.hub.get_dir()) / "checkpoints" / os.path.basename(weights.url)


def read_weights(path: Path, what: str) -> Any:
    """What the torch file ``path`` holds, read with ``torch.load(weights_only=True)``: tensors
    and plain containers, never other pickled objects. Any failure raises
    :class:`~acciturn_data.errors.CheckpointError` as one line, ``"PATH: WHAT (why)"``."""
    try:  # weights_only: tensors and plain containers, never arbitrary pickled objects
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")  # torch's notes on pickle protocols
            return torch.load(path, map_location="cpu", weights_only=True)
    except pickle.UnpicklingError:
        raise CheckpointError(f"{path}: {what} (it holds pickled Python objects other than tensors, which are never "
                              "loaded)") from None
    except Exception as exc:
        first = str(exc).strip().splitlines()[0] if str(exc).strip() else ""
        raise CheckpointError(f"{path}: {what} ({type(exc).__name__}: {first[:160]})") from None


def load_into(net: nn.Module, state: Any, path: Path, what: str) -> None:
    """``net.load_state_dict(state)``; weights that do not fit are a one-line ``CheckpointError``."""
    try:
        net.load_state_dict(state)
    except (RuntimeError, TypeError, AttributeError, ValueError) as exc:
        first = str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__
        raise CheckpointError(f"{path}: weights do not fit {what} ({first[:160]})") from None


def make_backbone(name: str, init: str = "random", weights_path: Optional[str] = None) -> nn.Module:
    """A torchvision ResNet without its classifier, output ``(B, BACKBONES[name])``."""
    if name not in BACKBONES:
        raise ValueError(f"unknown backbone {name!r}; choose one of {sorted(BACKBONES)}")
    net = getattr(torchvision.models, name)(weights=None)
    if init == "imagenet":
        path = Path(weights_path) if weights_path else imagenet_weights_file(name)
        if not path.is_file():
            raise FileNotFoundError(
                f"ImageNet weights for {name} not found at {path}; put torchvision's file there (or pass "
                "weights_path), or use init='random'. Weights are never downloaded."
            )
        load_into(net, read_weights(path, "not a torchvision weights file"), path, f"a {name} backbone")
    elif init != "random":
        raise ValueError(f"backbone init must be 'imagenet' or 'random', not {init!r}")
    net.fc = nn.Identity()
    return net


def mlp(in_dim: int) -> nn.Sequential:
    """The three fully connected layers: in → 800 → 400 → 200, each with BatchNorm and ReLU."""
    layers, d = [], in_dim
    for width in (800, 400, 200):
        layers += [nn.Linear(d, width), nn.BatchNorm1d(width), nn.ReLU(inplace=True)]
        d = width
    return nn.Sequential(*layers)


class RelativePoseNet(nn.Module):
    """Stage 1: image → 6D rotation representation ``(B, 6)`` (first two columns of R)."""

    def __init__(self, backbone: str = "resnet50", init: str = "imagenet", weights_path: Optional[str] = None) -> None:
        super().__init__()
        self.backbone = make_backbone(backbone, init, weights_path)
        self.head = mlp(BACKBONES[backbone])
        self.out = nn.Linear(200, 6)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.out(self.head(self.backbone(x)))


class PoseContrastNet(nn.Module):
    """Stage 2: image → per angle (azimuth, elevation, in-plane) bin logits and offsets."""

    def __init__(self, backbone: str = "resnet50", init: str = "imagenet", weights_path: Optional[str] = None) -> None:
        super().__init__()
        self.backbone = make_backbone(backbone, init, weights_path)
        self.head = mlp(BACKBONES[backbone])
        self.cls = nn.ModuleList([nn.Linear(200, n) for n in NUM_BINS])
        self.reg = nn.ModuleList([nn.Linear(200, n) for n in NUM_BINS])

    def forward(self, x: torch.Tensor) -> Dict[str, list]:
        h = self.head(self.backbone(x))
        return {"logits": [c(h) for c in self.cls], "offsets": [r(h) for r in self.reg]}


def build_model(stage: str, backbone: str, init: str = "imagenet", weights_path: Optional[str] = None) -> nn.Module:
    """Model for ``stage`` (``stage1`` | ``stage2``); ``init`` may also be the path of a
    checkpoint (its ``model`` weights, or a bare state dict); a file that is missing, not a
    weights file (e.g. a pickle) or of another model raises
    :class:`~acciturn_data.errors.CheckpointError` naming it."""
    cls = RelativePoseNet if stage == "stage1" else PoseContrastNet
    if init not in ("imagenet", "random"):
        path = Path(init)
        if not path.is_file():
            raise CheckpointError(f"{path}: init checkpoint not found (init is 'imagenet', 'random' or the path of a "
                                  "checkpoint file)")
        state = read_weights(path, "not a checkpoint to initialise from")
        model = cls(backbone, "random")
        weights = state["model"] if isinstance(state, dict) and "model" in state else state
        load_into(model, weights, path, f"a {stage} {backbone} model")
        return model
    return cls(backbone, init, weights_path)
