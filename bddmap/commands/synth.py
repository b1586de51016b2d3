"""``bddmap synth OUT``: a BDD100K-like clip (video + info JSON) with its full ground truth."""

from __future__ import annotations

import argparse
import time

from ..core.validate import bounded_float, bounded_int, duration, number, positive_float, seed, size_wxh
from ..synth import SynthConfig, generate
from ..synth.config import ENCODERS, SCENARIOS
from .common import add_quiet

HELP = "generate a synthetic BDD-like clip (H.264 video, info JSON) with full ground truth"


def _roll(text: str) -> float:
    v = number(text)
    if not abs(v) <= 10:
        raise argparse.ArgumentTypeError(f"roll must be within +-10 degrees, got {text!r}")
    return v


def add_arguments(p: argparse.ArgumentParser) -> None:
    d = SynthConfig()
    p.usage = "%(prog)s OUT [options]"  # keeps a usage error to two short lines
    p.add_argument("out", metavar="OUT", help="output folder (videos/, info/, truth/ are created in it)")
    p.add_argument("--seed", type=seed, default=d.seed, metavar="N", help=f"random seed (default {d.seed})")
    p.add_argument("--duration", type=duration, default=d.duration, metavar="S", help=f"clip length in seconds (default {d.duration:g})")
    p.add_argument("--size", type=size_wxh, default=(d.width, d.height), metavar="WxH", help=f"frame size (default {d.width}x{d.height})")
    p.add_argument("--scenario", choices=SCENARIOS, default=d.scenario, help=f"road layout (default {d.scenario})")
    p.add_argument("--roll-deg", type=_roll, default=d.roll_deg, metavar="DEG", help="camera mount roll in degrees (default 0)")
    p.add_argument("--gps-sigma", type=bounded_float(0, 100), default=d.gps_sigma, metavar="M", help=f"GPS error std per axis in metres (default {d.gps_sigma:g})")
    p.add_argument("--gps-tau", type=positive_float, default=d.gps_tau, metavar="S", help=f"GPS error correlation time in seconds (default {d.gps_tau:g})")
    p.add_argument("--no-course-freeze", dest="course_freeze", action="store_false", help="GPS course keeps changing while stopped (real phones freeze it)")
    p.add_argument("--quirk-repeat", action="store_true", help="repeat a few GPS fixes (stale positions)")
    p.add_argument("--quirk-dropout", action="store_true", help="drop GPS fixes for 3-6 s")
    p.add_argument("--gps-speed-bias", type=bounded_float(-0.5, 0.5), default=d.gps_speed_bias, metavar="F",
                   help="reported GPS speed = (1 + F) x the true speed (a phone's bias, e.g. 0.05; default 0)")
    p.add_argument("--gps-lag", type=bounded_float(0, 10, "s"), default=d.gps_lag, metavar="S",
                   help="each fix reports where the car was S seconds before its timestamp (default 0)")
    p.add_argument("--gps-freeze", action="store_true",
                   help="once, for 2-5 s while moving, the GPS position freezes while its speed goes on")
    p.add_argument("--focal", type=bounded_float(50, 20000, "px"), default=None, metavar="PX",
                   help="camera focal length in pixels (default 700 x width / 1280)")
    p.add_argument("--vehicles", type=bounded_int(0, 20), default=None, metavar="N", help="number of other vehicles (default: 0-4 from the seed)")
    p.add_argument("--no-shadows", dest="shadows", action="store_false", help="no tree/building shadows on the ground")
    p.add_argument("--no-edge-lines", dest="edge_lines", action="store_false",
                   help="no painted edge lines: the outer lanes end at the curb (an urban street)")
    p.add_argument("--light-shoulder", action="store_true",
                   help="the road's shoulder 1.5-2.5 m wide and paved lighter than the lanes (the road ends at the curb)")
    p.add_argument("--paint-wear", type=bounded_float(0, 0.9), default=None, metavar="W",
                   help="worn and faded paint, 0 fresh .. 0.9 (default: 0-0.35 from the seed)")
    p.add_argument("--parked", type=bounded_int(0, 10), default=0, metavar="N",
                   help="cars parked half over the right curb, hiding the road's edge (default 0)")
    p.add_argument("--encoder", choices=ENCODERS, default=d.encoder, help="video encoder (default auto: libx264, else OpenCV mp4v)")
    p.add_argument("--force", action="store_true", help="overwrite an existing clip with the same id")
    add_quiet(p)


def run(args: argparse.Namespace) -> int:
    w, h = args.size
    cfg = SynthConfig(
        seed=args.seed,
        duration=args.duration,
        width=w,
        height=h,
        scenario=args.scenario,
        roll_deg=args.roll_deg,
        gps_sigma=args.gps_sigma,
        gps_tau=args.gps_tau,
        course_freeze=args.course_freeze,
        quirk_repeat=args.quirk_repeat,
        quirk_dropout=args.quirk_dropout,
        gps_speed_bias=args.gps_speed_bias,
        gps_lag=args.gps_lag,
        gps_freeze=args.gps_freeze,
        focal_px=args.focal,
        vehicles=args.vehicles,
        shadows=args.shadows,
        edge_lines=args.edge_lines,
        light_shoulder=args.light_shoulder,
        paint_wear=args.paint_wear,
        parked=args.parked,
        encoder=args.encoder,
    )
    t0 = time.perf_counter()
    r = generate(args.out, cfg, quiet=args.quiet, overwrite=args.force)
    print(f"video  {r.video}")
    print(f"info   {r.info}")
    print(f"truth  {r.truth_dir}")
    print(f"{r.n_frames} frames ({r.encoder}) in {time.perf_counter() - t0:.1f} s")
    return 0
