#!/usr/bin/env python
"""How good is the pose registration of ``bddmap benchmark --register``, and which pose error matters.

On a benchmark's saved predictions (one split):

1. the pose error before and after ``bddmap.nemo.register.refine_trajectory``, along and across
   the track (RMS and median of |error|, metres, in the true pose's ego frame), at every noise
   level of the benchmark's noise model and seed, with the pose-graph sigma it estimated (median
   and range over the scenes);
2. which component of the noise costs the scene-level All mIoU: Overwrite and Maxpool with the
   noise on one component at a time (along the track, across it, yaw), and on all but the lateral one
   (along + yaw: what a perfect lateral registration would leave), scored as the benchmark scores;
3. what the frame-pair registrations of the pose graph measure at the largest noise level: how much
   of the true relative offset (along and across the track) they recover, for the pairs whose
   agreement falls off most sharply along the track (a crossing, a stop line) and for the others.

    .venv/bin/python scripts/bench_registration.py DATASET [--predictions DIR] [--split val] [--noise 0,0.5]
        [--neighbours 3[,K...]] [--sigma auto[,S...]] [--pair PRIOR:RADIUS[,...]] [--poses-only]

``--neighbours``: the pose error of 1 for each number of predecessors every frame is registered
against (``refine_trajectory(..., neighbours=K)``; the benchmark's is 3); 3 uses the first.
``--sigma auto[,S...]``: the pose graph's sigma, estimated per scene (the benchmark's) or fixed
metres; ``--pair PRIOR:RADIUS[,...]``: the pair registrations' prior and search half-width across
(the benchmark's ``0:1.8``; ``0.5:1.2`` was its setting with the fixed 0.5 m sigma); table 1 has a
row per (neighbours, sigma, pair) and the pair analysis of 3 uses the first.
``--poses-only``: only 1 (to compare settings quickly, e.g. on the train split's predictions:
``bddmap benchmark DATASET --split train --out D`` writes them to ``D/predictions``).
"""

from __future__ import annotations

import argparse
import sys
import time
from dataclasses import replace
from pathlib import Path

import numpy as np
import torch

import bddmap.benchmark.inputs as bi
import bddmap.benchmark.scoring as bs
from bddmap.core.annotation import load_annotation
from bddmap.metrics.iou import IoUAccumulator
from bddmap.nemo.baselines import Maxpool, Overwrite, RangeWeightedMean
from bddmap.nemo.predictions import ground_truth_path
from bddmap.nemo.stream import StreamFuser
from bddmap.nemo.register import SEQUENCE, Registration, refine_pose, refine_trajectory
from benchlib import print_load  # noqa: E402  (scripts/benchlib.py)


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


def pair_measurements(p, noisy: np.ndarray, neighbours: int = 3, base: Registration = SEQUENCE) -> np.ndarray:
    """The frame-pair offsets ``refine_trajectory`` measures (each frame against each of its
    ``neighbours`` predecessors alone, yaw fixed), beside the true ones: rows of (measured along,
    measured across, true along, true across, curvature along, curvature across), in the ego frame
    of the later frame's noisy pose (m, 1/m^2); ``base``: the pair registrations' settings (the
    benchmark's by default)."""
    pair = Registration(**{**base.to_dict(), "angles": (0.0,), "min_gain": 0.0})
    ref = StreamFuser(RangeWeightedMean(p.bev_grid, base.reference_length), p.bev_grid)
    frames = [torch.as_tensor(np.asarray(x), dtype=torch.float32) for x in p.probs]
    masks = [None if p.mask is None else torch.as_tensor(np.asarray(m)).bool() for m in p.mask]
    true_fix = p.poses[:, :2] - noisy[:, :2]  # the correction each noisy pose needs
    rows = []
    for s_ in range(len(noisy) - 1):
        ref.reset()
        ref.step(frames[s_], noisy[s_], masks[s_])
        for t in range(s_ + 1, min(len(noisy), s_ + 1 + neighbours)):
            q, info = refine_pose(ref.read, frames[t], masks[t], noisy[t], p.bev_grid, pair)
            if "curvature" not in info:
                continue
            c, sn = np.cos(noisy[t, 2]), np.sin(noisy[t, 2])
            to_ego = np.array([[c, sn], [-sn, c]])
            rows.append([*(to_ego @ (q[:2] - noisy[t, :2])), *(to_ego @ (true_fix[t] - true_fix[s_])),
                         *info["curvature"]])
    return np.array(rows).reshape(-1, 6)


