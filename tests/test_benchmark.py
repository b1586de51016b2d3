"""``bddmap benchmark`` end to end on hand-made scenes: predictions built from the ground truth."""

import json
import os
from pathlib import Path

import cv2
import numpy as np
import pytest
import torch
from shapely.geometry import LineString, Polygon

from bddmap.core.annotation import Annotation, make_elements, save_annotation
from bddmap.benchmark.config import BenchmarkConfig
from bddmap.benchmark.inputs import raster_style, read_bev_predictions
from bddmap.benchmark.report import results_markdown
from bddmap.benchmark.run import run_benchmark
from bddmap.benchmark.scoring import evaluation_region, pose_noise, scene_bounds
from bddmap.cli import main
from bddmap.core.errors import InputError
from bddmap.core.geometry import BevGrid, GeoOrigin
from bddmap.core.rasterize import bev_masks_batch

torch.set_num_threads(2)

# 10 m x 10 m at 0.25 m; poses on whole cells and lines on cell centres, so that the
# ego grids and the scene grid share cells (perfect inputs then score exactly 100)
BEV = BevGrid(rows=40, cols=40, resolution=0.25, x_min=0.0)
ORIGIN = GeoOrigin(37.0, -122.0)
FRAMES = 12


def _road(axis: str):
    def P(x, y):
        return (x, y) if axis == "x" else (-y, x)

    return make_elements([
        ("divider", LineString([P(-10, 0.125), P(40, 0.125)]), {}),
        ("boundary", LineString([P(-10, -4.125), P(40, -4.125)]), {}),
        ("boundary", LineString([P(-10, 4.375), P(40, 4.375)]), {}),
        ("ped_crossing", Polygon([P(9.125, -4.125), P(11.125, -4.125), P(11.125, 4.375), P(9.125, 4.375)]), {}),
    ])


def _fov(bev: BevGrid) -> np.ndarray:
    ego = bev.cell_centres_ego()
    return np.abs(ego[..., 1]) <= 0.8 * ego[..., 0] + 1.0  # a camera cone


def _poses(axis: str, n: int) -> np.ndarray:
    s = np.arange(n) * 1.0  # 1 m per frame, straight
    if axis == "x":
        return np.stack([s, np.zeros(n), np.zeros(n)], 1)
    return np.stack([np.zeros(n), s, np.full(n, np.pi / 2)], 1)


def write_predictions(path: Path, clip_id: str, probs, mask, poses, frame_index=None, **meta_over):
    meta = {"format": "bddmap.bev_predictions", "version": 1, "clip_id": clip_id,
            "bev_grid": {"rows": BEV.rows, "cols": BEV.cols, "resolution": BEV.resolution, "x_min": BEV.x_min},
            "geo_origin": ORIGIN.to_json(), "frontend": "gt+noise"}
    meta.update(meta_over)
    n = len(poses)
    fi = np.arange(n, dtype=np.int64) * 12 if frame_index is None else frame_index
    np.savez_compressed(path, probs=np.asarray(probs, np.float16), mask=mask, poses=np.asarray(poses, np.float64),
                        frame_index=fi, meta=np.array(json.dumps(meta)))


def make_dataset(root: Path, prob_noise: float = 0.0, n_scenes: int = 2, seed: int = 0):
    """A dataset folder (clips/<id>/annotation.json, splits.json) and GT-based predictions."""
    rng = np.random.default_rng(seed)
    ds, pred = root / "ds", root / "preds"
    pred.mkdir(parents=True, exist_ok=True)
    ids = [f"scene{k}" for k in range(n_scenes)]
    style = raster_style(BEV.resolution)
    for k, cid in enumerate(ids):
        axis = "x" if k % 2 == 0 else "y"
        ann = Annotation(cid, ORIGIN, _road(axis), source="review")
        save_annotation(ds / "clips" / cid / "annotation.json", ann)
        poses = _poses(axis, FRAMES)
        gt = bev_masks_batch(ann, poses, BEV, style).astype(np.float32)
        probs = gt * (1 - prob_noise) + prob_noise * rng.random(gt.shape)
        probs /= probs.sum(1, keepdims=True)
        mask = np.broadcast_to(_fov(BEV), (FRAMES, BEV.rows, BEV.cols)).copy()
        write_predictions(pred / f"{cid}.npz", cid, probs, mask, poses)
    (ds / "splits.json").write_text(json.dumps({"format": "bddmap.splits", "version": 1, "train": [], "val": ids}))
    return ds, pred


