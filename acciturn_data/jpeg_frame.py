"""The frame header of a JPEG stream, read without decoding: what a sample's crop must declare
before the loader decodes it straight into an image of its record's size.

Pillow's ``Image.open`` parses a JPEG's header in Python (quantisation and Huffman tables, APP
segments): about 45 µs of a 224-pixel crop's ~500 µs. A loader that knows each crop's size from
its record only needs the frame header (SOF) to check the stream against it, then hands the bytes
to Pillow's libjpeg decoder (``Image.frombytes(mode, size, data, "jpeg", ...)``), which runs
without the GIL. Anything this reader does not recognise is left to ``Image.open``.
"""

from __future__ import annotations

from typing import NamedTuple, Optional

__all__ = ["JpegFrame", "jpeg_frame"]

_SOI = b"\xff\xd8"
# start-of-frame markers: baseline, extended sequential, progressive (Huffman coded)
_SOF_HUFFMAN = frozenset((0xC0, 0xC1, 0xC2))
# every other SOF kind (lossless, hierarchical, arithmetic coded)
_SOF_OTHER = frozenset((0xC3, 0xC5, 0xC6, 0xC7, 0xC9, 0xCA, 0xCB, 0xCD, 0xCE, 0xCF))
_NO_LENGTH = frozenset((0x01, *range(0xD0, 0xD8)))  # TEM, RST0-7: markers without a segment
_SOS, _EOI = 0xDA, 0xD9


class JpegFrame(NamedTuple):
    """A JPEG's first frame header: ``width``, ``height`` (pixels), ``components`` (1 grey, 3
    YCbCr or RGB, 4 CMYK), ``precision`` (bits per sample) and whether it is Huffman coded
    (``huffman``: baseline, extended or progressive; False for lossless, hierarchical or
    arithmetic-coded frames)."""

    width: int
    height: int
    components: int
    precision: int
    huffman: bool


def jpeg_frame(data: "bytes | memoryview") -> Optional[JpegFrame]:
    """The first frame header of the JPEG stream ``data``, or None when ``data`` does not start
    with SOI, a segment runs past its end, or a scan starts before any frame header. Reads
    marker segments only (each step moves forward by at least two bytes)."""
    if bytes(data[:2]) != _SOI:
        return None
    n, pos = len(data), 2
    while pos + 4 <= n:
        if data[pos] != 0xFF:
            return None
        marker = data[pos + 1]
        if marker == 0xFF:  # fill byte
            pos += 1
            continue
        if marker in _NO_LENGTH:
            pos += 2
            continue
        if marker in (_SOS, _EOI):
            return None
        length = (data[pos + 2] << 8) | data[pos + 3]
        if length < 2 or pos + 2 + length > n:
            return None
        if marker in _SOF_HUFFMAN or marker in _SOF_OTHER:
            if length < 8:
                return None
            p = pos + 4
            return JpegFrame(width=(data[p + 3] << 8) | data[p + 4], height=(data[p + 1] << 8) | data[p + 2],
                             components=data[p + 5], precision=data[p], huffman=marker in _SOF_HUFFMAN)
        pos += 2 + length
    return None
