"""Paint pieces of the vectorization: the paint mask's connected pieces with their centre
lines (:func:`paint_pieces`), and pieces linked across gaps into chains (:func:`link_pieces`)."""

from __future__ import annotations

import math

import cv2
import numpy as np
import shapely
from scipy.sparse import csr_matrix
from scipy.sparse.csgraph import dijkstra
from scipy.spatial import cKDTree
from shapely.geometry import LineString

from .polyline import arclen, cells_to_world, end_tangent

BIN_M = 0.5  # m of geodesic length per centre-line vertex of a piece
STRAIGHT_M = 6.0  # m: pieces up to this long are straight segments (principal axis of their cells)


class DisjointSets:
    """Union-find over hashable items (path halving): ``root(i)``, ``union(i, j)``."""

    def __init__(self, items):
        self.parent = {i: i for i in items}

    def root(self, i):
        parent = self.parent
        while parent[i] != i:
            parent[i] = parent[parent[i]]
            i = parent[i]
        return i

    def union(self, i, j) -> None:
        self.parent[self.root(i)] = self.root(j)


# =========================================================================== paint pieces
def _neighbour_edges(rr: np.ndarray, cc: np.ndarray, shape):
    """Edges of the 8-neighbour graph of the cells (rr, cc) (in row-major order):
    lists of (source cell indices, destination cell indices, lengths in cells)."""
    H, W = shape
    N = len(rr)
    lin = rr.astype(np.int64) * W + cc  # row-major: sorted
    src, dst, wts = [], [], []
    for dr, dc, w in ((0, 1, 1.0), (1, 0, 1.0), (1, 1, math.sqrt(2)), (1, -1, math.sqrt(2))):
        r2, c2 = rr + dr, cc + dc
        ok = (r2 < H) & (c2 >= 0) & (c2 < W)
        q = r2.astype(np.int64) * W + c2
        k = np.minimum(np.searchsorted(lin, q), N - 1)
        b = np.where(ok & (lin[k] == q), k, -1)
        m = b >= 0
        src.append(np.nonzero(m)[0])
        dst.append(b[m])
        wts.append(np.full(int(m.sum()), w))
    return src, dst, wts


def _geodesic_from(edges, seeds: np.ndarray, N: int) -> np.ndarray:
    """Geodesic distance (cells) of each of the N cells from the nearest of ``seeds``
    (Dijkstra from a super source linked to every seed)."""
    src, dst, wts = edges
    S = N  # super source
    s = np.concatenate(src + [np.full(len(seeds), S)])
    d = np.concatenate(dst + [seeds])
    w = np.concatenate(wts + [np.full(len(seeds), 1e-6)])
    G = csr_matrix((w, (s, d)), shape=(N + 1, N + 1))
    return dijkstra(G, directed=False, indices=S)[:N]


def _centre_line(pts: np.ndarray, s: np.ndarray) -> np.ndarray:
    """Ordered centre line (world) of a piece's cells ``pts`` (world) at geodesic lengths
    ``s`` (m) from one end: cells averaged per ``BIN_M``; a short piece (a dash) is the
    straight segment along the principal axis of its cells."""
    b = np.floor(s / BIN_M).astype(np.int64)
    nb = int(b.max()) + 1
    cnt = np.bincount(b, minlength=nb)
    ok = cnt > 0
    cx = np.bincount(b, weights=pts[:, 0], minlength=nb)[ok] / cnt[ok]
    cy = np.bincount(b, weights=pts[:, 1], minlength=nb)[ok] / cnt[ok]
    line = np.c_[cx, cy]
    if s.max() <= STRAIGHT_M or len(line) < 4:
        # short piece (a dash): a straight segment along the principal axis
        c = pts.mean(axis=0)
        u, sv, vt = np.linalg.svd(pts - c, full_matrices=False)
        t = vt[0]
        if len(line) >= 2 and float(t @ (line[-1] - line[0])) < 0:
            t = -t
        pr = (pts - c) @ t
        return np.vstack([c + pr.min() * t, c + pr.max() * t])
    # extend the ends along the line to the extreme cells (bin means sit ~BIN_M/2 inside)
    ends = []
    for end, nb_ in ((line[0], line[min(2, len(line) - 1)]), (line[-1], line[max(-3, -len(line))])):
        t = end - nb_
        t /= max(np.hypot(*t), 1e-9)
        reach = float(((pts - end) @ t).max())
        ends.append(end + max(reach, 0.0) * t)
    return np.vstack([ends[0], line, ends[1]])


def paint_pieces(paint: np.ndarray, grid, min_area_cells: int):
    """Label the paint mask (8-connected).  Returns (labels, list of piece dicts with
    ``label``, ``rows``, ``cols``, ``line`` (ordered world polyline), ``length`` (m),
    ``width`` (m), ``area`` (m^2))."""
    n, labels, stats, _ = cv2.connectedComponentsWithStats(paint.astype(np.uint8), connectivity=8)
    keep = np.zeros(n, bool)
    keep[1:] = stats[1:, cv2.CC_STAT_AREA] >= min_area_cells
    lab = np.where(keep[labels], labels, 0)
    rr, cc = np.nonzero(lab)
    N = len(rr)
    if N == 0:
        return lab, []
    edges = _neighbour_edges(rr, cc, lab.shape)
    lbl = lab[rr, cc]
    order = np.argsort(lbl, kind="stable")
    ul, first = np.unique(lbl[order], return_index=True)
    d1 = _geodesic_from(edges, order[first], N)
    # farthest cell of each piece from its seed = one end
    ends = []
    bounds = np.r_[first, N]
    for k in range(len(ul)):
        idx = order[bounds[k] : bounds[k + 1]]
        ends.append(idx[np.argmax(d1[idx])])
    d2 = _geodesic_from(edges, np.array(ends, np.int64), N)
    res = grid.resolution
    xy = cells_to_world(grid, rr, cc)
    pieces = []
    for k in range(len(ul)):
        idx = order[bounds[k] : bounds[k + 1]]
        line = _centre_line(xy[idx], d2[idx] * res)
        length = float(arclen(line)[-1])
        area = len(idx) * res * res
        pieces.append({
            "label": int(ul[k]), "rows": rr[idx], "cols": cc[idx], "line": line,
            "length": max(length, res), "area": area, "width": area / max(length, res),
        })
    return lab, pieces


