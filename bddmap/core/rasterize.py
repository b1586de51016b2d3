"""Semantic BEV masks of an annotation (HDMapNet conventions), shared by NeMO and the benchmark.

One rasterizer serves every grid: the ego-centric BEV grid of a frame
(:func:`bev_masks`, :func:`bev_masks_batch`), a north-up world raster of the
whole clip (:func:`scene_masks`), or any affine grid (:func:`rasterize`).

Convention:
    Output masks are ``(4, rows, cols)`` uint8 in {0, 1}; channels in this order
    everywhere: 0 background, 1 divider, 2 ped_crossing, 3 boundary
    (``CHANNELS``; class id ``k`` of ``bddmap.core.annotation.CLASSES`` is channel
    ``k + 1``).  Cell ``(row v, col u)`` has its centre at grid coordinates
    ``(u, v)`` (OpenCV pixel-centre convention, ``data_spec/frames.md``);
    ``grid_from_world`` is the 3x3 affine that maps world ``(x, y, 1)`` to
    ``(u, v, 1)``.

HDMapNet conventions (``Tsinghua-MARS-Lab/HDMapNet``, ``data/rasterize.py`` and
``data/dataset.py``; their nuScenes setting is 0.15 m cells, ``thickness=5``):

* every element is drawn as a line of HDMapNet's ``thickness=5`` (nominally
  0.75 m at 0.15 m).  Widths are OpenCV's: ``cv2.polylines`` paints
  ``thickness`` t as ``painted_width(t)`` cells across an axis-aligned line
  (1 -> 1, 2 -> 3, 3 -> 5, 4 -> 5, 5 -> 7, 9 -> 11): we pass the number HDMapNet
  passes, so the lines are HDMapNet's, about 1.05 m wide at 0.15 m;
* ``subpixel=True`` (the default) paints each line as the band of that width at
  its exact place: the cells whose centre lies within ``painted_width(t) / 2``
  of the line (a shapely buffer with round caps and joins, filled by an exact
  centre-inside scanline, nonzero winding), the same width at every angle and
  sub-cell offset; filled polygons are filled by the same rule.  Across a
  line along cell centres this paints HDMapNet's cells.  ``subpixel=False`` is
  HDMapNet's own drawing: vertices snapped to whole cells (their ``np.int32``
  cast) and ``cv2.polylines`` (``LINE_8``), which tilts bands between snapped
  ends and lowers what a perfect 0.15 m map averaged to 0.3 m can score
  against the 0.3 m truth (``scripts/bench_raster_ceiling.py``,
  ``docs/measurements.md``); use it to reproduce HDMapNet's masks bit for bit;
* a pedestrian crossing is drawn as lines, not as an area: ``"outline"`` (the
  default) draws its whole boundary ring (HDMapNet's ``ped_geoms_to_vectors``,
  MapTR); ``"edges"`` draws only the two longest edges (HDMapNet's released
  ``get_ped_crossing_line``); ``"filled"`` fills the polygon;
* ``labels="onehot"`` (the default) applies HDMapNet's ``overlap_filter``: the
  footprint of a class drawn ``thickness + 4`` px wide erases every lower class,
  priority boundary > ped_crossing > divider, so each cell has exactly one of
  the four channels set (background where no class is).  ``"multilabel"`` draws
  every class independently (a cell may carry several classes; background is
  set only where no class is).  :func:`to_index` turns either into one
  ``(rows, cols)`` label map (the highest class set wins).

Geometry is vectorized: one ``shapely.transform`` moves all geometries into
grid coordinates, one ``shapely.intersection`` clips them to the grid box
(padded by the line half-width, so lines just outside still paint their edge).

Example:
    >>> from shapely.geometry import LineString
    >>> from bddmap.core.annotation import Annotation, Element
    >>> from bddmap.core.geometry import BevGrid, GeoOrigin
    >>> ann = Annotation("c", GeoOrigin(0, 0), (Element("e0", "divider", LineString([(5, -10), (5, 10)])),))
    >>> m = bev_masks(ann, (0.0, 0.0, 0.0), BevGrid())   # a line 5 m ahead, across the road
    >>> m.shape, int(m[1, 200 - 34, 100])                  # row of x = 5 m: 200 - 5 / 0.15 - 0.5
    ((4, 200, 200), 1)
"""

from __future__ import annotations

from dataclasses import asdict, dataclass
from typing import Iterable

import cv2
import numpy as np
import shapely
from shapely.geometry import LineString, Polygon, box

from .annotation import CLASSES, Annotation, Element
from .geometry import BevGrid, PixelmapGrid, inverse, world_from_ego

