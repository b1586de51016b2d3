"""build-dataset: pairing, a real process pool, rejections recorded, resume, interrupt safety."""

import json
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import cv2
import pytest

from bddmap.cli import main
from bddmap.dataset import pair_clips, scene_split, training_clips

CLIP = dict(duration=11.0, width=192, height=108, vehicles=0)


@pytest.fixture(scope="module")
def source(tmp_path_factory, synth_clip):
    """videos/ + info/ of 2 synthetic clips, a corrupt video and a video without info."""
    root = tmp_path_factory.mktemp("bdd")
    (root / "videos").mkdir()
    (root / "info").mkdir()
    for seed, scen in ((11, "straight"), (12, "curve")):
        s = synth_clip(seed=seed, scenario=scen, **CLIP)
        shutil.copy(s.video, root / "videos")
        shutil.copy(s.info, root / "info")
    first = sorted((root / "videos").glob("*.mov"))[0]
    bad = root / "videos" / "00000000-badvideo.mov"
    bad.write_bytes(first.read_bytes()[:2000])  # truncated: no frame decodes
    shutil.copy(first, root / "videos" / "11111111-noinfo00.mov")
    shutil.copy(root / "info" / f"{first.stem}.json", root / "info" / "00000000-badvideo.json")
    return root


def _rows(ds: Path) -> dict:
    idx = json.loads((ds / "index.json").read_text())
    return {r["clip_id"]: (r["status"], r["reason"], r.get("elements"), r.get("frames")) for r in idx["clips"]}


def test_pairing(source):
    pairs = pair_clips(source / "videos", source / "info")
    assert len(pairs) == 4
    assert [p.info is None for p in pairs].count(True) == 1


def test_batch_isolates_failures_and_resumes(source, tmp_path, capsys):
    ds = tmp_path / "ds"
    assert main(["build-dataset", str(source / "videos"), str(source / "info"), "--out", str(ds), "--workers", "2", "--quiet"]) == 0
    out = capsys.readouterr().out
    rows = _rows(ds)
    assert len(rows) == 4
    assert rows["11111111-noinfo00"][:2] == ("rejected", "no_info")
    assert rows["00000000-badvideo"][0] == "failed" and rows["00000000-badvideo"][1] == "input_error"
    assert "of 4 clips accepted" in out
    summary = (ds / "summary.md").read_text()
    assert "of 4 clips accepted" in summary and "no_info" in summary
    splits = json.loads((ds / "splits.json").read_text())
    accepted = [c for c, r in rows.items() if r[0] == "accepted"]
    assert sorted(splits["train"] + splits["val"]) == sorted(accepted)
    assert (ds / "stats_elements.png").is_file() and (ds / "stats.json").is_file()
    # a rerun skips everything that is up to date and gives the same index
    t = time.perf_counter()
    assert main(["build-dataset", str(source / "videos"), str(source / "info"), "--out", str(ds), "--workers", "1", "--quiet"]) == 0
    assert _rows(ds) == rows
    idx = json.loads((ds / "index.json").read_text())
    for r in idx["clips"]:
        if r["status"] == "accepted":
            assert set(r["stages"].values()) == {"skipped"}
    # BDD100K attribute labels (the paper's weather / time-of-day / scene figure)
    labels = tmp_path / "labels.json"
    labels.write_text(json.dumps([{"name": f"{cid}.jpg", "attributes": {"weather": w, "timeofday": "daytime", "scene": "city street"}}
                                  for cid, w in zip(sorted(rows), ["clear", "rainy", "clear", "snowy"])]))
    assert main(["build-dataset", str(source / "videos"), str(source / "info"), "--out", str(ds), "--workers", "1",
                 "--quiet", "--attributes", str(labels)]) == 0
    stats = json.loads((ds / "stats.json").read_text())
    assert sum(stats["weather"].values()) == len(accepted) and stats["timeofday"] == {"daytime": len(accepted)}
    for key in ("weather", "timeofday", "scene", "elements"):
        assert cv2.imread(str(ds / f"stats_{key}.png")) is not None
    assert sum(stats["elements"]["counts"].values()) == sum(sum((r[2] or {}).values()) for r in rows.values() if r[0] == "accepted")
    # a damaged output (a crash mid-way through an outside tool, a disk error) is rebuilt
    for cid in accepted:
        png = ds / "clips" / cid / "pixelmap.png"
        png.write_bytes(png.read_bytes()[:100])
        assert main(["build-dataset", str(source / "videos"), str(source / "info"), "--out", str(ds), "--workers", "1", "--quiet"]) == 0
        r = {x["clip_id"]: x for x in json.loads((ds / "index.json").read_text())["clips"]}[cid]
        assert r["stages"]["pixelmap"] == "done"
        assert png.stat().st_size > 1000
        break


def test_interrupted_batch_equals_uninterrupted(source, tmp_path):
    ref, ds = tmp_path / "ref", tmp_path / "ds"
    cmd = [sys.executable, "-m", "bddmap", "build-dataset", str(source / "videos"), str(source / "info"), "--workers", "2", "--quiet"]
    subprocess.run(cmd + ["--out", str(ref)], check=True, capture_output=True)
    for delay in (1.5, 3.0):  # kill it twice, at different moments
        p = subprocess.Popen(cmd + ["--out", str(ds)], stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, start_new_session=True)
        time.sleep(delay)
        import os

        os.killpg(p.pid, signal.SIGKILL)
        p.wait()
    subprocess.run(cmd + ["--out", str(ds)], check=True, capture_output=True)
    assert _rows(ds) == _rows(ref)
    for cid, r in _rows(ref).items():
        if r[0] == "accepted":
            for f in ("pixelmap.png", "pixelmap_source.png"):
                assert (ds / "clips" / cid / f).read_bytes() == (ref / "clips" / cid / f).read_bytes()
            # the results are equal (provenance and timing fields aside)
            for f, keys in (("trajectory.json", ("frames", "geo_origin")), ("elements.json", ("elements",)),
                            ("calibration.json", ("yaw", "pitch", "camera_height", "key_frames", "hood_v"))):
                a, b = (json.loads((d / "clips" / cid / f).read_text()) for d in (ds, ref))
                assert {k: a[k] for k in keys} == {k: b[k] for k in keys}
    # temporary files of the killed runs were cleaned up by the rerun
    assert not [p for p in (ds / "clips").rglob(".*.tmp*")]


def test_split_and_training_clips():
    ids = [f"{i:08x}-00000000" for i in range(446)]
    s = scene_split(ids)
    assert len(s["val"]) == 46 and len(s["train"]) == 400 and not set(s["val"]) & set(s["train"])
    assert scene_split(list(reversed(ids))) == s  # order does not matter
    clips = training_clips({"a": 1200}, {"a": 30.0}, T=4, D=4, sample_hz=2.5)
    assert len(clips) == 25 and clips[0]["frames"] == [0, 12, 24, 36] and clips[1]["frames"][0] == 48


def test_bad_folders(tmp_path, capsys):
    assert main(["build-dataset", str(tmp_path / "nope"), str(tmp_path), "--out", str(tmp_path / "o")]) == 1
    err = capsys.readouterr().err
    assert "videos folder not found" in err and len(err.strip().splitlines()) == 1
    with pytest.raises(SystemExit) as e:
        main(["build-dataset", str(tmp_path), str(tmp_path), "--out", str(tmp_path / "o"), "--workers", "0"])
    assert e.value.code == 2
