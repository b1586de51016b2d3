"""What the exporters read from a clip folder, each file validated with one clear error.

* the annotation: ``annotation.json`` (a person's review) when it exists, else
  ``elements.json`` (the automatic pre-annotation); ``source`` forces one;
* ``pixelmap.json`` (+ the size of ``pixelmap.png``): the north-up grid of the map;
* ``trajectory.json``: the per-frame poses (x, y, yaw) in world (those the pixel map was drawn
  with: ``pixelmap.json`` ``refined_poses`` after ``--refine``).

Every problem raises ``InputError(message, path)`` naming the file and, where
it is in the file, the JSON path (``$.world_from_pixelmap[1][1]``).
"""

from __future__ import annotations

import numpy as np

from ..core.annotation import Annotation, load_annotation
from ..core.clipdir import ClipDir
from ..core.errors import InputError
from ..core.products import PixelmapInfo
from ..core.schemas import SCHEMA_DIR, validate
from ..pixelmap.stage import map_poses

SOURCES = ("auto", "annotation", "elements")


def load_clip_annotation(clip: ClipDir, source: str = "auto") -> tuple[Annotation, str]:
    """The clip's annotation and the file name it came from.

    ``source``: ``auto`` = ``annotation.json`` if it exists, else ``elements.json``.
    """
    if source not in SOURCES:
        raise ValueError(f"source must be one of {SOURCES}, got {source!r}")
    if not clip.root.is_dir():
        raise InputError("clip folder not found", clip.root)
    if source == "auto":
        name = "annotation" if clip.exists("annotation") else "elements"
        if name == "elements" and not clip.exists("elements"):
            raise InputError("no annotation.json or elements.json in this clip folder", clip.root)
    else:
        name = source
    path = clip.path(name)
    return load_annotation(path), path.name


def _check_gps_alike(ours, theirs, ann_name: str, path) -> None:
    """``InputError`` (naming ``path``) when one of two geo origins is null and the other not: one file
    was mapped with GPS, the other without, so their world frames are not the same."""
    if (ours is None) != (theirs is None):
        raise InputError(f"$.geo_origin: {'null' if ours is None else 'set'} but {'null' if theirs is None else 'set'} "
                         f"in {ann_name}: not the same world frame", path)


def check_same_clip(ann: Annotation, ann_name: str, pm: PixelmapInfo) -> None:
    """The pixel map must belong to the annotation's clip and world frame."""
    if pm.clip_id != ann.clip_id:
        raise InputError(f"$.clip_id: {pm.clip_id!r} but {ann_name} is of clip {ann.clip_id!r}", pm.meta_path)
    a, b = ann.geo_origin, pm.geo_origin
    _check_gps_alike(b, a, ann_name, pm.meta_path)
    if a is None:
        return
    for key in ("latitude", "longitude", "height"):
        if not np.isclose(getattr(a, key), getattr(b, key), rtol=0.0, atol=1e-9):
            raise InputError(
                f"$.geo_origin.{key}: {getattr(b, key)!r} differs from {ann_name} ({getattr(a, key)!r}): "
                "not the same world frame",
                pm.meta_path,
            )


def load_poses(clip: ClipDir, ann: Annotation | None = None, ann_name: str = "the annotation",
               meta: dict | None = None) -> np.ndarray | None:
    """``(N, 3)`` poses (x, y, yaw): the ones the pixel map was drawn with (``pixelmap.json``
    ``refined_poses`` after ``--refine``, else ``trajectory.json``'s; ``pixelmap.stage.map_poses``),
    or None when there is no ``trajectory.json``.  ``meta``: the validated ``pixelmap.json``, if read.

    With ``ann``, the trajectory must be of the same clip and world frame.
    """
    if not clip.exists("trajectory"):
        return None
    path = clip.path("trajectory")
    d = clip.load_json("trajectory")
    if (SCHEMA_DIR / "trajectory.schema.json").is_file():
        validate("trajectory", d, path)
    if not isinstance(d, dict):
        raise InputError("$: expected an object", path)
    if ann is not None:
        if "clip_id" in d and d["clip_id"] != ann.clip_id:
            raise InputError(f"$.clip_id: {d['clip_id']!r} but {ann_name} is of clip {ann.clip_id!r}", path)
        _check_gps_alike(d.get("geo_origin"), ann.geo_origin, ann_name, path)
        if isinstance(d.get("geo_origin"), dict) and ann.geo_origin is not None:
            g = d["geo_origin"]
            for key in ("latitude", "longitude"):
                v = g.get(key)
                if isinstance(v, (int, float)) and not np.isclose(v, getattr(ann.geo_origin, key), rtol=0.0, atol=1e-9):
                    raise InputError(
                        f"$.geo_origin.{key}: {v!r} differs from {ann_name} ({getattr(ann.geo_origin, key)!r}): "
                        "not the same world frame",
                        path,
                    )
    frames = d.get("frames")
    if not isinstance(frames, dict):
        raise InputError("$.frames: missing (expected an object of per-frame arrays x, y, yaw)", path)
    cols = []
    for key in ("x", "y", "yaw"):
        v = frames.get(key)
        if not isinstance(v, list):
            raise InputError(f"$.frames.{key}: missing or not an array", path)
        for i, x in enumerate(v):
            if isinstance(x, bool) or not isinstance(x, (int, float)) or not np.isfinite(x):
                raise InputError(f"$.frames.{key}[{i}]: {x!r} is not a finite number", path)
        cols.append(np.asarray(v, dtype=float))
    if not len(cols[0]) == len(cols[1]) == len(cols[2]):
        raise InputError(
            f"$.frames: x, y and yaw have different lengths ({len(cols[0])}, {len(cols[1])}, {len(cols[2])})", path
        )
    # the reviewed annotation lies on the pixel map: the refined poses where --refine drew it
    return map_poses(clip, np.stack(cols, axis=1), meta)[0]
