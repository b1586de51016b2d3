#!/usr/bin/env python
"""Benchmark of the calibration stage on synthetic clips with known cameras.

For ``--clips`` synthetic clips (seeds ``--seed``..., scenarios straight / curve /
intersection / mixed in turn, default noise) it runs ingest + trajectory, then
``bddmap.calibration.stage.calibrate`` with the built-in lane detector, and prints per
clip the true and estimated yaw, pitch and camera height with their errors, the
key frames, and the calibration time (``cal s``; ``scale``: its scale check) against the
time to decode the whole clip (``dec s``: ``bddmap.core.video.VideoReader``, every frame,
as the pixel-map stage does; both the best of ``--repeat`` runs, in the same process,
imports warmed up): ``ratio`` all of it, ``w/o`` without the scale check.

The camera height comes from motion where the clip allows it (``src`` m), else
(a lane bounded by a road edge) from the scale check (``src`` s), else from the 3.6 m
lane-width prior (``src`` l).  The synthetic lane widths are drawn
in 3.0-3.7 m, so the height error is shown three times: of the stage's height
(``err%``), of the lane-width prior's height as is (``prior%``), and of it as it
would be for a true lane width of 3.6 m (``@3.6``: the prior's estimate scaled by
true width / 3.6, exactly what calibrating with the true width as the prior gives,
since h = prior / BEV width at height 1).

Targets: yaw and pitch median |error| <= 0.3 deg, 90th percentile <= 0.6 deg;
height error <= 5 % (at a true 3.6 m lane, and of every height from motion);
calibration <= 20 % of decode time, without the GPS / visual scale check (step 9: about
60 frame pairs registered on the road, a cost per clip that does not grow with the image
size or the clip's length; its time is printed beside, from the stage's own record).

    .venv/bin/python scripts/bench_calibration.py --clips 12 --size 640x360 --duration 20
    .venv/bin/python scripts/bench_calibration.py --dataset runs/synth/dataset   # a built dataset's clips
    .venv/bin/python scripts/bench_calibration.py --focal-truth 560,700,900 --clips 8 --seed 100   # --focal auto
    .venv/bin/python scripts/bench_calibration.py --duration 11 --fps 10   # short 10 fps clips, a key frame every 12
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from bddmap.calibration.config import CalibrationConfig  # noqa: E402
from bddmap.calibration.stage import calibrate  # noqa: E402
from bddmap.core.clipdir import ClipDir  # noqa: E402
from bddmap.core.errors import RejectedClip  # noqa: E402
from bddmap.ingest.stage import ingest  # noqa: E402
from bddmap.synth import SCENARIOS  # noqa: E402
from bddmap.synth.options import add_synth_options, cached_clip  # noqa: E402
from bddmap.trajectory.stage import run_stage as run_trajectory  # noqa: E402
from bddmap.core.video import VideoReader  # noqa: E402
from benchlib import add_cache_and_json, clip_cache, print_load  # noqa: E402  (scripts/benchlib.py)

TARGETS = {"median_deg": 0.3, "p90_deg": 0.6, "height_pct": 5.0, "time_ratio": 0.20}


def make_clip(cache: Path, seed: int, scenario: str, args) -> dict:
    """Generate (or reuse from the cache) one synthetic clip; returns its paths (with ``--fps``: of
    its copy at that frame rate)."""
    rec = cached_clip(cache, seed, scenario, args, **({"edge_lines": False} if args.no_edge_lines else {}))
    return at_frame_rate(rec, args.fps) if args.fps else rec


def at_frame_rate(rec: dict, fps: int, gop: int = 12) -> dict:
    """``rec``'s clip re-encoded at ``fps`` (every ``30 / fps``-th frame, H.264 with a key frame
    every ``gop`` frames, as a 10 fps dashcam writes it), in a folder of its own beside it; the
    same info JSON, camera and world (the calibration does not use the true poses)."""
    src = Path(rec["video"])
    out = src.parents[1] / f"fps{fps}" / "videos" / src.name
    if not out.is_file():
        import av  # noqa: PLC0415  (only this option needs it)

        out.parent.mkdir(parents=True, exist_ok=True)
        tmp = out.with_suffix(".part.mov")
        with av.open(str(src)) as inp, av.open(str(tmp), "w") as dst:
            every = max(1, round(float(inp.streams.video[0].average_rate) / fps))
            st = dst.add_stream("libx264", rate=fps)
            first = True
            for i, fr in enumerate(inp.decode(video=0)):
                if first:
                    st.width, st.height, st.pix_fmt, st.gop_size = fr.width, fr.height, "yuv420p", gop
                    first = False
                if i % every == 0:
                    img = av.VideoFrame.from_ndarray(fr.to_ndarray(format="yuv420p"), format="yuv420p")
                    dst.mux(st.encode(img))
            dst.mux(st.encode())
        tmp.replace(out)
    return {**rec, "video": str(out)}


def ego_lane_bounds(synth: dict) -> str:
    """``"curb"`` when the ego starts in an outer lane of its road without edge lines (one side is the
    curb, not paint), else ``"paint"``."""
    if synth["config"].get("edge_lines", True):
        return "paint"
    road = synth["world"]["roads"][0]
    lw, n_fwd, two_way = road["lane_width"], road["lanes_forward"], road["two_way"]
    right_edge = -n_fwd * lw if two_way else -n_fwd * lw / 2.0
    k = int((synth["drive"]["lane_offset_start"] - right_edge) // lw)  # 0: the rightmost lane
    return "curb" if k <= 0 or (not two_way and k >= n_fwd - 1) else "paint"


def decode_seconds(video: str) -> tuple[float, float]:
    """(wall, CPU) seconds to read every frame with VideoReader (OpenCV, its own threads)."""
    t, c = time.perf_counter(), time.process_time()
    with VideoReader(video) as r:
        for _ in r.iter_frames():
            pass
    return time.perf_counter() - t, time.process_time() - c


def true_lane_width(synth_json: dict) -> float:
    for road in synth_json["world"]["roads"]:
        if road["name"] == "spine":
            return float(road["lane_width"])
    return float("nan")


def parse_args(argv=None) -> argparse.Namespace:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0], formatter_class=argparse.RawDescriptionHelpFormatter)
    add_synth_options(ap, size="640x360", duration=20.0, seed=0, clips=12)
    ap.add_argument("--repeat", type=int, default=3, help="timing runs per clip; the best counts (default 3)")
    add_cache_and_json(ap)
    ap.add_argument("--dataset", type=Path, metavar="DIR",
                    help="instead: the calibrations a built dataset holds (DIR/clips/<id>/calibration.json) against the "
                         "synthetic truth of its clips (--truth; default DIR/../source/truth, as scripts/make_synth_dataset.py lays out)")
    ap.add_argument("--truth", type=Path, metavar="DIR", help="with --dataset: folder of <clip id>/camera.json")
    ap.add_argument("--no-edge-lines", action="store_true",
                    help="clips without painted edge lines (bddmap synth --no-edge-lines): an outer ego lane is "
                         "bounded by one painted line and the curb")
    ap.add_argument("--fps", type=int, choices=(5, 10, 15), default=None,
                    help="calibrate each clip's copy at this frame rate (every 3rd frame for 10 fps, a key frame every "
                         "12 frames: the short 10 fps clips of other dashcams)")
    ap.add_argument("--focal-truth", metavar="PX,PX,..",
                    help="instead: render every clip with these focal lengths (px at 1280 width; synth focal_px) and "
                         "report --focal auto's estimate, with the lane-width prior and with the true --height")
    return ap.parse_args(argv)


def focal_clip(cache: Path, k: int, focal_1280: float, args) -> dict:
    """Clip ``k`` rendered at ``focal_1280`` (px at 1280 width), calibrated with ``--focal auto``: with the
    lane-width prior, and with the true camera height (what the focal estimate can be at best)."""
    seed, scenario = args.seed + k, SCENARIOS[k % len(SCENARIOS)]
    W = args.size[0]
    rec = cached_clip(cache, seed, scenario, args, focal_px=focal_1280 * W / 1280.0)
    clip = ClipDir(Path(rec["video"]).parents[1] / "clips" / rec["clip_id"])
    ing = ingest(rec["video"], info=rec["info"], clip_dir=clip.root)
    cam = json.loads(Path(rec["camera"]).read_text())
    row = {"seed": seed, "scenario": scenario, "focal_true": focal_1280, "lane_width_true":
           true_lane_width(json.loads(Path(rec["synth"]).read_text()))}
    try:
        traj = run_trajectory(ing.clip).trajectory
    except RejectedClip as r:
        return {**row, "status": f"trajectory rejected ({r.reason})"}
    m = ing.manifest
    for name, cfg in (("prior", CalibrationConfig(focal_auto=True)),
                      ("height", CalibrationConfig(focal_auto=True, height=float(cam["camera_height"])))):
        try:
            cal = calibrate(rec["video"], (m["width"], m["height"]), traj, cfg, frame_count=m["frame_count"], fps=m["fps"])
        except RejectedClip as r:
            row[name] = {"status": f"rejected ({r.reason})"}
            continue
        fa = cal.method.get("focal_auto") or {}
        row[name] = {"status": "ok" if fa.get("estimated") else fa.get("why"), "focal_1280": round(cal.focal * 1280.0 / W, 1),
                     "err_pct": round(100.0 * (cal.focal / cam["focal"] - 1.0), 2), "rounds": len(fa.get("rounds", []))}
    return row


def focal_bench(cache: Path, args) -> dict:
    """``--focal-truth``: per clip and focal length the estimates; the summary (returned)."""
    truths = [float(x) for x in args.focal_truth.split(",") if x.strip()]
    print(f"{'seed':>4} {'scenario':<12} {'f true':>6} {'lane m':>6} | {'prior: f':>8} {'err%':>6} | {'height: f':>9} {'err%':>6}")
    rows = []
    for f in truths:
        for k in range(args.clips):
            r = focal_clip(cache, k, f, args)
            rows.append(r)
            cells = []
            for name in ("prior", "height"):
                b = r.get(name) or {"status": r.get("status")}
                cells.append(f"{b['focal_1280']:>8.1f} {b['err_pct']:>+6.1f}" if b.get("status") == "ok" else f"{b['status']!s:>15}")
            print(f"{r['seed']:>4} {r['scenario']:<12} {f:>6.0f} {r['lane_width_true']:>6.2f} | {cells[0]} | {cells[1]}", flush=True)
    out = {"focal_truth": truths, "rows": rows}
    for name in ("prior", "height"):
        errs = [abs(r[name]["err_pct"]) for r in rows if (r.get(name) or {}).get("status") == "ok"]
        out[name] = {"estimated": len(errs), "of": len(rows),
                     "median_abs_err_pct": round(float(np.median(errs)), 2) if errs else None,
                     "within_5pct": sum(e <= 5.0 for e in errs)}
        print(f"--focal auto, {'lane-width prior' if name == 'prior' else 'true --height'}: estimated on "
              f"{len(errs)} of {len(rows)} clip runs, |error| median {out[name]['median_abs_err_pct']} %, within 5 % on "
              f"{out[name]['within_5pct']} (target: 5 % median)")
    return out


def time_calibration(video: str, kw: dict, repeat: int, warm_up: bool):
    """The best of ``repeat`` decode and calibration runs: (timings, calibration or None, RejectedClip or None)."""
    if warm_up:  # warm up imports and caches once
        try:
            calibrate(video, **kw)
        except RejectedClip:
            pass
        decode_seconds(video)
    t_cal, t_dec, c_cal, c_dec, t_scale, cal, rej = [], [], [], [], [], None, None
    for _ in range(max(1, repeat)):
        w, c = decode_seconds(video)
        t_dec.append(w)
        c_dec.append(c)
        t, c = time.perf_counter(), time.process_time()
        cal = rej = None
        try:
            cal = calibrate(video, **kw)
        except RejectedClip as r:
            rej = r
        t_cal.append(time.perf_counter() - t)
        c_cal.append(time.process_time() - c)
        # the scale check's own wall time (calibration step 9, recorded by the stage; 0 where it did not run)
        rec = ((cal.quality or {}).get("gps_to_visual_speed") or {}) if cal is not None else {}
        t_scale.append(float(rec.get("seconds") or 0.0))
    core = [a - b for a, b in zip(t_cal, t_scale)]
    timings = dict(t_cal=min(t_cal), t_dec=min(t_dec), ratio=min(t_cal) / min(t_dec),
                   t_core=min(core), core_ratio=min(core) / min(t_dec), t_scale=min(t_scale), scale_ratio=min(t_scale) / min(t_dec),
                   cpu_cal=min(c_cal), cpu_dec=min(c_dec), cpu_ratio=min(c_cal) / min(c_dec))
    return timings, cal, rej


def calibration_errors(cal, row: dict) -> dict:
    """The estimate of a calibrated clip and its errors against the truth in ``row``."""
    h_prior = prior_height(cal.camera_height, cal.residuals["lane_width_m"], 3.6)
    h_scaled = h_prior * row["lane_width_true"] / 3.6
    mh = cal.method.get("motion_height") or {}
    return dict(
        status="ok", yaw_est=cal.yaw_deg, pitch_est=cal.pitch_deg, h_est=cal.camera_height,
        yaw_err=cal.yaw_deg - row["yaw_true"], pitch_err=cal.pitch_deg - row["pitch_true"],
        h_source=cal.method["height_source"], motion_why=mh.get("why"), motion_s=mh.get("seconds"),
        h_err_pct=100.0 * (cal.camera_height / row["h_true"] - 1.0),
        h_prior_err_pct=100.0 * (h_prior / row["h_true"] - 1.0),
        h_err36_pct=100.0 * (h_scaled / row["h_true"] - 1.0),
        key_frames=cal.spread["n_key_frames"], inliers=cal.spread["n_inliers"],
        spread_yaw=cal.spread["yaw_deg"], spread_pitch=cal.spread["pitch_deg"],
        decoded=cal.method["frames_decoded"],
    )


def bench_clip(cache: Path, k: int, args) -> dict:
    """Clip ``k``: generated (or from the cache), ingested, its trajectory, then its calibration timed."""
    seed = args.seed + k
    scenario = SCENARIOS[k % len(SCENARIOS)]
    t0 = time.perf_counter()
    rec = make_clip(cache, seed, scenario, args)
    t_gen = time.perf_counter() - t0
    clip = ClipDir(Path(rec["video"]).parents[1] / "clips" / rec["clip_id"])
    ing = ingest(rec["video"], info=rec["info"], clip_dir=clip.root)
    cam = json.loads(Path(rec["camera"]).read_text())
    synth = json.loads(Path(rec["synth"]).read_text())
    row = {
        "seed": seed, "scenario": scenario, "clip_id": rec["clip_id"],
        "yaw_true": cam["yaw_deg"], "pitch_true": cam["pitch_deg"], "h_true": cam["camera_height"],
        "lane_width_true": true_lane_width(synth), "generate_s": round(t_gen, 2), "ego_lane": ego_lane_bounds(synth),
    }
    try:
        traj = run_trajectory(ing.clip).trajectory
    except RejectedClip as r:
        row.update(status=f"trajectory rejected ({r.reason})")
        return row
    m = ing.manifest
    kw = dict(image_size=(m["width"], m["height"]), trajectory=traj, config=CalibrationConfig(),
              rotation=m["rotation"], frame_count=m["frame_count"], fps=m["fps"])
    timings, cal, rej = time_calibration(rec["video"], kw, args.repeat, warm_up=k == 0)
    row.update(timings)
    if rej is not None:
        row.update(status=f"rejected ({rej.reason})", message=rej.message)
    else:
        row.update(calibration_errors(cal, row), frames=m["frame_count"])
    return row


def main(argv=None) -> int:
    args = parse_args(argv)
    print_load("bench_calibration")
    if args.dataset is not None:
        return dataset_errors(args.dataset, args.truth or args.dataset.resolve().parent / "source" / "truth")

    if args.fps and (args.focal_truth or args.dataset is not None):
        print("bench_calibration: --fps goes with the default clips only (not --focal-truth or --dataset)", file=sys.stderr)
        return 2
    if args.focal_truth:
        with clip_cache(args.cache, "bench_calibration_") as cache:
            res = focal_bench(cache, args)
        if args.json:
            args.json.write_text(json.dumps(res, indent=1))
        return 0
    rows = []
    t_all = time.perf_counter()
    with clip_cache(args.cache, "bench_calibration_") as cache:
        for k in range(args.clips):
            row = bench_clip(cache, k, args)
            rows.append(row)
            # the table's header comes with the first clip that got as far as its calibration
            print_row(row, header=(k == 0 and "t_cal" in row))
    summary = summarise(rows)
    summary["wall_s"] = round(time.perf_counter() - t_all, 1)
    print_summary(summary)
    if args.json:
        args.json.write_text(json.dumps({"rows": rows, "summary": summary, "size": list(args.size), "duration": args.duration}, indent=1))
    return 0


def prior_height(camera_height: float, lane_width_m: float, prior: float) -> float:
    """The height the lane-width prior alone gives: prior / BEV lane width at height 1, that width
    being the measured lane width over the calibration's height."""
    return prior * camera_height / lane_width_m


