"""``bddmap build-dataset VIDEOS INFOS --out DATASET [--executor local|ray]``: many clips, in parallel, resumable."""

from __future__ import annotations

import os
import sys
from dataclasses import replace
from pathlib import Path

from ..core.validate import fraction, positive_int
from ..dataset.build import build_dataset
from ..pipeline import PipelineConfig
from .common import (add_force, add_no_gps, add_quiet, add_refine, add_trajectory_options, no_gps_refine_error,
                     trajectory_config, usage_error)

HELP = "run the pipeline over many clips (process pool or Ray, resumable) with a rejection report, splits and statistics"


def add_arguments(p) -> None:
    p.add_argument("videos", type=Path, metavar="VIDEOS_DIR", help="folder of videos (<id>.mov, searched recursively)")
    p.add_argument("infos", type=Path, metavar="INFO_DIR", nargs="?",
                   help="folder of info JSON files (<id>.json); not with --no-gps")
    p.add_argument("--out", type=Path, required=True, metavar="DATASET", help="the dataset folder (created or resumed)")
    p.add_argument("--workers", type=positive_int, default=os.cpu_count() or 1, metavar="N",
                   help="worker processes (default: the cores); with --executor ray, the CPUs of the local Ray "
                        "instance it starts (a cluster uses all of its own)")
    p.add_argument("--executor", choices=("local", "ray"), default="local",
                   help="local: a process pool on this machine (default); ray: tasks on Ray, for several machines "
                        "(optional extra: pip install 'bddmap[ray]'; every node needs bddmap and the folders "
                        "at the same paths)")
    p.add_argument("--ray-address", metavar="ADDR",
                   help="with --executor ray: the cluster to join ('auto': this machine's cluster from `ray start`, "
                        "HOST:PORT, or ray://HOST:10001); default: $RAY_ADDRESS, else a new local Ray instance "
                        "that is stopped at the end")
    p.add_argument("--limit", type=positive_int, metavar="K", help="only the first K clips (by id)")
    p.add_argument("--attributes", type=Path, metavar="FILE", help="BDD100K labels JSON with weather/scene/timeofday attributes")
    p.add_argument("--val-fraction", type=fraction, default=46 / 446,
                   help="share of scenes in val (default 46/446, as the paper); when DATASET/splits.json exists, "
                        "its scenes keep their split and this is the share of the new scenes (0: all to train)")
    p.add_argument("--resplit", action="store_true",
                   help="split every scene anew instead of keeping an existing splits.json")
    add_trajectory_options(p)
    add_refine(p)
    add_no_gps(p)
    add_force(p)
    add_quiet(p)


def run(args) -> int:
    if (args.infos is None) != args.no_gps:
        return usage_error("build-dataset", "VIDEOS_DIR INFO_DIR --out DATASET (or VIDEOS_DIR --no-gps --out DATASET)",
                           "INFO_DIR and --no-gps exclude each other" if args.no_gps else "INFO_DIR is required (or --no-gps)")
    if (err := no_gps_refine_error("build-dataset", "VIDEOS_DIR --no-gps --out DATASET", args)) is not None:
        return err
    executor = None
    if args.executor == "ray":
        from ..dataset.ray_executor import RayExecutor

        executor = RayExecutor(address=args.ray_address, num_cpus=args.workers)
    elif args.ray_address:
        print("bddmap build-dataset: error: --ray-address needs --executor ray", file=sys.stderr)
        return 2
    config = PipelineConfig(trajectory=trajectory_config(args), no_gps=args.no_gps)
    config = replace(config, pixelmap=replace(config.pixelmap, refine=args.refine))
    res = build_dataset(args.videos, args.infos, args.out, workers=args.workers, limit=args.limit, force=args.force,
                        quiet=args.quiet, attributes=args.attributes, val_fraction=args.val_fraction, resplit=args.resplit,
                        executor=executor, config=config)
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
