"""bddmap train: the frontend learns, the fusion runs end to end, checkpoints refuse the wrong stage/config."""

import numpy as np
import pytest
import torch

from bddmap.cli import main
from bddmap.core.errors import InputError
from bddmap.nemo import ablation, load_checkpoint, preset
from bddmap.nemo.data import plane_cells
from bddmap.nemo.frontend import FrontendConfig, IpmFrontend, frontend_preset, load_frontend, save_frontend
from bddmap.nemo.predictions import predict_dataset
from bddmap.nemo.train import load_fusion, train_frontend, train_fusion

from conftest import TINY_FRONTEND, copy_dataset

torch.set_num_threads(1)  # the machine is shared: one thread avoids OpenMP spin-waits under load
TINY = FrontendConfig(**TINY_FRONTEND)  # conftest: the training tests' coarse grid


@pytest.fixture(scope="module")
def ds(nemo_dataset, tmp_path_factory):
    return copy_dataset(nemo_dataset, tmp_path_factory.mktemp("train") / "ds")


@pytest.fixture(scope="module")
def tiny_frontend(ds):
    """A frontend on the tiny grid trained for a few epochs (the fusion tests' frozen frontend)."""
    res = train_frontend(ds, ds / "ck" / "tiny_frontend.pt", cfg=TINY, epochs=6, seed=1, quiet=True)
    return res


def test_frontend_training_lowers_the_loss(tiny_frontend):
    h = [e["train_loss"] for e in tiny_frontend.history]
    assert len(h) == 6 and h[-1] < 0.8 * h[0], h
    assert tiny_frontend.val_loss is not None and set(tiny_frontend.val_miou) == {"divider", "ped_crossing", "boundary", "all"}
    net, meta = load_frontend(tiny_frontend.checkpoint, expected=TINY)
    assert meta["stage"] == "frontend" and meta["epoch"] == tiny_frontend.best_epoch
    assert not net.training and 50_000 < sum(p.numel() for p in net.parameters()) < 200_000


def test_frontend_is_deterministic_with_a_seed(ds, tmp_path):
    runs = [train_frontend(ds, tmp_path / f"{k}.pt", cfg=TINY, epochs=1, seed=7, quiet=True, batch_size=4) for k in "ab"]
    a, b = (load_frontend(r.checkpoint)[0].state_dict() for r in runs)
    assert all(torch.equal(a[k], b[k]) for k in a)
    assert runs[0].train_loss == runs[1].train_loss


def test_cli_frontend_stage(ds, tmp_path, capsys):
    out = tmp_path / "front.pt"
    assert main(["train", str(ds), "--stage", "frontend", "--epochs", "1", "--out", str(out), "--quiet", "--seed", "3"]) == 0
    line = capsys.readouterr().out.strip()
    assert "\n" not in line and "frontend ipm_cnn (cpu, 100x100 @ 0.3 m" in line and "val mIoU" in line and str(out) in line
    net, meta = load_frontend(out, expected=frontend_preset("cpu"))
    assert meta["train_frames"] == 13 and meta["seed"] == 3


def test_cli_fusion_stage_end_to_end(ds, tiny_frontend, tmp_path, capsys):
    out = tmp_path / "fusion.pt"
    argv = ["train", str(ds), "--stage", "fusion", "--frontend", str(tiny_frontend.checkpoint), "--epochs", "1",
            "--out", str(out), "--quiet"]
    assert main(argv) == 0
    line = capsys.readouterr().out.strip()
    assert line.startswith("fusion NeMO (cpu") and "plane 61x61" in line and "3 steps" in line and "val mIoU" in line
    model, meta = load_fusion(out, expected=preset("cpu"))
    assert meta["stage"] == "fusion" and meta["plane"] == plane_cells(TINY.grid) == 61
    assert meta["bev_grid"] == {"rows": 48, "cols": 48, "resolution": 0.625, "x_min": 0.0}
    assert meta["frontend"]["kind"] == "checkpoint" and meta["train_clips"] == 3
    # the frontend's outputs were cached once per scene and are reused
    caches = sorted(ds.glob("cache/*/bev_*.npy"))
    assert len(caches) == 2
    mtimes = [c.stat().st_mtime_ns for c in caches]
    res = train_fusion(ds, tiny_frontend.checkpoint, tmp_path / "again.pt", max_steps=1, quiet=True)
    assert [c.stat().st_mtime_ns for c in caches] == mtimes and res.steps == 1


