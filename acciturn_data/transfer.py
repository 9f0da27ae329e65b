"""The policy and the raw HTTP every network transfer shares: :class:`TransferConfig` (limits,
retries, cache and offline switch, built once from arguments and the environment), the
errors, :class:`Retry`, the content-addressed cache paths and the transports (one GET with
Range, size limit and deadline: :func:`http_transfer`, :func:`hf_transfer`, :func:`file_transfer`).

The whole-file client (:mod:`acciturn_data.remote`), the ranged reads
(:mod:`acciturn_data.ranged`) and ``download`` (:mod:`acciturn_data.downloads`) take every
setting from one :class:`TransferConfig` that a source holds from when it is made: the
environment is read when a :class:`TransferConfig` is built, never later. The same limits hold
for every source (mirrors, the Hub, a local release folder). Only :meth:`TransferConfig.__post_init__`
reads the environment; the settings, their variables and defaults are :data:`SETTINGS`.
Nothing at module level imports the HTTP client: ``urllib.request`` and ``http.client`` are
imported by the functions that use them.
"""

from __future__ import annotations

import os
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable, Dict, List, Mapping, Optional, Tuple

from .errors import ConfigError, ReleaseError

CHUNK = 1 << 20
_TRUE = {"1", "true", "yes", "on"}
_FALSE = {"", "0", "false", "no", "off"}

# field -> (environment variables, first wins; the default; what the setting is). The one table
# of the network settings: TransferConfig's fields, the variables that set them and their
# defaults (docs/remote.md shows the same table).
SETTINGS: Dict[str, Tuple[Tuple[str, ...], Any, str]] = {
    "cache_dir": (("ACCITURN_CACHE",), None, "cache root (default: the user cache directory of acciturn-data)"),
    "offline": (("ACCITURN_OFFLINE", "HF_HUB_OFFLINE"), False, "fetch nothing; the cache must hold what is read"),
    "retries": (("ACCITURN_RETRIES",), 4, "retries per mirror on transient errors"),
    "backoff_s": (("ACCITURN_BACKOFF",), 0.5, "first back-off in seconds, doubled per retry"),
    "deadline_s": (("ACCITURN_DEADLINE",), 60.0, "seconds every transfer may take, plus its size over min_rate"),
    "min_rate": (("ACCITURN_MIN_RATE",), 50_000.0, "bytes per second a transfer's deadline allows for its size"),
    "timeout_s": ((), 60.0, "seconds one socket operation may wait"),
    "max_manifest_bytes": (("ACCITURN_MAX_MANIFEST_BYTES",), 16 << 20, "largest manifest.json accepted"),
    "max_index_bytes": (("ACCITURN_MAX_INDEX_BYTES",), 1 << 30, "largest index.parquet / videos.parquet accepted"),
    "max_file_bytes": (("ACCITURN_MAX_FILE_BYTES",), 64 << 30, "largest other file (a shard) a manifest may list"),
    "range_gap": (("ACCITURN_RANGE_GAP",), 1 << 20, "largest gap in bytes between two samples one Range request covers"),
    "range_max": (("ACCITURN_RANGE_MAX",), 16 << 20, "largest run in bytes one Range request asks for"),
    "range_connections": (("ACCITURN_RANGE_CONNECTIONS",), 4, "runs of one shard fetched at once"),
    "range_whole": (("ACCITURN_RANGE_WHOLE",), 0.5, "share of a shard the runs may cover before it is fetched whole"),
    "hf_endpoint": (("HF_ENDPOINT",), "", "the Hub's address for hf:// sources (empty: huggingface_hub's)"),
}

# the smallest value each numeric setting allows
_MINIMUM: Dict[str, float] = {"retries": 0, "backoff_s": 0, "deadline_s": 0, "min_rate": 0, "timeout_s": 0,
                              "max_manifest_bytes": 0, "max_index_bytes": 0, "max_file_bytes": 0, "range_gap": 0,
                              "range_max": 1, "range_connections": 1, "range_whole": 0}