@pytest.fixture(scope="module")
def noisy_run(tmp_path_factory):
    root = tmp_path_factory.mktemp("bench")
    ds, pred = make_dataset(root, prob_noise=0.3)
    out = root / "out"
    rc = main(["benchmark", str(ds), "--predictions", str(pred), "--methods", "overwrite,maxpool",
               "--noise", "0,0.5,2", "--out", str(out), "--quiet", "--figure-format", "pdf"])
    assert rc == 0
    return out, json.loads((out / "results.json").read_text())


def with_scenes(res: dict, n: int) -> dict:
    """A copy of results whose bootstrap rows claim ``n`` scenes (how results.md shows them with enough)."""
    res = json.loads(json.dumps(res))
    for d in list(res["comparisons"]["scene"].values()) + [res["comparisons"]["headline"]]:
        for r in d.values():
            r["scenes"] = n
    return res


def test_end_to_end_outputs(noisy_run, capsys):
    out, res = noisy_run
    assert (out / "results.md").is_file()
    assert res["figures"] == ["maps_scene0.png", "maps_scene0_noise2.png", "maps_scene1.png", "maps_scene1_noise2.png",
                              "noise.png"]
    for f in res["figures"]:  # PNGs of a readable size, each with its PDF (--figure-format pdf) beside it
        assert (out / f).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n", f
        img = cv2.imread(str(out / f))
        assert img is not None and 350 < img.shape[0] < 2500 and 600 < img.shape[1] < 2500, (f, img.shape)
        assert (out / f).with_suffix(".pdf").read_bytes()[:5] == b"%PDF-", f
    assert sorted(p.name for p in out.glob("*.pdf")) == sorted(Path(f).stem + ".pdf" for f in res["figures"])
    md = (out / "results.md").read_text()
    for title in ("Table 1", "Table 2", "Table 4", "Overwrite", "Maxpool", "single frame"):
        assert title in md
    assert "Table 3" not in md  # no ablations given
    cfg = res["config"]
    assert cfg["scene_ids"] == ["scene0", "scene1"] and cfg["split"] == "val"
    assert cfg["noise_levels"] == [0.0, 0.5, 2.0] and cfg["seed"] == 0
    assert cfg["bddmap_version"] and cfg["methods"] == ["overwrite", "maxpool"]
    r = res["results"]
    assert set(r["scene"]) == {"0", "0.5", "2"} and set(r["ego"]) == {"0", "0.5", "2"}
    t = r["scene"]["0"]["overwrite"]
    assert set(t["classes"]) == {"divider", "ped_crossing", "boundary"}
    assert t["all"] == pytest.approx(np.mean([c["iou"] for c in t["classes"].values()]))
    # split sums = the per-scene counts added up
    inter = sum(np.array(s["scene"]["0"]["overwrite"]["intersection"]) for s in res["per_scene"].values())
    assert inter.tolist() == [t["classes"][c]["intersection"] for c in ("divider", "ped_crossing", "boundary")]
    assert r["frontend"]["all"] > 90  # argmax of GT + 30 % uniform noise is still mostly right
    assert res["timing"]["scoring_s"] < 10


def test_single_frame_by_forward_distance(noisy_run):
    from bddmap.benchmark.scoring import range_bands

    out, res = noisy_run
    bands = res["results"]["frontend_by_range"]
    names = [n for n, _ in range_bands(BEV)]
    assert list(bands) == names and len(names) == 5 and names[0].startswith(f"{BEV.x_min:g}-")
    rows = [r for _, sl in range_bands(BEV) for r in range(BEV.rows)[sl]]
    assert sorted(rows) == list(range(BEV.rows))  # the bands cover every row once
    front = res["results"]["frontend"]["classes"]
    for c in ("divider", "ped_crossing", "boundary"):  # the bands' counts add up to the single-frame row
        assert sum(b["classes"][c]["union"] for b in bands.values()) == front[c]["union"]
        assert sum(b["classes"][c]["intersection"] for b in bands.values()) == front[c]["intersection"]
    assert "| Distance | Divider |" in (out / "results.md").read_text()


