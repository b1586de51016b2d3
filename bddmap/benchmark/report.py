"""The report of a benchmark run: ``results.md`` (tables 1-4, comparisons, configuration), the summary line
and the PNG figures, all made from the ``results.json`` dict."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from ..core.annotation import CLASSES
from .config import ABLATION_NAMES, REG, level_key, main_methods, method_label
from .figures import write_figures  # re-exported: the figures are drawn in .figures

__all__ = ["first_level", "grid_text", "results_markdown", "summary_line", "write_figures"]

#: fewer scenes than this: no bootstrap rows in results.md (an interval over 1-4 scenes says little)
MIN_BOOTSTRAP_SCENES = 5

_CLASS_TITLES = {"divider": "Divider", "ped_crossing": "Ped Crossing", "boundary": "Boundary"}


def _f(v) -> str:
    return "–" if v is None else f"{v:.1f}"


def _signed(v: float) -> str:
    return f"{v + 0.0:+.1f}".replace("-0.0", "+0.0")


def _row_cells(t: dict | None) -> list[str]:
    if t is None:
        return ["–"] * 4
    return [_f(t["classes"][c]["iou"]) for c in CLASSES] + [_f(t["all"])]


def grid_text(g) -> str:
    """A bev grid (``BevGrid`` or its JSON dict) in words: ``100 x 100 cells @ 0.3 m, x_min 0 m``."""
    d = g if isinstance(g, dict) else {"rows": g.rows, "cols": g.cols, "resolution": g.resolution, "x_min": g.x_min}
    return f"{d['rows']} x {d['cols']} cells @ {float(d['resolution']):g} m, x_min {float(d.get('x_min', 0.0)):g} m"


def _grid_lines(cfg: dict) -> list[str]:
    """The bev grid(s) of the run and their ground-truth raster (``config.bev_grids``)."""
    out = []
    for e in cfg.get("bev_grids") or []:
        st = e.get("raster_style") or {}
        rule = ("exact bands, the same width at every angle" if st.get("subpixel", False)
                else "HDMapNet's drawing, vertices snapped to cells")
        out.append(f"bev grid {grid_text(e['bev_grid'])}; ground truth lines {st.get('thickness')} cells thick "
                   f"(OpenCV's thickness), {rule}.")
    return out


def first_level(results) -> str:
    """The noise level of tables 1-3: 0 when given, else the smallest."""
    levels = results["config"]["noise_levels"]
    return level_key(0.0) if 0.0 in levels else level_key(min(levels))


def summary_line(results: dict, out_dir) -> str:
    lv = first_level(results)
    scene = results["results"]["scene"].get(lv, {})
    parts = [f"{method_label(m)} {_f(t['all'])}" for m, t in scene.items() if not m.startswith("nemo:")]
    note = "" if lv == "0" else f" (pose noise {lv})"
    return f"scene-level All mIoU{note}: {', '.join(parts)}; results in {out_dir}"


# --------------------------------------------------------------------------- results.md
def results_markdown(results: dict) -> str:
    """``results.md``: tables 1-4 at the first noise level (table 4 at all), the comparisons, the
    figures and the configuration."""
    lv = first_level(results)
    noise_note = "" if lv == "0" else f" (pose noise {lv}, the smallest level given)"
    L = _header_lines(results)
    L += _table1_lines(results, lv, noise_note)
    L += _table2_lines(results, lv, noise_note)
    L += _comparison_lines(results)
    L += _per_scene_lines(results, lv)
    L += _table3_lines(results, lv, noise_note)
    L += _table4_lines(results)
    if results.get("figures"):
        L += ["", "## Figures", ""] + [f"![{Path(f).stem}]({f})" for f in results["figures"]]
    L += _configuration_lines(results)
    return "\n".join(L) + "\n"


def _header_lines(results: dict) -> list[str]:
    cfg = results["config"]
    n_frames = sum(s["frames"] for s in results["per_scene"].values())
    return [f"# bddmap benchmark: {Path(cfg['dataset']).name}, split {cfg['split']}", "",
            f"{len(cfg['scene_ids'])} scenes, {n_frames} frames; frontend: {', '.join(cfg['frontends'])}; "
            f"bddmap {cfg['bddmap_version']}; {results['created_utc']}.", "",
            *[ln for g in _grid_lines(cfg) for ln in (g, "")],
            "mIoU (%) per class, intersection and union summed over the split (HDMapNet); All = mean of the "
            "three classes. Definitions: `data_spec/benchmark.md`.", ""]


def _table1_lines(results: dict, lv: str, noise_note: str) -> list[str]:
    """Table 1: per-timestamp ego BEV, against the single-frame row; that row by forward distance."""
    cfg, res = results["config"], results["results"]
    L = [f"## Table 1: per-timestamp ego BEV{noise_note}", "",
         "Each frame's map read back into its ego grid right after the frame is fused, within the "
         "frame's mask (the cells the frontend predicts).", "",
         "| | Temp | Divider | Ped Crossing | Boundary | All | Δ All |", "|---|---|---|---|---|---|---|"]
    front = res.get("frontend")
    fa = front["all"] if front else None
    L.append(f"| {method_label('frontend')} ({', '.join(cfg['frontends'])}) | | " + " | ".join(_row_cells(front)) + " | |")
    for m, t in res["ego"].get(lv, {}).items():
        if m.startswith("nemo:"):
            continue
        d = "" if (fa is None or t["all"] is None) else _signed(t["all"] - fa)
        L.append(f"| {method_label(m)} | ✓ | " + " | ".join(_row_cells(t)) + f" | {d} |")
    if res.get("frontend_by_range"):
        L += ["", "The single-frame row by forward distance (how far ahead of the car a cell is):", "",
              "| Distance | Divider | Ped Crossing | Boundary | All |", "|---|---|---|---|---|"]
        for band, t in res["frontend_by_range"].items():
            L.append(f"| {band} | " + " | ".join(_row_cells(t)) + " |")
    return L


def _table2_lines(results: dict, lv: str, noise_note: str) -> list[str]:
    L = ["", f"## Table 2: scene-level long-range maps{noise_note}", "",
         "All frames of a scene fused into one map, scored on the cells the frames observe.", "",
         "| | Divider | Ped Crossing | Boundary | All |\n|---|---|---|---|---|"]
    for m, t in results["results"]["scene"].get(lv, {}).items():
        if not m.startswith("nemo:"):
            L.append(f"| {method_label(m)} | " + " | ".join(_row_cells(t)) + " |")
    return L


def _class_rows(tables: list[dict | None]) -> list[str]:
    """A row per class and All, a column per table (``–`` where a table is missing)."""
    L = []
    for c in list(CLASSES) + ["all"]:
        name = "All" if c == "all" else _CLASS_TITLES[c]
        vals = ["–" if t is None else _f(t["all"] if c == "all" else t["classes"][c]["iou"]) for t in tables]
        L.append(f"| {name} | " + " | ".join(vals) + " |")
    return L


def _table3_lines(results: dict, lv: str, noise_note: str) -> list[str]:
    """Table 3: the ablations against the baseline and the full NeMO (none without ablations)."""
    sc = results["results"]["scene"].get(lv, {})
    abl = [m for m in sc if m.startswith("nemo:")]
    if not abl:
        return []
    base = "maxpool" if "maxpool" in sc else ("overwrite" if "overwrite" in sc else None)
    cols = ([base] if base else []) + (["nemo"] if "nemo" in sc else []) + abl
    L = ["", f"## Table 3: ablations (scene level){noise_note}", "",
         "| | " + " | ".join(("Baseline (" + method_label(c) + ")") if c == base else
                              ABLATION_NAMES[c[5:]] if c.startswith("nemo:") else method_label(c)
                              for c in cols) + " |",
         "|---|" + "---|" * len(cols)]
    return L + _class_rows([sc[m] for m in cols])


def _table4_lines(results: dict) -> list[str]:
    """Table 4: the paper's shape (classes x noise levels x methods), once for the methods at the given
    poses and once more for the "+ reg" rows, then All alone as methods x noise levels, the headline
    and the ego All under the same noise."""
    cfg, res = results["config"], results["results"]
    lvls = [level_key(s) for s in sorted(cfg["noise_levels"])]
    methods = main_methods(cfg["methods"])
    plain = [m for m in methods if not m.endswith(REG)]
    L = ["", "## Table 4: pose noise (scene level)", "",
         "Gaussian noise of sigma degrees on the yaw and sigma metres on x and y of the poses used for "
         "fusion; ground truth at the true poses."]
    for group, title in ((plain, None), ([m for m in methods if m.endswith(REG)], "registered")):
        if not group:
            continue
        if title:
            L += ["", "The same at the poses refined by registration (`--register`), from the noisy poses alone:"]
        L += _noise_table(res, lvls, group)
    if len(methods) > len(plain):
        L += ["", "All, one row per method:", ""] + _level_rows(res["scene"], lvls, methods)
    L += _headline_lines(results)
    if len(lvls) > 1:
        L += ["", "Per-timestamp ego BEV All mIoU under the same noise:", ""] + _level_rows(res["ego"], lvls, methods)
    return L


def _noise_table(res: dict, lvls: list[str], methods: list[str]) -> list[str]:
    """Table 4 in the paper's shape: a row per class and All, a column per noise level and method."""
    L = ["", "| Noise | " + " | ".join(f"[{s}, {s}] {method_label(m)}" for s in lvls for m in methods) + " |",
         "|---|" + "---|" * (len(lvls) * len(methods))]
    return L + _class_rows([res["scene"].get(s, {}).get(m) for s in lvls for m in methods])


