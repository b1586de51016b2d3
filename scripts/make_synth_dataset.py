#!/usr/bin/env python
"""The reference BDD-Map-like dataset, trained models and benchmark, in one script.

1. ``bddmap synth``: N_train + N_val synthetic clips, varied scenarios and GPS noise.
2. ``bddmap build-dataset``: the real pipeline (trajectory, calibration, pixel map,
   pre-annotations) over all of them, with the rejection report.
3. Annotations "from the truth", as a reviewer would draw them on each pixel map:
   the pixel map is built with the *estimated* poses and camera, so a marking appears where
   the frame that wrote its map pixel drew it.  Every true line, densified to 1 m, is moved
   accordingly (into that frame's true ego frame, through the true camera into the image,
   onto the ground through the estimated camera, out with the frame's estimated pose:
   ``bddmap.elements.evaluate.truth_as_drawn``) and written as the clip's
   ``annotation.json``.  The per-frame ground truth in the ego grid is then the truth itself.
4. ``bddmap train --stage frontend --augment`` (a time budget) and ``--stage fusion`` (cpu preset, the
   gated prior, the Lovasz term, class weights 1,3,3,3; an epoch budget, 2 threads).
5. ``bddmap benchmark --register`` on the val split: Overwrite, Maxpool, NeMO at pose noise 0, 0.1,
   0.5, each also at the poses refined by frame-to-frame registration (rows "+ reg").

    .venv/bin/python scripts/make_synth_dataset.py --out runs/synth [--train 40 --val 8] [--full] [--shipped]

Defaults: 40 training + 8 validation scenes of 20 s at 640x360, frontend 12 min and fusion
8 epochs (25 min here) of training (from scratch 45.4 min here, measured on an idle machine;
a rerun with ``--keep-frontend``, which reuses the clips too, 27 min); ``--full`` makes BDD-sized clips
(40 s at 1280x720).  Every step is resumable: rerunning skips what is up to date.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

from bddmap.commands.train import lovasz_weight
from bddmap.core.validate import positive_float, positive_int
from bddmap.elements.evaluate import truth_on_estimated_map
from bddmap.synth import SCENARIOS
from bddmap.synth.options import add_synth_options, synth_argv


def sh(*args, quiet=False):
    cmd = [sys.executable, "-m", "bddmap", *map(str, args)]
    print("$ bddmap " + " ".join(map(str, args)), flush=True)
    r = subprocess.run(cmd, stdout=subprocess.PIPE, stderr=None if not quiet else subprocess.PIPE, text=True)
    if r.stdout.strip():
        print(r.stdout.strip().splitlines()[-1], flush=True)
    if r.returncode != 0:
        raise SystemExit(f"make_synth_dataset: `bddmap {args[0]}` failed (exit {r.returncode})")
    return r.stdout


def quiet(args) -> list[str]:
    """``--quiet`` for the bddmap commands, unless ``--progress`` asks for their progress bars (on stderr)."""
    return [] if args.progress else ["--quiet"]


def parse_args() -> argparse.Namespace:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--out", type=Path, required=True)
    ap.add_argument("--progress", action="store_true", help="show the commands' progress bars (stderr)")
    ap.add_argument("--train", type=int, default=40)
    ap.add_argument("--val", type=int, default=8)
    add_synth_options(ap, size="640x360", duration=20.0, seed=1000)
    ap.add_argument("--full", action="store_true", help="BDD-sized clips: 40 s at 1280x720")
    ap.add_argument("--frontend-minutes", type=float, default=12.0)
    fusion_budget = ap.add_mutually_exclusive_group()
    fusion_budget.add_argument("--fusion-epochs", type=positive_int,
                        help="the fusion's training budget in epochs (default 8, about 25 min here; an epoch "
                             "budget makes the run repeatable for a seed, whatever the machine's load)")
    fusion_budget.add_argument("--fusion-minutes", type=positive_float,
                        help="a wall-clock budget for the fusion instead of --fusion-epochs")
    ap.add_argument("--fusion-threads", type=positive_int, default=2, help="torch threads of the fusion training (default 2)")
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--noise", default="0,0.1,0.5")
    ap.add_argument("--class-weight", default="1,3,3,3",
                    help="fusion cross-entropy class weights (as the frontend's; the paper uses none)")
    ap.add_argument("--pose-noise", type=float, default=0.0,
                    help="fusion training pose-noise augmentation sigma (bddmap train --pose-noise; default 0 as the "
                         "paper; 0.5 gains 2.4 points at benchmark noise 0.5 unregistered, loses 2.4 at noise 0 "
                         "and gained nothing with the fixed-prior --register of then: README)")
    ap.add_argument("--keep-frontend", action="store_true",
                    help="reuse DATASET/checkpoints/frontend.pt when it exists (train only the fusion)")
    ap.add_argument("--skip-train", action="store_true", help="only Overwrite and Maxpool (no NeMO) in the benchmark")
    ap.add_argument("--shipped", action="store_true",
                    help="train nothing: benchmark the weights bddmap ships (bddmap/weights/MODEL_CARD.md), as "
                         "make demo does")
    ap.add_argument("--no-augment", action="store_true",
                    help="train the frontend without --augment (mirrored frames, brightness/contrast jitter); "
                         "augmenting gains ~2 points of frontend val mIoU on the default dataset")
    ap.add_argument("--full-grid", action="store_true",
                    help="train the frontend with --full-grid: it guesses the bev cells its camera does not see, as "
                         "HDMapNet does (the paper's setting; README, 'What the measurements say')")
    ap.add_argument("--prior", choices=("none", "overwrite", "gated"),
                    help="the fusion's prior (bddmap train --prior; default gated; the cpu preset's is overwrite)")
    ap.add_argument("--lovasz", type=lovasz_weight,
                    help="weight of the fusion's Lovasz-softmax term (bddmap train --lovasz; default 3; 0 = the "
                         "paper's cross-entropy alone)")
    args = ap.parse_args()
    if args.fusion_epochs is None and args.fusion_minutes is None:
        args.fusion_epochs = 8
    if args.shipped and (args.skip_train or args.keep_frontend):
        ap.error("--shipped trains nothing: it excludes --skip-train and --keep-frontend")
    if args.skip_train and (args.prior or args.lovasz is not None):
        ap.error("--prior and --lovasz belong to the fusion, which --skip-train does not train")
    args.prior = args.prior or "gated"
    args.lovasz = 3.0 if args.lovasz is None else args.lovasz
    if args.full:
        args.duration, args.size = 40.0, (1280, 720)
    return args


def make_clips(args, src: Path, n: int) -> None:
    """Step 1: the ``n`` synthetic clips (those made before are kept)."""
    done = {json.loads(p.read_text())["seed"] for p in (src / "truth").glob("*/synth.json")}  # clips made before
    rng = np.random.default_rng(args.seed)
    for i in range(n):
        sigma = float(rng.uniform(1.5, 4.0))  # drawn for every clip, so clip i is the same in every run
        if args.seed + i in done:
            continue
        sh(*synth_argv(args, src, args.seed + i, SCENARIOS[i % len(SCENARIOS)], "--gps-sigma", f"{sigma:.2f}"))


def build_and_annotate(args, src: Path, ds: Path, n: int) -> None:
    """Steps 2 and 3: ``bddmap build-dataset``, then every accepted clip's annotation from the truth."""
    val_fraction = args.val / n
    if (ds / "splits.json").is_file():  # a rerun or a grown dataset: build-dataset keeps every scene's split
        val_fraction = 0.0
        print(f"{ds / 'splits.json'} exists: its scenes keep their split, new scenes go to train")
    sh("build-dataset", src / "videos", src / "info", "--out", ds, "--workers", args.workers,
       "--val-fraction", f"{val_fraction:.6f}", *quiet(args))
    print((ds / "summary.md").read_text())
    idx = json.loads((ds / "index.json").read_text())
    n_ann = n_kept = 0
    for row in idx["clips"]:
        if row["status"] == "accepted":
            k = truth_on_estimated_map(src / "truth" / row["clip_id"], ds / "clips" / row["clip_id"])
            n_kept += k is None
            n_ann += bool(k)
    print(f"annotations from the truth written for {n_ann} clips; {n_kept} clips kept the annotation they had")


