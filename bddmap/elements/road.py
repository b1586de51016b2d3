"""The road surface and its boundaries (vectorization steps 4 and 6 of ``data_spec/elements.md``):
road-like cells on coarser rasters (:func:`coarsen`, :func:`road_like`), cut off beyond the
outermost solid lines (:func:`edge_bands`), kept where connected to the driven path
(:func:`road_mask`); its outline where the outside was seen (:func:`boundaries_from_road`),
joined across short gaps (:func:`join_boundaries`) into boundary elements."""

from __future__ import annotations

import warnings
from dataclasses import replace

import cv2
import numpy as np
import shapely
from scipy.ndimage import gaussian_filter1d, maximum_filter1d, minimum_filter1d
from scipy.spatial import cKDTree
from shapely.geometry import LineString, Polygon
from shapely.ops import substring

from ..core.geometry import PixelmapGrid
from .pieces import link_pieces
from .polyline import (arclen, cells_inside, cells_to_world, confidence, disk, extend_to_unseen, left_normals,
                       resample_polyline, sample_mask, sample_seen, smooth_polyline)


def coarsen(d: dict, paint: np.ndarray, grid, f: int):
    """The rasters pooled by ``f`` x ``f`` for the road surface: (rasters, paint, grid).

    ``seen`` when at least half of a block was seen; ``bg`` / ``chroma`` the means over
    its seen cells; ``paint`` when any cell is paint."""
    if f <= 1:
        return d, paint, grid
    H, W = paint.shape
    Hc, Wc = -(-H // f), -(-W // f)

    def pad(a):  # uint8, zeros added at the bottom / right
        return cv2.copyMakeBorder(a, 0, Hc * f - H, 0, Wc * f - W, cv2.BORDER_CONSTANT, value=0)

    def mean(a):
        return cv2.resize(pad(a), (Wc, Hc), interpolation=cv2.INTER_AREA).astype(np.float32)

    seen = d["seen"] > 0
    s = mean(seen.view(np.uint8) * np.uint8(255)) / 255.0
    out = {"seen": (s >= 0.5).astype(np.uint8)}
    for k in ("bg", "chroma"):
        out[k] = np.clip(np.round(mean(np.where(seen, d[k], np.uint8(0))) / np.maximum(s, 1e-6)), 0, 255).astype(np.uint8)
    pc = cv2.dilate(pad(paint.view(np.uint8)), np.ones((f, f), np.uint8), anchor=(0, 0))[::f, ::f] > 0
    r = grid.resolution
    gc = PixelmapGrid(x0=grid.x0 + (f - 1) * r / 2.0, y0=grid.y0 - (f - 1) * r / 2.0, resolution=f * r, width=Wc, height=Hc)
    return out, pc, gc


def road_like(d: dict, paint: np.ndarray, path_cells: np.ndarray, cfg, ahead_cells=None,
              res: float = 0.1) -> tuple[np.ndarray, dict]:
    """Cells that look like road surface (bool) and a report.

    Road-like: seen, grey (chroma < ``road_chroma``; paint and the colour halo of a
    yellow line count as grey) and a paint-free ground darker than an Otsu threshold of
    the clip's seen ground, bounded by the asphalt on the driven path
    (``path_cells``; ``ahead_cells`` when the path itself was hardly seen): at least
    median + max(3 robust sigma, 12 levels) and 1.12 x median, at most 1.8 x median."""
    seen = d["seen"] > 0
    bg, ch = d["bg"], d["chroma"]
    grey = seen & (ch < cfg.road_chroma)
    vals = bg[grey]
    if len(vals) < 100:
        return np.zeros(seen.shape, bool), {"road_threshold": None}
    th, _ = cv2.threshold(vals.reshape(-1, 1), 0, 255, cv2.THRESH_BINARY + cv2.THRESH_OTSU)
    info = {}

    def values(cells):
        pc = cells_inside(cells, seen.shape)
        return bg[pc[:, 1], pc[:, 0]][seen[pc[:, 1], pc[:, 0]]] if len(pc) else np.zeros(0)

    path_vals = values(path_cells)
    if len(path_vals) < 50 and ahead_cells is not None:
        path_vals = np.r_[path_vals, values(ahead_cells)]
    if len(path_vals) > 20:
        # the asphalt on the driven path bounds it: well above the asphalt's own spread
        # (Otsu splits the asphalt itself when little else was seen), below 1.8x asphalt
        asphalt = float(np.median(path_vals))
        mad = 1.4826 * float(np.median(np.abs(path_vals - asphalt)))
        lo = max(asphalt * 1.12, asphalt + 3.0 * mad, asphalt + 12.0)
        th = float(np.clip(th, lo, max(lo, asphalt * 1.8)))
        info["asphalt_grey"] = round(asphalt, 1)
    info["road_threshold"] = round(float(th), 1)
    dark = bg < th
    # paint on the road (its paint-free ground is dark), with the colour halo of yellow lines
    k = max(3, int(round(0.5 / res)) | 1)
    near_paint = cv2.dilate(paint.astype(np.uint8), np.ones((k, k), np.uint8)) > 0
    return (grey | near_paint) & dark & seen, info


def paved_shoulder(q: np.ndarray, n: np.ndarray, side: int, d: dict, g, asphalt: float | None, cfg) -> float | None:
    """The width (m, from the line's centre) of a paved shoulder lighter than the asphalt beyond
    the edge line ``q`` (stations 1 m apart, left normals ``n``) on ``side``, or None.

    The ground beyond the line is read on the fine rasters ``d`` (grid ``g``) as the median over
    the line's stations, every 0.1 m out to ``paved_shoulder_max``.  A shoulder begins right beyond
    the paint: the plain grey of the first 0.5 m past it is at least 1.1 x the asphalt, and past
    its first 0.1 m (the paint's blur) within 15 % of its least (not a strip of asphalt before a
    curb).  Its paint-free ground 0.3-0.6 m from the line's centre is grey (chroma below
    ``road_chroma``) and 1.1-2.2 x the asphalt, and the line's own paint outshines it as paint
    outshines its ground (a curb taken for a line does not: its sidewalk is nearly as light).  It
    ends at the first step of ``|grey - band| + 3 |chroma - band chroma|`` between 0.4 m windows
    of at least ``paved_min_step`` and 3 % of the band's grey, a local maximum; without one (the
    shoulder fades into a sidewalk of its own grey, or the unseen begins first) there is no
    shoulder."""
    if not cfg.paved_shoulder_max or asphalt is None:
        return None
    step, win = 0.1, 0.4
    k = int(round(win / step))
    # the ground right beyond the line's paint is the band, not a strip of asphalt before a curb
    # (the cheap test first: most edge lines have asphalt beyond them)
    near = step * np.arange(1, 11)  # 0.1 .. 1.0 m
    r = sample_seen(d, g, q[None] + side * near[:, None, None] * n[None], ("gray", "paint"))
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)  # all-NaN rows: offsets never seen
        ng, npaint = np.nanmedian(r["gray"], 1), np.nanmedian(r["paint"], 1)
    off_paint = np.flatnonzero(npaint < 255 * cfg.paint_ratio)
    first = ng[off_paint[0]:off_paint[0] + 5] if len(off_paint) else np.zeros(0)
    if len(first) < 5 or not np.isfinite(first).all():
        return None
    if not (first.min() >= 1.1 * asphalt and first[1:].max() <= 1.15 * first.min()):
        return None
    offs = np.round(0.3 + step * np.arange(int(round((cfg.paved_shoulder_max + win - 0.3) / step)) + 1), 6)
    r = sample_seen(d, g, q[None] + side * offs[:, None, None] * n[None], ("bg", "chroma"))
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        m, c = np.nanmedian(r["bg"], 1), np.nanmedian(r["chroma"], 1)
        line_grey = float(np.nanmedian(sample_seen(d, g, q, ("gray",))["gray"]))
    if not np.isfinite(m[:k]).all():
        return None
    ref, ref_c = float(np.median(m[:k])), float(np.median(c[:k]))
    if not (1.1 * asphalt <= ref <= 2.2 * asphalt and ref_c < cfg.road_chroma):
        return None
    if not line_grey >= ref + max(cfg.paint_contrast, cfg.paint_contrast_rel * ref):
        return None
    dev = np.abs(m - ref) + 3.0 * np.abs(c - ref_c)
    cs = np.r_[0.0, np.cumsum(np.nan_to_num(dev, nan=np.inf))]  # unseen offsets: inf, then NaN steps
    i = np.arange(k, len(offs) - k + 1)
    with np.errstate(invalid="ignore"):
        s = (cs[i + k] - cs[i]) / k - (cs[i] - cs[i - k]) / k  # the window after offs[i] minus the one before
    need = max(cfg.paved_min_step, 0.03 * ref)
    for j in range(1, len(i) - 1):
        if not np.isfinite(s[j]):
            return None  # the unseen begins before any step
        if s[j] >= need and s[j] >= s[j - 1] and s[j] >= s[j + 1] and offs[i[j]] <= cfg.paved_shoulder_max + 1e-6:
            return float(offs[i[j]])
    return None


