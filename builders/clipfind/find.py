"""One video → its turning segments: stream analysis frames, split at shot boundaries and camera
motion (:mod:`.shots`), follow the object in each still-camera run (:mod:`.track`), measure its
turn (:mod:`.turn`).

Memory is bounded by a window of frames: a run is analysed when it ends or when it reaches
``max_window_s`` seconds (then in overlapping pieces whose per-frame turn rates are joined), so
only one window of analysis frames (``max_side`` pixels) is held at a time, plus a few numbers
per analysis frame of the current run. Times are seconds
(``index / rate`` of the source frames); segment ``start``/``end`` are the times of the first
and last frames of the segment.
"""

from __future__ import annotations

import time
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any, Dict, List, Optional

import numpy as np

from .frames import AnalysisFrame, VideoError, analysis_frames, probe
from .shots import ShotDetector, ShotParams
from .track import TrackParams, track_object
from .turn import TurnParams, rate_segments, track_rates


@dataclass
class FindParams:
    """Analysis rate ``fps`` (frames per second kept), ``max_side`` (pixels of the analysis
    frames' longer side), ``max_window_s`` (seconds of frames held at most), and the stage
    parameters (see :mod:`.shots`, :mod:`.track`, :mod:`.turn`)."""

    fps: float = 10.0
    max_side: int = 256
    max_window_s: float = 40.0
    shots: ShotParams = field(default_factory=ShotParams)
    track: TrackParams = field(default_factory=TrackParams)
    turn: TurnParams = field(default_factory=TurnParams)

    def to_dict(self) -> Dict[str, Any]:
        return asdict(self)

    @classmethod
    def from_dict(cls, d: Dict[str, Any]) -> "FindParams":
        d = dict(d)
        return cls(shots=ShotParams(**d.pop("shots", {})), track=TrackParams(**d.pop("track", {})),
                   turn=TurnParams(**d.pop("turn", {})), **d)


@dataclass
class VideoResult:
    """What was found in one video. ``status``: ``ok``, ``no object``, ``no turning segment`` or
    ``error``; ``message``: one line naming the file; ``segments``: dicts with ``start``,
    ``end`` (seconds), ``turn_deg``, ``rate_deg_s``, ``track_stability`` (0-1), ``shot``;
    ``sheet``: per segment a few ``uint8`` RGB thumbnails (not serialised); ``traceback``: the
    traceback of an unexpected error during the analysis (status ``error``), else None."""

    path: str
    status: str
    message: str
    segments: List[Dict[str, Any]] = field(default_factory=list)
    duration_s: float = 0.0
    shots: int = 0
    cuts: int = 0
    unstable_s: float = 0.0
    tracked_s: float = 0.0
    best_turn_deg: float = 0.0
    elapsed_s: float = 0.0
    sheet: List[List[np.ndarray]] = field(default_factory=list, repr=False)
    timeline: Dict[str, List[Any]] = field(default_factory=dict, repr=False)
    traceback: Optional[str] = field(default=None, repr=False)

    def to_dict(self) -> Dict[str, Any]:
        d = {k: v for k, v in asdict(self).items() if k != "sheet"}
        return d


def _thumb(rgb: np.ndarray, box: Any, width: int = 112) -> np.ndarray:
    from PIL import Image, ImageDraw

    im = Image.fromarray(rgb)
    if box is not None:
        ImageDraw.Draw(im).rectangle([box[0], box[1], box[2] - 1, box[3] - 1], outline=(255, 40, 40))
    h = max(1, int(round(rgb.shape[0] * width / rgb.shape[1])))
    return np.asarray(im.resize((width, h)))