def dataset_errors(dataset: Path, truth: Path) -> int:
    """Print the camera errors of a built dataset's accepted clips, by height source."""
    rows = []
    for cal_path in sorted((dataset / "clips").glob("*/calibration.json")):
        cam_path = truth / cal_path.parent.name / "camera.json"
        if not cam_path.is_file():
            continue
        cal, cam = json.loads(cal_path.read_text()), json.loads(cam_path.read_text())
        rows.append({"source": cal["method"]["height_source"],
                     "h": 100.0 * abs(cal["camera_height"] / cam["camera_height"] - 1.0),
                     "h_prior": (100.0 * abs(prior_height(cal["camera_height"], cal["residuals"]["lane_width_m"],
                                                          cal["method"]["lane_width"]) / cam["camera_height"] - 1.0)
                                 if cal["method"].get("lane_width") else None),
                     "yaw": abs(cal["yaw_deg"] - cam["yaw_deg"]), "pitch": abs(cal["pitch_deg"] - cam["pitch_deg"])})
    if not rows:
        print(f"{dataset}: no calibrated clip with a truth in {truth}", file=sys.stderr)
        return 1
    def line(name, vals, unit):
        a = np.asarray(vals)
        return f"{name:<38} median {np.median(a):.3f} {unit}, p90 {np.percentile(a, 90):.3f} {unit}, max {a.max():.3f} {unit}"
    print(f"{dataset}: {len(rows)} calibrated clips, camera height from: "
          + ", ".join(f"{src} {sum(r['source'] == src for r in rows)}" for src in sorted({r["source"] for r in rows})))
    print(line("yaw |err|", [r["yaw"] for r in rows], "deg"))
    print(line("pitch |err|", [r["pitch"] for r in rows], "deg"))
    print(line("height |err|, all clips", [r["h"] for r in rows], "%"))
    for src in sorted({r["source"] for r in rows}):
        print(line(f"height |err|, from {src}", [r["h"] for r in rows if r["source"] == src], "%"))
    prior = [r["h_prior"] for r in rows if r["h_prior"] is not None]
    if prior:
        print(line("height |err|, lane-width prior alone", prior, "%"))
    return 0


