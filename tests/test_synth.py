"""bddmap synth: the project's ground truth must really agree with its video and info JSON."""

import dataclasses
import json
import re
from pathlib import Path

import cv2
import numpy as np
import pytest
from shapely.geometry import LineString

from bddmap.core import geometry as G
from bddmap.core import schemas
from bddmap.core.errors import BddmapError
from bddmap.cli import main
from bddmap.synth import SynthConfig, generate, plan, render_frames
from bddmap.synth.gps import gauss_markov, lag1_autocorr
from bddmap.synth.video import VideoWriter, libx264_available

# Keys, key order and value types of the real BDD100K info files (the two fixtures in
# ../shared/fixtures/bdd100k_info agree on all of them); test_info_matches_real_fixture
# re-derives them from the fixtures when those are present.
BDD_TOP = [("locations", list), ("rideID", str), ("timelapse", bool), ("endTime", int), ("gyro", list),
           ("startTime", int), ("filename", str), ("accelerometer", list)]
BDD_FIX = [("course", float), ("timestamp", int), ("latitude", float), ("speed", float), ("longitude", float),
           ("accuracy", float)]
BDD_IMU = [("z", float), ("y", float), ("x", float), ("timestamp", int)]


def load(path):
    return json.loads(open(path, encoding="utf-8").read())


def decode(path):
    cap = cv2.VideoCapture(str(path))
    frames = []
    while True:
        ok, f = cap.read()
        if not ok:
            break
        frames.append(f)
    return frames


def structure(obj, spec):
    return [(k, type(obj[k])) for k in obj] == spec


# ----------------------------------------------------------------------------- files and formats
def test_files_validate_against_schemas(synth_clip):
    r = synth_clip()
    schemas.validate("synth_truth_poses", load(r.poses), r.poses)
    schemas.validate("synth_truth_camera", load(r.camera), r.camera)
    schemas.validate("annotation", load(r.map), r.map)
    schemas.validate("bdd_info", load(r.info), r.info)
    poses = load(r.poses)
    assert poses["n_frames"] == len(poses["frames"]) == r.n_frames == 90
    assert load(r.map)["geo_origin"] == poses["geo_origin"] == load(r.synth)["geo_origin"]


def test_layout_ids_and_video(synth_clip):
    r = synth_clip()
    info = load(r.info)
    assert re.fullmatch(r"[0-9a-f]{32}", info["rideID"])
    assert re.fullmatch(r"[0-9a-f]{8}-[0-9a-f]{4}-[0-9a-f]{4}-[0-9a-f]{4}-[0-9a-f]{12}\.mov", info["filename"])
    cid = info["rideID"][:8] + "-" + info["filename"][:8]
    assert r.clip_id == cid
    root = r.truth_dir.parents[1]
    assert r.video == root / "videos" / f"{cid}.mov" and r.info == root / "info" / f"{cid}.json"
    assert {p.name for p in r.truth_dir.iterdir()} == {"poses.json", "camera.json", "map.json", "synth.json"}
    cap = cv2.VideoCapture(str(r.video))
    assert int(cap.get(cv2.CAP_PROP_FRAME_COUNT)) == r.n_frames
    assert cap.get(cv2.CAP_PROP_FPS) == pytest.approx(30.0)
    assert (cap.get(cv2.CAP_PROP_FRAME_WIDTH), cap.get(cv2.CAP_PROP_FRAME_HEIGHT)) == (320, 180)
    assert len(decode(r.video)) == r.n_frames
    assert r.encoder == "libx264"


def test_info_json_has_the_real_format(synth_clip):
    r = synth_clip(duration=4.0, seed=2)
    info = load(r.info)
    assert structure(info, BDD_TOP)
    assert info["timelapse"] is False and info["endTime"] > info["startTime"] > 1.4e12
    assert all(structure(f, BDD_FIX) for f in info["locations"])
    assert all(structure(g, BDD_IMU) for g in info["gyro"] + info["accelerometer"])
    ts = np.array([f["timestamp"] for f in info["locations"]])
    assert np.all(ts % 1000 == 0) and np.all(np.diff(ts) == 1000)  # whole seconds, 1 Hz
    assert -1000 < ts[0] - info["startTime"] <= 2100  # first fix at/just before or after the start
    for kind in ("gyro", "accelerometer"):
        t = np.array([g["timestamp"] for g in info[kind]])
        assert np.all(np.diff(t) == 20) and info["startTime"] <= t[0] < info["startTime"] + 20
        assert abs(len(t) - 50 * (info["endTime"] - info["startTime"]) / 1000) <= 2
    acc = np.array([[a["x"], a["y"], a["z"]] for a in info["accelerometer"]])
    assert np.median(np.linalg.norm(acc, axis=1)) == pytest.approx(1.0, abs=0.05)  # in g, gravity included
    assert all(0 <= f["course"] < 360 and f["speed"] >= 0 and f["accuracy"] > 0 for f in info["locations"])


