"""``bddmap benchmark DATASET``: the paper's tables 1-4 (mIoU of fused BEV maps), with figures."""

from __future__ import annotations

import argparse
import math
import sys
from pathlib import Path

from ..benchmark.config import ABLATION_NAMES, METHODS, BenchmarkConfig
from ..core.validate import positive_int
from .common import add_device, add_quiet, usage_error

HELP = "score Overwrite, Maxpool and NeMO (tables 1-4: ego BEV, scene maps, ablations, pose noise) on a split"


def _methods(text: str) -> tuple[str, ...]:
    items = [t.strip().lower() for t in text.split(",") if t.strip()]
    if not items:
        raise argparse.ArgumentTypeError("give at least one method, for example overwrite,maxpool,nemo")
    bad = [t for t in items if t not in METHODS]
    if bad:
        raise argparse.ArgumentTypeError(f"unknown method {bad[0]!r} (choose from {', '.join(METHODS)})")
    if len(set(items)) != len(items):
        raise argparse.ArgumentTypeError(f"a method is listed twice in {text!r}")
    return tuple(items)


def _noise(text: str) -> tuple[float, ...]:
    try:
        vals = [float(t) for t in text.split(",") if t.strip()]
    except ValueError:
        raise argparse.ArgumentTypeError(f"noise levels must be numbers separated by commas, got {text!r}") from None
    if not vals or any(not (v >= 0 and math.isfinite(v)) for v in vals):
        raise argparse.ArgumentTypeError(f"noise levels must be non-negative numbers, got {text!r}")
    if len(set(vals)) != len(vals):
        raise argparse.ArgumentTypeError(f"a noise level is listed twice in {text!r}")
    return tuple(vals)


def _ablation(text: str) -> tuple[str, Path]:
    name, sep, path = text.partition("=")
    if not sep or not path:
        raise argparse.ArgumentTypeError(f"ablations are NAME=CHECKPOINT, got {text!r}")
    if name not in ABLATION_NAMES:
        raise argparse.ArgumentTypeError(f"unknown ablation {name!r} (choose from {', '.join(ABLATION_NAMES)})")
    return name, Path(path)


def _registration(on: bool):
    if not on:
        return None
    from ..nemo.register import SEQUENCE  # torch: imported only when asked for

    return SEQUENCE


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("dataset", type=Path, metavar="DATASET", help="dataset folder (splits.json, clips/<id>/annotation.json)")
    p.add_argument("--split", choices=("val", "train"), default="val", help="which split to score (default val)")
    p.add_argument("--methods", type=_methods, default=None, metavar="LIST",
                   help="comma-separated fusers among overwrite,maxpool,nemo (default: all three; "
                        "overwrite,maxpool without --checkpoint)")
    p.add_argument("--noise", type=_noise, default=(0.0, 0.1, 0.5), metavar="LEVELS",
                   help="pose-noise sigmas (degrees on yaw, metres on x, y), comma-separated (default 0,0.1,0.5)")
    p.add_argument("--checkpoint", type=Path, metavar="CKPT",
                   help="NeMO checkpoint (method nemo); without it, --frontend and --predictions, the weights "
                        "bddmap ships (bddmap/weights/MODEL_CARD.md) are used for both")
    src = p.add_mutually_exclusive_group()
    src.add_argument("--frontend", type=Path, metavar="CKPT",
                     help="frontend checkpoint: predict every scene's frames (cached in OUT/predictions/)")
    src.add_argument("--predictions", type=Path, metavar="DIR",
                     help="per-frame BEV predictions DIR/<clip_id>.npz (data_spec/benchmark.md), any frontend")
    p.add_argument("--ablation", type=_ablation, action="extend", nargs="+", default=[], metavar="NAME=CKPT",
                   help=f"NeMO ablation checkpoints for table 3 ({', '.join(ABLATION_NAMES)})")
    p.add_argument("--out", type=Path, metavar="DIR", help="output folder (default DATASET/benchmark/)")
    p.add_argument("--seed", type=int, default=0, help="seed of the pose noise (default 0)")
    p.add_argument("--figures", type=int, default=3, metavar="K", help="scenes drawn as map figures (default 3)")
    p.add_argument("--figure-format", choices=("png", "pdf", "svg"), default="png",
                   help="figures as PNG (default); pdf or svg: also that file beside each PNG (for papers)")
    p.add_argument("--limit", type=positive_int, metavar="K", help="only the first K scenes of the split")
    p.add_argument("--register", action="store_true",
                   help="also run every method at the poses refined by registering each frame against its "
                        "predecessors (rows '+ reg'; bddmap.nemo.register, data_spec/benchmark.md)")
    p.add_argument("--threads", type=positive_int, metavar="N",
                   help="torch CPU threads (default: torch's choice; give 1 to each of two benchmarks run side by "
                        "side on 2 cores: oversubscribed threads spin and run several times slower)")
    add_device(p, "the maps, the baselines and the scoring stay on the CPU")
    add_quiet(p)


def _usage_error(msg: str) -> int:
    return usage_error("benchmark", "DATASET [options]", msg)


def _shipped_defaults(args) -> bool:
    """Without --frontend, --predictions and --checkpoint: the shipped weights (bddmap.weights), when this
    copy of bddmap has them; says so in one line.  Returns whether they are used."""
    if args.frontend is not None or args.predictions is not None or args.checkpoint is not None:
        return False
    from ..weights import shipped

    s = shipped()
    if s is None:
        return False
    args.frontend, args.checkpoint = s.frontend, s.fusion
    print(f"bddmap benchmark: no --frontend, --predictions or --checkpoint: using {s.describe()}", file=sys.stderr)
    return True


def run(args) -> int:
    _shipped_defaults(args)
    methods = args.methods
    if methods is None:
        methods = METHODS if args.checkpoint is not None else ("overwrite", "maxpool")
    abl = {}
    for name, path in args.ablation:
        if name in abl:
            return _usage_error(f"ablation {name} given twice")
        abl[name] = path
    cfg = BenchmarkConfig(dataset=args.dataset, split=args.split, methods=tuple(methods), noise=tuple(args.noise),
                          checkpoint=args.checkpoint, frontend=args.frontend, predictions=args.predictions,
                          ablations=abl, out=args.out, seed=args.seed, quiet=args.quiet,
                          figures=max(0, args.figures), limit=args.limit, register=_registration(args.register))
    try:
        cfg.check()
    except ValueError as e:
        return _usage_error(str(e))
    if args.threads:
        from ..nemo.train import threads  # torch: imported only when asked for (run_benchmark needs it anyway)

        threads(args.threads)
    from ..benchmark.run import run_benchmark  # torch: imported only when the command runs
    from ..nemo.device import resolve_device

    try:
        device = resolve_device(args.device)
    except ValueError as e:  # --device cuda without CUDA: a usage error, in one line
        print(f"bddmap benchmark: error: {e}", file=sys.stderr)
        return 2

    res = run_benchmark(cfg, figure_format=args.figure_format, device=device)
    print(res["summary"])
    return 0