def edge_bands(r0: np.ndarray, grid, lines: list[np.ndarray], cfg, crossings=(), d: dict | None = None, g=None,
               asphalt: float | None = None) -> tuple[list[Polygon], list[dict], list[Polygon]]:
    """Areas beyond the road's outermost solid lines that cannot be road, and paved shoulders.

    ``r0`` are the road-like cells or paint.  A solid line is an edge line when they
    continue on one side of it (>= 70 % of its stations at 1.0-2.2 m) and not on the
    other (<= 50 %).  Its shoulder width is the median distance from the line to the
    first non-road cell on the outer side; everything from ``shoulder + 0.3 m`` to
    ``+ 8.3 m`` beyond the line is excluded from the road, which cuts off shadows on the
    sidewalk that look like asphalt.  The band stops 6 m short of a line end near a
    crossing (junction corners begin there) and reaches 2 m past other ends (bridging
    gaps between pieces of one line).  Where the road-like cells stop at the line but a paved
    shoulder lighter than the asphalt goes on beyond it (:func:`paved_shoulder`, on the fine rasters
    ``d``, grid ``g``), the shoulder is that band, which is returned to be added to the road.
    Returns (bands, per edge line {side, shoulder_m, paved}, paved shoulders)."""
    crossings = shapely.STRtree(list(crossings)) if len(crossings) else None
    bands, info, paved = [], [], []
    for line in lines:
        q = resample_polyline(line, 1.0)
        if len(q) < 8:
            continue
        t = np.gradient(q, axis=0)
        t /= np.maximum(np.hypot(t[:, 0], t[:, 1]), 1e-9)[:, None]
        n = np.c_[-t[:, 1], t[:, 0]]  # left normal
        frac = {}
        for side in (1, -1):
            ok = np.ones(len(q), bool)
            for off in (1.0, 1.6, 2.2):
                ok &= sample_mask(r0, grid, q + side * off * n)
            frac[side] = float(ok.mean())
        side = 1 if frac[-1] >= 0.7 and frac[1] <= 0.5 else (-1 if frac[1] >= 0.7 and frac[-1] <= 0.5 else 0)
        if side == 0:
            continue
        offs = np.arange(0.1, cfg.shoulder_max + 1e-9, 0.1)
        first = np.full(len(q), np.nan)
        for k in range(len(offs) - 1, -1, -1):
            road_here = sample_mask(r0, grid, q + side * offs[k] * n)
            first[~road_here] = offs[k]
        w = first[np.isfinite(first)]
        if len(w) < 0.3 * len(q):
            continue
        shoulder = float(np.median(w))
        wide = paved_shoulder(q, n, side, d, g, asphalt, cfg) if d is not None else None
        wide = wide if wide is not None and wide > shoulder + 0.3 else None
        shoulder = wide if wide is not None else shoulder
        # at a junction (a crossing near the end) the corner begins before the line ends:
        # trim the band there; elsewhere extend it a little (bridges gaps between pieces)
        ext = []
        for end, t_out in ((q[0], -t[0]), (q[-1], t[-1])):
            near_junction = crossings is not None and len(crossings.query(shapely.points(end), predicate="dwithin",
                                                                          distance=12.0))
            ext.append(-6.0 if near_junction else 2.0)
        ends0 = q[0] - t[0] * max(ext[0], 0.0)
        ends1 = q[-1] + t[-1] * max(ext[1], 0.0)
        L = LineString(np.vstack([ends0, line, ends1]))
        a, b = max(-ext[0], 0.0), L.length - max(-ext[1], 0.0)
        if b - a < 2.0:
            continue
        core = substring(L, a, b)
        d1, d2 = shoulder + 0.3, shoulder + 8.3
        outer = core.buffer(side * d2, single_sided=True)
        inner = core.buffer(side * d1, single_sided=True)
        band = outer.difference(inner)
        if not band.is_empty:
            bands.append(band)
            info.append({"side": "left" if side > 0 else "right", "shoulder_m": round(shoulder, 3),
                         "paved": wide is not None})
            if wide is not None:  # along the cut's own core: 2 m past the ends that bridge gaps between pieces
                paved.append(core.buffer(side * wide, single_sided=True))
    return bands, info, paved


