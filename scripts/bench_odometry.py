#!/usr/bin/env python
"""Benchmark of the ground-plane visual odometry (bddmap/calibration/odometry.py) on synthetic clips.

For ``--clips`` synthetic clips (seeds ``--seed``..., scenarios straight / curve /
intersection / mixed in turn, default noise) it reads the frames as the calibration's
scale check does (runs of I/P frames from the key frames, spread over the moving part,
within the decode budget), measures each frame pair's ego motion with the TRUE camera
(``truth/<id>/camera.json``) and compares it with the TRUE poses (``truth/<id>/poses.json``):

* forward: |measured / true - 1| per pair (%), and its signed median (the bias);
* yaw: |measured - true| per pair, per frame of the pair's gap (deg/frame);
* lateral: |measured - true| (m);
* gps/vis: the median ratio of the trajectory stage's speed (from the clip's GPS) to the
  visual speed, as the scale check computes it (here at the true camera height), and
  true/vis the same with the true speed.

Targets: forward median <= 2 %, yaw median <= 0.05 deg/frame, over all pairs of all clips
(the brief's) and, stricter, per clip.

``--lags 0,1.5,3`` also renders every clip with a GPS receiver that many seconds late (synth
``--gps-lag``) and reports the lag the scale check's pairs give (``gps_lag``, tuned on seeds
50-53): where the speed changes enough for a verdict, the error (target: within 0.2 s), and
why there is none elsewhere.  The defaults (seeds 100-107) are held out: the settings
were tuned on seeds 50-53.

    .venv/bin/python scripts/bench_odometry.py                 # 8 clips, 640x360, 20 s, seeds 100-107
    .venv/bin/python scripts/bench_odometry.py --seed 50 --clips 4 --cache /tmp/odo --json out.json
    .venv/bin/python scripts/bench_odometry.py --lags 0,1.5,3 --cache /tmp/odo
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import time
from dataclasses import replace
from pathlib import Path
from types import SimpleNamespace

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from bddmap.calibration.candidates import _FrameSampler  # noqa: E402
from bddmap.calibration.odometry import (GroundOdometry, OdometryConfig, frame_pairs, gps_lag, measure_pairs,  # noqa: E402
                                         read_runs)
from bddmap.core.errors import RejectedClip  # noqa: E402
from bddmap.ingest.stage import ingest  # noqa: E402
from bddmap.synth import SCENARIOS  # noqa: E402
from bddmap.synth.options import add_synth_options, cached_clip  # noqa: E402
from bddmap.trajectory.config import TrajectoryConfig  # noqa: E402
from bddmap.trajectory.stage import run_stage as run_trajectory  # noqa: E402
from benchlib import add_cache_and_json, clip_cache, print_load  # noqa: E402  (scripts/benchlib.py)

TARGETS = {"forward_pct": 2.0, "yaw_deg_per_frame": 0.05}


def make_clip(cache: Path, seed: int, scenario: str, args) -> dict:
    """Generate (or reuse from the cache) one synthetic clip; returns its paths."""
    return cached_clip(cache, seed, scenario, args)


def true_poses(path: str):
    """(fps, (N, 3) poses x, y, yaw, (N,) speed) of a synth poses.json."""
    P = json.loads(Path(path).read_text())
    f = P["frames"]
    poses = np.array([[r["x"], r["y"], r["yaw"]] for r in f], float)
    return float(P["fps"]), poses, np.array([r["speed"] for r in f], float)


def relative(poses: np.ndarray, a: int, b: int) -> tuple[float, float, float]:
    """(forward m, lateral m, yaw deg) of pose b in pose a's ego frame."""
    dx, dy = poses[b, :2] - poses[a, :2]
    c, s = math.cos(poses[a, 2]), math.sin(poses[a, 2])
    dyaw = (poses[b, 2] - poses[a, 2] + math.pi) % (2 * math.pi) - math.pi
    return c * dx + s * dy, -s * dx + c * dy, math.degrees(dyaw)


def segment_speed(speed: np.ndarray, fps: float, a: int, b: int) -> float:
    """Mean speed (m/s) over frames a..b (trapezoid)."""
    v = speed[a: b + 1]
    return float(np.trapezoid(v) / (b - a)) if b > a else float("nan")


