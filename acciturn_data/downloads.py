"""``download()``: a local release folder holding only what a selection needs, linked into the
content-addressed cache of :mod:`acciturn_data.remote`.

The folder's files are symbolic links to cached blobs (whole shards) or to partial shards
(only the selected samples, fetched by Range; :mod:`acciturn_data.ranged`), beside the
release's own manifest and tables and a ``download.json`` record (:func:`download_record`
writes it; :func:`acciturn_data.ranged.view_holdings` reads it). An update is assembled next
to the old folder and swapped in atomically (:mod:`acciturn_data.outputs`). Every network
setting is the one :class:`~acciturn_data.transfer.TransferConfig` a call is given or builds.
"""

from __future__ import annotations

import json
import os
import secrets
from contextlib import contextmanager
from pathlib import Path
from typing import Any, Dict, FrozenSet, Iterator, List, Optional, Sequence, Tuple, Union

from filelock import FileLock
from tqdm import tqdm

from .atomic import read_json_dict, write_atomic
from .format import INDEX, MANIFEST, VIDEOS, UnsafePathError, join_inside
from .hashing import sha256_bytes
from .outputs import PARTIAL_MARKER, check_output, recover_release, release_problem, remove_ours, replace_release
from .release import Selection, open_release
from .ranged import DOWNLOAD_RECORD, RECORD_FORMAT, held_spans
from .remote import RemoteFiles
from .sources import LocalFiles, resolve_files
from .transfer import DownloadError, TransferConfig, blob_ok, file_transfer

__all__ = ["download", "download_record", "FolderFiles", "TransferConfig"]


def download_record(links: Dict[str, Path]) -> bytes:
    """The :data:`~acciturn_data.ranged.DOWNLOAD_RECORD` of a download folder whose shards link
    to ``links`` (release path -> blob or partial shard): which shards it holds whole and which
    in part (with their samples' keys)."""
    shards: Dict[str, Any] = {}
    for rel, target in sorted(links.items()):
        held = held_spans(target)
        shards[rel] = {"held": "whole"} if held is None else {"held": "partial", "keys": [s.key for s in held]}
    return json.dumps({"format": RECORD_FORMAT, "version": 1, "files": shards}, indent=1, sort_keys=True).encode()


def _view_problem(folder: Path) -> Optional[str]:
    """None when ``folder`` is a release folder written by :func:`download` (our manifest and
    only symbolic links to the files it lists); otherwise why not."""

    problem = release_problem(folder, (DOWNLOAD_RECORD,))
    if problem:
        return problem
    manifest = read_json_dict(folder / MANIFEST) or {}
    own = [e["path"] for e in manifest.get("files", []) if isinstance(e, dict) and isinstance(e.get("path"), str)
           and os.path.lexists(folder / e["path"]) and not (folder / e["path"]).is_symlink()]
    if own:
        return f"holds a release with files of its own (e.g. {own[0]}), not a folder written by acciturn download"
    return None


@contextmanager
def _folder_lock(folder: Path, cache: Path) -> Iterator[None]:
    """Exclusive lock on ``folder`` (an existing directory) between processes, taken on the
    directory itself so nothing is written for it (``flock``; a lock file in ``cache`` where
    ``flock`` is unavailable)."""
    try:
        import fcntl
    except ImportError:  # not POSIX
        key = sha256_bytes(str(folder.resolve()).encode())[:32]
        (cache / "locks").mkdir(parents=True, exist_ok=True)
        with FileLock(str(cache / "locks" / f"folder-{key}.lock")):
            yield
        return
    fd = os.open(folder, os.O_RDONLY)
    try:
        fcntl.flock(fd, fcntl.LOCK_EX)
        yield
    finally:
        os.close(fd)  # releases the lock


def _link_target(link: Path) -> Optional[Path]:
    try:
        return Path(os.readlink(link)) if link.is_symlink() else None
    except OSError:
        return None


def _view_links(out: Path, manifest: Dict) -> Dict[str, Path]:
    """The files of ``manifest`` that the view ``out`` links, and their targets."""
    links = {}
    for entry in manifest.get("files", []):
        try:
            target = _link_target(join_inside(out, entry["path"], f"{out / MANIFEST}", target_name=entry["sha256"]))
        except (UnsafePathError, KeyError, TypeError):
            continue
        if target is not None:
            links[entry["path"]] = target
    return links


def _up_to_date(out: Path, raw: bytes, manifest: Dict, blobs: Dict[str, Path]) -> bool:
    """``out`` is our view of this exact manifest, links every file in ``blobs`` to its blob and
    its download record says what it links."""

    try:
        if (out / MANIFEST).read_bytes() != raw or _view_problem(out):
            return False
        if not all(_link_target(out / rel) == Path(os.path.abspath(blob)) for rel, blob in blobs.items()):
            return False
        return (out / DOWNLOAD_RECORD).read_bytes() == download_record(_view_links(out, manifest))
    except OSError:
        return False