def train(args, ds: Path) -> tuple[str, list]:
    """Step 4: the frontend (unless kept) and the fusion (unless --skip-train); returns the benchmark's
    methods and its checkpoint options."""
    frontend = ds / "checkpoints" / "frontend.pt"
    if args.keep_frontend and frontend.is_file():
        from bddmap.nemo.frontend import load_frontend  # torch: only when a frontend is kept

        if load_frontend(frontend)[0].cfg.full_grid != args.full_grid:
            raise SystemExit(f"make_synth_dataset: {frontend} was trained {'without' if args.full_grid else 'with'} "
                             "--full-grid; drop --keep-frontend to train it again")
        print(f"keeping the frontend {frontend}")
    else:
        sh("train", ds, "--stage", "frontend", "--minutes", args.frontend_minutes, "--threads", 1,
           *([] if args.no_augment else ["--augment"]), *(["--full-grid"] if args.full_grid else []), *quiet(args))
    if args.skip_train:
        return "overwrite,maxpool", []
    budget = (["--minutes", args.fusion_minutes] if args.fusion_minutes is not None
              else ["--epochs", args.fusion_epochs])
    sh("train", ds, "--stage", "fusion", *budget, "--threads", args.fusion_threads,
       "--class-weight", args.class_weight, "--pose-noise", args.pose_noise,
       "--prior", args.prior, "--lovasz", args.lovasz, *quiet(args))
    return "overwrite,maxpool,nemo", ["--checkpoint", ds / "checkpoints" / "fusion.pt"]


def main() -> int:
    args = parse_args()
    t0 = time.time()
    src, ds = args.out / "source", args.out / "dataset"
    n = args.train + args.val
    make_clips(args, src, n)
    build_and_annotate(args, src, ds, n)
    if args.shipped:  # bddmap benchmark without --frontend and --checkpoint: the shipped weights
        sh("benchmark", ds, "--split", "val", "--noise", args.noise, "--register", *quiet(args))
    else:
        methods, extra = train(args, ds)
        sh("benchmark", ds, "--split", "val", "--methods", methods, "--noise", args.noise,
           "--frontend", ds / "checkpoints" / "frontend.pt", *extra, "--register", *quiet(args))
    print((ds / "benchmark" / "results.md").read_text())
    print(f"make_synth_dataset: done in {(time.time() - t0) / 60:.1f} min; results in {ds / 'benchmark'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