def road_mask(r0: np.ndarray, forbidden: np.ndarray, path_cells: np.ndarray, cfg, res: float) -> np.ndarray:
    """The road surface (uint8 0/1): road-like cells minus the forbidden bands, the pieces
    touching the driven path, small holes (stripes, vehicles) filled, opened by ``road_open``."""
    pc = cells_inside(path_cells, r0.shape)
    if len(pc) == 0:
        return np.zeros(r0.shape, np.uint8)
    road = (r0 & ~forbidden).astype(np.uint8)
    road = cv2.morphologyEx(road, cv2.MORPH_CLOSE, disk(0.3 / res))
    n, lab = cv2.connectedComponents(road, connectivity=4)
    seeds = np.unique(lab[pc[:, 1], pc[:, 0]])
    road = np.isin(lab, seeds[seeds > 0]).astype(np.uint8)
    # fill holes (stripes, vehicles, paint) smaller than 30 m^2
    inv = (1 - road).astype(np.uint8)
    nh, hl, st, _ = cv2.connectedComponentsWithStats(inv, connectivity=4)
    small = np.zeros(nh, bool)
    small[1:] = st[1:, cv2.CC_STAT_AREA] * res * res < 30.0
    border = np.unique(np.r_[hl[0], hl[-1], hl[:, 0], hl[:, -1]])
    small[border] = False
    road = road | small[hl].astype(np.uint8)
    road = cv2.morphologyEx(road, cv2.MORPH_OPEN, disk(cfg.road_open / res))
    n, lab = cv2.connectedComponents(road, connectivity=8)
    seeds = np.unique(lab[pc[:, 1], pc[:, 0]])
    return np.isin(lab, seeds[seeds > 0]).astype(np.uint8)