def download(
    source: Union[str, Sequence[str], None] = None,
    split: Union[None, str, Sequence[str]] = None,
    max_cali_err: Optional[float] = None,
    version: Optional[str] = None,
    *,
    categories: Optional[Sequence[str]] = None,
    video_ids: Optional[Sequence[str]] = None,
    dest: Optional["str | os.PathLike"] = None,
    whole_shards: bool = False,
    selection: Optional[Selection] = None,
    transfer: Optional[TransferConfig] = None,
) -> Path:
    """Fetch the manifest and index of a release, then only the samples the filter selects.

    Returns a local release directory (default ``<cache>/releases/<name>/<version>``) whose
    files are symbolic links into the cache; ``load(source=<that directory>, ...)`` with the
    same or a narrower filter then reads it without the network. A shard of which the filter
    selects a small part becomes a partial shard holding only the selected samples, fetched with
    Range requests (see :mod:`acciturn_data.ranged`); ``whole_shards=True`` fetches every shard
    that holds a selected sample whole. The folder's ``download.json`` records which shards it
    holds whole and which in part; ``acciturn verify`` checks what it holds. Cached blobs and
    partial shards are re-hashed and fetched again when corrupt. ``source`` may also be a
    release folder on local disk: its files are copied into the cache and checked like any
    download (:class:`FolderFiles`).

    ``dest`` may be missing, an empty folder, or a folder an earlier ``download`` wrote; anything
    else is refused (nothing in it is touched). An earlier download is updated atomically: the new
    folder (with the shards of the earlier one that this release still lists) is assembled next
    to it and swapped in, so readers see either the old or the new release, never a mix.
    Concurrent downloads into the same folder each keep what the others added: the update is
    committed under a lock only when nothing the folder holds by then would be lost, otherwise
    the selection is widened by it and fetched again (from the cache). A shard listed with a
    size beyond :func:`~acciturn_data.transfer.max_file_bytes` is refused before any file is
    written, and a failed download leaves no folder of its own behind. The filters are those of
    :class:`~acciturn_data.release.Selection` (``selection=`` stands for all four); here
    ``split=None`` (all splits) is the default.

    ``transfer``: the network settings of this call (a
    :class:`~acciturn_data.transfer.TransferConfig`: the cache, retries, deadlines, size limits,
    the offline switch); None builds one from the environment now. Either way the settings are
    fixed for the whole call.
    """
    if selection is None:
        selection = Selection(split, max_cali_err, categories, video_ids)
    elif any(v is not None for v in (split, max_cali_err, categories, video_ids)):
        raise TypeError("download(): give either selection= or split/max_cali_err/categories/video_ids, not both")
    transfer = TransferConfig.of(transfer)
    release = open_release(resolve_files(source, version, transfer), version=version)
    local_source = release.files.root if isinstance(release.files, LocalFiles) else None
    if local_source is not None:
        release.files = FolderFiles(local_source, transfer)
    rows = release.select(selection)
    shards = sorted(set(rows.column("shard").to_pylist()))
    for rel in shards:
        transfer.check_file_size(f"{release.files.describe()}/{rel}", release.file_entry(rel)["size"])
    out = Path(dest) if dest is not None else transfer.cache / "releases" / release.name / release.version
    inputs = [p for p in (local_source, transfer.cache / "blobs") if p is not None]
    check_output(out, "release", overwrite=True, inputs=inputs, owner=_view_problem)
    created = [p for p in [out.parent, *out.parent.parents] if not p.exists()]
    try:
        for _ in range(_ROUNDS):
            done = _download_once(release, rows, shards, out, inputs, ranged=not whole_shards, transfer=transfer)
            if done is not None:
                return done
        raise DownloadError(f"{out}: other downloads into it changed it {_ROUNDS} times while this one ran; "
                            "run it again")
    except BaseException:
        for folder in created:  # deepest first; only the folders this call made and left empty
            try:
                folder.rmdir()
            except OSError:
                break
        raise


_ROUNDS = 20  # tries to commit while concurrent downloads into the same folder commit first


def _download_once(release: Any, rows: Any, shards: List[str], out: Path, inputs: List, ranged: bool,
                   transfer: TransferConfig) -> Optional[Path]:
    """Fetch ``rows`` and what ``out`` holds now, and commit the view; None when another download
    changed ``out`` in between so that committing would lose what it added (the caller tries again)."""
    remote = isinstance(release.files, RemoteFiles)
    if remote and ranged:
        release.files.select(_with_earlier(release, rows, _earlier(out, release)))
    blobs: Dict[str, Path] = {}
    for rel in tqdm([INDEX, VIDEOS] + shards, desc=f"{release.name} {release.version}", unit="file", disable=None):
        entry = release.file_entry(rel)
        cached = remote and release.files.local_copy(rel, entry["sha256"], entry["size"]) is not None
        blob = release.fetch(rel)
        if cached and release.repair(rel):  # a blob cached earlier is re-hashed; corrupt ones are fetched again
            blob = release.fetch(rel)
        blobs[rel] = blob
    if _up_to_date(out, release.manifest_raw, release.manifest, blobs):
        return out  # nothing to write (works on a read-only folder)
    try:
        out.parent.mkdir(parents=True, exist_ok=True)
        with _folder_lock(out.parent, transfer.cache):
            return _commit(out, release, blobs, inputs)
    except PermissionError as exc:
        raise DownloadError(f"{out}: cannot write the release folder ({exc})") from None


