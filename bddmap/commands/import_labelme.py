"""``bddmap import-labelme LABELME_JSON CLIP_DIR``: a reviewed LabelMe file back to annotation.json."""

from __future__ import annotations

import argparse

from ..export.labelme import import_labelme

HELP = "read a LabelMe file of a clip's pixel map back into annotation.json (source: review)"


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("labelme_json", metavar="LABELME_JSON", help="LabelMe file (from export --format labelme or review)")
    p.add_argument("clip_dir", metavar="CLIP_DIR", help="the clip folder whose pixelmap.json it was drawn on")
    p.add_argument("--out", metavar="PATH", help="output annotation file (default CLIP_DIR/annotation.json)")
    p.add_argument("--overwrite", action="store_true", help="replace an existing output file (a copy of it is kept in CLIP_DIR/review/history/)")


def run(args) -> int:
    path, ann, kept = import_labelme(args.labelme_json, args.clip_dir, args.out, args.overwrite)
    print(f"{ann.clip_id}: {len(ann.elements)} elements from {args.labelme_json} -> {path}"
          + ("" if kept is None else f"; the previous file kept as {kept}"))
    return 0
