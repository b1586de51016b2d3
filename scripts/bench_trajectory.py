#!/usr/bin/env python
"""Trajectory accuracy against the synthetic truth, without rendering any video.

For N seeds x the synth scenarios, ``bddmap.synth.plan`` draws the drive and the
phone GPS (correlated error, noisy speed/course, frozen course when stopped);
the trajectory stage smooths the info JSON and the script prints, per clip and
in total: per-frame position RMSE against the raw GPS fixes' RMSE, and the yaw
RMSE while moving faster than 4 m/s (targets: below raw GPS; <= 2 deg).

    .venv/bin/python scripts/bench_trajectory.py [--seeds 30] [--quirks]

``--stops``: the heading the trajectory holds while the car stands (``hold_chord_m``: the path's
last 10 m before the stop; before the first motion, its first 10 m) against the velocity's
direction at the last moving frame (``hold_chord_m`` 0, as before), on drives that stop (seeds
``--seed`` ... ``--seed`` + ``--seeds`` - 1, scenario by seed modulo 4; ``--quirks`` does not apply): per stop (and per
standing start) of at least 15 frames the |mean yaw error| over its frames.  The frames standing
still draw the ground ahead of them again and again, so this error lies on the map.

    .venv/bin/python scripts/bench_trajectory.py --stops --seed 300 --seeds 24 [--chords 5,10,15,20]

``--chords``: also the mean error of other chord lengths (m) on the same stops.

``--vision``: GPS + vision (issue 28, item 7) against GPS alone, on rendered clips.  For
``--clips`` synthetic clips (seeds ``--seed``..., the scenarios in turn) the whole pipeline
runs with the GPS (``process_clip``); the clip folder is then copied twice and the pixel-map
stage alone run again on each (so both are timed alike): once with the GPS poses, once with
the poses fused from the GPS trajectory and the frames' ground-plane registrations
(``build-pixelmap --refine``: the pose graph of ``bddmap/pixelmap/refine.py``, the visual
odometry's pair registration as relative constraints, the GPS as absolute ones).  Per map,
the median |offset| (m) of its painted lines (``marking_alignment``) from the true lines
carried onto the map's poses three ways:

* ``local``: by a rigid fit of the poses to the truth per 30 m of road (``windowed_truth``:
  what is left is the map's own distortion at a BEV sample's scale); the fusion's verdict;
* ``rigid``: by one rigid fit for the whole clip (keeps the slow drift within the clip);
* ``drawn``: as the map's own poses and camera draw them (``truth_as_drawn``, the reviewer's
  ruler: each true point as the frame that wrote its map pixel drew it).

The fusion would be on by default only if it is better than the GPS alone on at least 90 %
of the held-out clips (seeds 100 on; the refinement was tuned on seeds 1-4).

    .venv/bin/python scripts/bench_trajectory.py --vision [--clips 12 --seed 100] [--cache DIR] [--json OUT]
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
from dataclasses import replace
from pathlib import Path

import cv2
import numpy as np
from shapely.geometry import LineString, Polygon

from bddmap import synth
from bddmap.core.annotation import load_annotation
from bddmap.core.clipdir import ClipDir
from bddmap.core.errors import RejectedClip
from bddmap.elements.evaluate import nearest_frame_mover, truth_as_drawn
from bddmap.pipeline import PipelineConfig, process_clip
from bddmap.pixelmap import stage as pixelmap
from bddmap.pixelmap.quality import marking_alignment
from bddmap.core.geometry import wrap_angle
from bddmap.ingest.info import read_info
from bddmap.trajectory.config import TrajectoryConfig
from bddmap.trajectory.smooth import standing_runs
from bddmap.trajectory.stage import compute_trajectory
from bddmap.synth import SCENARIOS
from bddmap.synth.options import add_synth_options, cached_clip
from benchlib import add_cache_and_json, clip_cache, copy_clip, print_load, rigid_fit  # noqa: E402  (scripts/benchlib.py)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--seeds", type=int, default=30)
    ap.add_argument("--quirks", action="store_true", help="repeated fixes and stops (real-phone quirks)")
    ap.add_argument("--vision", action="store_true", help="GPS + vision against GPS alone on rendered clips (see above)")
    ap.add_argument("--stops", action="store_true", help="the heading held while stopped, chord against velocity (see above)")
    ap.add_argument("--chords", default="", metavar="M,M,..", help="with --stops: other chord lengths (m) compared too")
    add_synth_options(ap, size="640x360", duration=20.0, seed=100, clips=12)
    add_cache_and_json(ap)
    args = ap.parse_args(argv)
    print_load("bench_trajectory")
    if args.vision:
        return vision(args)
    with tempfile.TemporaryDirectory(prefix="bench_traj_") as d:  # the info files written for each drive
        return (stops if args.stops else _gps_only)(args, Path(d))


def _gps_only(args, tmp: Path) -> int:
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


# --------------------------------------------------------------------------- --stops
def stops(args, tmp: Path) -> int:
    chords = [float(c) for c in args.chords.split(",") if c.strip()]
    rows, rejected = [], {}
    for k in range(args.seeds):
        seed = args.seed + k
        scen = synth.SCENARIOS[seed % len(synth.SCENARIOS)]  # a seed's drive whatever --seed starts at
        p = synth.plan(synth.SynthConfig(seed=seed, scenario=scen, duration=args.duration, stops=True))
        info = tmp / "info.json"
        info.write_text(json.dumps(p.info()))
        _, _, yaw_true = p.to_truth.poses(*p.poses_internal.T)
        try:
            ts = [compute_trajectory(read_info(info), synth.FPS, p.n_frames, TrajectoryConfig(hold_chord_m=h))
                  for h in (0.0, TrajectoryConfig().hold_chord_m, *chords)]
        except RejectedClip as e:
            rejected[e.reason] = rejected.get(e.reason, 0) + 1
            continue
        if not np.asarray(ts[1].moving).any():
            continue
        for sl in (r for r in standing_runs(ts[1].moving) if r.stop - r.start >= 15):
            errs = [abs(float(np.degrees(np.angle(np.exp(1j * (t.yaw[sl] - yaw_true[sl]))).mean()))) for t in ts]
            rows.append((scen, seed, sl.stop - sl.start, "start" if sl.start == 0 else "stop", *errs))
    print(f"{'scenario':12s} {'seed':>4s} {'frames':>6s} {'':5s} {'velocity deg':>12s} {'chord deg':>9s}")
    for r in rows:
        print(f"{r[0]:12s} {r[1]:4d} {r[2]:6d} {r[3]:5s} {r[4]:12.2f} {r[5]:9.2f}")
    a = np.array([r[4:] for r in rows])
    print(f"\n{len(rows)} stops and standing starts on {args.seeds} drives (seeds {args.seed}-{args.seed + args.seeds - 1}), "
          f"rejected: {rejected or 'none'}")
    if len(a):
        for name, col in (("velocity at the last moving frame", 0), (f"chord of {TrajectoryConfig().hold_chord_m:g} m", 1)):
            print(f"|yaw error| held, {name}: median {np.median(a[:, col]):.2f} deg, mean {a[:, col].mean():.2f}, "
                  f"max {a[:, col].max():.2f}")
        print(f"chord better on {int((a[:, 1] < a[:, 0]).sum())} of {len(a)}")
        for k, c in enumerate(chords):
            print(f"|yaw error| held, chord of {c:g} m: median {np.median(a[:, 2 + k]):.2f} deg, mean {a[:, 2 + k].mean():.2f}")
    if args.json:
        args.json.write_text(json.dumps({"rows": rows, "rejected": rejected}, indent=1))
    return 0


# --------------------------------------------------------------------------- --vision
MODES = ("gps", "fused")
DEFAULT_ON = 0.9  # the fusion is on by default only if better on this fraction of the held-out clips
LOCAL_WINDOW_M = 30.0  # the local marking error: a rigid fit per this much road (a BEV sample's length)


def windowed_truth(truth, true: np.ndarray, est: np.ndarray, window_m: float):
    """The true map carried onto the estimated poses by a rigid fit per stretch of road: each
    point (densified to 1 m) moves with the fit over the frames within ``window_m`` / 2 of track
    of its nearest true pose (what is left is the map's error at that scale; an infinite window:
    one fit for the clip)."""
    s = np.concatenate([[0.0], np.cumsum(np.hypot(*np.diff(true, axis=0).T))])
    M = np.tile(np.eye(3), (len(true), 1, 1))
    if np.isfinite(window_m):
        for k in range(len(true)):
            w = np.abs(s - s[k]) <= window_m / 2
            M[k, :2, :2], M[k, :2, 2] = rigid_fit(true[w], est[w])
    else:
        M[:, :2, :2], M[:, :2, 2] = rigid_fit(true, est)
    move = nearest_frame_mover(true, M)
    els = []
    for e in truth.elements:
        if isinstance(e.geometry, Polygon):
            g = Polygon(move(np.asarray(e.geometry.exterior.coords)[:-1]))
        else:
            g = LineString(move(e.geometry.coords))
        els.append(replace(e, geometry=g))
    return replace(truth, elements=tuple(els))


def measure_build(clip: ClipDir, rec: dict) -> dict:
    truth_dir = Path(rec["poses"]).parent
    P = json.loads(Path(rec["poses"]).read_text())["frames"]
    true = np.array([[f["x"], f["y"]] for f in P])
    poses, source = pixelmap.map_poses(clip)
    n = min(len(true), len(poses))
    ok = np.isfinite(poses[:n]).all(axis=1)
    true, est = true[:n][ok], poses[:n, :2][ok]
    truth = load_annotation(truth_dir / "map.json")
    seconds = json.loads(clip.path("reports").joinpath("pixelmap.json").read_text()).get("seconds")
    pm = clip.load_pixelmap()
    img = cv2.imread(str(pm.image_path))
    src = cv2.imread(str(clip.path("pixelmap_source")), cv2.IMREAD_UNCHANGED)

    def error(t) -> float | None:
        """Median |offset| (m) of the map's painted lines from the truth ``t`` (None: no paint measured)."""
        q = marking_alignment(img, src, pm.grid, t)
        return None if q["median_px"] is None else round(q["median_px"] * pm.grid.resolution, 4)

    return {"local_m": error(windowed_truth(truth, true, est, LOCAL_WINDOW_M)),
            "rigid_m": error(windowed_truth(truth, true, est, np.inf)),
            "drawn_m": error(truth_as_drawn(truth_dir, clip)), "poses": source, "pixelmap_seconds": seconds}