def boundaries_from_road(road: np.ndarray, seen: np.ndarray, grid, cfg) -> list[np.ndarray]:
    """Outline pieces of the road where the outside was seen too (world polylines).

    Outline cells within 0.4 m of an unseen cell are left out: there the outline is the
    limit of the view, not a road edge."""
    res = grid.resolution
    contours, hier = cv2.findContours(road, cv2.RETR_CCOMP, cv2.CHAIN_APPROX_NONE)
    if hier is None:
        return []
    H, W = road.shape
    k = max(1, int(round(0.4 / res)))
    unseen_near = cv2.dilate((~seen).astype(np.uint8), cv2.getStructuringElement(cv2.MORPH_RECT, (2 * k + 1, 2 * k + 1))) > 0
    out = []
    for i, c in enumerate(contours):
        is_hole = hier[0][i][3] != -1
        pts = c[:, 0, :]
        if is_hole and cv2.contourArea(c) * res * res < 30.0:
            continue
        if len(pts) < 4:
            continue
        good = ~unseen_near[np.clip(pts[:, 1], 0, H - 1), np.clip(pts[:, 0], 0, W - 1)]
        good &= (pts[:, 0] > 0) & (pts[:, 0] < W - 1) & (pts[:, 1] > 0) & (pts[:, 1] < H - 1)
        if not good.any():
            continue
        runs = _runs(good)
        if good.all():
            if not is_hole:
                continue  # a road seen all round with no way on: a misclassified blob
            runs = [(0, len(pts))]  # an island seen all round: cut its outline open once
        elif len(runs) > 1 and runs[0][0] == 0 and runs[-1][1] == len(pts):
            a0, a1 = runs.pop()
            b0, b1 = runs.pop(0)
            runs.append((a0, b1 + len(pts)))
        for a, b in runs:
            idx = np.arange(a, b) % len(pts)
            seg = pts[idx]
            if len(seg) * res < cfg.min_boundary_length * 0.7:
                continue
            out.append(cells_to_world(grid, seg[:, 1].astype(float), seg[:, 0].astype(float)))
    return out


