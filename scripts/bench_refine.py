#!/usr/bin/env python
"""Pose refinement (``build-pixelmap --refine``, bddmap/pixelmap/refine.py) against no refinement.

For each synthetic clip (default: seeds 1-4, 20 s at 640x360) and GPS setting
(``default``: sigma 2.5 m, tau 30 s; ``poor``: ``--gps-sigma 4 --gps-tau 10``) the
whole pipeline runs once (ingest, trajectory, calibration, pixel map), then the
clip folder is copied and the pixel-map stage rerun with ``refine=True``.  Printed
per clip and as means:

  (1) relative pose error over 1 s and 3 s: RMS over frames i of
      |(p_est[i+L] - p_est[i]) - (p_true[i+L] - p_true[i])| (m) and of the yaw
      difference (deg), without / with refinement;
  (2) marking alignment (bddmap.pixelmap.quality.marking_alignment) after removing the best
      global rigid offset: the estimated trajectory is aligned to the true one
      (2-D Umeyama / Procrustes on positions, no scale) and the truth map carried
      into the estimated map frame, so only relative inconsistency remains
      (``--true-calibration``: both maps with the true camera, so the calibration's
      error does not mask the poses');
  (3) the pixel-map stage's seconds without / with refinement.

    .venv/bin/python scripts/bench_refine.py [--workdir DIR] [--seeds 1 2 3 4] [--duration 20] [--size 640x360]
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
from dataclasses import replace
from pathlib import Path

import cv2
import numpy as np
from shapely.affinity import affine_transform

from bddmap.core.annotation import Annotation, load_annotation
from bddmap.core.clipdir import ClipDir
from bddmap.core.geometry import PixelmapGrid
from bddmap.elements.evaluate import truth_calibration
from bddmap.pipeline import PipelineConfig, process_clip
from bddmap.pixelmap.ipm import PixelmapConfig
from bddmap.pixelmap.stage import run_stage
from bddmap.pixelmap.quality import marking_alignment
from bddmap.synth.options import add_synth_options, synth_argv
from benchlib import copy_clip, print_load, rigid_fit  # noqa: E402  (scripts/benchlib.py)

SETTINGS = {"default": [], "poor": ["--gps-sigma", "4", "--gps-tau", "10"]}


def truth_poses(root: Path, cid: str) -> np.ndarray:
    P = json.loads((root / "truth" / cid / "poses.json").read_text())
    return np.array([[f["x"], f["y"], f["yaw"]] for f in P["frames"]])


def rpe(est: np.ndarray, true: np.ndarray, lag: int) -> tuple[float, float]:
    """RMS (m, deg) of the displacement error over ``lag`` frames; est, true (N, 3)."""
    dp = (est[lag:, :2] - est[:-lag, :2]) - (true[lag:, :2] - true[:-lag, :2])
    dy = (est[lag:, 2] - est[:-lag, 2]) - (true[lag:, 2] - true[:-lag, 2])
    dy = (dy + np.pi) % (2 * np.pi) - np.pi
    ok = np.isfinite(dp).all(axis=1) & np.isfinite(dy)
    return float(np.sqrt(np.mean(np.sum(dp[ok] ** 2, axis=1)))), float(np.degrees(np.sqrt(np.mean(dy[ok] ** 2))))


def carry_annotation(ann: Annotation, R: np.ndarray, t: np.ndarray) -> Annotation:
    m = [R[0, 0], R[0, 1], R[1, 0], R[1, 1], t[0], t[1]]
    return replace(ann, elements=tuple(replace(e, geometry=affine_transform(e.geometry, m)) for e in ann.elements))


def map_quality(clip: ClipDir, truth: Annotation) -> dict:
    meta = clip.load_json("pixelmap_meta")
    W = np.array(meta["world_from_pixelmap"])
    g = PixelmapGrid(W[0, 2], W[1, 2], meta["resolution"], meta["width"], meta["height"])
    img = cv2.imread(str(clip.path("pixelmap")))
    src = cv2.imread(str(clip.path("pixelmap_source")), cv2.IMREAD_UNCHANGED)
    return marking_alignment(img, src, g, truth)


def use_true_calibration(clip: ClipDir, root: Path, cid: str) -> int:
    """Replace the clip's calibration.json by the synthetic truth camera; returns the true hood rows."""
    cal = truth_calibration(root / "truth" / cid / "camera.json")
    C = json.loads((root / "truth" / cid / "camera.json").read_text())
    clip.save_json("calibration", cal.to_json(cid))
    return int(C["hood_rows"])


