#!/usr/bin/env python
"""Speed, memory and accuracy of ``bddmap build-pixelmap`` on one synthetic clip.

Measured side by side in one run on the same clip (default: 40 s at 1280x720):

  (a) decode only: read every frame with OpenCV (the physical floor);
  (b) build-pixelmap: the whole command in a fresh process (ingest, trajectory,
      calibration, IPM pixel map, pre-annotations) -- its wall time, b/a, frames
      per second, CPU time and peak RSS;
  (c) accuracy: painted markings against the true map (bddmap.pixelmap.quality), for the
      map built with the true poses and camera and for the map the command built
      with the estimated trajectory and calibration.

    .venv/bin/python scripts/bench_pixelmap.py [--duration 40] [--size 1280x720] [--seed 1] [--workdir DIR]
"""

from __future__ import annotations

import argparse
import json
import resource
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import cv2
import numpy as np

from bddmap.core.annotation import load_annotation
from bddmap.core.clipdir import ClipDir
from bddmap.core.geometry import PixelmapGrid
from bddmap.pixelmap.ipm import PixelmapConfig, build_mosaic
from bddmap.pixelmap.quality import marking_alignment
from bddmap.core.video import VideoReader
from bddmap.synth.options import add_synth_options, size_text, synth_argv
from benchlib import print_load  # noqa: E402  (scripts/benchlib.py)


def decode_only(video: Path) -> tuple[float, int]:
    t = time.perf_counter()
    cap = cv2.VideoCapture(str(video))
    n = 0
    while cap.grab():
        cap.retrieve()
        n += 1
    cap.release()
    return time.perf_counter() - t, n


def _child_cpu() -> float:
    """User + system CPU seconds of the finished child processes so far."""
    r = resource.getrusage(resource.RUSAGE_CHILDREN)
    return r.ru_utime + r.ru_stime


def truth_map(root: Path, cid: str, hood_margin: int = 4):
    P = json.loads((root / "truth" / cid / "poses.json").read_text())
    C = json.loads((root / "truth" / cid / "camera.json").read_text())
    poses = np.array([[f["x"], f["y"], f["yaw"]] for f in P["frames"]])
    with VideoReader(root / "videos" / f"{cid}.mov") as v:
        m = build_mosaic(v.iter_frames(), poses, np.array(C["K"]), np.array(C["camera_from_ego"]),
                         C["hood_rows"] + hood_margin, PixelmapConfig())
    img, src = m.to_arrays()
    return img, src, m.grid()


def fmt(q: dict) -> str:
    if not q["n"]:
        return "no paint samples"
    return (f"median {q['median_px']:.2f} px, p90 {q['p90_px']:.2f} px, {100 * q['within_1px']:.1f} % within 1 px "
            f"({q['n']} samples)")


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    add_synth_options(ap, size="1280x720", duration=40.0, seed=1, scenario="mixed")
    ap.add_argument("--workdir", type=Path, default=None, help="keep the clip here (default: a temp folder)")
    ap.add_argument("--repeat", type=int, default=3, help="alternate (a) and (b) this many times; medians (default 3)")
    args = ap.parse_args()
    print_load("bench_pixelmap")
    work = args.workdir or Path(tempfile.mkdtemp(prefix="bench_pixelmap_"))
    bddmap = [sys.executable, "-m", "bddmap"]
    if not (work / "videos").is_dir():
        subprocess.run(bddmap + synth_argv(args, work, args.seed, args.scenario), check=True)
    video = next((work / "videos").glob("*.mov"))
    cid = video.stem

    decs, builds, cpus = [], [], []
    for _ in range(max(1, args.repeat)):
        t_dec, n = decode_only(video)
        c0 = _child_cpu()
        t0 = time.perf_counter()
        r = subprocess.run(bddmap + ["build-pixelmap", str(video), "--force", "--quiet"], capture_output=True, text=True)
        decs.append(t_dec)
        builds.append(time.perf_counter() - t0)
        cpus.append(_child_cpu() - c0)
    t_dec, t_build = float(np.median(decs)), float(np.median(builds))
    rss_mb = resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss / 1024
    print(f"clip: {video} ({n} frames, {size_text(args.size)}); medians of {len(decs)} alternating runs")
    print(f"(a) decode only     : {t_dec:6.2f} s  {n / t_dec:7.1f} fps   (runs: {', '.join(f'{x:.2f}' for x in decs)})")
    pair = sorted(b / a for a, b in zip(decs, builds))
    print(f"(b) build-pixelmap  : {t_build:6.2f} s  {n / t_build:7.1f} fps   ratio b/a = {t_build / t_dec:.2f}"
          f"   peak RSS {rss_mb:.0f} MB   (runs: {', '.join(f'{x:.2f}' for x in builds)})")
    print(f"    ratio per (a, b) pair: median {float(np.median(pair)):.2f}, range {pair[0]:.2f}-{pair[-1]:.2f}")
    print(f"    CPU time (user + system, all threads): median {float(np.median(cpus)):.2f} s"
          f"   (runs: {', '.join(f'{x:.2f}' for x in cpus)}; what a batch of clips on all cores pays per clip)")
    print("    " + (r.stdout.strip() or r.stderr.strip()))

    truth = load_annotation(work / "truth" / cid / "map.json")
    img, src, grid = truth_map(work, cid)
    print(f"(c) markings vs truth, true poses + true camera    : {fmt(marking_alignment(img, src, grid, truth))}")
    clip = ClipDir(work / "clips" / cid)
    if r.returncode == 0:
        meta = clip.load_json("pixelmap_meta")
        W = np.array(meta["world_from_pixelmap"])
        g = PixelmapGrid(W[0, 2], W[1, 2], meta["resolution"], meta["width"], meta["height"])
        img = cv2.imread(str(clip.path("pixelmap")))
        src = cv2.imread(str(clip.path("pixelmap_source")), cv2.IMREAD_UNCHANGED)
        print(f"    markings vs truth, estimated trajectory + calib: {fmt(marking_alignment(img, src, g, truth))}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
