"""Long synthetic videos with known turning segments, for testing and benchmarking clip finding.

A long video is a sequence of shots, each rendered from pybullet turntables
(:func:`builders.synthetic.render_clip`) and composited onto a photo plate:

* ``turn``: one object turning in place (``donut``) or on a small circle (``roundabout``),
  optionally still for ``lead_in`` frames before and ``lead_out`` frames after it turns;
* ``static``: one object standing still (no turn);
* ``pass``: a car driving across the frame without turning (motion ``pass``);
* ``pan``: the camera pans across a still object (the frames are shifted, a window moving over a
  wider plate);
* ``pair``: two objects in view, a large one turning and a small one turning slowly beside it
  (the large one is the turning segment's object).

Shots are joined by hard cuts or by cross-fades of ``fade`` frames (the last frames of one shot
blended with the first frames of the next). The video is written with PyAV (H.264, yuv420p),
and ``<video>.json`` beside it holds the ground truth:

* ``segments``: the true turning segments, ``start``/``end`` in seconds (frame ``n`` is at
  ``n / fps``; a segment holds the frames with ``start <= n / fps <= end``, as a clip list's
  ``start``/``end`` do), ``turn_deg`` (the object's turn over the segment, degrees), ``shot``;
  a turning segment excludes the frames of a cross-fade, where the object is blended away;
* ``shots``: every shot's ``kind``, ``start``, ``end`` (seconds) and how it begins (``cut``
  or ``fade``); ``cuts``: the times of the first frames after hard cuts; ``fades``:
  ``[start, end]`` of each cross-fade (seconds, inclusive).

Presets: ``test`` (160×120 px, 10 fps, about 33 s: small enough for the default test suite) and
``bench`` (640×480 px, 30 fps, objects rendered at 240 px and scaled up, the same shots, about
33 s). The same ``seed`` and preset give the same frames.
"""

from __future__ import annotations

import argparse
import json
import tempfile
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path
from typing import Any, Dict, Iterator, List, Optional, Sequence, Tuple

import numpy as np
from PIL import Image

from acciturn_data.atomic import write_atomic
from acciturn_data.progress import bar as progress_bar

from . import procedural
from .synthetic import SyntheticClipSpec, background_image, fit_distance, render_clip

PRESETS: Dict[str, Dict[str, Any]] = {
    # output frame size (pixels), frame rate, render side of the object layers (pixels), and the
    # number of frames per second of content (shot lengths scale with fps)
    "test": {"width": 160, "height": 120, "fps": 10, "render": 120, "repeat": 1},
    "bench": {"width": 640, "height": 480, "fps": 30, "render": 240, "repeat": 1},
}


@dataclass
class ShotSpec:
    """One shot. ``frames``: its length in frames at the preset's frame rate (of which
    ``lead_in``/``lead_out`` still frames before/after turning); ``deg_per_s``: turn rate of the
    object (degrees per second; 0 for still shots); ``transition``: how the shot begins,
    ``cut`` or ``fade`` (a cross-fade over ``fade`` frames with the previous shot)."""

    kind: str
    mesh: str
    frames: int
    deg_per_s: float = 0.0
    texture: str = "instance"
    background: str = "photo:coffee:0"
    motion: str = "donut"
    lead_in: int = 0
    lead_out: int = 0
    elevation: float = 20.0
    transition: str = "cut"
    fade: int = 0
    second_mesh: str = "duck"
    seed: int = 0


def shot_list(seed: int = 0, fps: int = 10, repeat: int = 1) -> List[ShotSpec]:
    """The seeded shot sequence of a long video: every kind of shot at least once (turning
    segments of procedural cars and bundled meshes, static, pass-by, pan, two objects), joined by
    cuts and cross-fades. ``repeat`` > 1 appends further seeded rounds (for the benchmark)."""
    shots: List[ShotSpec] = []
    for r in range(repeat):
        rng = np.random.default_rng([seed, r, 21])
        cars = [f"car:{int(s)}" for s in rng.integers(0, 10_000, size=6)]
        bgs = [f"photo:{name}:{int(rng.integers(1000))}" for name in ("coffee", "astronaut", "rocket", "chelsea", "coffee", "rocket", "astronaut", "chelsea")]
        rate = lambda lo, hi: float(np.round(rng.uniform(lo, hi), 1))  # noqa: E731
        f = lambda seconds: int(round(seconds * fps))  # noqa: E731
        fade = f(0.8)
        shots += [
            ShotSpec("turn", cars[0], f(5.0), rate(48, 56), background=bgs[0], elevation=20.0, seed=r * 10 + 1),
            ShotSpec("static", cars[1], f(2.0), background=bgs[1], seed=r * 10 + 2),
            ShotSpec("turn", "duck", f(5.5), rate(46, 52), texture="photo:chelsea", background=bgs[2], motion="roundabout",
                     elevation=25.0, transition="fade", fade=fade, seed=r * 10 + 3),
            ShotSpec("pass", cars[2], f(3.0), background=bgs[3], elevation=15.0, seed=r * 10 + 4),
            ShotSpec("pan", cars[3], f(2.5), background=bgs[4], seed=r * 10 + 5),
            ShotSpec("turn", cars[4], f(7.0), rate(46, 54), background=bgs[5], lead_in=f(1.2), lead_out=f(0.8),
                     transition="fade", fade=fade, seed=r * 10 + 6),
            ShotSpec("pair", cars[5], f(5.0), rate(48, 56), background=bgs[6], second_mesh="duck", seed=r * 10 + 7),
            ShotSpec("turn", "box", f(4.8), rate(48, 56), texture="photo:astronaut", background=bgs[7],
                     elevation=25.0, seed=r * 10 + 8),
        ]
    return shots