def test_info_matches_real_fixture(synth_clip, bdd_info_dir):
    real = load(bdd_info_dir / "06d501fd-a9ffc960.json")
    ours = load(synth_clip().info)
    assert [(k, type(v)) for k, v in ours.items()] == [(k, type(v)) for k, v in real.items()]
    assert [(k, type(v)) for k, v in ours["locations"][0].items()] == [(k, type(v)) for k, v in real["locations"][0].items()]
    for kind in ("gyro", "accelerometer"):
        assert list(ours[kind][0]) == list(real[kind][0])


def test_gps_speed_and_course_are_noisy_truth(synth_clip):
    r = synth_clip(duration=4.0, seed=2)
    info, poses = load(r.info), load(r.poses)["frames"]
    t = np.array([p["t"] for p in poses])
    for f in info["locations"]:
        tf = (f["timestamp"] - info["startTime"]) / 1000.0
        if not 0 <= tf <= t[-1]:
            continue
        v = np.interp(tf, t, [p["speed"] for p in poses])
        assert abs(f["speed"] - v) < 0.6
        if v > 3:
            yaw = np.interp(tf, t, np.unwrap([p["yaw"] for p in poses]))
            dc = (f["course"] - float(G.course_from_yaw(yaw)) + 180) % 360 - 180
            assert abs(dc) < 10


def test_camera_truth(synth_clip):
    r = synth_clip(roll_deg=2.5, width=640, height=360, duration=1.0)
    cam = load(r.camera)
    assert cam["focal"] == pytest.approx(700 * 640 / 1280)
    K = np.array(cam["K"])
    assert K[0, 2] == pytest.approx(319.5) and K[1, 2] == pytest.approx(179.5)
    assert abs(cam["yaw_deg"]) <= 4 and -4 <= cam["pitch_deg"] <= 4 and cam["roll_deg"] == pytest.approx(2.5)
    assert cam["roll"] == pytest.approx(np.radians(2.5)) and 1.2 <= cam["camera_height"] <= 1.6
    assert 0 <= cam["hood_rows"] <= 0.15 * 360 + 1
    np.testing.assert_allclose(
        cam["camera_from_ego"], G.camera_from_ego(cam["yaw"], cam["pitch"], cam["roll"], cam["camera_height"]), atol=1e-12
    )


