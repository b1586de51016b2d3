"""The bddmap annotation: NuScenes-style map elements of one clip in the world frame.

One format serves the synthetic truth (``truth/<id>/map.json``), the
pre-annotations (``elements.json``) and the reviewed result (``annotation.json``);
its schema is ``data_spec/schemas/annotation.schema.json``.

Convention:
    Coordinates are world ENU metres (``data_spec/frames.md``); ``geo_origin`` places
    the world frame on Earth.  Lines are ordered polylines (LineString); crossings
    are polygons (exterior ring, not repeated closing vertex in JSON).
    Classes, in this order everywhere: divider = 0, ped_crossing = 1, boundary = 2.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Iterable

import numpy as np
import shapely
from shapely.geometry import LineString, Polygon

from .errors import InputError
from .geometry import GeoOrigin, origin_from_json, origin_to_json
from .io import read_json, write_json
from .schemas import validate

CLASSES = ("divider", "ped_crossing", "boundary")
CLASS_ID = {c: i for i, c in enumerate(CLASSES)}
FORMAT = "bddmap.annotation"
FORMAT_VERSION = 1


@dataclass(frozen=True)
class Element:
    """One map instance.

    ``geometry`` is a shapely LineString (divider, boundary) or Polygon (ped_crossing)
    in world metres.  ``attributes`` holds measurable properties, for example
    ``{"style": "dashed" | "solid" | "double", "color": "white" | "yellow"}``.
    """

    id: str
    cls: str
    geometry: LineString | Polygon
    attributes: dict = field(default_factory=dict)
    confidence: float = 1.0

    @property
    def class_id(self) -> int:
        return CLASS_ID[self.cls]

    def to_json(self) -> dict:
        g = self.geometry
        if isinstance(g, Polygon):
            coords = np.asarray(g.exterior.coords)[:-1]
            geom = {"type": "Polygon", "coordinates": [coords.round(6).tolist()]}
        else:
            geom = {"type": "LineString", "coordinates": np.asarray(g.coords).round(6).tolist()}
        return {
            "id": self.id,
            "class": self.cls,
            "class_id": self.class_id,
            "geometry": geom,
            "attributes": dict(self.attributes),
            "confidence": float(self.confidence),
        }

    @classmethod
    def from_json(cls, d: dict) -> "Element":
        g = d["geometry"]
        if g["type"] == "Polygon":
            geom = Polygon(g["coordinates"][0])
        else:
            geom = LineString(g["coordinates"])
        return cls(
            id=str(d["id"]),
            cls=d["class"],
            geometry=geom,
            attributes=dict(d.get("attributes", {})),
            confidence=float(d.get("confidence", 1.0)),
        )


@dataclass(frozen=True)
class Annotation:
    """All elements of one clip.  ``source`` says where they came from:
    ``truth`` (synth), ``elements`` (automatic pre-annotation) or ``review`` (a person)."""

    clip_id: str
    geo_origin: GeoOrigin
    elements: tuple[Element, ...]
    source: str = "elements"

    def of_class(self, cls: str) -> list[Element]:
        return [e for e in self.elements if e.cls == cls]

    def to_json(self) -> dict:
        return {
            "format": FORMAT,
            "version": FORMAT_VERSION,
            "clip_id": self.clip_id,
            "frame": "world",
            "units": "m",
            "geo_origin": origin_to_json(self.geo_origin),
            "classes": list(CLASSES),
            "source": self.source,
            "elements": [e.to_json() for e in self.elements],
        }

    @classmethod
    def from_json(cls, d: dict) -> "Annotation":
        return cls(
            clip_id=str(d["clip_id"]),
            geo_origin=origin_from_json(d["geo_origin"]),
            elements=tuple(Element.from_json(e) for e in d["elements"]),
            source=d.get("source", "elements"),
        )


def make_elements(items: Iterable[tuple[str, LineString | Polygon, dict]], prefix: str = "e") -> tuple[Element, ...]:
    """Number (class, geometry, attributes) triples as elements ``e0000, e0001, ...``."""
    return tuple(
        Element(id=f"{prefix}{i:04d}", cls=c, geometry=g, attributes=a) for i, (c, g, a) in enumerate(items)
    )


def bounds(ann: Annotation) -> tuple[float, float, float, float]:
    """World (xmin, ymin, xmax, ymax) of all elements."""
    geoms = [e.geometry for e in ann.elements]
    if not geoms:
        return (0.0, 0.0, 0.0, 0.0)
    return tuple(shapely.total_bounds(geoms).tolist())


def save_annotation(path, ann: Annotation, record: dict | None = None):
    """Validate against the annotation schema and write atomically."""
    obj = ann.to_json()
    if record is not None:
        obj["produced_by"] = record
    validate("annotation", obj, path)
    return write_json(path, obj)


#: metres from the geo origin beyond which a vertex is a broken file, not a place on a drive (the schema's bound)
MAX_EXTENT_M = 1.0e6


def _check_extent(obj, path) -> None:
    """One clear line for a vertex beyond ``MAX_EXTENT_M`` (the schema would report the whole geometry)."""
    els = obj.get("elements") if isinstance(obj, dict) else None
    for i, e in enumerate(els if isinstance(els, list) else []):
        g = e.get("geometry") if isinstance(e, dict) else None
        c = g.get("coordinates") if isinstance(g, dict) else None
        stack = [(c, f"$.elements[{i}].geometry.coordinates")]
        while stack:
            v, where = stack.pop()
            if isinstance(v, list):
                stack += [(x, f"{where}[{k}]") for k, x in enumerate(v)]
            elif isinstance(v, (int, float)) and not isinstance(v, bool) and not abs(v) <= MAX_EXTENT_M:
                raise InputError(f"{where}: {v:g} m from the geo origin (more than {MAX_EXTENT_M / 1000:g} km)", path)


def load_annotation(path) -> Annotation:
    """Read and validate an annotation file (one clear error on any problem)."""
    obj = read_json(path, what="annotation file")
    _check_extent(obj, path)
    validate("annotation", obj, path)
    try:
        return Annotation.from_json(obj)
    except (ValueError, TypeError) as e:  # e.g. a polygon with too few vertices
        raise InputError(f"invalid geometry: {e}", path) from None