def _trimmed(run: np.ndarray, m: float, start: bool = True, end: bool = True) -> np.ndarray:
    """``run`` without its first (``start``) and last (``end``) ``m`` m, cut by interpolation; a
    run shorter than 4 ``m`` as it is."""
    L = float(arclen(run)[-1]) if len(run) > 1 else 0.0
    if m <= 0 or L < 4.0 * m or not (start or end):
        return run
    cut = np.asarray(substring(LineString(run), m if start else 0.0, L - m if end else L).coords)[:, :2]
    return cut if len(cut) >= 2 else run


def join_boundaries(runs: list[np.ndarray], cfg) -> list[np.ndarray]:
    """Join outline runs that continue each other across short gaps (an occluded or
    unseen stretch of the same road edge): the divider linking with ``boundary_gap``.

    Where a run stops because the view's edge meets the road's edge, the outline's last cells
    turn along the unseen area (0.3-0.9 m sideways within the last metre), which reads as a
    bend: a link is also taken where the runs without ``boundary_end_trim`` m at each end (runs
    under 4 x that as they are), their ends' directions over 3 m, continue each other (0: the
    runs as they are only).  The joined line leaves out that much of each linked end (the turn)."""
    if len(runs) < 2:
        return runs
    lcfg = replace(cfg, link_gap=cfg.boundary_gap, link_lateral=0.5, link_angle_deg=20.0)
    def light(r):
        return smooth_polyline(r, 0.5, 0.5) if len(r) > 2 else r

    # the linker needs clean end directions: a lightly smoothed copy of each run, and one
    # without its ends' last metre
    sm = [light(r) for r in runs]
    also = ([light(_trimmed(r, cfg.boundary_end_trim)) for r in runs], 3.0) if cfg.boundary_end_trim > 0 else None
    out = []
    for ch in link_pieces(sm, lcfg, also=also):
        if len(ch) == 1:
            out.append(sm[ch[0][0]])
            continue
        parts = []
        for k, (p, rev) in enumerate(ch):
            r = runs[p][::-1] if rev else runs[p]
            # the linked ends without their turn
            r = _trimmed(r, cfg.boundary_end_trim, start=k > 0, end=k < len(ch) - 1)
            parts.append(light(r))
        out.append(np.vstack(parts))
    return out


def _runs(mask: np.ndarray) -> list[tuple[int, int]]:
    m = np.r_[False, mask, False].astype(np.int8)
    d = np.diff(m)
    return list(zip(np.nonzero(d == 1)[0].tolist(), np.nonzero(d == -1)[0].tolist()))


