#!/usr/bin/env python
"""Copy the reference run's trained frontend and NeMO fusion into the package, with their model card.

    .venv/bin/python scripts/ship_weights.py runs/synth/dataset [--log runs/ref.log]

Reads ``DATASET/checkpoints/frontend.pt`` and ``fusion.pt`` (both verified: weights-only load,
digest), and ``DATASET/benchmark/results.json`` (the reference run's benchmark); writes

    bddmap/weights/frontend.pt, fusion.pt   the same weights and configs; their ``meta`` keeps the
                                            training facts, with this machine's paths replaced by names
    bddmap/weights/card.json                the facts of the model card, for programs
    bddmap/weights/MODEL_CARD.md            data, options, validation scores, date, limits

``bddmap benchmark DATASET`` without ``--frontend``/``--predictions``/``--checkpoint`` then uses them.

``--card-only`` rewrites card.json and MODEL_CARD.md for the weights already in ``--out`` (read
and verified, not re-saved: their files and digests stay) from ``DATASET/benchmark/results.json``,
e.g. after the benchmark's ground truth changed; the card keeps the date the weights were made.
"""

from __future__ import annotations

import argparse
import datetime as _dt
import hashlib
import json
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from bddmap import __version__  # noqa: E402
from bddmap.benchmark.config import REG  # noqa: E402
from bddmap.nemo.checkpoint import save_checkpoint  # noqa: E402
from bddmap.nemo.frontend import load_frontend, n_parameters, save_frontend  # noqa: E402
from bddmap.nemo.train import load_fusion  # noqa: E402
from bddmap.weights import FOLDER, shipped  # noqa: E402

_NAMES = {"overwrite": "Overwrite", "maxpool": "Maxpool", "nemo": "NeMO"}


def _clean(meta: dict) -> dict:
    """``meta`` without this machine's paths (the dataset folder, the frontend's path)."""
    out = dict(meta)
    out["dataset"] = "reference run (scripts/make_synth_dataset.py, defaults)"
    fr = out.get("frontend")
    if isinstance(fr, dict):
        out["frontend"] = {k: (Path(v).name if isinstance(v, str) and "/" in v else v) for k, v in fr.items()}
    return out


