"""Many videos → one clip list: sources, resumable per-video work, executors, the CSV.

Sources (``VIDEO_OR_LIST``): a video file; a folder (its videos, sorted by name); a ``.txt``
list (one video path a line; blank lines and ``#`` comments skipped); or a ``.csv``/``.jsonl``
list with a ``path`` column and optional ``category``, ``source_url``, ``license``. Relative
paths are relative to the list's folder.

Work folder (default ``<out>.work``): ``<key>/result.json`` per video, where ``key`` is the
video's file stem (made a valid id) plus a short hash of its absolute path. A video whose
result was written with the same parameters for the same file (path, size, modification time)
is not analysed again, so a killed run resumes. Contact sheets go to ``<out stem>.sheets/<key>.png``
beside the clip list. Executors as for ``acciturn build``: ``local`` (a process pool of
``workers``) or ``ray`` (one task per video).

The clip list (CSV) has the builder's columns ``clip_id, path, start, end, category,
source_url, license`` (:mod:`builders.clips`) and the evidence ``turn_deg`` (estimated turn,
degrees), ``track_stability`` (0-1), ``shot`` (index of the still-camera stretch in the video),
``rate_deg_s``, ``first_frame``, ``last_frame`` (source frame numbers), which the builder keeps
in ``Clip.extra`` and otherwise ignores. ``start`` is rounded down and ``end`` up to the
millisecond, so the builder's ``start <= frame_index / rate <= end`` keeps the segment's first
and last frames. With nothing found the file holds the header only, a valid empty clip list.
"""

from __future__ import annotations

import concurrent.futures as cf
import csv
import hashlib
import io
import json
import math
import multiprocessing as mp
import os
import re
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any, Dict, List, Optional, Sequence

from acciturn_data.atomic import canonical_json, write_atomic, write_json_atomic

VIDEO_SUFFIXES = (".mp4", ".mov", ".mkv", ".avi", ".webm", ".m4v", ".mpg", ".mpeg", ".ts")
CLIP_COLUMNS = ["clip_id", "path", "start", "end", "category", "source_url", "license"]
EVIDENCE_COLUMNS = ["turn_deg", "track_stability", "shot", "rate_deg_s", "first_frame", "last_frame"]


@dataclass
class VideoSource:
    """One video to search: its path and the clip-list fields its rows get."""

    path: str
    category: str = "car"
    source_url: Optional[str] = None
    license: Optional[str] = None


def read_sources(arg: "str | Path", category: str = "car", source_url: Optional[str] = None,
                 license: Optional[str] = None) -> List[VideoSource]:
    """The videos named by ``arg`` (see the module docstring); ``category``, ``source_url`` and
    ``license`` are the defaults for fields a list leaves out. A missing or unusable list raises
    ``ValueError`` naming the file (a missing video inside a list is that video's error)."""
    p = Path(arg)
    base = dict(category=category, source_url=source_url, license=license)
    if p.is_dir():
        vids = sorted(q for q in p.iterdir() if q.suffix.lower() in VIDEO_SUFFIXES and q.is_file())
        if not vids:
            raise ValueError(f"{p}: folder holds no video ({', '.join(VIDEO_SUFFIXES)})")
        return [VideoSource(str(q), **base) for q in vids]
    suffix = p.suffix.lower()
    if suffix in (".txt", ".csv", ".jsonl"):
        if not p.is_file():
            raise ValueError(f"{p}: no such list file")
        text = p.read_text()
        rows: List[Dict[str, Any]] = []
        if suffix == ".txt":
            rows = [{"path": line.strip()} for line in text.splitlines() if line.strip() and not line.strip().startswith("#")]
        elif suffix == ".csv":
            reader = csv.DictReader(text.splitlines())
            if "path" not in (reader.fieldnames or []):
                raise ValueError(f"{p}:1: a video list needs a 'path' column, the header has {reader.fieldnames}")
            rows = list(reader)
        else:
            for n, line in enumerate(text.splitlines(), 1):
                if line.strip():
                    try:
                        row = json.loads(line)
                    except json.JSONDecodeError as exc:
                        raise ValueError(f"{p}:{n}: not valid JSON ({exc.msg})") from None
                    if not isinstance(row, dict) or not row.get("path"):
                        raise ValueError(f"{p}:{n}: expected an object with a 'path'")
                    rows.append(row)
        out = []
        for row in rows:
            if not row.get("path"):
                raise ValueError(f"{p}: a row without a path")
            q = Path(row["path"])
            out.append(VideoSource(str(q if q.is_absolute() else p.parent / q),
                                   **{k: (row.get(k) or base[k]) for k in base}))
        return out
    if p.is_file() or suffix in VIDEO_SUFFIXES:
        return [VideoSource(str(p), **base)]
    raise ValueError(f"{p}: no such video, folder or list (.txt, .csv, .jsonl)")