def test_fusion_ablation_and_external_frontend(ds, tiny_frontend, tmp_path):
    net, _ = load_frontend(tiny_frontend.checkpoint)
    pred = tmp_path / "pred"
    predict_dataset(net, ds, pred, split="all")
    res = train_fusion(ds, pred, tmp_path / "m2m.pt", ablation="many_to_many", max_steps=2, quiet=True, seed=2)
    assert res.steps == 2 and np.isfinite(res.train_loss) and np.isfinite(res.val_loss)
    model, meta = load_fusion(res.checkpoint, expected=ablation(preset("cpu"), "many_to_many"))
    assert meta["frontend"]["kind"] == "predictions" and meta["ablation"] == "many_to_many"


def test_wrong_stage_or_config_fails_cleanly(ds, tiny_frontend, tmp_path, capsys):
    fusion = train_fusion(ds, tiny_frontend.checkpoint, tmp_path / "f.pt", max_steps=1, quiet=True).checkpoint
    with pytest.raises(InputError, match="NeMO fusion checkpoint .*not a frontend checkpoint"):
        load_frontend(fusion)
    with pytest.raises(InputError, match="frontend checkpoint .*not a NeMO fusion checkpoint"):
        load_fusion(tiny_frontend.checkpoint)
    with pytest.raises(InputError, match="another config .*use_lsa"):
        load_fusion(fusion, expected=ablation(preset("cpu"), "no_lsa"))
    with pytest.raises(InputError, match="another config .*rows"):
        load_frontend(tiny_frontend.checkpoint, expected=frontend_preset("cpu"))
    with pytest.raises(InputError, match="not a NeMO checkpoint"):
        load_checkpoint(tiny_frontend.checkpoint)
    # through the CLI: one line on stderr, exit 1
    for extra in (["--frontend", str(fusion)], ["--frontend", str(tmp_path / "missing.pt")]):
        rc = main(["train", str(ds), "--stage", "fusion", "--epochs", "1", "--quiet", "--out", str(tmp_path / "x.pt"), *extra])
        err = capsys.readouterr().err.strip()
        assert rc == 1 and "\n" not in err and err.startswith("bddmap train: error:")
    # --out never overwrites a checkpoint of the other stage
    rc = main(["train", str(ds), "--stage", "frontend", "--epochs", "1", "--quiet", "--out", str(fusion)])
    err = capsys.readouterr().err.strip()
    assert rc == 1 and "is a fusion checkpoint; refusing to overwrite it" in err
    assert load_fusion(fusion)[1]["stage"] == "fusion"
    # ... nor a file that is no checkpoint of ours
    notes = tmp_path / "notes.pt"
    notes.write_text("my notes")
    rc = main(["train", str(ds), "--stage", "frontend", "--epochs", "1", "--quiet", "--out", str(notes)])
    err = capsys.readouterr().err.strip()
    assert rc == 1 and "not a bddmap checkpoint" in err and str(notes) in err and notes.read_text() == "my notes"
    # ... and given as a checkpoint: refused without torch's advice to load it unsafely
    rc = main(["train", str(ds), "--stage", "fusion", "--epochs", "1", "--quiet", "--frontend", str(notes),
               "--out", str(tmp_path / "y.pt")])
    err = capsys.readouterr().err.strip()
    assert rc == 1 and "not a readable frontend checkpoint (not a PyTorch zip archive)" in err, err
    # a damaged frontend checkpoint
    bad = tmp_path / "bad.pt"
    bad.write_bytes(tiny_frontend.checkpoint.read_bytes()[:300])
    with pytest.raises(InputError, match="not a readable frontend checkpoint"):
        load_frontend(bad)
    net = IpmFrontend(TINY)
    save_frontend(tmp_path / "t.pt", net, {"x": 1})
    assert load_frontend(tmp_path / "t.pt")[1] == {"x": 1}


