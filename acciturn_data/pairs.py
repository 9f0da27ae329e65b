"""Frame pairs (i, j) of the same clip for stage-1 (relative pose) training.

Eligibility of a pair within a clip:

* ``min_gap <= |k_i - k_j| <= max_gap`` where ``k`` is the frame's position among the clip's
  samples (sorted by ``frame_index``), and
* ``min_angle_deg <= angle(R_sfm_i R_sfm_jᵀ) <= max_angle_deg`` (relative rotation, degrees,
  independent of the clip's SfM world frame).

Each epoch draws ``pairs_per_video`` eligible pairs per clip (``balance=True``, the default;
otherwise as many pairs as the clip has frames), shuffles all pairs with ``(seed, epoch)``
and splits them into contiguous parts, one per (rank, DataLoader worker). Everything is
determined by ``(seed, epoch, rank, worker)``; :meth:`PairSampler.state_dict` records how far
an epoch got so a resumed run continues with the next pair.
"""

from __future__ import annotations

from typing import Any, Dict, Iterable, Iterator, List, Optional, Sequence, Tuple

import numpy as np

from . import so3
from .hashing import seed_from_text
from .partition import part_number, split_part


def eligible_pairs(
    R: np.ndarray,
    min_gap: int = 1,
    max_gap: Optional[int] = None,
    min_angle_deg: float = 0.0,
    max_angle_deg: float = 180.0,
) -> np.ndarray:
    """All eligible ordered pairs ``(a, b)``, ``a != b``, of one clip's frames, ``(P, 2)``.

    ``R`` holds the clip's SfM rotations ``(K, 3, 3)`` in frame order.
    """
    K = len(R)
    a, b = np.meshgrid(np.arange(K), np.arange(K), indexing="ij")
    gap = np.abs(a - b)
    ok = (gap >= max(min_gap, 1)) & (gap <= (K if max_gap is None else max_gap))
    if min_angle_deg > 0 or max_angle_deg < 180:
        angle = so3.geodesic_deg(R[:, None], R[None, :])
        ok &= (angle >= min_angle_deg) & (angle <= max_angle_deg)
    return np.stack([a[ok], b[ok]], axis=1)