def bench_clip(cache: Path, k: int, args, cfg: OdometryConfig) -> dict:
    seed = args.seed + k
    scenario = SCENARIOS[k % len(SCENARIOS)]
    rec = make_clip(cache, seed, scenario, args)
    cam = json.loads(Path(rec["camera"]).read_text())
    fps, poses, v_true = true_poses(rec["poses"])
    row = {"seed": seed, "scenario": scenario, "clip_id": rec["clip_id"]}
    truth = SimpleNamespace(speed=v_true, moving=v_true > 0.5, fps=fps)
    t0 = time.perf_counter()
    sampler = _FrameSampler(rec["video"])
    try:
        frames, decoded = read_runs(sampler, truth, len(poses), cfg)
    finally:
        sampler.close()
    t_read = time.perf_counter() - t0
    t0 = time.perf_counter()
    odo = GroundOdometry(cam["K"], cam["camera_from_ego"], (cam["width"], cam["height"]), cam["hood_rows"], cfg)
    pairs = frame_pairs(frames, v_true, fps, cfg)
    meas = measure_pairs(frames, pairs, odo)
    t_meas = time.perf_counter() - t0
    row.update(frames=len(poses), decoded=decoded, planned=len(pairs), pairs=len(meas), read_s=round(t_read, 3),
               measure_s=round(t_meas, 3))
    if not meas:
        return row
    fw, yw, lat, rt = [], [], [], []
    for m in meas:
        f_t, l_t, y_t = relative(poses, m.a, m.b)
        fw.append(100.0 * (m.forward / f_t - 1.0))
        yw.append((m.yaw - y_t) / (m.b - m.a))
        lat.append(m.lateral - l_t)
        rt.append(segment_speed(v_true, fps, m.a, m.b) / (m.distance * fps / (m.b - m.a)))
    row.update(forward_err_pct=fw, yaw_err_deg_per_frame=yw, lateral_err_m=lat, true_to_visual=rt,
               gap=float(np.median([m.b - m.a for m in meas])), yaw_measured=sum(m.rotation for m in meas))
    row["gps_to_visual"] = gps_ratio(rec, meas, fps, cache)
    return row


def gps_ratio(rec: dict, meas, fps: float, cache: Path) -> float | None:
    """The median ratio of the trajectory stage's speed (the clip's GPS) to the visual speed."""
    ing = ingest(rec["video"], info=rec["info"], clip_dir=Path(rec["video"]).parents[1] / "clips" / rec["clip_id"])
    try:
        traj = run_trajectory(ing.clip).trajectory
    except RejectedClip:
        return None
    v = np.asarray(traj.speed, float)
    return float(np.median([segment_speed(v, fps, m.a, m.b) / (m.distance * fps / (m.b - m.a)) for m in meas]))


def stats(vals) -> dict:
    a = np.abs(np.asarray(vals, float))
    return {"median": round(float(np.median(a)), 4), "p90": round(float(np.percentile(a, 90)), 4)}


HEADER = (f"{'seed':>4} {'scenario':<12} {'dec':>4} {'pairs':>7} {'gap':>4} | {'fwd |err|%':>10} {'bias%':>6} | "
          f"{'yaw |err|':>9} {'(ECC)':>5} | {'lat |err|':>9} | {'true/vis':>8} {'gps/vis':>7} | {'s':>5}")


def print_row(r: dict) -> None:
    if "forward_err_pct" not in r:
        print(f"{r['seed']:>4} {r['scenario']:<12} {r['decoded']:>4} {r['pairs']:>3}/{r['planned']:<3}  no pairs measured")
        return
    g = r["gps_to_visual"]
    print(f"{r['seed']:>4} {r['scenario']:<12} {r['decoded']:>4} {r['pairs']:>3}/{r['planned']:<3} {r['gap']:>4.0f} | "
          f"{np.median(np.abs(r['forward_err_pct'])):>10.2f} {np.median(r['forward_err_pct']):>+6.2f} | "
          f"{np.median(np.abs(r['yaw_err_deg_per_frame'])):>9.4f} {r['yaw_measured']:>5} | "
          f"{np.median(np.abs(r['lateral_err_m'])):>9.3f} | {np.median(r['true_to_visual']):>8.3f} "
          f"{'-' if g is None else f'{g:.3f}':>7} | {r['read_s'] + r['measure_s']:>5.2f}", flush=True)


