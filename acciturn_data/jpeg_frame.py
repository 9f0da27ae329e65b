"""The frame header of a plain JPEG stream, read without decoding: what a sample's crop must
declare before the loader decodes it straight into an image of its record's size.

Pillow's ``Image.open`` parses a JPEG's header in Python (quantisation and Huffman tables, APP
segments): about 45 µs of a 224-pixel crop's ~500 µs. A loader that knows each crop's size from
its record only needs the frame header (SOF) to check the stream against it, then hands the bytes
to Pillow's libjpeg decoder (``Image.frombytes(mode, size, data, "jpeg", ...)``), which runs
without the GIL.

Only *plain* streams are read here, the kind Pillow and libjpeg write: up to the first scan,
nothing but a JFIF APP0 segment, quantisation and Huffman tables, a restart interval, comments
and exactly one baseline, extended or progressive (Huffman-coded) frame header. Any other
segment (EXIF, ICC, Adobe and other APP segments, TEM, reserved markers, a second frame, a short
JFIF header) gives None, and the loader leaves such a crop to ``Image.open``, which accepts and
refuses it as it always did (and as ``acciturn verify`` does).
"""

from __future__ import annotations

from typing import NamedTuple, Optional

__all__ = ["JpegFrame", "jpeg_frame"]

_SOI = b"\xff\xd8"
_SOF = frozenset((0xC0, 0xC1, 0xC2))  # baseline, extended sequential, progressive; Huffman coded
_APP0, _DHT, _DQT, _DRI, _COM, _SOS = 0xE0, 0xC4, 0xDB, 0xDD, 0xFE, 0xDA
_TABLES = frozenset((_DHT, _DQT, _DRI, _COM))
_JFIF = b"JFIF\x00"
_JFIF_HEADER = 14  # identifier, version, units, densities, thumbnail size: the bytes Pillow reads


class JpegFrame(NamedTuple):
    """A plain JPEG stream's frame header: ``width``, ``height`` (pixels), ``components`` (1 grey,
    3 YCbCr or RGB, 4 CMYK) and ``precision`` (bits per sample)."""

    width: int
    height: int
    components: int
    precision: int


def jpeg_frame(data: "bytes | memoryview") -> Optional[JpegFrame]:
    """The frame header of the plain JPEG stream ``data`` (see the module docstring), read up
    to its first scan (SOS); None when ``data`` is not such a stream or a segment runs past its
    end. Each step moves forward by at least one byte (a fill byte), so any input ends."""
    if bytes(data[:2]) != _SOI:
        return None
    n, pos = len(data), 2
    frame: Optional[JpegFrame] = None
    while pos + 4 <= n:
        if data[pos] != 0xFF:
            return None
        marker = data[pos + 1]
        if marker == 0xFF:  # fill byte
            pos += 1
            continue
        length = (data[pos + 2] << 8) | data[pos + 3]
        if length < 2 or pos + 2 + length > n:
            return None
        body = pos + 4
        if marker == _SOS:
            return frame
        if marker in _SOF:
            if frame is not None or length < 8:
                return None
            frame = JpegFrame(width=(data[body + 3] << 8) | data[body + 4], height=(data[body + 1] << 8) | data[body + 2],
                              components=data[body + 5], precision=data[body])
        elif marker == _APP0:
            if bytes(data[body:body + len(_JFIF)]) != _JFIF or length - 2 < _JFIF_HEADER:
                return None
        elif marker not in _TABLES:
            return None
        pos += 2 + length
    return None
