#!/usr/bin/env python
"""Non-learned fusion rules beside Overwrite and Maxpool, on a benchmark's saved predictions.

What temporal fusion can give without learning: a running blend
``p = (1 - a) p_hist + a p_cur`` (a = 0.5, 0.3), the running mean, and a
range-weighted running mean (each observation weighted by ``exp(-d / L)``, d =
the cell's distance from the camera in that frame: near views count more),
and Overwrite with the background probability scaled before the argmax (how
far the frontend's decision threshold is from the IoU-optimal one), scored
exactly as ``bddmap benchmark`` scores its methods (scene-level All mIoU, the
same pose-noise model and seed).

    .venv/bin/python scripts/bench_fusers.py DATASET [--predictions DIR] [--noise 0,0.5]
"""

from __future__ import annotations

import argparse
import math
import sys
from pathlib import Path

import torch

from bddmap.core.annotation import load_annotation
from bddmap.benchmark.config import level_key
from bddmap.benchmark.inputs import check_inputs, raster_style, read_bev_predictions, split_ids
from bddmap.core.errors import InputError
from bddmap.benchmark.scoring import score_scene
from bddmap.metrics.iou import IoUAccumulator
from bddmap.nemo.baselines import Maxpool, Overwrite, RangeWeightedMean
from bddmap.nemo.fuser import FuserBase
from bddmap.nemo.predictions import ground_truth_path
from benchlib import print_load  # noqa: E402  (scripts/benchlib.py)


class Blend(FuserBase):
    """``(1 - a) hist + a cur`` where seen before, ``cur`` where seen for the first time."""

    def __init__(self, a: float):
        super().__init__()
        self.a = a

    def combine(self, hist, hist_obs, cur, cur_mask):
        f = torch.where((hist_obs > 0.5)[:, None], (1 - self.a) * hist + self.a * cur, cur)
        return torch.where(cur_mask[:, None], f, hist)


class ScaledOverwrite(Overwrite):
    """Overwrite, read with the background channel multiplied by ``s`` (s > 1: fewer, thinner elements)."""

    def __init__(self, s: float):
        super().__init__()
        self.s = float(s)

    def to_probs(self, state):
        return torch.cat([state[:, :1] * self.s, state[:, 1:]], 1)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("dataset", type=Path)
    ap.add_argument("--predictions", type=Path, help="default DATASET/benchmark/predictions")
    ap.add_argument("--noise", default="0,0.5")
    args = ap.parse_args()
    print_load("bench_fusers")
    torch.set_num_threads(1)
    pred = args.predictions or args.dataset / "benchmark" / "predictions"
    levels = [float(x) for x in args.noise.split(",")]
    ids = split_ids(args.dataset, "val")
    check_inputs(args.dataset, pred, ids, quiet=True)  # every file, and one bev grid for all (else one error)
    grid = read_bev_predictions(pred / f"{ids[0]}.npz", ids[0]).bev_grid
    fusers = {"Overwrite": Overwrite(), "Maxpool": Maxpool(), "blend a=0.5": Blend(0.5), "blend a=0.3": Blend(0.3),
              "running mean": RangeWeightedMean(grid, math.inf), "range-weighted mean L=5 m": RangeWeightedMean(grid, 5.0),
              "range-weighted mean L=10 m": RangeWeightedMean(grid, 10.0),
              "Overwrite, background x1.5": ScaledOverwrite(1.5), "Overwrite, background x2": ScaledOverwrite(2.0)}
    acc: dict = {}
    for cid in ids:
        p = read_bev_predictions(pred / f"{cid}.npz", cid)
        ann = load_annotation(ground_truth_path(pred, cid, args.dataset))
        sc = score_scene(p, ann, fusers, levels, 0, style=raster_style(p.bev_grid.resolution))
        for (table, lv, m), (i, u) in sc.counts.items():
            if table == "scene":
                acc.setdefault((lv, m), IoUAccumulator()).add_counts(i, u)
    print("| fuser | " + " | ".join(f"noise {lv:g}" for lv in levels) + " |")
    print("|---|" + "---|" * len(levels))
    for m in fusers:
        cells = [f"{acc[(level_key(lv), m)].result()['all']:.1f}" for lv in levels]
        print(f"| {m} | " + " | ".join(cells) + " |")
    return 0


def _cli() -> int:
    try:
        return main()
    except InputError as e:  # one line naming the file, as the bddmap commands
        print(f"bench_fusers: error: {e}", file=sys.stderr)
        return 1


if __name__ == "__main__":
    sys.exit(_cli())
