#!/usr/bin/env python
"""Accuracy and speed of the elements stage (pre-annotations) on synthetic clips.

For each clip (default: 6 clips of 20 s at 640x360, scenarios straight / curve /
intersection / mixed, different seeds):

  (a) TRUE poses: a clip folder whose trajectory.json / calibration.json are the
      synthetic truth (``bddmap.elements.evaluate.truth_clip_folder``), then the pixelmap
      and elements stages;
  (b) ESTIMATED poses: ``bddmap build-pixelmap`` as a user runs it (ingest ->
      trajectory -> calibration -> pixelmap -> elements; the clip may be rejected).

The reviewer's ruler (``bddmap.elements.ruler``, the numbers that say how much a reviewer
must edit): per class, Chamfer AP, recall of the truth's length within 0.3 m, false length
per 100 m and the edit ratio, against the truth *as drawn on each clip's own pixel map*
(estimated poses: the real use; true poses beside it), on the tuning seeds (``--seed``,
``--clips``) and on held-out seeds never tuned on (``--held-out-seed``, ``--held-out``).
``--real`` makes every clip with the conditions of real footage (``real_footage``: a light paved
shoulder 1.5-2.5 m wide, worn and faded paint, two cars parked over the right curb, a GPS speed
bias of +-5 %; shadows as always), in clip folders of their own; ``--real wear,parked`` only some;
``--real curb`` (only by name) an urban street: no edge lines, the outer lanes end at the curb.
``--json OUT`` writes ``{"estimated": {class: {"ap", "recall_0.3m", "false_per_100m",
"edit_ratio"}}, "true": {...}}`` for the held-out clips (the tuning clips under "tuning",
the world-frame tables below under "world_frame").

World-frame metric (diagnostic): Chamfer-distance AP at 0.5 / 1.0 / 1.5 m (``bddmap.metrics.vector``, MapTR's
protocol: 100 points per line, greedy matching in descending confidence, area under
the precision-recall curve, detections pooled over the clips) for divider and
boundary.  Unlike MapTR (an ego-centric 60 x 30 m window per frame) this evaluates
the whole clip's map in the world frame: the true map is clipped to the area the
true-pose pixel map shows (``pixelmap_source.png`` written), the same area for
both modes; every piece of a true line inside it is one instance (pieces under
2 m dropped).  With estimated poses the whole map is offset by the GPS error (a few
metres), so AP at 0.5 m is expected to be low.  ``distance`` "polyline" (default:
point-to-line) and "points" (MapTR exactly: point-to-sampled-point) are both shown.

    .venv/bin/python scripts/bench_elements.py [--clips 6] [--duration 20] [--size 640x360]
        [--seed 1] [--held-out 6] [--held-out-seed 101] [--workdir DIR] [--json OUT.json] [--real [LIST]]
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import shapely

from bddmap.core.annotation import CLASSES, Annotation, Element, load_annotation
from bddmap.core.clipdir import ClipDir
from bddmap.elements import stage as elements
from bddmap.elements.evaluate import seen_area, truth_clip_folder, truth_in_area
from bddmap.elements.ruler import measure_clip, pool
from bddmap.metrics.vector import chamfer_ap, chamfer_ap_scenes
from bddmap.pipeline import process_clip
from bddmap.pixelmap import stage as pixelmap
from bddmap.synth import SCENARIOS, SynthConfig, generate, is_current
from bddmap.synth.options import add_synth_options, size_text, synth_config
from benchlib import print_load  # noqa: E402  (scripts/benchlib.py)


def make_clip(root: Path, config: SynthConfig) -> str:
    """The clip under ``root`` (generated with ``config`` when there is none, or when the one there
    was encoded otherwise than ``generate`` encodes today); returns its id."""
    if (root / "videos").is_dir() and any((root / "videos").glob("*.mov")):
        cid = next((root / "videos").glob("*.mov")).stem
        if is_current(root / "truth" / cid / "synth.json"):
            return cid
        return generate(root, config, overwrite=True).clip_id
    return generate(root, config).clip_id


def run_clip(root: Path, cid: str, force: bool, redo_elements: bool = False) -> dict:
    out = {"clip_id": cid, "root": str(root)}
    # (a) true poses
    tclip = truth_clip_folder(root, cid, root / "truth_clips" / cid, force=force)
    t0 = time.perf_counter()
    pm = pixelmap.run_stage(tclip, force=force)
    el = elements.run_stage(tclip, force=force or redo_elements)
    t2 = time.perf_counter()
    out["true"] = {"pixelmap_s": tclip.load_json("reports/pixelmap.json").get("seconds"),
                   "elements_s": el.report.get("seconds"), "skipped": [pm.skipped, el.skipped],
                   "wall_s": round(t2 - t0, 3), "report": el.report}
    area = seen_area(tclip)
    truth = truth_in_area(load_annotation(root / "truth" / cid / "map.json"), area)
    out["truth"] = truth
    out["pred_true"] = el.annotation
    # (b) estimated poses: the user's command
    r = process_clip(root / "videos" / f"{cid}.mov", info=root / "info" / f"{cid}.json",
                     clip_dir=root / "clips" / cid, force=force)
    out["estimated"] = {"status": r.status, "reason": r.reason, "stages": r.stages}
    clip = ClipDir(root / "clips" / cid)
    if r.status == "accepted" and redo_elements and not force:
        elements.run_stage(clip, force=True)
    out["ruler_true"] = measure_clip(tclip, root / "truth" / cid)
    if r.status == "accepted" and clip.exists("elements"):
        out["ruler_est"] = measure_clip(clip, root / "truth" / cid)
        out["pred_est"] = load_annotation(clip.path("elements"))
        out["pred_est_aligned"], out["estimated"]["pose_error"] = aligned(clip, tclip, out["pred_est"])
        cal, true_h = clip.load_calibration(), float(tclip.load_calibration().camera_height)
        prior = (cal.quality.get("height") or {}).get("prior_height")  # where the scale check gave it
        out["estimated"]["height"] = {"error_pct": round(100.0 * (cal.camera_height / true_h - 1.0), 2),
                                      "source": cal.method.get("height_source"),
                                      "prior_error_pct": None if prior is None else round(100.0 * (prior / true_h - 1.0), 2)}
        rep = {k: clip.load_json(f"reports/{k}.json").get("seconds") for k in ("pixelmap", "elements")}
        out["estimated"].update({"pixelmap_s": rep["pixelmap"], "elements_s": rep["elements"]})
    return out


def aligned(clip, tclip, ann):
    """Diagnostic: the estimated-pose elements moved by the rigid 2-D transform that best
    fits the estimated trajectory onto the true one (what one drag of the whole map by a
    reviewer would fix), and the trajectory's position error before / after it."""
    est = clip.load_json("trajectory")["frames"]
    tru = tclip.load_json("trajectory")["frames"]
    A = np.c_[est["x"], est["y"]]
    B = np.c_[tru["x"], tru["y"]]
    ca, cb = A.mean(axis=0), B.mean(axis=0)
    U, _, Vt = np.linalg.svd((A - ca).T @ (B - cb))
    R = (U @ Vt).T
    if np.linalg.det(R) < 0:
        Vt[-1] *= -1
        R = (U @ Vt).T
    t = cb - R @ ca
    err0 = np.hypot(*(A - B).T)
    err1 = np.hypot(*((A @ R.T + t) - B).T)
    f = lambda xy: xy @ R.T + t  # noqa: E731
    els = tuple(Element(e.id, e.cls, shapely.transform(e.geometry, f), e.attributes, e.confidence) for e in ann.elements)
    return Annotation(ann.clip_id, ann.geo_origin, els, ann.source), {
        "median_m": round(float(np.median(err0)), 3), "max_m": round(float(err0.max()), 3),
        "median_after_rigid_fit_m": round(float(np.median(err1)), 3),
        "rotation_deg": round(float(np.degrees(np.arctan2(R[1, 0], R[0, 0]))), 3)}


