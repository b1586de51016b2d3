"""``bddmap export``: a clip's annotation in the formats other tools read.

Formats (``data_spec/formats.md`` documents each file):

=========  ==============================================  =====================================
format     files under ``<out>/<clip_id>/``                 needs (besides the annotation)
=========  ==============================================  =====================================
bddmap     ``annotation.json``                              -
nuscenes   ``maps/expansion/<map>.json``, sidecar           (pixelmap.json, trajectory.json)
labelme    ``labelme.json`` + ``pixelmap.png`` (a copy)      pixelmap.json, pixelmap.png
geojson    ``elements.geojson``                             -
masks      ``scene_masks.npz``, ``frames.npz``, ``masks.json``, ``overlay.png``
                                                            (pixelmap.*, trajectory.json)
=========  ==============================================  =====================================

The annotation is ``annotation.json`` (a review) when the clip has one, else
``elements.json``.  All clips are read and checked before anything is written;
no existing file is replaced without ``overwrite``; every file is written
atomically.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable

import numpy as np

from .. import __version__
from ..core.annotation import Annotation
from ..core.clipdir import ClipDir
from ..core.errors import InputError
from ..core.geometry import BevGrid
from ..core.io import read_image
from ..core.products import PixelmapInfo
from ..core.rasterize import RasterStyle
from ..core.schemas import validate
from . import geojson, labelme, masks, nuscenes
from .inputs import check_same_clip, load_clip_annotation, load_poses
from .output import Output, check_free, safe_folder_name, write_outputs
from .overlay import draw_overlay

FORMATS = ("bddmap", "nuscenes", "labelme", "geojson", "masks")
OVERLAY = "overlay.png"


@dataclass(frozen=True)
class ExportOptions:
    source: str = "auto"  # auto | annotation | elements
    nuscenes: nuscenes.NuscenesConfig = field(default_factory=nuscenes.NuscenesConfig)
    style: RasterStyle = field(default_factory=RasterStyle)
    bev: BevGrid = field(default_factory=BevGrid)
    scene_resolution: float = 0.15  # m per cell of the scene masks
    frame_step: int = 1  # per-frame masks of every n-th frame
    overlay: bool = False  # also write overlay.png (always with masks)


@dataclass
class ClipInputs:
    clip: ClipDir
    ann: Annotation
    ann_name: str
    pixelmap: PixelmapInfo | None
    poses: np.ndarray | None


def _targets(fmt: str, opts: ExportOptions) -> list[str]:
    """Every file the format may write (relative to the clip's output folder)."""
    t = {
        "bddmap": ["annotation.json"],
        "nuscenes": [nuscenes.map_file(opts.nuscenes), nuscenes.SIDECAR],
        "labelme": [labelme.OUTPUT, labelme.IMAGE],
        "geojson": [geojson.OUTPUT],
        "masks": list(masks.OUTPUTS) + [OVERLAY],
    }[fmt]
    if opts.overlay and OVERLAY not in t:
        t.append(OVERLAY)
    return t


def read_inputs(clip_dir, fmt: str, opts: ExportOptions) -> ClipInputs:
    """Load and check everything ``fmt`` uses from one clip folder."""
    clip = ClipDir(Path(clip_dir))
    clip.require_accepted("export")
    ann, name = load_clip_annotation(clip, opts.source)
    safe_folder_name(ann.clip_id, clip.root / name)
    if clip.exists("clip"):  # the folder's own id decides (the export folder is named after it)
        own = clip.load_json("clip")
        own_id = own.get("clip_id") if isinstance(own, dict) else None
        if isinstance(own_id, str) and own_id != ann.clip_id:
            raise InputError(f"$.clip_id: {ann.clip_id!r} but this folder is clip {own_id!r} (clip.json)",
                             clip.root / name)
    pm = None
    if fmt == "labelme":
        pm = clip.load_pixelmap(require_image=True)
    elif (fmt in ("nuscenes", "masks") or opts.overlay) and clip.exists("pixelmap_meta"):
        draws = fmt == "masks" or opts.overlay
        pm = clip.load_pixelmap(require_image=draws and clip.exists("pixelmap"))
    if pm is not None:
        check_same_clip(ann, name, pm)
    poses = load_poses(clip, ann, name, None if pm is None else pm.meta) if fmt in ("nuscenes", "masks") else None
    return ClipInputs(clip, ann, name, pm, poses)


def _overlay(inp: ClipInputs, grid) -> Output:
    image = None
    if inp.pixelmap is not None and inp.pixelmap.image_path.is_file():
        grid, image = inp.pixelmap.grid, read_image(inp.pixelmap.image_path)
    return Output(OVERLAY, "png", draw_overlay(inp.ann, grid, image))


def build(inp: ClipInputs, fmt: str, opts: ExportOptions, progress=None) -> tuple[list[Output], list[str]]:
    """The outputs of one clip in one format (nothing written yet) and notes for the user."""
    ann, notes = inp.ann, []
    grid = inp.pixelmap.grid if inp.pixelmap is not None else None
    if fmt == "bddmap":
        obj = ann.to_json()
        obj["produced_by"] = {
            "stage": "export", "bddmap_version": __version__, "format": "bddmap", "source_file": inp.ann_name
        }
        validate("annotation", obj, inp.clip.path(inp.ann_name))
        outs = [Output("annotation.json", "json", obj)]
    elif fmt == "geojson":
        outs = [Output(geojson.OUTPUT, "json", geojson.to_geojson(ann, inp.clip.path(inp.ann_name)))]
    elif fmt == "labelme":
        doc = labelme.to_labelme(ann, grid, labelme.IMAGE)
        validate("labelme", doc, labelme.OUTPUT)
        outs = [Output(labelme.OUTPUT, "json", doc), Output(labelme.IMAGE, "copy", inp.pixelmap.image_path)]
    elif fmt == "nuscenes":
        extent = None
        if grid is not None:
            r = grid.resolution
            extent = (grid.x0, grid.y0 - (grid.height - 1) * r, grid.x0 + (grid.width - 1) * r, grid.y0)
        xy = inp.poses[:, :2] if inp.poses is not None else None
        doc, side = nuscenes.to_nuscenes(ann, opts.nuscenes, extent, xy, inp.ann_name)
        outs = [Output(nuscenes.map_file(opts.nuscenes), "json", doc), Output(nuscenes.SIDECAR, "json", side)]
        ra = side["road_area"]
        n_bound = sum(e.cls == "boundary" for e in ann.elements)
        if n_bound and ra["boundary_coverage"] < 0.9:
            notes.append(
                f"only {ra['boundary_coverage']:.0%} of the boundary length is on the edge of the derived road area "
                f"({ra['faces']} road_segment polygons); HDMapNet-style boundaries will miss the rest"
            )
    elif fmt == "masks":
        outs, grid, notes = masks.build_masks(
            ann, grid, inp.poses, opts.style, opts.bev, opts.scene_resolution, opts.frame_step, progress
        )
        outs.append(_overlay(inp, grid))
    else:
        raise ValueError(f"unknown format {fmt!r}; one of {FORMATS}")
    if opts.overlay and fmt != "masks":
        if grid is None:
            grid = masks.scene_grid_for(ann, None, opts.scene_resolution)
        outs.append(_overlay(inp, grid))
    return outs, notes


def export_clips(
    clip_dirs,
    fmt: str,
    out,
    overwrite: bool = False,
    opts: ExportOptions = ExportOptions(),
    log: Callable[[str], None] = print,
    progress=None,
) -> list[Path]:
    """Export every clip to ``<out>/<clip_id>/``; returns the written files.

    All clips are read, validated and checked for existing outputs first, so a
    bad input or an existing file stops the export before anything is written.
    """
    if fmt not in FORMATS:
        raise ValueError(f"unknown format {fmt!r}; one of {FORMATS}")
    out = Path(out)
    if out.exists() and not out.is_dir():
        raise InputError("--out must be a folder", out)
    inputs = [read_inputs(d, fmt, opts) for d in clip_dirs]
    seen: dict[str, Path] = {}
    for inp in inputs:
        if inp.ann.clip_id in seen:
            raise InputError(
                f"clip id {inp.ann.clip_id!r} also comes from {seen[inp.ann.clip_id]}: outputs would collide",
                inp.clip.root,
            )
        seen[inp.ann.clip_id] = inp.clip.root
    sources = {inp.clip.root.resolve(): inp.clip.root for inp in inputs}
    for inp in inputs:
        dest = (out / inp.ann.clip_id).resolve()
        if dest in sources:  # e.g. --out the dataset's clips/ folder: the export would replace the clip's own files
            raise InputError(f"--out {out} would write {inp.ann.clip_id}'s export into the clip folder "
                             f"{sources[dest]} itself (its annotation.json); choose another folder", out)
        check_free([out / inp.ann.clip_id / t for t in _targets(fmt, opts)], overwrite)
    written: list[Path] = []
    for inp in inputs:
        log(f"{inp.ann.clip_id}: using {inp.ann_name} ({len(inp.ann.elements)} elements, source {inp.ann.source})")
        outs, notes = build(inp, fmt, opts, progress)
        for n in notes:
            log(f"{inp.ann.clip_id}: note: {n}")
        paths = write_outputs(out / inp.ann.clip_id, outs, overwrite)
        for p in paths:
            log(f"  wrote {p}")
        written += paths
    return written
