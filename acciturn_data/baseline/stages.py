"""What differs between the two training stages: the samples trained on, the order of an
epoch, its items, the loss of a batch and how network outputs become rotations.

Rotations are camera-from-object ``(B, 3, 3)`` in OpenCV axes (docs/conventions.md); stage 1
predicts them in the network's own object frame, stage 2 decodes them from Euler angles in
degrees (azimuth, elevation, in-plane). Images are ``(B, 3, S, S)`` float32 in [0, 1].
"""

from __future__ import annotations

from typing import Any, Dict, List, Optional, Tuple

import numpy as np
import torch
from PIL import ImageOps

from .. import load
from ..errors import ConfigError, SelectionError
from ..loader import IndexSampler
from ..pairs import PairSampler
from ..partition import group_positions
from .bins import encode
from .config import TrainConfig, changes_appearance
from .data import MIRROR, appearance, augment, flip_pair, to_tensor, turn_up_vectors
from .losses import bin_loss, relative_loss, rotation_from_6d, upright_loss


def _float_tensor(v: np.ndarray) -> torch.Tensor:
    return torch.from_numpy(np.ascontiguousarray(v)).float()


def _up_vectors(ds: Any, cfg: TrainConfig) -> np.ndarray:
    """Per sample, its clip's turn axis in its camera (:func:`~.data.turn_up_vectors`), ``(N, 3)``;
    all NaN when ``upright_weight`` is 0 (the turn-axis loss is off)."""
    return turn_up_vectors(ds.R_sfm(), ds.video_ids) if cfg.upright_weight > 0 else np.full((len(ds), 3), np.nan)


class PairItems(torch.utils.data.Dataset):
    """Item k: the two crops of pair k, their SfM rotations and their clip's turn axis in each
    camera (:func:`~.data.turn_up_vectors`, NaN when ``upright_weight`` is 0 or the clip hardly
    turns), augmented (``pair_flip``, ``color_jitter``, ``background``) from ``(seed, epoch, k)``."""

    def __init__(self, ds: Any, pairs: np.ndarray, cfg: TrainConfig, epoch: int) -> None:
        self.ds, self.pairs, self.cfg, self.epoch = ds, pairs, cfg, epoch
        self.up = _up_vectors(ds, cfg)

    def __len__(self) -> int:
        return len(self.pairs)

    def __getitem__(self, k: int):
        i, j = (int(v) for v in self.pairs[k])
        a, b = self.ds[i], self.ds[j]
        ia, ib, Ra, Rb = a["image"], b["image"], a["R_sfm"], b["R_sfm"]
        ua, ub = self.up[i], self.up[j]
        cfg = self.cfg
        if cfg.pair_flip or changes_appearance(cfg):
            rng = np.random.default_rng([cfg.seed, self.epoch, k, 1])
            ia = appearance(ia, a.get("mask"), rng, cfg.color_jitter, cfg.background)
            ib = appearance(ib, b.get("mask"), rng, cfg.color_jitter, cfg.background)
            if cfg.pair_flip and rng.random() < 0.5:
                ia, ib, Ra, Rb = flip_pair(ia, ib, Ra, Rb)
                ua, ub = MIRROR @ ua, MIRROR @ ub
        t = _float_tensor
        return to_tensor(ia, cfg.image_size), to_tensor(ib, cfg.image_size), t(Ra), t(Rb), t(ua), t(ub)