def summarise(rows: list[dict]) -> dict:
    ok = [r for r in rows if "forward_err_pct" in r]
    out = {"clips": len(rows), "measured": len(ok), "pairs": int(sum(r["pairs"] for r in ok)), "targets": TARGETS}
    if not ok:
        return out
    out["forward_abs_err_pct"] = stats([e for r in ok for e in r["forward_err_pct"]])
    out["forward_bias_pct_per_clip"] = [round(float(np.median(r["forward_err_pct"])), 3) for r in ok]
    out["forward_abs_err_pct_clip_medians_max"] = round(max(float(np.median(np.abs(r["forward_err_pct"]))) for r in ok), 4)
    out["yaw_abs_err_deg_per_frame"] = stats([e for r in ok for e in r["yaw_err_deg_per_frame"]])
    out["yaw_abs_err_clip_medians_max"] = round(max(float(np.median(np.abs(r["yaw_err_deg_per_frame"]))) for r in ok), 5)
    out["lateral_abs_err_m"] = stats([e for r in ok for e in r["lateral_err_m"]])
    out["true_to_visual_per_clip"] = [round(float(np.median(r["true_to_visual"])), 4) for r in ok]
    out["gps_to_visual_per_clip"] = [None if r["gps_to_visual"] is None else round(r["gps_to_visual"], 4) for r in ok]
    out["decoded_fraction_max"] = round(max(r["decoded"] / r["frames"] for r in ok), 4)
    out["pass"] = {
        "forward (all pairs)": out["forward_abs_err_pct"]["median"] <= TARGETS["forward_pct"],
        "forward (every clip)": out["forward_abs_err_pct_clip_medians_max"] <= TARGETS["forward_pct"],
        "yaw (all pairs)": out["yaw_abs_err_deg_per_frame"]["median"] <= TARGETS["yaw_deg_per_frame"],
        "yaw (every clip)": out["yaw_abs_err_clip_medians_max"] <= TARGETS["yaw_deg_per_frame"],
    }
    return out


def print_summary(s: dict) -> None:
    print(f"\nclips {s['clips']}, measured {s['measured']}, pairs {s['pairs']}")
    if "forward_abs_err_pct" not in s:
        return
    f, y, la = s["forward_abs_err_pct"], s["yaw_abs_err_deg_per_frame"], s["lateral_abs_err_m"]
    print(f"forward |err|   median {f['median']:.3f} %, p90 {f['p90']:.3f} % (worst clip median "
          f"{s['forward_abs_err_pct_clip_medians_max']:.3f} %)")
    print(f"yaw |err|       median {y['median']:.4f} deg/frame, p90 {y['p90']:.4f} (worst clip median "
          f"{s['yaw_abs_err_clip_medians_max']:.4f})")
    print(f"lateral |err|   median {la['median']:.3f} m, p90 {la['p90']:.3f} m")
    print(f"true/visual speed per clip {s['true_to_visual_per_clip']}")
    print(f"GPS/visual speed per clip  {s['gps_to_visual_per_clip']}")
    print(f"decoded at most {100 * s['decoded_fraction_max']:.1f} % of a clip's frames")
    print("targets: " + ", ".join(f"{k} {'PASS' if v else 'FAIL'}" for k, v in s["pass"].items())
          + f"  (forward <= {TARGETS['forward_pct']} %, yaw <= {TARGETS['yaw_deg_per_frame']} deg/frame)")


def lag_clip(cache: Path, k: int, lag: float, args, cfg: OdometryConfig) -> dict:
    """The GPS lag estimate (``gps_lag``, from the pairs the scale check measures, with the TRUE camera)
    of clip ``k`` rendered with a receiver ``lag`` s late (synth ``--gps-lag``)."""
    seed = args.seed + k
    scenario = SCENARIOS[k % len(SCENARIOS)]
    rec = cached_clip(cache, seed, scenario, args, **({"gps_lag": float(lag)} if lag else {}))
    row = {"seed": seed, "scenario": scenario, "lag": lag}
    ing = ingest(rec["video"], info=rec["info"], clip_dir=Path(rec["video"]).parents[1] / "clips" / rec["clip_id"])
    try:
        traj = run_trajectory(ing.clip).trajectory
    except RejectedClip as e:
        return {**row, "rejected": e.reason}
    cam = json.loads(Path(rec["camera"]).read_text())
    fps, v = float(traj.fps), np.asarray(traj.speed, float)
    sampler = _FrameSampler(rec["video"])
    try:
        frames, _ = read_runs(sampler, traj, len(v), cfg)
    finally:
        sampler.close()
    odo = GroundOdometry(cam["K"], cam["camera_from_ego"], (cam["width"], cam["height"]), cam["hood_rows"], cfg)
    meas = measure_pairs(frames, frame_pairs(frames, v, fps, cfg), odo)
    row.update(gps_lag(meas, v, fps, cfg))
    _, poses, _ = true_poses(rec["poses"])
    row["track_error_m"] = track_error(traj, poses)
    if row["seconds"] is not None:  # the estimate applied (--gps-lag): the trajectory again
        try:
            fixed = run_trajectory(ing.clip, replace(TrajectoryConfig(), gps_lag_s=row["seconds"]), force=True).trajectory
            row["track_error_fixed_m"] = track_error(fixed, poses)
        except RejectedClip as e:
            row["fixed_rejected"] = e.reason
        run_trajectory(ing.clip, force=True)  # the clip folder as it was
    return row


