#!/usr/bin/env python
"""Trajectory accuracy against the synthetic truth, without rendering any video.

For N seeds x the synth scenarios, ``bddmap.synth.plan`` draws the drive and the
phone GPS (correlated error, noisy speed/course, frozen course when stopped);
the trajectory stage smooths the info JSON and the script prints, per clip and
in total: per-frame position RMSE against the raw GPS fixes' RMSE, and the yaw
RMSE while moving faster than 4 m/s (targets: below raw GPS; <= 2 deg).

    .venv/bin/python scripts/bench_trajectory.py [--seeds 30] [--quirks]
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
from pathlib import Path

import numpy as np

from bddmap import synth
from bddmap.core.errors import RejectedClip
from bddmap.core.geometry import wrap_angle
from bddmap.ingest.info import read_info
from bddmap.trajectory.stage import compute_trajectory
from benchlib import print_load  # noqa: E402  (scripts/benchlib.py)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--seeds", type=int, default=30)
    ap.add_argument("--quirks", action="store_true", help="repeated fixes and stops (real-phone quirks)")
    args = ap.parse_args()
    print_load("bench_trajectory")
    tmp = Path(tempfile.mkdtemp(prefix="bench_traj_"))
    rows, rejected = [], {}
    for scen in ("straight", "curve", "mixed"):
        for seed in range(args.seeds):
            cfg = synth.SynthConfig(seed=seed, scenario=scen, quirk_repeat=args.quirks, stops=True if args.quirks else None)
            p = synth.plan(cfg)
            info = tmp / "info.json"
            info.write_text(json.dumps(p.info()))
            try:
                t = compute_trajectory(read_info(info), synth.FPS, p.n_frames)
            except RejectedClip as e:
                rejected[e.reason] = rejected.get(e.reason, 0) + 1
                continue
            x, y, yaw = p.to_truth.poses(*p.poses_internal.T)
            raw = p.gps.applied_error[~p.gps.repeated]
            fast = p.speed > 4.0
            rows.append((scen, seed, float(np.sqrt(np.mean((t.x - x) ** 2 + (t.y - y) ** 2))),
                         float(np.sqrt(np.mean(np.sum(raw**2, axis=1)))),
                         float(np.degrees(np.sqrt(np.mean(wrap_angle(t.yaw[fast] - yaw[fast]) ** 2)))) if fast.any() else float("nan")))
    print(f"{'scenario':10s} {'seed':>4s} {'pos RMSE m':>10s} {'raw GPS m':>10s} {'yaw RMSE deg':>12s}")
    for r in rows:
        print(f"{r[0]:10s} {r[1]:4d} {r[2]:10.2f} {r[3]:10.2f} {r[4]:12.2f}")
    a = np.array([r[2:] for r in rows])
    print(f"\n{len(rows)} accepted, rejected: {rejected or 'none'}")
    print(f"position RMSE (mean) {a[:, 0].mean():.2f} m vs raw GPS {a[:, 1].mean():.2f} m; "
          f"better than raw on {int((a[:, 0] < a[:, 1]).sum())} of {len(a)}")
    print(f"yaw RMSE above 4 m/s: mean {np.nanmean(a[:, 2]):.2f} deg, max {np.nanmax(a[:, 2]):.2f} deg (target <= 2)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