def _slope(meas: np.ndarray, true: np.ndarray) -> float:
    """Least-squares slope of the measured offsets on the true ones (1: unbiased, 0: no information)."""
    return float(meas @ true / max(float(true @ true), 1e-12))


def parse_args():
    """The options, with the lists of --neighbours, --sigma and --pair parsed: (args, ks, sigmas, pairs)."""
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("dataset", type=Path)
    ap.add_argument("--predictions", type=Path, help="default DATASET/benchmark/predictions")
    ap.add_argument("--split", default="val")
    ap.add_argument("--noise", default="0,0.5")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--neighbours", default="3", help="comma-separated numbers of predecessors (default 3)")
    ap.add_argument("--sigma", default="auto",
                    help="comma-separated pose-graph sigmas: auto (estimated per scene, the benchmark's) or metres")
    ap.add_argument("--pair", default=f"{SEQUENCE.prior:g}:{SEQUENCE.radius:g}",
                    help="comma-separated PRIOR:RADIUS of the pair registrations (default the benchmark's "
                         f"{SEQUENCE.prior:g}:{SEQUENCE.radius:g}; 0.5:1.2 was the one before the sigma estimate)")
    ap.add_argument("--poses-only", action="store_true", help="only the pose-error table")
    args = ap.parse_args()
    print_load("bench_registration")
    try:
        ks = [int(k) for k in args.neighbours.split(",")]
        if min(ks) < 1:
            raise ValueError
    except ValueError:
        ap.error(f"--neighbours: positive integers separated by commas, not {args.neighbours!r}")
    try:
        sigmas = [x.strip() if x.strip() == "auto" else float(x) for x in args.sigma.split(",")]
        if any(isinstance(x, float) and not x > 0 for x in sigmas):
            raise ValueError
    except ValueError:
        ap.error(f"--sigma: 'auto' or positive metres separated by commas, not {args.sigma!r}")
    try:
        pairs = [replace(SEQUENCE, prior=float(a), radius=float(b)) for a, b in (x.split(":") for x in args.pair.split(","))]
        for r in pairs:
            r.check()
    except ValueError:
        ap.error(f"--pair: PRIOR:RADIUS pairs of non-negative numbers separated by commas, not {args.pair!r}")
    return args, ks, sigmas, pairs


def pose_error_table(scenes: list, levels: list[float], seed: int, ks: list[int], sigmas: list, pairs: list) -> None:
    """Table 1: the pose error before and after registration at every noise level and setting."""
    n = sum(len(p) for p, _ in scenes)
    print("| noise | poses | along RMS | along median | across RMS | across median | s per frame |")
    print("|---|---|---|---|---|---|---|")
    for lv in levels:
        noisy = [bs.pose_noise(p.poses, lv, bs.noise_rng(seed, p.clip_id, lv)) for p, _ in scenes]
        table = [("measured", np.concatenate([ego_errors(q, p.poses) for q, (p, _) in zip(noisy, scenes)]), None)]
        for k in ks:
            for sg in sigmas:
                for pr in pairs:
                    after, t, sig = [], 0.0, []
                    for q, (p, _) in zip(noisy, scenes):
                        t0 = time.perf_counter()
                        ref, st = refine_trajectory(p.probs, p.mask, q, p.bev_grid, pr, neighbours=k, sigma=sg)
                        t += time.perf_counter() - t0
                        after.append(ego_errors(ref, p.poses))
                        sig.append(st["sigma_m"])
                    what = (f"sigma {np.median(sig):.2f} m estimated ({min(sig):.2f}-{max(sig):.2f})" if sg == "auto"
                            else f"sigma {sg:g} m")
                    table.append((f"refined, {k} neighbours, {what}, pair prior {pr.prior:g} within "
                                  f"±{pr.radius:g} m", np.concatenate(after), t))
        for name, e, t in table:
            rms, med = np.sqrt((e**2).mean(0)), np.median(np.abs(e), 0)
            cost = "" if t is None else f"{t / n:.3f}"
            print(f"| {lv:g} | {name} | {rms[0]:.3f} | {med[0]:.3f} | {rms[1]:.3f} | {med[1]:.3f} | {cost} |")