def _stem_id(path: str) -> str:
    stem = re.sub(r"[^A-Za-z0-9_-]+", "_", Path(path).stem).strip("_") or "video"
    return stem[:60]


def _key(path: str) -> str:
    return f"{_stem_id(path)}-{hashlib.sha256(os.path.abspath(path).encode()).hexdigest()[:8]}"


def _file_id(path: str) -> Dict[str, Any]:
    try:
        st = os.stat(path)
        return {"path": os.path.abspath(path), "size": st.st_size, "mtime_ns": st.st_mtime_ns}
    except OSError:
        return {"path": os.path.abspath(path), "size": None, "mtime_ns": None}


def video_task(source: Dict[str, Any], key: str, prefix: str, work: str, sheet: Optional[str],
               params: Dict[str, Any], progress: bool = True) -> Dict[str, Any]:
    """Search one video (or reuse its earlier result): the result as a dict, with the clip-list
    rows under ``rows``; writes ``<work>/<key>/result.json`` and the contact sheet."""
    from .find import FindParams, find_in_video
    from .sheet import write_contact_sheet

    folder = Path(work) / key
    result_path = folder / "result.json"
    config = {"params": params, "file": _file_id(source["path"]), "source": source, "prefix": prefix}
    sha = hashlib.sha256(canonical_json(config)).hexdigest()
    if result_path.is_file():
        try:
            old = json.loads(result_path.read_text())
            if old.get("config_sha256") == sha:
                return old
        except (OSError, ValueError):
            pass
    res = find_in_video(source["path"], FindParams.from_dict(params), progress=progress)
    rows = []
    for k, s in enumerate(res.segments):
        rows.append({"clip_id": f"{prefix}-{k:03d}", "path": os.path.abspath(source["path"]),
                     "start": math.floor(s["start"] * 1000) / 1000, "end": math.ceil(s["end"] * 1000) / 1000,
                     "category": source.get("category") or "car", "source_url": source.get("source_url") or "",
                     "license": source.get("license") or "", "turn_deg": round(s["turn_deg"], 1),
                     "track_stability": round(s["track_stability"], 3), "shot": s["shot"],
                     "rate_deg_s": round(s["rate_deg_s"], 1), "first_frame": s["first_index"], "last_frame": s["last_index"]})
    out = dict(res.to_dict(), rows=rows, key=key, config_sha256=sha, sheet=None)
    if sheet:
        try:
            out["sheet"] = str(write_contact_sheet(sheet, source["path"], res.duration_s, res.timeline, rows, res.sheet,
                                                   res.message))
        except OSError as exc:
            out["message"] += f" (contact sheet not written: {exc})"
    folder.mkdir(parents=True, exist_ok=True)
    if res.traceback:
        write_atomic(folder / "traceback.txt", res.traceback)
        out["message"] += f" (traceback: {folder / 'traceback.txt'})"
    out.pop("traceback", None)
    write_json_atomic(result_path, out, indent=1)
    return out