# =========================================================================== linking
def _link_candidates(lines: list[np.ndarray], cfg, obstacles, tangent_reach: float = 1.5) -> list[tuple[float, int, int]]:
    """Candidate links between piece ends (end 2i = start of piece i, 2i+1 = its end),
    as (cost, end a, end b), cheapest first; each end's direction over its last ``tangent_reach`` m."""
    obst = shapely.STRtree(list(obstacles)) if len(obstacles) else None
    ends = np.array([[l[0], l[-1]] for l in lines]).reshape(-1, 2)  # end 2i = start of i, 2i+1 = end of i
    tang = np.array([[end_tangent(l, False, tangent_reach), end_tangent(l, True, tangent_reach)] for l in lines]).reshape(-1, 2)
    tree = cKDTree(ends)
    pairs = tree.query_pairs(cfg.link_gap, output_type="ndarray")
    cos_max = math.cos(math.radians(cfg.link_angle_deg))
    cands = []
    for a, b in pairs:
        if a // 2 == b // 2:
            continue
        v = ends[b] - ends[a]
        g = float(np.hypot(*v))
        ta, tb = tang[a], tang[b]
        if g < 1.5:
            # touching ends: the gap's own direction is noise; the pieces must continue
            # each other (anti-parallel outward tangents, b close to a's line)
            mid = ta - tb
            mid /= max(np.hypot(*mid), 1e-12)
            miss = abs(float(v[0] * mid[1] - v[1] * mid[0]))
            if float(ta @ -tb) > cos_max and miss <= cfg.link_lateral:
                cands.append((miss, a, b))
            continue
        u = v / g
        if float(ta @ u) < cos_max or float(tb @ -u) < cos_max:
            continue
        # arc consistency: the chord bisects the end tangents
        mid = ta - tb
        mid /= max(np.hypot(*mid), 1e-12)
        miss = g * abs(float(u[0] * mid[1] - u[1] * mid[0]))
        turn = math.degrees(math.acos(float(np.clip(ta @ -tb, -1.0, 1.0))))
        if miss > cfg.link_lateral + 0.01 * g or turn > math.degrees(g / 25.0) + 6.0:
            continue
        if obst is not None and len(obst.query(LineString([ends[a], ends[b]]), predicate="intersects")):
            continue
        cands.append((miss + 0.02 * g, a, b))
    cands.sort()
    return cands


def _accept_links(cands, n: int) -> dict[int, int]:
    """Links taken cheapest first, each end at most once and no loop: {end: linked end}."""
    used = np.zeros(2 * n, bool)
    sets = DisjointSets(range(n))
    nxt = {}
    for _, a, b in cands:
        if used[a] or used[b] or sets.root(a // 2) == sets.root(b // 2):
            continue
        used[a] = used[b] = True
        sets.union(a // 2, b // 2)
        nxt[a] = b
        nxt[b] = a
    return nxt


def _walk_chains(nxt: dict[int, int], n: int) -> list[list[tuple[int, bool]]]:
    """The chains of linked pieces, each walked from one free end."""
    chains, seen = [], np.zeros(n, bool)
    for i in range(n):
        if seen[i]:
            continue
        # walk to one free end of this chain
        e = 2 * i
        guard = 0
        while e in nxt and guard <= 2 * n:
            o = nxt[e]
            e = o ^ 1  # the other end of the neighbouring piece
            guard += 1
        # e is a free end: start there, walking forward
        chain = []
        cur = e
        while True:
            p = cur // 2
            if seen[p]:
                break
            seen[p] = True
            rev = cur % 2 == 1  # entering at its end -> reversed
            chain.append((p, rev))
            out = cur ^ 1
            if out not in nxt:
                break
            cur = nxt[out]
        chains.append(chain)
    return chains


def link_pieces(lines: list[np.ndarray], cfg, obstacles=(), also: tuple[list[np.ndarray], float] | None = None
                ) -> list[list[tuple[int, bool]]]:
    """Chains of pieces: each a list of (piece index, reversed?) in order along the line.

    No link crosses one of ``obstacles`` (polygons: pedestrian crossings -- lines end at
    junctions, they do not continue across them).  ``also``: (another view of the same pieces,
    one per piece, the reach in m of its end directions); a link either view allows is a
    candidate (the cheaper cost counts)."""
    n = len(lines)
    if n == 0:
        return []
    cands = _link_candidates(lines, cfg, obstacles)
    if also is not None:
        if len(also[0]) != n:
            raise ValueError(f"link_pieces: {len(also[0])} pieces in the second view, {n} in the first")
        best: dict[tuple[int, int], float] = {}
        for cost, a, b in cands + _link_candidates(also[0], cfg, obstacles, also[1]):
            key = (min(a, b), max(a, b))
            best[key] = min(cost, best.get(key, np.inf))
        cands = sorted((c, a, b) for (a, b), c in best.items())
    return _walk_chains(_accept_links(cands, n), n)