def test_paired_bootstrap_of_the_differences(noisy_run):
    out, res = noisy_run
    comp = res["comparisons"]
    assert comp["resamples"] == 2000 and comp["seed"] == 0
    assert set(comp["scene"]) == {"0", "0.5", "2"}
    for lv, d in comp["scene"].items():
        assert list(d) == ["maxpool - overwrite"]  # no NeMO in this run: the baselines' own comparison
        r = d["maxpool - overwrite"]
        sc = res["results"]["scene"][lv]
        assert r["delta"] == pytest.approx(sc["maxpool"]["all"] - sc["overwrite"]["all"])
        assert r["ci95"][0] <= r["delta"] <= r["ci95"][1] and r["scenes"] == 2
    md = (out / "results.md").read_text()
    # 2 scenes: no interval rows, one line saying why; with 5 the rows are there
    assert "Paired bootstrap intervals need at least 5 scenes; this split has 2" in md
    assert "| [0, 0] | Maxpool − Overwrite |" not in md
    assert f"| scene0 | {FRAMES} |" in md  # the per-scene table
    md5 = results_markdown(with_scenes(res, 5))
    assert "Paired bootstrap over the 5 scenes" in md5 and "| [0, 0] | Maxpool − Overwrite |" in md5
    assert "need at least" not in md5


def test_pose_noise_lowers_scores(noisy_run):
    _, res = noisy_run
    sc = res["results"]["scene"]
    for m in ("overwrite", "maxpool"):
        a = [sc[k][m]["all"] for k in ("0", "0.5", "2")]
        assert a[0] > a[1] > a[2], (m, a)
    mean = [np.mean([sc[k][m]["all"] for m in ("overwrite", "maxpool")]) for k in ("0", "0.5", "2")]
    assert mean[0] > mean[1] > mean[2]


def test_perfect_predictions_score_100(tmp_path):
    ds, pred = make_dataset(tmp_path, prob_noise=0.0)
    res = run_benchmark(BenchmarkConfig(ds, methods=("overwrite", "maxpool"), noise=(0.0,), predictions=pred,
                                        out=tmp_path / "o", quiet=True, figures=0))
    r = res["results"]
    assert r["frontend"]["all"] == pytest.approx(100.0)
    for m in ("overwrite", "maxpool"):
        assert r["scene"]["0"][m]["all"] == pytest.approx(100.0, abs=0.05), m
        assert r["ego"]["0"][m]["all"] == pytest.approx(100.0, abs=0.05), m
    assert res["summary"].startswith("scene-level All mIoU: Overwrite 100.0, Maxpool 100.0; results in")


def test_nemo_and_ablation_plumbing(tmp_path, capsys):
    from bddmap.nemo import NeMO, ablation, preset, save_checkpoint

    torch.manual_seed(0)
    ds, pred = make_dataset(tmp_path, prob_noise=0.2, n_scenes=1)
    ck = save_checkpoint(tmp_path / "nemo.pt", NeMO(preset("cpu")), {"note": "untrained"})
    ab = save_checkpoint(tmp_path / "nolsa.pt", NeMO(ablation(preset("cpu"), "no_lsa")), {})
    out = tmp_path / "out"
    rc = main(["benchmark", str(ds), "--predictions", str(pred), "--checkpoint", str(ck), "--ablation",
               f"no_lsa={ab}", "--noise", "0", "--out", str(out), "--quiet"])
    assert rc == 0
    line = capsys.readouterr().out.strip().splitlines()[-1]
    assert line.startswith("scene-level All mIoU: Overwrite") and "NeMO" in line and str(out) in line
    res = json.loads((out / "results.json").read_text())
    assert list(res["results"]["scene"]["0"]) == ["overwrite", "maxpool", "nemo", "nemo:no_lsa"]
    cks = res["config"]["checkpoints"]
    import hashlib

    assert cks["nemo"]["sha256"] == hashlib.sha256(Path(ck).read_bytes()).hexdigest()
    assert cks["nemo:no_lsa"]["differs_from_expected"] == {}
    md = (out / "results.md").read_text()
    assert "Table 3" in md and "w/o LSA" in md
    assert list(res["comparisons"]["scene"]["0"]) == ["nemo - overwrite", "nemo - maxpool", "nemo:no_lsa - overwrite",
                                                      "nemo:no_lsa - maxpool", "maxpool - overwrite"]
    assert "this split has 1, so none are shown" in md and "| [0, 0] | NeMO (w/o LSA) − Maxpool |" not in md
    assert "| [0, 0] | NeMO (w/o LSA) − Maxpool |" in results_markdown(with_scenes(res, 5))
    r = res["comparisons"]["scene"]["0"]["nemo - overwrite"]
    assert r["scenes"] == 1 and r["ci95"][0] == pytest.approx(r["delta"]) == pytest.approx(r["ci95"][1])


