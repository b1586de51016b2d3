"""Shared helpers of the vectorization: world <-> cell conversion, polylines (arc length,
resampling, smoothing, end tangents, extension to the unseen) and masks sampled along lines.

Convention: rasters are the evidence grid's written extent (``EvidenceGrid.grid()``,
a ``PixelmapGrid``: cell (u = col, v = row) at world ``(x0 + r u, y0 - r v)``).
"""

from __future__ import annotations

import math

import cv2
import numpy as np
from scipy.ndimage import gaussian_filter1d


# =========================================================================== cells and world
def cells_to_world(grid, rows, cols) -> np.ndarray:
    """(n,) rows, (n,) cols -> (n, 2) world."""
    return np.c_[grid.x0 + grid.resolution * np.asarray(cols, float), grid.y0 - grid.resolution * np.asarray(rows, float)]


def world_to_cells(grid, xy) -> np.ndarray:
    """(n, 2) world -> (n, 2) float (col, row)."""
    xy = np.asarray(xy, float).reshape(-1, 2)
    return np.c_[(xy[:, 0] - grid.x0) / grid.resolution, (grid.y0 - xy[:, 1]) / grid.resolution]


def cells_inside(cells: np.ndarray, shape) -> np.ndarray:
    """The (col, row) cells, rounded, that lie inside a raster of ``shape``."""
    H, W = shape
    pc = np.round(cells).astype(int).reshape(-1, 2)
    ok = (pc[:, 0] >= 0) & (pc[:, 0] < W) & (pc[:, 1] >= 0) & (pc[:, 1] < H)
    return pc[ok]


def disk(radius_cells: float) -> np.ndarray:
    """Elliptic structuring element of the given radius (at least 1 cell)."""
    k = max(1, int(round(radius_cells)))
    return cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * k + 1, 2 * k + 1))


def fill_polys(shape, grid, polys) -> np.ndarray:
    """Bool raster of ``shape``: the cells inside the (multi)polygons ``polys`` (world)."""
    out = np.zeros(shape, np.uint8)
    for poly in polys:
        for p in getattr(poly, "geoms", [poly]):
            if p.is_empty or p.geom_type != "Polygon":
                continue
            ext = np.round(world_to_cells(grid, np.asarray(p.exterior.coords)) * 16).astype(np.int32)
            cv2.fillPoly(out, [ext.reshape(-1, 1, 2)], 1, cv2.LINE_8, 4)
    return out > 0


def sample_mask(mask: np.ndarray, grid, xy: np.ndarray) -> np.ndarray:
    """Whether ``mask`` is set at each world point (False outside the raster)."""
    cr = np.round(world_to_cells(grid, xy)).astype(int)
    H, W = mask.shape
    ok = (cr[:, 0] >= 0) & (cr[:, 0] < W) & (cr[:, 1] >= 0) & (cr[:, 1] < H)
    out = np.zeros(len(xy), bool)
    out[ok] = mask[cr[ok, 1], cr[ok, 0]] > 0
    return out


def sample_seen(d: dict, grid, P: np.ndarray, keys) -> dict:
    """The rasters ``d[key]`` for ``keys`` sampled bilinearly at the world points ``P`` (..., 2):
    {key: float32 array of ``P``'s leading shape}, NaN where the point is not fully seen
    (``d["seen"]`` interpolated below 0.99) or off the raster."""
    c = world_to_cells(grid, P.reshape(-1, 2)).astype(np.float32).reshape(P.shape)
    mx, my = np.ascontiguousarray(c[..., 0]), np.ascontiguousarray(c[..., 1])

    def at(a):
        return cv2.remap(np.ascontiguousarray(a, np.float32), mx, my, cv2.INTER_LINEAR,
                         borderMode=cv2.BORDER_CONSTANT, borderValue=np.nan)

    bad = ~(at((d["seen"] > 0).astype(np.float32)) > 0.99)
    return {k: np.where(bad, np.float32(np.nan), at(d[k])) for k in keys}


def left_normals(q: np.ndarray) -> np.ndarray:
    """(n, 2) unit left normals of the polyline ``q`` (n, 2) at its vertices."""
    t = np.gradient(q, axis=0)
    t /= np.maximum(np.hypot(t[:, 0], t[:, 1]), 1e-9)[:, None]
    return np.c_[-t[:, 1], t[:, 0]]