# ----------------------------------------------------------------------------- the video agrees with the truth
def _paint_samples(ann):
    """(points (N, 2), kind, reference dark points (N, 2)) from the truth map: solid-line points,
    dash centres, double-yellow line centres and zebra stripe centres, each with a nearby
    asphalt point (0.6 m aside from a line, or the gap between two stripes)."""
    pts, kinds, dark = [], [], []
    for e in ann["elements"]:
        a, g = e["attributes"], e["geometry"]
        if e["class"] == "divider":
            ln = LineString(g["coordinates"])
            if a["style"] == "dashed":
                ds = np.arange(a["phase_m"] + a["dash_m"] / 2, ln.length - 1, a["dash_m"] + a["gap_m"])
            else:
                ds = np.arange(0.5, ln.length - 0.5, 0.5)
            for d in ds:
                p0, p1 = np.array(ln.interpolate(d - 0.05).coords[0]), np.array(ln.interpolate(d + 0.05).coords[0])
                c, tan = (p0 + p1) / 2, (p1 - p0) / np.linalg.norm(p1 - p0)
                nrm = np.array([-tan[1], tan[0]])
                off = [0.0] if a["style"] != "double" else [-(a["width"] + a["separation"]) / 2, (a["width"] + a["separation"]) / 2]
                for o in off:
                    side = 1.0 if o >= 0 else -1.0
                    pts.append(c + o * nrm)
                    dark.append(c + (o + side * 0.6) * nrm)
                    kinds.append(a["style"])
        elif e["class"] == "ped_crossing":
            q = np.array(g["coordinates"][0])
            centre = q.mean(axis=0)
            across = (q[0] - q[-1]) / np.linalg.norm(q[0] - q[-1])
            step = a["stripe_width"] + a["stripe_gap"]
            for k in range(-(a["n_stripes"] // 2) + 1, a["n_stripes"] // 2):
                pts.append(centre + k * step * across)
                dark.append(centre + (k + 0.5) * step * across)
                kinds.append("zebra")
    return np.array(pts), np.array(kinds), np.array(dark)


def _sample(frames, poses, cam, world_pts, near=4.0, far=12.0, every=5):
    """Gray values at the projections of world points (truth frame) in frames 0, every, ...;
    returns {point index: [values]} for points ``near``..``far`` m ahead, inside the image,
    below the horizon and above the hood."""
    K, C = np.array(cam["K"]), np.array(cam["camera_from_ego"])
    W, H, hood = cam["width"], cam["height"], cam["hood_rows"]
    out = []
    for i in range(0, len(frames), every):
        gray = cv2.cvtColor(frames[i], cv2.COLOR_BGR2GRAY).astype(float)
        p = poses[i]
        ego = G.transform_points(np.linalg.inv(G.world_from_ego([p["x"], p["y"], p["yaw"]])), world_pts)
        ok = (ego[:, 0] > near) & (ego[:, 0] < far)
        uv, _ = G.project_ego_points(K, C, np.c_[ego, np.zeros(len(ego))])
        ok &= (uv[:, 0] >= 2) & (uv[:, 0] <= W - 3) & (uv[:, 1] >= 2) & (uv[:, 1] <= H - hood - 3)
        for j in np.flatnonzero(ok):
            u, v = np.round(uv[j]).astype(int)
            out.append((i, j, gray[v, u]))
    return out


def _agreement(r):
    frames = decode(r.video)
    poses, cam, ann = load(r.poses)["frames"], load(r.camera), load(r.map)
    pts, kinds, dark = _paint_samples(ann)
    bright = {(i, j): v for i, j, v in _sample(frames, poses, cam, pts)}
    darkv = {(i, j): v for i, j, v in _sample(frames, poses, cam, dark)}
    both = [k for k in bright if k in darkv]
    return both, bright, darkv, kinds


@pytest.mark.parametrize("roll", [0.0, 3.0])
def test_video_agrees_with_truth_lines(synth_clip, roll):
    # a straight road with at least two lanes per direction (dashed lines), nothing occluding
    seed = next(s for s in range(100) if plan(SynthConfig(seed=s, scenario="straight", duration=3.0)).world.spine.n_fwd >= 2)
    r = synth_clip(seed=seed, scenario="straight", width=640, height=360, vehicles=0, shadows=False,
                   lane_changes=False, stops=False, roll_deg=roll)
    both, bright, darkv, kinds = _agreement(r)
    kind_of = {k: kinds[k[1]] for k in both}
    assert {"solid", "dashed"} <= set(kind_of.values()), set(kind_of.values())
    ok = [bright[k] > darkv[k] + 35 for k in both]
    assert len(both) > 50 and np.mean(ok) > 0.95, (len(both), np.mean(ok))
    assert np.median([bright[k] for k in both]) > 140
    assert np.median([darkv[k] for k in both]) < np.median([bright[k] for k in both]) - 60
    # the truth map is in the pipeline's world frame: the ego's own lane centre ahead is plain asphalt
    frames, cam = decode(r.video), load(r.camera)
    K, C = np.array(cam["K"]), np.array(cam["camera_from_ego"])
    uv, _ = G.project_ego_points(K, C, np.array([[6.0, 0, 0], [9.0, 0, 0]]))
    lane = [cv2.cvtColor(f, cv2.COLOR_BGR2GRAY)[int(round(v)), int(round(u))] for f in frames[::10] for u, v in uv]
    assert np.median(lane) < np.median([bright[k] for k in both]) - 60


def test_video_agrees_with_truth_crossings(synth_clip):
    seed = next(s for s in range(100) if plan(SynthConfig(seed=s, scenario="intersection", duration=4.0, stops=True)).drive.lon.start_from_rest)
    r = synth_clip(seed=seed, scenario="intersection", width=640, height=360, duration=4.0, vehicles=0, shadows=False, stops=True)
    both, bright, darkv, kinds = _agreement(r)
    zebra = [k for k in both if kinds[k[1]] == "zebra"]
    assert len(zebra) >= 10
    assert np.mean([bright[k] > darkv[k] + 35 for k in zebra]) > 0.9


def test_video_agrees_with_truth_default_clip(synth_clip):
    """With shadows, vehicles and worn paint the paint is still brighter than the asphalt beside it."""
    r = synth_clip(seed=11, width=640, height=360)
    both, bright, darkv, kinds = _agreement(r)
    assert len(both) > 30
    assert np.mean([bright[k] > darkv[k] + 20 for k in both]) > 0.75


# ----------------------------------------------------------------------------- determinism
def test_deterministic_per_seed(tmp_path):
    cfg = SynthConfig(seed=7, duration=2.0, width=256, height=144, quirk_repeat=True)
    a, b = generate(tmp_path / "a", cfg), generate(tmp_path / "b", cfg)
    for name in ("poses", "camera", "map", "synth"):
        assert getattr(a, name).read_bytes() == getattr(b, name).read_bytes()
    assert a.info.read_bytes() == b.info.read_bytes()
    fa, fb = decode(a.video), decode(b.video)
    assert len(fa) == len(fb) == 60 and all(np.array_equal(x, y) for x, y in zip(fa, fb))
    assert plan(SynthConfig(seed=8, duration=2.0)).clip_id != a.clip_id


@pytest.mark.skipif(not libx264_available(), reason="PyAV without libx264")
def test_encoder_gives_the_same_bytes_every_time(tmp_path):
    """The same frames encoded five times in one process give one file.  With x264's macroblock
    tree on, the AVX-512 build in PyAV's wheels gave 2-5 different files here for these frames
    (an 11 s clip at 192x108), which moved a test clip's calibration across its threshold."""
    frames = list(render_frames(plan(SynthConfig(seed=11, scenario="straight", duration=11.0, width=192, height=108, vehicles=0))))
    files = set()
    for k in range(5):
        with VideoWriter(tmp_path / f"{k}.mov", 192, 108, 30, "libx264", "veryfast", 23) as vw:
            for f in frames:
                vw.write(f)
        files.add((tmp_path / f"{k}.mov").read_bytes())
    assert len(files) == 1


# ----------------------------------------------------------------------------- GPS
def test_gauss_markov_model():
    e = gauss_markov(np.random.default_rng(0), 20000, 1.0, 2.5, 30.0)
    assert e.std(axis=0) == pytest.approx([2.5, 2.5], rel=0.15)
    assert lag1_autocorr(e[:, 0]) == pytest.approx(np.exp(-1 / 30), abs=0.01)


def test_gps_error_statistics_match_config():
    sigma, tau = 3.0, 20.0
    errs, lag1, steps = [], [], []
    for seed in range(6):
        p = plan(SynthConfig(seed=seed, duration=120.0, scenario="straight", gps_sigma=sigma, gps_tau=tau))
        e = p.gps.applied_error
        errs.append(e - e.mean(axis=0) * 0)
        lag1 += [lag1_autocorr(e[:, 0]), lag1_autocorr(e[:, 1])]
        steps.append(np.diff(e, axis=0))
    e = np.concatenate(errs)
    assert sigma / 1.6 < e.std() < sigma * 1.6, e.std()
    assert np.mean(lag1) > 0.8  # correlated, not white noise (white: ~0)
    assert np.concatenate(steps).std() < 0.5 * sigma  # fix-to-fix changes are small


def test_gps_error_in_truth_is_what_the_info_json_reports(synth_clip):
    r = synth_clip(duration=4.0, seed=2)
    info, poses, syn = load(r.info), load(r.poses), load(r.synth)
    geo = G.GeoOrigin.from_json(poses["geo_origin"])
    first = info["locations"][0]
    assert (geo.latitude, geo.longitude) == (first["latitude"], first["longitude"])  # world origin = first fix
    fr = poses["frames"]
    t = np.array([p["t"] for p in fr])
    fixes = {f["timestamp"]: f for f in syn["gps"]["fixes"]}
    n = 0
    for loc in info["locations"]:
        tf = (loc["timestamp"] - info["startTime"]) / 1000.0
        if not 0 <= tf <= t[-1]:
            continue
        x, y, _ = geo.world_from_geo(loc["latitude"], loc["longitude"])
        tx, ty = np.interp(tf, t, [p["x"] for p in fr]), np.interp(tf, t, [p["y"] for p in fr])
        f = fixes[loc["timestamp"]]
        assert float(x) - tx == pytest.approx(f["east"], abs=0.02)
        assert float(y) - ty == pytest.approx(f["north"], abs=0.02)
        n += 1
    assert n >= 3
    st = syn["gps"]["stats"]
    assert syn["gps"]["sigma_m"] == 2.5 and st["n_fixes"] == len(info["locations"])


def test_gps_quirks():
    base = dict(duration=30.0, scenario="straight")
    p = plan(SynthConfig(seed=3, quirk_repeat=True, **base))
    loc = p.info()["locations"]
    rep = [k for k in range(1, len(loc)) if (loc[k]["latitude"], loc[k]["longitude"]) == (loc[k - 1]["latitude"], loc[k - 1]["longitude"])]
    assert len(rep) >= 2 and rep == list(np.flatnonzero(p.gps.repeated))
    p = plan(SynthConfig(seed=3, quirk_dropout=True, **base))
    gaps = np.diff([f["timestamp"] for f in p.info()["locations"]])
    assert sorted(set(gaps.tolist()))[-1] in (4000, 5000, 6000, 7000) and (gaps > 1000).sum() == 1
    # course frozen while stopped (default), moving otherwise
    p = plan(SynthConfig(seed=3, stops=True, **base))
    assert p.drive.lon.stop is not None
    info = p.info()
    t = [(f["timestamp"] - info["startTime"]) / 1000 for f in info["locations"]]
    v = p.drive.lon.v_at(t)
    c = [f["course"] for f in info["locations"]]
    stopped = [k for k in range(1, len(c)) if v[k] < 0.5]
    assert stopped and all(c[k] == c[k - 1] for k in stopped)
    p = plan(SynthConfig(seed=3, stops=True, course_freeze=False, **base))
    c = [f["course"] for f in p.info()["locations"]]
    assert any(c[k] != c[k - 1] for k in stopped)


# ----------------------------------------------------------------------------- scenarios
def _circumradii(coords, spacing=5.0):
    ln = LineString(coords)
    d = np.arange(0, ln.length, spacing)
    p = np.array([ln.interpolate(x).coords[0] for x in d])
    a, b, c = p[:-2], p[1:-1], p[2:]
    ab, bc, ca = (np.linalg.norm(x, axis=1) for x in (b - a, c - b, a - c))
    area2 = np.abs((b - a)[:, 0] * (c - a)[:, 1] - (b - a)[:, 1] * (c - a)[:, 0])
    with np.errstate(divide="ignore"):
        return ab * bc * ca / (2 * area2)


@pytest.mark.parametrize("seed", range(4))
def test_scenario_curve_radius(seed):
    p = plan(SynthConfig(seed=seed, scenario="curve", duration=20.0))
    arcs = p.world.spine.path.arcs()
    assert arcs and all(40 <= a["radius"] <= 400 for a in arcs)
    radii = np.concatenate([_circumradii(np.asarray(g.coords)) for cls, g, a in p.world.elements
                            if cls == "divider" and a["road"] == "spine"])
    assert radii.min() >= 40  # no line bends more sharply than the tightest allowed curve
    curved = radii[radii < 1000]  # straight parts have ~infinite radius
    assert len(curved) > 3 and 40 <= np.median(curved) <= 400


def test_scenario_variety():
    p = plan(SynthConfig(seed=0, scenario="mixed", duration=3.0))
    classes = [c for c, _, _ in p.world.elements]
    assert len(p.world.junctions) >= 1 and classes.count("ped_crossing") >= 4 and p.world.spine.path.arcs()
    assert {"divider", "boundary"} <= set(classes)
    p = plan(SynthConfig(seed=0, scenario="straight", duration=3.0))
    assert not p.world.junctions and not p.world.spine.path.arcs()
    assert [c for c, _, _ in p.world.elements].count("ped_crossing") == 0
    p = plan(SynthConfig(seed=0, scenario="intersection", duration=3.0))
    assert len(p.world.junctions) == 1 and not p.world.spine.path.arcs()
    lanes = {r.n_fwd + r.n_back for s in range(12) for r in [plan(SynthConfig(seed=s, duration=3.0)).world.spine]}
    assert lanes <= {2, 3, 4} and len(lanes) >= 2
    for s in range(12):
        w = plan(SynthConfig(seed=s, duration=3.0)).world.spine.lane_width
        assert 3.0 <= w <= 3.7


def test_drive_speed_profile_and_poses():
    p = plan(SynthConfig(seed=4, duration=40.0, stops=True, scenario="intersection"))
    v = p.speed
    assert v.max() <= 20.0 and v.min() >= 0 and (v < 0.01).any()
    step = np.linalg.norm(np.diff(p.poses_internal[:, :2], axis=0), axis=1)
    np.testing.assert_allclose(step, (v[1:] + v[:-1]) / 2 / 30, atol=0.01)
    heading = np.arctan2(*np.diff(p.poses_internal[:, :2], axis=0).T[::-1])
    moving = step > 0.1
    dyaw = (heading - p.poses_internal[:-1, 2] + np.pi) % (2 * np.pi) - np.pi
    assert np.abs(dyaw[moving]).max() < 0.02  # the car drives where it points


# ----------------------------------------------------------------------------- CLI
@pytest.mark.parametrize("argv", [["--size", "0x0"], ["--duration", "-1"], ["--duration", "abc"], ["--scenario", "moon"]])
def test_cli_usage_errors_exit_2(tmp_path, capsys, argv):
    with pytest.raises(SystemExit) as e:
        main(["synth", str(tmp_path / "out"), *argv])
    assert e.value.code == 2
    err = capsys.readouterr().err
    assert "Traceback" not in err
    assert len([ln for ln in err.splitlines() if "error:" in ln]) == 1 and len(err.strip().splitlines()) <= 2
    assert not (tmp_path / "out").exists()


def test_cli_unwritable_out_exits_1(tmp_path, capsys):
    blocker = tmp_path / "file"
    blocker.write_text("x")
    rc = main(["synth", str(blocker / "out"), "--duration", "1", "--size", "64x48", "--quiet"])
    err = capsys.readouterr().err
    assert rc == 1 and "Traceback" not in err
    lines = err.strip().splitlines()
    assert len(lines) == 1 and str(blocker / "out") in lines[0]


def test_cli_writes_and_reports(tmp_path, capsys):
    out = tmp_path / "out"
    rc = main(["synth", str(out), "--seed", "3", "--duration", "1", "--size", "256x144", "--scenario", "curve", "--quiet"])
    assert rc == 0
    text = capsys.readouterr().out
    (video,) = (out / "videos").glob("*.mov")
    assert str(video) in text and str(out / "info") in text and str(out / "truth") in text and " s" in text
    syn = load(next((out / "truth").glob("*/synth.json")))
    assert syn["seed"] == 3 and syn["scenario"] == "curve" and syn["config"]["width"] == 256
    # an existing clip is not overwritten unless asked to
    rc = main(["synth", str(out), "--seed", "3", "--duration", "1", "--size", "256x144", "--scenario", "curve", "--quiet"])
    assert rc == 1 and "--force" in capsys.readouterr().err
    assert main(["synth", str(out), "--seed", "3", "--duration", "1", "--size", "256x144", "--scenario", "curve", "--quiet", "--force"]) == 0


def test_a_failed_clip_leaves_nothing_behind(tmp_path, monkeypatch):
    import bddmap.core.annotation

    cfg = SynthConfig(seed=5, duration=1.0, width=128, height=72)
    real = bddmap.core.annotation.save_annotation

    def disk_full(*a, **k):  # fails after the video, info, poses and camera are written
        raise OSError(28, "No space left on device")

    monkeypatch.setattr(bddmap.core.annotation, "save_annotation", disk_full)
    with pytest.raises(OSError):
        generate(tmp_path, cfg)
    assert [p for p in tmp_path.rglob("*") if p.is_file()] == []  # no half clip (and no temp files)
    monkeypatch.setattr(bddmap.core.annotation, "save_annotation", real)
    r = generate(tmp_path, cfg)  # so a rerun is not refused as "already exists"
    before = {p: p.read_bytes() for p in tmp_path.rglob("*") if p.is_file()}
    assert len(before) == 6
    # --force: failing after the new video replaced the old one removes the whole clip ...
    monkeypatch.setattr(bddmap.core.annotation, "save_annotation", disk_full)
    with pytest.raises(OSError):
        generate(tmp_path, cfg, overwrite=True)
    assert not r.video.exists() and not r.synth.exists() and not r.info.exists()
    # ... failing before anything was written keeps the old clip
    monkeypatch.setattr(bddmap.core.annotation, "save_annotation", real)
    generate(tmp_path, cfg)
    import bddmap.synth.video

    def broken_encoder(*a, **k):
        raise OSError("encoder unavailable")

    monkeypatch.setattr(bddmap.synth.video, "VideoWriter", broken_encoder)
    with pytest.raises(OSError):
        generate(tmp_path, cfg, overwrite=True)
    assert {p: p.read_bytes() for p in tmp_path.rglob("*") if p.is_file()} == before


def test_mp4v_fallback(tmp_path):
    r = generate(tmp_path, SynthConfig(seed=1, duration=1.0, width=256, height=144, encoder="mp4v"))
    cap = cv2.VideoCapture(str(r.video))
    assert r.encoder == "mp4v" and int(cap.get(cv2.CAP_PROP_FRAME_COUNT)) == 30
    assert cap.get(cv2.CAP_PROP_FPS) == pytest.approx(30.0)


def test_config_rejects_bad_values():
    from bddmap.core.errors import BddmapError

    with pytest.raises(BddmapError, match="width"):
        SynthConfig(width=0).check()
    with pytest.raises(BddmapError, match="unknown key"):
        SynthConfig.from_json({"seed": 1, "colour": "red"})
    assert SynthConfig.from_json(SynthConfig(seed=4).to_json()) == SynthConfig(seed=4)


def test_real_phone_gps_and_focal_options_change_only_what_they_name():
    """--gps-speed-bias / --gps-lag / --gps-freeze / --focal on the plan of one seed: each changes
    what it names by the amount it names, and nothing else."""
    base = SynthConfig(seed=11, duration=14.0, width=256, height=144, scenario="straight", vehicles=0, stops=False)
    p0 = plan(base)
    g0 = p0.gps
    biased = plan(dataclasses.replace(base, gps_speed_bias=0.05)).gps
    assert np.allclose(biased.speed, g0.speed * 1.05) and np.array_equal(biased.lat, g0.lat)
    lagged = plan(dataclasses.replace(base, gps_lag=1.5)).gps
    moved = np.hypot(*(np.array(p0.true_origin.world_from_geo(lagged.lat, lagged.lon)[:2])
                       - np.array(p0.true_origin.world_from_geo(g0.lat, g0.lon)[:2])))
    fast = g0.speed > 3
    assert fast.sum() >= 5 and np.allclose(moved[fast], 1.5 * g0.speed[fast], rtol=0.15)
    frozen = plan(dataclasses.replace(base, gps_freeze=True)).gps
    assert 2 <= len(frozen.frozen) <= 5
    k = [int(i) for i in np.flatnonzero(np.isin(frozen.timestamps, frozen.frozen))]
    assert all(frozen.lat[i] == frozen.lat[i - 1] and frozen.speed[i] > 3 for i in k)
    assert np.array_equal(np.delete(frozen.lat, k), np.delete(g0.lat, k))
    cam = plan(dataclasses.replace(base, focal_px=180.0)).camera
    assert cam.focal == 180.0 and cam.K[0, 0] == 180.0 and p0.camera.focal == 700.0 * 256 / 1280
    with pytest.raises(BddmapError, match="gps_speed_bias"):
        dataclasses.replace(base, gps_speed_bias=0.9).check()


def test_real_phone_options_on_the_command_line_are_recorded_in_the_truth(tmp_path):
    assert main(["synth", str(tmp_path), "--seed", "2", "--duration", "1", "--size", "128x72", "--gps-speed-bias",
                 "-0.05", "--gps-lag", "2", "--gps-freeze", "--focal", "60", "--quiet"]) == 0
    truth = json.loads(next(tmp_path.glob("truth/*/synth.json")).read_text())
    c = truth["config"]
    assert (c["gps_speed_bias"], c["gps_lag"], c["gps_freeze"], c["focal_px"]) == (-0.05, 2.0, True, 60.0)
    assert truth["gps"]["lag_s"] == 2.0 and truth["gps"]["speed_bias"] == -0.05
    assert json.loads(next(tmp_path.glob("truth/*/camera.json")).read_text())["focal"] == 60.0


def test_no_edge_lines_removes_only_the_edge_lines():
    """--no-edge-lines: the solid edge lines are neither painted nor in the truth; every other element
    (dashed lines with their phases, the centre line, curbs, crossings) is the default world's."""
    base = SynthConfig(seed=5, duration=6.0, width=256, height=144, scenario="intersection", vehicles=0)
    w0 = plan(base).world
    w1 = plan(dataclasses.replace(base, edge_lines=False)).world

    def key(e):
        cls, geom, attrs = e
        return cls, round(geom.length, 3), json.dumps(attrs, sort_keys=True)

    solid = [e for e in w0.elements if e[0] == "divider" and e[2].get("style") == "solid"]
    assert solid and not [e for e in w1.elements if e[0] == "divider" and e[2].get("style") == "solid"]
    assert sorted(map(key, w1.elements)) == sorted(key(e) for e in w0.elements if e not in solid)
    assert sum(e[0] == "boundary" for e in w1.elements) >= 2  # the curbs bound the road instead


def test_real_footage_options_change_only_what_they_name():
    """--light-shoulder widens the spine's shoulder and paves it lighter (the boundary moves out to
    the new curb, the lane lines stay); --paint-wear sets the wear; --parked adds parked cars on the
    right curb and leaves the other vehicles as they were."""
    base = SynthConfig(seed=5, duration=8.0, width=256, height=144, scenario="straight", vehicles=2)
    p0 = plan(base)
    p1 = plan(dataclasses.replace(base, light_shoulder=True, paint_wear=0.7, parked=2))
    s0, s1 = p0.world.spine, p1.world.spine
    assert 1.5 <= s1.shoulder <= 2.5 and s1.right_edge == s0.right_edge and s1.curb_right < s0.curb_right
    assert 1.3 <= p1.world.style["shoulder_light"] <= 1.5 and p1.world.style["paint_wear"] == 0.7
    assert p1.world.layers["shoulder_light"] and not p0.world.layers["shoulder_light"]
    div = lambda p: sorted(round(g.length, 3) for c, g, _ in p.world.elements if c == "divider")  # noqa: E731
    assert div(p1) == div(p0)
    # the truth's boundary is the new curb: as far outside the right edge line as the shoulder is wide
    right_edge_line = next(g for c, g, a in p1.world.elements if c == "divider" and a.get("offset") == round(s1.right_edge, 4))
    bnd = [g for c, g, _ in p1.world.elements if c == "boundary"]
    mid = right_edge_line.interpolate(0.5, normalized=True)
    assert min(b.distance(mid) for b in bnd) == pytest.approx(s1.shoulder, abs=0.05)
    parked = [v for v in p1.vehicles if v.kind == "parked"]
    assert len(parked) == 2 and all(v.offset == s1.curb_right and v.s[0] == v.s[-1] for v in parked)
    assert [v.summary() for v in p1.vehicles if v.kind != "parked"] == [v.summary() for v in p0.vehicles]
    # on the default narrow shoulder a parked car stands further out: at most 0.2 m past the edge line
    p2 = plan(dataclasses.replace(base, parked=3))
    parked = [v for v in p2.vehicles if v.kind == "parked"]
    assert parked and all(v.offset + v.width / 2 <= p2.world.spine.right_edge + 0.2 + 1e-9 for v in parked)
    with pytest.raises(BddmapError, match="paint_wear"):
        dataclasses.replace(base, paint_wear=1.5).check()


@pytest.mark.skipif(not libx264_available(), reason="PyAV without libx264")
def test_the_truth_names_the_encoding_and_caches_remake_other_clips(tmp_path):
    """``synth.json`` records x264's parameters; ``is_current`` (what the benches' ``--cache``
    asks before reusing a clip) is false for a clip encoded otherwise, and ``cached_clip`` makes
    such a clip again."""
    import argparse

    from bddmap.synth import is_current
    from bddmap.synth.options import cached_clip
    from bddmap.synth.video import X264_PARAMS

    args = argparse.Namespace(size=(192, 108), duration=2.0)
    rec = cached_clip(tmp_path, 3, "straight", args)
    doc = json.loads(Path(rec["synth"]).read_text())
    assert doc["video"]["x264_params"] == X264_PARAMS and is_current(rec["synth"])
    video = Path(rec["video"])
    first = video.stat().st_mtime_ns
    assert cached_clip(tmp_path, 3, "straight", args) == rec and video.stat().st_mtime_ns == first  # reused
    del doc["video"]["x264_params"]  # as a clip of an older bddmap
    Path(rec["synth"]).write_text(json.dumps(doc))
    assert not is_current(rec["synth"]) and not is_current(tmp_path / "missing.json")
    again = cached_clip(tmp_path, 3, "straight", args)
    assert again["clip_id"] == rec["clip_id"] and is_current(again["synth"])
    assert Path(again["video"]).stat().st_mtime_ns != first  # made again
