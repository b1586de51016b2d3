"""``bddmap export CLIP_DIR... --format F --out DIR``: write clips in other tools' formats."""

from __future__ import annotations

import argparse

from ..export import FORMATS, ExportOptions, export_clips
from ..export.nuscenes import MAP_NAMES, NuscenesConfig
from ..core.geometry import BevGrid
from ..core.progress import progress
from ..core.rasterize import RasterStyle
from ..core.validate import positive_int
from .common import add_quiet, map_resolution

HELP = "export clips as bddmap, nuscenes, labelme, geojson or masks (data_spec/formats.md)"


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("clip_dirs", nargs="+", metavar="CLIP_DIR", help="clip folders (annotation.json or elements.json)")
    p.add_argument("--format", required=True, choices=FORMATS, help="output format")
    p.add_argument("--out", required=True, metavar="DIR", help="output folder; each clip goes to DIR/<clip_id>/")
    p.add_argument("--overwrite", action="store_true", help="replace existing output files")
    p.add_argument("--source", choices=("auto", "annotation", "elements"), default="auto",
                   help="which annotation: auto = annotation.json if reviewed, else elements.json")
    p.add_argument("--overlay", action="store_true", help="also write overlay.png (masks always does)")
    g = p.add_argument_group("nuscenes")
    g.add_argument("--nuscenes-map", choices=MAP_NAMES, default="boston-seaport",
                   help="map file name the devkit accepts (default boston-seaport)")
    g = p.add_argument_group("masks (HDMapNet conventions)")
    g.add_argument("--thickness", type=positive_int, default=5, help="line width in cells (default 5)")
    g.add_argument("--ped-crossing", choices=("outline", "edges", "filled"), default="outline",
                   help="crossings as outline (default), two longest edges, or filled")
    g.add_argument("--labels", choices=("onehot", "multilabel"), default="onehot",
                   help="onehot = HDMapNet overlap filter (default); multilabel = classes drawn independently")
    g.add_argument("--snapped", action="store_true",
                   help="HDMapNet's own drawing: vertices snapped to cells, cv2.polylines (default: exact bands)")
    g.add_argument("--scene-resolution", type=map_resolution, default=0.15, help="m per scene cell (default 0.15)")
    g.add_argument("--frame-step", type=positive_int, default=1, help="per-frame masks of every n-th frame")
    add_quiet(p)


def run(args) -> int:
    opts = ExportOptions(
        source=args.source,
        nuscenes=NuscenesConfig(map_name=args.nuscenes_map),
        style=RasterStyle(thickness=args.thickness, ped_crossing=args.ped_crossing, labels=args.labels,
                          subpixel=not args.snapped),
        bev=BevGrid(),
        scene_resolution=args.scene_resolution,
        frame_step=args.frame_step,
        overlay=args.overlay,
    )
    bar = (lambda it: progress(it, desc="frame masks", unit="chunk")) if not args.quiet else None
    export_clips(args.clip_dirs, args.format, args.out, args.overwrite, opts, log=print, progress=bar)
    return 0
