"""nuScenes map-expansion v1.3 JSON of one clip, loadable by the devkit's ``NuScenesMap``.

What the devkit (nuscenes-devkit 1.2.0, ``nuscenes/map_expansion/map_api.py``)
requires, and what this writer does about it:

* ``NuScenesMap(dataroot, map_name)`` asserts ``map_name`` is one of the four
  nuScenes locations and reads ``<dataroot>/maps/expansion/<map_name>.json``.
  So each clip is written to its own dataroot ``<out>/<clip_id>/`` under one of
  those names (default ``boston-seaport``); the real clip id is in the JSON's
  extra top-level key ``bddmap`` and in the sidecar ``bddmap_nuscenes.json``.
  The name is only a file name: the nuScenes location's geodetic origin does not
  apply (use the sidecar's ``geo_origin`` + ``world_from_nuscenes``).
* ``version`` >= "1.3"; ``canvas_edge`` = [width, height] in metres; every layer
  list it loads must be present: ``polygon``, ``line``, ``node``,
  ``drivable_area``, ``road_segment``, ``road_block``, ``lane``,
  ``ped_crossing``, ``walkway``, ``stop_line``, ``carpark_area``,
  ``road_divider``, ``lane_divider``, ``traffic_light``, ``lane_connector`` and
  the dicts ``arcline_path_3``, ``connectivity``.  Unused ones are empty.
* Geometry tables exactly as ``extract_polygon`` / ``extract_line`` read them:
  ``node`` {token, x, y}; ``line`` {token, node_tokens}; ``polygon`` {token,
  exterior_node_tokens (closing node not repeated), holes: [{node_tokens}]}.
  Tokens are 32-hex strings, deterministic per clip (uuid5), so re-exports diff.
* Coordinates are metres in a frame with a south-west origin and positive
  coordinates: ``nuscenes = world + offset`` with a whole-metre ``offset``
  chosen so that everything (elements, road area, the pixel map's extent and
  the trajectory when known) lies at least ``margin`` metres inside
  ``[0, canvas_edge]``.

Mapping of bddmap classes (decisions):

* divider -> ``road_divider`` when ``attributes.color == "yellow"`` or
  ``attributes.style == "double"`` (a divider between opposite directions),
  else ``lane_divider`` with one ``lane_divider_segments`` entry per node:
  ``segment_type`` SINGLE_SOLID_WHITE (style solid), DOUBLE_DASHED_WHITE (style
  dashed: the dashed type of nuScenes' vocabulary), else NIL.
* ped_crossing -> ``ped_crossing`` polygon.
* boundary -> the edge of the road area, because HDMapNet-style code derives
  boundaries ("contours") from the union of ``road_segment`` and ``lane``
  polygons.  The road area is built by :func:`road_area` (polygonize the
  boundary lines plus closing segments, keep the faces the car drove through or
  that hold dividers) and written as ``road_segment`` polygons, all of them also
  in one ``drivable_area`` record.  The boundary lines themselves are kept in
  the ``line`` table (``bddmap.boundary_line_tokens``) for lossless use.
  Known artefact: the closing segments (across the road at the ends of the
  mapped stretch, or across gaps) are edges of the road polygon, so
  HDMapNet-style code draws them as boundary; the sidecar lists them.
* every line and polygon is densified so that vertices are at most
  ``max_vertex_spacing`` (1 m) apart (``shapely.segmentize``).
"""

from __future__ import annotations

import uuid
from dataclasses import asdict, dataclass

import numpy as np
import shapely
from shapely.geometry import LineString, MultiLineString, Polygon

from ..core.annotation import Annotation, Element
from ..core.geometry import origin_to_json

__all__ = [
    "LAYERS",
    "MAP_NAMES",
    "NuscenesConfig",
    "divider_layer",
    "map_file",
    "road_area",
    "to_nuscenes",
]

FORMAT = "bddmap.nuscenes_export"
FORMAT_VERSION = 1
SIDECAR = "bddmap_nuscenes.json"

#: The map names ``NuScenesMap`` accepts (devkit 1.2.0 ``locations``).
MAP_NAMES = ("boston-seaport", "singapore-onenorth", "singapore-hollandvillage", "singapore-queenstown")

#: Record lists ``NuScenesMap._load_layers`` reads (all must be present).
LAYERS = (
    "polygon", "line", "node",
    "drivable_area", "road_segment", "road_block", "lane", "ped_crossing", "walkway", "stop_line", "carpark_area",
    "road_divider", "lane_divider", "traffic_light", "lane_connector",
)  # fmt: skip
DICT_LAYERS = ("arcline_path_3", "connectivity")

_NAMESPACE = uuid.UUID("6c1b7a52-0f6e-4d8e-9a59-2d3c8b0e5a11")