__all__ = [
    "CHANNELS",
    "RasterStyle",
    "bev_footprint_world",
    "bev_masks",
    "bev_masks_batch",
    "footprint_mask",
    "grid_from_world_bev",
    "pack_masks",
    "painted_width",
    "rasterize",
    "scene_grid",
    "scene_masks",
    "scene_visibility",
    "to_index",
    "to_onehot",
    "unpack_masks",
]

#: Mask channels, in order (HDMapNet layout).
CHANNELS = ("background",) + CLASSES

_SHIFT = 4  # fractional bits of the footprint polygons (cv2.fillPoly)


@dataclass(frozen=True)
class RasterStyle:
    """How elements become masks (defaults: HDMapNet's widths, crossings and overlap filter; lines as exact
    bands, ``subpixel=False`` for HDMapNet's own snapped drawing)."""

    thickness: int = 5  # line width in cells of the target grid (HDMapNet: 5 at 0.15 m = 0.75 m)
    ped_crossing: str = "outline"  # "outline" (boundary ring) | "edges" (two longest edges) | "filled"
    labels: str = "onehot"  # "onehot" (HDMapNet overlap_filter) | "multilabel"
    subpixel: bool = True  # True: exact isotropic bands (the default); False: HDMapNet's snapped cv2.polylines

    def __post_init__(self):
        if int(self.thickness) != self.thickness or self.thickness < 1:
            raise ValueError(f"thickness must be a positive whole number of cells, got {self.thickness!r}")
        if self.ped_crossing not in ("outline", "edges", "filled"):
            raise ValueError(f"ped_crossing must be outline, edges or filled, got {self.ped_crossing!r}")
        if self.labels not in ("onehot", "multilabel"):
            raise ValueError(f"labels must be onehot or multilabel, got {self.labels!r}")

    def to_json(self) -> dict:
        return asdict(self)


# --------------------------------------------------------------------------- geometry
def _elements(ann: Annotation | Iterable[Element]) -> list[Element]:
    return list(ann.elements) if isinstance(ann, Annotation) else list(ann)


def _longest_edges(poly: Polygon, n: int = 2) -> list[LineString]:
    c = np.asarray(poly.exterior.coords)
    seg = np.stack([c[:-1], c[1:]], axis=1)  # (E, 2, 2)
    length = np.hypot(*(seg[:, 1] - seg[:, 0]).T)
    return [LineString(seg[i]) for i in np.argsort(length)[::-1][:n]]


def _class_geometries(elements: list[Element], style: RasterStyle):
    """Per class id: (line geometries, polygon geometries to fill), world frame."""
    lines: list[list] = [[] for _ in CLASSES]
    fills: list[list] = [[] for _ in CLASSES]
    for e in elements:
        k = e.class_id
        g = e.geometry
        if isinstance(g, Polygon):
            if style.ped_crossing == "filled":
                fills[k].append(g)
            elif style.ped_crossing == "edges":
                lines[k].extend(_longest_edges(g))
            else:
                lines[k].append(g.boundary)
        else:
            lines[k].append(g)
    return lines, fills


def _affine(grid_from_world) -> tuple[np.ndarray, np.ndarray]:
    m = np.asarray(grid_from_world, dtype=float)
    if m.shape != (3, 3) or not np.allclose(m[2], [0.0, 0.0, 1.0]):
        raise ValueError("grid_from_world must be a 3x3 affine matrix (last row 0 0 1)")
    return m[:2, :2], m[:2, 2]


def _to_grid(geoms: list, grid_from_world, clip_box) -> np.ndarray:
    """Transform world geometries into grid coordinates and clip them; returns their parts."""
    if not geoms:
        return np.empty(0, dtype=object)
    A, t = _affine(grid_from_world)
    arr = shapely.transform(np.asarray(geoms, dtype=object), lambda c: c @ A.T + t)
    hit = shapely.intersects(arr, clip_box)
    if not hit.any():
        return np.empty(0, dtype=object)
    clipped = shapely.intersection(arr[hit], clip_box)
    parts = shapely.get_parts(clipped)
    return parts[~shapely.is_empty(parts)]


def _split_coords(parts: np.ndarray) -> list[np.ndarray]:
    if len(parts) == 0:
        return []
    coords, idx = shapely.get_coordinates(parts, return_index=True)
    cuts = np.flatnonzero(np.diff(idx)) + 1
    return np.split(coords, cuts)


def _snap(pts: np.ndarray) -> np.ndarray:
    """Nearest cell centre (HDMapNet's int32 cast); ties (x.5, common for synthetic axis-aligned
    lines) go up consistently even after float noise from clipping."""
    return np.floor(pts + (0.5 + 1e-6)).astype(np.int32)