_POSITIVE = {"deadline_s", "min_rate", "timeout_s"}  # must be above their minimum


def _parse(name: str, kind: type, text: str, var: str) -> Any:
    """The value of setting ``name`` (of type ``kind``) that ``var=text`` sets."""
    text = text.strip()
    try:
        if kind is bool:
            low = text.lower()
            if low in _TRUE or low in _FALSE:
                return low in _TRUE
            raise ValueError(text)
        if kind is int:
            value = float(text)  # "1e6" and "65536" alike; a fraction is refused below
            if not value.is_integer():
                raise ValueError(text)
            return int(value)
        if kind is float:
            return float(text)
    except ValueError:
        want = {bool: "1 or 0 (true/false, yes/no, on/off)", int: "a whole number", float: "a number"}[kind]
        raise ConfigError(f"{var}={text!r}: expected {want} (the {name} setting of TransferConfig)") from None
    return text


@dataclass(frozen=True)
class TransferConfig:
    """Every network setting of a download, built once from arguments and the environment.

    A field given to the constructor wins; a field left ``None`` is read from its environment
    variable when the config is built (see :data:`SETTINGS` and docs/remote.md), else it takes
    its default, so once built a config does not change when the environment does, and every
    field holds a value (``dataclasses.replace(config, retries=0)`` changes one setting without
    reading the environment again). Sizes are bytes, times seconds, rates bytes per second;
    ``cache_dir`` is a path (``~`` expanded). ``TransferConfig.from_dict(data, where)`` builds
    one from a JSON object (keys and types checked, :func:`acciturn_data.config.from_dict`).
    A variable that does not parse (``ACCITURN_DEADLINE=abc``) or a value out of range raises
    :class:`~acciturn_data.errors.ConfigError` naming the variable or field.
    """

    cache_dir: Optional[str] = None
    offline: Optional[bool] = None
    retries: Optional[int] = None
    backoff_s: Optional[float] = None
    deadline_s: Optional[float] = None
    min_rate: Optional[float] = None
    timeout_s: Optional[float] = None
    max_manifest_bytes: Optional[int] = None
    max_index_bytes: Optional[int] = None
    max_file_bytes: Optional[int] = None
    range_gap: Optional[int] = None
    range_max: Optional[int] = None
    range_connections: Optional[int] = None
    range_whole: Optional[float] = None
    hf_endpoint: Optional[str] = None

    def __post_init__(self) -> None:
        environ = os.environ
        for name, (variables, default, _) in SETTINGS.items():
            value = getattr(self, name)
            source = f"TransferConfig({name}=...)"
            kind = type(default) if default is not None else str
            if value is None:
                for var in variables:
                    text = environ.get(var)
                    if text is not None and (text.strip() or kind is str):
                        value, source = _parse(name, kind, text, var), f"{var}={text.strip()!r}"
                        if kind is bool and var != variables[-1] and not value:
                            continue  # ACCITURN_OFFLINE=0 leaves HF_HUB_OFFLINE to say
                        break
            if value is None:
                value = default
            if kind is str and value is not None and not isinstance(value, (str, os.PathLike)):
                raise ConfigError(f"{source}: expected a string, got {value!r}")
            if name == "cache_dir":
                value = str(Path(value).expanduser()) if value else _default_cache()
            elif kind in (int, float):
                if isinstance(value, bool) or not isinstance(value, (int, float)):
                    raise ConfigError(f"{source}: expected a number, got {value!r}")
                if kind is int and not float(value).is_integer():
                    raise ConfigError(f"{source}: expected a whole number, got {value!r}")
                low = _MINIMUM.get(name, 0)
                if value < low or (name in _POSITIVE and value <= low) or value != value:
                    raise ConfigError(f"{source}: {name} must be {'above' if name in _POSITIVE else 'at least'} {low:g}")
                value = int(value) if kind is int else float(value)
            elif kind is bool and not isinstance(value, bool):
                raise ConfigError(f"{source}: expected true or false, got {value!r}")
            object.__setattr__(self, name, value)

    @classmethod
    def from_dict(cls, data: Mapping[str, Any], where: str = "transfer") -> "TransferConfig":
        """A config from a JSON object of these fields (the others from the environment)."""
        from .config import from_dict

        return from_dict(cls, data, where)

    @classmethod
    def of(cls, config: Optional["TransferConfig"]) -> "TransferConfig":
        """``config``, or one built from the environment now when it is None."""
        return cls() if config is None else config

    def deadline(self, size: Optional[int]) -> float:
        """Total seconds one transfer of ``size`` bytes may take: ``deadline_s + size / min_rate``."""
        return self.deadline_s + (size or 0) / self.min_rate  # type: ignore[operator]

    @property
    def cache(self) -> Path:
        """The cache root as a path."""
        return Path(self.cache_dir)  # type: ignore[arg-type]

    def blob_path(self, sha256: str) -> Path:
        """Where the cache keeps the file whose content hash is ``sha256``."""
        return self.cache / "blobs" / sha256[:2] / sha256

    def check_file_size(self, name: str, size: Optional[int], *, table: bool = False) -> None:
        """Raise :class:`TooLargeError` naming ``name`` when its listed ``size`` is negative or
        beyond ``max_file_bytes`` (``max_index_bytes`` for the index and video tables, ``table``)."""
        if size is None:
            return
        if size < 0:
            raise TooLargeError(f"{name}: the manifest lists a negative size ({size} bytes)")
        limit, var = ((self.max_index_bytes, "ACCITURN_MAX_INDEX_BYTES") if table
                      else (self.max_file_bytes, "ACCITURN_MAX_FILE_BYTES"))
        if size > limit:  # type: ignore[operator]
            raise TooLargeError(f"{name} is {size} bytes, more than the limit of {limit} ({var})")