def test_bad_predictions_file_is_one_error(tmp_path, capsys):
    ds, pred = make_dataset(tmp_path, n_scenes=2)
    good = dict(np.load(pred / "scene1.npz"))
    np.savez(pred / "scene1.npz", **{k: v for k, v in good.items() if k != "mask"})
    rc = main(["benchmark", str(ds), "--predictions", str(pred), "--noise", "0", "--quiet"])
    err = capsys.readouterr().err.strip().splitlines()
    assert rc == 1 and len(err) == 1
    assert "scene1.npz" in err[0] and "missing arrays mask" in err[0]
    assert not (ds / "benchmark" / "results.json").exists()  # checked before any scene is fused


def test_ground_truth_of_another_origin_is_refused(tmp_path, capsys):
    ds, pred = make_dataset(tmp_path, n_scenes=1)
    ann = Annotation("scene0", GeoOrigin(38.0, -122.0), _road("x"), source="review")
    save_annotation(ds / "clips" / "scene0" / "annotation.json", ann)
    rc = main(["benchmark", str(ds), "--predictions", str(pred), "--noise", "0", "--quiet"])
    assert rc == 1 and "geo_origin" in capsys.readouterr().err


@pytest.mark.parametrize("change, message", [
    (lambda d: d.update(probs=d["probs"][:, :3]), "probs has shape"),
    (lambda d: d.update(probs=np.full_like(d["probs"], np.nan)), "probabilities"),
    (lambda d: d.update(probs=d["probs"].astype(np.float32)), "float16"),
    (lambda d: d.update(frame_index=d["frame_index"][::-1].copy()), "strictly increasing"),
    (lambda d: d.update(meta=np.array(json.dumps({"format": "other"}))), "format"),
    (lambda d: d.update(meta=np.array("{not json")), "JSON"),
])
def test_reader_checks(tmp_path, change, message):
    ds, pred = make_dataset(tmp_path, n_scenes=1)
    d = dict(np.load(pred / "scene0.npz"))
    change(d)
    np.savez(pred / "scene0.npz", **d)
    with pytest.raises(InputError, match=message):
        read_bev_predictions(pred / "scene0.npz", "scene0")


def test_not_an_npz_and_missing_scene(tmp_path, capsys):
    ds, pred = make_dataset(tmp_path, n_scenes=2)
    (pred / "scene0.npz").write_bytes(b"garbage")
    with pytest.raises(InputError, match="not a readable"):
        read_bev_predictions(pred / "scene0.npz")
    (pred / "scene0.npz").unlink()
    rc = main(["benchmark", str(ds), "--predictions", str(pred), "--quiet"])
    err = capsys.readouterr().err
    assert rc == 1 and "no predictions for 1 of 2 val scenes (first: scene0.npz)" in err