def painted_width(thickness: int) -> int:
    """Cells ``cv2.polylines`` paints across an axis-aligned line of ``thickness`` (1, 3, 5, 5, 7, ...)."""
    t = int(thickness)
    return 1 if t <= 1 else 2 * ((t + 1) // 2) + 1


def _scanfill(shape, polys) -> np.ndarray:
    """``(rows, cols)`` bool: cells whose centre ``(u, v)`` lies inside the union of ``polys``.

    An exact scanline fill (nonzero winding over consistently oriented rings, so
    overlapping polygons add and holes stay empty), half-open on both axes: a
    centre on an edge of larger ``u`` or ``v`` is inside, on one of smaller
    ``u`` or ``v`` outside (ties go up, like the snapped rule's rounding).
    """
    rows, cols = int(shape[0]), int(shape[1])
    polys = [p for p in polys if shapely.get_type_id(p) == 3 and not p.is_empty]
    if not polys:
        return np.zeros((rows, cols), bool)
    rings = shapely.get_rings(shapely.orient_polygons(np.asarray(polys, dtype=object)))
    xy, ring = shapely.get_coordinates(rings, return_index=True)
    same = ring[1:] == ring[:-1]  # consecutive vertices of one ring are an edge (rings are closed)
    p0, p1 = xy[:-1][same], xy[1:][same]
    dy = p1[:, 1] - p0[:, 1]
    p0, p1, dy = p0[dy != 0], p1[dy != 0], dy[dy != 0]
    lo = np.maximum(np.floor(np.minimum(p0[:, 1], p1[:, 1])) + 1, 0).astype(np.int64)
    hi = np.minimum(np.floor(np.maximum(p0[:, 1], p1[:, 1])) + 1, rows).astype(np.int64)  # rows lo <= v < hi
    n = np.maximum(hi - lo, 0)
    if not n.any():
        return np.zeros((rows, cols), bool)
    e = np.repeat(np.arange(len(n)), n)
    v = lo[e] + (np.arange(len(e)) - np.repeat(np.cumsum(n) - n, n))
    x = p0[e, 0] + (v - p0[e, 1]) * (p1[e, 0] - p0[e, 0]) / dy[e]
    u = np.clip(np.floor(x) + 1, 0, cols).astype(np.int64)  # the winding changes from this cell on
    idx = v * (cols + 1) + u
    up = dy[e] > 0
    diff = (np.bincount(idx[up], minlength=rows * (cols + 1)).astype(np.int32)
            - np.bincount(idx[~up], minlength=rows * (cols + 1)).astype(np.int32))
    winding = np.cumsum(diff.reshape(rows, cols + 1), axis=1, dtype=np.int32)[:, :cols]
    return winding != 0


def _draw(shape, line_parts, fill_parts, thickness: int, subpixel: bool, fill_margin: int = 0) -> np.ndarray:
    """One binary channel: polylines of ``thickness`` and filled polygons (+ an outline of
    ``fill_margin`` px, used for the overlap filter)."""
    lines = [p for p in line_parts if shapely.get_type_id(p) in (1, 2)]  # LineString, LinearRing
    if subpixel:
        polys = list(shapely.buffer(np.asarray(lines, dtype=object), painted_width(thickness) / 2.0, quad_segs=8))
        fills = [p for p in fill_parts if shapely.get_type_id(p) == 3]
        if fill_margin and fills:
            fills = list(shapely.buffer(np.asarray(fills, dtype=object), painted_width(fill_margin) / 2.0, quad_segs=8))
        polys = [q for g in polys + fills for q in shapely.get_parts(g)]
        return _scanfill(shape, polys).astype(np.uint8)
    img = np.zeros(shape, np.uint8)
    pts = [_snap(c) for c in _split_coords(np.asarray(lines, dtype=object)) if len(c) >= 2]
    if pts:
        cv2.polylines(img, pts, False, 1, thickness=int(thickness), lineType=cv2.LINE_8)
    for poly in fill_parts:
        if shapely.get_type_id(poly) != 3:
            continue
        rings = [_snap(np.asarray(poly.exterior.coords)[:-1])]
        rings += [_snap(np.asarray(r.coords)[:-1]) for r in poly.interiors]
        cv2.fillPoly(img, rings, 1, lineType=cv2.LINE_8)  # even-odd: holes stay empty
        if fill_margin:
            cv2.polylines(img, rings, True, 1, thickness=int(fill_margin), lineType=cv2.LINE_8)
    return img


def rasterize(
    ann: Annotation | Iterable[Element],
    grid_from_world,
    shape: tuple[int, int],
    style: RasterStyle = RasterStyle(),
) -> np.ndarray:
    """Masks ``(4, rows, cols)`` uint8 of the elements in the grid ``grid_from_world`` (3x3 affine).

    ``shape`` = (rows, cols).  See the module docstring for the conventions.
    """
    rows, cols = int(shape[0]), int(shape[1])
    elements = _elements(ann)
    lines, fills = _class_geometries(elements, style)
    onehot = style.labels == "onehot"
    pad = (style.thickness + 4) / 2.0 + 2.0
    clip_box = box(-0.5 - pad, -0.5 - pad, cols - 0.5 + pad, rows - 0.5 + pad)
    out = np.zeros((len(CHANNELS), rows, cols), np.uint8)
    filters = []
    for k in range(len(CLASSES)):
        lp = _to_grid(lines[k], grid_from_world, clip_box)
        fp = _to_grid(fills[k], grid_from_world, clip_box)
        out[k + 1] = _draw((rows, cols), lp, fp, style.thickness, style.subpixel)
        if onehot and k > 0:
            filters.append(_draw((rows, cols), lp, fp, style.thickness + 4, style.subpixel, fill_margin=4))
        else:
            filters.append(None)
    if onehot:  # HDMapNet overlap_filter: a class's wide footprint erases all lower classes
        for k in range(len(CLASSES) - 1, 0, -1):
            f = filters[k].astype(bool)
            out[1 : k + 1, f] = 0
    out[0] = ~out[1:].any(axis=0)
    return out


# --------------------------------------------------------------------------- per frame (ego BEV)
def grid_from_world_bev(pose, grid: BevGrid = BevGrid()) -> np.ndarray:
    """3x3 affine world -> bev cell (u, v) for a pose (x, y, yaw) (``data_spec/frames.md``)."""
    return np.linalg.inv(grid.ego_from_bev()) @ inverse(world_from_ego(np.asarray(pose, dtype=float)))


def bev_masks(
    ann: Annotation | Iterable[Element], pose, grid: BevGrid = BevGrid(), style: RasterStyle = RasterStyle()
) -> np.ndarray:
    """Masks ``(4, grid.rows, grid.cols)`` uint8 of one frame in its ego BEV grid.

    ``pose`` = (x, y, yaw) = ``world_from_ego``; row 0 is the farthest ahead,
    column 0 the farthest left (``BevGrid``).
    """
    return rasterize(ann, grid_from_world_bev(pose, grid), (grid.rows, grid.cols), style)


def bev_footprint_world(pose, grid: BevGrid = BevGrid()) -> Polygon:
    """The BEV grid's outer edge (cell edges, not centres) as a world polygon."""
    x0, x1, y = grid.x_min, grid.x_max, grid.y_max
    corners = np.array([[x0, -y], [x1, -y], [x1, y], [x0, y]])
    T = world_from_ego(np.asarray(pose, dtype=float))
    return Polygon(corners @ T[:2, :2].T + T[:2, 2])


def bev_masks_batch(
    ann: Annotation | Iterable[Element],
    poses,
    grid: BevGrid = BevGrid(),
    style: RasterStyle = RasterStyle(),
    progress=None,
) -> np.ndarray:
    """Masks ``(N, 4, rows, cols)`` uint8 for poses ``(N, 3)``.

    Elements near each frame are found with an STR tree, so the cost per frame
    depends on what is in view, not on the size of the clip.  ``progress``
    optionally wraps the frame iterator (a tqdm-like callable).
    """
    poses = np.asarray(poses, dtype=float).reshape(-1, 3)
    elements = _elements(ann)
    tree = shapely.STRtree([e.geometry for e in elements]) if elements else None
    margin = (style.thickness + 8) * grid.resolution
    out = np.zeros((len(poses), len(CHANNELS), grid.rows, grid.cols), np.uint8)
    it = range(len(poses)) if progress is None else progress(range(len(poses)))
    for i in it:
        near = []
        if tree is not None:
            idx = tree.query(bev_footprint_world(poses[i], grid).buffer(margin))
            near = [elements[j] for j in np.sort(idx)]
        out[i] = bev_masks(near, poses[i], grid, style)
    return out


# --------------------------------------------------------------------------- per scene (world raster)
def scene_grid(ann: Annotation, resolution: float = 0.15, margin: float = 5.0, extent=None) -> PixelmapGrid:
    """A north-up world grid covering the elements (or ``extent`` = (xmin, ymin, xmax, ymax))
    plus ``margin`` metres, cell edges snapped to multiples of ``resolution``."""
    if extent is None:
        geoms = [e.geometry for e in ann.elements]
        extent = shapely.total_bounds(geoms).tolist() if geoms else (0.0, 0.0, 0.0, 0.0)
    xmin, ymin, xmax, ymax = extent
    return PixelmapGrid.covering(xmin - margin, ymin - margin, xmax + margin, ymax + margin, resolution)


def scene_masks(ann: Annotation | Iterable[Element], grid: PixelmapGrid, style: RasterStyle = RasterStyle()) -> np.ndarray:
    """Masks ``(4, grid.height, grid.width)`` uint8 in a north-up world grid (e.g. the
    pixel map's, or :func:`scene_grid`'s).  ``style.thickness`` is in cells of this grid."""
    return rasterize(ann, np.linalg.inv(grid.world_from_pixelmap()), (grid.height, grid.width), style)


# --------------------------------------------------------------------------- visibility
def _footprint_window(pose, bev: BevGrid, grid_from_world, shape):
    """The footprint drawn in its bounding window: (row0, col0, bool patch) or None if outside."""
    A, t = _affine(grid_from_world)
    quad = np.asarray(bev_footprint_world(pose, bev).exterior.coords)[:-1] @ A.T + t
    lo = np.maximum(np.floor(quad.min(axis=0)).astype(int) - 1, 0)
    hi = np.minimum(np.ceil(quad.max(axis=0)).astype(int) + 2, [int(shape[1]), int(shape[0])])
    if np.any(hi <= lo):
        return None
    img = np.zeros((hi[1] - lo[1], hi[0] - lo[0]), np.uint8)
    pts = np.round((quad - lo) * (1 << _SHIFT)).astype(np.int32)
    cv2.fillPoly(img, [pts], 1, lineType=cv2.LINE_8, shift=_SHIFT)
    return lo[1], lo[0], img.astype(bool)


def footprint_mask(pose, bev: BevGrid, grid_from_world, shape: tuple[int, int]) -> np.ndarray:
    """``(rows, cols)`` bool: cells of a (scene) grid whose centre lies inside the frame's
    BEV grid (NeMO's per-frame mask M_t of the cells a frame can supervise)."""
    out = np.zeros((int(shape[0]), int(shape[1])), bool)
    w = _footprint_window(pose, bev, grid_from_world, shape)
    if w is not None:
        r0, c0, patch = w
        out[r0 : r0 + patch.shape[0], c0 : c0 + patch.shape[1]] = patch
    return out


def scene_visibility(poses, bev: BevGrid, grid: PixelmapGrid) -> np.ndarray:
    """``(H, W)`` uint16: in how many frames each scene cell lies inside the BEV grid
    (> 0 = visible at least once; the union is NeMO's M_clip)."""
    g = np.linalg.inv(grid.world_from_pixelmap())
    count = np.zeros((grid.height, grid.width), np.uint32)
    for p in np.asarray(poses, dtype=float).reshape(-1, 3):
        w = _footprint_window(p, bev, g, (grid.height, grid.width))
        if w is not None:
            r0, c0, patch = w
            count[r0 : r0 + patch.shape[0], c0 : c0 + patch.shape[1]] += patch
    return np.minimum(count, np.iinfo(np.uint16).max).astype(np.uint16)


# --------------------------------------------------------------------------- label helpers
def to_index(masks: np.ndarray) -> np.ndarray:
    """``(..., 4, H, W)`` masks -> ``(..., H, W)`` uint8 labels 0..3 (highest class set wins)."""
    m = np.asarray(masks).astype(bool)
    weights = np.arange(m.shape[-3]).reshape((-1, 1, 1))
    return np.max(np.where(m, weights, 0), axis=-3).astype(np.uint8)


def to_onehot(index: np.ndarray, channels: int = len(CHANNELS)) -> np.ndarray:
    """``(..., H, W)`` labels -> ``(..., channels, H, W)`` uint8 one-hot masks."""
    index = np.asarray(index)
    return (index[..., None, :, :] == np.arange(channels).reshape((-1, 1, 1))).astype(np.uint8)


def pack_masks(masks: np.ndarray) -> np.ndarray:
    """Binary masks ``(..., W)`` -> bits packed along the last axis (``np.packbits``)."""
    return np.packbits(np.asarray(masks, dtype=bool), axis=-1)


def unpack_masks(packed: np.ndarray, width: int) -> np.ndarray:
    """Inverse of :func:`pack_masks`: uint8 {0, 1} with last axis ``width``."""
    return np.unpackbits(np.asarray(packed, dtype=np.uint8), axis=-1, count=int(width))

