"""Clip finding on generated long videos: shot boundaries, the object to follow, turning
segments, the clip list the builder reads, bad input, the command line."""

import argparse
import csv
import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from PIL import Image

from builders.clipfind import register
from builders.clipfind.find import FindParams, find_in_video
from builders.clipfind.run import CLIP_COLUMNS, EVIDENCE_COLUMNS, find_clips
from builders.clips import iter_frames, read_clip_list
from builders.longvideo import ShotSpec, write_long_video

ROOT = Path(__file__).resolve().parents[1]


def _iou(a, b):
    inter = max(0.0, min(a[1], b[1]) - max(a[0], b[0]))
    union = max(a[1], b[1]) - min(a[0], b[0])
    return inter / union if union > 0 else 0.0


def score(truth, clips):
    """(share of true segments found at IoU >= 0.7, share of proposed seconds outside every true segment)."""
    true = [(s["start"], s["end"]) for s in truth["segments"]]
    prop = [(c.start, c.end) for c in clips]
    found = sum(any(_iou(t, p) >= 0.7 for p in prop) for t in true) / len(true)
    total = sum(b - a for a, b in prop)
    inside = sum(max(0.0, min(b, tb) - max(a, ta)) for a, b in prop for ta, tb in true)
    return found, ((total - inside) / total if total else 0.0)


@pytest.fixture(scope="session")
def long_video(tmp_path_factory):
    return write_long_video(tmp_path_factory.mktemp("longvideo") / "long.mp4", seed=0, preset="test")


@pytest.fixture(scope="session")
def found(long_video, tmp_path_factory):
    """`acciturn clips find` on the long video, through the command's own registration."""
    out = tmp_path_factory.mktemp("found") / "clips.csv"
    parser = argparse.ArgumentParser(prog="acciturn")
    register(parser.add_subparsers(dest="command"))
    args = parser.parse_args(["clips", "find", str(long_video.path), "--out", str(out), "--source-url",
                              "synthetic://long", "--license", "CC0-1.0"])
    assert args.func(args) == 0
    return out


def test_long_video_truth_matches_the_file(long_video):
    import av

    truth = json.loads(long_video.truth_path.read_text())
    with av.open(str(long_video.path)) as c:
        s = c.streams.video[0]
        n = sum(1 for _ in c.decode(s))
        assert (s.codec_context.width, s.codec_context.height) == (160, 120)
    assert n == truth["frames"] and truth["fps"] == 10 and truth["duration_s"] < 60
    kinds = {s["kind"] for s in truth["shots"]}
    assert kinds == {"turn", "static", "pass", "pan", "pair"}
    assert len(truth["cuts"]) >= 3 and len(truth["fades"]) >= 2
    assert {"duck", "box"} <= {s["mesh"] for s in truth["segments"]}
    assert any(s["mesh"].startswith("car:") for s in truth["segments"])
    for seg in truth["segments"]:  # inside its shot, clear of cuts and fades, turning >= 180 deg
        shot = truth["shots"][seg["shot"]]
        assert shot["start"] <= seg["start"] < seg["end"] <= shot["end"] and seg["turn_deg"] >= 180
        assert not any(seg["start"] < c <= seg["end"] for c in truth["cuts"])
        assert not any(a <= seg["end"] and seg["start"] <= b for a, b in truth["fades"])


def test_finds_the_turning_segments(long_video, found):
    truth = json.loads(long_video.truth_path.read_text())
    clips = read_clip_list(found)  # the builder's reader accepts the evidence columns
    hit, outside = score(truth, clips)
    assert hit >= 0.95, f"found {hit:.0%} of the true turning segments"
    assert outside <= 0.05, f"{outside:.1%} of the proposed seconds are outside every true segment"
    bounds = truth["cuts"] + [t for f in truth["fades"] for t in f]
    for c in clips:
        assert not any(c.start < t <= c.end for t in bounds), f"{c.clip_id} spans a cut or fade"
        assert c.category == "car" and c.source_url == "synthetic://long" and c.license == "CC0-1.0"
        assert float(c.extra["turn_deg"]) >= 150 and 0 < float(c.extra["track_stability"]) <= 1
        assert c.extra["shot"].isdigit()
    # nothing in the static shot, the pass-by or the pan
    for shot in truth["shots"]:
        if shot["kind"] in ("static", "pass", "pan"):
            assert not any(c.start < shot["end"] and shot["start"] < c.end and
                           min(c.end, shot["end"]) - max(c.start, shot["start"]) > 0.3 for c in clips), shot
    with open(found) as f:
        assert next(csv.reader(f)) == CLIP_COLUMNS + EVIDENCE_COLUMNS


def test_proposals_select_the_segment_frames_in_the_builder(long_video, found):
    truth = json.loads(long_video.truth_path.read_text())
    clip = read_clip_list(found)[0]
    frames = [n for n, _, _ in iter_frames(clip)]
    assert frames[0] / truth["fps"] == pytest.approx(clip.start, abs=1e-6)
    assert frames[-1] / truth["fps"] == pytest.approx(clip.end, abs=1e-3)
    assert frames == list(range(frames[0], frames[-1] + 1))


