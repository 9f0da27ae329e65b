"""The loader decodes a crop whose JPEG frame header declares its record's size straight into an
image of that size, and every other crop through ``Image.open``: both give Pillow's pixels, and
a frame header that does not match is never decoded."""

import io

import numpy as np
import pytest
from PIL import Image, ImageFile

import acciturn_data
from acciturn_data.dataset import _Jpeg
from acciturn_data.errors import ReleaseError
from acciturn_data.jpeg_frame import JpegFrame, jpeg_frame
from acciturn_data.testing import make_release
from acciturn_data.verify import verify_release
from acciturn_data.writer import FrameSample, VideoEntry, write_release
from test_reliability_hostile_releases import _first, _repack  # the hostile-release tools (index and manifest re-sealed)


def _photo(size=(48, 40), seed=0):
    rng = np.random.default_rng(seed)
    base = rng.integers(0, 255, (size[1] // 8 + 1, size[0] // 8 + 1, 3), dtype=np.uint8)
    return Image.fromarray(np.kron(base, np.ones((8, 8, 1), np.uint8))[: size[1], : size[0]])


def _jpeg(image, **save):
    out = io.BytesIO()
    image.save(out, "JPEG", **save)
    return out.getvalue()


def _pillow(data):
    image = Image.open(io.BytesIO(data))
    image.load()
    return image.convert("RGB") if image.mode != "RGB" else image


def _segment(marker, body):
    return b"\xff" + bytes([marker]) + (len(body) + 2).to_bytes(2, "big") + body


def _after_soi(data, extra):
    return data[:2] + extra + data[2:]


def test_the_frame_header_of_a_plain_stream_is_read_without_decoding():
    photo = _photo()
    assert jpeg_frame(_jpeg(photo)) == JpegFrame(48, 40, 3, 8)
    assert jpeg_frame(_jpeg(photo, progressive=True)) == JpegFrame(48, 40, 3, 8)
    assert jpeg_frame(_jpeg(photo.convert("L"))) == JpegFrame(48, 40, 1, 8)
    assert jpeg_frame(_jpeg(photo, optimize=True, restart_marker_blocks=2)) == JpegFrame(48, 40, 3, 8)  # DRI
    data = _jpeg(photo)
    assert jpeg_frame(_after_soi(data, _segment(0xFE, b"a comment"))) == JpegFrame(48, 40, 3, 8)
    assert jpeg_frame(_after_soi(data, b"\xff\xff")) == JpegFrame(48, 40, 3, 8)  # fill bytes
    # not plain: left to Image.open
    assert jpeg_frame(_jpeg(photo.convert("CMYK"))) is None  # an Adobe APP14 segment
    exif = Image.Exif()
    exif[0x010F] = "camera"
    assert jpeg_frame(_jpeg(photo, exif=exif.tobytes())) is None
    assert jpeg_frame(_after_soi(data, b"\xff\x01")) is None  # TEM
    assert jpeg_frame(_after_soi(data, _segment(0xE0, b"JFIF\x00"))) is None  # a JFIF header cut short
    assert jpeg_frame(_after_soi(data, _segment(0xE2, b"ICC_PROFILE\x00\x01"))) is None
    sof = data.index(b"\xff\xc0")
    assert jpeg_frame(data[:sof] + data[sof:data.index(b"\xff\xc4", sof)] * 2 + data[data.index(b"\xff\xc4", sof):]) is None  # two frames
    assert jpeg_frame(data[:sof + 6]) is None  # cut inside the frame header
    assert jpeg_frame(data[:sof]) is None  # cut before it
    assert jpeg_frame(data[:sof] + b"\x00" + data[sof:]) is None  # a stray byte between segments
    assert jpeg_frame(b"\x89PNG\r\n\x1a\n" + data) is None
    assert jpeg_frame(b"\xff\xd8" + b"\xff" * 1000) is None  # fill bytes only: ends, never loops
    assert jpeg_frame(_after_soi(data, b"\xff\xe0\x00\x01")) is None  # a segment length below 2


def test_mutated_streams_give_a_frame_or_none_and_the_same_verdict_on_both_paths():
    """Random byte edits of a crop: the reader returns a frame or None, never raises; and a crop
    it passes decodes straight into its size exactly when ``Image.open(...).load()`` decodes it,
    to the same pixels."""
    rng = np.random.default_rng(0)
    data = _jpeg(_photo())
    decided = 0
    for _ in range(3000):
        mutated = bytearray(data)
        for at in rng.integers(0, 700, rng.integers(1, 4)):
            mutated[at] = rng.integers(0, 256)
        mutated = bytes(mutated)
        frame = jpeg_frame(mutated)
        assert frame is None or isinstance(frame, JpegFrame)
        if frame is None or frame.components != 3 or frame.precision != 8 or frame.width * frame.height > 1 << 20:
            continue
        try:
            want = np.asarray(_pillow(mutated))
        except (OSError, SyntaxError, ValueError):
            want = None
        try:
            got = np.asarray(Image.frombytes("RGB", (frame.width, frame.height), mutated, "jpeg", "RGB", ""))
        except (OSError, ValueError):
            got = None
        assert (got is None) == (want is None)
        assert got is None or np.array_equal(got, want)
        decided += 1
    assert decided > 500


def _release(tmp_path, crops):
    frames = [FrameSample(frame_index=k, jpeg=jpeg, R_sfm=np.eye(3)) for k, jpeg in enumerate(crops)]
    entry = VideoEntry(video_id="clip0000", split="train", category="car", frames=frames, source_url="synthetic://x",
                       license="CC0-1.0", num_source_frames=len(frames), sfm_registered=len(frames),
                       sfm_num_points3d=10, sfm_mean_reproj_error_px=0.5)
    return write_release(tmp_path / "release", [entry], name="jpeg-kinds", version="0.0.1", build_config={},
                         license="CC0-1.0")


def test_every_kind_of_jpeg_crop_gives_pillows_pixels(tmp_path):
    photo = _photo()
    crops = [_jpeg(photo, quality=90), _jpeg(photo, progressive=True), _jpeg(photo.convert("L")),
             _jpeg(photo.convert("CMYK")), _jpeg(photo, subsampling=0, quality=70)]
    root = _release(tmp_path, crops)
    for ahead in (True, False):
        ds = acciturn_data.load(root, split=None, read_ahead=ahead)
        streamed = list(ds)
        for k, crop in enumerate(crops):
            want = np.asarray(_pillow(crop))
            for sample in (ds[k], streamed[k]):
                assert sample["image"].mode == "RGB" and np.array_equal(np.asarray(sample["image"]), want), k
    kinds = [type(ds._prepared(k).image) for k in range(len(crops))]
    # three-component plain crops are decoded straight into their size, grey and CMYK ones opened by Pillow
    assert [kind is _Jpeg for kind in kinds] == [True, True, False, False, True]


def test_a_crop_image_open_refuses_is_refused_as_verify_refuses_it(tmp_path):
    """Streams libjpeg would decode but Image.open (and so ``acciturn verify``) refuses: the
    loader refuses them too."""
    edits = {"tem": lambda j: _after_soi(j, b"\xff\x01"),
             "short-jfif": lambda j: _after_soi(j, _segment(0xE0, b"JFIF\x00"))}
    for name, edit in edits.items():
        root = make_release(tmp_path / name, videos=1, frames=2, seed=0)
        row = _first(root)
        with open(root / row["shard"], "rb") as f:
            f.seek(row["jpg_offset"])
            crop = edit(f.read(row["jpg_size"]))
        with pytest.raises(Exception):
            Image.open(io.BytesIO(crop), formats=("JPEG",))
        _repack(root, row["shard"], {f"{row['key']}.jpg": crop})
        assert any(row["key"] in problem for problem in verify_release(root)), name
        ds = acciturn_data.load(root, split=None)
        with pytest.raises(ReleaseError, match=f"member {row['key']}.jpg"):
            ds[ds.position(row["key"])]


def test_while_pillow_loads_truncated_images_every_crop_goes_to_image_open(tmp_path, monkeypatch):
    root = _release(tmp_path, [_jpeg(_photo())])
    ds = acciturn_data.load(root, split=None)
    assert isinstance(ds._prepared(0).image, _Jpeg)
    monkeypatch.setattr(ImageFile, "LOAD_TRUNCATED_IMAGES", True)
    assert not isinstance(ds._prepared(0).image, _Jpeg)


def test_an_edited_frame_header_decodes_as_pillow_decodes_it(tmp_path):
    """A crop whose frame header is edited to declare another size than its scan was coded at
    (the writer then records the header's size): decoded straight into that size it gives what
    ``Image.open`` gives (libjpeg ends a short scan the same way on both paths). A header that
    disagrees with the record is refused before decoding (tests/test_reliability_hostile_releases.py)."""
    data = bytearray(_jpeg(_photo((48, 40))))
    sof = data.index(b"\xff\xc0")
    data[sof + 5:sof + 9] = (80).to_bytes(2, "big") + (64).to_bytes(2, "big")  # height 80, width 64
    assert jpeg_frame(bytes(data)) == JpegFrame(64, 80, 3, 8)
    root = _release(tmp_path, [bytes(data)])
    ds = acciturn_data.load(root, split=None)
    assert isinstance(ds._prepared(0).image, _Jpeg)
    want = np.asarray(_pillow(bytes(data)))
    assert want.shape == (80, 64, 3)
    for sample in (ds[0], next(iter(ds))):
        assert np.array_equal(np.asarray(sample["image"]), want)