@dataclass(frozen=True)
class NuscenesConfig:
    map_name: str = "boston-seaport"  # file name the devkit accepts (one of MAP_NAMES)
    max_vertex_spacing: float = 1.0  # m: densify lines and polygons to at least one vertex per metre
    margin: float = 10.0  # m: free space between the content and the canvas edges
    max_closing_gap: float = 60.0  # m: longest closing segment between boundary ends
    min_face_area: float = 1.0  # m^2: smaller road faces are dropped
    slit_width: float = 0.1  # m: boundaries inside the road area are cut out this wide, so a union keeps them

    def __post_init__(self):
        if self.map_name not in MAP_NAMES:
            raise ValueError(f"map_name must be one of {MAP_NAMES}, got {self.map_name!r}")

    def to_json(self) -> dict:
        return asdict(self)


def map_file(cfg: NuscenesConfig = NuscenesConfig()) -> str:
    """Path of the map JSON relative to the clip's dataroot."""
    return f"maps/expansion/{cfg.map_name}.json"


def divider_layer(e: Element) -> str:
    a = e.attributes
    return "road_divider" if a.get("color") == "yellow" or a.get("style") == "double" else "lane_divider"


def _segment_type(e: Element) -> str:
    style = e.attributes.get("style")
    return {"solid": "SINGLE_SOLID_WHITE", "dashed": "DOUBLE_DASHED_WHITE"}.get(style, "NIL")


# --------------------------------------------------------------------------- road area
@dataclass(frozen=True)
class RoadArea:
    polygons: tuple[Polygon, ...]  # world
    closing: tuple[LineString, ...]  # world: closing segments that were added
    boundary_coverage: float  # fraction of boundary length on the edge of the road area
    evidence: str  # what chose the faces: trajectory+dividers, dividers, trajectory, none


def _closing_segments(lines: list[LineString], max_gap: float) -> list[LineString]:
    """Join each boundary end to the nearest end of another boundary (within ``max_gap``)."""
    ends = np.array([[ln.coords[0], ln.coords[-1]] for ln in lines]).reshape(-1, 2)  # (2L, 2)
    owner = np.repeat(np.arange(len(lines)), 2)
    d = np.linalg.norm(ends[:, None] - ends[None], axis=-1)
    d[owner[:, None] == owner[None]] = np.inf
    pairs = set()
    for i in range(len(ends)):
        j = int(np.argmin(d[i]))
        if np.isfinite(d[i, j]) and d[i, j] <= max_gap:
            pairs.add((min(i, j), max(i, j)))
    return [LineString([ends[i], ends[j]]) for i, j in sorted(pairs) if d[i, j] > 0]


def road_area(ann: Annotation, trajectory_xy=None, cfg: NuscenesConfig = NuscenesConfig()) -> RoadArea:
    """The road surface from the boundary lines.

    Method: node the boundary lines together with closing segments (each
    boundary end joined to the nearest end of another boundary within
    ``max_closing_gap``), ``shapely.polygonize`` the result, and keep the faces
    that contain a trajectory position or touch a divider (the car drives on the
    road, dividers lie on it); without either kind of evidence every face is
    kept.  Boundaries inside the kept area are cut out ``slit_width`` wide so
    that a union of the polygons (as HDMapNet does) still shows them.
    """
    bounds = [e.geometry for e in ann.elements if e.cls == "boundary" and e.geometry.length > 0]
    if len(bounds) < 2:
        return RoadArea((), (), 0.0, "none")
    closing = _closing_segments(bounds, cfg.max_closing_gap)
    noded = shapely.unary_union(bounds + closing)
    faces = [f for f in shapely.get_parts(shapely.polygonize(shapely.get_parts(noded))) if f.area >= cfg.min_face_area]
    evidence = []
    kinds = []
    if trajectory_xy is not None and len(trajectory_xy):
        evidence.append(shapely.multipoints(np.asarray(trajectory_xy, dtype=float)[:, :2]))
        kinds.append("trajectory")
    dividers = [e.geometry for e in ann.elements if e.cls == "divider"]
    if dividers:
        evidence.append(MultiLineString([np.asarray(g.coords) for g in dividers]))
        kinds.append("dividers")
    if evidence and faces:
        ev = shapely.unary_union(evidence)
        faces = [f for f in faces if f.intersects(ev)]
    if cfg.slit_width > 0 and faces:
        slit = shapely.unary_union(bounds).buffer(cfg.slit_width / 2.0, cap_style="flat")
        cut = []
        for f in faces:
            cut.extend(p for p in shapely.get_parts(shapely.make_valid(f.difference(slit))) if isinstance(p, Polygon))
        faces = [f for f in cut if f.area >= cfg.min_face_area]
    coverage = 0.0
    if faces:
        edge = shapely.unary_union([f.boundary for f in faces]).buffer(cfg.slit_width + 0.25)
        total = sum(b.length for b in bounds)
        coverage = float(sum(b.intersection(edge).length for b in bounds) / total) if total else 0.0
    return RoadArea(tuple(faces), tuple(closing), coverage, "+".join(kinds) if kinds else "none")


