"""build-dataset: pairing, a real process pool, rejections recorded, resume, interrupt safety;
the Ray executor against a local Ray instance started here."""

import json
import os
import shutil
import signal
import subprocess
import sys
import tempfile
import textwrap
import time
from pathlib import Path

import cv2
import pytest

from bddmap.cli import main
from bddmap.core.datasetdir import training_clips
from bddmap.dataset.build import pair_clips, scene_split

CLIP = dict(duration=11.0, width=192, height=108, vehicles=0)


@pytest.fixture(scope="module")
def source(tmp_path_factory, synth_clip):
    """videos/ + info/ of 2 synthetic clips, a corrupt video and a video without info."""
    root = tmp_path_factory.mktemp("bdd")
    (root / "videos").mkdir()
    (root / "info").mkdir()
    # seed 14's straight clip calibrates with margin (13-16 key frames of the 5 needed, at crf 20-26);
    # the curve is at the threshold (5) and may go either way: the tests only need one accepted clip
    for seed, scen in ((14, "straight"), (12, "curve")):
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
    accepted = [c for c, r in rows.items() if r[0] == "accepted"]
    assert accepted, rows  # the checks below run on the accepted clips
    assert f"{len(accepted)} of 4 clips accepted" in out
    summary = (ds / "summary.md").read_text()
    assert f"{len(accepted)} of 4 clips accepted" in summary and "no_info" in summary
    splits = json.loads((ds / "splits.json").read_text())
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
    for key in ("weather", "timeofday", "scene", "elements", "lengths"):  # matplotlib charts of a readable size
        img = cv2.imread(str(ds / f"stats_{key}.png"))
        assert img is not None and img.shape[0] >= 150 and img.shape[1] >= 600, key
    el = stats["elements"]  # every element's length, for the histogram, beside the counts and totals
    assert {c: len(v) for c, v in el["lengths_m"].items()} == el["counts"]
    assert all(abs(sum(v) - el["length_m"][c]["total"]) < 0.1 * len(v) + 0.2 for c, v in el["lengths_m"].items())
    assert sum(stats["elements"]["counts"].values()) == sum(sum((r[2] or {}).values()) for r in rows.values() if r[0] == "accepted")
    # a damaged output (a crash mid-way through an outside tool, a disk error) is rebuilt
    cid = accepted[0]
    png = ds / "clips" / cid / "pixelmap.png"
    png.write_bytes(png.read_bytes()[:100])
    assert main(["build-dataset", str(source / "videos"), str(source / "info"), "--out", str(ds), "--workers", "1", "--quiet"]) == 0
    r = {x["clip_id"]: x for x in json.loads((ds / "index.json").read_text())["clips"]}[cid]
    assert r["stages"]["pixelmap"] == "done"
    assert png.stat().st_size > 1000
    # an existing splits.json is kept (a grown dataset keeps its val scenes) unless --resplit
    argv = ["build-dataset", str(source / "videos"), str(source / "info"), "--out", str(ds), "--workers", "1", "--quiet"]
    swapped = {**splits, "train": splits["val"], "val": splits["train"]}
    (ds / "splits.json").write_text(json.dumps(swapped))
    assert main(argv) == 0
    kept = json.loads((ds / "splits.json").read_text())
    assert (kept["train"], kept["val"]) == (splits["val"], splits["train"])
    assert {c["clip_id"] for c in kept["training_clips"]["clips"]} == set(kept["train"])
    assert main(argv + ["--resplit"]) == 0
    again = json.loads((ds / "splits.json").read_text())
    assert (again["train"], again["val"]) == (splits["train"], splits["val"])
    capsys.readouterr()
    (ds / "splits.json").write_text('{"format": "bddmap.splits", "train": "all"}')
    t = time.perf_counter()
    assert main(argv) == 1
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "splits.json" in err[0] and "--resplit" in err[0]
    assert time.perf_counter() - t < 5  # refused before any clip is looked at
    assert main(argv + ["--resplit"]) == 0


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
    assert "accepted" in [r[0] for r in _rows(ref).values()]  # the byte comparisons below run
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