def test_contact_sheet_and_resume(long_video, found):
    sheets = list(found.with_name("clips.sheets").glob("*.png"))
    assert len(sheets) == 1
    with Image.open(sheets[0]) as im:
        assert im.height > 5 * 84 and im.width >= 640  # a timeline and one row of frames per segment
    results = list(found.with_name("clips.csv.work").glob("*/result.json"))
    assert len(results) == 1
    before = results[0].stat().st_mtime_ns, found.read_text()
    again = find_clips(str(long_video.path), found, source_url="synthetic://long", license="CC0-1.0", progress=False)
    assert results[0].stat().st_mtime_ns == before[0] and found.read_text() == before[1]
    assert again[0]["status"] == "ok"


def test_window_bounds_memory_and_joins_segments(tmp_path):
    """With a 1.5 s window a 5 s turn is analysed in pieces and comes back as one segment."""
    video = write_long_video(tmp_path / "one.mp4", shots=[ShotSpec("turn", "car:11", 50, 52.0, background="photo:rocket:3")])
    params = FindParams(max_window_s=1.5)
    res = find_in_video(video.path, params, progress=False)
    assert res.status == "ok" and len(res.segments) == 1, res.message
    seg, true = res.segments[0], video.truth["segments"][0]
    assert _iou((seg["start"], seg["end"]), (true["start"], true["end"])) >= 0.9
    assert 0.7 * true["turn_deg"] <= seg["turn_deg"] <= 1.3 * true["turn_deg"]


