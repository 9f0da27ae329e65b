"""The loader decodes a crop whose JPEG frame header declares its record's size straight into an
image of that size, and every other crop through ``Image.open``: both give Pillow's pixels, and
a frame header that does not match is never decoded."""

import io

import numpy as np
import pytest
from PIL import Image

import acciturn_data
from acciturn_data.dataset import _Jpeg
from acciturn_data.errors import ReleaseError
from acciturn_data.jpeg_frame import JpegFrame, jpeg_frame
from acciturn_data.writer import FrameSample, VideoEntry, write_release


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


def test_the_frame_header_is_read_without_decoding():
    photo = _photo()
    assert jpeg_frame(_jpeg(photo)) == JpegFrame(48, 40, 3, 8, True)
    assert jpeg_frame(_jpeg(photo, progressive=True)) == JpegFrame(48, 40, 3, 8, True)
    assert jpeg_frame(_jpeg(photo.convert("L"))) == JpegFrame(48, 40, 1, 8, True)
    assert jpeg_frame(_jpeg(photo.convert("CMYK"))).components == 4
    data = _jpeg(photo)
    sof = data.index(b"\xff\xc0")
    assert jpeg_frame(data[:sof + 6]) is None  # cut inside the frame header
    assert jpeg_frame(data[:sof]) is None  # cut before it
    assert jpeg_frame(b"\x89PNG\r\n\x1a\n" + data) is None
    assert jpeg_frame(b"\xff\xd8" + b"\xff" * 1000) is None  # fill bytes only: ends, never loops
    assert jpeg_frame(b"\xff\xd8\xff\xe0\x00\x01" + data[2:]) is None  # a segment length below 2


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
    # three-component crops are decoded straight into their size, grey and CMYK ones opened by Pillow
    assert [kind is _Jpeg for kind in kinds] == [True, True, False, False, True]


def test_an_edited_frame_header_decodes_as_pillow_decodes_it(tmp_path):
    """A crop whose frame header is edited to declare another size than its scan was coded at
    (the writer then records the header's size): decoded straight into that size it gives what
    ``Image.open`` gives (libjpeg ends a short scan the same way on both paths). A header that
    disagrees with the record is refused before decoding (tests/test_reliability_hostile_releases.py)."""
    data = bytearray(_jpeg(_photo((48, 40))))
    sof = data.index(b"\xff\xc0")
    data[sof + 5:sof + 9] = (80).to_bytes(2, "big") + (64).to_bytes(2, "big")  # height 80, width 64
    assert jpeg_frame(bytes(data)) == JpegFrame(64, 80, 3, 8, True)
    root = _release(tmp_path, [bytes(data)])
    ds = acciturn_data.load(root, split=None)
    assert isinstance(ds._prepared(0).image, _Jpeg)
    want = np.asarray(_pillow(bytes(data)))
    assert want.shape == (80, 64, 3)
    for sample in (ds[0], next(iter(ds))):
        assert np.array_equal(np.asarray(sample["image"]), want)

