"""Per-frame ground evidence for the elements stage, accumulated over a clip in the world frame.

Per used frame (``bddmap.elements.stage``): the near ground is projected onto a north-up
world patch at ``det_resolution`` (0.05 m) with the pixel-map engine
(``bddmap.pixelmap.ipm.ipm_footprint`` / ``warp_frame``: the same homography, so the
evidence lies exactly on ``pixelmap.png``), and three things are measured per pixel:

* **paint**: a white top-hat -- the 3x3-smoothed grey minus its morphological
  opening with a square of ``paint_max_width`` (0.7 m) -- above
  ``max(paint_contrast, paint_contrast_rel * background)``.  Bright marks narrower
  than the square (lane lines 0.1-0.25 m, zebra stripes 0.4-0.6 m) pass; the
  relative term keeps the test fair in shadows.
* **yellow**: paint whose red minus blue exceeds ``yellow_rb``.
* **grey**: the plain grey level (its mean across a line tells a double line from a
  single one);
* **background**: an opening with a wider square (``ground_width``, 1.2 m: far lines
  look wide) -- the ground with its paint removed -- and the chroma
  ``max(|B - G|, |R - G|)`` of the smoothed frame; the road surface is classified from their means
  at the end of the clip (``bddmap.elements.road.road_mask``).

The patch is pooled by ``acc_resolution / det_resolution`` (2) into the cells of an
:class:`EvidenceGrid` (0.1 m): a cell *visited* by a frame (inside the projected
footprint, away from its border) gets +1 visit, +1 paint vote when any of its
pixels is paint, and the mean background / chroma.  Visits and votes are counted a
second time for the cells the frame saw at most ``paint_range`` (12 m) ahead: the paint
test uses those near views where at least ``min_visits`` frames gave one (the pixel map
shows each point as the newest, nearest view saw it, and a near view is sharper and
bent less by an error of the pose or the pitch), and every view elsewhere.

Convention: the grids are the pixel-map engine's global north-up grids
(``bddmap.pixelmap.mosaic.TiledMosaic.grid_from_world``): cell (col, row) of resolution r
is centred at world ``((col + 0.5) r, -(row + 0.5) r)``; a cell of the 0.1 m grid
covers exactly the 2 x 2 pixels (2 col, 2 row) .. (2 col + 1, 2 row + 1) of the 0.05 m grid.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from ..core.geometry import PixelmapGrid
from ..pixelmap.ipm import IpmFootprint, warp_frame

#: Channels of the accumulator: (name, dtype); sums are float32, counts uint16 (saturating).
CHANNELS = (("visits", np.uint16), ("paint", np.uint16), ("yellow", np.uint16), ("bg", np.float32), ("chroma", np.float32),
            ("gray", np.float32), ("near_visits", np.uint16), ("near_paint", np.uint16), ("near_yellow", np.uint16))
#: counts of every view and of the near views (``near_*``)
_COUNTS = ("visits", "paint", "yellow", "near_visits", "near_paint", "near_yellow")


def grid_from_world(resolution: float) -> np.ndarray:
    """The global north-up grid of ``resolution`` (same convention as ``TiledMosaic``)."""
    r = float(resolution)
    return np.array([[1 / r, 0.0, -0.5], [0.0, -1 / r, -0.5], [0.0, 0.0, 1.0]])


@dataclass(frozen=True)
class FrameEvidence:
    """One frame's evidence on the accumulator grid, cells (row0.., col0..) of shape (h, w)."""

    row0: int
    col0: int
    visit: np.ndarray  # (h, w) bool: the frame saw the cell
    paint: np.ndarray  # (h, w) bool
    yellow: np.ndarray  # (h, w) bool
    bg: np.ndarray  # (h, w) float32 mean grey of the paint-free ground
    chroma: np.ndarray  # (h, w) float32 mean chroma of the smoothed frame
    gray: np.ndarray  # (h, w) float32 grey of the frame (not smoothed: resolves double lines)
    near: np.ndarray | None = None  # (h, w) bool: seen at most paint_range ahead (None: every visited cell)


def _near(shape, row0: int, col0: int, resolution: float, pose, reach: float) -> np.ndarray:
    """(h, w) bool: the cells (global grid, ``grid_from_world``) whose centre lies at most ``reach``
    ahead of the ego pose (x, y, yaw) along its heading."""
    h, w = shape
    x = (col0 + np.arange(w) + 0.5) * resolution - float(pose[0])
    y = -(row0 + np.arange(h) + 0.5) * resolution - float(pose[1])
    c, s = np.cos(float(pose[2])), np.sin(float(pose[2]))
    return (x[None, :] * c + y[:, None] * s) <= reach