def clip_groups(video_ids: Any, k: int, per_clip: Optional[int], seed: int, epoch: int) -> np.ndarray:
    """An epoch's groups of ``k`` distinct frames of one clip, ``(G, k)`` dataset positions:
    per clip (clips of fewer than ``k`` frames have none) ``per_clip`` groups (None: one per
    ``k`` of its frames), each ``k`` frames drawn without replacement; all groups shuffled. A
    function of ``(seed, epoch)``."""
    groups = []
    for c, (vid, idx) in enumerate(sorted(group_positions(list(video_ids)).items())):
        if len(idx) < k:
            continue
        rng = np.random.default_rng([seed, epoch, c, 7])
        for _ in range(per_clip if per_clip is not None else len(idx) // k):
            groups.append(rng.choice(idx, size=k, replace=False))
    if not groups:
        return np.zeros((0, k), dtype=np.int64)
    out = np.stack(groups).astype(np.int64)
    return out[np.random.default_rng([seed, epoch, 8]).permutation(len(out))]


class GroupItems(torch.utils.data.Dataset):
    """Item g: the ``k`` crops of group g (:func:`clip_groups`), ``(k, 3, S, S)``, their SfM
    rotations ``(k, 3, 3)`` and turn axes ``(k, 3)`` (as :class:`PairItems`), augmented from
    ``(seed, epoch, g)``: one mirror coin for the whole group (``pair_flip``), appearance per crop."""

    def __init__(self, ds: Any, groups: np.ndarray, cfg: TrainConfig, epoch: int) -> None:
        self.ds, self.groups, self.cfg, self.epoch = ds, groups, cfg, epoch
        self.up = _up_vectors(ds, cfg)

    def __len__(self) -> int:
        return len(self.groups)

    def __getitem__(self, g: int):
        cfg = self.cfg
        samples = [self.ds[int(i)] for i in self.groups[g]]
        images = [s["image"] for s in samples]
        R = np.stack([s["R_sfm"] for s in samples])
        up = self.up[self.groups[g]]
        if cfg.pair_flip or changes_appearance(cfg):
            rng = np.random.default_rng([cfg.seed, self.epoch, g, 1])
            images = [appearance(im, s.get("mask"), rng, cfg.color_jitter, cfg.background) for im, s in zip(images, samples)]
            if cfg.pair_flip and rng.random() < 0.5:
                images = [ImageOps.mirror(im) for im in images]
                R, up = MIRROR @ R @ MIRROR, up @ MIRROR
        return torch.stack([to_tensor(im, cfg.image_size) for im in images]), _float_tensor(R), _float_tensor(up)


class EulerItems(torch.utils.data.Dataset):
    """Item k: an augmented crop and its (azimuth, elevation, in-plane) labels in degrees."""

    def __init__(self, ds: Any, order: np.ndarray, cfg: TrainConfig, epoch: int) -> None:
        self.ds, self.order, self.cfg, self.epoch = ds, order, cfg, epoch

    def __len__(self) -> int:
        return len(self.order)

    def __getitem__(self, k: int):
        i = int(self.order[k])
        s = self.ds[i]
        rng = np.random.default_rng([self.cfg.seed, self.epoch, i])
        angles = np.array([s["azimuth_deg"], s["elevation_deg"], s["inplane_deg"]])
        image = s["image"]
        if changes_appearance(self.cfg):
            image = appearance(image, s.get("mask"), np.random.default_rng([self.cfg.seed, self.epoch, i, 1]),
                               self.cfg.color_jitter, self.cfg.background)
        image, angles = augment(image, angles, rng, self.cfg.flip, self.cfg.max_inplane_deg)
        idx, off = encode(angles[None])
        return to_tensor(image, self.cfg.image_size), torch.from_numpy(idx[0]), torch.from_numpy(off[0]).float()


class Stage:
    """What differs between the two stages, chosen once per run (:func:`get_stage`): the samples
    trained on, the order of an epoch, its items, the loss of a batch and how network outputs
    become camera-from-object rotations ``(B, 3, 3)``."""

    name: str = ""

    def samples(self, release: str, cfg: TrainConfig) -> Any:
        """The dataset trained on; :class:`~acciturn_data.errors.SelectionError` when empty."""
        raise NotImplementedError

    def sampler(self, ds: Any, cfg: TrainConfig) -> Any:
        """The seeded sampler whose ``epoch`` order all ranks share."""
        raise NotImplementedError

    def epoch_order(self, sampler: Any, epoch: int) -> np.ndarray:
        """Everything of ``epoch`` in order, across ranks (pairs or dataset positions)."""
        sampler.set_epoch(epoch)
        return sampler.indices()

    def items(self, ds: Any, share: np.ndarray, cfg: TrainConfig, epoch: int) -> torch.utils.data.Dataset:
        raise NotImplementedError

    def loss(self, net: torch.nn.Module, data: List[torch.Tensor], cfg: TrainConfig) -> Tuple[torch.Tensor, int]:
        """The batch's loss and its number of images."""
        raise NotImplementedError

    def rotations(self, output: Any) -> np.ndarray:
        raise NotImplementedError

    @staticmethod
    def _nonempty(ds: Any, release: str, selection: str) -> Any:
        if len(ds) == 0:
            raise SelectionError(f"{release}: no training samples for {selection}")
        return ds


class Stage1(Stage):
    """Relative pose: seeded same-clip pairs (``cfg.pairs``), or groups of ``frames_per_clip``
    frames of one clip with all their pairs, and the relative-rotation loss on the 6D outputs;
    rotations are in the network's own frame. With ``upright_weight`` the turn-axis loss
    (:mod:`.losses`)."""

    name = "stage1"

    def samples(self, release: str, cfg: TrainConfig) -> Any:
        ds = load(split=cfg.split, source=release, decode_mask=cfg.background != "keep")
        return self._nonempty(ds, release, f"split={cfg.split!r}")

    def sampler(self, ds: Any, cfg: TrainConfig) -> Any:
        if cfg.frames_per_clip > 2:
            per_clip = None if cfg.pairs.pairs_per_video is None else max(1, round(2 * cfg.pairs.pairs_per_video / cfg.frames_per_clip))
            return _GroupSampler(ds.video_ids, cfg.frames_per_clip, per_clip, cfg.seed)
        return PairSampler.from_dataset(ds, options=cfg.pairs, seed=cfg.seed, rank=0, world_size=1)

    def epoch_order(self, sampler: Any, epoch: int) -> np.ndarray:
        if isinstance(sampler, _GroupSampler):
            return sampler.epoch(epoch)
        sampler.set_epoch(epoch)
        return sampler.epoch_pairs()

    def items(self, ds: Any, share: np.ndarray, cfg: TrainConfig, epoch: int) -> torch.utils.data.Dataset:
        return GroupItems(ds, share, cfg, epoch) if cfg.frames_per_clip > 2 else PairItems(ds, share, cfg, epoch)

    def loss(self, net: torch.nn.Module, data: List[torch.Tensor], cfg: TrainConfig) -> Tuple[torch.Tensor, int]:
        if len(data) == 3:  # groups: (B, k, ...) laid out group by group, every pair of a group
            x, R, up = data
            b, k = x.shape[:2]
            x, R, up = x.flatten(0, 1), R.flatten(0, 1), up.flatten(0, 1)
            a, c = np.triu_indices(k, 1)
            first = torch.from_numpy((np.arange(b)[:, None] * k + a).ravel())
            second = torch.from_numpy((np.arange(b)[:, None] * k + c).ravel())
        else:  # pairs: the first crops, then the second ones
            xi, xj, Ri, Rj, ui, uj = data
            n = len(xi)
            x, R, up = torch.cat([xi, xj]), torch.cat([Ri, Rj]), torch.cat([ui, uj])
            first, second = torch.arange(n), torch.arange(n, 2 * n)
        R_hat = rotation_from_6d(net(x).double())
        R, up = R.double(), up.double()
        loss = relative_loss(R_hat[first], R_hat[second], R[first], R[second])
        if cfg.upright_weight > 0:
            loss = loss + cfg.upright_weight * upright_loss(R_hat, up)
        return loss, len(x)

    def rotations(self, output: Any) -> np.ndarray:
        return rotation_from_6d(output.double()).numpy()


class _GroupSampler:
    """The epoch order of groups (:func:`clip_groups`) for ``frames_per_clip > 2``."""

    def __init__(self, video_ids: Any, k: int, per_clip: Optional[int], seed: int) -> None:
        self.video_ids, self.k, self.per_clip, self.seed = list(video_ids), k, per_clip, seed

    def epoch(self, epoch: int) -> np.ndarray:
        return clip_groups(self.video_ids, self.k, self.per_clip, self.seed, epoch)


class Stage2(Stage):
    """Absolute pose: clips with ``cali_err_deg <= cfg.max_cali_err``, shuffled and augmented
    crops, the bin + offset loss; rotations from the decoded Euler angles (degrees)."""

    name = "stage2"

    def samples(self, release: str, cfg: TrainConfig) -> Any:
        ds = load(split=cfg.split, max_cali_err=cfg.max_cali_err, source=release, decode_mask=cfg.background != "keep")
        return self._nonempty(ds, release, f"split={cfg.split!r}, max_cali_err={cfg.max_cali_err}")

    def sampler(self, ds: Any, cfg: TrainConfig) -> IndexSampler:
        return IndexSampler(len(ds), rank=0, world_size=1, shuffle=True, seed=cfg.seed)

    def items(self, ds: Any, share: np.ndarray, cfg: TrainConfig, epoch: int) -> torch.utils.data.Dataset:
        return EulerItems(ds, share, cfg, epoch)

    def loss(self, net: torch.nn.Module, data: List[torch.Tensor], cfg: TrainConfig) -> Tuple[torch.Tensor, int]:
        x, idx, off = data
        return bin_loss(net(x), idx, off), len(x)

    def rotations(self, output: Any) -> np.ndarray:
        from .. import so3
        from .losses import decode_angles

        ang = decode_angles(output).double().numpy()
        return so3.euler_to_matrix(ang[:, 0], ang[:, 1], ang[:, 2], degrees=True)


STAGES: Dict[str, Stage] = {"stage1": Stage1(), "stage2": Stage2()}


def get_stage(name: str) -> Stage:
    """The :class:`Stage` called ``name`` (``stage1`` | ``stage2``)."""
    if name not in STAGES:
        raise ConfigError(f"stage must be stage1 or stage2, not {name!r}")
    return STAGES[name]
