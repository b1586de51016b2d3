#!/usr/bin/env python
"""Clips without GPS (``--no-gps``) against the same clips built with their GPS, on synthetic clips.

For ``--clips`` synthetic clips (seeds ``--seed``..., scenarios straight / curve /
intersection / mixed in turn, default noise), the whole pipeline (``bddmap build-pixelmap``'s
``process_clip``) runs three times:

* ``gps``: with the clip's info JSON (the usual build);
* ``no-gps``: the video alone, the scale from the lane-width prior (what a user has);
* ``no-gps+h``: the video alone with ``--height`` = the true camera height (a user who measured it).

Per build:

* **marking error** (m): the painted lines of the pixel map against the true lines as the
  clip's own poses and camera draw them (``bddmap.elements.evaluate.truth_as_drawn``, then
  ``bddmap.pixelmap.quality.marking_alignment``): the median and 90th percentile of
  |offset|; what a reviewer sees as blur and ghosting, whatever the map's placement;
* **scale**: the similarity (Umeyama) that best carries the trajectory onto the true one;
  ``scale`` = its factor (1: the map's metres are metres), ``rms`` the distance left (m).

Targets (issue 28, item 4): no-gps marking error <= 3 x the gps build's, scale within 3 %.
The defaults (seeds 100-107) are held out; the visual trajectory's settings were tuned on
seeds 50-53 (``--seed 50 --clips 4``).

    .venv/bin/python scripts/bench_no_gps.py                  # 8 clips, 960x540, 20 s, seeds 100-107
    .venv/bin/python scripts/bench_no_gps.py --seed 50 --clips 4 --cache /tmp/nogps --json out.json
"""

from __future__ import annotations

import argparse
import json
import sys
from dataclasses import replace
from pathlib import Path

import cv2
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from bddmap.elements.evaluate import truth_as_drawn  # noqa: E402
from bddmap.pipeline import PipelineConfig, process_clip  # noqa: E402
from bddmap.pixelmap.quality import marking_alignment  # noqa: E402
from bddmap.synth import SCENARIOS  # noqa: E402
from bddmap.synth.options import add_synth_options, cached_clip  # noqa: E402
from benchlib import add_cache_and_json, clip_cache, print_load  # noqa: E402  (scripts/benchlib.py)

MODES = ("gps", "no-gps", "no-gps+h")
TARGETS = {"marking_ratio": 3.0, "scale_error": 0.03}


def similarity(A: np.ndarray, B: np.ndarray):
    """Umeyama: (s, R, t) with B ~ s R A + t (2-D points)."""
    ma, mb = A.mean(0), B.mean(0)
    a, b = A - ma, B - mb
    U, S, Vt = np.linalg.svd(b.T @ a / len(A))
    D = np.eye(2)
    if np.linalg.det(U @ Vt) < 0:
        D[1, 1] = -1
    R = U @ D @ Vt
    s = float(np.trace(np.diag(S) @ D) / a.var(0).sum())
    return s, R, mb - s * R @ ma


def build(rec: dict, mode: str, out: Path) -> dict:
    """One build of the clip in ``mode``; its figures (or its rejection)."""
    cam = json.loads(Path(rec["camera"]).read_text())
    cfg = PipelineConfig(no_gps=mode != "gps")
    if mode == "no-gps+h":
        cfg = replace(cfg, calibration=replace(cfg.calibration, height=float(cam["camera_height"])))
    res = process_clip(rec["video"], info=rec["info"] if mode == "gps" else None, clip_dir=out / mode / rec["clip_id"],
                       config=cfg, quiet=True)
    if res.status != "accepted":
        return {"rejected": res.reason}
    clip = res.clip
    truth_dir = Path(rec["poses"]).parent
    ann = truth_as_drawn(truth_dir, clip)
    pm = clip.load_pixelmap()
    img = cv2.imread(str(pm.image_path))
    src = cv2.imread(str(clip.path("pixelmap_source")), cv2.IMREAD_UNCHANGED)
    q = marking_alignment(img, src, pm.grid, ann)
    r = pm.grid.resolution
    traj = clip.load_trajectory()
    P = json.loads(Path(rec["poses"]).read_text())["frames"]
    true_xy = np.array([[f["x"], f["y"]] for f in P])
    n = min(len(true_xy), traj.frame_count)
    est = np.c_[traj.x[:n], traj.y[:n]]
    s, R, t = similarity(est, true_xy[:n])
    left = np.hypot(*((s * (R @ est.T)).T + t - true_xy[:n]).T)
    rep = traj.report
    return {"marking_median_m": None if q["median_px"] is None else round(q["median_px"] * r, 4),
            "marking_p90_m": None if q["p90_px"] is None else round(q["p90_px"] * r, 4), "marking_n": q["n"],
            "scale": round(s, 4), "rms_m": round(float(np.sqrt(np.mean(left ** 2))), 3),
            "height_m": round(float(clip.load_calibration().camera_height), 4), "true_height_m": cam["camera_height"],
            "measured_fraction": rep.get("measured_fraction"), "seconds": round(res.seconds, 2)}