HEADER = (f"{'seed':>4} {'scenario':<12} {'yaw true':>8} {'est':>7} {'err':>6} | {'pitch true':>10} {'est':>6} {'err':>6} | "
          f"{'h true':>6} {'est':>5} {'src':>3} {'err%':>6} {'prior%':>6} {'@3.6':>5} | {'kf':>5} {'spread':>11} | {'cal s':>6} {'scale':>5} {'dec s':>6} {'ratio':>5} {'w/o':>5} {'cpu':>5}")


def print_row(r: dict, header: bool = False) -> None:
    if header:
        print(HEADER)
        print("-" * len(HEADER))
    if r.get("status") != "ok":
        print(f"{r['seed']:>4} {r['scenario']:<12} {r['yaw_true']:>8.2f} {'-':>7} {'-':>6} | {r['pitch_true']:>10.2f} {'-':>6} {'-':>6} | "
              f"{r['h_true']:>6.2f} {'-':>5} {'-':>3} {'-':>6} {'-':>6} {'-':>5} | {r.get('status')}"
              + (f"  cal {r['t_cal']:.3f} s / dec {r['t_dec']:.3f} s" if "t_cal" in r else "")
              + ("  (curb)" if r.get("ego_lane") == "curb" else ""))
        return
    print(f"{r['seed']:>4} {r['scenario']:<12} {r['yaw_true']:>8.2f} {r['yaw_est']:>7.2f} {r['yaw_err']:>+6.2f} | "
          f"{r['pitch_true']:>10.2f} {r['pitch_est']:>6.2f} {r['pitch_err']:>+6.2f} | {r['h_true']:>6.2f} {r['h_est']:>5.2f} "
          f"{r['h_source'][0]:>3} {r['h_err_pct']:>+6.1f} {r['h_prior_err_pct']:>+6.1f} {r['h_err36_pct']:>+5.1f} | {r['inliers']:>2}/{r['key_frames']:<2} "
          f"{r['spread_yaw']:>5.2f}/{r['spread_pitch']:<5.2f} | {r['t_cal']:>6.3f} {r['t_scale']:>5.2f} {r['t_dec']:>6.3f} {r['ratio']:>5.2f} {r['core_ratio']:>5.2f} {r['cpu_ratio']:>5.2f}"
          + ("  (curb)" if r.get("ego_lane") == "curb" else ""), flush=True)


