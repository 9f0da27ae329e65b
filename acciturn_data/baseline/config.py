"""Training settings of the reference baseline: :class:`TrainConfig`, the shipped JSON configs,
which settings each stage uses and which may change on resume. Imports without torch.

Units: ``image_size`` in pixels (the crop is letterboxed to a square of that side),
``max_cali_err`` and ``max_inplane_deg`` in degrees, ``lr`` per optimiser step (Adam).
"""

from __future__ import annotations

import json
from dataclasses import MISSING, dataclass, field, fields
from pathlib import Path
from typing import Any, Dict, List, Literal, Optional, Tuple

from ..config import from_dict
from ..errors import ConfigError
from ..pairs import PairOptions

CONFIG_DIR = Path(__file__).resolve().parent / "configs"


@dataclass
class TrainConfig:
    """Training settings; the JSON configs in ``acciturn_data/baseline/configs`` set these."""

    backbone: str = "resnet50"
    init: str = "imagenet"
    weights_path: Optional[str] = None
    image_size: int = 224
    batch_size: int = 32
    lr: float = 1e-4
    lr_schedule: Literal["constant", "cosine"] = "constant"  # cosine: lr · (1 + cos(π t / T)) / 2 over the run's T steps
    weight_decay: float = 5e-4
    epochs: int = 10
    seed: int = 0
    num_workers: int = 4
    split: str = "train"
    max_cali_err: Optional[float] = 7.0  # stage 2 only
    steps_per_epoch: Optional[int] = None  # cap (smoke runs)
    checkpoint_every: int = 200
    flip: bool = True  # stage 2 augmentation
    max_inplane_deg: float = 15.0  # stage 2 augmentation
    pair_flip: bool = False  # stage 1: mirror both crops of a pair (rotations M R M)
    color_jitter: float = 0.0  # both stages: brightness/contrast/saturation ±s, hue ±s/2
    background: Literal["keep", "random"] = "keep"  # both stages: "random" replaces the background outside the mask
    pairs: PairOptions = field(default_factory=PairOptions)  # stage 1; a JSON object of its keys in configs
    # stage-1 prior that ties every clip's frame to the object (docs/api.md, "Stage-1 priors"):
    upright_weight: float = 0.0  # turn-axis loss: the object's up axis in the camera is the clip's SfM turn axis
    # stage 1: frames of one clip per item; 2 is the paper's pairs (cfg.pairs), k > 2 a group of k
    # frames whose k(k-1)/2 pairs all enter the relative loss (batch_size then counts groups)
    frames_per_clip: int = 2

    def __post_init__(self) -> None:
        if not isinstance(self.pairs, PairOptions):  # the JSON form: missing keys keep their defaults
            self.pairs = PairOptions.from_dict(self.pairs)

    @classmethod
    def from_file(cls, path: Optional[str], overrides: Optional[Dict[str, Any]] = None) -> "TrainConfig":
        """The config in JSON file ``path`` or the shipped config of that name (see
        :func:`shipped_configs`), with ``overrides`` applied; every value is checked against
        its field's type. Raises :class:`~acciturn_data.errors.ConfigError` naming the file or key."""
        data: Dict[str, Any] = {}
        if path:
            p = Path(path)
            if not p.is_file():
                if (CONFIG_DIR / f"{path}.json").is_file():
                    p = CONFIG_DIR / f"{path}.json"
                else:
                    raise ConfigError(f"unknown config {path!r}: not a file, and the shipped configs are "
                                      f"{', '.join(shipped_configs())}")
            try:
                data = json.loads(p.read_text(encoding="utf-8"))
            except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
                raise ConfigError(f"{p}: not a readable JSON config ({exc})") from None
            if not isinstance(data, dict):
                raise ConfigError(f"{p}: a config is a JSON object of settings, not {type(data).__name__}")
        data.update(overrides or {})
        return cls.checked(data, where=f"{path}:" if path else "config")

    @classmethod
    def checked(cls, data: Dict[str, Any], where: str = "config") -> "TrainConfig":
        """A config from ``data``, every key and value type checked by
        :func:`acciturn_data.config.from_dict` (the nested ``pairs`` object too), then the ranges
        the types do not say."""
        cfg = from_dict(cls, data, where)
        prefix = f"{where} " if where.endswith(":") else f"{where}."
        for key in ("epochs", "batch_size", "image_size"):
            if getattr(cfg, key) < 1:
                raise ConfigError(f"{prefix}{key}: {getattr(cfg, key)} must be at least 1")
        if cfg.frames_per_clip < 2:
            raise ConfigError(f"{prefix}frames_per_clip: {cfg.frames_per_clip} must be at least 2 (a pair)")
        if not cfg.upright_weight >= 0.0:
            raise ConfigError(f"{prefix}upright_weight: {cfg.upright_weight} must be a non-negative weight")
        if not 0.0 <= cfg.color_jitter < 1.0:
            raise ConfigError(f"{prefix}color_jitter: {cfg.color_jitter} must lie in [0, 1)")
        return cfg


def shipped_configs() -> List[str]:
    """Names of the configs shipped in ``acciturn_data/baseline/configs``."""
    return sorted(p.stem for p in CONFIG_DIR.glob("*.json"))


def changes_appearance(cfg: TrainConfig) -> bool:
    """Whether :func:`~.data.appearance` changes a crop under ``cfg`` (colour jitter or background)."""
    return cfg.color_jitter > 0 or cfg.background != "keep"


# settings that may change when a run is resumed: they do not change what is trained
RESUMABLE_CHANGES = ("num_workers", "checkpoint_every")

# the settings only one stage uses; a run's config.json leaves out those of the other stage
STAGE_ONLY_FIELDS: Dict[str, Tuple[str, ...]] = {
    "stage1": ("pair_flip", "pairs", "upright_weight", "frames_per_clip"),
    "stage2": ("max_cali_err", "flip", "max_inplane_deg"),
}


def stage_fields(stage: str) -> List[str]:
    """The :class:`TrainConfig` fields that ``stage`` uses (every field but the other stage's
    :data:`STAGE_ONLY_FIELDS`), in declaration order."""
    other = {name for s, names in STAGE_ONLY_FIELDS.items() if s != stage for name in names}
    return [f.name for f in fields(TrainConfig) if f.name not in other]


def field_default(f: Any) -> Any:
    """The default of dataclass field ``f`` as ``config.json`` records it (``pairs`` as a dict)."""
    value = f.default_factory() if f.default_factory is not MISSING else f.default
    return value.to_dict() if isinstance(value, PairOptions) else value