@pytest.mark.parametrize("argv", [
    ["--methods", "overwrite,bogus"],
    ["--methods", "overwrite,overwrite"],
    ["--methods", ""],
    ["--methods", "nemo"],  # nemo needs --checkpoint
    ["--noise", "0,-1"],
    ["--ablation", "no_such=x.pt"],
    ["--checkpoint", "x.pt"],  # a NeMO checkpoint, but neither --predictions nor --frontend
])
def test_usage_errors_exit_2(tmp_path, argv, capsys):
    ds, pred = make_dataset(tmp_path, n_scenes=1)
    src = ["--predictions", str(pred)] if argv[0] != "--checkpoint" else []
    try:
        rc = main(["benchmark", str(ds), *src, *argv, "--quiet"])
    except SystemExit as e:  # argparse
        rc = e.code
    assert rc == 2
    assert "error" in capsys.readouterr().err


def test_pose_noise_is_seeded_and_zero_is_identity():
    p = _poses("x", 50)
    assert np.array_equal(pose_noise(p, 0.0, np.random.default_rng(0)), p)
    a = pose_noise(p, 0.5, np.random.default_rng(3))
    b = pose_noise(p, 0.5, np.random.default_rng(3))
    assert np.array_equal(a, b)
    d = a - p
    assert 0.3 < d[:, :2].std() < 0.7 and 0.3 < np.rad2deg(d[:, 2]).std() < 0.7


def test_evaluation_region_matches_the_fusers_coverage():
    from bddmap.nemo import Overwrite

    poses = _poses("x", 5) + np.array([0.11, -0.07, 0.2])  # sub-cell and rotated
    mask = np.broadcast_to(_fov(BEV), (5, BEV.rows, BEV.cols)).copy()
    bounds = scene_bounds(poses, BEV)
    s = Overwrite().stream(BEV)
    for k in range(5):
        s.step(np.ones((4, BEV.rows, BEV.cols), np.float32) / 4, poses[k], mask[k])
    _, seen = s.render(bounds, BEV.resolution, return_mask=True)
    region = evaluation_region(poses, mask, BEV, s.scene_grid(bounds, BEV.resolution))
    assert region.shape == tuple(seen.shape)
    assert (region ^ seen.numpy()).sum() <= 0.002 * region.sum()


def test_frontend_checkpoint_predictions_are_cached(nemo_dataset, tmp_path):
    """--frontend runs the checkpoint over each scene into OUT/predictions/ and reuses the files later."""
    from conftest import copy_dataset

    from bddmap.nemo.frontend import FrontendConfig, IpmFrontend, save_frontend

    ds = copy_dataset(nemo_dataset, tmp_path / "ds")
    cfg = FrontendConfig(rows=40, cols=40, resolution=0.75, supersample=2)
    torch.manual_seed(0)
    ck = save_frontend(tmp_path / "front.pt", IpmFrontend(cfg))
    out = tmp_path / "out"
    argv = ["benchmark", str(ds), "--frontend", str(ck), "--methods", "overwrite", "--noise", "0",
            "--out", str(out), "--quiet", "--figures", "0"]
    val = json.loads((ds / "splits.json").read_text())["val"]
    assert len(val) == 1

    def run():
        assert main(argv) == 0
        files = sorted((out / "predictions").glob("*.npz"))
        assert [f.stem for f in files] == val
        return json.loads((out / "results.json").read_text())["config"]["predictions"], files[0]

    info, f = run()
    assert info["predicted_scenes"] == 1 and info["cached_scenes"] == 0
    p = read_bev_predictions(f, val[0])
    assert p.extra["frontend_sha256"] == info["frontend_sha256"] and p.bev_grid == cfg.grid and p.frontend == "ipm_cnn"
    stamp = f.stat().st_mtime_ns
    info, f = run()  # cached: not predicted again
    assert info["predicted_scenes"] == 0 and info["cached_scenes"] == 1 and f.stat().st_mtime_ns == stamp
    torch.manual_seed(1)
    save_frontend(ck, IpmFrontend(cfg))  # other weights: predicted again
    info2, f = run()
    assert info2["predicted_scenes"] == 1 and info2["frontend_sha256"] != info["frontend_sha256"]
    assert read_bev_predictions(f, val[0]).extra["frontend_sha256"] == info2["frontend_sha256"]


