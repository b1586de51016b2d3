"""A streaming PNG writer: rows go to the file strip by strip.

A clip's pixel map can be long and thin (a diagonal drive); holding the whole
raster in memory to hand it to OpenCV would cost memory proportional to the
bounding box.  This writer takes horizontal strips (for example one row of
tiles at a time) and compresses them as they come, so memory is one strip.

Supports 8-bit RGB (given as BGR, OpenCV's order) and 8/16-bit grayscale.
"""

from __future__ import annotations

import struct
import zlib

import numpy as np


def _chunk(kind: bytes, data: bytes) -> bytes:
    crc = zlib.crc32(kind + data) & 0xFFFFFFFF
    return struct.pack(">I", len(data)) + kind + data + struct.pack(">I", crc)


class PngStreamWriter:
    """Write a PNG of ``width x height`` from strips given top to bottom.

    >>> import io, cv2
    >>> buf = io.BytesIO()
    >>> w = PngStreamWriter(buf, 4, 3, channels=1, dtype=np.uint16)
    >>> w.write(np.array([[0, 1, 2, 3]], np.uint16)); w.write(np.full((2, 4), 65535, np.uint16)); w.close()
    >>> cv2.imdecode(np.frombuffer(buf.getvalue(), np.uint8), cv2.IMREAD_UNCHANGED)[0].tolist()
    [0, 1, 2, 3]
    """

    def __init__(self, fileobj, width: int, height: int, channels: int = 3, dtype=np.uint8, level: int = 1):
        if channels not in (1, 3):
            raise ValueError("channels must be 1 (gray) or 3 (BGR)")
        self.f = fileobj
        self.width, self.height, self.channels = int(width), int(height), channels
        self.dtype = np.dtype(dtype)
        if self.dtype not in (np.uint8, np.uint16):
            raise ValueError("dtype must be uint8 or uint16")
        depth = 8 if self.dtype == np.uint8 else 16
        color_type = 2 if channels == 3 else 0
        self.rows_written = 0
        self._z = zlib.compressobj(level)
        self.f.write(b"\x89PNG\r\n\x1a\n")
        self.f.write(_chunk(b"IHDR", struct.pack(">IIBBBBB", self.width, self.height, depth, color_type, 0, 0, 0)))

    def write(self, strip: np.ndarray) -> None:
        strip = np.asarray(strip)
        if strip.dtype != self.dtype:
            raise ValueError(f"strip dtype {strip.dtype} != {self.dtype}")
        if strip.shape[1] != self.width or (self.channels == 3 and strip.shape[2:] != (3,)):
            raise ValueError(f"strip shape {strip.shape} does not fit width {self.width} x {self.channels}")
        n = strip.shape[0]
        if self.rows_written + n > self.height:
            raise ValueError("more rows than the image height")
        if self.channels == 3:
            strip = strip[..., ::-1]  # BGR -> RGB
        if self.dtype == np.uint16:
            strip = strip.astype(">u2")
        raw = np.ascontiguousarray(strip).view(np.uint8).reshape(n, -1)
        rows = np.empty((n, raw.shape[1] + 1), np.uint8)
        rows[:, 0] = 0  # filter type None
        rows[:, 1:] = raw
        data = self._z.compress(rows.tobytes())
        if data:
            self.f.write(_chunk(b"IDAT", data))
        self.rows_written += n

    def close(self) -> None:
        if self.rows_written != self.height:
            raise ValueError(f"wrote {self.rows_written} of {self.height} rows")
        self.f.write(_chunk(b"IDAT", self._z.flush()))
        self.f.write(_chunk(b"IEND", b""))