def _default_cache() -> str:
    import platformdirs

    return platformdirs.user_cache_dir("acciturn-data")


def cache_dir(config: Optional[TransferConfig] = None) -> Path:
    """The cache root of ``config`` (None: of a config built from the environment now)."""
    return TransferConfig.of(config).cache


def is_offline(config: Optional[TransferConfig] = None) -> bool:
    """``config.offline`` (None: ``ACCITURN_OFFLINE`` or ``HF_HUB_OFFLINE`` set to a true value now)."""
    return bool(TransferConfig.of(config).offline)


def blob_path(sha256: str, config: Optional[TransferConfig] = None) -> Path:
    """Where the cache of ``config`` keeps the file whose content hash is ``sha256``."""
    return TransferConfig.of(config).blob_path(sha256)


def check_file_size(name: str, size: Optional[int], config: Optional[TransferConfig] = None) -> None:
    """:meth:`TransferConfig.check_file_size` for a file other than the tables."""
    TransferConfig.of(config).check_file_size(name, size)


def summary(errors: List[str]) -> str:
    """The failures of one transfer as one line: repeats of the same message counted, not
    repeated, and the messages joined by ``; ``."""
    out: List[str] = []
    counts: List[int] = []
    for msg in errors:
        msg = " ".join(msg.split())
        if out and out[-1] == msg:
            counts[-1] += 1
        else:
            out.append(msg)
            counts.append(1)
    return "; ".join(m + (f" ({n} times)" if n > 1 else "") for m, n in zip(out, counts)) or "no mirror answered"


class DownloadError(ReleaseError):
    """A file could not be fetched from any mirror."""


class ChecksumError(DownloadError):
    """A fetched file does not match the sha256 in the manifest."""


class TransferLimitError(DownloadError):
    """A transfer ran past its deadline or sent more bytes than allowed (the mirror is left)."""


class DeadlineError(TransferLimitError):
    """A transfer ran past its total deadline (the partial file is kept, to be resumed)."""


class TooLargeError(TransferLimitError):
    """A server announced or sent more bytes than the file may have (the partial file is deleted)."""