def _layer(mesh: str, texture: str, frames: int, deg_per_frame: float, motion: str, elevation: float, size: int,
           seed: int, start_azimuth: float = 30.0) -> List[Tuple[np.ndarray, np.ndarray]]:
    """Rendered object layers ``(rgb uint8 (size, size, 3), mask bool (size, size))``."""
    proc = procedural.parse(mesh)
    tex = texture if (proc or texture != "instance") else "photo:astronaut"
    spec = SyntheticClipSpec("layer", mesh=mesh, texture=tex, background="plain:0,0,0", frames=max(frames, 1),
                             deg_per_frame=deg_per_frame, motion=motion, elevation=elevation, image_size=size,
                             start_azimuth=start_azimuth, seed=seed, jpeg_quality=98)
    if proc:
        spec = replace(spec, distance=fit_distance(spec))
    elif motion == "roundabout":
        spec = replace(spec, distance=5.0)
    with tempfile.TemporaryDirectory() as tmp:
        render_clip(spec, tmp)
        out = []
        for i in range(spec.frames):
            with Image.open(Path(tmp) / "frames" / f"{i:06d}.jpg") as im:
                rgb = np.asarray(im.convert("RGB"))
            with Image.open(Path(tmp) / "masks" / f"{i:06d}.png") as im:
                mask = np.asarray(im) > 127
            out.append((rgb, mask))
    return out


def _paste(canvas: np.ndarray, layer: Tuple[np.ndarray, np.ndarray], scale: float, cx: float, cy: float) -> None:
    """Paste an object layer onto ``canvas`` (in place), scaled by ``scale`` and centred at
    ``(cx, cy)`` (canvas pixels)."""
    rgb, mask = layer
    side = max(2, int(round(rgb.shape[0] * scale)))
    rgb = np.asarray(Image.fromarray(rgb).resize((side, side), Image.BILINEAR))
    mask = np.asarray(Image.fromarray(mask.astype(np.uint8) * 255).resize((side, side), Image.BILINEAR)) > 127
    x0, y0 = int(round(cx - side / 2)), int(round(cy - side / 2))
    H, W = canvas.shape[:2]
    xs, ys = max(0, -x0), max(0, -y0)
    xe, ye = min(side, W - x0), min(side, H - y0)
    if xe <= xs or ye <= ys:
        return
    region = canvas[y0 + ys:y0 + ye, x0 + xs:x0 + xe]
    m = mask[ys:ye, xs:xe]
    region[m] = rgb[ys:ye, xs:xe][m]


def _plate(background: str, width: int, height: int) -> np.ndarray:
    side = max(width, height)
    img = background_image(background, side).resize((width, height), Image.BILINEAR)
    return np.asarray(img.convert("RGB")).copy()


