"""Networks: ResNet backbone + three fully connected layers, with a 6D rotation head (stage 1)
or the PoseContrast head (stage 2: per-angle bin classification and within-bin offsets).

Initialisation: ``imagenet`` (torchvision weights from ``weights_path`` or the torch hub cache,
never downloaded: a clear error when absent), ``random``, or a checkpoint path.
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Dict, Optional

import torch
import torchvision
from torch import nn

from .bins import NUM_BINS

BACKBONES = {"resnet18": 512, "resnet34": 512, "resnet50": 2048}
_WEIGHTS = {"resnet18": "ResNet18_Weights", "resnet34": "ResNet34_Weights", "resnet50": "ResNet50_Weights"}


def imagenet_weights_file(backbone: str) -> Path:
    """Where torchvision's IMAGENET1K_V1 weights for ``backbone`` sit in the torch hub cache."""
    weights = getattr(torchvision.models, _WEIGHTS[backbone]).IMAGENET1K_V1
    return Path(torch.hub.get_dir()) / "checkpoints" / os.path.basename(weights.url)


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
        net.load_state_dict(torch.load(path, map_location="cpu", weights_only=True))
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
    """Model for ``stage`` (``stage1`` | ``stage2``); ``init`` may also be a checkpoint path."""
    cls = RelativePoseNet if stage == "stage1" else PoseContrastNet
    if init not in ("imagenet", "random"):
        model = cls(backbone, "random")
        state = torch.load(init, map_location="cpu", weights_only=True)
        model.load_state_dict(state["model"] if "model" in state else state)
        return model
    return cls(backbone, init, weights_path)
