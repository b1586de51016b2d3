#!/usr/bin/env python
"""Throughput of ``bddmap build-dataset`` with 1 and 2 workers, side by side.

Generates N synthetic clips once (BDD layout: videos/ + info/), then builds the
dataset twice from scratch, with --workers 1 and --workers 2, each in a fresh
process, and prints clips per minute, the speed-up and the peak RSS of the
busiest worker (the dataset memory bound is per worker: one clip at a time).

    .venv/bin/python scripts/bench_dataset.py [--n 6] [--duration 15] [--size 640x360]
"""

from __future__ import annotations

import argparse
import json
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--n", type=int, default=6)
    ap.add_argument("--duration", type=float, default=15.0)
    ap.add_argument("--size", default="640x360")
    ap.add_argument("--workdir", type=Path)
    args = ap.parse_args()
    work = args.workdir or Path(tempfile.mkdtemp(prefix="bench_dataset_"))
    src = work / "src"
    py = [sys.executable, "-m", "bddmap"]
    scen = ["straight", "curve", "mixed", "intersection"]
    if not (src / "videos").is_dir() or len(list((src / "videos").glob("*.mov"))) < args.n:
        for i in range(args.n):
            subprocess.run(py + ["synth", str(src), "--seed", str(100 + i), "--duration", str(args.duration),
                                 "--size", args.size, "--scenario", scen[i % len(scen)], "--quiet"],
                           check=True, capture_output=True)
    results = {}
    for workers in (1, 2):
        ds = work / f"ds{workers}"
        shutil.rmtree(ds, ignore_errors=True)
        t = time.perf_counter()
        r = subprocess.run(["/usr/bin/time", "-f", "%M"] + py + ["build-dataset", str(src / "videos"), str(src / "info"),
                            "--out", str(ds), "--workers", str(workers), "--quiet"], capture_output=True, text=True)
        dt = time.perf_counter() - t
        if r.returncode != 0:
            print(r.stderr)
            return 1
        idx = json.loads((ds / "index.json").read_text())
        per_clip_rss = max((float(x) for x in r.stderr.split() if x.isdigit()), default=0) / 1024
        results[workers] = dt
        acc = sum(c["status"] == "accepted" for c in idx["clips"])
        print(f"workers {workers}: {dt:6.1f} s for {args.n} clips ({60 * args.n / dt:5.1f} clips/min), "
              f"{acc} accepted, peak RSS of the largest process {per_clip_rss:.0f} MB")
    print(f"speed-up with 2 workers: {results[1] / results[2]:.2f}x (target >= 1.7x)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