class RangeNotSupported(DownloadError):
    """A mirror answered a Range request with the whole body (it does not serve byte ranges)."""


def blob_ok(path: Path, size: Optional[int]) -> bool:
    """The cached blob exists and has the size the manifest lists (a cheap check; the bytes
    themselves are checked when read)."""
    try:
        return path.is_file() and (size is None or path.stat().st_size == size)
    except OSError:
        return False


def transient(exc: BaseException) -> bool:
    """A failure worth another try on the same mirror (network trouble, 5xx, 408, 429); never a
    broken limit."""
    import http.client
    import urllib.error

    if isinstance(exc, TransferLimitError):
        return False
    if isinstance(exc, urllib.error.HTTPError):
        return exc.code >= 500 or exc.code in (408, 429)
    code = getattr(getattr(exc, "response", None), "status_code", None)  # huggingface_hub's HTTP errors
    if isinstance(code, int):
        return code >= 500 or code in (408, 429)
    return isinstance(exc, (urllib.error.URLError, http.client.HTTPException, ConnectionError, TimeoutError, OSError))


class Retry:
    """Retries on one mirror: after a failure, :meth:`again` sleeps ``backoff_s · 2^k`` and returns
    True while the failure is transient and fewer than ``retries`` retries were made (both from
    ``config`` unless given)."""

    def __init__(self, config: Optional[TransferConfig] = None, *, retries: Optional[int] = None,
                 backoff_s: Optional[float] = None) -> None:
        config = TransferConfig.of(config)
        self.retries = config.retries if retries is None else retries
        self.backoff_s = config.backoff_s if backoff_s is None else backoff_s
        self.attempt = 0

    def again(self, exc: BaseException) -> bool:
        if not transient(exc) or self.attempt >= self.retries:  # type: ignore[operator]
            return False
        time.sleep(self.backoff_s * 2**self.attempt)  # type: ignore[operator]
        self.attempt += 1
        return True


# -- the transports: one GET each, under a size limit and a deadline ------------------------------

Transfer = Callable[..., bool]
"""``transfer(url, have, sink, *, limit, deadline, timeout, on_restart, end=None) -> bool``: one
GET of ``url`` from byte ``have``, its body fed to ``sink``, under the limits of
:func:`http_transfer` (which documents the arguments). There is one per kind of source: HTTP
(:func:`http_transfer`), the Hub's client (:func:`hf_transfer`) and a local file
(:func:`file_transfer`), so that every source has the same size limits, deadline and resuming."""


def _range_header(url: str, have: int, end: Optional[int], deadline: float) -> Tuple[float, Optional[str]]:
    """The seconds left before ``deadline`` (raising :class:`DeadlineError` when none are) and the
    Range header for bytes ``[have, end)`` (``None``: the whole body)."""
    total_s = deadline - time.monotonic()
    if total_s <= 0:
        raise DeadlineError(f"{url}: transfer deadline passed before the transfer started")
    return total_s, f"bytes={have}-{end - 1}" if end is not None else f"bytes={have}-" if have else None


