#!/usr/bin/env python
"""How good is the pose registration of ``bddmap benchmark --register``, and which pose error matters.

On a benchmark's saved predictions (one split):

1. the pose error before and after ``bddmap.nemo.register.refine_trajectory``, along and across
   the track (RMS and median of |error|, metres, in the true pose's ego frame), at every noise
   level of the benchmark's noise model and seed;
2. which component of the noise costs the scene-level All mIoU: Overwrite and Maxpool with the
   noise on one component at a time (along the track, across it, yaw), and on all but the lateral one
   (along + yaw: what a perfect lateral registration would leave), scored as the benchmark scores.

    .venv/bin/python scripts/bench_registration.py DATASET [--predictions DIR] [--split val] [--noise 0,0.5]
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np
import torch

import bddmap.benchmark as bm
from bddmap.annotation import load_annotation
from bddmap.metrics_iou import IoUAccumulator
from bddmap.nemo.baselines import Maxpool, Overwrite
from bddmap.nemo.predictions import ground_truth_path
from bddmap.nemo.register import Registration, refine_trajectory


def ego_errors(est: np.ndarray, true: np.ndarray) -> np.ndarray:
    """(N, 2) along / across-track position error of ``est`` in the frame of ``true``."""
    d = est[:, :2] - true[:, :2]
    c, s = np.cos(true[:, 2]), np.sin(true[:, 2])
    return np.stack([c * d[:, 0] + s * d[:, 1], -s * d[:, 0] + c * d[:, 1]], 1)


def component_noise(component: str):
    """The benchmark's noise model restricted to some components: ``along``, ``across``, ``yaw`` or
    several joined by ``+`` (``along+yaw``: what an exact lateral registration would leave)."""

    def noise(poses, sigma, rng):
        p = np.array(poses, dtype=np.float64, copy=True).reshape(-1, 3)
        if sigma <= 0:
            return p
        e = rng.normal(0.0, float(sigma), size=p.shape)
        c, s = np.cos(p[:, 2]), np.sin(p[:, 2])
        parts = component.split("+")
        if "along" in parts:
            p[:, 0] += c * e[:, 0]
            p[:, 1] += s * e[:, 0]
        if "across" in parts:
            p[:, 0] -= s * e[:, 1]
            p[:, 1] += c * e[:, 1]
        if "yaw" in parts:
            p[:, 2] += np.deg2rad(e[:, 2])
        return p

    return noise


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("dataset", type=Path)
    ap.add_argument("--predictions", type=Path, help="default DATASET/benchmark/predictions")
    ap.add_argument("--split", default="val")
    ap.add_argument("--noise", default="0,0.5")
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args()
    torch.set_num_threads(1)
    pred = args.predictions or args.dataset / "benchmark" / "predictions"
    levels = [float(x) for x in args.noise.split(",")]
    ids = bm._split_ids(args.dataset, args.split)
    scenes = []
    for cid in ids:
        p = bm.read_bev_predictions(pred / f"{cid}.npz", cid)
        scenes.append((p, load_annotation(ground_truth_path(pred, cid, args.dataset))))

    print(f"{len(ids)} {args.split} scenes, {sum(len(p) for p, _ in scenes)} frames\n")
    print("| noise | poses | along RMS | along median | across RMS | across median | s per frame |")
    print("|---|---|---|---|---|---|---|")
    for lv in levels:
        before, after, t = [], [], 0.0
        for p, _ in scenes:
            noisy = bm.pose_noise(p.poses, lv, bm._noise_rng(args.seed, p.clip_id, lv))
            t0 = time.perf_counter()
            ref, _ = refine_trajectory(p.probs, p.mask, noisy, p.bev_grid, Registration())
            t += time.perf_counter() - t0
            before.append(ego_errors(noisy, p.poses))
            after.append(ego_errors(ref, p.poses))
        n = sum(len(p) for p, _ in scenes)
        for name, e in (("measured", np.concatenate(before)), ("refined", np.concatenate(after))):
            rms, med = np.sqrt((e**2).mean(0)), np.median(np.abs(e), 0)
            cost = f"{t / n:.3f}" if name == "refined" else ""
            print(f"| {lv:g} | {name} | {rms[0]:.3f} | {med[0]:.3f} | {rms[1]:.3f} | {med[1]:.3f} | {cost} |")

    top = max(levels)
    print(f"\nScene-level All mIoU with noise {top:g} on some components only (Overwrite / Maxpool):\n")
    print("| noise on | Overwrite | Maxpool |")
    print("|---|---|---|")
    original = bm.pose_noise
    try:
        for comp in ("none", "along", "across", "yaw", "along+yaw", "all"):
            if comp not in ("none", "all"):
                bm.pose_noise = component_noise(comp)
            else:
                bm.pose_noise = original
            acc: dict = {}
            lv = 0.0 if comp == "none" else top
            for p, ann in scenes:
                sc = bm.score_scene(p, ann, {"overwrite": Overwrite(), "maxpool": Maxpool()}, [lv], args.seed,
                                    style=bm.raster_style(p.bev_grid.resolution))
                for (table, _, m), (i, u) in sc.counts.items():
                    if table == "scene":
                        acc.setdefault(m, IoUAccumulator()).add_counts(i, u)
            print(f"| {comp} | {acc['overwrite'].result()['all']:.1f} | {acc['maxpool'].result()['all']:.1f} |")
    finally:
        bm.pose_noise = original
    return 0


if __name__ == "__main__":
    sys.exit(main())