def test_split_of_a_growing_dataset_keeps_its_scenes():
    ids = [f"{i:08x}-00000000" for i in range(48)]
    first = scene_split(ids, val_fraction=8 / 48)
    more = ids + [f"{i:08x}-11111111" for i in range(80)]
    grown = scene_split(more, val_fraction=0.0, previous=first)
    assert grown["val"] == first["val"] and set(first["train"]) < set(grown["train"]) and len(grown["train"]) == 120
    some = scene_split(more, val_fraction=0.25, previous=first)  # the share applies to the new scenes only
    assert set(first["val"]) < set(some["val"]) and len(some["val"]) == 8 + 20
    assert set(first["train"]) <= set(some["train"])
    # a scene that is no longer accepted leaves the split; a kept scene never changes sides
    fewer = scene_split(ids[1:], val_fraction=0.5, previous=first)
    assert ids[0] not in fewer["val"] + fewer["train"]
    assert set(fewer["val"]) == set(first["val"]) - {ids[0]} and set(fewer["train"]) == set(first["train"]) - {ids[0]}
    # without a previous split, growing can move scenes (the plain hash rule)
    plain = scene_split(more, val_fraction=8 / 48)
    assert plain["val"] != first["val"]


def test_bad_folders(tmp_path, capsys):
    assert main(["build-dataset", str(tmp_path / "nope"), str(tmp_path), "--out", str(tmp_path / "o")]) == 1
    err = capsys.readouterr().err
    assert "videos folder not found" in err and len(err.strip().splitlines()) == 1
    with pytest.raises(SystemExit) as e:
        main(["build-dataset", str(tmp_path), str(tmp_path), "--out", str(tmp_path / "o"), "--workers", "0"])
    assert e.value.code == 2


# --------------------------------------------------------------------------- the Ray executor (extra bddmap[ray])
RAY_OBJECT_STORE = 100 * 2**20


def _ray_processes(session_root: str) -> list[str]:
    """Command lines of the live processes of the Ray instance whose temp folder is ``session_root``."""
    found = []
    for d in Path("/proc").iterdir():
        if d.name.isdigit():
            try:
                cmd = (d / "cmdline").read_bytes().replace(b"\0", b" ").decode(errors="replace")
            except OSError:
                continue
            if session_root in cmd:
                found.append(cmd[:120])
    return found


def test_ray_executor_in_a_ray_process(source, tmp_path):
    """The executor inside a process that already runs Ray (``tests/ray_cases.py``: equal to the local
    pool, resume, worker death and exceptions as rows), against a local Ray instance started there.

    Those cases run in a pytest of their own: after ``ray.shutdown()`` a process keeps about ten of
    Ray's native threads (gRPC, GCS client) and Ray's own SIGSEGV handler, which replaces Python's
    faulthandler, so a crash anywhere later in this session would die without a trace."""
    env = {k: v for k, v in os.environ.items() if k != "RAY_ADDRESS"}
    env["BDDMAP_RAY_CASES_SOURCE"] = str(source)
    p = subprocess.run([sys.executable, "-m", "pytest", "-q", "-p", "no:cacheprovider", "--basetemp",
                        str(tmp_path / "base"), str(Path(__file__).with_name("ray_cases.py"))],
                       capture_output=True, text=True, timeout=600, env=env, cwd=Path(__file__).parents[1])
    assert p.returncode == 0, p.stdout[-4000:] + p.stderr[-2000:]
    assert p.stdout.splitlines()[-1].startswith("2 passed"), p.stdout[-1000:]  # nothing skipped or deselected