def bench_clip(root: Path, cid: str, true_calibration: bool = False) -> dict:
    video = root / "videos" / f"{cid}.mov"
    base_dir = root / "clips" / cid
    res = process_clip(video, clip_dir=base_dir, config=PipelineConfig())
    if res.status != "accepted":
        return {"clip": cid, "rejected": res.reason}
    base = ClipDir(base_dir)
    cfg = PixelmapConfig()
    if true_calibration:  # the GPS trajectory with the true camera: only pose errors remain
        base = copy_clip(base_dir, root / "clips_truecal" / cid)
        cfg = replace(cfg, hood_rows=use_true_calibration(base, root, cid) + 4)
        run_stage(base, cfg, force=True)
        base_dir = base.root
    ref = copy_clip(base_dir, root / ("clips_truecal_refine" if true_calibration else "clips_refine") / cid)
    run_stage(ref, replace(cfg, refine=True), force=True)
    true = truth_poses(root, cid)
    est0 = base.load_trajectory().poses
    rp = ref.load_json("pixelmap_meta")["refined_poses"]
    est1 = np.array([[np.nan if v is None else v for v in rp[k]] for k in ("x", "y", "yaw")]).T
    truth = load_annotation(root / "truth" / cid / "map.json")
    out = {"clip": cid, "report": rp["report"]}
    for name, est, clip in (("gps", est0, base), ("refine", est1, ref)):
        R, t = rigid_fit(true[:, :2], est[:, :2])
        q = map_quality(clip, carry_annotation(truth, R, t))
        q_abs = map_quality(clip, truth)
        out[name] = {"rpe1": rpe(est, true, 30), "rpe3": rpe(est, true, 90), "align": q, "align_abs": q_abs,
                     "seconds": _stage_seconds(clip)}
    return out


def _stage_seconds(clip: ClipDir) -> float | None:
    p = clip.root / "reports" / "pixelmap.json"
    return float(json.loads(p.read_text())["seconds"]) if p.is_file() else None


def fmt_q(q: dict) -> str:
    if not q["n"]:
        return "no paint"
    return f"med {q['median_px']:.2f} p90 {q['p90_px']:.2f} px {100 * q['within_1px']:4.1f}%<=1px"


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--workdir", type=Path, default=Path("/tmp/bench_refine"))
    ap.add_argument("--seeds", type=int, nargs="+", default=[1, 2, 3, 4])
    add_synth_options(ap, size="640x360", duration=20.0)
    ap.add_argument("--settings", nargs="+", default=list(SETTINGS), choices=list(SETTINGS))
    ap.add_argument("--true-calibration", action="store_true",
                    help="build both maps with the true camera (isolates the pose errors from the calibration's)")
    args = ap.parse_args()
    print_load("bench_refine")
    for setting in args.settings:
        root = args.workdir / setting
        rows = []
        setting_label = setting + (", true calibration" if args.true_calibration else "")
        for seed in args.seeds:
            synth = root / f"seed{seed}"
            if not (synth / "videos").is_dir():
                subprocess.run([sys.executable, "-m", "bddmap", *synth_argv(args, synth, seed, None, *SETTINGS[setting])],
                               check=True)
            cid = next((synth / "videos").glob("*.mov")).stem
            r = bench_clip(synth, cid, args.true_calibration)
            if "rejected" in r:
                print(f"[{setting_label}] seed {seed} {cid}: rejected ({r['rejected']})")
                continue
            rows.append(r)
            g, f = r["gps"], r["refine"]
            rep = r["report"]
            print(f"[{setting_label}] seed {seed} {cid}: pairs {rep['used']} (inliers {rep['inliers']}), "
                  f"correction rms {rep['correction_m']['rms']:.2f} m")
            print(f"    RPE 1 s  {g['rpe1'][0]:.3f} m {g['rpe1'][1]:.3f} deg -> {f['rpe1'][0]:.3f} m {f['rpe1'][1]:.3f} deg"
                  f" | RPE 3 s  {g['rpe3'][0]:.3f} m {g['rpe3'][1]:.3f} deg -> {f['rpe3'][0]:.3f} m {f['rpe3'][1]:.3f} deg")
            print(f"    markings (rigid offset removed): {fmt_q(g['align'])} -> {fmt_q(f['align'])}")
            print(f"    markings (no alignment)        : {fmt_q(g['align_abs'])} -> {fmt_q(f['align_abs'])}")
            print(f"    pixelmap stage seconds: {g['seconds']} -> {f['seconds']}")
        if rows:
            def mean(key, k, sub=None):
                v = [r[key][k][sub] if sub is not None else r[key][k] for r in rows]
                v = [x for x in v if x is not None]
                return float(np.mean(v)) if v else float("nan")

            print(f"[{setting_label}] MEAN over {len(rows)} clips:")
            for k, lab in (("rpe1", "RPE 1 s"), ("rpe3", "RPE 3 s")):
                print(f"    {lab}: {mean('gps', k, 0):.3f} m {mean('gps', k, 1):.3f} deg -> "
                      f"{mean('refine', k, 0):.3f} m {mean('refine', k, 1):.3f} deg")
            for k in ("median_px", "p90_px", "within_1px"):
                print(f"    markings {k} (rigid removed): {mean('gps', 'align', k):.3f} -> {mean('refine', 'align', k):.3f}"
                      f"   (absolute: {mean('gps', 'align_abs', k):.3f} -> {mean('refine', 'align_abs', k):.3f})")
            print(f"    stage seconds: {mean('gps', 'seconds'):.2f} -> {mean('refine', 'seconds'):.2f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