def _earlier(out: Path, release: Any) -> Dict[str, Tuple[Path, Optional[FrozenSet[str]]]]:
    """What the download folder ``out`` holds of this release's files (its links to intact
    cached files of the same sha256): path -> (link target, ``None`` when held whole, else the
    keys its partial shard holds). Empty when ``out`` is not a download folder."""
    if not out.is_dir() or _view_problem(out):
        return {}
    entries = {e["path"]: e for e in release.manifest["files"]}
    held: Dict[str, Tuple[Path, Optional[FrozenSet[str]]]] = {}
    for rel, target in _view_links(out, read_json_dict(out / MANIFEST) or {}).items():
        entry = entries.get(rel)
        if entry is None or target.name != entry["sha256"] or not blob_ok(target, entry["size"]):
            continue
        spans = held_spans(target)
        held[rel] = (target, None if spans is None else frozenset(s.key for s in spans))
    return held


def _with_earlier(release: Any, rows: Any, earlier: Dict[str, Tuple[Path, Optional[FrozenSet[str]]]]) -> Any:
    """``rows`` and the rows of the samples that an earlier download holds in partial shards
    that are still part of this release (so an update keeps them; their bytes are copied from
    the cache, not fetched again). Shards held whole are kept whole by :func:`_commit`."""
    keys = set().union(*(held for _, held in earlier.values() if held))
    if not keys:
        return rows
    import pyarrow as pa
    import pyarrow.compute as pc

    index = release.index
    keys.update(rows["key"].to_pylist())
    return index.filter(pc.is_in(index["key"], pa.array(sorted(keys), pa.string())))


def _commit(out: Path, release: Any, blobs: Dict[str, Path], inputs: List) -> Optional[Path]:
    """Assemble the view next to ``out`` and swap it in (caller holds the folder lock). Every
    file ``out`` holds now stays held: shards this download did not fetch keep their link, a
    shard held whole stays whole; None (nothing written) when ``out`` holds samples of a shard
    that ``blobs`` lacks (another download added them after this one looked)."""
    recover_release(out)
    for stale in out.parent.glob(f".{out.name}.download-*"):  # left by a killed download (we hold the lock)
        if (stale / PARTIAL_MARKER).is_file():
            remove_ours(stale)
    check_output(out, "release", overwrite=True, inputs=inputs, owner=_view_problem)  # again, under the lock
    links = {rel: Path(os.path.abspath(blob)) for rel, blob in blobs.items()}
    for rel, (target, held) in _earlier(out, release).items():
        mine = links.get(rel)
        spans = held_spans(mine) if mine is not None else None
        if mine is None or (held is None and spans is not None):
            links[rel] = target
        elif held is not None and spans is not None and not held <= {s.key for s in spans}:
            return None
    tmp = out.parent / f".{out.name}.download-{os.getpid()}-{secrets.token_hex(4)}"
    tmp.mkdir()
    (tmp / PARTIAL_MARKER).touch()
    try:
        where = f"{release.files.describe()}/{MANIFEST}"
        for rel, target in links.items():
            link = join_inside(tmp, rel, where)
            link.parent.mkdir(parents=True, exist_ok=True)
            os.symlink(target, link)
        write_atomic(tmp / DOWNLOAD_RECORD, download_record(links))
        write_atomic(tmp / MANIFEST, release.manifest_raw)
        open_release(tmp)  # a view that does not open is never swapped in
        return replace_release(tmp, out)
    except BaseException:
        remove_ours(tmp)
        raise


class FolderFiles(RemoteFiles):
    """A release folder on local disk read like a mirror (for :func:`~acciturn_data.download`):
    its files are copied into the content-addressed cache, checked against the manifest on the
    way like any download, and partial shards hold only the selected samples. Paths are joined
    as :class:`~acciturn_data.sources.LocalFiles` joins them (nothing outside the folder)."""

    network = False
    transport = staticmethod(file_transfer)  # type: ignore[assignment]

    def __init__(self, root: Path, transfer: Optional[TransferConfig] = None) -> None:
        super().__init__(transfer)
        self.bases = [str(root)]
        self.local = LocalFiles(Path(root))

    def describe(self) -> str:
        return self.local.describe()

    def manifest_bytes(self) -> bytes:
        return self.local.manifest_bytes()

    def _locations(self, rel: str, sha256: Optional[str] = None) -> List[Tuple[str, str]]:
        return [(self.describe(), str(self.local.fetch(rel, sha256)))]
