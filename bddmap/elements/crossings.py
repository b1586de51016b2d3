"""Pedestrian crossings of the vectorization: groups of parallel wide paint stripes -> rectangles,
their sides moved to where the paint's share falls to half its level inside the crossing."""

from __future__ import annotations

import math
import warnings

import cv2
import numpy as np
import shapely
from shapely.geometry import Polygon

from .pieces import DisjointSets
from .polyline import sample_seen


def _oriented(p: dict):
    """(centre (2,), unit direction (2,)) of a piece from its end points."""
    a, b = p["line"][0], p["line"][-1]
    d = b - a
    n = np.hypot(*d)
    return (a + b) / 2.0, (d / n if n > 0 else np.array([1.0, 0.0]))


def _stripe_corners(p: dict) -> np.ndarray:
    c, d = _oriented(p)
    n = np.array([-d[1], d[0]])
    h = p["width"] / 2.0
    a, b = p["line"][0], p["line"][-1]
    return np.vstack([a + h * n, a - h * n, b + h * n, b - h * n])


def _half_level(prof: np.ndarray, pos: np.ndarray, start: float, stop: float, level: float,
                from_above: bool) -> float | None:
    """Where ``prof`` (sampled at increasing ``pos``) first crosses ``level`` going from ``start``
    to ``stop`` (linear interpolation between samples); None if it does not, or if it does not
    start on the expected side (above ``level`` when ``from_above``, else below: a line just
    outside a crossing is not its edge)."""
    order = np.nonzero((pos >= min(start, stop)) & (pos <= max(start, stop)))[0]
    if stop < start:
        order = order[::-1]
    if len(order) == 0 or not np.isfinite(prof[order[0]]) or (prof[order[0]] >= level) != from_above:
        return None
    for a, b in zip(order[:-1], order[1:]):
        pa, pb = prof[a], prof[b]
        if not (np.isfinite(pa) and np.isfinite(pb)):
            return None
        if (pb >= level) != from_above:
            w = (level - pa) / (pb - pa) if pb != pa else 0.5
            return float(pos[a] + w * (pos[b] - pos[a]))
    return None


def refine_crossing(poly: Polygon, along: np.ndarray, d: dict, g, margin: float = 0.6, step: float = 0.05,
                    key: str = "gray", min_contrast: float = 20.0) -> Polygon:
    """The crossing rectangle ``poly`` with its sides where the frames' mean grey (``d[key]``, on
    grid ``g``) crosses half-way between its level inside and outside, in the stripes' frame
    (``along``: their direction): the stripes' ends on the profile averaged across
    the crossing, the outer stripes' edges on the profile averaged along the stripes (inside: its
    90th percentile, the stripes' own grey).  The stripes' pieces are cut at ``paint_ratio``
    (about a third), which puts every side of the blurred paint some 0.1-0.3 m too far out.  A
    side with no such crossing within ``margin`` of it, or under ``min_contrast`` grey levels
    (half that along the stripes, where gaps halve the mean), stays; ``poly`` itself when none
    moves."""
    box = np.asarray(poly.exterior.coords)[:4]
    ctr = box.mean(axis=0)
    # the stripes' own frame: v along them (the minimum-area rectangle of the stripes' points
    # can be turned a few degrees off it)
    v = along / max(np.hypot(*along), 1e-9)
    u = np.array([-v[1], v[0]])
    su, sv = (box - ctr) @ u, (box - ctr) @ v
    A0, A1, B0, B1 = su.min(), su.max(), sv.min(), sv.max()
    ss = np.arange(A0 - margin, A1 + margin + step / 2, step)
    tt = np.arange(B0 - margin, B1 + margin + step / 2, step)
    P = ctr + ss[None, :, None] * u + tt[:, None, None] * v  # (T, S, 2)
    grey = sample_seen(d, g, P, (key,))[key]
    in_s = (ss >= A0) & (ss <= A1)
    in_t = (tt >= B0 + 0.4) & (tt <= B1 - 0.4)
    out_s = (ss < A0 - 0.3) | (ss > A1 + 0.3)
    out_t = (tt < B0 - 0.3) | (tt > B1 + 0.3)
    ext = [A0, A1, B0, B1]
    with warnings.catch_warnings():  # unseen rows / columns: all NaN
        warnings.simplefilter("ignore", RuntimeWarning)
        p_t = np.nanmean(grey[:, in_s], axis=1)  # along the stripes: stripes and gaps averaged
        p_s = np.nanmean(grey[in_t], axis=0)  # across them: stripe, gap, stripe ...
        hi_t, lo_t = np.nanmedian(p_t[in_t]), np.nanmedian(p_t[out_t])
        hi_s, lo_s = np.nanpercentile(p_s[in_s], 90), np.nanmedian(p_s[out_s])
    if np.isfinite(hi_s) and np.isfinite(lo_s) and hi_s - lo_s > min_contrast:
        # from outside in: the first rise to half-way is the outer stripe's outer edge
        for k, (start, stop) in enumerate(((A0 - margin, A0 + margin), (A1 + margin, A1 - margin))):
            x = _half_level(p_s, ss, start, stop, (hi_s + lo_s) / 2, from_above=False)
            if x is not None:
                ext[k] = x
    if np.isfinite(hi_t) and np.isfinite(lo_t) and hi_t - lo_t > min_contrast / 2:
        # from inside out: the first fall to half-way is the stripes' end
        for k, (start, stop) in enumerate(((B0 + margin, B0 - margin), (B1 - margin, B1 + margin))):
            x = _half_level(p_t, tt, start, stop, (hi_t + lo_t) / 2, from_above=True)
            if x is not None:
                ext[2 + k] = x
    if ext == [A0, A1, B0, B1]:
        return poly
    a0, a1, b0, b1 = ext
    if a1 - a0 < 0.5 or b1 - b0 < 0.5:
        return poly
    corners = [ctr + a * u + b * v for a, b in ((a0, b0), (a1, b0), (a1, b1), (a0, b1))]
    out = Polygon(corners)
    return out if out.is_valid else poly


