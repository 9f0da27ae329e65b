"""The dataset over selected samples: ``load(source, split, max_cali_err, ...)`` →
:class:`AcciTurnDataset`, map-style and streaming, and :class:`IndexSampler`.

Filters are resolved on ``index.parquet`` before any shard is touched
(:mod:`acciturn_data.release`); only the shards that hold selected samples are opened (or
downloaded, for remote sources). Map-style access (``ds[i]``) reads one sample's members by
their byte ranges; streaming (``iter(ds)``) reads each run of consecutive selected samples with
one read. Every sample's bytes are checked on every read against their checksum in the index
(``sample_xxh3_128``, or ``sample_sha256`` in releases before schema 1.3.0; see
:mod:`acciturn_data.hashing`) and every record against the sample schema, and errors name the
shard and sample. Only JPEG, PNG and JSON members listed in the index are ever decoded. Shards
are read into process memory, never mapped: the bytes checked are the bytes decoded, whatever
another process does to the file meanwhile, and a shard cut short is an error, never a SIGBUS.

A dataset's read options live in one :class:`ReadOptions` (``ds.options``); streaming is a
chain of small generators, as in WebDataset: read runs of adjacent samples → check each sample
and open its images (headers only) → decode them → mix them in a shuffle buffer. In a process
that is not a DataLoader worker the first two stages run a few samples ahead on a helper thread
(:func:`read_ahead`), while this thread decodes: Pillow decodes without holding the GIL, so on a
machine with a spare core reading and checking cost the decoding loop next to nothing.
"""

from __future__ import annotations

import functools
import inspect
import io
import os
import queue
import sys
import tarfile
import threading
import time
import warnings
from dataclasses import dataclass, fields, replace
from pathlib import Path
from typing import Any, Callable, Dict, Iterable, Iterator, List, NamedTuple, Optional, Sequence, Tuple, Union

import numpy as np
import pyarrow as pa
from PIL import Image, ImageFile, UnidentifiedImageError

from .errors import ConfigError, EmptySelectionWarning, ReleaseError, SelectionError
from .format import (INDEX, INDEX_STORAGE_COLUMNS, MEMBER_SUFFIX, SAMPLE_SHA256, SAMPLE_XXH3_128, SPLITS,
                     index_added_column_problems)
from .hashing import sample_checksum_matches
from .jpeg_frame import jpeg_frame
from .partition import clip_owner, part_number, run_starts, split_part
from .release import Release, Selection, open_release, unheld_problem
from .sample_fields import Feature, SampleFields, sample_features
from .schema import SchemaError, parse_record, record_errors
from .sources import Source

__all__ = ["AcciTurnDataset", "IndexSampler", "ReadOptions", "load"]

BLOCK = 512  # tar block: every member's data starts right after its 512-byte header
_ZEROS = bytes(BLOCK)
_REGULAR = (tarfile.REGTYPE, tarfile.AREGTYPE)
_TAR_KIND = {tarfile.GNUTYPE_SPARSE: "a GNU sparse file", tarfile.CONTTYPE: "a contiguous file",
             tarfile.SYMTYPE: "a symbolic link", tarfile.LNKTYPE: "a hard link", tarfile.DIRTYPE: "a directory",
             tarfile.XHDTYPE: "a PAX extended header", tarfile.GNUTYPE_LONGNAME: "a GNU long-name header"}


def header_problem(block: "bytes | memoryview", name: str, size: int) -> Optional[str]:
    """Why the 512-byte ``block`` is not the tar header of the regular file ``name`` of ``size``
    bytes (e.g. "is a GNU sparse file, not a regular file"), or None when it is. The header as
    the writer writes it (type ``0``, the name NUL-padded, the size as 11 octal digits) is
    recognised by comparing bytes; any other is parsed by ``tarfile``."""
    block = bytes(block)
    if (len(block) == BLOCK and block[156] in b"0\0" and block[124:136] == b"%011o\0" % size
            and block[:100] == name.encode("utf-8").ljust(100, b"\0")):
        return None
    try:
        info = tarfile.TarInfo.frombuf(block, "utf-8", "surrogateescape")
    except tarfile.HeaderError as exc:
        return f"has no valid tar header before its data ({exc})"
    if info.type not in _REGULAR:
        return f"is {_TAR_KIND.get(info.type, f'of tar type {info.type!r}')}, not a regular file"
    if info.name != name or info.size != size:
        return f"has the tar header of {info.name!r} ({info.size} bytes), not of {name!r} ({size} bytes)"
    return None


@dataclass(frozen=True)
class ReadOptions:
    """How a dataset reads its samples (the keyword options of :func:`load` other than the
    source and the filters), stated once: :func:`load`'s signature and
    :class:`AcciTurnDataset` take their names and defaults from here.

    ``shuffle``/``seed``/``shuffle_buffer`` (streaming order), ``decode_mask``, ``transform``
    (applied to each sample dict), ``validate_records``, ``rank``/``world_size`` (None:
    torch.distributed or ``$RANK``/``$WORLD_SIZE``), ``partition`` (``"sample"`` or
    ``"video"``), ``format`` (None or ``"torch"``) and ``image_size`` (the letterbox size of
    ``format="torch"``). A value these do not allow raises
    :class:`~acciturn_data.errors.ConfigError` when the options are made."""

    shuffle: bool = False
    seed: int = 0
    shuffle_buffer: int = 1000
    decode_mask: bool = False
    transform: Optional[Callable[[Dict[str, Any]], Any]] = None
    validate_records: bool = True
    rank: Optional[int] = None
    world_size: Optional[int] = None
    partition: str = "sample"
    format: Optional[str] = None
    image_size: int = 224
    read_ahead: Optional[bool] = None

    def __post_init__(self) -> None:
        if self.partition not in ("sample", "video"):
            raise ConfigError(f"read options: partition must be 'sample' or 'video', not {self.partition!r}")
        if self.format not in (None, "torch"):
            raise ConfigError(f"read options: format must be None or 'torch', not {self.format!r}")
        if isinstance(self.image_size, bool) or not isinstance(self.image_size, (int, np.integer)) or self.image_size < 1:
            raise ConfigError(f"read options: image_size must be a positive integer, not {self.image_size!r}")
        object.__setattr__(self, "image_size", int(self.image_size))
        if self.read_ahead is not None and not isinstance(self.read_ahead, bool):
            raise ConfigError(f"read options: read_ahead must be True, False or None, not {self.read_ahead!r}")

    @classmethod
    def names(cls) -> Tuple[str, ...]:
        """The option names, in declaration order."""
        return tuple(f.name for f in fields(cls))

    @classmethod
    def updated(cls, base: Optional["ReadOptions"], settings: Dict[str, Any], where: str) -> "ReadOptions":
        """``base`` (or the defaults) with ``settings`` (option name -> value) replaced; a name
        that is no option raises ``TypeError`` naming ``where`` (e.g. ``"load()"``) and the options."""
        unknown = sorted(set(settings) - set(cls.names()))
        if unknown:
            raise TypeError(f"{where} got an unexpected keyword argument {unknown[0]!r} "
                            f"(read options are {', '.join(cls.names())})")
        if base is None:
            return cls(**settings)
        return replace(base, **settings) if settings else base


