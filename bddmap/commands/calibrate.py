"""``bddmap calibrate CLIP.mov``: camera intrinsics, mount yaw/pitch and height of a clip."""

from __future__ import annotations

import sys
from pathlib import Path

from ..calibration.odometry import quality_warnings, scale_summary
from ..calibration.stage import run_stage
from ..core.errors import RejectedClip
from ..ingest.stage import ingest
from ..trajectory.stage import run_stage as run_trajectory
from .common import (add_camera_options, add_force, add_no_gps, add_quiet, add_trajectory_options, camera_config,
                     no_gps_focal_error, trajectory_config)

HELP = "estimate the camera of a clip (K, mount yaw/pitch, height) from its ego-lane lines on straight road"


def add_arguments(p) -> None:
    p.add_argument("video", type=Path, metavar="CLIP.mov", help="the clip's video")
    p.add_argument("--info", type=Path, help="its info JSON (default: found beside the video or in an info/ folder)")
    p.add_argument("--out", type=Path, metavar="DIR", help="clip folder (default: as for `bddmap trajectory`)")
    add_camera_options(p)
    add_trajectory_options(p)
    add_no_gps(p)
    p.add_argument("--lanes", type=Path, metavar="FILE",
                   help="lane lines per frame from another detector (data_spec/lanes.md) instead of the built-in one")
    add_force(p)
    add_quiet(p)


def run(args) -> int:
    if (err := no_gps_focal_error("calibrate", args)) is not None:
        return err
    config = camera_config(args)
    ing = ingest(args.video, info=args.info, clip_dir=args.out, force=args.force, quiet=args.quiet, no_gps=args.no_gps)
    try:
        if not args.no_gps:  # without GPS the calibration comes first (the trajectory needs it)
            run_trajectory(ing.clip, trajectory_config(args), force=args.force)
        res = run_stage(ing.clip, config, lanes_path=args.lanes, force=args.force, quiet=args.quiet)
    except RejectedClip as r:
        print(f"{args.video}: rejected ({r.reason}): {r.message}", file=sys.stderr)
        return 1
    c = res.calibration
    scale = c.quality.get("gps_to_visual_speed")
    for warning in quality_warnings(c.quality):
        print(f"{args.video}: warning: {warning}", file=sys.stderr)
    state = "up to date" if res.skipped else "calibration written"
    print(
        f"{res.clip.path('calibration')}: {state}: yaw {c.yaw_deg:+.2f} deg, pitch {c.pitch_deg:+.2f} deg, "
        f"height {c.camera_height:.2f} m ({c.method.get('height_source')}), {c.spread.get('n_inliers')} of {c.spread.get('n_key_frames')} key frames agree, "
        f"spread yaw {c.spread.get('yaw_deg', 0):.2f} / pitch {c.spread.get('pitch_deg', 0):.2f} deg, {scale_summary(scale)}"
    )
    return 0
