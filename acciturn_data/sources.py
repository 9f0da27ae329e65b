"""Where a release's files come from: one small protocol, and the local-disk source.

A *source* gives a release's bytes to the reader (:mod:`acciturn_data.release`):
``describe()`` (a name for messages), ``manifest_bytes()`` (the raw ``manifest.json``) and
``fetch(rel, sha256, size)`` (a local path holding file ``rel``; remote sources download and
check it first). Remote sources may also offer ``repair(rel, sha256, size)`` (refetch a
corrupt cached copy) and ``select(rows)`` (fetch only the byte ranges of selected samples).
:class:`LocalFiles` reads a folder; :class:`acciturn_data.remote.MirrorFiles` reads
``http(s)://`` mirrors and :class:`acciturn_data.remote.HubFiles` ``hf://`` repositories
(imported only for such a source), each with the
:class:`~acciturn_data.transfer.TransferConfig` it was made with.
Nothing here imports the reader, the dataset or any writer.
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import TYPE_CHECKING, Any, Optional, Protocol, Sequence, Union, runtime_checkable

from .errors import ReleaseError
from .format import INDEX, MANIFEST, UnsafePathError, join_inside

if TYPE_CHECKING:
    from .transfer import TransferConfig

__all__ = ["Source", "ReleaseFiles", "LocalFiles", "resolve_files"]


@runtime_checkable
class ReleaseFiles(Protocol):
    """What the reader needs from a source of release files."""

    def describe(self) -> str: ...

    def manifest_bytes(self) -> bytes: ...

    def fetch(self, rel: str, sha256: Optional[str] = None, size: Optional[int] = None) -> Path: ...


class LocalFiles:
    """File access for a release on local disk."""

    def __init__(self, root: Path) -> None:
        self.root = root

    def describe(self) -> str:
        return str(self.root)

    def manifest_bytes(self) -> bytes:
        path = self.root / MANIFEST
        if not self.root.is_dir():
            raise ReleaseError(f"{self.root}: no such release directory")
        if not path.is_file():
            hint = ""
            if self.root.name.endswith(".partial") or any(self.root.glob("*.tar")) or (self.root / INDEX).exists():
                hint = " (it looks like an interrupted or incomplete write)"
            raise ReleaseError(f"{self.root}: not a release: {MANIFEST} is missing{hint}")
        return path.read_bytes()

    def fetch(self, rel: str, sha256: Optional[str] = None, size: Optional[int] = None) -> Path:
        try:
            path = join_inside(self.root, rel, f"{self.root / MANIFEST}", target_name=sha256)
        except UnsafePathError as exc:
            raise ReleaseError(str(exc)) from None
        if not path.is_file():
            raise ReleaseError(f"{path}: listed in the manifest but missing")
        # a link into the blob cache (a downloaded release) is followed now, so that readers keep
        # the file they opened when an update swaps in a new folder
        return path.resolve() if path.is_symlink() else path



Source = Union[str, os.PathLike, Sequence[str], ReleaseFiles, None]


def resolve_files(source: Source, version: Optional[str] = None, transfer: Optional["TransferConfig"] = None) -> Any:
    """The source object for ``source``: a folder (:class:`LocalFiles`), an ``http(s)://`` or
    ``hf://`` address or a list of mirrors (:func:`acciturn_data.remote.remote_files`, at
    ``version`` where given, with the network settings ``transfer``, None: read from the
    environment now); ``None`` reads ``$ACCITURN_SOURCE``. A source object (a
    :class:`ReleaseFiles`, e.g. ``remote_files(url, transfer=...)``) is returned as it is."""
    if isinstance(source, ReleaseFiles):
        return source
    if source is None:
        source = os.environ.get("ACCITURN_SOURCE")
        if not source:
            raise ReleaseError("no source given and ACCITURN_SOURCE is not set")
    if isinstance(source, (list, tuple)) or "://" in os.fspath(source):
        from .remote import remote_files  # the remote client is only loaded when needed

        return remote_files(source if isinstance(source, (list, tuple)) else os.fspath(source), version, transfer)
    return LocalFiles(Path(os.fspath(source)).expanduser())