class _Body:
    """One answer's body on its way to ``sink``: counted against ``limit`` (bytes of the whole
    file) and the clock against ``deadline`` (``time.monotonic()``), ``total_s`` seconds after
    the transfer started."""

    def __init__(self, url: str, have: int, sink: Callable[[bytes], None], limit: Optional[int], deadline: float,
                 total_s: float) -> None:
        self.url, self.have, self.sink, self.limit, self.deadline, self.total_s = url, have, sink, limit, deadline, total_s
        self.got = 0

    def answer(self, status: int, length: Optional[str], content_range: Optional[str], end: Optional[int],
               on_restart: Callable[[], None]) -> None:
        """Check the status and headers before any byte of the body is read."""
        if end is not None:
            _check_range(self.url, status, content_range, self.have, end)
        elif self.have and status != 206:  # the server ignored Range: start over
            on_restart()
            self.have = 0
        if self.limit is not None and length is not None and length.isdigit() and self.have + int(length) > self.limit:
            raise TooLargeError(f"{self.url}: the server announces {self.have + int(length)} bytes, more than the "
                                f"{self.limit} allowed")

    def late(self) -> DeadlineError:
        return DeadlineError(f"{self.url}: transfer deadline of {self.total_s:.0f} s passed after "
                             f"{self.have + self.got} bytes (ACCITURN_DEADLINE, ACCITURN_MIN_RATE)")

    def left(self) -> float:
        """Seconds left; raises :class:`DeadlineError` when none are."""
        left = self.deadline - time.monotonic()
        if left <= 0:
            raise self.late()
        return left

    def feed(self, data: bytes) -> None:
        self.got += len(data)
        if self.limit is not None and self.have + self.got > self.limit:
            raise TooLargeError(f"{self.url}: the server sent more than the {self.limit} bytes allowed")
        self.sink(data)

    def done(self, length: Optional[str]) -> None:
        """After the last byte: a body shorter than announced is a cut transfer."""
        if length is not None and length.isdigit() and self.got < int(length):
            import http.client

            raise http.client.IncompleteRead(b"", int(length) - self.got)


def http_transfer(url: str, have: int, sink: Callable[[bytes], None], *, limit: Optional[int], deadline: float,
              timeout: float, on_restart: Callable[[], None], end: Optional[int] = None) -> bool:
    """GET ``url`` (from byte ``have`` with a Range request) and feed the body to ``sink``.

    Returns False when the server answered 416 to a resume (nothing left to send). Raises
    :class:`TransferLimitError` when the whole file would exceed ``limit`` bytes or the clock
    passes ``deadline`` (``time.monotonic()``); ``on_restart`` is called when the server ignores
    Range and sends the whole body. A cut transfer raises ``IncompleteRead``. With ``end`` only
    bytes ``[have, end)`` are asked for, and a server that does not answer with exactly that range
    raises :class:`RangeNotSupported` before any body is read."""
    import urllib.error
    import urllib.request

    total_s, rng = _range_header(url, have, end, deadline)
    request = urllib.request.Request(url, headers={"Range": rng} if rng else {})
    try:
        response = urllib.request.urlopen(request, timeout=min(timeout, total_s))
    except urllib.error.HTTPError as exc:
        if exc.code == 416 and have and end is None:
            return False
        raise
    with response:
        body = _Body(url, have, sink, limit, deadline, total_s)
        length = response.headers.get("Content-Length")
        body.answer(response.status, length, response.headers.get("Content-Range"), end, on_restart)
        sock = getattr(getattr(getattr(response, "fp", None), "raw", None), "_sock", None)
        while True:
            left = body.left()
            if sock is not None:  # no single read may outlast the deadline
                sock.settimeout(max(0.05, min(timeout, left)))
            try:
                data = response.read1(CHUNK)  # at most one socket read, so the deadline is checked often
            except TimeoutError:
                if time.monotonic() >= deadline - 0.1:
                    raise body.late() from None
                raise
            if not data:
                break
            body.feed(data)
        body.done(length)
    return True


def hf_transfer(url: str, have: int, sink: Callable[[bytes], None], *, limit: Optional[int], deadline: float,
                 timeout: float, on_restart: Callable[[], None], end: Optional[int] = None) -> bool:
    """:func:`http_transfer` through ``huggingface_hub``'s own HTTP client (its session, proxies and
    auth headers from ``HF_TOKEN``); retries are :class:`Retry`'s, as for
    every source. No single read waits longer than the time left when the answer began."""
    from huggingface_hub.utils import build_hf_headers, hf_raise_for_status, http_stream_backoff

    total_s, rng = _range_header(url, have, end, deadline)
    headers = {**build_hf_headers(), **({"Range": rng} if rng else {})}
    with http_stream_backoff("GET", url, headers=headers, max_retries=0, timeout=max(0.05, min(timeout, total_s))) \
            as response:
        if response.status_code == 416 and have and end is None:
            return False
        hf_raise_for_status(response)
        body = _Body(url, have, sink, limit, deadline, total_s)
        length = response.headers.get("Content-Length")
        body.answer(response.status_code, length, response.headers.get("Content-Range"), end, on_restart)
        for data in response.iter_bytes():
            body.left()
            if data:
                body.feed(data)
        body.done(length)
    return True