_OPTION_NAMES = frozenset(ReadOptions.names())


class AcciTurnDataset:
    """Selected samples of a release; map-style (``ds[i]``, ``len(ds)``) and streaming (``iter``).

    A sample is a dict: ``image`` (PIL RGB crop), ``mask`` (PIL "L" or None unless
    ``decode_mask``), ``R_sfm``, ``R_cali``, ``R_gt``, ``K`` (3×3 float64 or None),
    ``azimuth_deg``/``elevation_deg``/``inplane_deg``/``cali_err_deg`` (float or None),
    ``video_id``, ``frame_index``, ``key``, ``category``, ``split``, ``bbox_xyxy``.
    ``transform`` (if given) is applied to each sample dict.

    Streaming partitions one epoch's sample order into contiguous parts, one per (rank, worker),
    so every sample is seen exactly once per epoch across ranks and DataLoader workers. With
    ``shuffle`` the clip order is drawn from ``(seed, epoch)`` and samples are mixed in a
    buffer of ``shuffle_buffer`` drawn from ``(seed, epoch, part)``; call :meth:`set_epoch`.

    The read options are one :class:`ReadOptions`, ``ds.options``; each is also readable as an
    attribute (``ds.shuffle``, ``ds.format``, ...).
    """

    options: ReadOptions

    def __init__(self, release: Release, rows: pa.Table, options: Optional[ReadOptions] = None, *,
                 selection: Optional[Dict[str, Any]] = None, **settings: Any) -> None:
        """``options`` (or the defaults), with any of its fields given as keyword ``settings``
        replaced, say how samples are read."""
        self.options = ReadOptions.updated(options, settings, "AcciTurnDataset()")
        self.selection: Dict[str, Any] = dict(selection or {})
        self.release = release
        self.rows = rows
        self._epoch = _SharedEpoch()
        where = f"{release.files.describe()}/{INDEX}"
        problems = index_added_column_problems(rows.schema, where)
        if problems:
            raise ReleaseError("; ".join(problems))
        cols = rows.select(["key", "video_id", "frame_index", "shard", "sample_offset", "sample_size", SAMPLE_SHA256,
                            *(f"{m}_{what}" for m in MEMBER_SUFFIX for what in ("offset", "size"))]).to_pydict()
        self.keys: List[str] = cols["key"]
        self.video_ids: List[str] = cols["video_id"]
        self.frame_indices = np.asarray(cols["frame_index"], dtype=np.int64)
        self._shard: List[str] = cols["shard"]
        # per sample: offset, size, sha256 and the fast checksum (None where the index has none)
        fast = rows[SAMPLE_XXH3_128].to_pylist() if SAMPLE_XXH3_128 in rows.column_names else [None] * rows.num_rows
        self._span = (cols["sample_offset"], cols["sample_size"], cols[SAMPLE_SHA256], fast)
        self._loc = {m: (cols[f"{m}_offset"], cols[f"{m}_size"]) for m in MEMBER_SUFFIX}
        self.shards = sorted(set(self._shard))
        self._checked = bytearray(len(self.keys))  # records already validated in this process
        self._paths: Dict[str, Path] = {}
        self._handles: Dict[Tuple[int, str], int] = {}
        self._retired: List[int] = []  # descriptors of shards fetched again, never closed under a reader
        self._repaired: set = set()

    # -- basics ---------------------------------------------------------------------------
    def __len__(self) -> int:
        return len(self.keys)

    @property
    def epoch(self) -> int:
        """The epoch that seeds streaming shuffles (see :meth:`set_epoch`)."""
        return self._epoch.get()

    def set_epoch(self, epoch: int) -> None:
        """Set the epoch that seeds streaming shuffles (call before each epoch).

        The epoch is shared with every :meth:`stream` view of this dataset and with DataLoader
        workers, persistent ones included, so the next pass over an existing view (or loader)
        uses the new order."""
        self._epoch.set(int(epoch))

    def __repr__(self) -> str:
        filters = {k: v for k, v in self.selection.items() if v is not None and k != "split"}
        return (f"AcciTurnDataset(source={self.release.files.describe()!r}, release='{self.release.name} "
                f"{self.release.version}', split={self.selection.get('split')!r}, filters={filters}, "
                f"samples={len(self)}, clips={len(set(self.video_ids))}"
                + (f", format={self.options.format!r}" if self.options.format else "") + ")")

    def __getattr__(self, name: str) -> Any:
        """The read options as attributes: ``ds.shuffle`` is ``ds.options.shuffle``."""
        options = self.__dict__.get("options")
        if options is not None and name in _OPTION_NAMES:
            return getattr(options, name)
        raise AttributeError(f"{type(self).__name__!r} object has no attribute {name!r}")

    @property
    def features(self) -> Dict[str, Feature]:
        """What each field of a sample holds, as a :class:`~acciturn_data.sample_fields.Feature`
        (kind, dtype, shape, nullable, unit, description) per field, for this dataset's format
        (``format="torch"``: tensors, the image ``image_size`` square)."""
        return sample_features(self.options.format, self.options.image_size)

    def to_pandas(self, *, storage_columns: bool = False) -> Any:
        """The selected rows of ``index.parquet`` as a ``pandas.DataFrame`` (needs pandas): the
        sample's fields (key, clip, frame, split, category, rotations, angles, calibration
        error). ``storage_columns=True`` keeps the columns that say where a sample's bytes lie
        and their checksums (``format.INDEX_STORAGE_COLUMNS``: shard, offsets, sizes, hashes)."""
        rows = self.rows
        if not storage_columns:
            rows = rows.select([c for c in rows.column_names if c not in INDEX_STORAGE_COLUMNS])
        return rows.to_pandas()

    def subset(self, positions: Sequence[int]) -> "AcciTurnDataset":
        """A dataset over the samples at ``positions`` (in that order), with the same options."""
        idx = np.asarray(positions, dtype=np.int64).reshape(-1)
        if len(idx) and (idx.min() < 0 or idx.max() >= len(self)):
            raise IndexError(f"positions out of range for {len(self)} samples")
        return AcciTurnDataset(self.release, self.rows.take(pa.array(idx)), self.options, selection=self.selection)

    def filter(self, condition: Any = None, /, *, batched: bool = False, **equals: Any) -> "AcciTurnDataset":
        """A dataset over the samples whose ``index.parquet`` row passes, in the same order and
        with the same options; no shard is read.

        ``condition`` is a function of one row (a dict of the index columns, e.g.
        ``lambda row: row["cali_err_deg"] < 5``), with ``batched=True`` a function of all
        rows at once (a dict of column name -> list) returning one truth value per row, or a
        ``pyarrow.compute`` expression (``pc.field("azimuth_deg") > 0``). Keywords keep rows
        whose column equals the value, or is one of the values given as a list, tuple or set
        (``category="car"``, ``video_id=["a", "b"]``). Conditions and keywords combine with
        *and*. A column the index does not have raises
        :class:`~acciturn_data.errors.SelectionError` listing the columns; a filter that keeps
        nothing warns (:class:`~acciturn_data.errors.EmptySelectionWarning`)."""
        import pyarrow.compute as pc

        columns = self.rows.column_names
        unknown = sorted(set(equals) - set(columns))
        if unknown:
            raise SelectionError(f"filter(): no index column {unknown[0]!r}; the columns are {', '.join(columns)}")
        keep = np.ones(len(self), dtype=bool)
        for name, value in equals.items():
            values = list(value) if isinstance(value, (list, tuple, set, frozenset)) else [value]
            column = self.rows[name]
            try:
                wanted = pa.array(values, type=column.type)
            except (pa.ArrowException, TypeError, ValueError) as exc:
                raise SelectionError(f"filter(): {name}={value!r} is not a value of column {name} "
                                     f"({column.type}): {exc}") from None
            keep &= np.asarray(pc.fill_null(pc.is_in(column, value_set=wanted), False))
        if isinstance(condition, pc.Expression):
            numbered = self.rows.append_column("__position", pa.array(np.arange(len(self), dtype=np.int64)))
            try:
                kept = numbered.filter(condition)["__position"].to_numpy()
            except (pa.ArrowException, KeyError, TypeError) as exc:
                raise SelectionError(f"filter(): the expression cannot be evaluated on {INDEX} ({exc}); the "
                                     f"columns are {', '.join(columns)}") from None
            hit = np.zeros(len(self), dtype=bool)
            hit[kept] = True
            keep &= hit
        elif callable(condition):
            if batched:
                got = np.asarray(condition(self.rows.to_pydict()), dtype=bool).reshape(-1)
                if len(got) != len(self):
                    raise SelectionError(f"filter(batched=True): the function gave {len(got)} values for {len(self)} rows")
                keep &= got
            else:
                keep &= np.fromiter((bool(condition(row)) for row in self.rows.to_pylist()), dtype=bool, count=len(self))
        elif condition is not None:
            raise TypeError(f"filter(): the condition must be a function or a pyarrow.compute expression, not "
                            f"{type(condition).__name__}")
        if len(self) and not keep.any():
            warnings.warn(f"filter() keeps none of the {len(self)} samples", EmptySelectionWarning, stacklevel=2)
        return self.subset(np.flatnonzero(keep))

    def with_format(self, format: Optional[str] = None, *, image_size: Optional[int] = None) -> "AcciTurnDataset":
        """The same samples in another ``format`` (None: PIL images and arrays; ``"torch"``:
        tensors, see :mod:`acciturn_data.torch`), ``image_size`` kept unless given; the epoch
        and the records already parsed are shared with this dataset."""
        settings: Dict[str, Any] = {"format": format}
        if image_size is not None:
            settings["image_size"] = image_size
        view = type(self).__new__(type(self))
        view.__dict__.update(self.__getstate__())
        view.options = ReadOptions.updated(self.options, settings, "with_format()")
        if "_sample_fields" in self.__dict__:
            view._sample_fields = self._sample_fields
        return view

    @property
    def collate_fn(self) -> Callable[[Sequence[Any]], Any]:
        """A ``collate_fn`` for ``torch.utils.data.DataLoader`` that batches this dataset's
        samples in either format: :func:`acciturn_data.torch.collate` with this dataset's
        ``image_size`` (imports torch)."""
        from .torch import collate

        return functools.partial(collate, image_size=self.options.image_size)

    def position(self, key: str) -> int:
        """Position of the sample whose key is ``key`` (``KeyError`` when it is not selected)."""
        lookup = self.__dict__.get("_positions")
        if lookup is None:
            lookup = self._positions = {k: i for i, k in enumerate(self.keys)}
        if key not in lookup:
            raise KeyError(f"no sample {key!r} in this selection of {len(self)} samples"
                           + (f" (keys look like {self.keys[0]!r})" if self.keys else ""))
        return lookup[key]

    def __getstate__(self) -> Dict[str, Any]:
        state = dict(self.__dict__)
        state["_handles"], state["_retired"] = {}, []
        state.pop("_sample_fields", None)  # rebuilt where it is needed, not shipped to workers
        return state

    def R_sfm(self) -> np.ndarray:
        """All selected samples' SfM rotations, ``(N, 3, 3)``, from the index (no shard reads)."""
        return self._fields().matrices["R_sfm"][0].copy()

    def prefetch(self) -> None:
        """Make every needed shard local (downloads them for remote sources)."""
        for shard in self.shards:
            self._path(shard)

    # -- reading ----------------------------------------------------------------------------
    def _path(self, shard: str) -> Path:
        path = self._paths.get(shard)
        if path is None:
            path = self._paths[shard] = self.release.fetch(shard)
        return path

    def _fd(self, shard: str) -> int:
        key = (os.getpid(), shard)
        fd = self._handles.get(key)
        if fd is None:  # two threads may open it at once (a read-ahead stream and ds[i]): one is kept
            opened = os.open(self._path(shard), os.O_RDONLY)
            fd = self._handles.setdefault(key, opened)
            if fd != opened:
                os.close(opened)
        return fd

    def _forget(self, shard: str) -> None:
        """Drop the cached path and open descriptor of ``shard`` (after it was fetched again), so
        that the next read opens the new file. The old descriptor stays open: another thread may
        be reading through it, and a closed number can be reused by the next ``open`` (a read
        would then land in another file). At most one per shard is kept (a shard is repaired
        once per dataset)."""
        self._paths.pop(shard, None)
        fd = self._handles.pop((os.getpid(), shard), None)
        if fd is not None:
            self._retired.append(fd)

    def _read(self, shard: str, offset: int, size: int) -> bytes:
        data = os.pread(self._fd(shard), size, offset)
        if len(data) != size:
            raise ReleaseError(
                f"{self._path(shard)}: truncated: wanted {size} bytes at offset {offset}, got {len(data)}"
            )
        return data

    _RUN_BYTES = 256 << 10  # the longest streaming read (a sample longer than this is one read of its own)

    def _read_into(self, shard: str, offset: int, size: int, out: bytearray) -> memoryview:
        """``size`` bytes of ``shard`` at ``offset`` read into ``out`` (reused, so no fresh pages
        are faulted in per read); a view of them."""
        if not hasattr(os, "preadv"):
            return memoryview(self._read(shard, offset, size))
        view = memoryview(out)[:size]
        got = os.preadv(self._fd(shard), [view], offset)
        if got != size:
            raise ReleaseError(f"{self._path(shard)}: truncated: wanted {size} bytes at offset {offset}, got {got}")
        return view

    def _sample_bytes(self, i: int, buf: Optional[bytes] = None, base: int = 0) -> memoryview:
        """The sample's byte span (its members and the tar headers between them), checked
        against its checksums in the index (:func:`~acciturn_data.hashing.sample_checksum_matches`:
        ``sample_xxh3_128``, else ``sample_sha256``); ``buf`` is an already-read region
        starting at ``base``."""
        lo, size = self._span[0][i], self._span[1][i]
        shard = self._shard[i]
        data = memoryview(buf)[lo - base : lo - base + size] if buf is not None else memoryview(self._read(shard, lo, size))
        if len(data) != size:
            raise ReleaseError(f"{self._path(shard)}: truncated in sample {self.keys[i]}")
        if not sample_checksum_matches(data, self._span[2][i], self._span[3][i]):
            if buf is not None:  # part of a longer read: read the sample again on its own
                return self._sample_bytes(i)
            if shard not in self._repaired and self.release.repair(shard):
                self._repaired.add(shard)  # the cached blob was corrupt and has been fetched again
                self._forget(shard)
                return self._sample_bytes(i)
            raise ReleaseError(
                f"{self._path(shard)}: sample {self.keys[i]} (bytes {lo}-{lo + size}: "
                f"{', '.join(self._member_names(i))}) does not match its "
                f"{SAMPLE_SHA256 if self._span[3][i] is None else f'{SAMPLE_XXH3_128} and {SAMPLE_SHA256}'} in {INDEX} "
                "(corrupt shard)"
            )
        return data

    def _member_names(self, i: int) -> List[str]:
        return [f"{self.keys[i]}.{suffix}" for m, suffix in MEMBER_SUFFIX.items() if self._loc[m][0][i] is not None]

    def raw(self, i: int) -> Dict[str, bytes]:
        """Undecoded, checksum-verified members of sample ``i``: ``{"jpg": ..., "json": ..., "mask.png": ...}``."""
        data = self._sample_bytes(i)
        out = {suffix: self._member(i, m, data) for m, suffix in MEMBER_SUFFIX.items()}
        return {k: v for k, v in out.items() if v is not None}

    def _member(self, i: int, member: str, data: memoryview) -> Optional[bytes]:
        off, size = self._loc[member][0][i], self._loc[member][1][i]
        if off is None:
            return None
        start = off - self._span[0][i]
        return bytes(data[start : start + size])

    def _fields(self) -> SampleFields:
        fields = self.__dict__.get("_sample_fields")
        if fields is None:
            try:
                fields = self._sample_fields = SampleFields(self.rows, self.video_ids)
            except (ValueError, TypeError, AttributeError, pa.ArrowException) as exc:
                raise ReleaseError(f"{self.release.files.describe()}/{INDEX}: a column does not hold what the format says "
                                   f"({exc})") from None
        return fields

    def _check_record(self, i: int, data: memoryview, fields: SampleFields, buf: Optional[bytes] = None,
                      base: int = 0) -> None:
        """First read of sample ``i`` in this process: check its members' tar headers, parse
        its record, check it against the schema (``validate_records``) and the index, check the
        index's rotations, and keep what only the record holds."""
        shard, key = self._shard[i], self.keys[i]
        where = f"{self._path(shard)}: member {key}.json"
        self._check_headers(i, data, buf, base)
        try:
            record = parse_record(self._member(i, "json", data) or b"", where)
        except SchemaError as exc:
            raise ReleaseError(str(exc)) from None
        if self.options.validate_records and not self._checked[i]:
            errors = record_errors("sample", record, fast=True)
            if errors:
                raise ReleaseError(f"{where} violates the sample schema: " + "; ".join(errors))
            self._checked[i] = 1
        if not isinstance(record, dict) or record.get("key") != key:
            got = record.get("key") if isinstance(record, dict) else type(record).__name__
            raise ReleaseError(f"{where} holds the record of {got}")
        field = fields.disagreement(i, record)
        if field is not None:
            raise ReleaseError(f"{where} and {INDEX} disagree on {field}")
        problem = fields.rotation_problem(i)
        if problem is not None:
            raise ReleaseError(f"{self._path(shard)}: sample {key}: {problem} (in {INDEX} and {key}.json)")
        try:
            fields.keep(i, record)
        except ValueError as exc:
            raise ReleaseError(f"{where}: {exc}") from None

    def _check_headers(self, i: int, data: memoryview, buf: Optional[bytes] = None, base: int = 0) -> None:
        """The tar header before each member of sample ``i`` is that of a regular file of the
        member's name and size, right after the previous member (no extended or sparse headers):
        the bytes served are then the bytes ``tarfile`` and WebDataset readers return. The
        first member's header lies before the checksummed span and may read as zeros (a
        partial shard holds only the spans). ``buf`` is an already-read region starting at
        ``base`` that may hold that header."""
        shard, lo, key = self._shard[i], self._span[0][i], self.keys[i]
        prev_end = None
        for m, suffix in MEMBER_SUFFIX.items():
            off, size = self._loc[m][0][i], self._loc[m][1][i]
            if off is None:
                continue
            name = f"{key}.{suffix}"
            if prev_end is None:
                if buf is not None and base <= off - BLOCK:
                    block = bytes(memoryview(buf)[off - BLOCK - base: off - base])
                else:
                    block = self._read(shard, off - BLOCK, BLOCK) if off >= BLOCK else b""
                problem = None if block == _ZEROS else header_problem(block, name, size)
            elif off - BLOCK != prev_end:
                problem = (f"starts at byte {off}, not one tar header after the previous member "
                           f"(extended tar headers are not read)")
            else:
                problem = header_problem(bytes(data[off - BLOCK - lo: off - lo]), name, size)
            if problem is not None:
                raise ReleaseError(f"{self._path(shard)}: member {name} {problem}; only regular tar members are read")
            prev_end = off + -(-size // BLOCK) * BLOCK

    def _open_image(self, i: int, blob: bytes, member: str, fmt: str, size: Optional[Tuple[int, int]]) -> Any:
        """``blob``, member ``member`` of sample ``i``, opened as a ``fmt`` image (header only), refused
        before any pixel is decoded when it is not that format or its size is not ``size``
        (the record's), and beyond Pillow's decompression-bomb limit whatever the record says."""
        try:
            image = Image.open(io.BytesIO(blob), formats=(fmt,))
        except UnidentifiedImageError:
            raise ReleaseError(f"{self._where(i, member)} is not a {fmt} image") from None
        except Image.DecompressionBombError as exc:
            raise ReleaseError(f"{self._where(i, member)}: refused before decoding ({exc})") from None
        except (OSError, SyntaxError, ValueError) as exc:
            raise ReleaseError(f"{self._where(i, member)}: unreadable {fmt} header ({exc})") from None
        if size is not None and image.size != size:
            raise ReleaseError(f"{self._where(i, member)} is {image.size[0]}x{image.size[1]} pixels, its record says "
                               f"{size[0]}x{size[1]}; refused before decoding")
        return image

    def _where(self, i: int, member: str) -> str:
        """``"<shard path>: member <key>.<suffix>"``, for messages."""
        return f"{self._path(self._shard[i])}: member {self.keys[i]}.{MEMBER_SUFFIX[member]}"

    def _decode(self, i: int, buf: Optional[bytes] = None, base: int = 0) -> Any:
        """Sample ``i`` read (from ``buf``, an already-read region starting at ``base``, when
        given), checked and decoded: ``ds[i]``."""
        return self._completed(self._prepared(i, buf, base))

    def _prepared(self, i: int, buf: Optional[bytes] = None, base: int = 0) -> "_Opened":
        """Sample ``i`` read (from ``buf`` when given) and checked, its record checked and kept
        when not yet read in this process, and its images opened (:meth:`_opened`)."""
        data = self._sample_bytes(i, buf, base)  # checksum-checked on every read
        fields = self._fields()
        if not fields.parsed[i]:
            self._check_record(i, data, fields, buf, base)
        return self._opened(i, data, next(fields.samples((i,), self.keys)), fields.image_size(i))

    def _opened(self, i: int, data: memoryview, sample: Dict[str, Any], size: Optional[Tuple[int, int]]) -> "_Opened":
        """Sample ``i``'s image (and mask, with ``decode_mask``) opened from its checked bytes
        ``data``: headers read and checked against ``size`` (the record's image size), no pixel
        decoded; ``sample`` is its dict from :meth:`SampleFields.samples`.

        A crop that is a plain JPEG stream (:func:`~acciturn_data.jpeg_frame.jpeg_frame`) with an
        8-bit, three-component frame of exactly ``size``, within Pillow's decompression-bomb limit,
        is kept as its bytes and decoded by Pillow's JPEG decoder straight into an image of that
        size (:meth:`_completed`); any other crop, and every crop while Pillow is told to load
        truncated images, is opened by ``Image.open`` and accepted or refused as that finds it."""
        jpeg = self._member(i, "jpg", data) or b""
        frame = jpeg_frame(jpeg)
        limit = Image.MAX_IMAGE_PIXELS
        image: Any
        if (size is not None and frame is not None and frame.components == 3 and frame.precision == 8
                and (frame.width, frame.height) == size and (limit is None or size[0] * size[1] <= limit)
                and not ImageFile.LOAD_TRUNCATED_IMAGES):
            image = _Jpeg(jpeg, size)
        else:
            # only the JPEG and PNG decoders may run on shard bytes (never EPS, TIFF, ...)
            image = self._open_image(i, jpeg, "jpg", "JPEG", size)
        mask = None
        if self.options.decode_mask and self._loc["mask"][0][i] is not None:
            mask = self._open_image(i, self._member(i, "mask", data) or b"", "mask", "PNG", image.size)
        return _Opened(i, image, mask, sample)

    def _completed(self, opened: "_Opened") -> Any:
        """The sample of ``opened``: its image (and mask) decoded into its dict, then
        ``transform`` and ``format`` applied."""
        i, image, mask, sample = opened
        try:
            if isinstance(image, _Jpeg):
                image = Image.frombytes("RGB", image.size, image.data, "jpeg", "RGB", "")
            else:
                image = image.convert("RGB") if image.mode != "RGB" else image
                image.load()
        except (OSError, SyntaxError, ValueError) as exc:
            raise ReleaseError(f"{self._where(i, 'jpg')}: unreadable JPEG ({exc})") from None
        sample["image"] = image
        if mask is not None:
            try:
                sample["mask"] = mask.convert("L")
            except (OSError, SyntaxError, ValueError) as exc:
                raise ReleaseError(f"{self._where(i, 'mask')}: unreadable PNG ({exc})") from None
        options = self.options
        if options.transform is not None:
            sample = options.transform(sample)
        if options.format == "torch":
            from .torch import to_torch

            sample = to_torch(sample, options.image_size)
        return sample

    def __getitem__(self, i: Union[int, slice, str]) -> Any:
        """``ds[i]``: sample ``i``; ``ds[a:b]``: a dataset over those samples; ``ds["key"]``:
        the sample with that key."""
        if isinstance(i, slice):
            return self.subset(range(len(self))[i])
        if isinstance(i, str):
            return self._decode(self.position(i))
        n = len(self)
        i = int(i)
        if not -n <= i < n:
            raise IndexError(f"sample {i} out of range for {n} samples")
        return self._decode(i % n)  # one ranged read covers all members of the sample

    # -- streaming --------------------------------------------------------------------------
    def epoch_order(self) -> np.ndarray:
        """This epoch's sample order (positions into the selection), clips kept contiguous."""
        n = len(self)
        if not self.options.shuffle or n == 0:
            return np.arange(n)
        rng = np.random.default_rng([self.options.seed, self.epoch])
        starts = run_starts(self.video_ids)
        bounds = np.r_[starts, n]
        order = rng.permutation(len(starts))
        return np.concatenate([np.arange(bounds[k], bounds[k + 1]) for k in order])

    def part(self) -> Tuple[np.ndarray, int]:
        """Positions this process reads this epoch, and the part's number (rank × workers + worker)."""
        number, parts = part_number(self.options.rank, self.options.world_size)
        order = self.epoch_order()
        if self.options.partition == "sample":
            return split_part(order, number, parts), number
        # whole clips per part: a clip goes to the part in which its first sample falls
        return order[clip_owner(np.asarray(self.video_ids)[order], parts) == number], number

    def _runs(self, positions: np.ndarray, max_bytes: int = _RUN_BYTES) -> Iterator[Tuple[str, int, int, List[int]]]:
        """Group positions into runs served by one read each: (shard, start, end, positions)."""
        run: List[int] = []
        shard, start, end = "", 0, 0
        offsets, sizes = self._span[0], self._span[1]
        for i in positions.tolist():
            lo, hi = offsets[i], offsets[i] + sizes[i]
            if run and self._shard[i] == shard and end <= lo < end + 4096 and hi - start <= max_bytes:
                run.append(i)
                end = hi
                continue
            if run:
                yield shard, start, end, run
            run, shard, start, end = [i], self._shard[i], lo, hi
        if run:
            yield shard, start, end, run

    def _read_runs(self, positions: np.ndarray) -> Iterator[Tuple[memoryview, int, List[int]]]:
        """Stage 1 of streaming: each run of ``positions`` read with one read, as (the bytes,
        their offset in the shard, the run's positions). The bytes lie in one buffer reused
        from run to run, so a consumer is done with a run before it asks for the next."""
        scratch = bytearray(0)
        for shard, start, end, run in self._runs(positions):
            if len(scratch) < end - start:
                scratch = bytearray(max(end - start, self._RUN_BYTES))
            yield self._read_into(shard, start, end - start, scratch), start, run

    def _prepared_runs(self, runs: Iterable[Tuple[memoryview, int, List[int]]]) -> Iterator["_Opened"]:
        """Stage 2 of streaming: every sample of each run checked and its images opened
        (:meth:`_prepared`). Once every record of a run was read in this process, the run's
        sample dicts are made together (:meth:`SampleFields.samples`: one copy of each matrix
        column per run). Nothing yielded refers to the run's bytes (the images hold copies)."""
        fields = self._fields()
        parsed, keys = fields.parsed, self.keys
        for buf, start, run in runs:
            if all(map(parsed.__getitem__, run)):
                made = fields.samples(run, keys)
                for i, size in zip(run, fields.image_sizes(run)):
                    yield self._opened(i, self._sample_bytes(i, buf, start), next(made), size)
            else:
                for i in run:
                    yield self._prepared(i, buf, start)

    def _reads_ahead(self) -> bool:
        """Whether streaming runs stages 1-2 on a helper thread (``read_ahead``; None: when this
        process is no DataLoader worker and may run on two CPUs or more)."""
        if self.options.read_ahead is not None:
            return self.options.read_ahead
        data = sys.modules.get("torch.utils.data")
        if data is not None and data.get_worker_info() is not None:
            return False
        cpus = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else (os.cpu_count() or 1)
        return cpus >= 2

    def __iter__(self) -> Iterator[Any]:
        """Stream this process's part of the epoch: read runs → check and open → (read ahead) →
        decode → shuffle buffer."""
        positions, number = self.part()
        opened = self._prepared_runs(self._read_runs(positions))
        if self._reads_ahead():
            opened = read_ahead(opened)
        samples = map(self._completed, opened)
        options = self.options
        if options.shuffle and options.shuffle_buffer > 1:
            samples = shuffle_buffer(samples, options.shuffle_buffer,
                                     np.random.default_rng([options.seed, self.epoch, number]))
        try:
            yield from samples
        finally:  # also when a transform raised here: the helper stops now, not when the traceback goes
            opened.close()

    def stream(self) -> "AcciTurnDataset":
        """This dataset as a ``torch.utils.data.IterableDataset`` when torch is imported.

        A DataLoader given the dataset itself uses map-style access; give it ``ds.stream()``
        to stream shards instead. Without torch this returns the dataset unchanged.
        """
        data = sys.modules.get("torch.utils.data")
        if data is None:
            return self
        cls = _TORCH_STREAM_CLASSES.get(id(data))
        if cls is None:
            cls = type("AcciTurnStream", (AcciTurnDataset, data.IterableDataset), {"__reduce__": _reduce_stream})
            _TORCH_STREAM_CLASSES[id(data)] = cls
        view = cls.__new__(cls)
        view.__dict__.update(self.__getstate__())
        if "_sample_fields" in self.__dict__:  # same rows, same process: share what was parsed
            view._sample_fields = self._sample_fields
        return view


_TORCH_STREAM_CLASSES: Dict[int, type] = {}


class _Jpeg(NamedTuple):
    """A crop's JPEG bytes whose frame header declares its record's ``size`` (width, height)."""

    data: bytes
    size: Tuple[int, int]


class _Opened(NamedTuple):
    """A checked sample whose images are opened but not decoded (streaming's stage 2)."""

    position: int
    image: Any  # a PIL image opened by Image.open, or a _Jpeg decoded straight into its size
    mask: Any
    sample: Dict[str, Any]


_DONE = object()
_HAND_OVER_POLL_S = 0.05  # how often a blocked hand-over looks at the stop flag (and the consumer at the helper)


def read_ahead(items: Iterable[Any], depth: int = 32, chunk: int = 8) -> Iterator[Any]:
    """``items``, made on a helper thread and handed over in chunks of ``chunk``; at most about
    ``depth`` items are made and not yet taken (the chunks waiting, the one being filled and the
    one being taken). An exception raised making them is raised here, after the items made
    before it. Closing, dropping or leaving the iterator with an exception stops the helper after
    the item it is making; nothing here waits for it, so the iterator may be finalised anywhere,
    the helper thread included. An iterator carried across ``os.fork`` raises ``RuntimeError`` in
    the child (its helper is not there): start a new one.

    The helper gives up the GIL after each item, so this thread waits for it at most one item's
    work whenever it needs the GIL back (after a decode, which runs without it)."""
    if chunk < 1 or depth < chunk:
        raise ValueError(f"read_ahead: chunk must be at least 1 and depth at least chunk, not {chunk} and {depth}")
    handed: "queue.Queue[Any]" = queue.Queue(maxsize=max(1, depth // chunk - 2))
    stop = threading.Event()

    def hand_over(value: Any) -> bool:
        while not stop.is_set():
            try:
                handed.put(value, timeout=_HAND_OVER_POLL_S)
                return True
            except queue.Full:
                pass
        return False

    def make() -> None:
        made: List[Any] = []
        try:
            for item in items:
                if stop.is_set():
                    return
                made.append(item)
                if len(made) == chunk:
                    if not hand_over(made):
                        return
                    made = []
                time.sleep(0)  # let the consumer take the GIL back now, not after the switch interval
            if hand_over(made):
                hand_over(_DONE)
        except BaseException as exc:  # handed over to the consumer, raised there
            if hand_over(made):
                hand_over(exc)

    helper = threading.Thread(target=make, name="acciturn-read-ahead", daemon=True)
    pid = os.getpid()
    try:
        helper.start()
        while True:
            try:
                got = handed.get(timeout=_HAND_OVER_POLL_S)
            except queue.Empty:
                if os.getpid() != pid or not helper.is_alive():
                    raise RuntimeError("read_ahead: the stream's helper thread is not running in this process "
                                       "(an iterator carried across os.fork?); start a new iterator here") from None
                continue
            if got is _DONE:
                return
            if isinstance(got, BaseException):
                raise got
            got.reverse()
            while got:  # popped, so that no list here holds a sample once it is handed on
                yield got.pop()
    finally:
        stop.set()


def shuffle_buffer(samples: Iterable[Any], size: int, rng: np.random.Generator) -> Iterator[Any]:
    """Stage 3 of streaming: ``samples`` mixed in a buffer of ``size`` (each new sample swaps
    into a random place and the last one leaves, as WebDataset's ``shuffle``); the rest, shuffled,
    at the end. Deterministic given ``rng``."""
    buffer: List[Any] = []
    for sample in samples:
        buffer.append(sample)
        if len(buffer) >= size:
            j = int(rng.integers(len(buffer)))
            buffer[j], buffer[-1] = buffer[-1], buffer[j]
            yield buffer.pop()
    rng.shuffle(buffer)
    yield from buffer


class _SharedEpoch:
    """An epoch number in shared memory: a dataset, its stream views and the DataLoader workers
    started from them (forked or spawned, persistent or not) all read the same value."""

    def __init__(self, epoch: int = 0) -> None:
        import multiprocessing

        self._value = multiprocessing.RawValue("q", int(epoch))

    def get(self) -> int:
        return int(self._value.value)

    def set(self, epoch: int) -> None:
        self._value.value = int(epoch)

    def __getstate__(self) -> Dict[str, Any]:
        from multiprocessing import context

        if context.get_spawning_popen() is not None:  # a worker being started: share the memory
            return {"shared": self._value}
        return {"epoch": self.get()}  # any other pickle (a copy, a file) carries the number

    def __setstate__(self, state: Dict[str, Any]) -> None:
        if "shared" in state:
            self._value = state["shared"]
        else:
            self.__init__(state["epoch"])


def _reduce_stream(view: AcciTurnDataset) -> Tuple[Callable[..., Any], Tuple[Dict[str, Any]]]:
    return _rebuild_stream, (view.__getstate__(),)


def _rebuild_stream(state: Dict[str, Any]) -> AcciTurnDataset:
    plain = AcciTurnDataset.__new__(AcciTurnDataset)
    plain.__dict__.update(state)
    return plain.stream()


class IndexSampler:
    """Map-style sampler: each rank gets a disjoint, contiguous share of a seeded permutation.

    Unlike ``torch.utils.data.DistributedSampler`` nothing is padded or dropped, so every
    sample is seen exactly once per epoch across ranks (shares differ in size by at most one).
    ``shuffle`` defaults to False, as in :func:`load` (pass ``shuffle=True`` for training).
    """

    def __init__(self, n: int, rank: int = 0, world_size: int = 1, shuffle: bool = False, seed: int = 0) -> None:
        if not 0 <= rank < world_size:
            raise ValueError(f"rank {rank} not in [0, {world_size})")
        self.n, self.rank, self.world_size, self.shuffle, self.seed = n, rank, world_size, shuffle, seed
        self.epoch = 0

    def set_epoch(self, epoch: int) -> None:
        self.epoch = int(epoch)

    def indices(self) -> np.ndarray:
        order = np.random.default_rng([self.seed, self.epoch]).permutation(self.n) if self.shuffle else np.arange(self.n)
        return split_part(order, self.rank, self.world_size)

    def __iter__(self) -> Iterator[int]:
        return iter(self.indices().tolist())

    def __len__(self) -> int:
        return len(self.indices())


_UNSET: Any = object()


def _is_split(value: Any) -> bool:
    if value is None or (isinstance(value, str) and value in SPLITS):
        return True
    return isinstance(value, (list, tuple)) and all(isinstance(v, str) and v in SPLITS for v in value)


def _positional(args: Tuple[Any, ...], split: Any, max_cali_err: Any, source: Source) -> Tuple[Any, Any, Source]:
    """Sort ``load``'s positional arguments: ``(source[, split[, max_cali_err]])`` or, when the
    first one is a split name (or ``None``) or ``source=`` is given, the older order
    ``(split[, max_cali_err[, source]])``."""
    if len(args) > 3:
        raise TypeError(f"load() takes at most 3 positional arguments ({len(args)} given)")
    if not args:
        return split, max_cali_err, source
    first = args[0]
    legacy = _is_split(first) or source is not None  # with source=..., the first one is the split
    names = ("split", "max_cali_err", "source") if legacy else ("source", "split", "max_cali_err")
    given = {"split": split, "max_cali_err": max_cali_err, "source": source}
    defaults = {"split": _UNSET, "max_cali_err": None, "source": None}
    for name, value in zip(names, args):
        if given[name] is not defaults[name]:
            raise TypeError(f"load() got multiple values for {name!r}")
        given[name] = value
    if not legacy and isinstance(first, str) and "://" not in first and not Path(first).expanduser().exists() \
            and "/" not in first and os.sep not in first:
        raise SelectionError(f"unknown split {first!r}; splits are {list(SPLITS)} (and no release folder {first!r} "
                             "exists either: give the release as load(PATH) or source=PATH)")
    return given["split"], given["max_cali_err"], given["source"]


def load(
    *args: Any,
    split: Union[None, str, Sequence[str]] = _UNSET,
    max_cali_err: Optional[float] = None,
    source: Source = None,
    version: Optional[str] = None,
    categories: Optional[Sequence[str]] = None,
    video_ids: Optional[Sequence[str]] = None,
    selection: Optional[Selection] = None,
    options: Optional[ReadOptions] = None,
    transfer: Optional[Any] = None,
    **read_options: Any,
) -> AcciTurnDataset:
    """Select samples of a release and return a dataset over them:
    ``load(source, split="train", max_cali_err=None, *, ...)``.

    ``source`` is a release directory, an ``http(s)://`` mirror base URL (or a list of
    mirrors) or ``hf://datasets/OWNER/NAME[@REVISION]``; ``None`` reads ``ACCITURN_SOURCE``.
    Positional arguments are ``(source, split, max_cali_err)``; when the first one is a split
    name (or ``None``) they are read in the older order ``(split, max_cali_err, source)``, so
    ``load("path/to/release", split="test")`` and ``load("test", source=PATH)`` both work.
    Remote files are cached by
    content hash (see :mod:`acciturn_data.remote`).
    ``split`` is ``"train"``, ``"val"``, ``"test"``, a list of them, or ``None`` for all.
    ``max_cali_err`` (degrees) keeps clips with ``cali_err_deg <= max_cali_err`` and needs a
    calibrated release (a clip whose ``cali_err_deg`` is NaN is not calibrated and never kept;
    without the filter it is served with NaN). A folder written by ``acciturn download`` must
    hold every selected sample (:class:`~acciturn_data.errors.ReleaseError` otherwise, naming
    what it lacks). Unknown filter values raise :class:`~acciturn_data.errors.SelectionError`;
    an empty selection warns (:class:`~acciturn_data.errors.EmptySelectionWarning`). Only shards
    holding selected samples are ever opened or fetched.
    ``shuffle`` (default False, as for :class:`IndexSampler`) shuffles the streaming order.
    ``selection`` (a :class:`~acciturn_data.release.Selection`) may stand for ``split``,
    ``max_cali_err``, ``categories`` and ``video_ids`` together. ``transfer`` (a
    :class:`~acciturn_data.transfer.TransferConfig`) sets a remote source's network settings
    (cache, offline, deadlines, size limits); by default they come from the environment.
    ``format="torch"`` returns samples that ``torch.utils.data.default_collate`` can batch (see
    :func:`acciturn_data.torch.to_torch`; the image letterboxed to ``image_size``), applied after
    ``transform``.
    The read options are the fields of :class:`ReadOptions` (``shuffle``, ``seed``,
    ``shuffle_buffer``, ``decode_mask``, ``transform``, ``validate_records``, ``rank``,
    ``world_size``, ``partition``, ``format``, ``image_size``, ``read_ahead``), given as keywords, as
    ``options=ReadOptions(...)``, or both (the keywords replace those fields); this function's
    signature lists them with ReadOptions' defaults.
    """
    split, max_cali_err, source = _positional(args, split, max_cali_err, source)
    read = ReadOptions.updated(options, read_options, "load()")
    if selection is None:
        selection = Selection("train" if split is _UNSET else split, max_cali_err, categories, video_ids)
    elif split is not _UNSET or any(v is not None for v in (max_cali_err, categories, video_ids)):
        raise TypeError("load(): give either selection= or split/max_cali_err/categories/video_ids, not both")
    release = open_release(source, version=version, transfer=transfer)
    rows = release.select(selection)
    what = ", ".join(f"{k}={v!r}" for k, v in selection.as_dict().items() if v is not None) or "split=None"
    problem = unheld_problem(release, rows, what)
    if problem is not None:  # a partial download: refused now, not at the first read
        raise ReleaseError(problem)
    if hasattr(release.files, "select"):  # remote sources fetch only the selected samples
        release.files.select(rows)
    return AcciTurnDataset(release, rows, read, selection=selection.as_dict())


def _signature_with_options(function: Callable[..., Any]) -> inspect.Signature:
    """``function``'s signature with its ``**read_options`` spelt out as the keyword-only
    fields of :class:`ReadOptions`, their defaults and types taken from it."""
    sig = inspect.signature(function)
    params = [p for p in sig.parameters.values() if p.kind is not inspect.Parameter.VAR_KEYWORD]
    params += [inspect.Parameter(f.name, inspect.Parameter.KEYWORD_ONLY, default=f.default, annotation=f.type)
               for f in fields(ReadOptions)]
    return sig.replace(parameters=params)


load.__signature__ = _signature_with_options(load)  # type: ignore[attr-defined]
