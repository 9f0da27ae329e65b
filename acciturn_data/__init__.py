"""acciturn-data: the Accidental Turntables dataset release format, loaders and evaluator.

Import cost is light (numpy, pyarrow, Pillow); torch is only needed by
:mod:`acciturn_data.baseline` and :mod:`acciturn_data.torch`. The remote client behind
:func:`download` is imported on first use.
"""

from typing import Any

__version__ = "0.1.0"

from .errors import AcciturnError, AcciturnWarning, ReleaseError  # noqa: E402
from .dataset import AcciTurnDataset, IndexSampler, ReadOptions, load  # noqa: E402
from .release import Release, Selection, open_release  # noqa: E402


def __getattr__(name: str) -> Any:
    if name == "download":
        from .downloads import download

        return download
    raise AttributeError(f"module 'acciturn_data' has no attribute {name!r}")


__all__ = ["__version__", "load", "download", "open_release", "Release", "ReleaseError", "AcciTurnDataset",
           "IndexSampler", "ReadOptions", "Selection", "AcciturnError", "AcciturnWarning"]