def fmt_table(name: str, res: dict) -> str:
    lines = [f"{name}: {res['distance']} distance, {res['n_points']} points"]
    lines.append("  class      AP@0.5  AP@1.0  AP@1.5  mean   truth  pred")
    for c, ap in res["ap"].items():
        vals = [ap[k] for k in ("0.5", "1", "1.5")]
        f = ["  n/a " if v is None else f"{v:6.3f}" for v in vals]
        m = res["map"][c]
        lines.append(f"  {c:<10} {f[0]}  {f[1]}  {f[2]}  {'n/a' if m is None else f'{m:.3f}'}  "
                     f"{res['counts'][c]['truth']:5d} {res['counts'][c]['pred']:5d}")
    return "\n".join(lines)


#: the synth conditions of real footage (``--real``), each a set of ``SynthConfig`` fields
REAL = {"shoulder": {"light_shoulder": True}, "wear": {"paint_wear": 0.6}, "parked": {"parked": 2}, "bias": {},
        "curb": {"edge_lines": False}}
#: what ``--real`` (all) means; ``curb`` (no edge lines: the outer lanes end at the curb, an urban
#: street) only when named (with ``shoulder`` its light shoulder starts right at the lanes)
REAL_ALL = ("shoulder", "wear", "parked", "bias")