def inside_fraction(mask: np.ndarray, grid, line: np.ndarray) -> float:
    """Fraction of the stations (every 0.5 m) of ``line`` on ``mask``."""
    q = resample_polyline(line, 0.5)
    return float(sample_mask(mask, grid, q).mean()) if len(q) else 0.0


# =========================================================================== polylines
def arclen(p: np.ndarray) -> np.ndarray:
    """Cumulative arc length (n,) of the polyline ``p`` (n, 2), 0 at its first point."""
    return np.r_[0.0, np.cumsum(np.hypot(*np.diff(p, axis=0).T))] if len(p) else np.zeros(0)


def resample_polyline(p: np.ndarray, step: float) -> np.ndarray:
    """Points every ``step`` m along ``p`` (n, 2), both ends kept (at least 2 points)."""
    s = arclen(p)
    L = s[-1]
    if L <= 0:
        return p[[0, -1]] if len(p) else p
    n = max(2, int(math.ceil(L / step)) + 1)
    q = np.linspace(0.0, L, n)
    keep = np.r_[True, np.diff(s) > 1e-9]
    s, p = s[keep], p[keep]
    return np.c_[np.interp(q, s, p[:, 0]), np.interp(q, s, p[:, 1])]


def smooth_polyline(p: np.ndarray, sigma: float, step: float) -> np.ndarray:
    """Gaussian smoothing along the arc length (ends pinned), resampled every ``step`` m."""
    if len(p) < 2:
        return p
    fine = resample_polyline(p, 0.25)
    if sigma > 0 and len(fine) > 4:
        sg = sigma / 0.25
        # reflect about the end points (odd extension): keeps the ends in place and straight
        pad = min(len(fine) - 1, int(3 * sg) + 1)
        ext = np.r_[2 * fine[0] - fine[pad:0:-1], fine, 2 * fine[-1] - fine[-2 : -pad - 2 : -1]]
        sm = gaussian_filter1d(ext, sg, axis=0, mode="nearest")[pad : pad + len(fine)]
        fine = sm
    return resample_polyline(fine, step)


def end_tangent(line: np.ndarray, at_end: bool, reach: float = 1.5) -> np.ndarray:
    """Unit tangent pointing out of the line at its last (``at_end``) or first point."""
    p = line if at_end else line[::-1]
    s = arclen(p[::-1])  # distance from the end backwards
    k = int(np.searchsorted(s, min(reach, s[-1] * 0.6)))
    k = min(max(k, 1), len(p) - 1)
    d = p[-1] - p[-1 - k]
    n = np.hypot(*d)
    return d / n if n > 0 else np.array([1.0, 0.0])


def extend_to_unseen(line: np.ndarray, visited: np.ndarray, blocked, grid, max_ext: float, step: float = 0.2):
    """Extend the ends of ``line`` straight on to the edge of the area any frame saw, when
    that edge is at most ``max_ext`` m away (the line goes on where nothing was seen: the
    map should show it up to there) and no ``blocked`` cell (a crossing) is on the way.
    Returns (line, number of ends extended)."""
    if max_ext <= 0 or len(line) < 2:
        return line, 0
    out, n = line, 0
    for at_end in (False, True):
        p = out[-1] if at_end else out[0]
        t = end_tangent(out, at_end, reach=3.0)
        ds = np.arange(step, max_ext + 1e-9, step)
        q = p + ds[:, None] * t
        vis = sample_mask(visited, grid, q)
        if vis.all():
            continue  # seen all the way: the line really ends here
        k = int(np.argmin(vis))  # first unseen sample
        if blocked is not None and sample_mask(blocked, grid, q[: k + 1]).any():
            continue
        if k == 0:
            continue
        new = q[k - 1]
        out = np.vstack([out, new]) if at_end else np.vstack([new, out])
        n += 1
    return out, n


def confidence(length: float, support: float, scale: float) -> float:
    """(0, 1): grows with the length (scale m) and the support (0..1)."""
    c = (1.0 - math.exp(-length / scale)) * (0.4 + 0.6 * float(np.clip(support, 0.0, 1.0)))
    return float(np.clip(c, 0.01, 0.99))