def _best_path(score: np.ndarray, smoothness: float) -> np.ndarray:
    """The offset index per station (N,) that maximises the summed ``score`` (N, S) minus
    ``smoothness`` per offset step between neighbouring stations (dynamic programming)."""
    N, S = score.shape
    jump = smoothness * np.abs(np.arange(S)[:, None] - np.arange(S)[None, :])  # [to, from]
    acc, back = score[0].copy(), np.zeros((N, S), np.int64)
    for i in range(1, N):
        m = acc[None, :] - jump
        back[i] = np.argmax(m, axis=1)
        acc = m[np.arange(S), back[i]] + score[i]
    j = np.empty(N, np.int64)
    j[-1] = int(np.argmax(acc))
    for i in range(N - 1, 0, -1):
        j[i - 1] = back[i, j[i]]
    return j


def _ray_offsets(q: np.ndarray, out_n: np.ndarray, line: np.ndarray, reach: float) -> np.ndarray:
    """How far (m, along ``out_n``) ``line`` lies off each point of ``q``: the nearest crossing of
    its normal within ``reach``; NaN where the normal does not meet it.  The segments a normal may
    cross come from a spatial index (a line of several km costs no more per station)."""
    o = np.full(len(q), np.nan)
    line = np.asarray(line, float)
    if len(line) < 2 or len(q) == 0:
        return o
    a, b = line[:-1], line[1:]
    p0 = q - reach * out_n
    tree = shapely.STRtree(shapely.linestrings(np.stack([a, b], axis=1)))
    ri, si = tree.query(shapely.linestrings(np.stack([p0, q + reach * out_n], axis=1)), predicate="intersects")
    if len(ri) == 0:
        return o
    d, e = 2.0 * reach * out_n[ri], b[si] - a[si]  # ray p0 + t d, segment a + s e
    den = d[:, 0] * e[:, 1] - d[:, 1] * e[:, 0]
    w = a[si] - p0[ri]
    with np.errstate(divide="ignore", invalid="ignore"):
        t = (w[:, 0] * e[:, 1] - w[:, 1] * e[:, 0]) / den
    ok = np.abs(den) > 1e-12  # a segment along the normal: its nearer end is crossed by the next one
    off = np.where(ok, (t - 0.5) * 2.0 * reach, np.nan)
    for r, v in zip(ri[ok], off[ok]):
        if not abs(v) >= abs(o[r]):  # NaN: the first crossing
            o[r] = v
    return o


