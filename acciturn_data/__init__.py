"""acciturn-data: the Accidental Turntables dataset release format, loaders and evaluator.

Import cost is light (numpy, pyarrow, Pillow); torch is only needed by
:mod:`acciturn_data.baseline`.
"""

__version__ = "0.1.0"

from .loader import AcciTurnDataset, Release, ReleaseError, load, open_release  # noqa: E402
from .remote import download  # noqa: E402


__all__ = ["__version__", "load", "download", "open_release", "Release", "ReleaseError", "AcciTurnDataset"]
