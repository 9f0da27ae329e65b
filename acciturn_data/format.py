"""Layout of a release directory: file names, shard member names and sample keys.

A release is a directory holding::

    manifest.json            written last; without it the directory is not a release
    index.parquet            one row per sample (see docs/schema.md)
    videos.parquet           one row per clip, including failed and rejected clips
    shards/<split>-NNNNNN.tar WebDataset shards: <key>.jpg, <key>.json, optional <key>.mask.png

Shards hold one split each, every clip's frames are contiguous, and a clip never spans
shards unless it alone exceeds the shard size target.
"""

from __future__ import annotations

import re

MANIFEST = "manifest.json"
INDEX = "index.parquet"
VIDEOS = "videos.parquet"
SHARD_DIR = "shards"
SPLITS = ("train", "val", "test")
MEMBERS = ("jpg", "json", "mask.png")  # member suffixes, in the order written
_ID = re.compile(r"^[A-Za-z0-9_-]{1,80}$")


def check_id(video_id: str) -> str:
    """Return ``video_id`` if it is usable in a sample key (letters, digits, ``_``, ``-``)."""
    if not isinstance(video_id, str) or not _ID.match(video_id):
        raise ValueError(
            f"invalid video id {video_id!r}: use 1-80 letters, digits, '_' or '-' (no dots, "
            "which WebDataset reads as member separators)"
        )
    return video_id


def sample_key(video_id: str, frame_index: int) -> str:
    """``<video_id>__<frame_index:06d>``: unique per frame and free of dots."""
    return f"{check_id(video_id)}__{int(frame_index):06d}"


def shard_name(split: str, number: int) -> str:
    """Relative path of shard ``number`` of ``split``."""
    return f"{SHARD_DIR}/{split}-{number:06d}.tar"