def pair_table(scenes: list, top: float, seed: int, k: int, pair: Registration) -> None:
    """Table 3: what the frame-pair registrations measure at noise ``top``."""
    rows = np.concatenate([pair_measurements(p, bs.pose_noise(p.poses, top, bs.noise_rng(seed, p.clip_id, top)),
                                             k, pair) for p, _ in scenes])
    print(f"\nWhat the frame pairs measure at noise {top:g} (each frame against each of its {k} predecessors "
          "alone): slope of the measured offset on the true one (1 = unbiased, 0 = no information) and the "
          "RMS error, by how sharply the agreement falls off along the track:\n")
    print("| pairs | n | along slope | along RMS error | across slope | across RMS error |")
    print("|---|---|---|---|---|---|")
    if len(rows):
        sharp = rows[:, 4] >= np.quantile(rows[:, 4], 0.9)
        for name, sel in (("all", np.ones(len(rows), bool)), ("sharpest 10 % along", sharp), ("the other 90 %", ~sharp)):
            r = rows[sel]
            err = r[:, :2] - r[:, 2:4]
            print(f"| {name} | {len(r)} | {_slope(r[:, 0], r[:, 2]):.2f} | {np.sqrt((err[:, 0] ** 2).mean()):.3f} | "
                  f"{_slope(r[:, 1], r[:, 3]):.2f} | {np.sqrt((err[:, 1] ** 2).mean()):.3f} |")


def component_table(scenes: list, top: float, seed: int) -> None:
    """Table 2: Overwrite and Maxpool with noise ``top`` on some pose components only."""
    print(f"\nScene-level All mIoU with noise {top:g} on some components only (Overwrite / Maxpool):\n")
    print("| noise on | Overwrite | Maxpool |")
    print("|---|---|---|")
    for comp in ("none", "along", "across", "yaw", "along+yaw", "all"):
        acc: dict = {}
        lv = 0.0 if comp == "none" else top
        for p, ann in scenes:
            sc = bs.score_scene(p, ann, {"overwrite": Overwrite(), "maxpool": Maxpool()}, [lv], seed,
                                style=bi.raster_style(p.bev_grid.resolution),
                                noise=None if comp in ("none", "all") else component_noise(comp))
            for (table, _, m), (i, u) in sc.counts.items():
                if table == "scene":
                    acc.setdefault(m, IoUAccumulator()).add_counts(i, u)
        print(f"| {comp} | {acc['overwrite'].result()['all']:.1f} | {acc['maxpool'].result()['all']:.1f} |")


def main() -> int:
    args, ks, sigmas, pairs = parse_args()
    torch.set_num_threads(1)
    pred = args.predictions or args.dataset / "benchmark" / "predictions"
    levels = [float(x) for x in args.noise.split(",")]
    ids = bi.split_ids(args.dataset, args.split)
    scenes = []
    for cid in ids:
        p = bi.read_bev_predictions(pred / f"{cid}.npz", cid)
        scenes.append((p, load_annotation(ground_truth_path(pred, cid, args.dataset))))

    print(f"{len(ids)} {args.split} scenes, {sum(len(p) for p, _ in scenes)} frames\n")
    pose_error_table(scenes, levels, args.seed, ks, sigmas, pairs)
    if args.poses_only:
        return 0
    top = max(levels)
    pair_table(scenes, top, args.seed, ks[0], pairs[0])
    component_table(scenes, top, args.seed)
    return 0


if __name__ == "__main__":
    sys.exit(main())