def summarise(rows: list[dict]) -> dict:
    ok = [r for r in rows if r.get("status") == "ok"]
    out = {"clips": len(rows), "calibrated": len(ok), "rejected": [f"seed {r['seed']}: {r.get('status')}" for r in rows if r.get("status") != "ok"]}
    curb = [r for r in rows if r.get("ego_lane") == "curb"]
    if curb:
        out["curb_ego_lane"] = f"{sum(r.get('status') == 'ok' for r in curb)} of {len(curb)} calibrated"
    if not ok:
        return out
    def stats(key):
        a = np.abs([r[key] for r in ok])
        return {"median": round(float(np.median(a)), 4), "p90": round(float(np.percentile(a, 90)), 4), "max": round(float(a.max()), 4)}
    out["yaw_abs_err_deg"] = stats("yaw_err")
    out["pitch_abs_err_deg"] = stats("pitch_err")
    out["height_abs_err_pct"] = stats("h_err_pct")
    motion = [r for r in ok if r["h_source"] == "motion"]
    out["height_from_motion"] = f"{len(motion)} of {len(ok)}"
    if motion:
        a = np.abs([r["h_err_pct"] for r in motion])
        out["height_abs_err_pct_motion"] = {"median": round(float(np.median(a)), 4), "p90": round(float(np.percentile(a, 90)), 4), "max": round(float(a.max()), 4)}
    out["height_abs_err_pct_prior_3.6"] = stats("h_prior_err_pct")
    out["height_abs_err_pct_true_width_3.6"] = stats("h_err36_pct")
    secs = [r["motion_s"] for r in ok if r.get("motion_s") is not None]
    if secs:
        out["motion_height_s"] = {"median": round(float(np.median(secs)), 4), "max": round(float(np.max(secs)), 4)}
    for key, name in (("ratio", "time_ratio"), ("core_ratio", "core_time_ratio"), ("scale_ratio", "scale_check_time_ratio")):
        ratios = np.array([r[key] for r in rows if key in r])
        out[name] = {"median": round(float(np.median(ratios)), 4), "max": round(float(ratios.max()), 4)}
    scale_s = [r["t_scale"] for r in rows if r.get("t_scale")]
    if scale_s:
        out["scale_check_s"] = {"median": round(float(np.median(scale_s)), 4), "max": round(float(np.max(scale_s)), 4)}
    cpu = np.array([r["cpu_ratio"] for r in rows if "cpu_ratio" in r])
    out["cpu_time_ratio"] = {"median": round(float(np.median(cpu)), 4), "max": round(float(cpu.max()), 4)}
    out["targets"] = TARGETS
    out["pass"] = {
        "yaw": out["yaw_abs_err_deg"]["median"] <= TARGETS["median_deg"] and out["yaw_abs_err_deg"]["p90"] <= TARGETS["p90_deg"],
        "pitch": out["pitch_abs_err_deg"]["median"] <= TARGETS["median_deg"] and out["pitch_abs_err_deg"]["p90"] <= TARGETS["p90_deg"],
        "height": out["height_abs_err_pct_true_width_3.6"]["max"] <= TARGETS["height_pct"]
        and out.get("height_abs_err_pct_motion", {"max": 0.0})["max"] <= TARGETS["height_pct"],
        "time": out["core_time_ratio"]["max"] <= TARGETS["time_ratio"],
    }
    return out


