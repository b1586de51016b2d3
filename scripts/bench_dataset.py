#!/usr/bin/env python
"""Throughput of ``bddmap build-dataset`` with 1 and 2 workers, side by side.

Generates N synthetic clips once (BDD layout: videos/ + info/), then builds the
dataset from scratch, each in a fresh process: with --workers 1 (the single
in-process run, whose pipeline already keeps both cores busy: decoding beside
mapping), with --workers 1 restricted to one decoder and one OpenCV thread (how
every pool worker runs), and with --workers 2; it prints clips per minute, the
speed-ups and the peak RSS of the busiest process (the memory bound is per
worker: one clip at a time).

    .venv/bin/python scripts/bench_dataset.py [--clips 12] [--duration 15] [--size 640x360] [--repeat 2]
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from bddmap.synth.options import add_synth_options, synth_argv
from benchlib import print_load  # noqa: E402  (scripts/benchlib.py)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    add_synth_options(ap, size="640x360", duration=15.0, clips=12)
    ap.add_argument("--workdir", type=Path)
    ap.add_argument("--repeat", type=int, default=2, help="alternate the three runs this many times; medians")
    args = ap.parse_args()
    print_load("bench_dataset")
    work = args.workdir or Path(tempfile.mkdtemp(prefix="bench_dataset_"))
    src = work / "src"
    py = [sys.executable, "-m", "bddmap"]
    scen = ["straight", "curve", "mixed", "intersection"]
    if not (src / "videos").is_dir() or len(list((src / "videos").glob("*.mov"))) < args.clips:
        for i in range(args.clips):
            subprocess.run(py + synth_argv(args, src, 100 + i, scen[i % len(scen)]), check=True, capture_output=True)
    # "1 worker, 1 thread" is how each pool worker runs (bddmap.dataset.build.worker_init:
    # BDDMAP_THREADS=1, one OpenCV thread); "1 worker" is the default in-process run, which
    # already overlaps decoding and mapping on both cores (bddmap.pixelmap.stage).
    configs = [("1 worker", 1, {}),
               ("1 worker, 1 thread", 1, {"BDDMAP_THREADS": "1", "OPENCV_FOR_THREADS_NUM": "1",
                                          "OMP_NUM_THREADS": "1"}),
               ("2 workers", 2, {})]
    times: dict = {name: [] for name, _, _ in configs}
    for rep in range(max(1, args.repeat)):
        for name, workers, env in configs:
            ds = work / f"ds_{workers}_{len(env)}"
            shutil.rmtree(ds, ignore_errors=True)
            t = time.perf_counter()
            r = subprocess.run(["/usr/bin/time", "-f", "%M"] + py + ["build-dataset", str(src / "videos"),
                               str(src / "info"), "--out", str(ds), "--workers", str(workers), "--quiet"],
                               capture_output=True, text=True, env={**os.environ, **env})
            dt = time.perf_counter() - t
            if r.returncode != 0:
                print(r.stderr)
                return 1
            idx = json.loads((ds / "index.json").read_text())
            rss = max((float(x) for x in r.stderr.split() if x.isdigit()), default=0) / 1024
            times[name].append(dt)
            acc = sum(c["status"] == "accepted" for c in idx["clips"])
            print(f"{name:20s}: {dt:6.1f} s for {args.clips} clips ({60 * args.clips / dt:5.1f} clips/min), {acc} accepted, "
                  f"peak RSS of the largest process {rss:.0f} MB", flush=True)
    med = {k: statistics.median(v) for k, v in times.items()}
    print(f"medians of {args.repeat}: " + ", ".join(f"{k} {v:.1f} s" for k, v in med.items()))
    print(f"speed-up of 2 workers over 1 worker (default, both cores already in use): {med['1 worker'] / med['2 workers']:.2f}x")
    print(f"speed-up of 2 workers over 1 worker run as a pool worker (1 thread): "
          f"{med['1 worker, 1 thread'] / med['2 workers']:.2f}x (target >= 1.7x)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