def crossings_at_ratios(pieces: list[dict], pieces_at, cfg, d: dict | None = None, g=None
                        ) -> tuple[list[Polygon], set[int]]:
    """Groups of parallel wide stripes -> crossing rectangles (with the evidence rasters ``d`` on
    grid ``g`` each rectangle's sides refined, :func:`refine_crossing`); returns (polygons, the
    indices of the pieces they use).  Searched on the paint pieces cut at ``paint_ratio``
    (``pieces``) and again on those cut at each of the stricter ``crossing_paint_ratios``
    (``pieces_at(ratio)``).

    Where the frames do not line up exactly (a pose error of a few tenths of a metre, a turn),
    the votes of a zebra's 0.5 m stripes smear over its 0.5 m gaps: at a third of the frames the
    stripes join into one comb-shaped piece and the crossing is lost, while the cells painted in
    most frames are still the stripes' cores.  The crossings of ``paint_ratio`` are kept, then those
    of each stricter cut in turn (most stripes first) that overlap no kept one by more than a
    third of the smaller; the pieces at
    ``paint_ratio`` inside a kept crossing (half their centre line within 0.3 m of it) are its
    pieces (not dividers).  The stricter cuts are looked at only where the first has a wide piece."""
    kept = [(poly, v) for poly, _, v in _crossing_groups(pieces, cfg, d, g)]
    if cfg.crossing_paint_ratios and any(p["width"] >= cfg.stripe_min_width for p in pieces):
        for ratio in cfg.crossing_paint_ratios:
            found = _crossing_groups(pieces_at(ratio), cfg, d, g)
            for poly, _, v in sorted(found, key=lambda f: (-len(f[1]), -f[0].area)):
                if all(poly.intersection(k).area <= min(poly.area, k.area) / 3.0 for k, _ in kept):
                    kept.append((poly, v))
    kept = [poly for poly, _ in merge_pieces_of_one(kept, cfg.crossing_merge_gap, d, g)]
    used = set()
    if kept:
        zone = shapely.union_all([k.buffer(0.3) for k in kept])
        for i, p in enumerate(pieces):
            pts = shapely.points(np.asarray(p["line"], float))
            if np.count_nonzero(shapely.contains(zone, pts)) * 2 >= len(pts):
                used.add(i)
    return kept, used


def _frame(v: np.ndarray, polys) -> tuple[np.ndarray, np.ndarray, list[tuple[float, float, float, float]]]:
    """(u, v, per polygon its extent (a0, a1, b0, b1) across (u) and along (v) the stripes)."""
    v = v / max(np.hypot(*v), 1e-9)
    u = np.array([-v[1], v[0]])
    ext = []
    for p in polys:
        xy = np.asarray(p.exterior.coords)[:-1]
        su, sv = xy @ u, xy @ v
        ext.append((su.min(), su.max(), sv.min(), sv.max()))
    return u, v, ext


