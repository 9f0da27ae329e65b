"""Streaming with ``read_ahead``: a helper thread reads and checks samples while the iterating
thread decodes. It must give the samples reading inline gives, in the same order, raise a
corrupt sample's error after the samples before it, stop when the iterator is closed, stay off in
DataLoader workers by default, and never run more than its depth ahead."""

import gc
import os
import subprocess
import sys
import threading
import time
import weakref

import numpy as np
import pyarrow.parquet as pq
import pytest

import acciturn_data
from acciturn_data.dataset import read_ahead
from acciturn_data.errors import ConfigError, ReleaseError
from acciturn_data.testing import make_release

HELPER = "acciturn-read-ahead"


def _helpers() -> int:
    return sum(t.name == HELPER and t.is_alive() for t in threading.enumerate())


def _key_and_helper(sample):
    """A transform: the sample's key, and whether a read-ahead thread runs in this process."""
    return sample["key"], _helpers() > 0


@pytest.fixture(scope="module")
def release(tmp_path_factory):
    return make_release(tmp_path_factory.mktemp("ahead") / "release", videos=4, frames=12, seed=5,
                        shard_target_bytes=48 * 1024)


def _same(a, b):
    assert list(a) == list(b)
    for name, value in a.items():
        other = b[name]
        if name in ("image", "mask"):
            assert (value is None) == (other is None), name
            if value is not None:
                assert value.mode == other.mode and np.array_equal(np.asarray(value), np.asarray(other)), name
        elif isinstance(value, np.ndarray):
            assert np.array_equal(value, other, equal_nan=True), name
        else:
            assert value == other or (value != value and other != other), name


def test_reading_ahead_gives_the_inline_samples_in_the_same_order(release):
    kw = dict(split=None, shuffle=True, seed=3, shuffle_buffer=7, decode_mask=True)
    ahead = list(acciturn_data.load(release, read_ahead=True, **kw))
    inline = list(acciturn_data.load(release, read_ahead=False, **kw))
    assert len(ahead) == len(inline) == 48
    assert [s["key"] for s in ahead] == [s["key"] for s in inline]
    assert any(s["mask"] is not None for s in ahead)
    for a, b in zip(ahead, inline):
        _same(a, b)


def test_a_corrupt_sample_is_raised_after_the_samples_before_it(tmp_path):
    root = make_release(tmp_path / "release", videos=3, frames=10, seed=2, shard_target_bytes=1 << 20)
    rows = pq.read_table(root / "index.parquet").to_pylist()
    bad = rows[17]
    shard = root / bad["shard"]
    data = bytearray(shard.read_bytes())
    data[bad["jpg_offset"] + 50] ^= 0xFF
    shard.write_bytes(bytes(data))
    for ahead in (True, False):
        got = []
        with pytest.raises(ReleaseError, match=rf"{bad['shard']}.*{bad['key']}.*corrupt shard"):
            for sample in acciturn_data.load(root, split=None, read_ahead=ahead):
                got.append(sample["key"])
        assert got == [r["key"] for r in rows[:17]], ahead


def test_closing_the_stream_stops_the_helper(release):
    before = _helpers()
    stream = iter(acciturn_data.load(release, split=None, read_ahead=True))
    next(stream)
    assert _helpers() == before + 1
    stream.close()
    deadline = time.monotonic() + 10
    while _helpers() > before and time.monotonic() < deadline:
        time.sleep(0.01)
    assert _helpers() == before
    # the default: on with two CPUs or more in a plain process (the 48 samples are more than it
    # runs ahead, so it still runs at the first sample); forced off
    default = [seen for _, seen in acciturn_data.load(release, split=None, transform=_key_and_helper)]
    assert default[0] is (len(os.sched_getaffinity(0)) >= 2)
    assert not any(seen for _, seen in acciturn_data.load(release, split=None, transform=_key_and_helper,
                                                          read_ahead=False))


def test_dataloader_workers_read_inline_by_default(release):
    torch = pytest.importorskip("torch")
    ds = acciturn_data.load(release, split=None, transform=_key_and_helper)
    got = [s for batch in torch.utils.data.DataLoader(ds.stream(), batch_size=4, num_workers=2, collate_fn=list)
           for s in batch]
    assert sorted(k for k, _ in got) == sorted(ds.keys)
    assert not any(seen for _, seen in got)