def _opened_reference(line: np.ndarray, q: np.ndarray, out_n: np.ndarray, length: float, max_turn: float,
                      min_bump: float, margin: float, step: float = 0.5, reach: float = 4.0) -> np.ndarray:
    """Offsets (m, along ``out_n``) that move the stations ``q`` (the outline ``line`` smoothed,
    ``step`` apart) onto the outline without its short outward bumps.

    What is dark enough to pass for road (a shadow on the sidewalk or the grass, a parked car)
    pushes the road's outline outward over a few metres; a smoothed copy keeps part of every such
    bump and spreads it along the road.  So the outline is measured from a copy smoothed with a
    Gaussian of sigma ``length`` (a bump hardly moves it); those offsets, smoothed over 1 m, are
    opened (a minimum, then a maximum, over a window of ``length``: the bumps go, what runs on
    longer stays).  A bump is a run of stations where the outline stands out of the opened
    offsets by more than 5 cm, and it is cut where it stands out at least ``min_bump`` (after the
    1 m smoothing: a bump 2 m high and 6 m long keeps about 0.4 m of its height); there, and
    ``margin`` m either side (where ``q`` bends towards it), the reference takes the opened
    offsets.  Elsewhere ``q`` stays as it is (offset 0), and so it does within ``length`` of the
    ends, within ``length`` / 2 of where the long copy turns more than ``max_turn`` degrees over
    ``length`` (a corner, whose curb is a bump of the same size), where the normal misses the
    long copy (farther than ``reach``; so is a bump deeper than about ``reach``) and on lines too
    short to have a stretch away from both ends.  The offsets are smoothed again (1 m) at the end.
    Beside an inward notch deeper than about 2 m (something on the road that is not road-like) the
    long copy bends in, the outline there stands out as a bump, and the reference follows the
    notch's bottom a few metres farther than the 3 m copy did."""
    n = len(q)
    w = max(1, int(round(length / step)) | 1)
    if n <= 2 * w:
        return np.zeros(n)
    base = smooth_polyline(line, length, step)
    b = _ray_offsets(q, out_n, base, reach)  # the long copy, seen from the stations
    rel = _ray_offsets(q, out_n, line, reach) - b  # the outline off the long copy
    ok = np.isfinite(rel)
    if ok.sum() < w:
        return np.zeros(n)
    idx = np.arange(n)
    # smoothed first (1 m): the outline's own steps of a cell are not bumps, and their lower
    # envelope would pull it inward
    rel = gaussian_filter1d(np.interp(idx, idx[ok], rel[ok]), 1.0 / step, mode="nearest")
    opened = maximum_filter1d(minimum_filter1d(rel, w, mode="nearest"), w, mode="nearest")
    m, j, h = len(base), np.arange(len(base)), w // 2
    t = base[np.minimum(j + 1, m - 1)] - base[np.maximum(j - 1, 0)]
    heading = np.unwrap(np.arctan2(t[:, 1], t[:, 0]))
    turning = np.abs(heading[np.minimum(j + h, m - 1)] - heading[np.maximum(j - h, 0)]) > np.radians(max_turn)
    # each station's nearest point of the long copy tells whether it lies at a corner
    corner = maximum_filter1d(turning[cKDTree(base).query(q)[1]].astype(np.uint8), w, mode="nearest") > 0
    corner[:w] = corner[-w:] = True
    excess = rel - opened  # how far the outline stands out of the opened offsets
    cut = np.zeros(n, bool)
    for a, e in _runs(excess > 0.05):
        if excess[a:e].max() >= min_bump:
            cut[a:e] = True
    cut = maximum_filter1d(cut.astype(np.uint8), 2 * int(round(margin / step)) + 1, mode="nearest") > 0
    cut &= ~corner & np.isfinite(b)
    o = np.where(cut, np.nan_to_num(b) + opened, 0.0)
    return gaussian_filter1d(o, 1.0 / step, mode="nearest")