def print_summary(s: dict) -> None:
    print()
    print(f"clips {s['clips']}, calibrated {s['calibrated']}" + (f", not calibrated: {'; '.join(s['rejected'])}" if s["rejected"] else ""))
    if "curb_ego_lane" in s:
        print(f"{'ego lane: one line and the curb':<32} {s['curb_ego_lane']}")
    if "yaw_abs_err_deg" not in s:
        return
    print(f"{'height from motion':<32} {s['height_from_motion']} clips"
          + (f" (median {s['motion_height_s']['median']:.3f} s, max {s['motion_height_s']['max']:.3f} s)" if "motion_height_s" in s else ""))
    for name, key, unit in (("yaw |err|", "yaw_abs_err_deg", "deg"), ("pitch |err|", "pitch_abs_err_deg", "deg"),
                            ("height |err| (the stage's)", "height_abs_err_pct", "%"),
                            ("height |err| (those from motion)", "height_abs_err_pct_motion", "%"),
                            ("height |err| (3.6 m prior)", "height_abs_err_pct_prior_3.6", "%"),
                            ("height |err| (true width 3.6 m)", "height_abs_err_pct_true_width_3.6", "%")):
        if key not in s:
            continue
        v = s[key]
        print(f"{name:<32} median {v['median']:.3f} {unit}, p90 {v['p90']:.3f} {unit}, max {v['max']:.3f} {unit}")
    t = s["time_ratio"]
    print(f"{'calibration / decode wall time':<32} median {t['median']:.3f}, max {t['max']:.3f}")
    t = s["core_time_ratio"]
    print(f"{'  without the scale check':<32} median {t['median']:.3f}, max {t['max']:.3f}")
    t = s["scale_check_time_ratio"]
    print(f"{'  the scale check alone':<32} median {t['median']:.3f}, max {t['max']:.3f}"
          + (f" ({s['scale_check_s']['median']:.2f} s per clip, max {s['scale_check_s']['max']:.2f} s)" if "scale_check_s" in s else ""))
    t = s["cpu_time_ratio"]
    print(f"{'calibration / decode CPU time':<32} median {t['median']:.3f}, max {t['max']:.3f}")
    print("targets: " + ", ".join(f"{k} {'PASS' if v else 'FAIL'}" for k, v in s["pass"].items())
          + f"  (median <= {TARGETS['median_deg']} deg, p90 <= {TARGETS['p90_deg']} deg, height <= {TARGETS['height_pct']} %, "
          f"ratio without the scale check <= {TARGETS['time_ratio']})")
    print(f"wall time {s.get('wall_s')} s")


if __name__ == "__main__":
    sys.exit(main())