def test_ground_truth_beside_the_predictions_wins(tmp_path):
    ds, pred = make_dataset(tmp_path, n_scenes=1)
    only_lines = Annotation("scene0", ORIGIN, _road("x")[:3], source="review")  # no crossing
    save_annotation(pred / "scene0.annotation.json", only_lines)
    res = run_benchmark(BenchmarkConfig(ds, methods=("overwrite",), noise=(0.0,), predictions=pred,
                                        out=tmp_path / "o", quiet=True, figures=0))
    assert res["per_scene"]["scene0"]["annotation"].endswith("preds/scene0.annotation.json")
    ped = res["results"]["scene"]["0"]["overwrite"]["classes"]["ped_crossing"]
    assert ped["intersection"] == 0 and ped["union"] > 0  # predicted crossings are now false positives


def test_register_adds_refined_pose_rows_and_the_headline(tmp_path, monkeypatch):
    from bddmap.nemo import NeMO, preset, save_checkpoint

    torch.manual_seed(0)
    ds, pred = make_dataset(tmp_path, prob_noise=0.3)
    ck = save_checkpoint(tmp_path / "nemo.pt", NeMO(preset("cpu")), {"note": "untrained"})
    out = tmp_path / "out"
    rc = main(["benchmark", str(ds), "--predictions", str(pred), "--checkpoint", str(ck), "--noise", "0,0.5",
               "--register", "--out", str(out), "--quiet", "--figures", "1"])
    assert rc == 0
    res = json.loads((out / "results.json").read_text())
    keys = ["overwrite", "maxpool", "nemo", "overwrite+reg", "maxpool+reg", "nemo+reg"]
    assert res["config"]["methods"] == keys and list(res["results"]["scene"]["0.5"]) == keys
    assert res["config"]["registration"]["methods"] == ["maxpool+reg", "nemo+reg", "overwrite+reg"]
    sc = res["results"]["scene"]["0.5"]
    # the refined poses undo part of the noise: every method gains, and NeMO+reg = Overwrite+reg (untrained = prior)
    for m in ("overwrite", "maxpool", "nemo"):
        assert sc[m + "+reg"]["all"] > sc[m]["all"] + 2, m
    comp = res["comparisons"]["scene"]["0.5"]
    for k in ("nemo+reg - overwrite+reg", "maxpool+reg - overwrite+reg", "overwrite+reg - overwrite", "nemo+reg - nemo"):
        assert k in comp, k
    assert comp["overwrite+reg - overwrite"]["delta"] > 0
    head = res["comparisons"]["headline"]
    assert set(head) == {"nemo@0.5 - overwrite@0", "nemo@0.5 - maxpool@0", "nemo+reg@0.5 - overwrite@0",
                         "nemo+reg@0.5 - maxpool@0"}
    want = sc["nemo+reg"]["all"] - res["results"]["scene"]["0"]["maxpool"]["all"]
    assert head["nemo+reg@0.5 - maxpool@0"]["delta"] == pytest.approx(want, abs=1e-6)
    assert res["config"]["registration"]["radius"] == 1.8 and res["config"]["registration"]["prior"] == 0.0
    # each scene's solve estimated the pose error from the noisy poses themselves: far more at 0.5 than at 0
    sig = {lv: [ps["registration"][lv]["sigma_m"] for ps in res["per_scene"].values()] for lv in ("0", "0.5")}
    assert all(ps["registration"][lv]["sigma_source"] == "estimated" for ps in res["per_scene"].values()
               for lv in ("0", "0.5"))
    assert max(sig["0"]) < 0.15 < 0.3 < min(sig["0.5"])
    md = (out / "results.md").read_text()
    assert "The paper's headline" not in md and "this split has 2" in md  # too few scenes for intervals
    assert not list(out.glob("*.pdf")) and (out / "maps_scene0_noise0.5.png").is_file()  # PNGs only by default
    md = results_markdown(with_scenes(res, 5))
    assert "| Overwrite + reg |" in md and "NeMO + reg [0.5, 0.5] − Maxpool [0, 0]" in md and "registration" in md
    assert f"noise 0.5: median {np.median(sig['0.5']):.2f} m" in md
    # table 4 keeps the paper's shape (3 methods x 2 levels), the registered rows in a second table of that
    # shape, and All as one row per method
    t4 = md[md.index("## Table 4"):md.index("The paper's headline")]
    heads = [ln for ln in t4.splitlines() if ln.startswith("| Noise |")]
    assert len(heads) == 2 and all(ln.count("|") == 3 * 2 + 2 for ln in heads)
    assert "+ reg" not in heads[0] and heads[1].count("+ reg") == 6
    rows = {ln.split(" | ")[0][2:]: ln for ln in t4.splitlines() if ln.startswith("| ") and not ln.startswith("| Noise") and "+ reg |" in ln}
    assert set(rows) == {"Overwrite + reg", "Maxpool + reg", "NeMO + reg"}
    assert rows["NeMO + reg"].endswith(f"| {sc['nemo+reg']['all']:.1f} |")
    # --threads sets torch's threads for the run (and results.json records them)
    before = torch.get_num_threads()
    want = 2 if before == 1 else 1  # not what the process already has
    # threads() also sets OMP_NUM_THREADS (for child processes) when unset: keep the environment as it was
    monkeypatch.setenv("OMP_NUM_THREADS", os.environ.get("OMP_NUM_THREADS", str(before)))
    try:
        assert main(["benchmark", str(ds), "--predictions", str(pred), "--methods", "overwrite", "--noise", "0",
                     "--threads", str(want), "--out", str(tmp_path / "o1"), "--quiet", "--figures", "0"]) == 0
        assert json.loads((tmp_path / "o1" / "results.json").read_text())["config"]["torch_threads"] == want
    finally:
        torch.set_num_threads(before)
    # without 0 among the levels there is no headline
    res2 = run_benchmark(BenchmarkConfig(ds, methods=("overwrite",), noise=(0.5,), predictions=pred,
                                         out=tmp_path / "o2", quiet=True, figures=0))
    assert res2["comparisons"]["headline"] == {}


