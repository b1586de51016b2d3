"""LabelMe conversion glue of the review: its LabelMe documents <-> annotations, and LabelMe's settings.

The conversion itself is ``bddmap.export.labelme`` (``to_labelme`` / ``from_labelme``);
this adds what the review needs on top: the grid a draft was drawn on, fresh ids for
duplicated shapes, the ``bddmap_review`` record, and comparing two annotations.
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np

from bddmap.core.annotation import Annotation
from bddmap.core.geometry import GeoOrigin, PixelmapGrid
from bddmap.export.labelme import from_labelme, to_labelme

from .mapview import MapView

__all__ = [
    "CLASS_COLORS",
    "DOUBTFUL",
    "DRAW_MODES",
    "annotation_from_document",
    "doc_grid",
    "fresh_duplicate_ids",
    "grids_equal",
    "labelme_config",
    "labelme_document",
    "same_elements",
    "record_confidence",
    "shape_confidence",
]

#: LabelMe colours of the three classes (RGB), as in ``bddmap export --format masks`` overlays.
CLASS_COLORS = {"divider": (255, 0, 0), "ped_crossing": (0, 255, 0), "boundary": (0, 0, 255)}
#: Shape types a person may draw (the others are hidden in the GUI).
DRAW_MODES = ("polygon", "linestrip", "line")
#: pre-annotations below this confidence are "doubtful": listed first, with yellow vertices in the window
DOUBTFUL = 0.5
REVIEW_FORMAT = "bddmap.review"
REVIEW_VERSION = 1


def labelme_config() -> dict:
    """``config_overrides`` for ``labelme.app.MainWindow``: the three classes with fixed
    colours, exact label validation, autosave on every edit."""
    return {
        "labels": list(CLASS_COLORS),
        "label_colors": {k: list(v) for k, v in CLASS_COLORS.items()},
        "shape_color": "manual",
        "validate_label": "exact",
        "sort_labels": False,
        "auto_save": True,
        "keep_prev": False,
        "with_image_data": False,
        "display_label_popup": True,
        "shape": {"point_size": 5},  # long pre-annotated lines have many vertices
    }


def doc_grid(doc: dict) -> PixelmapGrid | None:
    """The grid a LabelMe document was drawn on, from its ``bddmap.world_from_pixelmap``."""
    meta = doc.get("bddmap") if isinstance(doc, dict) else None
    try:
        m = np.asarray(meta["world_from_pixelmap"], float)
        return PixelmapGrid(float(m[0, 2]), float(m[1, 2]), float(m[0, 0]), int(doc["imageWidth"]), int(doc["imageHeight"]))
    except (TypeError, KeyError, ValueError, IndexError):
        return None


def grids_equal(a: PixelmapGrid | None, b: PixelmapGrid) -> bool:
    return (
        a is not None
        and (a.width, a.height) == (b.width, b.height)
        and np.allclose(a.world_from_pixelmap(), b.world_from_pixelmap(), rtol=0.0, atol=1e-9)
    )


def fresh_duplicate_ids(doc: dict) -> dict:
    """A copy of ``doc`` where shapes repeating an earlier shape's ``bddmap.id`` (a shape
    duplicated or copy-pasted in LabelMe carries its original's data) lose the id, so
    they become new elements."""
    if not isinstance(doc.get("shapes"), list):  # left to the schema to report (never read as "no shapes")
        return doc
    doc = dict(doc)
    seen: set[str] = set()
    shapes = []
    for s in doc["shapes"]:
        b = s.get("bddmap") if isinstance(s, dict) else None
        if isinstance(b, dict) and "id" in b:
            if b["id"] in seen:
                s = {**s, "bddmap": {k: v for k, v in b.items() if k != "id"}}
            else:
                seen.add(b["id"])
        shapes.append(s)
    doc["shapes"] = shapes
    return doc


def annotation_from_document(doc: dict, grid: PixelmapGrid, clip_id: str, geo_origin: GeoOrigin, path=None) -> Annotation:
    """The LabelMe document over ``grid`` as an annotation (source ``review``), validated by
    ``bddmap.export.labelme.from_labelme``; duplicated shapes get fresh ids."""
    return from_labelme(fresh_duplicate_ids(doc), grid, clip_id, geo_origin, path=path, source="review")


def same_elements(a: Annotation, b: Annotation, tol: float = 1e-5) -> bool:
    """Same elements (ids, classes, attributes, confidence; vertices within ``tol`` m), in any order
    (the review lists the least confident first)."""
    if len(a.elements) != len(b.elements):
        return False
    for x, y in zip(sorted(a.elements, key=lambda e: e.id), sorted(b.elements, key=lambda e: e.id)):
        if (x.id, x.cls, x.attributes, round(x.confidence, 6)) != (y.id, y.cls, y.attributes, round(y.confidence, 6)):
            return False
        if x.geometry.geom_type != y.geometry.geom_type:
            return False
        cx = np.asarray(x.geometry.exterior.coords if x.geometry.geom_type == "Polygon" else x.geometry.coords)
        cy = np.asarray(y.geometry.exterior.coords if y.geometry.geom_type == "Polygon" else y.geometry.coords)
        if cx.shape != cy.shape or not np.allclose(cx, cy, rtol=0.0, atol=tol):
            return False
    return True


def _review_meta(view: MapView, opened_from: str) -> dict:
    return {
        "format": REVIEW_FORMAT,
        "version": REVIEW_VERSION,
        "view_factor": view.factor,
        "pixelmap_size": [view.full.width, view.full.height],
        "pixelmap_world_from_pixelmap": view.full.world_from_pixelmap().tolist(),
        "opened_from": opened_from,
    }


def labelme_document(ann: Annotation, view: MapView, image: Path, label_dir: Path, opened_from: str) -> dict:
    """The LabelMe document of ``ann`` over the view, its image path relative to ``label_dir``,
    with the ``bddmap_review`` record."""
    rel = Path(os.path.relpath(image.absolute(), label_dir.absolute())).as_posix()
    doc = to_labelme(ann, view.grid, image_path=rel)
    # the least confident pre-annotations first (LabelMe lists the shapes in this order): a reviewer starts
    # with the doubtful ones; drawn or reviewed shapes (confidence 1) keep their order after them
    doc["shapes"] = sorted(doc["shapes"], key=shape_confidence)
    doc["bddmap_review"] = _review_meta(view, opened_from)
    return doc


def shape_confidence(shape: dict) -> float:
    """A LabelMe shape's bddmap confidence (1 for a shape drawn in LabelMe)."""
    return record_confidence(shape.get("bddmap") if isinstance(shape, dict) else None)


def record_confidence(record) -> float:
    """The confidence in a shape's ``bddmap`` record (LabelMe keeps it in ``Shape.other_data``); 1 without one."""
    try:
        return float(record["confidence"]) if isinstance(record, dict) else 1.0
    except (KeyError, TypeError, ValueError):
        return 1.0