def test_bad_input_gives_a_line_per_video_and_an_empty_clip_list(tmp_path):
    # fixed bytes: random ones occasionally probe as a stream of some container and give another message
    (tmp_path / "garbage.mp4").write_bytes(b"this file is not a video\n" * 160)
    (tmp_path / "empty.mp4").write_bytes(b"")
    turn = write_long_video(tmp_path / "turn.mkv", shots=[ShotSpec("turn", "car:5", 24, 50.0)])
    data = turn.path.read_bytes()
    (tmp_path / "truncated.mkv").write_bytes(data[: len(data) // 2])
    write_long_video(tmp_path / "still.mp4", shots=[ShotSpec("static", "car:7", 25)])
    write_long_video(tmp_path / "passby.mp4", shots=[ShotSpec("pass", "car:8", 30)])
    names = ["garbage.mp4", "empty.mp4", "truncated.mkv", "missing.mp4", "still.mp4", "passby.mp4"]
    (tmp_path / "videos.txt").write_text("\n".join(names) + "\n")
    out = tmp_path / "clips.csv"
    proc = subprocess.run([sys.executable, "-m", "builders.clipfind", str(tmp_path / "videos.txt"), "--out", str(out)],
                          capture_output=True, text=True, cwd=ROOT, env=dict(os.environ, ACCITURN_PROGRESS="0"))
    assert proc.returncode == 0, proc.stderr
    assert "Traceback" not in proc.stderr + proc.stdout
    lines = proc.stdout.strip().splitlines()
    assert len(lines) == len(names) + 1
    expect = {"garbage.mp4": "cannot read video", "empty.mp4": "cannot read video", "truncated.mkv": "truncated",
              "missing.mp4": "no such file", "still.mp4": "no moving object", "passby.mp4": "no turning segment"}
    for line, name in zip(lines, names):
        assert name in line and expect[name] in line, line
    assert read_clip_list(out) == []
    assert out.read_text().splitlines() == [",".join(CLIP_COLUMNS + EVIDENCE_COLUMNS)]
    results = {Path(r["path"]).name: r["status"] for r in
               (json.loads(p.read_text()) for p in (tmp_path / "clips.csv.work").glob("*/result.json"))}
    assert results == {"garbage.mp4": "error", "empty.mp4": "error", "truncated.mkv": "error", "missing.mp4": "error",
                       "still.mp4": "no object", "passby.mp4": "no turning segment"}


def test_a_bad_list_is_one_line(tmp_path):
    (tmp_path / "list.csv").write_text("video,x\na.mp4,1\n")
    proc = subprocess.run([sys.executable, "-m", "builders.clipfind", str(tmp_path / "list.csv"), "--out", str(tmp_path / "c.csv")],
                          capture_output=True, text=True, cwd=ROOT)
    assert proc.returncode == 2 and "Traceback" not in proc.stderr
    assert proc.stderr.strip().count("\n") == 0 and "list.csv:1: a video list needs a 'path' column" in proc.stderr


@pytest.fixture(scope="module")
def two_videos(tmp_path_factory):
    folder = tmp_path_factory.mktemp("two")
    write_long_video(folder / "a.mp4", shots=[ShotSpec("turn", "car:21", 36, 55.0, background="photo:chelsea:4")])
    write_long_video(folder / "b.mp4", shots=[ShotSpec("turn", "box", 30, 60.0, texture="photo:astronaut")])
    return folder


def _rows(path):
    with open(path) as f:
        return list(csv.DictReader(f))


def test_process_pool_gives_the_serial_clip_list(two_videos, tmp_path):
    serial = find_clips(two_videos, tmp_path / "serial.csv", progress=False)
    pooled = find_clips(two_videos, tmp_path / "pooled.csv", workers=2, progress=False)
    assert [r["status"] for r in serial] == ["ok", "ok"]
    assert [r["path"] for r in pooled] == [r["path"] for r in serial]
    assert _rows(tmp_path / "pooled.csv") == _rows(tmp_path / "serial.csv")
    assert [c.clip_id for c in read_clip_list(tmp_path / "serial.csv")] == ["a-000", "b-000"]


def test_acciturn_clips_find_through_the_cli(two_videos, tmp_path, monkeypatch, capsys):
    """`acciturn clips find` once `clips = "builders.clipfind:register"` is an acciturn.commands entry point."""
    from importlib.metadata import EntryPoint

    from acciturn_data import cli

    installed = cli.commands()
    ep = EntryPoint(name="clips", value="builders.clipfind:register", group=cli.COMMAND_GROUP)
    monkeypatch.setattr(cli, "commands", lambda: installed + [e for e in [ep] if e.name not in {i.name for i in installed}])
    out = tmp_path / "clips.csv"
    assert cli.main(["clips", "find", str(two_videos / "a.mp4"), "--out", str(out), "--no-sheets"]) == 0
    printed = capsys.readouterr().out
    assert "a.mp4: 1 turning segment(s)" in printed and f"clip list: {out} (1 segment(s) from 1 video(s))" in printed
    assert not out.with_name("clips.sheets").exists()
    assert cli.main(["clips", "find", str(tmp_path / "nothing.txt"), "--out", str(out)]) == 2
    err = capsys.readouterr().err.strip()
    assert err.count("\n") == 0 and err.startswith("acciturn clips: error: ") and "nothing.txt: no such list file" in err


@pytest.mark.slow
def test_ray_gives_the_serial_clip_list(two_videos, tmp_path):
    ray = pytest.importorskip("ray")
    find_clips(two_videos, tmp_path / "serial.csv", progress=False)
    try:
        find_clips(two_videos, tmp_path / "ray.csv", executor="ray", workers=2, progress=False)
    finally:
        ray.shutdown()
    assert _rows(tmp_path / "ray.csv") == _rows(tmp_path / "serial.csv")


@pytest.mark.slow
def test_found_clips_build_a_release(long_video, found, tmp_path):
    """clips find → acciturn build on the proposals → a release holding every proposed clip.

    Every proposal is read and reconstructed (ok, or rejected by QA with its reason; never failed
    for reading), and the frames of the clips that pass lie inside their proposed interval. On
    these 160×120 renders without intrinsics QA rejects most clips (doubtful focal, steps
    disagreeing with their neighbours), so only one is required to pass."""
    import pyarrow.parquet as pq

    from builders.build import build

    clips = {c.clip_id: c for c in read_clip_list(found)}
    release = build(str(found), tmp_path / "release", workers=2)
    videos = pq.read_table(release / "videos.parquet").to_pylist()
    assert sorted(v["video_id"] for v in videos) == sorted(clips)
    assert all(v["status"] in ("ok", "rejected") for v in videos), [(v["video_id"], v["failure_reason"]) for v in videos]
    ok = [v["video_id"] for v in videos if v["status"] == "ok"]
    assert ok, [(v["video_id"], v["failure_reason"]) for v in videos]
    index = pq.read_table(release / "index.parquet").to_pylist()
    fps = json.loads(long_video.truth_path.read_text())["fps"]
    for row in index:
        clip = clips[row["video_id"]]
        assert clip.start - 1e-6 <= row["frame_index"] / fps <= clip.end + 1e-6
    assert {row["video_id"] for row in index} == set(ok)


def test_the_maskrcnn_segmenter_follows_its_weights(tmp_path):
    """``segmenter: maskrcnn`` runs torchvision's Mask R-CNN from the given weights file (here a
    randomly initialised one: the path is exercised, not COCO's accuracy), names a missing file,
    and an unknown segmenter is refused."""
    torch = pytest.importorskip("torch")
    torchvision = pytest.importorskip("torchvision")
    from acciturn_data.errors import MissingDataError
    from builders.clipfind.track import TrackParams, track_object

    frames = [np.full((48, 64, 3), 40 + 10 * k, np.uint8) for k in range(3)]
    with pytest.raises(MissingDataError, match="nowhere.pth: weights file not found"):
        track_object(frames, 10.0, TrackParams(segmenter="maskrcnn", maskrcnn_weights=str(tmp_path / "nowhere.pth")))
    torch.manual_seed(0)
    net = torchvision.models.detection.maskrcnn_resnet50_fpn(weights=None, weights_backbone=None, num_classes=91)
    torch.save(net.state_dict(), tmp_path / "random.pth")
    tracks = track_object(frames, 10.0, TrackParams(segmenter="maskrcnn", category="car",
                                                    maskrcnn_weights=str(tmp_path / "random.pth")))
    assert isinstance(tracks, list)
    with pytest.raises(ValueError, match="segmenter 'grabcut'"):
        track_object(frames, 10.0, TrackParams(segmenter="grabcut"))