def test_pose_noise_augmentation(ds, tiny_frontend, tmp_path, capsys):
    import torch

    from bddmap.nemo.train import noisy_poses

    g = torch.Generator().manual_seed(0)
    poses = torch.zeros(400, 4, 3, dtype=torch.float64)
    d = noisy_poses(poses, 0.5, g) - poses
    # s ~ U(0, 0.5) per clip, then N(0, s): the mean square is E[s^2] = 0.5^2 / 3
    assert abs(float((d[..., :2] ** 2).mean()) - 0.25 / 3) < 0.01
    assert abs(float((torch.rad2deg(d[..., 2]) ** 2).mean()) - 0.25 / 3) < 0.01
    per_clip = d[..., 0].std(1)  # the level varies between clips
    assert float(per_clip.min()) < 0.1 < 0.35 < float(per_clip.max())
    assert torch.equal(noisy_poses(poses, 0.0, g), poses)
    out = tmp_path / "noisy.pt"
    argv = ["train", str(ds), "--stage", "fusion", "--frontend", str(tiny_frontend.checkpoint), "--epochs", "1",
            "--pose-noise", "0.3", "--out", str(out), "--quiet"]
    assert main(argv) == 0
    capsys.readouterr()
    assert load_fusion(out)[1]["pose_noise"] == 0.3
    for bad in (["--pose-noise", "-1"], ["--pose-noise", "nan"]):
        with pytest.raises(SystemExit) as e:
            main(["train", str(ds), "--stage", "fusion", *bad])
        assert e.value.code == 2
    rc = main(["train", str(ds), "--stage", "frontend", "--pose-noise", "0.2", "--epochs", "1", "--quiet",
               "--out", str(tmp_path / "f.pt")])
    assert rc == 2 and "belong to --stage fusion" in capsys.readouterr().err


def test_cli_prior_learning_rate_and_lovasz(ds, tiny_frontend, tmp_path, capsys):
    out = tmp_path / "gated.pt"
    argv = ["train", str(ds), "--stage", "fusion", "--frontend", str(tiny_frontend.checkpoint), "--epochs", "1",
            "--prior", "gated", "--lr", "3e-4", "--lovasz", "0.5", "--out", str(out), "--quiet"]
    assert main(argv) == 0
    capsys.readouterr()
    model, meta = load_fusion(out)
    assert model.cfg.prior == "gated" and model.cfg.preset == "cpu" and meta["lr"] == pytest.approx(3e-4)
    assert meta["lovasz"] == 0.5
    assert model.fusion.block2.mlp[-1].out_features == 5  # four classes + the gate
    with pytest.raises(InputError, match="another config .*prior"):
        load_fusion(out, expected=preset("cpu"))
    for fusion_only in (["--prior", "none"], ["--lovasz", "1"]):
        rc = main(["train", str(ds), "--stage", "frontend", *fusion_only, "--epochs", "1", "--quiet",
                   "--out", str(tmp_path / "f.pt")])
        assert rc == 2 and "belong to --stage fusion" in capsys.readouterr().err
    for bad in (["--prior", "maxpool"], ["--lr", "0"], ["--lr", "-1e-3"], ["--lovasz", "-1"], ["--lovasz", "nan"],
                ["--lovasz", "101"]):
        with pytest.raises(SystemExit) as e:
            main(["train", str(ds), "--stage", "fusion", *bad])
        assert e.value.code == 2


