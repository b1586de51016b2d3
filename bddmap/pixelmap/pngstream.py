"""A streaming PNG writer: rows go to the file strip by strip.

A clip's pixel map can be long and thin (a diagonal drive); holding the whole
raster in memory to hand it to OpenCV would cost memory proportional to the
bounding box.  This writer takes horizontal strips (for example one row of
tiles at a time) and compresses them as they come, so memory is one strip.

Supports 8-bit RGB (given as BGR, OpenCV's order) and 8/16-bit grayscale.

With ``threads > 1`` the strips are deflated in parallel, as pigz does: each strip
is an independent raw-deflate segment ended by a sync flush (byte-aligned, not
final), the segments are written in order inside one zlib stream (header, the
segments, an empty final block, the Adler-32 of all rows), which is a valid PNG
``IDAT`` stream; zlib releases the GIL while it compresses.
"""

from __future__ import annotations

import struct
import zlib
from collections import deque
from concurrent.futures import ThreadPoolExecutor

import cv2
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

    def __init__(self, fileobj, width: int, height: int, channels: int = 3, dtype=np.uint8, level: int = 1,
                 threads: int = 1):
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
        self.level = int(level)
        self.threads = max(1, int(threads))
        if self.threads == 1:
            self._z = zlib.compressobj(level)
        else:
            self._pool = ThreadPoolExecutor(self.threads)
            self._pending: deque = deque()
            self._adler = 1
            self._started = False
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
        rows = np.empty((n, self.width * self.channels * self.dtype.itemsize + 1), np.uint8)
        rows[:, 0] = 0  # filter type None
        body = rows[:, 1:]
        if self.channels == 3:  # BGR -> RGB, straight into the row buffer (OpenCV: ~7x numpy's strided copy)
            view = body.reshape(n, self.width, 3)
            if n:
                out = cv2.cvtColor(np.ascontiguousarray(strip), cv2.COLOR_BGR2RGB, dst=view)
                if not np.may_share_memory(out, view):  # never seen, but a copy is what it would take
                    view[:] = out
        elif self.dtype == np.uint16:  # PNG is big-endian
            body.view(">u2")[:] = strip
        else:
            body[:] = strip
        self.rows_written += n
        if self.threads == 1:
            data = self._z.compress(rows)
            if data:
                self.f.write(_chunk(b"IDAT", data))
            return
        self._adler = zlib.adler32(rows, self._adler)
        self._pending.append(self._pool.submit(_deflate_segment, rows, self.level))
        while len(self._pending) > self.threads:  # bounded memory: at most `threads` strips in flight
            self._write_idat(self._pending.popleft().result())

    def _write_idat(self, data: bytes) -> None:
        if not self._started:
            data = b"\x78\x01" + data  # zlib header: deflate, 32 K window, no dictionary
            self._started = True
        if data:
            self.f.write(_chunk(b"IDAT", data))

    def close(self) -> None:
        if self.rows_written != self.height:
            raise ValueError(f"wrote {self.rows_written} of {self.height} rows")
        if self.threads == 1:
            self.f.write(_chunk(b"IDAT", self._z.flush()))
        else:
            while self._pending:
                self._write_idat(self._pending.popleft().result())
            self._pool.shutdown()
            end = zlib.compressobj(self.level, zlib.DEFLATED, -15).flush(zlib.Z_FINISH)  # an empty final block
            self._write_idat(end + struct.pack(">I", self._adler & 0xFFFFFFFF))
        self.f.write(_chunk(b"IEND", b""))


def _deflate_segment(rows: np.ndarray, level: int) -> bytes:
    """Raw deflate of ``rows`` ending on a byte boundary with a non-final block (sync flush)."""
    z = zlib.compressobj(level, zlib.DEFLATED, -15)
    return z.compress(rows) + z.flush(zlib.Z_SYNC_FLUSH)
