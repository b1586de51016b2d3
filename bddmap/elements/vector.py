"""Vectorization of the accumulated ground evidence into map elements (the elements stage).

Input: an :class:`bddmap.elements.detect.EvidenceGrid` (0.1 m world cells with
visit / paint / yellow counts and mean ground, chroma and grey) and the clip's poses.
Output: ``bddmap.core.annotation.Element`` instances in the world frame.  The method,
its parameters (``bddmap.elements.stage.ElementsConfig``) and the attributes are
documented in ``data_spec/elements.md``; in short:

1. paint cells (seen by ``min_visits`` frames, painted in ``paint_ratio`` of them)
   -> 8-connected pieces -> centre lines (:func:`paint_pieces`: geodesic distance from
   one end, cells averaged per 0.5 m; short pieces are principal-axis segments);
2. groups of parallel wide stripes -> pedestrian crossings (:func:`crossings_at_ratios`: also at
   stricter paint cuts, where smeared votes join the stripes);
3. pieces linked across gaps along their direction (:func:`link_pieces`);
4. the road surface (:func:`road_like`, :func:`edge_bands`, :func:`road_mask`):
   grey, dark ground connected to the driven path, cut off beyond the outermost
   solid lines (shadows on the sidewalk look like asphalt);
5. dividers: worn yellow lines added (:func:`faded_yellow`), chains inside the road, doubles merged, style / colour measured, ends
   carried on to the edge of the seen area (:func:`extend_to_unseen`);
6. boundaries: the road's outline where its outside was seen (:func:`boundaries_from_road`),
   moved onto the strongest step of the ground across it (:func:`refine_edge`: the asphalt's edge);
7. every line smoothed along its arc length and resampled every ``vertex_spacing`` m, then
   Douglas-Peucker simplified to ``simplify_tolerance`` (0.1 m): a straight line keeps its ends.

The steps live in :mod:`.pieces` (1, 3), :mod:`.crossings` (2), :mod:`.road` (4, 6),
:mod:`.dividers` (5) and :mod:`.polyline` (shared helpers, 7); this module runs them.

Convention: rasters are the evidence grid's written extent (``EvidenceGrid.grid()``,
a ``PixelmapGrid``: cell (u = col, v = row) at world ``(x0 + r u, y0 - r v)``).
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np
from shapely.geometry import LineString, Polygon

from ..core.annotation import Element
from .crossings import crossings_at_ratios
from .dividers import divider_chains, divider_elements, faded_yellow, merge_doubles, on_road, solid_lines
from .pieces import paint_pieces
from .polyline import confidence, fill_polys, resample_polyline, world_to_cells
from .road import boundary_elements, coarsen, edge_bands, road_like, road_mask


@dataclass(frozen=True)
class _Rasters:
    """The evidence as rasters: ``d`` (``EvidenceGrid.dense``) and ``paint`` on grid ``g``;
    their coarser copies ``dc``, ``paint_c`` on grid ``gc`` (``road_resolution``), with the
    driven path's cells ``path_cells`` and the road-like cells ``r0`` there."""

    g: object
    d: dict
    paint: np.ndarray
    gc: object
    dc: dict
    paint_c: np.ndarray
    path_cells: np.ndarray
    r0: np.ndarray


def _rasters(grid, poses: np.ndarray, cfg) -> tuple[_Rasters, dict]:
    """The paint cells and the road-like cells of an evidence grid; and the first stats."""
    g = grid.grid()
    res = g.resolution
    d = grid.dense(cfg.min_visits)
    seen = d["seen"] > 0
    paint = seen & (d["paint"] >= int(round(255 * cfg.paint_ratio)))
    # path cells (for the road surface)
    P = poses[np.all(np.isfinite(poses), axis=1)]
    path = resample_polyline(P[:, :2], 0.5) if len(P) >= 2 else P[:, :2]
    # the ground 3-6 m ahead of the car: the asphalt reference when the path itself was
    # hardly seen (a short clip: the ground under the car is seen before it gets there)
    ahead = [P[:, :2] + dist * np.c_[np.cos(P[:, 2]), np.sin(P[:, 2])] for dist in (3.0, 4.5, 6.0)]
    # the road surface is worked out on coarser cells (road_resolution): 4x fewer at 0.2 m
    fr = max(1, int(round(cfg.road_resolution / res)))
    dc, paint_c, gc = coarsen(d, paint, g, fr)
    path_cells = world_to_cells(gc, path)
    ref_cells = np.unique(np.round(world_to_cells(gc, np.vstack(ahead))), axis=0)  # each cell once (stops)
    r0, rinfo = road_like(dc, paint_c, path_cells, cfg, ref_cells, gc.resolution)
    stats: dict = {"paint_m2": round(float(paint.sum()) * res * res, 1), **rinfo}
    return _Rasters(g, d, paint, gc, dc, paint_c, path_cells, r0), stats