def _merged(a: tuple[Polygon, np.ndarray], b: tuple[Polygon, np.ndarray], max_gap: float, d: dict | None, g
            ) -> tuple[Polygon, np.ndarray] | None:
    """The one crossing two crossings (rectangle, stripes' direction) are pieces of
    (:func:`merge_pieces_of_one`), else None."""
    (pa, va), (pb, vb) = a, b
    if abs(float(va @ vb)) / max(np.hypot(*va) * np.hypot(*vb), 1e-12) < math.cos(math.radians(15.0)):
        return None
    u, v, ((a0, a1, b0, b1), (c0, c1, e0, e1)) = _frame(va + (vb if float(va @ vb) >= 0 else -vb), (pa, pb))
    if min(b1, e1) - max(b0, e0) < 0.5 * min(b1 - b0, e1 - e0) or max(a0, c0) - min(a1, c1) > max_gap:
        return None  # not side by side along the stripes, or too far apart across them
    A0, A1, B0, B1 = min(a0, c0), max(a1, c1), min(b0, e0), max(b1, e1)
    poly = Polygon([A * u + B * v for A, B in ((A0, B0), (A1, B0), (A1, B1), (A0, B1))])
    return (poly if d is None else refine_crossing(poly, v, d, g)), v


def merge_pieces_of_one(crossings: list[tuple[Polygon, np.ndarray]], max_gap: float, d: dict | None = None, g=None
                        ) -> list[tuple[Polygon, np.ndarray]]:
    """Crossings (rectangle, the stripes' direction) that are pieces of one, made one: stripes
    parallel (within 15 deg), the two spans along the stripes overlapping by half the shorter,
    and at most ``max_gap`` m between them across the stripes (a stretch of stripes worn, under a
    car or found at another paint cut).  The union's rectangle in the stripes' frame, its sides
    refined again (:func:`refine_crossing`).  Two crossings of one junction lie along the road from
    each other, not side by side, so they stay apart.  ``max_gap`` 0: none merged.  After each
    merge the pairs are looked at again from the first."""
    out = list(crossings)
    if max_gap <= 0:
        return out
    def first_pair():
        return next(((i, j, m) for i in range(len(out)) for j in range(i + 1, len(out))
                     if (m := _merged(out[i], out[j], max_gap, d, g)) is not None), None)

    while (pair := first_pair()) is not None:
        i, j, m = pair
        out[i] = m
        del out[j]
    return out


def _crossing_groups(pieces: list[dict], cfg, d: dict | None = None, g=None) -> list[tuple[Polygon, list[int], np.ndarray]]:
    """(crossing rectangle, the indices of its stripes, their mean direction) of every group of
    parallel wide stripes."""
    cand = [i for i, p in enumerate(pieces) if p["width"] >= cfg.stripe_min_width and 1.2 <= p["length"] <= 5.0]
    if len(cand) < cfg.min_stripes:
        return []
    info = {i: _oriented(pieces[i]) for i in cand}
    sets = DisjointSets(cand)
    cos_tol = math.cos(math.radians(15.0))
    for a in range(len(cand)):
        for b in range(a + 1, len(cand)):
            i, j = cand[a], cand[b]
            (ci, di), (cj, dj) = info[i], info[j]
            if abs(float(di @ dj)) < cos_tol:
                continue
            off = cj - ci
            along = abs(float(off @ di))
            across = abs(float(off[0] * di[1] - off[1] * di[0]))
            if along < 1.5 and 0.5 <= across <= 2.0:
                sets.union(i, j)
    groups: dict[int, list[int]] = {}
    for i in cand:
        groups.setdefault(sets.root(i), []).append(i)
    found = []
    for members in groups.values():
        if len(members) < cfg.min_stripes:
            continue
        pts = np.vstack([np.c_[pieces[i]["line"]] for i in members] + [_stripe_corners(pieces[i]) for i in members])
        rect = cv2.minAreaRect(pts.astype(np.float32))
        box = cv2.boxPoints(rect).astype(float)
        poly = Polygon(box)
        dirs = np.array([info[i][1] for i in members])
        dirs *= np.where(dirs @ dirs[0] < 0, -1.0, 1.0)[:, None]  # one sense
        along = dirs.mean(axis=0)
        if d is not None and poly.is_valid:
            poly = refine_crossing(poly, along, d, g)
        if poly.is_valid and poly.area > 1.0:
            found.append((poly, members, along))
    return found