def track_error(traj, poses: np.ndarray) -> float:
    """Median distance of the trajectory's poses from the true ones after removing their mean offset (the
    GPS's constant error, which a lag does not cause)."""
    d = np.stack([np.asarray(traj.x) - poses[:, 0], np.asarray(traj.y) - poses[:, 1]], 1)
    return round(float(np.median(np.hypot(*(d - d.mean(0)).T))), 3)


def print_lags(rows: list[dict]) -> dict:
    """Per clip and lag: the estimate or why there is none; then the summary (returned)."""
    print(f"\n{'seed':>5} {'scenario':<13} {'lag s':>6} {'found s':>8} {'error s':>8} {'sharp':>6} {'pairs':>5} "
          f"{'track m':>8} {'fixed m':>8}  why")
    for r in rows:
        if "rejected" in r:
            print(f"{r['seed']:>5} {r['scenario']:<13} {r['lag']:>6.1f}  rejected ({r['rejected']})")
            continue
        found = r["seconds"]
        err = None if found is None else found - r["lag"]
        print(f"{r['seed']:>5} {r['scenario']:<13} {r['lag']:>6.1f} {'-' if found is None else f'{found:+.2f}':>8} "
              f"{'-' if err is None else f'{err:+.2f}':>8} {r['sharpness'] or 0:>6.2f} {r['pairs']:>5} "
              f"{r['track_error_m']:>8.2f} {r.get('track_error_fixed_m', float('nan')):>8.2f}  {r['why']}")
    got = [abs(r["seconds"] - r["lag"]) for r in rows if r.get("seconds") is not None]
    s = {"clips": len(rows), "observable": len(got), "within_0.2s": sum(e <= 0.2 for e in got),
         "median_error_s": round(float(np.median(got)), 3) if got else None, "max_error_s": round(max(got), 3) if got else None,
         "warned_wrongly": sum(1 for r in rows if r.get("seconds") is not None and abs(r["seconds"] - r["lag"]) > 0.5)}
    fixed = [(r["track_error_m"], r["track_error_fixed_m"]) for r in rows if "track_error_fixed_m" in r]
    if fixed:
        s["track_error_m"] = {"before": round(float(np.median([a for a, _ in fixed])), 3),
                              "after": round(float(np.median([b for _, b in fixed])), 3)}
        print(f"with the estimate applied (--gps-lag): median track error (about the mean offset) "
              f"{s['track_error_m']['before']} -> {s['track_error_m']['after']} m over those {len(fixed)} clip runs")
    print(f"GPS lag: observable on {s['observable']} of {s['clips']} clip runs, {s['within_0.2s']} of them within 0.2 s "
          f"(target), |error| median {s['median_error_s']} s, max {s['max_error_s']} s; estimates off by more than 0.5 s: "
          f"{s['warned_wrongly']}")
    return s


def parse_args(argv=None) -> argparse.Namespace:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0], formatter_class=argparse.RawDescriptionHelpFormatter)
    add_synth_options(ap, size="640x360", duration=20.0, seed=100, clips=8)
    ap.add_argument("--lags", default="", metavar="S,S,..",
                    help="also render every clip with these GPS lags (synth --gps-lag) and report the lag the scale "
                         "check's pairs give (gps_lag); e.g. 0,1.5,3")
    add_cache_and_json(ap)
    return ap.parse_args(argv)


def main(argv=None) -> int:
    args = parse_args(argv)
    print_load("bench_odometry")
    cfg = OdometryConfig()
    rows = []
    print(HEADER)
    print("-" * len(HEADER))
    with clip_cache(args.cache, "bench_odometry_") as cache:
        for k in range(args.clips):
            rows.append(bench_clip(cache, k, args, cfg))
            print_row(rows[-1])
        s = summarise(rows)
        print_summary(s)
        lags = [float(x) for x in args.lags.split(",") if x.strip()]
        lag_rows = [lag_clip(cache, k, lag, args, cfg) for lag in lags for k in range(args.clips)]
        lag_summary = print_lags(lag_rows) if lag_rows else None
    if args.json:
        args.json.write_text(json.dumps({"rows": rows, "summary": s, "lags": lag_rows, "lag_summary": lag_summary,
                                         "size": list(args.size), "duration": args.duration, "config": cfg.to_json()},
                                        indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