class _Finder:
    """Runs of still-camera frames → turn rates per analysis frame → segments.

    The frames of a run are held until it ends or reaches ``max_window_s``; a piece analysed
    early keeps its last window's frames (``step_s`` and two frames) as the start of the next,
    so every turn window is measured inside one piece. Per frame of the run only its time,
    source index, rate and whether the object was seen are kept, plus a thumbnail every few
    frames (at most ``MAX_THUMBS``, thinned by half when full) for the contact sheet."""

    MAX_THUMBS = 256

    def __init__(self, params: FindParams, rate_fps: float) -> None:
        self.p, self.fps = params, rate_fps
        self.run: List[AnalysisFrame] = []
        self.base = 0  # run position of run[0]
        self.shot = 0
        self.run_shot = 0
        self.in_unstable = False
        self.raw: List[Dict[str, Any]] = []
        self.tracked_s = 0.0
        self.timeline: Dict[str, List[Any]] = {"cuts": [], "unstable": [], "tracked": []}
        self._reset_series()

    def _reset_series(self) -> None:
        self.ts: List[float] = []
        self.index: List[int] = []
        self.rate: List[float] = []
        self.seen: List[bool] = []
        self.tracked: List[bool] = []
        self.thumbs: Dict[int, np.ndarray] = {}
        self.thumb_every = max(1, int(round(self.fps / 2)))

    def frame(self, af: AnalysisFrame, stable: bool) -> None:
        if not stable:
            if not self.in_unstable:
                self.close()
                self.timeline["unstable"].append([af.t, af.t])
            self.timeline["unstable"][-1][1] = af.t
            self.in_unstable = True
            return
        if self.in_unstable:
            self.shot += 1
            self.in_unstable = False
        if not self.ts:
            self.run_shot = self.shot
        self.run.append(af)
        self.ts.append(af.t)
        self.index.append(af.index)
        self.rate.append(float("nan"))
        self.seen.append(False)
        self.tracked.append(False)
        if self.run[-1].t - self.run[0].t >= self.p.max_window_s:
            self.analyse(final=False)

    def cut(self, t: float) -> None:
        self.close()
        self.shot += 1
        self.in_unstable = False
        self.timeline["cuts"].append(t)

    def close(self) -> None:
        if self.run:
            self.analyse(final=True)

    def analyse(self, final: bool) -> None:
        chunk = self.run
        frames = [a.rgb for a in chunk]
        times = [a.t for a in chunk]
        if len(chunk) >= 3:
            for tr in track_object(frames, self.fps, self.p.track):
                rate = track_rates(tr, frames, times, self.fps, self.p.turn)
                for j, r in enumerate(rate):
                    pos = self.base + tr.first + j
                    self.tracked[pos] = True
                    self.seen[pos] = self.seen[pos] or tr.observed[j]
                    if not np.isnan(r):
                        self.rate[pos] = float(r)
                    if pos % self.thumb_every == 0:
                        self.thumbs[pos] = _thumb(frames[tr.first + j], tr.boxes[j])
                if len(self.thumbs) > self.MAX_THUMBS:
                    self.thumb_every *= 2
                    self.thumbs = {k: v for k, v in self.thumbs.items() if k % self.thumb_every == 0}
        if not final:
            keep = min(len(chunk) // 2, max(2, int(round(self.p.turn.step_s * self.fps))) + 2)
            self.run = chunk[len(chunk) - keep:]
            self.base += len(chunk) - keep
            return
        self._segments()
        self.run, self.base = [], 0
        self._reset_series()

    def _segments(self) -> None:
        ts, tracked = self.ts, self.tracked
        q = 0
        while q < len(ts):  # the tracked stretches, for the timeline and the "no object" test
            if not tracked[q]:
                q += 1
                continue
            r = q
            while r + 1 < len(ts) and tracked[r + 1]:
                r += 1
            self.tracked_s += ts[r] - ts[q]
            self.timeline["tracked"].append([ts[q], ts[r]])
            q = r + 1
        loose = TurnParams(**{**asdict(self.p.turn), "min_length_s": 0.0, "min_turn_deg": 0.0})
        for s in rate_segments(ts, self.rate, self.seen, loose):
            picks = np.unique(np.linspace(s["first"], s["last"], 4).round().astype(int))
            have = sorted(k for k in self.thumbs if s["first"] <= k <= s["last"])
            thumbs = [self.thumbs[min(have, key=lambda k: abs(k - q))] for q in picks] if have else []
            self.raw.append({"start": ts[s["first"]], "end": ts[s["last"]], "turn_deg": s["turn_deg"],
                             "rate_deg_s": s["rate_deg_s"], "track_stability": s["stability"], "shot": self.run_shot,
                             "first_index": self.index[s["first"]], "last_index": self.index[s["last"]],
                             "thumbs": thumbs})


def find_in_video(path: "str | Path", params: Optional[FindParams] = None, progress: bool = True) -> VideoResult:
    """Turning segments of one video (see the module docstring). Never raises for a bad video:
    an unreadable or truncated file, no object or no turning segment is a result whose
    ``status`` says so and whose ``message`` is one line naming the file."""
    from acciturn_data.progress import bar as progress_bar

    p = params or FindParams()
    path = str(path)
    t0 = time.perf_counter()
    try:
        info = probe(path)
    except VideoError as exc:
        return VideoResult(path, "error", str(exc), elapsed_s=time.perf_counter() - t0)
    afps = info.rate / max(1, int(round(info.rate / p.fps)))
    det = ShotDetector(p.shots)
    finder = _Finder(p, afps)
    last_t, last_n = 0.0, -1
    bar = progress_bar(total=info.frames or None, desc=Path(path).name[:30], unit="frame", disable=not progress)

    cut_pending = False

    def handle(events: Any) -> None:
        nonlocal cut_pending
        for kind, item, stable in events:
            if kind == "cut":
                cut_pending = True
                continue
            if cut_pending:  # a cut is recorded at the time of the first frame after it
                finder.cut(item.t)
                cut_pending = False
            finder.frame(item, bool(stable))

    error, tb = None, None
    try:
        for af in analysis_frames(path, p.fps, p.max_side, info):
            handle(det.push(af, af.rgb))
            bar.update(af.index - last_n)
            last_t, last_n = af.t, af.index
        handle(det.finish())
        finder.close()
    except VideoError as exc:
        error = str(exc)
    except Exception as exc:  # one line for this video; the traceback is kept in the result
        import traceback

        tb = traceback.format_exc()
        first = (str(exc).strip().splitlines() or [""])[0]
        error = f"{path}: analysis failed at {last_t:.1f} s ({type(exc).__name__}: {first})"
    finally:
        bar.close()
    res = VideoResult(path, "ok", "", duration_s=last_t, shots=finder.shot + 1, cuts=det.cuts,
                      unstable_s=sum(b - a for a, b in finder.timeline["unstable"]), tracked_s=finder.tracked_s,
                      timeline=finder.timeline)
    res.elapsed_s = time.perf_counter() - t0
    if error:
        res.status, res.message, res.traceback = "error", error, tb
        return res
    tp = p.turn
    kept = [s for s in finder.raw if s["end"] - s["start"] >= tp.min_length_s and s["turn_deg"] >= tp.min_turn_deg]
    res.best_turn_deg = max((s["turn_deg"] for s in finder.raw), default=0.0)
    res.segments = [{k: v for k, v in s.items() if k in ("start", "end", "turn_deg", "rate_deg_s", "track_stability",
                                                          "shot", "first_index", "last_index")} for s in kept]
    res.sheet = [s["thumbs"] for s in kept]
    if kept:
        res.message = (f"{path}: {len(kept)} turning segment(s) in {last_t:.1f} s ({res.shots} still-camera stretches, "
                       f"{res.cuts} cuts)")
    elif finder.tracked_s <= 0:
        res.status = "no object"
        res.message = f"{path}: no moving object found in {last_t:.1f} s ({res.shots} still-camera stretches)"
    else:
        best = max(finder.raw, key=lambda s: s["turn_deg"], default=None)
        longest = f"; the largest turn was {best['turn_deg']:.0f} deg over {best['end'] - best['start']:.1f} s" if best else ""
        res.status = "no turning segment"
        res.message = (f"{path}: no turning segment (object tracked for {finder.tracked_s:.1f} s{longest}; needs "
                       f">= {tp.min_turn_deg:g} deg over >= {tp.min_length_s:g} s)")
    return res
