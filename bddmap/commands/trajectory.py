"""``bddmap trajectory CLIP.mov``: ingest a clip and compute its per-frame GPS trajectory."""

from __future__ import annotations

import sys
from pathlib import Path

from ..core.errors import RejectedClip
from ..ingest.stage import ingest
from ..trajectory.stage import run_stage, world_moved_warning
from .common import add_force, add_no_gps, add_quiet, add_trajectory_options, trajectory_config
from ..trajectory.visual import visual_summary

HELP = "ingest a clip (video + info JSON) and compute one smoothed GPS pose per frame"


def add_arguments(p) -> None:
    p.add_argument("video", type=Path, metavar="CLIP.mov", help="the clip's video")
    p.add_argument("--info", type=Path, help="its info JSON (default: found beside the video or in an info/ folder)")
    p.add_argument(
        "--out",
        type=Path,
        metavar="DIR",
        help="clip folder (default: ../clips/<id>/ for a video in a videos/ folder, else <video folder>/<id>/)",
    )
    add_trajectory_options(p)
    add_no_gps(p)
    add_force(p)
    add_quiet(p)


def run(args) -> int:
    ing = ingest(args.video, info=args.info, clip_dir=args.out, force=args.force, quiet=args.quiet, no_gps=args.no_gps)
    try:
        res = run_stage(ing.clip, trajectory_config(args), force=args.force, quiet=args.quiet)
    except RejectedClip as r:
        print(f"{args.video}: rejected ({r.reason}): {r.message}", file=sys.stderr)
        return 1
    t, rep = res.trajectory, res.trajectory.report
    state = "up to date" if res.skipped else "trajectory written"
    if rep.get("source") == "visual_odometry":
        print(f"{res.clip.path('trajectory')}: {state}: {t.frame_count} frames, {visual_summary(rep)}")
        moved = None if res.skipped else world_moved_warning(res.clip, t)
        if moved:
            print(f"{args.video}: warning: {moved}", file=sys.stderr)
        return 0
    print(
        f"{res.clip.path('trajectory')}: {state}: {t.frame_count} frames, "
        f"{rep.get('distance_travelled_m', 0):.0f} m travelled, {rep.get('n_used')} GPS fixes "
        f"(median accuracy {rep.get('median_accuracy_m') or float('nan'):.0f} m), moving {100 * t.moving.mean():.0f} %"
    )
    return 0