def test_read_ahead_is_bounded_and_hands_over_errors_in_order():
    made = []

    def items():
        for k in range(1000):
            made.append(k)
            yield k

    stream = read_ahead(items(), depth=16, chunk=4)
    assert next(stream) == 0
    time.sleep(0.3)  # the helper runs until the hand-over queue is full
    assert len(made) <= 16
    assert list(stream) == list(range(1, 1000))
    with pytest.raises(ValueError, match="chunk must be at least 1"):
        next(read_ahead(iter(range(3)), depth=4, chunk=0))

    def failing():
        yield from range(5)
        raise ReleaseError("shard x: sample 5 is corrupt")

    got = []
    with pytest.raises(ReleaseError, match="sample 5 is corrupt"):
        for k in read_ahead(failing(), depth=8, chunk=4):
            got.append(k)
    assert got == [0, 1, 2, 3, 4]


def test_read_ahead_takes_only_booleans_or_none(release):
    for value in ("yes", 1, 0.0, np.True_):
        with pytest.raises(ConfigError, match="read_ahead must be True, False or None, not "):
            acciturn_data.load(release, read_ahead=value)


def _wait_for_no_helpers(before: int) -> int:
    deadline = time.monotonic() + 10
    while _helpers() > before and time.monotonic() < deadline:
        time.sleep(0.01)
    return _helpers()


def test_streams_dropped_in_reference_cycles_are_freed_and_their_helpers_end(release):
    """The cyclic GC may finalise a half-read stream on any thread, its own helper's included:
    nothing there may wait for the helper, and the garbage must be freed."""
    before = _helpers()
    ds = acciturn_data.load(release, split=None, read_ahead=True)
    for _ in range(20):
        stream = iter(ds)
        next(stream)
        box = [stream]
        box.append(box)  # garbage only the cyclic GC can free
        del stream, box
    time.sleep(0.3)
    gc.collect()
    assert _wait_for_no_helpers(before) == before
    # the collector still works afterwards: a fresh cycle is freed
    class Node:
        pass

    node = Node()
    node.self = node
    ref = weakref.ref(node)
    del node
    gc.collect()
    assert ref() is None


def test_an_error_in_a_transform_stops_the_helper_while_the_error_is_kept(release):
    before = _helpers()

    def failing(sample):
        if sample["frame_index"] >= 10:
            raise ValueError("bad sample")
        return sample

    kept = []
    try:
        for _ in acciturn_data.load(release, split=None, read_ahead=True, transform=failing):
            pass
    except ValueError as exc:
        kept.append(exc)  # the traceback, and so the stream's frames, stay referenced
    assert kept and _wait_for_no_helpers(before) == before


def test_a_stream_carried_across_fork_raises_in_the_child(release):
    code = f"""
import os, sys
import acciturn_data
stream = iter(acciturn_data.load({str(release)!r}, split=None, read_ahead=True))
next(stream)
pid = os.fork()
if pid == 0:
    try:
        for _ in stream:
            pass
    except RuntimeError as exc:
        os._exit(0 if "os.fork" in str(exc) else 2)
    os._exit(1)
_, status = os.waitpid(pid, 0)
print(os.waitstatus_to_exitcode(status))
"""
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60)
    assert done.returncode == 0 and done.stdout.strip() == "0", (done.stdout, done.stderr)


def test_iterators_read_at_once_open_each_shard_once(tmp_path):
    """Three streams of one dataset, zipped: their helpers may open a shard at the same moment;
    one descriptor per shard is kept and the others closed, and each stream keeps its order."""
    root = make_release(tmp_path / "release", videos=6, frames=8, seed=3, shard_target_bytes=32 * 1024)
    ds = acciturn_data.load(root, split=None, read_ahead=True)
    want = [s["key"] for s in acciturn_data.load(root, split=None, read_ahead=False)]
    fds = lambda: len(os.listdir("/proc/self/fd"))  # noqa: E731
    start = fds()
    for _ in range(40):
        for fd in ds._handles.values():  # no stream is reading now: every shard is opened afresh
            os.close(fd)
        ds._handles.clear()
        for a, b, c in zip(iter(ds), iter(ds), iter(ds)):
            assert a["key"] == b["key"] == c["key"]
    assert [s["key"] for s in ds] == want
    assert fds() <= start + len(ds.shards)