def test_ray_executor_stops_only_the_instance_it_started():
    """Without a Ray in the process, the executor starts a local instance and shuts it down at the end
    (in a fresh interpreter, so that the module's instance is not in it)."""
    root = tempfile.mkdtemp(prefix="bddray")
    script = textwrap.dedent(f"""
        import ray
        from bddmap.dataset.ray_executor import RayExecutor

        def square(x):
            return x * x

        ex = RayExecutor(num_cpus=2, init_kwargs=dict(include_dashboard=False, object_store_memory={RAY_OBJECT_STORE},
                                                      _temp_dir={root!r}))
        res = ex.map_unordered(square, [(i,) for i in range(6)])
        first = next(res)
        print("running", ray.is_initialized(), ray.cluster_resources()["CPU"])
        print("results", sorted([first[1]] + [r for _, r in res]))
        print("after", ray.is_initialized())
    """)
    try:
        p = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, timeout=120,
                           env={k: v for k, v in os.environ.items() if k != "RAY_ADDRESS"})
        assert p.returncode == 0, p.stderr[-2000:]
        assert p.stdout.splitlines()[:3] == ["running True 2.0", "results [0, 1, 4, 9, 16, 25]", "after False"]
        for _ in range(100):  # the raylet, GCS and workers exit within moments of ray.shutdown()
            if not _ray_processes(root):
                break
            time.sleep(0.1)
        assert not _ray_processes(root)
    finally:
        shutil.rmtree(root, ignore_errors=True)


def test_ray_not_installed_is_one_line(source, tmp_path):
    """Without the extra (ray hidden from the interpreter), --executor ray fails with one line, exit 1."""
    script = ("import sys; sys.modules['ray'] = None\n"
              "from bddmap.cli import main\n"
              f"sys.exit(main(['build-dataset', {str(source / 'videos')!r}, {str(source / 'info')!r}, "
              f"'--out', {str(tmp_path / 'ds')!r}, '--executor', 'ray']))")
    p = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, timeout=120)
    assert p.returncode == 1
    assert p.stderr.strip().splitlines() == [
        "bddmap build-dataset: error: --executor ray needs the optional extra: pip install 'bddmap[ray]'"]
    assert not (tmp_path / "ds").exists()  # refused before any work


def test_ray_address_needs_ray_executor(source, tmp_path, capsys):
    assert main(["build-dataset", str(source / "videos"), str(source / "info"), "--out", str(tmp_path / "ds"),
                 "--ray-address", "auto"]) == 2
    assert capsys.readouterr().err.strip().splitlines() == [
        "bddmap build-dataset: error: --ray-address needs --executor ray"]


def test_clips_left_out_of_a_run_keep_their_rows_and_sides(synth_clip, tmp_path):
    """A run over part of the videos (--limit, a video moved away) keeps the other scenes' rows and
    sides; a scene that drops out of the dataset is 'retired' and returns to its side."""
    ds = tmp_path / "ds"
    videos, info = tmp_path / "videos", tmp_path / "info"
    videos.mkdir()
    info.mkdir()
    for seed in (14, 15):  # two straight clips, both accepted with margin (9-16 key frames): one val, one train
        s = synth_clip(seed=seed, scenario="straight", **CLIP)
        shutil.copy(s.video, videos)
        shutil.copy(s.info, info)
    argv = ["build-dataset", str(videos), str(info), "--out", str(ds), "--workers", "1", "--quiet"]
    assert main(argv) == 0
    splits = json.loads((ds / "splits.json").read_text())
    rows = _rows(ds)
    assert len(splits["val"]) == 1 and len(splits["train"]) == 1 and "retired" not in splits
    val_id, train_id = splits["val"][0], splits["train"][0]
    # the val scene's video moved away: its folder is still there, so it stays, row and side
    (videos / f"{val_id}.mov").rename(tmp_path / f"{val_id}.mov")
    assert main(argv) == 0
    kept = json.loads((ds / "splits.json").read_text())
    assert (kept["train"], kept["val"]) == (splits["train"], splits["val"]) and _rows(ds) == rows
    # ... its folder deleted too: it leaves the split, remembered as retired on its side
    shutil.rmtree(ds / "clips" / val_id)
    assert main(argv) == 0
    gone = json.loads((ds / "splits.json").read_text())
    assert gone["val"] == [] and gone["train"] == [train_id] and gone["retired"] == {"train": [], "val": [val_id]}
    assert set(_rows(ds)) == {train_id}
    # back again: val, where it was (a new scene alone would go to train: 10 % of one scene rounds to 0)
    (tmp_path / f"{val_id}.mov").rename(videos / f"{val_id}.mov")
    assert main(argv) == 0
    back = json.loads((ds / "splits.json").read_text())
    assert (back["train"], back["val"]) == (splits["train"], splits["val"]) and "retired" not in back