def test_score_scene_takes_another_noise_model(tmp_path):
    from bddmap.core.annotation import load_annotation
    from bddmap.benchmark.scoring import score_scene
    from bddmap.nemo import Overwrite

    ds, pred = make_dataset(tmp_path, prob_noise=0.0, n_scenes=1)
    p = read_bev_predictions(pred / "scene0.npz")
    ann = load_annotation(ds / "clips" / "scene0" / "annotation.json")
    seen = []

    def along_only(poses, sigma, rng):  # noise on x only (the road runs along x)
        seen.append(sigma)
        q = np.array(poses, dtype=np.float64)
        q[:, 0] += rng.normal(0.0, sigma, len(q))
        return q

    def score(noise):
        sc = score_scene(p, ann, {"overwrite": Overwrite()}, [0.5], 0, style=raster_style(BEV.resolution), noise=noise)
        return sc.counts[("scene", "0.5", "overwrite")]

    (i0, u0), (i1, u1) = score(None), score(along_only)
    assert seen == [0.5]
    # along the straight road the lines stay where they are: only the crossing suffers
    assert i1[0] / u1[0] > i0[0] / u0[0] and i1[2] / u1[2] > i0[2] / u0[2]


# --------------------------------------------------------------------------- one bev grid per comparison
def _set_resolution(path: Path, resolution: float) -> None:
    """Rewrite a predictions file's meta ``bev_grid.resolution`` (same arrays: still a valid file)."""
    d = dict(np.load(path))
    meta = json.loads(str(d["meta"]))
    meta["bev_grid"]["resolution"] = resolution
    d["meta"] = np.array(json.dumps(meta))
    np.savez(path, **d)


def test_results_md_states_the_bev_grid(noisy_run):
    out, res = noisy_run
    assert res["config"]["bev_grids"][0]["bev_grid"] == {"rows": 40, "cols": 40, "resolution": 0.25, "x_min": 0.0}
    assert res["config"]["bev_grids"][0]["raster_style"]["subpixel"] is True  # exact isotropic bands
    md = (out / "results.md").read_text()
    assert "bev grid 40 x 40 cells @ 0.25 m, x_min 0 m; ground truth lines 3 cells thick" in md
    assert "exact bands, the same width at every angle" in md


