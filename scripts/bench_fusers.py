#!/usr/bin/env python
"""Non-learned fusion rules beside Overwrite and Maxpool, on a benchmark's saved predictions.

What temporal fusion can give without learning: a running blend
``p = (1 - a) p_hist + a p_cur`` (a = 0.5, 0.3) and the running mean, scored
exactly as ``bddmap benchmark`` scores its methods (scene-level All mIoU, the
same pose-noise model and seed).

    .venv/bin/python scripts/bench_fusers.py DATASET [--predictions DIR] [--noise 0,0.5]
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import torch

from bddmap.annotation import load_annotation
from bddmap.benchmark import _level_key, _split_ids, raster_style, read_bev_predictions, score_scene
from bddmap.metrics_iou import IoUAccumulator
from bddmap.nemo.baselines import Maxpool, Overwrite
from bddmap.nemo.model import FuserBase
from bddmap.nemo.predictions import ground_truth_path


class Blend(FuserBase):
    """``(1 - a) hist + a cur`` where seen before, ``cur`` where seen for the first time."""

    def __init__(self, a: float):
        super().__init__()
        self.a = a

    def combine(self, hist, hist_obs, cur, cur_mask):
        f = torch.where((hist_obs > 0.5)[:, None], (1 - self.a) * hist + self.a * cur, cur)
        return torch.where(cur_mask[:, None], f, hist)


class Mean(FuserBase):
    """The running mean of every observation (state: mean probabilities + count)."""

    state_channels = 5

    def combine(self, hist, hist_obs, cur, cur_mask):
        n = torch.where((hist_obs > 0.5)[:, None], hist[:, 4:5], torch.zeros_like(hist[:, 4:5]))
        st = torch.cat([(hist[:, :4] * n + cur) / (n + 1), n + 1], 1)
        return torch.where(cur_mask[:, None], st, hist)

    def to_probs(self, state):
        return state[:, :4]


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("dataset", type=Path)
    ap.add_argument("--predictions", type=Path, help="default DATASET/benchmark/predictions")
    ap.add_argument("--noise", default="0,0.5")
    args = ap.parse_args()
    torch.set_num_threads(1)
    pred = args.predictions or args.dataset / "benchmark" / "predictions"
    levels = [float(x) for x in args.noise.split(",")]
    fusers = {"Overwrite": Overwrite(), "Maxpool": Maxpool(), "blend a=0.5": Blend(0.5), "blend a=0.3": Blend(0.3),
              "running mean": Mean()}
    acc: dict = {}
    for cid in _split_ids(args.dataset, "val"):
        p = read_bev_predictions(pred / f"{cid}.npz", cid)
        ann = load_annotation(ground_truth_path(pred, cid, args.dataset))
        sc = score_scene(p, ann, fusers, levels, 0, style=raster_style(p.bev_grid.resolution))
        for (table, lv, m), (i, u) in sc.counts.items():
            if table == "scene":
                acc.setdefault((lv, m), IoUAccumulator()).add_counts(i, u)
    print("| fuser | " + " | ".join(f"noise {lv:g}" for lv in levels) + " |")
    print("|---|" + "---|" * len(levels))
    for m in fusers:
        cells = [f"{acc[(_level_key(lv), m)].result()['all']:.1f}" for lv in levels]
        print(f"| {m} | " + " | ".join(cells) + " |")
    return 0


if __name__ == "__main__":
    sys.exit(main())