def draw_pairs(candidates: np.ndarray, n: int, rng: np.random.Generator) -> np.ndarray:
    """``n`` pairs drawn from ``candidates`` (without replacement while they last), ``(n, 2)``."""
    if len(candidates) == 0 or n <= 0:
        return np.zeros((0, 2), dtype=np.int64)
    reps = -(-n // len(candidates))
    picks = np.concatenate([rng.permutation(len(candidates)) for _ in range(reps)])[:n]
    return candidates[picks]


class PairSampler:
    """Seeded pairs of dataset positions for a map-style dataset (see module docstring).

    Iterating yields ``(i, j)`` positions into the dataset the sampler was built from.
    """

    def __init__(
        self,
        video_ids: Sequence[str],
        R_sfm: np.ndarray,
        *,
        pairs_per_video: Optional[int] = None,
        balance: bool = True,
        min_gap: int = 1,
        max_gap: Optional[int] = None,
        min_angle_deg: float = 0.0,
        max_angle_deg: float = 180.0,
        seed: int = 0,
        rank: Optional[int] = None,
        world_size: Optional[int] = None,
    ) -> None:
        vids = np.asarray(list(video_ids))
        R_sfm = np.asarray(R_sfm, dtype=np.float64).reshape(-1, 3, 3)
        if len(vids) != len(R_sfm):
            raise ValueError(f"{len(vids)} video ids but {len(R_sfm)} rotations")
        self.seed, self.epoch, self.balance = seed, 0, balance
        self.rank, self.world_size = rank, world_size
        self._skip = 0
        self._yielded = 0
        self._groups: List[Tuple[np.ndarray, np.ndarray]] = []  # (dataset positions, eligible local pairs)
        for vid in dict.fromkeys(vids.tolist()):
            pos = np.flatnonzero(vids == vid)
            cand = eligible_pairs(R_sfm[pos], min_gap, max_gap, min_angle_deg, max_angle_deg)
            self._groups.append((pos, cand))
        sizes = [len(p) for p, _ in self._groups]
        default = int(round(np.mean(sizes))) if sizes else 0
        self.pairs_per_video = pairs_per_video if pairs_per_video is not None else default

    @classmethod
    def from_dataset(cls, dataset: Any, **kwargs: Any) -> "PairSampler":
        """Sampler over an :class:`~acciturn_data.loader.AcciTurnDataset` (rotations from its index)."""
        return cls(dataset.video_ids, dataset.R_sfm(), **kwargs)

    def set_epoch(self, epoch: int) -> None:
        self.epoch = int(epoch)
        self._skip = 0

    def epoch_pairs(self) -> np.ndarray:
        """All pairs of this epoch across ranks and workers, shuffled, ``(P, 2)``."""
        rng = np.random.default_rng([self.seed, self.epoch])
        chunks = []
        for pos, cand in self._groups:
            n = self.pairs_per_video if self.balance else len(pos)
            chunks.append(pos[draw_pairs(cand, n, rng)])
        pairs = np.concatenate(chunks) if chunks else np.zeros((0, 2), dtype=np.int64)
        return pairs[rng.permutation(len(pairs))]

    def _part(self) -> np.ndarray:
        number, parts = part_number(self.rank, self.world_size)
        return split_part(self.epoch_pairs(), number, parts)

    def __len__(self) -> int:
        return len(self._part())

    def __iter__(self) -> Iterator[Tuple[int, int]]:
        part = self._part()
        start, self._skip = self._skip, 0
        self._yielded = start
        for i, j in part[start:].tolist():
            self._yielded += 1
            yield i, j

    def state_dict(self) -> Dict[str, Any]:
        """Seed, epoch and the number of pairs of this epoch already yielded."""
        return {"seed": self.seed, "epoch": self.epoch, "yielded": self._yielded}

    def load_state_dict(self, state: Dict[str, Any]) -> None:
        """Resume: the next iteration continues the recorded epoch after its ``yielded`` pairs."""
        self.seed, self.epoch, self._skip = int(state["seed"]), int(state["epoch"]), int(state["yielded"])
        self._yielded = self._skip


def stream_pairs(
    samples: Iterable[Dict[str, Any]],
    *,
    pairs_per_video: Optional[int] = None,
    min_gap: int = 1,
    max_gap: Optional[int] = None,
    min_angle_deg: float = 0.0,
    max_angle_deg: float = 180.0,
    seed: int = 0,
    epoch: int = 0,
) -> Iterator[Tuple[Dict[str, Any], Dict[str, Any]]]:
    """Pairs of samples from a stream in which each clip's samples arrive together.

    Use inside a streaming worker over ``load(..., partition="video").stream()`` (clips are
    then never split between workers). Pairs of a clip are drawn when the clip ends, seeded by
    ``(seed, epoch, video_id)``, so the result does not depend on which worker reads the clip.
    ``pairs_per_video`` defaults to the clip's number of frames.
    """
    group: List[Dict[str, Any]] = []

    def flush() -> Iterator[Tuple[Dict[str, Any], Dict[str, Any]]]:
        if not group:
            return
        group.sort(key=lambda s: s["frame_index"])
        R = np.stack([s["R_sfm"] for s in group])
        cand = eligible_pairs(R, min_gap, max_gap, min_angle_deg, max_angle_deg)
        vid_seed = seed_from_text(group[0]["video_id"])
        rng = np.random.default_rng([seed, epoch, vid_seed])
        n = pairs_per_video if pairs_per_video is not None else len(group)
        for a, b in draw_pairs(cand, n, rng).tolist():
            yield group[a], group[b]

    current = None
    for sample in samples:
        if sample["video_id"] != current:
            yield from flush()
            group, current = [], sample["video_id"]
        group.append(sample)
    yield from flush()