def file_transfer(url: str, have: int, sink: Callable[[bytes], None], *, limit: Optional[int], deadline: float,
                  timeout: float, on_restart: Callable[[], None], end: Optional[int] = None) -> bool:
    """:func:`http_transfer` from a local file (``url`` is its path): bytes ``[have, end)`` of it, or
    from ``have`` to its end (False when nothing is left). A file shorter than ``end`` is a
    :class:`DownloadError` (not retried: a file on disk does not grow by asking again)."""
    total_s, _ = _range_header(url, have, end, deadline)
    with open(url, "rb") as f:
        size = os.fstat(f.fileno()).st_size
        if end is None and have and have >= size:
            return False
        if end is not None and end > size:
            raise DownloadError(f"{url}: {size} bytes, shorter than the {end} that the index places samples in")
        stop = size if end is None else end
        body = _Body(url, have, sink, limit, deadline, total_s)
        body.answer(206 if have or end is not None else 200, str(stop - have), f"bytes {have}-{stop - 1}/{size}", end,
                    on_restart)
        f.seek(have)
        while have + body.got < stop:
            body.left()
            data = f.read(min(CHUNK, stop - have - body.got))
            if not data:
                break
            body.feed(data)
        body.done(str(stop - have))
    return True


def _check_range(url: str, status: int, content_range: Optional[str], start: int, end: int) -> None:
    """Raise :class:`RangeNotSupported` unless the answer is a 206 for
    bytes ``[start, end)`` (a partial answer ending early is allowed: it is resumed)."""

    if status != 206:
        raise RangeNotSupported(f"{url}: asked for bytes {start}-{end - 1}, the server answered {status} "
                                "(it does not serve byte ranges)")
    got = (content_range or "").replace("bytes ", "").split("/")[0].split("-")
    if len(got) != 2 or not got[0].isdigit() or int(got[0]) != start or not got[1].isdigit() or int(got[1]) >= end:
        raise RangeNotSupported(f"{url}: asked for bytes {start}-{end - 1}, the server sent {content_range!r}")


def get_into(url: str, partial: Path, bar: Any, config: TransferConfig, size: Optional[int] = None,
             transfer: "Transfer" = http_transfer) -> Any:
    """Fetch ``url`` into ``partial`` with ``transfer``, resuming from its current length with a
    Range request; returns the sha256 of the whole file. Raises on a cut transfer (the partial
    file stays), and :class:`TransferLimitError` past ``config``'s deadline for ``size`` bytes
    (the partial file stays, to be resumed) or when more than ``size`` bytes come (the partial
    file is deleted). ``bar`` (a tqdm bar or None) counts the bytes."""
    from .hashing import file_hash, new_sha256

    have = partial.stat().st_size if partial.exists() else 0
    if size is not None and have > size:
        partial.unlink()
        have = 0
    state = {"h": file_hash(partial) if have else new_sha256()}
    f = open(partial, "ab", buffering=0)

    def restart() -> None:
        f.truncate(0)
        state["h"] = new_sha256()
        if bar is not None:
            bar.reset()

    def sink(data: bytes) -> None:
        view = memoryview(data)
        while view:
            view = view[f.write(view) or 0:]
        state["h"].update(data)
        if bar is not None:
            bar.update(len(data))

    try:
        transfer(url, have, sink, limit=size, deadline=time.monotonic() + config.deadline(size),
                 timeout=config.timeout_s, on_restart=restart)
    except TooLargeError:
        f.close()
        partial.unlink(missing_ok=True)
        raise
    finally:
        f.close()
    return state["h"]