# --------------------------------------------------------------------------- tables
class _Tables:
    """The node / line / polygon tables with deterministic tokens."""

    def __init__(self, clip_id: str, offset: np.ndarray, spacing: float):
        self.clip_id = clip_id
        self.offset = offset
        self.spacing = spacing
        self.node: list[dict] = []
        self.line: list[dict] = []
        self.polygon: list[dict] = []
        self.count: dict[str, int] = {}

    def token(self, kind: str) -> str:
        n = self.count.get(kind, 0)
        self.count[kind] = n + 1
        return uuid.uuid5(_NAMESPACE, f"{self.clip_id}/{kind}/{n}").hex

    def _nodes(self, coords) -> list[str]:
        xy = np.asarray(coords, dtype=float)[:, :2] + self.offset
        toks = []
        for x, y in np.round(xy, 6).tolist():
            t = self.token("node")
            self.node.append({"token": t, "x": x, "y": y})
            toks.append(t)
        return toks

    def add_line(self, g: LineString) -> tuple[str, list[str]]:
        g = shapely.segmentize(g, self.spacing)
        nodes = self._nodes(g.coords)
        t = self.token("line")
        self.line.append({"token": t, "node_tokens": nodes})
        return t, nodes

    def add_polygon(self, g: Polygon) -> str:
        g = shapely.segmentize(g, self.spacing)
        ext = self._nodes(np.asarray(g.exterior.coords)[:-1])
        holes = [{"node_tokens": self._nodes(np.asarray(r.coords)[:-1])} for r in g.interiors]
        t = self.token("polygon")
        self.polygon.append({"token": t, "exterior_node_tokens": ext, "holes": holes})
        return t


def _covering_segment(g, segments: list[tuple[str, Polygon]]):
    best, best_len = None, 0.0
    for tok, poly in segments:
        inter = g.intersection(poly)
        m = inter.area if isinstance(g, Polygon) else inter.length
        if m > best_len:
            best, best_len = tok, m
    return best


def _canvas(ann: Annotation, road: RoadArea, extent, trajectory_xy, cfg: NuscenesConfig) -> tuple[np.ndarray, np.ndarray]:
    """(offset, canvas_edge): the whole-metre ``nuscenes = world + offset`` that puts the elements,
    the road area, ``extent`` and the trajectory at least ``cfg.margin`` inside ``[0, canvas_edge]``."""
    geoms = [e.geometry for e in ann.elements] + list(road.polygons)
    boxes = [shapely.total_bounds(geoms)] if geoms else []
    if extent is not None:
        boxes.append(np.asarray(extent, dtype=float))
    if trajectory_xy is not None and len(trajectory_xy):
        t = np.asarray(trajectory_xy, dtype=float)[:, :2]
        boxes.append(np.r_[t.min(axis=0), t.max(axis=0)])
    b = np.array(boxes) if boxes else np.zeros((1, 4))
    lo, hi = b[:, :2].min(axis=0), b[:, 2:].max(axis=0)
    offset = cfg.margin - np.floor(lo)  # whole metres
    canvas = np.ceil(hi + offset + cfg.margin)
    return offset, canvas


def _add_road_area(tab: _Tables, layers: dict[str, list], road: RoadArea) -> list[tuple[str, Polygon]]:
    """The road area as ``road_segment`` polygons, all in one ``drivable_area``; returns
    (road_segment token, polygon) of each."""
    da_token = tab.token("drivable_area")
    segments: list[tuple[str, Polygon]] = []
    for poly in road.polygons:
        ptok = tab.add_polygon(poly)
        stok = tab.token("road_segment")
        layers["road_segment"].append(
            {"token": stok, "polygon_token": ptok, "is_intersection": False, "drivable_area_token": da_token}
        )
        segments.append((stok, poly))
    if segments:
        layers["drivable_area"].append(
            {"token": da_token, "polygon_tokens": [r["polygon_token"] for r in layers["road_segment"]]}
        )
    return segments