def vision_clip(rec: dict, out: Path) -> dict:
    """The clip built with its GPS, then its pixel map again with the fused poses; both measured."""
    res = process_clip(rec["video"], info=rec["info"], clip_dir=out / "gps" / rec["clip_id"], config=PipelineConfig(),
                       quiet=True)
    if res.status != "accepted":
        return {"rejected": res.reason}
    # both pixel maps made again by the bare stage (process_clip's also feeds the elements detector)
    plain = copy_clip(res.clip.root, out / "plain" / rec["clip_id"])
    pixelmap.run_stage(plain, pixelmap.PixelmapConfig(), force=True)
    row = {"gps": measure_build(plain, rec)}
    fused = copy_clip(res.clip.root, out / "fused" / rec["clip_id"])
    r = pixelmap.run_stage(fused, replace(pixelmap.PixelmapConfig(), refine=True), force=True)
    row["fused"] = measure_build(fused, rec)
    row["fused"]["pairs_used"] = r.meta["refined_poses"]["report"].get("used")
    return row


def vision_summary(rows: list[dict]) -> dict:
    ok = [r for r in rows if "rejected" not in r and r["gps"]["local_m"] and r["fused"]["local_m"]]
    out = {"clips": len(rows), "compared": len(ok)}
    for key in ("local_m", "rigid_m", "drawn_m"):
        pairs = [(r["gps"][key], r["fused"][key]) for r in ok if r["gps"][key] and r["fused"][key]]
        g, f = (np.array([p[i] for p in pairs]) for i in (0, 1))
        out[key] = {"gps_median": round(float(np.median(g)), 4) if len(g) else None,
                    "fused_median": round(float(np.median(f)), 4) if len(f) else None,
                    "better": int((f < g).sum()), "of": len(pairs)}
    b = out["local_m"]
    out["default_on"] = bool(b["of"]) and b["better"] >= DEFAULT_ON * b["of"]
    out["seconds"] = {m: round(float(np.median([r[m]["pixelmap_seconds"] for r in ok])), 2) if ok else None for m in MODES}
    return out


