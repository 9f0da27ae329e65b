"""Splitting work over processes: distributed ranks × DataLoader workers, and clip runs.

A *part* is one (rank, worker) slot: part ``rank * workers + worker`` of ``world * workers``.
Everything that shares an epoch between processes (map-style and streaming datasets, pair
samplers, the trainer) takes its share from here, so they agree on who reads what. torch is
never imported: an initialised ``torch.distributed`` or a DataLoader worker is noticed only
when torch is already loaded.
"""

from __future__ import annotations

import os
import sys
from typing import Dict, List, Optional, Sequence, Tuple

import numpy as np


def default_rank() -> Tuple[int, int]:
    """(rank, world size) from an initialised torch.distributed, else RANK/WORLD_SIZE, else (0, 1)."""
    dist = sys.modules.get("torch.distributed")
    if dist is not None and dist.is_available() and dist.is_initialized():
        return dist.get_rank(), dist.get_world_size()
    return int(os.environ.get("RANK", 0)), int(os.environ.get("WORLD_SIZE", 1))


def worker_slot() -> Tuple[int, int]:
    """(worker id, number of workers) inside a torch DataLoader worker, else (0, 1)."""
    data = sys.modules.get("torch.utils.data")
    if data is not None:
        info = data.get_worker_info()
        if info is not None:
            return info.id, info.num_workers
    return 0, 1


def part_number(rank: Optional[int] = None, world_size: Optional[int] = None) -> Tuple[int, int]:
    """(this process's part, number of parts) over ranks × DataLoader workers; ``None`` takes
    the rank / world size from :func:`default_rank`."""
    default_r, default_w = default_rank()
    rank = default_r if rank is None else rank
    world = default_w if world_size is None else world_size
    worker, workers = worker_slot()
    return rank * workers + worker, world * workers


def split_part(items: np.ndarray, number: int, parts: int) -> np.ndarray:
    """Part ``number`` of ``parts`` near-equal contiguous pieces of ``items`` (sizes differ by
    at most one; every item is in exactly one part)."""
    return np.array_split(np.asarray(items), parts)[number]


def equal_share(items: np.ndarray, number: int, parts: int) -> np.ndarray:
    """Part ``number``'s contiguous share when every part must get the same length (DDP needs
    the same number of steps on every rank): up to ``parts - 1`` items are left out."""
    per = len(items) // parts
    return np.asarray(items)[number * per : (number + 1) * per]


def run_starts(keys: Sequence[str]) -> np.ndarray:
    """Positions where a new run of equal consecutive ``keys`` begins (``[0, ...]``; empty for
    no keys). With the index sorted by clip, a run is one clip's frames."""
    k = np.asarray(list(keys) if not isinstance(keys, np.ndarray) else keys)
    if len(k) == 0:
        return np.zeros(0, dtype=np.int64)
    return np.flatnonzero(np.r_[True, k[1:] != k[:-1]])


def group_positions(keys: Sequence[str]) -> Dict[str, np.ndarray]:
    """Positions of each distinct key (clip id), in order of first appearance; the positions of a
    key are increasing. Works whether or not equal keys are contiguous."""
    k = np.asarray(list(keys) if not isinstance(keys, np.ndarray) else keys)
    if len(k) == 0:
        return {}
    uniq, first, inverse = np.unique(k, return_index=True, return_inverse=True)
    order = np.argsort(inverse, kind="stable")
    bounds = np.r_[0, np.cumsum(np.bincount(inverse, minlength=len(uniq)))]
    groups = {str(uniq[u]): order[bounds[u]:bounds[u + 1]] for u in range(len(uniq))}
    return {str(uniq[u]): groups[str(uniq[u])] for u in np.argsort(first, kind="stable")}


def clip_owner(keys: Sequence[str], parts: int) -> np.ndarray:
    """For each position, the part that reads it when whole clips go to one part each: a clip
    goes to the part in which its first position falls (``(first * parts) // n``)."""
    n = len(keys)
    first = run_starts(keys)
    return np.repeat((first * parts) // max(n, 1), np.diff(np.r_[first, n])).astype(np.int64)


__all__: List[str] = ["default_rank", "worker_slot", "part_number", "split_part", "equal_share", "run_starts",
                      "group_positions", "clip_owner"]