def _add_elements(tab: _Tables, layers: dict[str, list], ann: Annotation,
                  segments: list[tuple[str, Polygon]]) -> tuple[dict[str, dict], list[str]]:
    """Every element into its layer (see the module docstring); returns (the tokens of each
    element by id, the line tokens of the boundaries)."""
    element_tokens: dict[str, dict] = {}
    boundary_lines = []
    for e in ann.elements:
        if e.cls == "ped_crossing":
            ptok = tab.add_polygon(e.geometry)
            tok = tab.token("ped_crossing")
            layers["ped_crossing"].append(
                {"token": tok, "polygon_token": ptok, "road_segment_token": _covering_segment(e.geometry, segments)}
            )
            element_tokens[e.id] = {"layer": "ped_crossing", "token": tok, "polygon_token": ptok}
        elif e.cls == "divider":
            ltok, nodes = tab.add_line(e.geometry)
            layer = divider_layer(e)
            tok = tab.token(layer)
            if layer == "road_divider":
                rec = {"token": tok, "line_token": ltok, "road_segment_token": _covering_segment(e.geometry, segments)}
            else:
                st = _segment_type(e)
                segs = [{"node_token": n, "segment_type": st} for n in nodes]
                rec = {"token": tok, "line_token": ltok, "lane_divider_segments": segs}
            layers[layer].append(rec)
            element_tokens[e.id] = {"layer": layer, "token": tok, "line_token": ltok}
        else:  # boundary: kept as a line, represented to the devkit by the road area's edge
            ltok, _ = tab.add_line(e.geometry)
            boundary_lines.append(ltok)
            element_tokens[e.id] = {"layer": "line", "line_token": ltok}
    return element_tokens, boundary_lines


def _translation(offset: np.ndarray) -> np.ndarray:
    """The 3 x 3 homogeneous transform adding ``offset`` (x, y)."""
    return np.array([[1.0, 0.0, offset[0]], [0.0, 1.0, offset[1]], [0.0, 0.0, 1.0]])


def _sidecar(ann: Annotation, cfg: NuscenesConfig, doc: dict, road: RoadArea, offset: np.ndarray,
             source_file: str | None, element_tokens: dict[str, dict]) -> dict:
    """``bddmap_nuscenes.json``: the clip, its world frame and what the map JSON holds."""
    return {
        "format": FORMAT,
        "version": FORMAT_VERSION,
        "clip_id": ann.clip_id,
        "map_name": cfg.map_name,
        "map_file": map_file(cfg),
        "annotation_source": ann.source,
        "source_file": source_file,
        "geo_origin": origin_to_json(ann.geo_origin),
        "units": "m",
        "nuscenes_from_world": _translation(offset).tolist(),
        "world_from_nuscenes": _translation(-offset).tolist(),
        "canvas_edge": list(doc["canvas_edge"]),
        "config": cfg.to_json(),
        "counts": {k: len(v) for k, v in doc.items() if isinstance(v, list) and k != "canvas_edge"},
        "road_area": {
            "method": "polygonize(boundaries + closing segments), faces with evidence, boundary slits",
            "evidence": road.evidence,
            "faces": len(road.polygons),
            "boundary_coverage": round(road.boundary_coverage, 4),
            "closing_edges": [
                (np.asarray(c.coords) + offset).round(6).tolist() for c in road.closing
            ],
        },
        "element_tokens": element_tokens,
    }


def to_nuscenes(
    ann: Annotation,
    cfg: NuscenesConfig = NuscenesConfig(),
    extent=None,
    trajectory_xy=None,
    source_file: str | None = None,
) -> tuple[dict, dict]:
    """(map JSON, sidecar JSON) of one clip.

    ``extent`` = world (xmin, ymin, xmax, ymax) that must also fit the canvas
    (e.g. the pixel map); ``trajectory_xy`` (N, 2) world positions, used to pick
    the road faces and kept inside the canvas.
    """
    road = road_area(ann, trajectory_xy, cfg)
    offset, canvas = _canvas(ann, road, extent, trajectory_xy, cfg)
    tab = _Tables(ann.clip_id, offset, cfg.max_vertex_spacing)
    layers: dict[str, list] = {k: [] for k in LAYERS if k not in ("polygon", "line", "node")}
    segments = _add_road_area(tab, layers, road)
    element_tokens, boundary_lines = _add_elements(tab, layers, ann, segments)
    bddmap = {
        "format": FORMAT,
        "version": FORMAT_VERSION,
        "clip_id": ann.clip_id,
        "sidecar": SIDECAR,
        "nuscenes_from_world": _translation(offset).tolist(),
        "boundary_line_tokens": boundary_lines,
    }
    doc = {
        "version": "1.3",
        "canvas_edge": canvas.tolist(),
        "polygon": tab.polygon,
        "line": tab.line,
        "node": tab.node,
        **layers,
        "arcline_path_3": {},
        "connectivity": {},
        "bddmap": bddmap,
    }
    return doc, _sidecar(ann, cfg, doc, road, offset, source_file, element_tokens)
