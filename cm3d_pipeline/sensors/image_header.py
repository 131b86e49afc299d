"""The pixel size of a compressed JPEG or PNG image from its header, without decoding it; and
whether the file ends as a whole image does (a cut-off copy does not).

Backends that never look at pixels (the oracle detector, box masks) need only the image size;
reading it from the header costs microseconds where a 1600x900 JPEG decode costs ~15 ms.
"""

from __future__ import annotations

import struct

PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"
# Start-of-frame markers: baseline, extended, progressive, lossless (not DHT C4, JPG C8, DAC CC).
JPEG_SOF = frozenset({0xC0, 0xC1, 0xC2, 0xC3, 0xC5, 0xC6, 0xC7, 0xC9, 0xCA, 0xCB, 0xCD, 0xCE, 0xCF})
JPEG_STANDALONE = frozenset({0x01, *range(0xD0, 0xD8)})  # TEM, RSTn: markers without a length


def image_size(data: bytes) -> tuple[int, int] | None:
    """(width, height) in the header of a JPEG or PNG, or None when the header cannot be read."""
    if data[:8] == PNG_SIGNATURE:
        return _png_size(data)
    if data[:2] == b"\xff\xd8":
        return _jpeg_size(data)
    return None


def _png_size(data: bytes) -> tuple[int, int] | None:
    if len(data) < 24 or data[12:16] != b"IHDR":
        return None
    width, height = struct.unpack(">II", data[16:24])
    return (int(width), int(height)) if width and height else None


def _jpeg_size(data: bytes) -> tuple[int, int] | None:
    """Walk the marker segments to the first start-of-frame, which holds height and width."""
    pos = 2
    while pos + 4 <= len(data):
        if data[pos] != 0xFF:
            return None
        marker = data[pos + 1]
        if marker == 0xFF:  # fill byte
            pos += 1
            continue
        if marker in JPEG_STANDALONE:
            pos += 2
            continue
        if marker in (0xD9, 0xDA):  # end of image / start of scan before any frame header
            return None
        (length,) = struct.unpack(">H", data[pos + 2:pos + 4])
        if marker in JPEG_SOF:
            if pos + 9 > len(data) or length < 7:
                return None
            height, width = struct.unpack(">HH", data[pos + 5:pos + 9])
            return (int(width), int(height)) if width and height else None
        pos += 2 + length
    return None


def has_end_marker(data: bytes) -> bool:
    """Whether a JPEG ends with its end-of-image marker (zero padding after it allowed) or a PNG with
    its IEND chunk: a file cut off in a copy does not, and decoders refuse it."""
    if data[:8] == PNG_SIGNATURE:
        return data[-8:-4] == b"IEND"
    if data[:2] == b"\xff\xd8":
        return data[-1024:].rstrip(b"\x00")[-2:] == b"\xff\xd9"  # the tail only: no copy of the image
    return False