def vision(args) -> int:
    head = (f"{'seed':>4} {'scenario':<12} {'local m gps':>11} {'fused':>7} {'rigid m gps':>11} {'fused':>7} "
            f"{'drawn m gps':>11} {'fused':>7} {'pairs':>5} {'s gps':>6} {'fused':>6}")
    print(head + "\n" + "-" * len(head))
    rows = []
    with clip_cache(args.cache, "bench_trajectory_") as cache:
        for k in range(args.clips):
            seed, scenario = args.seed + k, SCENARIOS[k % len(SCENARIOS)]
            rec = cached_clip(cache, seed, scenario, args)
            row = {"seed": seed, "scenario": scenario, **vision_clip(rec, Path(cache) / "builds")}
            rows.append(row)
            if "rejected" in row:
                print(f"{seed:>4} {scenario:<12} rejected ({row['rejected']})", flush=True)
                continue
            g, f = row["gps"], row["fused"]
            num = lambda v, w=7: f"{v:>{w}.3f}" if v is not None else f"{'-':>{w}}"  # noqa: E731
            print(f"{seed:>4} {scenario:<12} {num(g['local_m'], 11)} {num(f['local_m'])} {num(g['rigid_m'], 11)} "
                  f"{num(f['rigid_m'])} {num(g['drawn_m'], 11)} {num(f['drawn_m'])} {f['pairs_used']:>5} {g['pixelmap_seconds']:>6.1f} {f['pixelmap_seconds']:>6.1f}",
                  flush=True)
    s = vision_summary(rows)
    lo, ri, dr = s["local_m"], s["rigid_m"], s["drawn_m"]
    print(f"\n{s['compared']} of {s['clips']} clips compared. Local marking error (rigid fit per {LOCAL_WINDOW_M:g} m) "
          f"median {lo['gps_median']} m (GPS) -> {lo['fused_median']} m (GPS + vision), better on {lo['better']} of "
          f"{lo['of']}; one rigid fit for the clip {ri['gps_median']} -> {ri['fused_median']} m, better on "
          f"{ri['better']} of {ri['of']}; as the map's poses draw the truth (the reviewer's) {dr['gps_median']} -> "
          f"{dr['fused_median']} m, better on {dr['better']} of {dr['of']}; pixel-map stage "
          f"{s['seconds']['gps']} -> {s['seconds']['fused']} s (median)")
    print(f"on by default (better on >= {100 * DEFAULT_ON:g} % of the clips): {'yes' if s['default_on'] else 'no'}")
    if args.json:
        args.json.write_text(json.dumps({"rows": rows, "summary": s, "size": list(args.size), "duration": args.duration},
                                        indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
