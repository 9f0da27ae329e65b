"""``acciturn_data.loader``: the reading side in one import, for code written against it.

The reader lives in three modules, each readable on its own: :mod:`acciturn_data.sources`
(where files come from), :mod:`acciturn_data.release` (:func:`open_release`, :class:`Release`,
:class:`Selection`) and :mod:`acciturn_data.dataset` (:func:`load`, :class:`AcciTurnDataset`,
:class:`IndexSampler`). This module re-exports their public names.
"""

from .dataset import AcciTurnDataset, IndexSampler, load
from .errors import ReleaseError
from .release import Release, Selection, index_faults, index_problems, open_release, read_parquet_bytes
from .sources import LocalFiles, Source

__all__ = ["AcciTurnDataset", "IndexSampler", "Release", "ReleaseError", "Selection", "load", "open_release",
           "index_faults", "index_problems", "read_parquet_bytes", "LocalFiles", "Source"]