def refine_edge(line: np.ndarray, d: dict, g, road: np.ndarray, gc, cfg) -> tuple[np.ndarray, bool]:
    """The road outline ``line`` (world, from the coarse ``road`` mask on ``gc``) moved onto the
    asphalt's edge: per station every 0.5 m along a smoothed copy of it (Gaussian
    ``edge_ref_sigma``; its short outward bumps cut off, :func:`_opened_reference`, unless
    ``edge_open_length`` is 0), the strongest step of the ground away from the asphalt within
    ``edge_reach`` across it, on the fine rasters ``d`` (grid ``g``).

    The step at an offset is the mean over ``edge_window`` beyond it minus the mean over
    ``edge_window`` before it of how far the ground departs from the asphalt next to it
    (``|grey - asphalt| + 3 |chroma - asphalt chroma|``, the asphalt being the median of the
    road side of the profile); the offsets are chosen together (dynamic programming, minus
    ``edge_smoothness`` levels per 0.05 m between neighbouring stations), so a shadow over
    the edge, where no step shows, is bridged instead of followed; stations whose step is
    under ``edge_min_step`` levels take their neighbours' offset.  Returns (line, refined):
    the line as given when the road side is unclear or too few stations show a step."""
    q = smooth_polyline(line, cfg.edge_ref_sigma, 0.5)
    if len(q) < 3 or cfg.edge_reach <= 0:
        return line, False
    n = left_normals(q)
    left, right = sample_mask(road, gc, q + 0.6 * n).mean(), sample_mask(road, gc, q - 0.6 * n).mean()
    if abs(left - right) < 0.3:
        return line, False
    out_n = -n if left > right else n  # pointing off the road
    if cfg.edge_open_length > 0:
        q = q + _opened_reference(line, q, out_n, cfg.edge_open_length, cfg.edge_open_max_turn, cfg.edge_open_min_bump,
                                  2.0 * cfg.edge_ref_sigma)[:, None] * out_n
    step = 0.05
    k = max(1, int(round(cfg.edge_window / step)))
    offs = np.arange(-cfg.edge_reach - cfg.edge_window, cfg.edge_reach + cfg.edge_window + step / 2, step)
    pr = sample_seen(d, g, q[:, None, :] + offs[None, :, None] * out_n[:, None, :], ("bg", "chroma"))
    bg, ch = pr["bg"], pr["chroma"]
    inner = offs <= -0.3
    with warnings.catch_warnings():  # a station seen nowhere on the road side: all NaN
        warnings.simplefilter("ignore", RuntimeWarning)
        asph = np.nanmedian(bg[:, inner], axis=1)
        asph_c = np.nanmedian(ch[:, inner], axis=1)
    f = np.abs(bg - asph[:, None]) + 3.0 * np.abs(ch - asph_c[:, None])
    ok = np.isfinite(f)
    cs = np.c_[np.zeros(len(q)), np.cumsum(np.where(ok, f, 0.0), axis=1)]
    cn = np.c_[np.zeros(len(q)), np.cumsum(ok, axis=1)]
    idx = np.arange(k, len(offs) - k)  # candidate offsets: a full window either side
    n_after, n_before = cn[:, idx + k + 1] - cn[:, idx + 1], cn[:, idx] - cn[:, idx - k]
    after = (cs[:, idx + k + 1] - cs[:, idx + 1]) / np.maximum(n_after, 1)
    before = (cs[:, idx] - cs[:, idx - k]) / np.maximum(n_before, 1)
    valid = (n_after >= 0.8 * k) & (n_before >= 0.8 * k)
    score = np.where(valid, after - before, 0.0)
    j = _best_path(score, cfg.edge_smoothness)
    rows = np.arange(len(q))
    strong = valid[rows, j] & (score[rows, j] >= cfg.edge_min_step)
    if strong.sum() < max(3, 0.3 * len(q)):
        return line, False
    # sub-step position: a parabola through the score around the chosen offset
    jj = np.clip(j, 1, len(idx) - 2)
    y0, y1, y2 = score[rows, jj - 1], score[rows, jj], score[rows, jj + 1]
    den = y0 - 2.0 * y1 + y2
    with np.errstate(all="ignore"):
        sub = np.where((den < 0) & (jj == j), 0.5 * (y0 - y2) / den, 0.0)
    o = offs[idx[j]] + np.clip(sub, -0.5, 0.5) * step
    s = arclen(q)
    o = np.interp(s, s[strong], o[strong])
    return q + o[:, None] * out_n, True


def boundary_elements(road: np.ndarray, seen_c: np.ndarray, gc, visited: np.ndarray, g, cfg, stats: dict,
                      d: dict | None = None) -> list:
    """Boundary elements ``("boundary", LineString, attributes, confidence)`` of the road
    surface ``road`` (on grid ``gc``, its seen cells ``seen_c``): outline runs joined,
    moved onto the asphalt's edge on the fine rasters ``d`` (grid ``g``; :func:`refine_edge`),
    carried on to the edge of the ``visited`` area (grid ``g``), smoothed; counts the
    runs in ``stats``."""
    runs = boundaries_from_road(road, seen_c, gc, cfg)
    stats["boundary_runs"] = len(runs)
    elements, refined = [], 0
    for b in join_boundaries(runs, cfg):
        if d is not None:
            b, moved = refine_edge(b, d, g, road, gc, cfg)
            refined += moved
        b, _ = extend_to_unseen(b, visited, None, g, cfg.extend_boundary)
        line = smooth_polyline(b, cfg.smooth_sigma, cfg.vertex_spacing)
        L = float(arclen(line)[-1])
        if L < cfg.min_boundary_length:
            continue
        elements.append(("boundary", LineString(line), {"style": "road_edge", "length_m": round(L, 2)}, confidence(L, 0.8, 15.0)))
    stats["boundaries_on_edge"] = refined
    return elements