def test_frame_augmentation_keeps_image_mask_and_target_together():
    import torch

    from bddmap.nemo.train import augment_frames

    g = torch.Generator().manual_seed(0)
    B, R, C = 16, 6, 9
    img = torch.randint(0, 256, (B, 3, R, C), dtype=torch.uint8, generator=g)
    mask = torch.zeros(B, R, C, dtype=torch.bool)
    mask[:, 2:, : C // 2] = True  # asymmetric, so a mirror shows
    tgt = torch.randint(0, 4, (B, R, C), generator=g) * mask
    batch = {"image": img, "mask": mask, "target": tgt, "clip_id": ["x"] * B}
    out = augment_frames(batch, torch.Generator().manual_seed(1))
    assert out["clip_id"] is batch["clip_id"] and out["image"].dtype == torch.uint8
    flipped = [bool((out["mask"][i] != mask[i]).any()) for i in range(B)]
    assert 0 < sum(flipped) < B  # about half the frames are mirrored
    for i in range(B):
        m, t = (mask[i].flip(-1), tgt[i].flip(-1)) if flipped[i] else (mask[i], tgt[i])
        assert torch.equal(out["mask"][i], m) and torch.equal(out["target"][i], t)
        src = img[i].flip(-1) if flipped[i] else img[i]
        assert torch.equal(out["image"][i][:, ~m], src[:, ~m])  # invisible cells untouched
    gain = out["image"][:, :, out["mask"][0]].float().mean() / img[:, :, mask[0]].float().mean()
    assert not torch.equal(out["image"], img) and 0.5 < float(gain) < 1.5
    again = augment_frames(batch, torch.Generator().manual_seed(1))
    assert all(torch.equal(again[k], out[k]) for k in ("image", "mask", "target"))


def test_cli_frontend_augment(ds, tmp_path, capsys):
    out = tmp_path / "aug.pt"
    assert main(["train", str(ds), "--stage", "frontend", "--epochs", "1", "--augment", "--out", str(out), "--quiet"]) == 0
    capsys.readouterr()
    assert load_frontend(out, expected=frontend_preset("cpu"))[1]["augment"] is True
    rc = main(["train", str(ds), "--stage", "fusion", "--augment", "--epochs", "1", "--quiet", "--out", str(tmp_path / "f.pt")])
    assert rc == 2 and "--augment and --full-grid belong to --stage frontend" in capsys.readouterr().err


def test_full_grid_loss_covers_the_unseen_cells():
    """``full_grid``: the loss covers the cells the camera does not see, and they are marked valid."""
    default, full = TINY, frontend_preset("cpu", rows=48, cols=48, resolution=0.625, full_grid=True)
    vis = np.zeros((48, 48), bool)
    vis[10:30] = True
    assert default.valid(vis) is vis and full.valid(vis).all() and full.valid(torch.from_numpy(vis)).all()
    assert FrontendConfig.from_json(full.to_json()) == full
    d = default.to_dict()
    del d["full_grid"]  # a checkpoint written before the option loads as the visible-cells frontend
    assert FrontendConfig.from_json(__import__("json").dumps(d)) == default
    net = IpmFrontend(full)
    logits = torch.randn(1, 4, 48, 48, generator=torch.Generator().manual_seed(0))
    mask = torch.from_numpy(vis)[None]
    t0 = torch.zeros(1, 48, 48, dtype=torch.long)
    t1 = t0.clone()
    t1[:, 40:] = 1  # a divider where the camera sees nothing
    for cfg, sensitive in ((default, False), (full, True)):
        a, b = (float(net.loss(logits, t, cfg.valid(mask))) for t in (t0, t1))
        assert (a != b) is sensitive, (cfg.full_grid, a, b)


def test_cli_full_grid_frontend(ds, tmp_path, capsys):
    from bddmap.nemo.data import NemoData
    from bddmap.nemo.predictions import predict_scene
    from bddmap.nemo.bev_sources import frontend_bev_source

    out = tmp_path / "full.pt"
    argv = ["train", str(ds), "--stage", "frontend", "--epochs", "1", "--full-grid", "--out", str(out), "--quiet"]
    assert main(argv) == 0
    capsys.readouterr()
    net, _ = load_frontend(out, expected=frontend_preset("cpu", full_grid=True))
    data = NemoData(ds)
    cid = data.scene_ids("val")[0]
    vis = data.scene(cid).visibility(net.cfg.ipm)
    assert not vis.all()  # the camera misses part of the grid, which this frontend predicts anyway
    pred = predict_scene(net, data, cid)
    assert pred.mask.all() and np.isfinite(pred.probs.astype(np.float32)).all()
    assert pred.frontend == "ipm_cnn, full grid"  # a results table says which kind of frontend it scored
    probs, mask = frontend_bev_source(data, net, [cid])(cid, [int(pred.frame_index[0])])
    assert mask.all() and probs.shape == (1, 4, 100, 100)
    rc = main(["train", str(ds), "--stage", "fusion", "--full-grid", "--epochs", "1", "--quiet", "--out", str(tmp_path / "f.pt")])
    assert rc == 2 and "--full-grid belong to --stage frontend" in capsys.readouterr().err


# --------------------------------------------------------------------------- time budgets (--minutes)
#: ``bddmap ARGS`` as ``cli.main`` runs it, with the time printed when the command's ``run()`` begins and ends
_TIMED_MAIN = ("import sys, time; from bddmap.cli import build_parser; "
               "a = build_parser(only=sys.argv[1]).parse_args(sys.argv[1:]); print('BEGIN', time.time()); "
               "rc = a._run(a); print('END', time.time()); sys.exit(rc)")


def test_cli_minutes_budget_holds(ds, tmp_path):
    """``--minutes 0.25`` in a fresh process: the command (torch's import, loading, epochs, validation,
    saving) ends within 5 % of the 15 s (+ 1 s for exiting) after the process has started up (interpreter, the
    CLI's imports and parser: up to 4 s on a loaded machine, before the command's clock starts), and the
    recorded time is inside the budget.  (15 s, not 6: on a loaded 2-core machine torch's import alone
    takes 7-10 s, and it is inside the budget.)"""
    import os
    import subprocess
    import sys
    import time

    # the cpu preset's caches, built here so that their time on a busy machine cannot eat the budget
    assert main(["train", str(ds), "--stage", "frontend", "--epochs", "1", "--out", str(tmp_path / "warm.pt"),
                 "--quiet"]) == 0
    out = tmp_path / "budget.pt"
    t0 = time.time()
    p = subprocess.run([sys.executable, "-c", _TIMED_MAIN, "train", str(ds), "--stage", "frontend", "--minutes", "0.25",
                        "--threads", "1", "--out", str(out), "--quiet"], capture_output=True, text=True,
                       env={**os.environ, "OMP_NUM_THREADS": "1"})
    assert p.returncode == 0, p.stderr
    stamp = {w[0]: float(w[1]) for w in (ln.split() for ln in p.stdout.splitlines()) if w[0] in ("BEGIN", "END")}
    startup = stamp["BEGIN"] - t0
    assert stamp["END"] - t0 <= 1.05 * 15.0 + startup + 1.0, (stamp["END"] - t0, startup, p.stdout)
    assert "of a 15 s budget" in p.stdout, p.stdout
    _, meta = load_frontend(out)
    assert meta["elapsed_s"] <= 15.0
    if meta["val"] != "done":  # a very busy machine: then the record says so
        assert meta["val"].startswith(("skipped", "cut")) and "not validated: out of time" in p.stdout, p.stdout


def test_minutes_budget_in_process(ds, tiny_frontend):  # the tiny grid's caches exist
    res = train_frontend(ds, ds / "ck" / "budget.pt", cfg=TINY, minutes=0.05, seed=1, quiet=True)
    b = res.info["budget"]
    assert b["minutes"] == 0.05 and b["stopped_by"] == "time" and b["before_first_epoch_s"] >= 0
    assert 0.5 * 3.0 <= res.seconds <= 1.05 * 3.0 + 0.3, res.seconds  # most of the budget used, none overrun
    assert res.epochs >= 2 and res.history[-1]["elapsed_s"] <= 3.0
    kept = res.history[res.best_epoch - 1]
    assert kept["val"] == "done" and kept["val_loss"] == res.val_loss
    assert all(h["val"] == "done" or h["val"].startswith(("cut", "skipped")) for h in res.history)
    assert "of a 3 s budget" in res.summary()


def test_validation_that_does_not_fit_is_cut_or_skipped_and_ranks_last():
    import time

    from bddmap.nemo.trainloop import Budget, Validation, end_epoch, validate

    loader = torch.utils.data.DataLoader(torch.utils.data.TensorDataset(torch.zeros(20, 1)), batch_size=1)

    def slow(b):  # a validation batch of 0.03 s
        time.sleep(0.03)
        return 1.0, 1, np.ones(3), np.ones(3)

    budget = Budget(None, 0.4 / 60, "frontend", None)  # 0.4 s: not enough for 20 x 0.03 s
    budget.save_s = 0.05
    v = validate(loader, slow, budget, "val", quiet=True)
    assert v.loss is None and v.miou is None and v.status.startswith("cut after ") and "of 20 batches" in v.status
    assert budget.left() > 0  # it stopped before the deadline
    budget.val_sample_s, budget.val_samples = 0.03, 20  # a measured pass of 0.6 s cannot fit what is left
    v = validate(loader, slow, budget, "val", quiet=True)
    assert v.status.startswith("skipped (out of time") and v.loss is None
    # the best-epoch rule: an epoch without a complete validation is kept only until a validated one comes
    saved, history, best, best_epoch = [], [], (2, float("inf")), 0
    done = Validation(0.5, {"all": 0.1}, "done")
    for epoch, train_loss, val in ((1, 0.9, v), (2, 0.8, done), (3, 0.1, v), (4, 0.7, Validation(0.6, {}, "done"))):
        best, best_epoch = end_epoch(history, epoch, train_loss, val, best, best_epoch, saved.append, budget)
    assert [m["epoch"] for m in saved] == [1, 2] and best_epoch == 2
    assert [h["val"] for h in history] == [v.status, "done", v.status, "done"]
