"""Frame pairs (i, j) of the same clip for stage-1 (relative pose) training.

Eligibility of a pair within a clip (:class:`PairOptions`):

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

import dataclasses
from dataclasses import dataclass
from typing import Any, Dict, Iterable, Iterator, List, Mapping, Optional, Sequence, Tuple

import numpy as np

from . import so3
from .config import from_dict
from .hashing import seed_from_text
from .partition import group_positions, part_number, split_part


@dataclass(frozen=True)
class PairOptions:
    """Which pairs of a clip are eligible and how many an epoch draws per clip.

    ``min_gap``/``max_gap``: bounds on the distance of the two frames' positions in the clip
    (``max_gap=None``: no upper bound); ``min_angle_deg``/``max_angle_deg``: bounds on their
    relative rotation angle in degrees; ``pairs_per_video``: pairs per clip and epoch
    (``None``: the sampler's default, see :class:`PairSampler` and :func:`stream_pairs`).
    ``TrainConfig.pairs`` is one of these; in a JSON config it is the object of these keys.
    """

    min_gap: int = 1
    max_gap: Optional[int] = None
    min_angle_deg: float = 0.0
    max_angle_deg: float = 180.0
    pairs_per_video: Optional[int] = None

    @classmethod
    def from_dict(cls, data: Mapping[str, Any], where: str = "pairs") -> "PairOptions":
        """Options from a JSON object, checked by :func:`acciturn_data.config.from_dict`: an
        unknown key or a value of the wrong type raises
        :class:`~acciturn_data.errors.ConfigError` (a ``ValueError``) naming ``where`` and the
        key (``pairs.min_gap``); missing keys keep their defaults."""
        return from_dict(cls, data, where)

    @classmethod
    def keys(cls) -> Tuple[str, ...]:
        return tuple(f.name for f in dataclasses.fields(cls))

    def to_dict(self) -> Dict[str, Any]:
        """The JSON object of these options (every key, in field order)."""
        return dataclasses.asdict(self)

    def eligibility(self) -> Tuple[int, Optional[int], float, float]:
        """``(min_gap, max_gap, min_angle_deg, max_angle_deg)``, the arguments of :func:`eligible_pairs`."""
        return self.min_gap, self.max_gap, self.min_angle_deg, self.max_angle_deg


def _options(options: Optional[PairOptions], **keywords: Any) -> PairOptions:
    """``options`` or the options of the keyword form; the two are not mixed (a keyword that
    differs from its default next to ``options`` raises :class:`TypeError`)."""
    if options is None:
        return PairOptions(**keywords)
    default = PairOptions()
    mixed = sorted(k for k, v in keywords.items() if v != getattr(default, k))
    if mixed:
        raise TypeError(f"give either options= or the keyword(s) {', '.join(mixed)}, not both")
    return PairOptions.from_dict(options)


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

    Iterating yields ``(i, j)`` positions into the dataset the sampler was built from. The pair
    settings come as ``options=PairOptions(...)`` or as the same-named keywords (not both);
    ``pairs_per_video=None`` draws the mean number of frames per clip from every clip.
    """

    def __init__(
        self,
        video_ids: Sequence[str],
        R_sfm: np.ndarray,
        *,
        options: Optional[PairOptions] = None,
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
        opts = _options(options, pairs_per_video=pairs_per_video, min_gap=min_gap, max_gap=max_gap,
                        min_angle_deg=min_angle_deg, max_angle_deg=max_angle_deg)
        vids = np.asarray(list(video_ids))
        R_sfm = np.asarray(R_sfm, dtype=np.float64).reshape(-1, 3, 3)
        if len(vids) != len(R_sfm):
            raise ValueError(f"{len(vids)} video ids but {len(R_sfm)} rotations")
        self.options = opts
        self.seed, self.epoch, self.balance = seed, 0, balance
        self.rank, self.world_size = rank, world_size
        self._skip = 0
        self._yielded = 0
        # (dataset positions, eligible local pairs) per clip, clips in order of first appearance
        self._groups: List[Tuple[np.ndarray, np.ndarray]] = [
            (pos, eligible_pairs(R_sfm[pos], *opts.eligibility())) for pos in group_positions(vids).values()]
        sizes = [len(p) for p, _ in self._groups]
        default = int(round(np.mean(sizes))) if sizes else 0
        self.pairs_per_video = opts.pairs_per_video if opts.pairs_per_video is not None else default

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
    options: Optional[PairOptions] = None,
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
    The pair settings come as ``options=PairOptions(...)`` or as keywords (not both);
    ``pairs_per_video=None`` draws as many pairs as the clip has frames.
    """
    opts = _options(options, pairs_per_video=pairs_per_video, min_gap=min_gap, max_gap=max_gap,
                    min_angle_deg=min_angle_deg, max_angle_deg=max_angle_deg)
    group: List[Dict[str, Any]] = []

    def flush() -> Iterator[Tuple[Dict[str, Any], Dict[str, Any]]]:
        if not group:
            return
        group.sort(key=lambda s: s["frame_index"])
        R = np.stack([s["R_sfm"] for s in group])
        cand = eligible_pairs(R, *opts.eligibility())
        vid_seed = seed_from_text(group[0]["video_id"])
        rng = np.random.default_rng([seed, epoch, vid_seed])
        n = opts.pairs_per_video if opts.pairs_per_video is not None else len(group)
        for a, b in draw_pairs(cand, n, rng).tolist():
            yield group[a], group[b]

    current = None
    for sample in samples:
        if sample["video_id"] != current:
            yield from flush()
            group, current = [], sample["video_id"]
        group.append(sample)
    yield from flush()
