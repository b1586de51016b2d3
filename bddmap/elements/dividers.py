"""Dividers of the vectorization (step 5 of ``data_spec/elements.md``): chains of linked paint
pieces measured (:func:`divider_chains`), kept inside the road (:func:`on_road`), parallel
pairs merged into double lines (:func:`merge_doubles`), then carried on to the edge of the
seen area, smoothed and given style, colour and confidence (:func:`divider_elements`)."""

from __future__ import annotations

import cv2
import numpy as np
import shapely
from shapely.geometry import LineString

from .pieces import link_pieces
from .polyline import (arclen, confidence, disk, extend_to_unseen, fill_polys, inside_fraction, left_normals,
                       resample_polyline, smooth_polyline, world_to_cells)


def faded_yellow(d: dict, paint: np.ndarray, road: np.ndarray, g, gc, crossings, cfg) -> np.ndarray:
    """Cells of a worn yellow line that the paint test misses (bool, on ``g``).

    A worn line stays bright in too few views for the paint test, yet over all views its cells'
    mean grey still stands above their paint-free ground (``gray - bg`` >= ``faded_contrast`` and
    ``faded_contrast_rel`` x ``bg``), and a yellow line keeps its colour (mean chroma >=
    ``faded_chroma``; the asphalt's is a few levels).  Only inside the road (``road`` on ``gc``,
    eroded by a cell: not the grass beside it), outside the crossings and farther than
    ``faded_clearance`` from any paint along rows and columns (a square around it): they add pieces
    where the paint test found none, never widen the pieces it found (a smeared line would merge
    with them).  All False when ``faded_contrast`` is 0."""
    out = np.zeros(paint.shape, bool)
    if not cfg.faded_contrast:
        return out
    # the colour first (few cells pass it), then the rest on those cells only
    rr, cc = np.nonzero((d["chroma"] >= cfg.faded_chroma) & (d["seen"] > 0))
    if len(rr) == 0:
        return out
    bg = d["bg"][rr, cc].astype(np.float32)
    keep = d["gray"][rr, cc].astype(np.float32) - bg >= np.maximum(cfg.faded_contrast, cfg.faded_contrast_rel * bg)
    f = int(round(gc.resolution / g.resolution))
    core = cv2.erode(road, np.ones((3, 3), np.uint8))
    rc, ccc = np.minimum(rr // f, core.shape[0] - 1), np.minimum(cc // f, core.shape[1] - 1)
    keep &= core[rc, ccc] > 0
    rr, cc = rr[keep], cc[keep]
    if len(rr) == 0:
        return out
    r = max(1, int(round(cfg.faded_clearance / g.resolution)))
    clear = cv2.dilate(paint.astype(np.uint8), np.ones((2 * r + 1, 2 * r + 1), np.uint8))[rr, cc] == 0
    out[rr[clear], cc[clear]] = True
    if len(crossings) and out.any():
        out &= ~fill_polys(out.shape, g, [c.buffer(0.3) for c in crossings])
    return out


def _chain_polyline(chain, lines) -> tuple[np.ndarray, float]:
    parts, painted = [], 0.0
    for p, rev in chain:
        l = lines[p][::-1] if rev else lines[p]
        parts.append(l)
        painted += float(arclen(l)[-1])
    return np.vstack(parts), painted


def _short_pieces_on_chains(line_pieces: list[dict], short_idx: list[int], chain_lines) -> dict[int, list[int]]:
    """{chain index: the short pieces whose middle lies within 0.3 m of it}."""
    extra: dict[int, list[int]] = {}
    if short_idx and chain_lines:
        tree = shapely.STRtree([LineString(l) for l in chain_lines])
        for i in short_idx:
            a, b = line_pieces[i]["line"][0], line_pieces[i]["line"][-1]
            mid = shapely.points((a + b) / 2.0)
            k = tree.query_nearest(mid, max_distance=0.3)
            if len(k):
                extra.setdefault(int(k[0]), []).append(i)
    return extra


def divider_chains(line_pieces: list[dict], d: dict, crossings, res: float, cfg) -> list[dict]:
    """Candidate dividers: long pieces (reliable directions) linked into chains (never across
    a crossing), short ones joining the chain they lie on; each with its line, length,
    painted length, width, support, paint / yellow votes and piece count."""
    long_idx = [i for i, p in enumerate(line_pieces) if p["length"] >= cfg.link_min_piece]
    short_idx = [i for i, p in enumerate(line_pieces) if p["length"] < cfg.link_min_piece]
    lines = [line_pieces[i]["line"] for i in long_idx]
    chains = [[(long_idx[p], rev) for p, rev in ch] for ch in link_pieces(lines, cfg, [c.buffer(0.5) for c in crossings])]
    all_lines = [p["line"] for p in line_pieces]
    chain_lines = [_chain_polyline(ch, all_lines)[0] for ch in chains]
    extra = _short_pieces_on_chains(line_pieces, short_idx, chain_lines)
    yellow_map = d["yellow"].astype(np.float32) / 255.0
    items = []
    for k, ch in enumerate(chains):
        line, painted = _chain_polyline(ch, all_lines)
        L = float(arclen(line)[-1])
        if L <= 0:
            continue
        members = [p for p, _ in ch] + extra.get(k, [])
        painted += sum(line_pieces[i]["length"] for i in extra.get(k, []))
        painted = min(painted, L)
        rows = np.concatenate([line_pieces[p]["rows"] for p in members])
        cols = np.concatenate([line_pieces[p]["cols"] for p in members])
        width = float(np.sum([line_pieces[p]["area"] for p in members]) / max(painted, res))
        items.append({
            "line": line, "length": L, "painted": painted, "width": width,
            "support": float(d["paint"][rows, cols].mean() / 255.0),
            "yellow_votes": float(yellow_map[rows, cols].sum()), "paint_votes": float(len(rows)),
            "double": False, "pieces": len(members),
        })
    return items


def solid_lines(items: list[dict], cfg) -> list[np.ndarray]:
    """The lines of the candidates painted over at least 5 m and ``solid_coverage`` of their length."""
    return [it["line"] for it in items if it["painted"] >= 5.0 and it["painted"] / it["length"] >= cfg.solid_coverage]


def on_road(items: list[dict], road: np.ndarray, gc, cfg) -> tuple[list[dict], int]:
    """The candidates long enough and inside the road (0.15 m in from its outline); and the
    number of long ones off it (a bright curb beside a bright sidewalk passes the paint
    test too, but it lies on the road's outline)."""
    road_core = cv2.erode(road, disk(0.15 / gc.resolution))
    kept, n_off_road = [], 0
    for it in items:
        if it["length"] >= cfg.min_divider_length and inside_fraction(road_core, gc, it["line"]) >= 0.6:
            kept.append(it)
        elif it["length"] >= cfg.min_divider_length:
            n_off_road += 1
    return kept, n_off_road


def cross_profile(img: np.ndarray, valid: np.ndarray, grid, line: np.ndarray, half: float = 0.5, step: float = 0.05):
    """Mean of ``img`` (float32) across ``line`` at offsets -half..half (m, left positive)
    over its stations every 0.5 m that lie on ``valid`` cells (uint8); (offsets, profile) or None."""
    q = resample_polyline(line, 0.5)
    if len(q) < 3:
        return None
    n = left_normals(q)
    offs = np.arange(-half, half + 1e-9, step)
    pts = q[None, :, :] + offs[:, None, None] * n[None, :, :]
    c = world_to_cells(grid, pts.reshape(-1, 2)).astype(np.float32)
    vals = cv2.remap(img, c[:, 0].reshape(1, -1), c[:, 1].reshape(1, -1), cv2.INTER_LINEAR, borderValue=-1)[0]
    ok_c = cv2.remap(valid, c[:, 0].reshape(1, -1), c[:, 1].reshape(1, -1), cv2.INTER_NEAREST, borderValue=0)[0]
    vals = vals.reshape(len(offs), len(q))
    ok = (ok_c.reshape(len(offs), len(q)) > 0).all(axis=0)
    if ok.sum() < 3:
        return None
    return offs, vals[:, ok].mean(axis=1)


def double_dip(offs: np.ndarray, prof: np.ndarray, min_sep: float = 0.15, max_sep: float = 0.5) -> float:
    """Depth (0..1) of the dip between the two brightest peaks of a cross profile, relative
    to the weaker peak above the background (the profile's ends); 0 when single-peaked."""
    n = len(prof)
    bg = float(np.median(np.r_[prof[:3], prof[-3:]]))
    i1 = int(np.argmax(prof))
    best = 0.0
    for j in range(1, n - 1):
        if not (prof[j] >= prof[j - 1] and prof[j] >= prof[j + 1]):
            continue
        sep = abs(offs[j] - offs[i1])
        if sep < min_sep or sep > max_sep:
            continue
        lo, hi = sorted((i1, j))
        valley = float(prof[lo : hi + 1].min())
        weak = float(min(prof[i1], prof[j]))
        if weak - bg <= 10.0:
            continue
        best = max(best, (weak - valley) / (weak - bg))
    return best


def merge_doubles(items: list[dict], cfg) -> list[dict]:
    """Merge chains running parallel within ``double_max_sep`` into one double line
    (the longer one moves halfway towards the shorter where they run side by side)."""
    items = sorted(items, key=lambda it: -it["length"])
    out: list[dict] = []
    sep = cfg.double_max_sep
    for it in items:
        q = shapely.points(resample_polyline(it["line"], 0.5))
        il = LineString(it["line"])
        ib = il.buffer(sep).bounds
        for o in out:
            ob = o["bounds"]
            if ob[0] > ib[2] or ob[2] < ib[0] or ob[1] > ib[3] or ob[3] < ib[1]:
                continue
            dists = shapely.distance(q, LineString(o["line"]))
            near = dists <= sep
            if near.mean() < 0.6 or np.median(dists[near]) < 0.08:
                continue
            pts = shapely.points(o["line"])
            sel = shapely.distance(pts, il) <= sep
            if sel.any():
                proj = shapely.line_interpolate_point(il, shapely.line_locate_point(il, pts[sel]))
                o["line"] = o["line"].copy()
                o["line"][sel] = (o["line"][sel] + shapely.get_coordinates(proj)) / 2.0
            o["double"] = True
            o["yellow_votes"] += it["yellow_votes"]
            o["paint_votes"] += it["paint_votes"]
            break
        else:
            it["bounds"] = il.buffer(sep).bounds
            out.append(it)
    return out


def divider_elements(items: list[dict], d: dict, g, visited: np.ndarray, crossings, cfg) -> tuple[list, int]:
    """Divider elements ``("divider", LineString, attributes, confidence)`` of the merged
    candidates: ends carried on to the edge of the ``visited`` area (not across a
    crossing), smoothed, style (a solid line whose cross profile dips is a double one),
    colour, coverage and width; and the number of ends extended."""
    gray = d["gray"].astype(np.float32)
    seen_u8 = (d["seen"] > 0).view(np.uint8)
    blocked = fill_polys(visited.shape, g, [c.buffer(0.5) for c in crossings]).astype(np.uint8) if crossings else None
    elements, n_extended = [], 0
    for it in items:
        cov = it["painted"] / it["length"]
        dashed = cov < cfg.solid_coverage
        line, k = extend_to_unseen(it["line"], visited, blocked, g, cfg.extend_dashed if dashed else cfg.extend_solid)
        n_extended += k
        line = smooth_polyline(line, cfg.smooth_sigma, cfg.vertex_spacing)
        dip = None
        if cov >= cfg.solid_coverage and not it["double"]:
            pr = cross_profile(gray, seen_u8, g, line)
            if pr is not None:
                dip = double_dip(*pr)
                it["double"] = dip >= cfg.double_dip
        style = "double" if it["double"] else ("solid" if cov >= cfg.solid_coverage else "dashed")
        yel = it["yellow_votes"] / max(it["paint_votes"], 1.0)
        attrs = {"style": style, "color": "yellow" if yel >= 0.5 else "white", "coverage": round(cov, 3),
                 "width": round(min(it["width"], 1.0), 3), "pieces": it["pieces"], "length_m": round(it["length"], 2)}
        conf = confidence(it["length"], it["support"], 12.0)
        elements.append(("divider", LineString(line), attrs, conf))
    return elements, n_extended