def _level_rows(by_level: dict, lvls: list[str], methods: list[str]) -> list[str]:
    """All mIoU as a row per method, a column per noise level (``by_level``: one table of ``results``)."""
    L = ["| Method | " + " | ".join(f"[{s}, {s}]" for s in lvls) + " |", "|---|" + "---|" * len(lvls)]
    for m in methods:
        L.append(f"| {method_label(m)} | " + " | ".join(
            _f(by_level.get(s, {}).get(m, {}).get("all")) for s in lvls) + " |")
    return L


def _headline_lines(results: dict) -> list[str]:
    head_rows = results.get("comparisons", {}).get("headline") or {}
    if not head_rows or next(iter(head_rows.values()))["scenes"] < MIN_BOOTSTRAP_SCENES:
        return []  # too few scenes: _comparison_lines says so once
    L = ["", "The paper's headline: NeMO at the largest noise level against the noise-free baselines "
             "(the same paired bootstrap):", "",
         "| Difference | Δ All | 95 % interval | share of resamples with Δ ≤ 0 |", "|---|---|---|---|"]
    for k, r in head_rows.items():
        (a, la), (b, lb) = (x.split("@") for x in k.split(" - "))
        L.append(f"| {method_label(a)} [{la}, {la}] − {method_label(b)} [{lb}, {lb}] | {_interval_cells(r)} |")
    return L


