"""H.264 video out (PyAV ``libx264``, yuv420p, ``.mov``), OpenCV ``mp4v`` as the fallback.

x264 runs with a fixed thread count and without its macroblock tree (``mbtree=0``), so the
same frames give the same bytes on every run on one machine: with the tree on, x264's
AVX-512 code (PyAV's wheels, on a CPU that has it) gave different pictures (mean 1 grey
level) for the same frames from one encode to the next in the same process, enough to
move a small test clip's calibration across its key-frame threshold.  Other CPUs' code
paths may still give other bytes.  OpenCV's ``VideoCapture`` reads the result back with
the right frame count and frame rate.
"""

from __future__ import annotations

import os

import av
import cv2
import numpy as np

from ..core.errors import BddmapError

X264_THREADS = 4
#: x264's own parameters: no macroblock tree (see the module docstring).  Recorded in the truth's
#: ``synth.json`` (``video.x264_params``), so that a clip encoded otherwise is known (``is_current``)
X264_PARAMS = "mbtree=0"


def libx264_available() -> bool:
    return "libx264" in av.codecs_available


class VideoWriter:
    """Write BGR uint8 frames of one size at ``fps`` to ``path`` (use as a context manager)."""

    def __init__(self, path: str | os.PathLike, width: int, height: int, fps: int, encoder: str = "auto", preset: str = "veryfast", crf: int = 23):
        self.path = str(path)
        self.size = (int(width), int(height))
        if encoder == "auto":
            encoder = "libx264" if libx264_available() else "mp4v"
        self.encoder = encoder
        self.frames = 0
        if encoder == "libx264":
            if not libx264_available():
                raise BddmapError("libx264 is not available in PyAV; use encoder 'mp4v'")
            self._container = av.open(self.path, mode="w", format="mov")
            st = self._container.add_stream("libx264", rate=fps)
            st.width, st.height = self.size
            st.pix_fmt = "yuv420p"
            st.options = {"preset": preset, "crf": str(int(crf)), "x264-params": X264_PARAMS}
            st.codec_context.thread_count = X264_THREADS
            self._stream = st
        elif encoder == "mp4v":
            self._cv = cv2.VideoWriter(self.path, cv2.VideoWriter_fourcc(*"mp4v"), float(fps), self.size)
            if not self._cv.isOpened():
                raise BddmapError("OpenCV could not open an mp4v writer", self.path)
        else:
            raise BddmapError(f"unknown encoder {encoder!r}")

    def write(self, bgr: np.ndarray) -> None:
        if bgr.shape[1::-1] != self.size:
            raise ValueError(f"frame size {bgr.shape[1::-1]} != video size {self.size}")
        if self.encoder == "libx264":
            yuv = cv2.cvtColor(bgr, cv2.COLOR_BGR2YUV_I420)
            frame = av.VideoFrame.from_ndarray(yuv, format="yuv420p")
            frame.pts = self.frames
            for pkt in self._stream.encode(frame):
                self._container.mux(pkt)
        else:
            self._cv.write(bgr)
        self.frames += 1

    def close(self) -> None:
        if self.encoder == "libx264":
            if self._container is not None:
                for pkt in self._stream.encode():
                    self._container.mux(pkt)
                self._container.close()
                self._container = None
        else:
            self._cv.release()

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()
        return False