def real_footage(seed: int, which: str = "all") -> dict:
    """The synth conditions of real footage (``--real [LIST]``): a light paved shoulder
    (``shoulder``), worn and faded paint (``wear``), two cars parked over the right curb
    (``parked``), a GPS speed bias of +5 % on even seeds and -5 % on odd ones (``bias``); the
    default shadows across the road are always there.  ``which``: ``all`` (those four) or a comma
    list, which may also name ``curb`` (no edge lines: the lanes end at the curb)."""
    names = list(REAL_ALL) if which == "all" else which.split(",")
    fields = {}
    for n in names:
        fields.update(REAL[n])
    if "bias" in names:
        fields["gps_speed_bias"] = 0.05 if seed % 2 == 0 else -0.05
    return fields


def run_clips(args, work: Path, first_seed: int, n: int, group: str) -> list[dict]:
    """Every clip generated (or reused), through both modes, its maps scored as it finishes."""
    scen = args.scenarios.split(",")
    runs = []
    for k in range(n):
        seed, sc = first_seed + k, scen[k % len(scen)]
        root = work / (f"{sc}-{seed}" + ("" if not args.real else "-real" if args.real == "all" else f"-{args.real}"))
        t = time.perf_counter()
        cid = make_clip(root, synth_config(args, seed, sc, **(real_footage(seed, args.real) if args.real else {})))
        r = run_clip(root, cid, args.force, args.redo_elements)
        r["scenario"], r["seed"], r["group"] = sc, seed, group
        runs.append(r)
        per = chamfer_ap(r["pred_true"].elements, r["truth"].elements)
        est = chamfer_ap(r["pred_est"].elements, r["truth"].elements) if "pred_est" in r else None
        print(f"[{group} {k + 1}/{n}] {sc:<12} seed {seed:<3} {cid}  true-pose mAP div {per['map']['divider'] or 0:.3f} "
              f"bnd {per['map']['boundary'] or 0:.3f}  | estimated: {r['estimated']['status']}"
              + (f" div {est['map']['divider'] or 0:.3f} bnd {est['map']['boundary'] or 0:.3f}" if est else
                 f" ({r['estimated']['reason']})")
              + f"  [{time.perf_counter() - t:.0f} s]", flush=True)
    return runs


def score(runs: list[dict], config: dict) -> dict:
    """AP over the clips pooled (both distances, both modes) and per clip."""
    results = {"config": config, "clips": [], "true": {}, "estimated": {}}
    for dist in ("polyline", "points"):
        results["true"][dist] = chamfer_ap_scenes([(r["pred_true"].elements, r["truth"].elements) for r in runs],
                                                  distance=dist)
        est = [(r["pred_est"].elements, r["truth"].elements) for r in runs if "pred_est" in r]
        results["estimated"][dist] = chamfer_ap_scenes(est, distance=dist) if est else None
        est_al = [(r["pred_est_aligned"].elements, r["truth"].elements) for r in runs if "pred_est" in r]
        results.setdefault("estimated_rigidly_aligned", {})[dist] = chamfer_ap_scenes(est_al, distance=dist) if est_al else None
    for r in runs:
        results["clips"].append({
            "scenario": r["scenario"], "seed": r["seed"], "clip_id": r["clip_id"],
            "true": {**{k: v for k, v in r["true"].items() if k != "report"},
                     "ap": chamfer_ap(r["pred_true"].elements, r["truth"].elements)["map"],
                     "counts": r["true"]["report"].get("counts")},
            "estimated": {**r["estimated"],
                          "ap": chamfer_ap(r["pred_est"].elements, r["truth"].elements)["map"] if "pred_est" in r else None,
                          "ap_rigidly_aligned": (chamfer_ap(r["pred_est_aligned"].elements, r["truth"].elements)["map"]
                                                 if "pred_est" in r else None)},
        })
    return results


def ruler(runs: list[dict]) -> dict:
    """The reviewer's ruler pooled over ``runs``: estimated poses (accepted clips) and true poses."""
    return {"estimated": pool([r["ruler_est"] for r in runs if "ruler_est" in r]),
            "true": pool([r["ruler_true"] for r in runs]),
            "clips": len(runs), "accepted": sum("ruler_est" in r for r in runs)}


def fmt_ruler(name: str, res: dict) -> str:
    lines = [f"{name}: {res['accepted']} of {res['clips']} clips accepted (estimated rows)",
             "  poses      class          AP  recall@0.3m  false/100m  edit ratio"]
    for mode in ("estimated", "true"):
        for c in CLASSES:
            r = res[mode][c]
            f = lambda v, w=6: "   n/a" if v is None else f"{v:{w}.3f}"  # noqa: E731
            lines.append(f"  {mode:<10} {c:<12} {f(r['ap'])}  {f(r['recall_0.3m'], 11)}  "
                         f"{f(r['false_per_100m'], 10)}  {f(r['edit_ratio'], 10)}")
    return "\n".join(lines)