def _road(ras: _Rasters, items: list[dict], crossings, cfg, stats: dict) -> np.ndarray:
    """The road surface (on ``ras.gc``): road-like cells minus the bands beyond the
    outermost solid lines, connected to the driven path."""
    bands, binfo, paved = edge_bands(ras.r0 | ras.paint_c, ras.gc, solid_lines(items, cfg), cfg, crossings,
                                     ras.d, ras.g, stats.get("asphalt_grey"))
    stats["edge_lines"] = binfo
    forbidden = fill_polys(ras.r0.shape, ras.gc, bands)
    r0 = ras.r0 | (fill_polys(ras.r0.shape, ras.gc, paved) & (ras.dc["seen"] > 0)) if paved else ras.r0
    res_c = ras.gc.resolution
    road = road_mask(r0, forbidden, ras.path_cells, cfg, res_c)
    stats["road_m2"] = round(float(road.sum()) * res_c * res_c, 1)
    return road


def _crossing_elements(crossings: list[Polygon]) -> list:
    return [("ped_crossing", poly, {"style": "zebra"}, confidence(poly.area, 0.8, 6.0)) for poly in crossings]


def _pieces(cells: np.ndarray, g, cfg) -> list[dict]:
    """The paint pieces of ``cells`` (:func:`paint_pieces`) at least ``min_piece_length`` long."""
    res = g.resolution
    _, pieces = paint_pieces(cells, g, max(2, int(round(cfg.min_piece_length * 0.1 / (res * res)))))
    return [p for p in pieces if p["length"] >= cfg.min_piece_length]


def vectorize(grid, poses: np.ndarray, cfg) -> tuple[list[Element], dict]:
    """Elements (dividers, ped_crossings, boundaries) of an evidence grid; plus stats."""
    ras, stats = _rasters(grid, poses, cfg)
    res = ras.g.resolution
    pieces = _pieces(ras.paint, ras.g, cfg)
    stats["pieces"] = len(pieces)
    seen = ras.d["seen"] > 0
    crossings, used = crossings_at_ratios(
        pieces, lambda r: _pieces(seen & (ras.d["paint"] >= int(round(255 * r))), ras.g, cfg), cfg, ras.d, ras.g)
    line_pieces = [p for i, p in enumerate(pieces) if i not in used]
    items = divider_chains(line_pieces, ras.d, crossings, res, cfg)
    road = _road(ras, items, crossings, cfg, stats)
    faded = faded_yellow(ras.d, ras.paint, road, ras.g, ras.gc, crossings, cfg)
    if faded.any():  # worn yellow lines: their pieces join the dividers' (not the road's edge lines)
        stats["faded_yellow_m2"] = round(float(faded.sum()) * res * res, 1)
        # faded cells lie apart from the paint (faded_clearance): their pieces are pieces of their own
        more = _pieces(faded, ras.g, cfg)
        if more:
            d_yellow = {**ras.d, "yellow": np.where(faded, np.uint8(255), ras.d["yellow"])}
            items = divider_chains(line_pieces + more, d_yellow, crossings, res, cfg)
    kept, stats["dividers_off_road"] = on_road(items, road, ras.gc, cfg)
    visited = (ras.d["visits"] > 0).astype(np.uint8)
    dividers, stats["divider_ends_extended"] = divider_elements(merge_doubles(kept, cfg), ras.d, ras.g, visited,
                                                                crossings, cfg)
    elements = dividers + _crossing_elements(crossings)
    elements += boundary_elements(road, ras.dc["seen"] > 0, ras.gc, visited, ras.g, cfg, stats, ras.d)
    out = [Element(id=f"e{i:04d}", cls=c, geometry=geom, attributes=a, confidence=round(conf, 4))
           for i, (c, geom, a, conf) in enumerate(elements)]
    return _simplified(out, cfg.simplify_tolerance, stats), stats


def _simplified(elements: list[Element], tol: float, stats: dict) -> list[Element]:
    """Every line Douglas-Peucker simplified to ``tol`` m (its ends kept: a dash end or a line's end
    stays where it was; a corner deviating more than ``tol`` stays): what a reviewer drags is a
    few vertices, not one every ``vertex_spacing``.  Records vertices per 100 m before and after."""
    lines = [e for e in elements if isinstance(e.geometry, LineString)]
    length = sum(e.geometry.length for e in lines)
    before = sum(len(e.geometry.coords) for e in lines)
    if tol > 0:
        elements = [replace(e, geometry=e.geometry.simplify(tol, preserve_topology=False))
                    if isinstance(e.geometry, LineString) else e for e in elements]
    after = sum(len(e.geometry.coords) for e in elements if isinstance(e.geometry, LineString))
    if length > 0:
        stats["vertices_per_100m"] = {"before": round(100 * before / length, 2), "after": round(100 * after / length, 2)}
    return elements


__all__ = ["vectorize"]