def _sha(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


def _scene_table(results: dict) -> tuple[list[str], dict]:
    """(column labels, {noise level: {label: scene-level All mIoU}}) of the benchmark: each method,
    then each method + reg that was run."""
    methods = [m for m in ("overwrite", "maxpool", "nemo") if m in results["config"]["methods"]]
    scene = results["results"]["scene"]
    keys = [(m, _NAMES[m]) for m in methods]
    keys += [(m + REG, f"{_NAMES[m]} + reg") for m in methods if any(m + REG in row for row in scene.values())]

    def cell(row, k):
        v = row.get(k)
        return round(v["all"], 1) if isinstance(v, dict) and v.get("all") is not None else None

    return [label for _, label in keys], {lv: {label: cell(row, k) for k, label in keys} for lv, row in scene.items()}


def data_facts(dataset: Path) -> dict:
    """What the run's clips were (``bddmap synth``'s truth beside the dataset, ``DATASET/../source``)."""
    idx = json.loads((dataset / "index.json").read_text())
    rows = idx["clips"]
    cfgs = []
    for p in sorted((dataset.parent / "source" / "truth").glob("*/synth.json")):
        cfgs.append(json.loads(p.read_text())["config"])

    def span(key, fmt="{:g}"):
        v = sorted({float(c[key]) for c in cfgs if c.get(key) is not None})
        return None if not v else fmt.format(v[0]) if len(v) == 1 else f"{fmt.format(v[0])}-{fmt.format(v[-1])}"

    return {"clips": len(rows), "accepted": sum(r["status"] == "accepted" for r in rows),
            "sizes": sorted({f"{c['width']} x {c['height']}" for c in cfgs}), "duration_s": span("duration"),
            "scenarios": sorted({c["scenario"] for c in cfgs}), "gps_sigma_m": span("gps_sigma", "{:.1f}"),
            "focal_px": sorted({c.get("focal_px") or 700 for c in cfgs})}


def _pct(miou) -> str:
    """A validation mIoU record ({"all": .., class: ..} in 0-1, or a number) in percent."""
    if isinstance(miou, dict):
        rest = ", ".join(f"{k} {100 * v:.1f}" for k, v in miou.items() if k != "all" and v is not None)
        return f"{100 * miou['all']:.1f} % ({rest})" if miou.get("all") is not None else "–"
    return "–" if miou is None else f"{100 * float(miou):.1f} %"


def _n(k, word: str) -> str:
    return f"{k} {word}{'' if k == 1 else 's'}"


def raster_words(style: dict | None) -> str:
    """The ground-truth raster rule in words (``RasterStyle.to_json()``; None: not recorded)."""
    if style is None:  # checkpoints from before the rule was recorded were trained on the snapped rule
        return "HDMapNet's drawing, vertices snapped to cells (`subpixel=False`, the default then)"
    rule = ("exact bands, the same width at every angle (`subpixel=True`)" if style.get("subpixel")
            else "HDMapNet's drawing, vertices snapped to cells (`subpixel=False`)")
    return f"lines {style.get('thickness')} cells thick, {rule}"


def card_markdown(facts: dict) -> str:
    fr, fu, b, d = facts["frontend"], facts["fusion"], facts["benchmark"], facts["data"]
    lines = [
        "# Model card: the weights bddmap ships",
        "",
        f"Made on {facts['date']} with bddmap {facts['bddmap_version']} by `scripts/ship_weights.py` from the reference "
        "run, `scripts/make_synth_dataset.py` with its defaults. `bddmap benchmark DATASET` without `--frontend`, "
        "`--predictions` and `--checkpoint` uses them.",
        "",
        "## What they are",
        f"- `frontend.pt`: the IPM + U-Net frontend (`bddmap.nemo.frontend`, preset `{fr['config']['preset']}`, "
        f"{fr['parameters'] / 1e3:.0f} k parameters): a camera frame and the clip's calibration in, class "
        f"probabilities (background, divider, ped_crossing, boundary) on a {fr['config']['rows']} x "
        f"{fr['config']['cols']} bev grid at {fr['config']['resolution']} m out.",
        f"- `fusion.pt`: NeMO (`bddmap.nemo`, preset `{fu['config']['preset']}`, prior `{fu['config']['prior']}`, "
        f"{fu['parameters'] / 1e3:.0f} k parameters), trained on that frontend's predictions.",
        "- Both are bddmap checkpoints: read with `torch.load(weights_only=True)` and refused when their sha256 "
        "digest does not match (`data_spec/nemo.md`).",
        "",
        "## Data",
        f"- {_n(d['clips'], 'synthetic clip')} (`bddmap synth`: {', '.join(d['sizes'])}, {d['duration_s']} s, "
        f"focal length {', '.join(f'{f:g}' for f in d['focal_px'])} px at 1280 width, scenarios "
        f"{', '.join(d['scenarios'])}, GPS noise sigma {d['gps_sigma_m']} m) through the real pipeline "
        f"(`bddmap build-dataset`): {d['accepted']} accepted, {fr['meta'].get('train_scenes')} for training and "
        f"{fr['meta'].get('val_scenes')} for validation (split by scene). The ground truth is the synthetic truth "
        "moved onto each estimated pixel map, as a reviewer would draw it.",
        f"- Frontend: {fr['meta'].get('train_frames')} training frames; fusion: {fu['meta'].get('train_clips')} "
        f"training clips of T = {fu['meta'].get('T')} frames.",
        "",
        "## Training options",
        f"- Frontend: {_n(fr['meta'].get('epoch'), 'epoch')} within a {facts.get('frontend_minutes', 12):g} minute budget on "
        f"1 thread, Adam lr {fr['meta'].get('lr')}, weight decay {fr['meta'].get('weight_decay')}, batch "
        f"{fr['meta'].get('batch_size')}, augmentation {'on' if fr['meta'].get('augment') else 'off'}, class weights "
        f"{fr['config'].get('class_weight')}.",
        f"- Fusion: {_n(fu['meta'].get('epoch'), 'epoch')} (the best by validation loss is kept), Adam lr "
        f"{fu['meta'].get('lr')}, batch {fu['meta'].get('batch_size')}, class weights {fu['meta'].get('class_weight')}, "
        f"Lovasz weight {fu['meta'].get('lovasz')}, pose-noise augmentation {fu['meta'].get('pose_noise')}.",
        "",
        "## Scores",
        f"- Validation mIoU at the kept epoch: frontend (per frame, its bev grid) {_pct(fr['meta'].get('val_miou'))}; "
        f"fusion (clip planes) {_pct(fu['meta'].get('val_miou'))}.",
        f"- Ground truth they were trained on: {raster_words(fu['meta'].get('raster_style'))}.",
        f"- The reference benchmark (`bddmap benchmark --register`, {_n(b['scenes'], 'validation scene')}, scene-level All "
        f"mIoU, %; ground truth {raster_words(b.get('raster_style'))}"
        + (f", scored on {b['scored']}" if b.get("scored") and b["scored"] != facts["date"] else "") + "):",
        "",
        "| pose noise | " + " | ".join(b["methods"]) + " |",
        "|---|" + "---|" * len(b["methods"]),
    ]
    for lv, row in b["scene_all"].items():
        lines.append(f"| {lv} | " + " | ".join("–" if row.get(m) is None else f"{row[m]:.1f}" for m in b["methods"]) + " |")
    lines += [
        "",
        "## Limits",
        "- Trained on synthetic clips only. On real dashcam footage (texture, lighting, other cameras) expect far lower "
        "scores; train your own (`bddmap train`, README) before drawing conclusions from them.",
        "- Trained at 640 x 360 with a 700 px focal length (at 1280 width) and the frontend's own grid; other "
        "resolutions work through the IPM but were not measured.",
        "- Small CPU models, meant for the demo and as a starting point, not the paper's sizes (`--preset paper`).",
        "",
        "## Files",
        "",
        "| file | sha256 |",
        "|---|---|",
        f"| frontend.pt | `{facts['sha256']['frontend.pt']}` |",
        f"| fusion.pt | `{facts['sha256']['fusion.pt']}` |",
        "",
    ]
    return "\n".join(lines)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("dataset", type=Path, help="the reference run's dataset folder (runs/synth/dataset)")
    ap.add_argument("--frontend-minutes", type=float, default=12.0, help="the run's frontend budget (for the card)")
    ap.add_argument("--out", type=Path, default=FOLDER, help=f"where to write (default {FOLDER})")
    ap.add_argument("--card-only", action="store_true",
                    help="only rewrite the card of the weights in --out from DATASET/benchmark/results.json")
    a = ap.parse_args()
    ck = a.dataset / "checkpoints"
    results = json.loads((a.dataset / "benchmark" / "results.json").read_text())
    today = _dt.date.today().isoformat()
    if a.card_only:
        front, fmeta = load_frontend(a.out / "frontend.pt")  # verified, left as they are
        fusion, umeta = load_fusion(a.out / "fusion.pt")
        made = json.loads((a.out / "card.json").read_text())["date"]
    else:
        front, fmeta = load_frontend(ck / "frontend.pt")
        fusion, umeta = load_fusion(ck / "fusion.pt")
        a.out.mkdir(parents=True, exist_ok=True)
        save_frontend(a.out / "frontend.pt", front, _clean(fmeta))
        save_checkpoint(a.out / "fusion.pt", fusion, _clean(umeta))
        load_frontend(a.out / "frontend.pt")  # read back, verified
        load_fusion(a.out / "fusion.pt")
        made = today
    columns, scene_all = _scene_table(results)
    grids = results["config"].get("bev_grids") or [{}]
    facts = {
        "format": "bddmap.weights/1",
        "date": made,
        "bddmap_version": __version__,
        "trained_on": "synthetic reference run",
        "frontend_minutes": a.frontend_minutes,
        "data": data_facts(a.dataset),
        "frontend": {"config": front.cfg.to_dict(), "meta": _clean(fmeta), "parameters": n_parameters(front)},
        "fusion": {"config": fusion.cfg.to_dict(), "meta": _clean(umeta), "parameters": n_parameters(fusion)},
        "benchmark": {"scenes": len(results["config"]["scene_ids"]), "methods": columns, "scene_all": scene_all,
                      "raster_style": grids[0].get("raster_style"), "scored": today},
        "sha256": {n: _sha(a.out / n) for n in ("frontend.pt", "fusion.pt")},
    }
    (a.out / "card.json").write_text(json.dumps(facts, indent=1) + "\n")
    (a.out / "MODEL_CARD.md").write_text(card_markdown(facts))
    s = shipped(a.out)
    sizes = sum(p.stat().st_size for p in (s.frontend, s.fusion))
    print(f"ship_weights: wrote {a.out} ({sizes / 1e6:.2f} MB of weights); {s.describe()}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
