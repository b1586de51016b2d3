"""``bddmap build-pixelmap CLIP.mov``: the whole pipeline for one clip."""

from __future__ import annotations

import sys
from dataclasses import replace
from pathlib import Path

from ..calibration.odometry import quality_warnings, scale_summary
from ..core.validate import positive_float
from ..pipeline import PipelineConfig, process_clip
from ..trajectory.stage import world_moved_warning
from ..trajectory.visual import visual_summary
from .common import (add_camera_options, add_force, add_no_gps, add_quiet, add_refine, add_trajectory_options, camera_config, map_resolution,
                     no_gps_focal_error, no_gps_refine_error, trajectory_config)

HELP = "trajectory -> calibration -> IPM ground-plane pixel map (+ source-frame raster) -> pre-annotations"


def add_arguments(p) -> None:
    p.add_argument("video", type=Path, metavar="CLIP.mov", help="the clip's video")
    p.add_argument("--info", type=Path, help="its info JSON (default: found beside the video or in an info/ folder)")
    p.add_argument("--out", type=Path, metavar="DIR", help="clip folder (default: ../clips/<id>/ for a video in videos/, else <video folder>/<id>/)")
    p.add_argument("--resolution", type=map_resolution, default=0.05, metavar="M_PER_PX", help="pixel-map resolution (default 0.05 m/px)")
    p.add_argument("--max-range", type=positive_float, default=22.0, metavar="M", help="use the ground up to this far ahead (default 22 m)")
    add_camera_options(p)
    p.add_argument("--lanes", type=Path, metavar="FILE", help="lane lines per frame from another detector (data_spec/lanes.md)")
    add_refine(p)
    add_trajectory_options(p)
    add_no_gps(p)
    add_force(p)
    add_quiet(p)


def run(args) -> int:
    if (err := no_gps_focal_error("build-pixelmap", args)) is not None:
        return err
    if (err := no_gps_refine_error("build-pixelmap", "CLIP.mov [options]", args)) is not None:
        return err
    cfg = PipelineConfig(lanes_path=args.lanes, no_gps=args.no_gps)
    cfg = replace(cfg, pixelmap=replace(cfg.pixelmap, resolution=args.resolution, max_range=args.max_range,
                                                     refine=args.refine),
                  calibration=camera_config(args, cfg.calibration), trajectory=trajectory_config(args))
    res = process_clip(args.video, info=args.info, clip_dir=args.out, config=cfg, force=args.force, quiet=args.quiet)
    if res.status != "accepted":
        print(f"{args.video}: rejected ({res.reason}): {res.message} [recorded in {res.clip.path('clip')}]", file=sys.stderr)
        return 1
    m = res.pixelmap
    quality = res.clip.load_calibration().quality
    scale = quality.get("gps_to_visual_speed")
    for warning in quality_warnings(quality):
        print(f"{args.video}: warning: {warning}", file=sys.stderr)
    done = ", ".join(f"{k} {v}" for k, v in res.stages.items())
    if args.no_gps:
        traj = res.clip.load_trajectory()
        print(f"{args.video}: without GPS: {visual_summary(traj.report)}", file=sys.stderr)
        moved = world_moved_warning(res.clip, traj) if res.stages.get("trajectory") == "done" else None
        if moved:
            print(f"{args.video}: warning: {moved}", file=sys.stderr)
    print(
        f"{res.clip.root}: accepted: {m['frames_written']} frames, pixel map {m['width']} x {m['height']} px "
        f"({m['width'] * m['resolution']:.0f} x {m['height'] * m['resolution']:.0f} m at {m['resolution']} m/px), "
        f"{scale_summary(scale)}, {res.seconds:.1f} s ({done})"
    )
    return 0
