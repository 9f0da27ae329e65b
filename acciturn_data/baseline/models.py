"""Networks: ResNet backbone + three fully connected layers, with a 6D rotation head (stage 1)
or the PoseContrast head (stage 2: per-angle bin classification and within-bin offsets).

Initialisation: ``imagenet`` (torchvision's ``IMAGENET1K_V1`` weights, from ``weights_path`` or
the torch hub cache ``$TORCH_HOME/hub/checkpoints``, downloaded there by torchvision's weights
API on first use, its hash checked; with ``ACCITURN_OFFLINE=1`` or ``HF_HUB_OFFLINE=1`` a missing
file is one line naming the file to place and where), ``random``, or a checkpoint path. Every
weights file is read by :func:`read_weights` (tensors and plain containers only; nothing else is
ever unpickled), and a file that cannot be used is a one-line
:class:`~acciturn_data.errors.CheckpointError` naming it.
"""

from __future__ import annotations

import pickle
import warnings
from pathlib import Path
from typing import Any, Dict, Optional

import torch
import torchvision
from torch import nn

from ..errors import CheckpointError, MissingDataError, OfflineError
from .bins import NUM_BINS

BACKBONES = {"resnet18": 512, "resnet34": 512, "resnet50": 2048, "resnet18-narrow": 256}
# random init only: for small inputs (32-96 px), see :func:`narrow_resnet18`
LOW_RESOLUTION_BACKBONES = ("resnet18-narrow",)
_WEIGHTS = {"resnet18": "ResNet18_Weights", "resnet34": "ResNet34_Weights", "resnet50": "ResNet50_Weights"}


def imagenet_weights(backbone: str) -> Any:
    """torchvision's weights enum member ``IMAGENET1K_V1`` for ``backbone`` (e.g.
    ``ResNet18_Weights.IMAGENET1K_V1``)."""
    return getattr(torchvision.models, _WEIGHTS[backbone]).IMAGENET1K_V1


def imagenet_weights_file(backbone: str) -> Path:
    """Where torchvision's IMAGENET1K_V1 weights for ``backbone`` sit in the torch hub cache:
    ``<torch hub dir>/checkpoints/<file name of the weights' URL>``, the hub dir being
    ``$TORCH_HOME/hub`` (default ``~/.cache/torch/hub``)."""
    from ..torch import hub_weights_file

    return hub_weights_file(imagenet_weights(backbone))


def imagenet_state_dict(backbone: str, weights_path: Optional[str] = None) -> Any:
    """The ImageNet state dict of torchvision's ``backbone`` (classifier included), read with
    ``weights_only=True``: from ``weights_path`` when given, else from the torch hub cache
    (:func:`imagenet_weights_file`), where torchvision's weights API
    (:func:`acciturn_data.torch.torchvision_state_dict`: ``load_state_dict_from_url``, hash
    checked) downloads it when it is absent. Offline (``ACCITURN_OFFLINE`` / ``HF_HUB_OFFLINE``)
    a missing file raises :class:`~acciturn_data.errors.OfflineError`, a failed download
    :class:`~acciturn_data.errors.MissingDataError`, each one line naming the file and where it goes."""
    from ..transfer import is_offline

    if weights_path:
        path = Path(weights_path)
        if not path.is_file():
            raise CheckpointError(f"{path}: ImageNet weights file for {backbone} not found (weights_path)")
        return read_weights(path, "not a torchvision weights file")
    weights = imagenet_weights(backbone)
    path = imagenet_weights_file(backbone)
    if path.is_file():
        return read_weights(path, "not a torchvision weights file")
    place = (f"place torchvision's {path.name} ({type(weights).__name__}.{weights.name}, from {weights.url}) at {path}, "
             "or pass weights_path, or use init='random'")
    if is_offline():
        raise OfflineError(f"ImageNet weights for {backbone} are not in the torch hub cache and downloads are off "
                           f"(ACCITURN_OFFLINE / HF_HUB_OFFLINE): {place}")
    from ..torch import torchvision_state_dict

    try:
        return torchvision_state_dict(weights)
    except Exception as exc:  # network, disk or hash failure: one line
        why = (str(exc).strip().splitlines() or [type(exc).__name__])[0][:160]
        raise MissingDataError(f"{path}: could not download ImageNet weights for {backbone} ({type(exc).__name__}: {why}); "
                               f"{place}") from None


