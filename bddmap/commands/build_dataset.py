"""``bddmap build-dataset VIDEOS INFOS --out DATASET``: many clips, in parallel, resumable."""

from __future__ import annotations

import os
from pathlib import Path

from ..dataset import build_dataset
from .common import add_force, add_quiet, positive_int

HELP = "run the pipeline over many clips (process pool, resumable) with a rejection report, splits and statistics"


def add_arguments(p) -> None:
    p.add_argument("videos", type=Path, metavar="VIDEOS_DIR", help="folder of videos (<id>.mov, searched recursively)")
    p.add_argument("infos", type=Path, metavar="INFO_DIR", help="folder of info JSON files (<id>.json)")
    p.add_argument("--out", type=Path, required=True, metavar="DATASET", help="the dataset folder (created or resumed)")
    p.add_argument("--workers", type=positive_int, default=os.cpu_count() or 1, metavar="N", help="worker processes (default: the cores)")
    p.add_argument("--limit", type=positive_int, metavar="K", help="only the first K clips (by id)")
    p.add_argument("--attributes", type=Path, metavar="FILE", help="BDD100K labels JSON with weather/scene/timeofday attributes")
    p.add_argument("--val-fraction", type=float, default=46 / 446, help="share of scenes in val (default 46/446, as the paper)")
    add_force(p)
    add_quiet(p)


def run(args) -> int:
    res = build_dataset(args.videos, args.infos, args.out, workers=args.workers, limit=args.limit, force=args.force,
                        quiet=args.quiet, attributes=args.attributes, val_fraction=args.val_fraction)
    n = len(res["rows"])
    rejected = {}
    for r in res["rows"]:
        if r["status"] != "accepted":
            rejected[r.get("reason")] = rejected.get(r.get("reason"), 0) + 1
    why = ", ".join(f"{k} {v}" for k, v in sorted(rejected.items(), key=lambda kv: -kv[1])) or "none rejected"
    print(f"{args.out}: {len(res['accepted'])} of {n} clips accepted ({why}); "
          f"train {len(res['split']['train'])} / val {len(res['split']['val'])}; {res['seconds']:.0f} s; "
          f"index {args.out / 'index.json'}")
    return 0