def detect_frame(frame: np.ndarray, pose, fp: IpmFootprint, cfg) -> FrameEvidence | None:
    """Paint / yellow / background evidence of one BGR frame at ``pose`` (x, y, yaw).

    ``fp`` is the clip's IPM footprint; ``cfg`` an ``ElementsConfig``.  Returns None when
    the frame sees nothing.
    """
    f = int(round(cfg.acc_resolution / cfg.det_resolution))
    patch, valid, r0, c0 = warp_frame(frame, pose, fp, grid_from_world(cfg.det_resolution))
    # align the patch to whole accumulator cells
    pt, pl = r0 % f, c0 % f
    h, w = valid.shape
    pb, pr = (-(h + pt)) % f, (-(w + pl)) % f
    if pt or pl or pb or pr:
        patch = cv2.copyMakeBorder(patch, pt, pb, pl, pr, cv2.BORDER_REPLICATE)
        valid = np.pad(valid, ((pt, pb), (pl, pr)))
    r0, c0 = r0 - pt, c0 - pl
    k = max(3, int(round(cfg.paint_max_width / cfg.det_resolution)) | 1)
    valid8 = valid.view(np.uint8)
    valid_e = cv2.erode(valid8, cv2.getStructuringElement(cv2.MORPH_RECT, (k, k)))
    if not valid_e.any():
        return None
    sm = cv2.blur(patch, (3, 3))
    gray = cv2.cvtColor(sm, cv2.COLOR_BGR2GRAY)
    opened = cv2.morphologyEx(gray, cv2.MORPH_OPEN, cv2.getStructuringElement(cv2.MORPH_RECT, (k, k)))
    top = cv2.subtract(gray, opened)
    # the paint-free ground for the road surface: a wider opening (far lines look wide)
    kb = max(k, int(round(cfg.ground_width / cfg.det_resolution)) | 1)
    bg = cv2.morphologyEx(opened, cv2.MORPH_OPEN, cv2.getStructuringElement(cv2.MORPH_RECT, (kb, kb))) if kb > k else opened
    thr = np.maximum(np.float32(cfg.paint_contrast), opened.astype(np.float32) * np.float32(cfg.paint_contrast_rel))
    paint = (top > thr) & (valid_e > 0)
    b, g, r = cv2.split(sm)
    rb = cv2.subtract(r, b)
    yellow = paint & (rb > cfg.yellow_rb)
    chroma = cv2.max(cv2.absdiff(b, g), cv2.absdiff(r, g))
    raw = cv2.cvtColor(patch, cv2.COLOR_BGR2GRAY)
    if f == 1:
        visit = valid_e > 0
        return FrameEvidence(r0, c0, visit, paint, yellow, bg.astype(np.float32), chroma.astype(np.float32),
                             raw.astype(np.float32), _near(visit.shape, r0, c0, cfg.acc_resolution, pose, cfg.paint_range))
    H, W = valid_e.shape
    sh = (H // f, f, W // f, f)
    visit = valid_e.reshape(sh).min(axis=(1, 3)) > 0
    return FrameEvidence(
        row0=r0 // f,
        col0=c0 // f,
        visit=visit,
        paint=paint.reshape(sh).any(axis=(1, 3)) & visit,
        yellow=yellow.reshape(sh).any(axis=(1, 3)) & visit,
        bg=cv2.resize(bg, (W // f, H // f), interpolation=cv2.INTER_AREA).astype(np.float32),
        chroma=cv2.resize(chroma, (W // f, H // f), interpolation=cv2.INTER_AREA).astype(np.float32),
        gray=cv2.resize(raw, (W // f, H // f), interpolation=cv2.INTER_AREA).astype(np.float32),
        near=_near(visit.shape, r0 // f, c0 // f, cfg.acc_resolution, pose, cfg.paint_range),
    )


class EvidenceGrid:
    """Tiled world accumulator (``tile`` x ``tile`` cells of ``resolution`` m): memory grows
    with the area seen, not with its bounding box.  Counts saturate at 65535."""

    def __init__(self, resolution: float = 0.1, tile: int = 128):
        self.resolution = float(resolution)
        self.tile = int(tile)
        self.tiles: dict[tuple[int, int], dict[str, np.ndarray]] = {}
        self.extent = None  # (row_min, row_max, col_min, col_max), inclusive
        self.frames = 0

    def _get(self, key):
        t = self.tiles.get(key)
        if t is None:
            T = self.tile
            t = {name: np.zeros((T, T), dt) for name, dt in CHANNELS}
            self.tiles[key] = t
        return t

    def add(self, ev: FrameEvidence) -> None:
        rows = np.nonzero(ev.visit.any(axis=1))[0]
        cols = np.nonzero(ev.visit.any(axis=0))[0]
        if len(rows) == 0:
            return
        T = self.tile
        r_lo, r_hi = ev.row0 + int(rows[0]), ev.row0 + int(rows[-1])
        c_lo, c_hi = ev.col0 + int(cols[0]), ev.col0 + int(cols[-1])
        near = ev.visit if ev.near is None else ev.visit & ev.near
        src = {"visits": ev.visit, "paint": ev.paint, "yellow": ev.yellow, "bg": ev.bg, "chroma": ev.chroma, "gray": ev.gray,
               "near_visits": near, "near_paint": ev.paint & near, "near_yellow": ev.yellow & near}
        # a count grows by at most 1 per frame: below 65535 frames none can saturate, and the
        # masks add as they are (bool -> uint16); the sums add 0 where the cell was not visited
        saturable = self.frames >= 65535
        for tr in range(r_lo // T, r_hi // T + 1):
            for tc in range(c_lo // T, c_hi // T + 1):
                gr0, gr1 = max(tr * T, r_lo), min((tr + 1) * T - 1, r_hi)
                gc0, gc1 = max(tc * T, c_lo), min((tc + 1) * T - 1, c_hi)
                ps = (slice(gr0 - ev.row0, gr1 - ev.row0 + 1), slice(gc0 - ev.col0, gc1 - ev.col0 + 1))
                m = ev.visit[ps]
                if not m.any():
                    continue
                t = self._get((tr, tc))
                ts = (slice(gr0 - tr * T, gr1 - tr * T + 1), slice(gc0 - tc * T, gc1 - tc * T + 1))
                for name in _COUNTS:
                    a = t[name][ts]
                    inc = src[name][ps] & m
                    if saturable:
                        inc &= a < 65535
                    a += inc
                for name in ("bg", "chroma", "gray"):
                    a = t[name][ts]
                    a += src[name][ps] * m
        e = self.extent
        self.extent = (r_lo, r_hi, c_lo, c_hi) if e is None else (min(e[0], r_lo), max(e[1], r_hi), min(e[2], c_lo), max(e[3], c_hi))
        self.frames += 1

    def grid(self) -> PixelmapGrid:
        """The written extent as a PixelmapGrid (``world_from_pixelmap`` of :meth:`dense`)."""
        r0, r1, c0, c1 = self.extent
        r = self.resolution
        return PixelmapGrid(x0=float((c0 + 0.5) * r), y0=float(-(r0 + 0.5) * r), resolution=r,
                            width=int(c1 - c0 + 1), height=int(r1 - r0 + 1))

    def dense(self, min_visits: int = 1) -> dict[str, np.ndarray]:
        """Per-cell rasters of the written extent (uint8 each, 1 byte per cell):
        ``seen`` (visits >= min_visits), ``paint`` and ``yellow`` (vote ratios x 255: of the near
        views where at least ``min_visits`` saw the cell, else of every view),
        ``bg``, ``chroma`` and ``gray`` (means), ``visits`` (clipped to 255)."""
        r0, r1, c0, c1 = self.extent
        H, W = r1 - r0 + 1, c1 - c0 + 1
        out = {k: np.zeros((H, W), np.uint8) for k in ("seen", "paint", "yellow", "bg", "chroma", "gray", "visits")}
        T = self.tile
        for (tr, tc), t in self.tiles.items():
            gr0, gc0 = tr * T, tc * T
            a0, b0 = max(gr0, r0), max(gc0, c0)
            a1, b1 = min(gr0 + T - 1, r1), min(gc0 + T - 1, c1)
            if a1 < a0 or b1 < b0:
                continue
            ts = (slice(a0 - gr0, a1 - gr0 + 1), slice(b0 - gc0, b1 - gc0 + 1))
            os_ = (slice(a0 - r0, a1 - r0 + 1), slice(b0 - c0, b1 - c0 + 1))
            v = t["visits"][ts].astype(np.float32)
            nz = np.maximum(v, 1.0)
            out["visits"][os_] = np.minimum(v, 255).astype(np.uint8)
            out["seen"][os_] = v >= min_visits
            use_near = t["near_visits"][ts] >= min_visits
            votes = np.where(use_near, t["near_paint"][ts], t["paint"][ts]).astype(np.float32)
            views = np.where(use_near, t["near_visits"][ts].astype(np.float32), nz)
            yellow = np.where(use_near, t["near_yellow"][ts], t["yellow"][ts]).astype(np.float32)
            out["paint"][os_] = np.round(255.0 * votes / np.maximum(views, 1.0)).astype(np.uint8)
            out["yellow"][os_] = np.round(255.0 * yellow / np.maximum(votes, 1.0)).astype(np.uint8)
            out["bg"][os_] = np.clip(np.round(t["bg"][ts] / nz), 0, 255).astype(np.uint8)
            out["chroma"][os_] = np.clip(np.round(t["chroma"][ts] / nz), 0, 255).astype(np.uint8)
            out["gray"][os_] = np.clip(np.round(t["gray"][ts] / nz), 0, 255).astype(np.uint8)
        return out

    @property
    def nbytes(self) -> int:
        return sum(a.nbytes for t in self.tiles.values() for a in t.values())


__all__ = ["CHANNELS", "FrameEvidence", "EvidenceGrid", "detect_frame", "grid_from_world"]
