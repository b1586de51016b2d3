"""GeoJSON (RFC 7946) of an annotation, for GIS tools, and its exact inverse.

Convention:
    A ``FeatureCollection`` with one ``Feature`` per element (``id`` = element id).
    Positions are ``[longitude, latitude, height]`` (RFC 7946 order; WGS84
    degrees; height = ellipsoidal height in metres of the world ground plane
    z = 0 at that point, so that the conversion back to world is exact).
    World <-> geo uses ``GeoOrigin`` (pymap3d ENU).  Coordinates are written at
    full double precision (RFC 7946 suggests 6 decimals, about 0.1 m; we keep
    more so the round trip is within 1e-6 m).  Lines are ``LineString``;
    crossings ``Polygon`` with the closing position repeated and the exterior
    ring counter-clockwise (RFC 7946 section 3.1.6).  ``properties``: ``class``,
    ``class_id``, ``id``, ``attributes``, ``confidence``.  A foreign member
    ``bddmap`` holds the clip id, the geo origin and the annotation source.
"""

from __future__ import annotations

import numpy as np
from shapely.geometry import LineString, Polygon
from shapely.geometry.polygon import orient

from ..core.annotation import CLASS_ID, CLASSES, Annotation, Element
from ..core.errors import InputError
from ..core.geometry import GeoOrigin
from .output import annotation_record

FORMAT = "bddmap.geojson"
FORMAT_VERSION = 1
OUTPUT = "elements.geojson"


def _geo(origin: GeoOrigin, xy: np.ndarray) -> list:
    lat, lon, h = origin.geo_from_world(xy[:, 0], xy[:, 1], np.zeros(len(xy)))
    return np.stack([np.atleast_1d(lon), np.atleast_1d(lat), np.atleast_1d(h)], axis=1).tolist()


def to_geojson(ann: Annotation, path=None) -> dict:
    """The annotation as a GeoJSON FeatureCollection (see the module docstring); an
    annotation without a geo origin (a clip mapped without GPS) is an ``InputError``
    naming ``path``: GeoJSON is geography, and none is invented."""
    if ann.geo_origin is None:
        raise InputError("no geo_origin: the clip was mapped without GPS (--no-gps), and GeoJSON needs latitudes and "
                         "longitudes; export bddmap, nuscenes, labelme or masks (local metres) instead", path)
    features = []
    for e in ann.elements:
        g = e.geometry
        if isinstance(g, Polygon):
            ring = np.asarray(orient(g, sign=1.0).exterior.coords)  # closed, counter-clockwise
            geom = {"type": "Polygon", "coordinates": [_geo(ann.geo_origin, ring)]}
        else:
            geom = {"type": "LineString", "coordinates": _geo(ann.geo_origin, np.asarray(g.coords))}
        features.append(
            {
                "type": "Feature",
                "id": e.id,
                "geometry": geom,
                "properties": {
                    "class": e.cls,
                    "class_id": e.class_id,
                    "id": e.id,
                    "attributes": dict(e.attributes),
                    "confidence": float(e.confidence),
                },
            }
        )
    return {
        "type": "FeatureCollection",
        "bddmap": annotation_record(FORMAT, FORMAT_VERSION, ann),
        "features": features,
    }


def _positions(coords, where: str, path, min_len: int) -> np.ndarray:
    if not isinstance(coords, list) or len(coords) < min_len:
        raise InputError(f"{where}: expected at least {min_len} positions", path)
    for i, p in enumerate(coords):
        if (
            not isinstance(p, list)
            or len(p) not in (2, 3)
            or not all(isinstance(v, (int, float)) and not isinstance(v, bool) and np.isfinite(v) for v in p)
        ):
            raise InputError(f"{where}[{i}]: expected [longitude, latitude(, height)] numbers", path)
    return np.array([p if len(p) == 3 else [p[0], p[1], 0.0] for p in coords], dtype=float)


def from_geojson(obj: dict, path=None, origin: GeoOrigin | None = None) -> Annotation:
    """Read back :func:`to_geojson`'s output (world frame from the stored geo origin,
    or ``origin``).  Each problem raises one ``InputError`` with its JSON path."""
    if not isinstance(obj, dict) or obj.get("type") != "FeatureCollection":
        raise InputError("$.type: expected a GeoJSON FeatureCollection", path)
    meta = obj.get("bddmap") or {}
    if origin is None:
        if "geo_origin" not in meta:
            raise InputError("$.bddmap.geo_origin: missing (needed to place the world frame)", path)
        try:
            origin = GeoOrigin.from_json(meta["geo_origin"])
        except (KeyError, TypeError, ValueError):
            raise InputError("$.bddmap.geo_origin: expected {latitude, longitude, height}", path) from None
    features = obj.get("features")
    if not isinstance(features, list):
        raise InputError("$.features: expected an array", path)
    elements = []
    for i, f in enumerate(features):
        where = f"$.features[{i}]"
        props = f.get("properties") if isinstance(f, dict) else None
        geom = f.get("geometry") if isinstance(f, dict) else None
        if not isinstance(props, dict) or props.get("class") not in CLASS_ID:
            raise InputError(f"{where}.properties.class: expected one of {list(CLASSES)}", path)
        cls = props["class"]
        if not isinstance(geom, dict):
            raise InputError(f"{where}.geometry: expected a geometry object", path)
        want = "Polygon" if cls == "ped_crossing" else "LineString"
        if geom.get("type") != want:
            raise InputError(f"{where}.geometry.type: a {cls} must be a {want}, got {geom.get('type')!r}", path)
        if want == "Polygon":
            rings = geom.get("coordinates")
            if not isinstance(rings, list) or len(rings) != 1:
                raise InputError(f"{where}.geometry.coordinates: expected one ring (no holes)", path)
            p = _positions(rings[0], f"{where}.geometry.coordinates[0]", path, 4)
        else:
            p = _positions(geom.get("coordinates"), f"{where}.geometry.coordinates", path, 2)
        x, y, _ = origin.world_from_geo(p[:, 1], p[:, 0], p[:, 2])
        xy = np.stack([x, y], axis=1)
        g = Polygon(xy[:-1]) if want == "Polygon" else LineString(xy)
        elements.append(
            Element(
                id=str(props.get("id", f.get("id", f"e{i:04d}"))),
                cls=cls,
                geometry=g,
                attributes=dict(props.get("attributes") or {}),
                confidence=float(props.get("confidence", 1.0)),
            )
        )
    return Annotation(
        clip_id=str(meta.get("clip_id", "")) or "unknown",
        geo_origin=origin,
        elements=tuple(elements),
        source=meta.get("source", "elements") if meta.get("source") in ("truth", "elements", "review") else "elements",
    )
