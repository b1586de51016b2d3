"""Paint on the synthetic roads: lane lines, zebra crossings, asphalt patches and shadows.

``Painter`` turns the roads of ``world.py`` into the painted ``layers`` (shapely
polygons that ``texture.py`` draws) and the labelled ``elements`` (divider /
ped_crossing) a map annotator would draw.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np
import shapely
from shapely.geometry import LineString, Polygon
from shapely.ops import unary_union

from .path import Path

if TYPE_CHECKING:  # type hints only: world.py builds on this module
    from .world import Junction, Road

DASH_M = 3.0  # dash length of broken lane lines (m)
GAP_M = 9.0  # gap between dashes (m)
CROSSING_DEPTH_M = 3.0  # zebra crossing size along the road (m)


def band_polygon(path: Path, s0: float, s1: float, d: float, width: float) -> Polygon:
    """Polygon of a band of ``width`` centred at offset ``d`` between arc lengths s0 and s1."""
    s = path.sample_s(s0, s1)
    left = path.offset_points(s, d + width / 2.0)
    right = path.offset_points(s, d - width / 2.0)
    return Polygon(np.vstack([left, right[::-1]]))


def offset_line(path: Path, s0: float, s1: float, d: float) -> LineString:
    return LineString(path.offset_points(path.sample_s(s0, s1), d))


def _subtract_intervals(lo: float, hi: float, cuts: list[tuple[float, float]]) -> list[tuple[float, float]]:
    out = [(lo, hi)]
    for a, b in sorted(cuts):
        nxt = []
        for x, y in out:
            if b <= x or a >= y:
                nxt.append((x, y))
            else:
                if a > x:
                    nxt.append((x, a))
                if b < y:
                    nxt.append((b, y))
        out = nxt
    return [(x, y) for x, y in out if y - x > 2.0]


def _arc_length_map(path: Path, s0: float, s1: float, d: float):
    """(s samples, arc length along the offset line at those samples)."""
    n = max(2, int(np.ceil((s1 - s0) / 0.25)) + 1)
    s = np.linspace(s0, s1, n)
    p = path.offset_points(s, d)
    sig = np.concatenate([[0.0], np.cumsum(np.hypot(*np.diff(p, axis=0).T))])
    return s, sig


class Painter:
    """Collects the painted layers and the labelled elements of the world's roads, drawing every
    random choice (widths, dash phases, stripe sizes, patches, shadows) from ``rng`` in order."""

    def __init__(self, rng: np.random.Generator, shadows: bool, edge_lines: bool = True):
        self.rng = rng
        self.shadows = shadows
        self.edge_lines = edge_lines  # False: no solid edge lines (they draw nothing random: the rest is unchanged)
        self.elements: list[tuple[str, object, dict]] = []
        self.layers: dict[str, list] = {k: [] for k in ("paint_white", "paint_yellow", "patch_dark", "patch_light", "shadow")}
        self.paint = {"dash_width": float(rng.uniform(0.10, 0.15)), "edge_width": float(rng.uniform(0.12, 0.20))}

    def paint_roads(self, roads: list[Road], junctions: list[Junction]) -> None:
        """Lane lines of every road (cut at the junctions), then the zebra crossings of every junction."""
        for road in roads:
            self.markings(road, [j.cut[road.name] for j in junctions if road.name in j.cut])
        for j in junctions:
            for road, s_c in ((roads[0], j.s_spine), (j.cross, 0.0)):
                a = j.approach[road.name]
                for side in (-1, 1):
                    self.crossing(road, s_c + side * a, s_c + side * (a + CROSSING_DEPTH_M), j.name)

    def markings(self, road: Road, cuts: list[tuple[float, float]]):
        """Lane lines, centre line and edge lines of one road, outside the ``cuts`` intervals."""
        rng, P = self.rng, road.path
        pieces = _subtract_intervals(road.s_min, road.s_max, cuts)
        dw, ew = self.paint["dash_width"], self.paint["edge_width"]
        lines = []  # (offset, kind, colour)
        if road.two_way:
            lines.append((0.0, "double", "yellow"))
            lines += [(road.right_edge + k * road.lane_width, "dashed", "white") for k in range(1, road.n_fwd)]
            lines += [(k * road.lane_width, "dashed", "white") for k in range(1, road.n_back)]
            lines += [(road.right_edge, "solid", "white"), (road.left_edge, "solid", "white")]
        else:
            lines += [(road.right_edge + k * road.lane_width, "dashed", "white") for k in range(1, road.n_fwd)]
            lines += [(road.right_edge, "solid", "white"), (road.left_edge, "solid", "yellow")]
        if not self.edge_lines:
            lines = [ln for ln in lines if ln[1] != "solid"]
        for d, kind, colour in lines:
            layer = self.layers["paint_yellow" if colour == "yellow" else "paint_white"]
            for s0, s1 in pieces:
                geom = offset_line(P, s0, s1, d)
                attrs = {"style": kind, "color": colour, "road": road.name, "offset": round(d, 4)}
                if kind == "solid":
                    layer.append(band_polygon(P, s0, s1, d, ew))
                    attrs["width"] = round(ew, 4)
                elif kind == "double":
                    sep = float(rng.uniform(0.10, 0.20))
                    off = (sep + dw) / 2.0
                    layer.append(band_polygon(P, s0, s1, d - off, dw))
                    layer.append(band_polygon(P, s0, s1, d + off, dw))
                    attrs.update(width=round(dw, 4), separation=round(sep, 4))
                else:
                    s_arr, sig = _arc_length_map(P, s0, s1, d)
                    period = DASH_M + GAP_M
                    phase = float(rng.uniform(0.0, period))
                    if sig[-1] < phase + DASH_M:
                        phase = 0.0
                    starts = np.arange(phase, sig[-1] - DASH_M + 1e-9, period)
                    for a in starts:
                        sa, sb = np.interp([a, a + DASH_M], sig, s_arr)
                        layer.append(band_polygon(P, float(sa), float(sb), d, dw))
                    attrs.update(width=round(dw, 4), dash_m=DASH_M, gap_m=GAP_M, phase_m=round(phase, 4))
                self.elements.append(("divider", geom, attrs))

    def crossing(self, road: Road, s_near: float, s_far: float, name: str):
        """Zebra (continental) stripes across ``road`` between arc lengths s_near..s_far."""
        P = road.path
        bw = float(self.rng.uniform(0.4, 0.6))
        gap = float(self.rng.uniform(0.5, 0.7))
        centre = (road.curb_left + road.curb_right) / 2.0
        kmax = int(np.floor((road.half_width - 0.35 - bw / 2.0) / (bw + gap)))
        offs = [centre + k * (bw + gap) for k in range(-kmax, kmax + 1)]
        s0, s1 = sorted((s_near, s_far))
        for o in offs:
            self.layers["paint_white"].append(band_polygon(P, s0, s1, o, bw))
        extent = 2 * kmax * (bw + gap) + bw
        poly = band_polygon(P, s0, s1, centre, extent)
        attrs = {
            "style": "zebra",
            "road": road.name,
            "junction": name,
            "stripe_width": round(bw, 4),
            "stripe_gap": round(gap, 4),
            "n_stripes": len(offs),
            "centre_on_stripe": True,
        }
        self.elements.append(("ped_crossing", poly, attrs))

    def decorations(self, roads: list[Road], area: Polygon):
        """Asphalt repair patches and (optionally) shadows of trees and buildings."""
        rng = self.rng
        for road in roads:
            length = road.s_max - road.s_min
            for _ in range(int(rng.poisson(length / 60.0))):
                s = float(rng.uniform(road.s_min, road.s_max))
                d = float(rng.uniform(road.curb_right + 1.0, road.curb_left - 1.0))
                L, W = float(rng.uniform(1.0, 6.0)), float(rng.uniform(0.6, 3.0))
                poly = band_polygon(road.path, s, min(s + L, road.s_max), d, W).intersection(area)
                layer = "patch_dark" if rng.random() < 0.6 else "patch_light"
                self.layers[layer] += polygons(poly)
            if not self.shadows:
                continue
            # trees along both sidewalks
            for side in (-1, 1):
                s = road.s_min + float(rng.uniform(0, 15))
                while s < road.s_max:
                    base = road.curb_left if side > 0 else road.curb_right
                    d = base + side * float(rng.uniform(0.5, 3.5))
                    c = road.path.offset_points(s, d)[0]
                    blobs = [
                        shapely.Point(c + rng.normal(0, 1.0, 2)).buffer(float(rng.uniform(1.0, 2.5)), quad_segs=6)
                        for _ in range(int(rng.integers(2, 5)))
                    ]
                    self.layers["shadow"] += polygons(unary_union(blobs))
                    s += float(rng.uniform(8.0, 30.0))
            # building shadows: long bands from one side reaching into the road
            for _ in range(int(rng.poisson(length / 250.0))):
                s = float(rng.uniform(road.s_min, road.s_max))
                L = float(rng.uniform(10.0, 40.0))
                side = 1 if rng.random() < 0.5 else -1
                reach = float(rng.uniform(1.0, road.half_width))
                edge = road.curb_left if side > 0 else road.curb_right
                d0, d1 = sorted((edge + side * 6.0, edge - side * reach))
                self.layers["shadow"].append(band_polygon(road.path, s, min(s + L, road.s_max), (d0 + d1) / 2, d1 - d0))


def polygons(g) -> list[Polygon]:
    """The non-empty polygons of a shapely geometry (a Polygon, a Multi- or a collection)."""
    if g.is_empty:
        return []
    if isinstance(g, Polygon):
        return [g]
    return [p for p in getattr(g, "geoms", []) if isinstance(p, Polygon) and not p.is_empty]


__all__ = ["CROSSING_DEPTH_M", "DASH_M", "GAP_M", "Painter", "band_polygon", "offset_line", "polygons"]