def find_clips(sources: "str | Path | Sequence[VideoSource]", out: "str | Path", *, work: Optional["str | Path"] = None,
               workers: int = 1, executor: str = "local", params: Optional[Any] = None, sheets: bool = True,
               category: str = "car", source_url: Optional[str] = None, license: Optional[str] = None,
               progress: bool = True) -> List[Dict[str, Any]]:
    """Find the turning segments of every video in ``sources`` (a path as in
    :func:`read_sources`, or :class:`VideoSource` s) and write the clip list ``out`` (CSV, see
    the module docstring). Returns one result dict per video, in order (``status``,
    ``message``, ``rows``, ``sheet``, timings). Bad videos are results, not errors."""
    from acciturn_data.progress import bar as progress_bar

    from .find import FindParams

    srcs = read_sources(sources, category, source_url, license) if isinstance(sources, (str, Path)) else list(sources)
    out = Path(out)
    if out.suffix.lower() != ".csv":
        raise ValueError(f"{out}: the clip list must be a .csv file")
    inputs = [Path(sources)] if isinstance(sources, (str, Path)) else []
    if any(out.resolve() == Path(q).resolve() for q in inputs + [Path(s.path) for s in srcs]):
        raise ValueError(f"{out}: is an input of this run; give another --out")
    work = Path(work) if work else out.with_name(out.name + ".work")
    sheet_dir = out.with_name(out.stem + ".sheets")
    p = params if isinstance(params, dict) else (params or FindParams()).to_dict()
    stems = [_stem_id(s.path) for s in srcs]
    keys = [_key(s.path) for s in srcs]
    prefixes = [st if stems.count(st) == 1 else k for st, k in zip(stems, keys)]
    jobs = [(asdict(s), k, pre, str(work), str(sheet_dir / f"{k}.png") if sheets else None, p)
            for s, k, pre in zip(srcs, keys, prefixes)]
    results: List[Optional[Dict[str, Any]]] = [None] * len(jobs)
    bar = progress_bar(total=len(jobs), desc="videos", unit="video", disable=not progress or len(jobs) < 2)
    if executor == "ray":
        import ray

        if not ray.is_initialized():
            ray.init(num_cpus=workers, include_dashboard=False, log_to_driver=False,
                     **({"address": os.environ["RAY_ADDRESS"]} if os.environ.get("RAY_ADDRESS") else {}))
        task = ray.remote(num_cpus=1)(video_task)
        refs = {task.remote(*j, False): n for n, j in enumerate(jobs)}
        pending = list(refs)
        while pending:
            done, pending = ray.wait(pending, num_returns=1)
            results[refs[done[0]]] = ray.get(done[0])
            bar.update(1)
    elif executor != "local":
        raise ValueError(f"executor {executor!r}: use local or ray")
    elif workers <= 1 or len(jobs) <= 1:
        for n, j in enumerate(jobs):
            results[n] = video_task(*j, progress)
            bar.update(1)
    else:
        from ..process import die_with_parent

        with cf.ProcessPoolExecutor(workers, mp_context=mp.get_context("spawn"), initializer=die_with_parent,
                                    initargs=(os.getpid(),)) as pool:
            futures = {pool.submit(video_task, *j, False): n for n, j in enumerate(jobs)}
            for f in cf.as_completed(futures):
                results[futures[f]] = f.result()
                bar.update(1)
    bar.close()
    final = [r for r in results if r is not None]
    write_clip_list(out, [row for r in final for row in r["rows"]])
    return final


def write_clip_list(path: "str | Path", rows: Sequence[Dict[str, Any]]) -> Path:
    """Write ``rows`` as the clip-list CSV ``path`` (header only when there are none)."""
    buf = io.StringIO()
    w = csv.DictWriter(buf, fieldnames=CLIP_COLUMNS + EVIDENCE_COLUMNS, lineterminator="\n")
    w.writeheader()
    for r in rows:
        w.writerow({k: r.get(k, "") for k in CLIP_COLUMNS + EVIDENCE_COLUMNS})
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    write_atomic(path, buf.getvalue())
    return path
