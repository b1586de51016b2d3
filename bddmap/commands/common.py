"""Options shared by several subcommands, defined once."""

from __future__ import annotations

import argparse
import sys
from dataclasses import replace

from ..calibration.config import CalibrationConfig
from ..trajectory.config import TrajectoryConfig
from ..core.validate import bounded_float


def add_quiet(p: argparse.ArgumentParser) -> None:
    p.add_argument("--quiet", "-q", action="store_true", help="no progress bars")


def add_force(p: argparse.ArgumentParser) -> None:
    p.add_argument("--force", action="store_true", help="redo stages even when their outputs are up to date")


#: metres per map pixel / cell: finer than 5 mm is no detail an IPM of a dashcam frame has (and a 30 m
#: footprint alone would be 6000 x 6000 px and more); coarser than 1 m leaves a lane line less than a pixel
map_resolution = bounded_float(0.005, 1.0, "m per pixel")


def add_camera_options(p: argparse.ArgumentParser) -> None:
    """The calibration's camera options, shared by ``calibrate`` and ``build-pixelmap`` (so that a
    pixel-map run keeps what a ``calibrate`` run was told: the stage compares its config)."""
    c = CalibrationConfig()
    p.add_argument("--focal", type=_focal, metavar="PX|auto",
                   help="focal length in pixels (default 700 x width / 1280), or auto: estimated from the ego "
                        "lane's width (the --lane-width prior, or --height) and the GPS speed (needs the GPS)")
    p.add_argument("--lane-width", type=bounded_float(1.5, 8.0, "m"), default=c.lane_width, metavar="M",
                   help=f"width of the ego lane that fixes the camera height (default {c.lane_width:g} m)")
    p.add_argument("--height", type=bounded_float(c.min_height, c.max_height, "m"), metavar="M",
                   help="camera height above the ground, if known (overrides --lane-width and the height from motion)")
    p.add_argument("--no-motion-height", action="store_true",
                   help="take the height from the lane-width prior only, not from the road's motion against the GPS "
                        "speed nor from the scale check (except on a lane bounded by a road edge)")
    p.add_argument("--strict", action="store_true",
                   help=f"reject a clip whose GPS speed and the road speed the camera sees differ by more than "
                        f"{100 * c.scale_check.max_ratio_error:g} %% (scale_disagreement) instead of warning")


_focal_px = bounded_float(50.0, 20000.0, "px")


def _focal(text: str):
    """``--focal``: a number of pixels or ``auto``."""
    return "auto" if text.strip().lower() == "auto" else _focal_px(text)


def add_device(p: argparse.ArgumentParser, what: str) -> None:
    """``--device auto|cpu|cuda`` (auto: CUDA when torch sees a GPU, else the CPU); ``what`` ends the help."""
    p.add_argument("--device", choices=("auto", "cpu", "cuda"), default="auto",
                   help=f"where the networks run: auto (default): CUDA when torch sees a GPU, else the CPU; cpu; cuda ({what})")


def add_trajectory_options(p: argparse.ArgumentParser) -> None:
    """The trajectory stage's options: ``--min-duration S``, the shortest clip it accepts (a rejection
    ``too_short``), and ``--gps-lag S``, the receiver's lag behind the video."""
    d = TrajectoryConfig().min_duration_s
    p.add_argument("--min-duration", type=bounded_float(1.0, 3600.0, "s"), default=d, metavar="S",
                   help=f"reject a clip shorter than this (default {d:g} s; BDD100K clips last 20-40 s)")
    p.add_argument("--gps-lag", type=bounded_float(-10.0, 10.0, "s"), default=0.0, metavar="S",
                   help="the GPS receiver's lag behind the video: a fix stamped t describes t - S (default 0; the "
                        "calibration estimates it from the camera's motion and warns when it is 0.5 s or more)")


def add_no_gps(p: argparse.ArgumentParser) -> None:
    """``--no-gps``: a video without its info JSON (any dashcam)."""
    p.add_argument("--no-gps", action="store_true",
                   help="the video alone (no info JSON is read): the trajectory comes from the camera's motion on the "
                        "road, its scale from the camera height (--height, else the --lane-width prior), and the map "
                        "has no place on Earth (geo_origin null: no GeoJSON export)")


def add_refine(p: argparse.ArgumentParser) -> None:
    """``--refine``: the GPS poses fused with the frames' ground-plane registrations (off by default)."""
    p.add_argument("--refine", action="store_true",
                   help="fuse the GPS trajectory with the frames' registrations on the road before the pixel map is "
                        "built (bddmap/pixelmap/refine.py, data_spec/refine.md): the map's local distortion about a "
                        "third lower, the pixel-map stage about 8 x slower; off by default")


def no_gps_refine_error(command: str, synopsis: str, args) -> int | None:
    """The usage error of ``--no-gps --refine`` (nothing to fuse: without GPS the trajectory already
    comes from the road's registrations), else None."""
    if args.no_gps and args.refine:
        return usage_error(command, synopsis, "--refine fuses the GPS with the camera's motion and needs the GPS "
                                              "(without it the trajectory already comes from the camera)")
    return None


def no_gps_focal_error(command: str, args) -> int | None:
    """The usage error of ``--no-gps --focal auto`` (nothing to estimate the focal length from), else None."""
    if args.no_gps and args.focal == "auto":
        return usage_error(command, "CLIP.mov [options]", "--focal auto needs the GPS speed (give --focal PX with --no-gps)")
    return None


def trajectory_config(args, base=None) -> TrajectoryConfig:
    """The ``TrajectoryConfig`` of ``add_trajectory_options``' arguments (on top of ``base``)."""
    return replace(base or TrajectoryConfig(), min_duration_s=args.min_duration, gps_lag_s=args.gps_lag)


def camera_config(args, base=None):
    """The ``CalibrationConfig`` of ``add_camera_options``' arguments (on top of ``base``)."""
    base = base or CalibrationConfig()
    auto = args.focal == "auto"
    return replace(base, focal=None if auto else args.focal, focal_auto=auto, lane_width=args.lane_width, height=args.height,
                   motion=replace(base.motion, enabled=not args.no_motion_height),
                   height_from_scale_check=base.height_from_scale_check and not args.no_motion_height,
                   strict=bool(getattr(args, "strict", False))).check()


def usage_error(command: str, synopsis: str, msg: str) -> int:
    """An option that does not fit the others, found after parsing: a usage error (exit 2), as argparse's own."""
    print(f"usage: bddmap {command} {synopsis}\nbddmap {command}: error: {msg}", file=sys.stderr)
    return 2