def print_results(results: dict, runs: list[dict]) -> None:
    print(fmt_table("TRUE poses", results["true"]["polyline"]))
    print(fmt_table("TRUE poses", results["true"]["points"]))
    n_est = sum(1 for r in runs if "pred_est" in r)
    if results["estimated"]["polyline"]:
        print(f"ESTIMATED poses: {n_est} of {len(runs)} clips accepted by build-pixelmap")
        print(fmt_table("ESTIMATED poses", results["estimated"]["polyline"]))
        print(fmt_table("ESTIMATED poses", results["estimated"]["points"]))
        errs = [r["estimated"]["pose_error"] for r in runs if "pred_est" in r]
        print("  estimated trajectory vs truth: median position error per clip "
              + ", ".join(f"{e['median_m']:.1f}" for e in errs) + " m; after a rigid fit "
              + ", ".join(f"{e['median_after_rigid_fit_m']:.1f}" for e in errs) + " m")
        hs = [r["estimated"]["height"] for r in runs if "pred_est" in r]
        print("  camera height error per clip (its source; the lane-width prior's where the scale check gave it): "
              + ", ".join(f"{h['error_pct']:+.1f} % ({h['source']}"
                          + (f"; prior {h['prior_error_pct']:+.1f} %" if h.get("prior_error_pct") is not None else "") + ")"
                          for h in hs))
        print(fmt_table("ESTIMATED poses, map rigidly aligned to the truth (diagnostic)",
                        results["estimated_rigidly_aligned"]["polyline"]))
    else:
        print("ESTIMATED poses: no clip accepted by build-pixelmap")
    pm = [c["true"]["pixelmap_s"] for c in results["clips"] if c["true"]["pixelmap_s"]]
    es = [c["true"]["elements_s"] for c in results["clips"] if c["true"]["elements_s"]]
    if pm and es:
        print(f"speed (true-pose folders): elements {sum(es):.1f} s vs pixelmap {sum(pm):.1f} s "
              f"= {100 * sum(es) / sum(pm):.0f} % of the pixelmap stage")


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    add_synth_options(ap, size="640x360", duration=20.0, seed=1, clips=6)
    ap.add_argument("--scenarios", default=",".join(SCENARIOS), help="cycled over the clips")
    ap.add_argument("--held-out", type=int, default=6, metavar="N", help="clips on held-out seeds (default 6; 0: none)")
    ap.add_argument("--held-out-seed", type=int, default=101, metavar="N",
                    help="first held-out seed (default 101; the elements stage was tuned on seeds 1-6)")
    ap.add_argument("--workdir", type=Path, default=None, help="keep the clips here (default: a temp folder); reused")
    ap.add_argument("--force", action="store_true", help="redo every stage")
    ap.add_argument("--redo-elements", action="store_true", help="redo the elements stage only")
    ap.add_argument("--json", type=Path, default=None, help="write the results here")
    ap.add_argument("--real", nargs="?", const="all", default=None, metavar="LIST",
                    help="clips with the conditions of real footage (their own clip folders): all (default) or a "
                         "comma list of shoulder (light paved shoulders), wear (worn paint), parked (cars parked over "
                         "the curb), bias (GPS speed bias +-5 %%); all is those four; curb (no edge lines: the lanes end "
                         "at the curb) only by name")
    args = ap.parse_args()
    if args.real and args.real != "all" and not set(args.real.split(",")) <= set(REAL):
        ap.error(f"--real takes all or a comma list of {', '.join(REAL)}, got {args.real!r}")
    print_load("bench_elements")
    work = args.workdir or Path(tempfile.mkdtemp(prefix="bench_elements_"))
    work.mkdir(parents=True, exist_ok=True)
    tuning = run_clips(args, work, args.seed, args.clips, "tuning")
    held = run_clips(args, work, args.held_out_seed, args.held_out, "held-out")
    runs = tuning + held
    world = score(runs, vars(args) | {"size": size_text(args.size), "workdir": str(work),
                                      "json": str(args.json) if args.json else None})
    print()
    print(f"{len(runs)} clips of {args.duration:g} s at {size_text(args.size)}"
          + (f" with the conditions of real footage (--real {args.real})" if args.real else "") + f"; work folder {work}")
    print_results(world, runs)
    results = {**(ruler(held) if held else {"estimated": None, "true": None}),
               "tuning": ruler(tuning), "held_out_seeds": [r["seed"] for r in held],
               "tuning_seeds": [r["seed"] for r in tuning], "world_frame": world}
    print(fmt_ruler(f"REVIEWER'S RULER, tuning seeds {args.seed}-{args.seed + args.clips - 1}", results["tuning"]))
    if held:
        print(fmt_ruler(f"REVIEWER'S RULER, held-out seeds {args.held_out_seed}-{args.held_out_seed + args.held_out - 1}",
                        results))
    if args.json:
        args.json.write_text(json.dumps(results, indent=1, default=str))
    return 0


if __name__ == "__main__":
    sys.exit(main())