def print_row(row: dict) -> None:
    for mode in MODES:
        b = row[mode]
        head = f"{row['seed']:>4} {row['scenario']:<12} {mode:<9}"
        if "rejected" in b:
            print(f"{head} rejected ({b['rejected']})")
            continue
        frac = "" if b["measured_fraction"] is None else f"{b['measured_fraction']:>6.2f}"
        print(f"{head} {b['marking_median_m'] or float('nan'):>8.3f} {b['marking_p90_m'] or float('nan'):>8.3f} "
              f"{b['scale']:>7.3f} {b['rms_m']:>7.2f} {b['height_m']:>6.2f}/{b['true_height_m']:<5.2f} {frac:>6} "
              f"{b['seconds']:>6.1f}")


def summarise(rows: list[dict]) -> dict:
    out = {}
    for mode in MODES[1:]:
        ok = [r for r in rows if "rejected" not in r[mode] and "rejected" not in r["gps"]
              and r[mode]["marking_median_m"] and r["gps"]["marking_median_m"]]
        ratio = [r[mode]["marking_median_m"] / r["gps"]["marking_median_m"] for r in ok]
        scale = [abs(r[mode]["scale"] - 1.0) for r in ok]
        out[mode] = {"clips": len(rows), "mapped": sum("rejected" not in r[mode] for r in rows), "compared": len(ok),
                     "marking_ratio_median": round(float(np.median(ratio)), 3) if ratio else None,
                     "marking_within_3x": sum(x <= TARGETS["marking_ratio"] for x in ratio),
                     "scale_error_median": round(float(np.median(scale)), 4) if scale else None,
                     "scale_within_3pct": sum(x <= TARGETS["scale_error"] for x in scale),
                     "rms_m_median": round(float(np.median([r[mode]["rms_m"] for r in ok])), 3) if ok else None}
    g = [r["gps"] for r in rows if "rejected" not in r["gps"] and r["gps"]["marking_median_m"]]
    out["gps"] = {"mapped": len(g), "marking_median_m": round(float(np.median([b["marking_median_m"] for b in g])), 4)
                  if g else None, "rms_m_median": round(float(np.median([b["rms_m"] for b in g])), 3) if g else None}
    return out


def print_summary(s: dict) -> None:
    g = s["gps"]
    print(f"\ngps build: {g['mapped']} clips mapped, marking error median {g['marking_median_m']} m, "
          f"rms about the truth after a similarity {g['rms_m_median']} m")
    for mode in MODES[1:]:
        m = s[mode]
        print(f"{mode}: {m['mapped']} of {m['clips']} clips mapped; of {m['compared']} compared: marking error "
              f"{m['marking_ratio_median']} x the gps build's (median; within 3 x on {m['marking_within_3x']}), "
              f"|scale - 1| median {m['scale_error_median']} (within 3 % on {m['scale_within_3pct']}), "
              f"rms after a similarity {m['rms_m_median']} m")


def parse_args(argv=None) -> argparse.Namespace:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0], formatter_class=argparse.RawDescriptionHelpFormatter)
    add_synth_options(ap, size="960x540", duration=20.0, seed=100, clips=8)
    add_cache_and_json(ap)
    return ap.parse_args(argv)


def main(argv=None) -> int:
    args = parse_args(argv)
    print_load("bench_no_gps")
    head = (f"{'seed':>4} {'scenario':<12} {'build':<9} {'mark m':>8} {'p90 m':>8} {'scale':>7} {'rms m':>7} "
            f"{'h est/true':>12} {'meas':>6} {'sec':>6}")
    print(head + "\n" + "-" * len(head))
    rows = []
    with clip_cache(args.cache, "bench_no_gps_") as cache:
        for k in range(args.clips):
            seed, scenario = args.seed + k, SCENARIOS[k % len(SCENARIOS)]
            rec = cached_clip(cache, seed, scenario, args)
            row = {"seed": seed, "scenario": scenario, "clip_id": rec["clip_id"]}
            for mode in MODES:
                row[mode] = build(rec, mode, Path(cache) / "builds")
            rows.append(row)
            print_row(row)
    s = summarise(rows)
    print_summary(s)
    if args.json:
        args.json.write_text(json.dumps({"rows": rows, "summary": s, "size": list(args.size), "duration": args.duration},
                                        indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