def read_weights(path: Path, what: str) -> Any:
    """What the torch file ``path`` holds, read with ``torch.load(weights_only=True)``: tensors
    and plain containers, never other pickled objects. Any failure raises
    :class:`~acciturn_data.errors.CheckpointError` as one line, ``"PATH: WHAT (why)"``, the reason
    in words (a file that is not a torch file at all says so, not the exception torch raised)."""
    try:  # weights_only: tensors and plain containers, never arbitrary pickled objects
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")  # torch's notes on pickle protocols
            return torch.load(path, map_location="cpu", weights_only=True)
    except pickle.UnpicklingError as exc:
        if not _starts_as_pickle(path):
            raise CheckpointError(f"{path}: {what} ({_unreadable_reason(path, exc)})") from None
        raise CheckpointError(f"{path}: {what} (it holds pickled Python objects other than tensors, which are never "
                              "loaded)") from None
    except Exception as exc:
        raise CheckpointError(f"{path}: {what} ({_unreadable_reason(path, exc)})") from None


def _starts_as_pickle(path: Path) -> bool:
    """True when ``path`` starts as a pickle (protocol 2 or later) or as torch's zip container."""
    try:
        with open(path, "rb") as f:
            head = f.read(2)
    except OSError:
        return False
    return head[:1] == b"\x80" or head == b"PK"


def _unreadable_reason(path: Path, exc: Exception) -> str:
    """Why ``torch.load`` could not read ``path``, in words: torch's own error for a file that
    is no torch file (a ``KeyError`` on the first byte, an ``EOFError``) names no reason."""
    try:
        size = path.stat().st_size
        with open(path, "rb") as f:
            head = f.read(4)
    except OSError as err:
        return f"cannot read it: {err.strerror or err}"
    if size == 0:
        return "the file is empty"
    if head.startswith(b"PK"):  # torch.save's zip container, damaged or cut short
        first = str(exc).strip().splitlines()[0] if str(exc).strip() else "unreadable"
        return f"a damaged or truncated torch file: {first[:160]}"
    if isinstance(exc, (KeyError, EOFError, IndexError, AttributeError, pickle.UnpicklingError)) or not str(exc).strip():
        return "not a file written by torch.save"
    return f"unreadable as a torch file: {str(exc).strip().splitlines()[0][:160]}"


def load_into(net: nn.Module, state: Any, path: Path, what: str) -> None:
    """``net.load_state_dict(state)``; weights that do not fit are a one-line ``CheckpointError``."""
    try:
        net.load_state_dict(state)
    except (RuntimeError, TypeError, AttributeError, ValueError) as exc:
        first = str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__
        raise CheckpointError(f"{path}: weights do not fit {what} ({first[:160]})") from None


def narrow_resnet18() -> nn.Module:
    """ResNet-18's blocks (torchvision ``BasicBlock``, [2, 2, 2, 2]) at half the width (32, 64,
    128, 256 channels) behind a 3×3 stride-2 stem without the max-pool: feature maps at 1/2,
    1/4, 1/8 and 1/16 of the input instead of ResNet's 1/4 to 1/32. At 48 px the last block
    still sees 3×3 cells and the first 24×24 (ResNet-18: 2×2 and 12×12) for about the same
    multiply-adds, so details such as head and tail lights survive the stem. Output ``(B, 256)``."""
    from torchvision.models.resnet import BasicBlock

    def layer(cin: int, cout: int, stride: int) -> nn.Sequential:
        down = None
        if stride != 1 or cin != cout:
            down = nn.Sequential(nn.Conv2d(cin, cout, 1, stride, bias=False), nn.BatchNorm2d(cout))
        return nn.Sequential(BasicBlock(cin, cout, stride, down), BasicBlock(cout, cout))

    net = nn.Sequential(nn.Conv2d(3, 32, 3, 2, 1, bias=False), nn.BatchNorm2d(32), nn.ReLU(inplace=True),
                        layer(32, 32, 1), layer(32, 64, 2), layer(64, 128, 2), layer(128, 256, 2),
                        nn.AdaptiveAvgPool2d(1), nn.Flatten())
    for m in net.modules():  # torchvision's ResNet initialisation
        if isinstance(m, nn.Conv2d):
            nn.init.kaiming_normal_(m.weight, mode="fan_out", nonlinearity="relu")
    return net


def make_backbone(name: str, init: str = "random", weights_path: Optional[str] = None) -> nn.Module:
    """A torchvision ResNet without its classifier, output ``(B, BACKBONES[name])`` for images
    ``(B, 3, H, W)``; ``init="imagenet"`` loads :func:`imagenet_state_dict` first (not for the
    :data:`LOW_RESOLUTION_BACKBONES`, which have no ImageNet weights)."""
    if name not in BACKBONES:
        raise ValueError(f"unknown backbone {name!r}; choose one of {sorted(BACKBONES)}")
    if name in LOW_RESOLUTION_BACKBONES:
        if init != "random":
            raise ValueError(f"backbone {name} has no ImageNet weights: use init='random' or a checkpoint")
        return narrow_resnet18()
    net = getattr(torchvision.models, name)(weights=None)
    if init == "imagenet":
        path = Path(weights_path) if weights_path else imagenet_weights_file(name)
        load_into(net, imagenet_state_dict(name, weights_path), path, f"a {name} backbone")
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