def test_scenes_of_different_bev_grids_are_refused(tmp_path, capsys):
    ds, pred = make_dataset(tmp_path, n_scenes=2)
    _set_resolution(pred / "scene1.npz", 0.5)
    rc = main(["benchmark", str(ds), "--predictions", str(pred), "--noise", "0", "--quiet", "--out", str(tmp_path / "o")])
    err = capsys.readouterr().err.strip()
    assert rc == 1 and "\n" not in err and str(pred / "scene1.npz") in err, err
    assert "40 x 40 cells @ 0.5 m" in err and "40 x 40 cells @ 0.25 m" in err and "not comparable" in err
    assert not (tmp_path / "o" / "results.json").exists()
    # scripts/bench_fusers.py compares fusers on the same files: the same single error, before any fusion
    import subprocess
    import sys

    script = Path(__file__).resolve().parents[1] / "scripts" / "bench_fusers.py"
    p = subprocess.run([sys.executable, str(script), str(ds), "--predictions", str(pred), "--noise", "0"],
                       capture_output=True, text=True)
    err = p.stderr.strip()
    assert p.returncode == 1 and "\n" not in err and "@ 0.5 m" in err and "@ 0.25 m" in err, err


def test_ablation_trained_on_another_grid_is_refused(tmp_path, capsys):
    from bddmap.nemo import NeMO, ablation, preset, save_checkpoint

    ds, pred = make_dataset(tmp_path, n_scenes=1)
    grid = {"rows": 40, "cols": 40, "resolution": 0.25, "x_min": 0.0}
    ck = save_checkpoint(tmp_path / "nemo.pt", NeMO(preset("cpu")), {"bev_grid": grid})
    ab = save_checkpoint(tmp_path / "nolsa.pt", NeMO(ablation(preset("cpu"), "no_lsa")),
                         {"bev_grid": {**grid, "rows": 100, "cols": 100, "resolution": 0.3}})
    rc = main(["benchmark", str(ds), "--predictions", str(pred), "--checkpoint", str(ck), "--ablation",
               f"no_lsa={ab}", "--noise", "0", "--quiet", "--out", str(tmp_path / "o")])
    err = capsys.readouterr().err.strip()
    assert rc == 1 and "\n" not in err and "nolsa.pt" in err and "nemo.pt" in err, err
    assert "100 x 100 cells @ 0.3 m" in err and "40 x 40 cells @ 0.25 m" in err


def test_a_frame_prepared_once_fuses_as_before():
    """The benchmark keeps each frame's NeMO.prepare (LSA) for every pose it is fused at: the same maps."""
    from bddmap.benchmark.scoring import _fuse
    from bddmap.nemo import NeMO, preset

    torch.manual_seed(0)
    grid = BevGrid(rows=24, cols=24, resolution=0.5)
    model = NeMO(preset("cpu"))
    for p in model.parameters():  # no zero layers: every part of the network matters
        torch.nn.init.normal_(p, std=0.3)
    n = 5
    probs = [torch.softmax(torch.randn(4, 24, 24) * 2, 0) for _ in range(n)]
    masks = [torch.rand(24, 24) > 0.2 for _ in range(n)]
    poses = np.array([[1.0 * t, 0.2 * t, 0.05 * t] for t in range(n)])
    bounds = (-5.0, -10.0, 20.0, 10.0)
    plain = _fuse(model, probs, masks, poses, grid, bounds)
    cache: list = []
    first = _fuse(model, probs, masks, poses, grid, bounds, cache)
    assert len(cache) == n
    again = _fuse(model, probs, masks, poses + np.array([0.3, -0.2, 0.02]), grid, bounds, cache)  # other poses
    other = _fuse(model, probs, masks, poses + np.array([0.3, -0.2, 0.02]), grid, bounds)
    for a, b in ((plain, first), (other, again)):
        assert np.array_equal(a[0], b[0]) and np.array_equal(a[1], b[1])
    assert not np.array_equal(plain[1], other[1])  # the poses matter: the test can fail