def _configuration_lines(results: dict) -> list[str]:
    cfg = results["config"]
    tm = results.get("timing", {})
    L = ["", "## Configuration", "",
         f"- dataset: `{cfg['dataset']}`, split `{cfg['split']}`: {', '.join(cfg['scene_ids'])}",
         f"- predictions: {cfg['predictions'].get('kind')} `{cfg['predictions'].get('predictions')}`",
         f"- noise levels {cfg['noise_levels']}, seed {cfg['seed']}"]
    if cfg.get("registration"):
        r = cfg["registration"]
        L.append(f"- registration (+ reg rows): search ±{r['radius']:g} m across, ±{r['along']:g} m along, "
                 f"yaw kept; pair prior {r['prior']:g}, cells weighted exp(-d / {r['near_length']:g} m); "
                 "pose-graph sigma estimated per scene: " + _sigma_summary(results))
    for m, d in cfg["checkpoints"].items():
        L.append(f"- {method_label(m)}: `{d['path']}` sha256 `{d['sha256'][:16]}…`")
    if tm:
        L.append(f"- time: {tm.get('total_s')} s in all ({tm.get('fusion_s')} s fusion, "
                 f"{tm.get('scoring_s')} s rasterizing + scoring)")
    return L


def _sigma_summary(results: dict) -> str:
    """The registration's estimated pose error per noise level (median and range over the scenes)."""
    by: dict = {}
    for ps in results["per_scene"].values():
        for lv, st in (ps.get("registration") or {}).items():
            by.setdefault(lv, []).append(st["sigma_m"])
    parts = [f"noise {lv}: median {np.median(v):.2f} m ({min(v):.2f}-{max(v):.2f})"
             for lv, v in sorted(by.items(), key=lambda kv: float(kv[0]))]
    return "; ".join(parts) if parts else "none"


def _pair_label(key: str) -> str:
    a, b = key.split(" - ")
    return f"{method_label(a)} − {method_label(b)}"


def _comparison_lines(results: dict) -> list[str]:
    comp = results.get("comparisons", {})
    rows = [(lv, k, r) for lv, d in comp.get("scene", {}).items() for k, r in d.items()]
    if not rows:
        return []
    n = next(iter(rows))[2]["scenes"]
    if n < MIN_BOOTSTRAP_SCENES:
        return ["", _too_few_scenes(n)]
    over = f"the {n} scenes"
    L = ["", f"Is a difference real? Paired bootstrap over {over} ({comp['resamples']} resamples, "
              f"seed {comp['seed']}): the scenes are drawn with replacement, the same draw for both methods, "
              "and the split's All recomputed from the summed counts.", "",
         "| Noise | Difference | Δ All | 95 % interval | share of resamples with Δ ≤ 0 |", "|---|---|---|---|---|"]
    for lv, k, r in rows:
        L.append(f"| [{lv}, {lv}] | {_pair_label(k)} | {_interval_cells(r)} |")
    return L


def _too_few_scenes(n: int) -> str:
    return (f"Paired bootstrap intervals need at least {MIN_BOOTSTRAP_SCENES} scenes; this split has {n}, so none "
            "are shown (`results.json` keeps them under `comparisons`).")


def _interval_cells(r: dict) -> str:
    """``Δ | [lo, hi] | share`` of one bootstrap row."""
    lo, hi = r["ci95"]
    share = "–" if r["p_le_0"] is None else format(r["p_le_0"], ".2f")
    return f"{_signed(r['delta'])} | [{_signed(lo)}, {_signed(hi)}] | {share}"


def _per_scene_lines(results: dict, lv: str) -> list[str]:
    methods = results["config"]["methods"]
    L = ["", f"Per scene (scene-level All, noise [{lv}, {lv}]):", "",
         "| Scene | Frames | " + " | ".join(method_label(m) for m in methods) + " |",
         "|---|---|" + "---|" * len(methods)]
    for cid, ps in results["per_scene"].items():
        row = ps["scene"].get(lv, {})
        L.append(f"| {cid} | {ps['frames']} | " + " | ".join(_f(row.get(m, {}).get("all")) for m in methods) + " |")
    return L
