"""The pixel map's raster: a sparse tiled mosaic on the global grid, and its PNG writing.

Convention:
    The mosaic lives on a global north-up grid of the world frame with pixel
    (col, row) centred at world ``((col + 0.5) r, -(row + 0.5) r)``; tiles of
    ``tile x tile`` pixels are allocated when a frame first touches them, so
    memory grows with the area driven over, not with the bounding box.  The
    written files crop that grid to the written extent and store
    ``world_from_pixelmap`` (data_spec/frames.md) in ``pixelmap.json``.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Iterator

import cv2
import numpy as np

from ..core.geometry import PixelmapGrid
from ..core.io import atomic_path
from ..core.video import threads_per_clip
from .pngstream import PngStreamWriter

SOURCE_NONE = 65535


@dataclass(frozen=True)
class Owned:
    """The pixels one frame owns in a :class:`TiledMosaic`: per tile, flat indices into it."""

    keys: tuple  # tile keys (tile row, tile col)
    flats: tuple  # int32 arrays: row_in_tile * tile + col_in_tile
    tile: int

    def __len__(self) -> int:
        return int(sum(len(f) for f in self.flats))

    def grid_rc(self) -> tuple[np.ndarray, np.ndarray]:
        """Global grid (rows, cols) of every owned pixel, in order."""
        T = self.tile
        rows = np.concatenate([tr * T + f // T for (tr, _), f in zip(self.keys, self.flats)])
        cols = np.concatenate([tc * T + f % T for (_, tc), f in zip(self.keys, self.flats)])
        return rows, cols


class TiledMosaic:
    """A sparse BGR + source-index raster on the global grid of resolution ``r``.

    ``write(patch, valid, row0, col0, index)`` overwrites the pixels where ``valid``.
    """

    def __init__(self, resolution: float, tile: int = 512):
        self.resolution = float(resolution)
        self.tile = int(tile)
        self.tiles: dict[tuple[int, int], tuple[np.ndarray, np.ndarray]] = {}
        self.extent = None  # (row_min, row_max, col_min, col_max) written, inclusive
        self.frames_written = 0

    def grid_from_world(self) -> np.ndarray:
        r = self.resolution
        return np.array([[1 / r, 0.0, -0.5], [0.0, -1 / r, -0.5], [0.0, 0.0, 1.0]])

    def _tile(self, key):
        t = self.tiles.get(key)
        if t is None:
            T = self.tile
            t = (np.zeros((T, T, 3), np.uint8), np.full((T, T), SOURCE_NONE, np.uint16))
            self.tiles[key] = t
        return t

    def _blocks(self, r_lo: int, r_hi: int, c_lo: int, c_hi: int, row0: int, col0: int, create: bool):
        """Tile overlaps of grid rows [r_lo, r_hi] x cols [c_lo, c_hi] (inclusive):
        yields (tile key, tile or None, tile slices, patch slices) for a patch placed at (row0, col0)."""
        T = self.tile
        for tr in range(r_lo // T, r_hi // T + 1):
            for tc in range(c_lo // T, c_hi // T + 1):
                gr0, gr1 = max(tr * T, r_lo), min((tr + 1) * T - 1, r_hi)
                gc0, gc1 = max(tc * T, c_lo), min((tc + 1) * T - 1, c_hi)
                ts = (slice(gr0 - tr * T, gr1 - tr * T + 1), slice(gc0 - tc * T, gc1 - tc * T + 1))
                ps = (slice(gr0 - row0, gr1 - row0 + 1), slice(gc0 - col0, gc1 - col0 + 1))
                t = self._tile((tr, tc)) if create else self.tiles.get((tr, tc))
                yield (tr, tc), t, ts, ps

    def _grow(self, r_lo, r_hi, c_lo, c_hi):
        e = self.extent
        self.extent = (r_lo, r_hi, c_lo, c_hi) if e is None else (
            min(e[0], r_lo), max(e[1], r_hi), min(e[2], c_lo), max(e[3], c_hi))

    @staticmethod
    def _bbox(mask: np.ndarray, row0: int, col0: int):
        rows, cols = np.nonzero(mask.any(axis=1))[0], np.nonzero(mask.any(axis=0))[0]
        if len(rows) == 0:
            return None
        return int(row0 + rows[0]), int(row0 + rows[-1]), int(col0 + cols[0]), int(col0 + cols[-1])

    def write(self, patch: np.ndarray, valid: np.ndarray, row0: int, col0: int, index: int) -> int:
        """Write ``patch`` (h, w, 3) where ``valid`` (h, w) at grid (row0, col0); returns pixels written."""
        if index >= SOURCE_NONE:
            raise ValueError(f"frame index {index} does not fit uint16 source map")
        valid = np.ascontiguousarray(valid, dtype=bool)
        box = self._bbox(valid, row0, col0)
        if box is None:
            return 0
        n = 0
        for _, (img, src), ts, ps in self._blocks(*box, row0, col0, create=True):
            m = valid[ps]
            # OpenCV's masked copy and np.putmask are ~8x faster than boolean indexing
            cv2.copyTo(patch[ps], m.view(np.uint8), img[ts])
            np.putmask(src[ts], m, index)
            n += int(np.count_nonzero(m))
        self._grow(*box)
        self.frames_written += 1
        return n

    def claim(self, valid: np.ndarray, row0: int, col0: int, index: int) -> "Owned | None":
        """Give frame ``index`` the pixels of ``valid`` that no frame owns yet (source map only).

        Returns exactly the pixels it got (:class:`Owned`), or None.  Claiming frames from
        the newest to the oldest gives each pixel to the newest frame that sees it.
        """
        if index >= SOURCE_NONE:
            raise ValueError(f"frame index {index} does not fit uint16 source map")
        box = self._bbox(valid, row0, col0)
        if box is None:
            return None
        T = self.tile
        keys, flats = [], []
        lo_r = lo_c = 1 << 60
        hi_r = hi_c = -(1 << 60)
        for key, (img, src), ts, ps in self._blocks(*box, row0, col0, create=True):
            sub = src[ts]
            m = valid[ps] & (sub == SOURCE_NONE)
            f = np.flatnonzero(m)  # ~10x faster than a 2-D np.nonzero
            if len(f):
                w = m.shape[1]
                rr, cc = f // w, f % w
                sub[rr, cc] = index
                keys.append(key)
                flats.append(((rr + ts[0].start) * T + (cc + ts[1].start)).astype(np.int32))
                gr, gc = key[0] * T + ts[0].start, key[1] * T + ts[1].start
                lo_r, hi_r = min(lo_r, gr + int(rr[0])), max(hi_r, gr + int(rr[-1]))
                lo_c, hi_c = min(lo_c, gc + int(cc.min())), max(hi_c, gc + int(cc.max()))
        if not keys:
            return None
        self._grow(lo_r, hi_r, lo_c, hi_c)
        return Owned(tuple(keys), tuple(flats), T)

    def paint_owned(self, owned: "Owned", values: np.ndarray) -> int:
        """Write ``values`` (n, 3) uint8, one per pixel of ``owned`` in its order."""
        off = 0
        for key, flat in zip(owned.keys, owned.flats):
            img = self.tiles[key][0].reshape(-1, 3)
            img[flat] = values[off : off + len(flat)]
            off += len(flat)
        if off:
            self.frames_written += 1
        return off

    def release(self, owned: "Owned") -> None:
        """Give the pixels of ``owned`` back to no frame (a claimed frame that never arrived)."""
        for key, flat in zip(owned.keys, owned.flats):
            self.tiles[key][1].reshape(-1)[flat] = SOURCE_NONE

    def grid(self) -> PixelmapGrid:
        """The written extent as a PixelmapGrid (world_from_pixelmap of the output files)."""
        if self.extent is None:
            raise ValueError("nothing written")
        r0, r1, c0, c1 = self.extent
        r = self.resolution
        return PixelmapGrid(
            x0=float((c0 + 0.5) * r), y0=float(-(r0 + 0.5) * r), resolution=r, width=int(c1 - c0 + 1), height=int(r1 - r0 + 1)
        )

    def strips(self) -> Iterator[tuple[np.ndarray, np.ndarray]]:
        """Yield (bgr, source) horizontal strips of the written extent, top to bottom."""
        r0, r1, c0, c1 = self.extent
        T = self.tile
        width = c1 - c0 + 1
        for tr in range(r0 // T, r1 // T + 1):
            gr0, gr1 = max(tr * T, r0), min((tr + 1) * T - 1, r1)
            h = gr1 - gr0 + 1
            bgr = np.zeros((h, width, 3), np.uint8)
            src = np.full((h, width), SOURCE_NONE, np.uint16)
            for tc in range(c0 // T, c1 // T + 1):
                t = self.tiles.get((tr, tc))
                if t is None:
                    continue
                gc0, gc1 = max(tc * T, c0), min((tc + 1) * T - 1, c1)
                ts = (slice(gr0 - tr * T, gr1 - tr * T + 1), slice(gc0 - tc * T, gc1 - tc * T + 1))
                bgr[:, gc0 - c0 : gc1 - c0 + 1] = t[0][ts]
                src[:, gc0 - c0 : gc1 - c0 + 1] = t[1][ts]
            yield bgr, src

    def to_arrays(self) -> tuple[np.ndarray, np.ndarray]:
        """The whole written extent in memory (for small maps and tests)."""
        parts = list(self.strips())
        return np.concatenate([p[0] for p in parts]), np.concatenate([p[1] for p in parts])

    @property
    def nbytes(self) -> int:
        return len(self.tiles) * self.tile * self.tile * 5


def write_mosaic(mosaic: TiledMosaic, png_path, source_path, on_source=None) -> PixelmapGrid:
    """Stream the mosaic to ``pixelmap.png`` (BGR) and ``pixelmap_source.png`` (uint16), atomically;
    ``on_source(strip)`` sees each strip of the source raster as it is written, top to bottom."""

    grid = mosaic.grid()
    with atomic_path(png_path) as tmp_img, atomic_path(source_path) as tmp_src:
        with open(tmp_img, "wb") as fi, open(tmp_src, "wb") as fs:
            n = 1 if threads_per_clip() == 1 else 2
            wi = PngStreamWriter(fi, grid.width, grid.height, 3, np.uint8, threads=n)
            ws = PngStreamWriter(fs, grid.width, grid.height, 1, np.uint16, threads=n)
            for bgr, src in mosaic.strips():
                wi.write(bgr)
                ws.write(src)
                if on_source is not None:
                    on_source(src)
            wi.close()
            ws.close()
    return grid