def render_shot(shot: ShotSpec, width: int, height: int, fps: int, render: int) -> Iterator[np.ndarray]:
    """The shot's frames, ``uint8`` RGB ``(height, width, 3)``, one at a time."""
    dpf = shot.deg_per_s / fps
    scale = 0.95 * min(width, height) / render
    rng = np.random.default_rng([shot.seed, 5])
    if shot.kind == "pan":
        plate = _plate(shot.background, int(width * 1.6), height)
        layer = _layer(shot.mesh, shot.texture, 1, 0.0, "donut", shot.elevation, render, shot.seed)[0]
        _paste(plate, layer, scale * 0.8, plate.shape[1] / 2, height / 2)
        travel = plate.shape[1] - width
        for i in range(shot.frames):
            x = int(round(travel * i / max(shot.frames - 1, 1)))
            yield _noisy(plate[:, x:x + width], rng)
        return
    plate = _plate(shot.background, width, height)
    if shot.kind == "static":
        layers = _layer(shot.mesh, shot.texture, 1, 0.0, "donut", shot.elevation, render, shot.seed) * shot.frames
    elif shot.kind == "pass":
        layers = _layer(shot.mesh, shot.texture, shot.frames, 0.0, "pass", shot.elevation, render, shot.seed,
                        start_azimuth=90.0)
    else:
        turning = shot.frames - shot.lead_in - shot.lead_out
        moving = _layer(shot.mesh, shot.texture, turning, dpf, shot.motion, shot.elevation, render, shot.seed)
        layers = moving[:1] * shot.lead_in + moving + moving[-1:] * shot.lead_out
    second: List[Tuple[np.ndarray, np.ndarray]] = []
    if shot.kind == "pair":
        second = _layer(shot.second_mesh, "photo:rocket", shot.frames, 25.0 / fps, "donut", 20.0, render // 2, shot.seed + 1)
    for i, layer in enumerate(layers):
        frame = plate.copy()
        if shot.kind == "pair":
            _paste(frame, layer, scale * 0.72, width * 0.36, height * 0.52)
            _paste(frame, second[i], scale * 0.8, width * 0.84, height * 0.62)
        else:
            _paste(frame, layer, scale, width / 2, height / 2)
        yield _noisy(frame, rng)


def _noisy(frame: np.ndarray, rng: np.random.Generator, sigma: float = 1.5) -> np.ndarray:
    return np.clip(frame + rng.normal(0, sigma, frame.shape), 0, 255).astype(np.uint8)


@dataclass
class LongVideo:
    """What :func:`write_long_video` wrote: the video file, its ground-truth JSON and the truth."""

    path: Path
    truth_path: Path
    truth: Dict[str, Any] = field(default_factory=dict)


def write_long_video(out: "str | Path", seed: int = 0, preset: str = "test",
                     shots: Optional[Sequence[ShotSpec]] = None) -> LongVideo:
    """Render a long video (see the module docstring) to ``out`` (``.mp4``, or another container
    PyAV writes H.264 into, e.g. ``.mkv``) and its ground truth to ``out`` with suffix ``.json``.
    ``shots`` replaces the seeded shot list."""
    if preset not in PRESETS:
        raise ValueError(f"preset {preset!r}: use one of {', '.join(PRESETS)}")
    import av

    p = PRESETS[preset]
    W, H, fps, render = p["width"], p["height"], p["fps"], p["render"]
    shots = list(shots) if shots is not None else shot_list(seed, fps, p["repeat"])
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = out.with_name(out.stem + ".partial" + out.suffix)
    segments, shot_rows, cuts, fades = [], [], [], []
    n = 0  # frames written
    tail: List[np.ndarray] = []  # the previous shot's last frames, held back for a cross-fade
    with av.open(str(tmp), "w") as container:
        stream = container.add_stream("libx264", rate=fps)
        stream.width, stream.height, stream.pix_fmt = W, H, "yuv420p"
        stream.options = {"crf": "20", "preset": "veryfast", "g": str(2 * fps)}

        def emit(frame: np.ndarray) -> None:
            nonlocal n
            for packet in stream.encode(av.VideoFrame.from_ndarray(frame, format="rgb24")):
                container.mux(packet)
            n += 1

        for k, shot in enumerate(progress_bar(shots, desc="rendering shots", unit="shot")):
            fade = shot.fade if (shot.transition == "fade" and tail) else 0
            for f in tail[:len(tail) - fade]:
                emit(f)
            tail = tail[len(tail) - fade:]
            start = n
            if k > 0 and not fade:
                cuts.append(start / fps)
            if fade:
                fades.append([start / fps, (start + fade - 1) / fps])
            frames = render_shot(shot, W, H, fps, render)
            held: List[np.ndarray] = []
            for i, frame in enumerate(frames):
                if i < fade:
                    a = (i + 1) / (fade + 1)
                    emit((tail[i] * (1 - a) + frame * a).round().astype(np.uint8))
                else:
                    held.append(frame)
            next_fade = shots[k + 1].fade if k + 1 < len(shots) and shots[k + 1].transition == "fade" else 0
            for f in held[:len(held) - next_fade]:
                emit(f)
            tail = held[len(held) - next_fade:]
            end = start + shot.frames - 1  # the shot's last frame, a faded one included
            shot_rows.append({"kind": shot.kind, "mesh": shot.mesh, "start": start / fps, "end": end / fps,
                              "transition_in": "fade" if fade else "cut"})
            if shot.kind in ("turn", "pair"):
                first = max(start + shot.lead_in, start + fade)
                last = min(end - shot.lead_out, end - next_fade)
                turn = shot.deg_per_s / fps * (last - first)
                segments.append({"start": first / fps, "end": last / fps, "turn_deg": round(turn, 2), "shot": k,
                                 "mesh": shot.mesh})
        for f in tail:
            emit(f)
        for packet in stream.encode():
            container.mux(packet)
    tmp.replace(out)
    truth = {"preset": preset, "seed": seed, "fps": fps, "width": W, "height": H, "frames": n, "duration_s": n / fps,
             "segments": segments, "shots": shot_rows, "cuts": cuts, "fades": fades,
             "shot_specs": [asdict(s) for s in shots]}
    truth_path = out.with_suffix(".json")
    write_atomic(truth_path, json.dumps(truth, indent=1))
    return LongVideo(out, truth_path, truth)


def main(argv: Optional[Sequence[str]] = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m builders.longvideo", description=__doc__.split("\n")[0])
    ap.add_argument("--out", required=True, help="video file to write (.mp4); the truth goes beside it (.json)")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--preset", choices=sorted(PRESETS), default="test")
    args = ap.parse_args(argv)
    video = write_long_video(args.out, seed=args.seed, preset=args.preset)
    print(f"{video.path} ({video.truth['duration_s']:.1f} s, {len(video.truth['segments'])} turning segments); "
          f"truth: {video.truth_path}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
