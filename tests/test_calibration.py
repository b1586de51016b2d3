"""bddmap.calibration.stage and ``bddmap calibrate``: closed loops with geometry, rendered clips,
lanes files, rejections."""

import json
import math
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
from conftest import calibration_inputs, write_road_video, write_straight_info

from bddmap.core import geometry as G
from bddmap.calibration.bev_solve import bev_line_angles, bev_residuals, ground_line, solve_closed_form, solve_key_frame
from bddmap.calibration.config import CalibrationConfig
from bddmap.calibration.hood import estimate_hood
from bddmap.calibration.odometry import quality_warnings
from bddmap.calibration.stage import calibrate
from bddmap.cli import main
from bddmap.core.errors import RejectedClip
from bddmap.calibration.lanes import FrameLanes, LaneLine, lanes_to_json
from bddmap.core.schemas import validate

W, H = 640, 360
TRUTH = dict(yaw=math.radians(2.3), pitch=math.radians(1.7), camera_height=1.45)


def image_line(K, T, y):
    uv, _ = G.project_ego_points(K, T, np.array([[5.0, y, 0.0], [40.0, y, 0.0]]))
    return np.cross(np.r_[uv[0], 1.0], np.r_[uv[1], 1.0])


def lanes_of(yaw, pitch, h, n=120, size=(W, H), lane_width=3.6, offset=lambda i: 0.0, step=1, heading=0.0, speed=10.0, fps=10.0):
    """Per-frame ego-lane polylines projected from a known mount (what a perfect detector gives).

    ``offset(i)``: the lane centre's ego y at frame i; ``heading``: the car's heading
    relative to the lane (rad, CCW), the car then drifting left at ``speed * tan(heading)``.
    """
    K = G.image_from_camera(700.0 * size[0] / 1280.0, *size)
    T = G.camera_from_ego(yaw, pitch, 0.0, h)
    out = {}
    xs = np.linspace(4.0, 40.0, 10)
    c, s_ = math.cos(-heading), math.sin(-heading)
    for i in range(0, n, step):
        lines = []
        centre = offset(i) - speed * i / fps * math.tan(heading)
        for y, side in ((centre + lane_width / 2, "left"), (centre - lane_width / 2, "right")):
            road = np.c_[xs, np.full_like(xs, y)]  # lane frame, origin under the camera
            ego = road @ np.array([[c, s_], [-s_, c]])  # rotate by -heading into the car's frame
            uv, _ = G.project_ego_points(K, T, np.c_[ego, np.zeros(len(xs))])
            lines.append(LaneLine(uv, 0.9, "dashed", side))
        out[i] = FrameLanes(i, tuple(lines), 0.9)
    return out


def straight_trajectory(n=120, fps=10.0, speed=10.0):
    from bddmap.core.products import Trajectory

    t = np.arange(n) / fps
    return Trajectory(fps=fps, start_ms=0.0, origin=G.GeoOrigin(40.0, -74.0), t=t, x=speed * t, y=np.zeros(n),
                      yaw=np.zeros(n), speed=np.full(n, speed), moving=np.ones(n, bool))


# ------------------------------------------------------------------ the paper's procedure
def test_paper_procedure_equals_the_vanishing_point_and_leaves_lines_parallel_and_symmetric():
    rng = np.random.default_rng(0)
    K = G.image_from_camera(700.0, 1280, 720)
    for _ in range(50):
        yaw, pitch = np.radians(rng.uniform(-10, 10, 2))
        h, off, lw = rng.uniform(1.0, 2.0), rng.uniform(-1, 1), rng.uniform(2.8, 3.8)
        T = G.camera_from_ego(yaw, pitch, 0.0, h)
        ll, lr = image_line(K, T, off + lw / 2), image_line(K, T, off - lw / 2)
        y1, p1, rounds = solve_key_frame(ll, lr, K)
        y2, p2 = solve_closed_form(ll, lr, K)
        assert abs(y1 - yaw) < 1e-9 and abs(p1 - pitch) < 1e-9
        assert abs(y2 - yaw) < 1e-9 and abs(p2 - pitch) < 1e-9
        assert rounds <= 4
        r = bev_residuals(ll, lr, K, y1, p1)
        assert abs(r["parallel_deg"]) < 1e-7 and abs(r["axis_deg"]) < 1e-7
        assert r["width_h1"] * h == pytest.approx(lw, rel=1e-9)
        # a wrong pitch leaves the lines converging: the criterion sees it
        assert abs(bev_residuals(ll, lr, K, y1, p1 + 0.01)["parallel_deg"]) > 0.05
        # the fast BEV angles are the ground lines' directions
        for y, p in ((0.0, 0.0), (yaw, pitch), (0.1, -0.05)):
            fast = bev_line_angles(ll, lr, K, y, p)
            slow = [math.atan2(-g[0] * np.sign(g[1] or 1.0), abs(g[1])) for g in (ground_line(ll, K, y, p), ground_line(lr, K, y, p))]
            np.testing.assert_allclose(fast, slow, atol=1e-12)


def test_estimate_hood_finds_the_static_band():
    rng = np.random.default_rng(1)
    frames = []
    for _ in range(6):
        f = rng.integers(60, 200, (200, 320)).astype(np.uint8)
        f[170:] = 30
        f[160:, :40] = 30  # a hood edge higher at one side counts from its highest point
        frames.append(f)
    assert 156 <= estimate_hood(frames) <= 160  # moved up by 1 % of the height to be safe
    still = [np.full((200, 320), 90, np.uint8)] * 6
    assert estimate_hood(still) is None


# ------------------------------------------------------------------ rendered clips
@pytest.fixture(scope="module")
def road_clip(tmp_path_factory):
    """A 12 s rendered 640x360 clip at 10 fps of known mount + a matching straight-drive info."""
    d = tmp_path_factory.mktemp("road")
    video = write_road_video(d / "road.mov", n_frames=120, fps=10, size=(W, H), hood_rows=20, **TRUTH)
    info = write_straight_info(d / "road.json", 12.0)
    return video, info


def test_calibrate_recovers_a_rendered_extrinsic(road_clip):
    video, _ = road_clip
    cal = calibrate(video, config=CalibrationConfig())  # no trajectory: every frame is a candidate
    assert abs(cal.yaw - TRUTH["yaw"]) < math.radians(0.3)
    assert abs(cal.pitch - TRUTH["pitch"]) < math.radians(0.3)
    assert cal.camera_height == pytest.approx(TRUTH["camera_height"], rel=0.03)
    assert cal.roll == 0.0
    assert H - 20 - 6 <= cal.hood_v <= H - 20  # never below the hood (1 % margin)
    assert cal.spread["n_inliers"] >= 5
    assert cal.residuals["parallel_deg_median"] < 0.3
    assert cal.method["frames_decoded"] <= 0.2 * 120  # only key-frame candidates are decoded
    np.testing.assert_allclose(cal.camera_from_ego, G.camera_from_ego(cal.yaw, cal.pitch, 0.0, cal.camera_height))


def test_cli_calibrate_writes_a_valid_calibration_and_skips_when_up_to_date(road_clip, tmp_path, capsys):
    video, info = road_clip
    out = tmp_path / "clip"
    assert main(["calibrate", str(video), "--info", str(info), "--out", str(out), "--quiet"]) == 0
    line = capsys.readouterr().out.strip()
    assert "calibration written" in line and "key frames agree" in line and len(line.splitlines()) == 1
    doc = json.loads((out / "calibration.json").read_text())
    validate("calibration", doc)
    assert doc["image_size"] == [W, H]
    np.testing.assert_allclose(doc["K"], G.image_from_camera(350.0, W, H))
    assert abs(doc["yaw_deg"] - math.degrees(TRUTH["yaw"])) < 0.3
    assert abs(doc["pitch_deg"] - math.degrees(TRUTH["pitch"])) < 0.3
    assert doc["camera_height"] == pytest.approx(TRUTH["camera_height"], rel=0.03)
    assert set(doc["key_frames"]) <= {k["index"] for k in doc["key_frame_estimates"]}
    np.testing.assert_allclose(doc["camera_from_ego"], G.camera_from_ego(doc["yaw"], doc["pitch"], 0.0, doc["camera_height"]), atol=1e-7)
    assert json.loads((out / "clip.json").read_text())["status"] == "accepted"
    assert main(["calibrate", str(video), "--info", str(info), "--out", str(out), "--quiet"]) == 0
    assert "up to date" in capsys.readouterr().out
    # a known height replaces the lane-width prior
    assert main(["calibrate", str(video), "--info", str(info), "--out", str(out), "--quiet", "--height", "1.3"]) == 0
    doc = json.loads((out / "calibration.json").read_text())
    assert doc["camera_height"] == 1.3 and doc["method"]["height_source"] == "user"
    assert doc["residuals"]["lane_width_m"] == pytest.approx(3.6 * 1.3 / TRUTH["camera_height"], rel=0.03)
    # build-pixelmap takes the same camera options: with them the calibration stays as calibrate left it
    before = (out / "calibration.json").read_bytes()
    assert main(["build-pixelmap", str(video), "--info", str(info), "--out", str(out), "--quiet",
                 "--height", "1.3", "--resolution", "0.1"]) == 0
    assert "calibration skipped" in capsys.readouterr().out and (out / "calibration.json").read_bytes() == before


def test_cli_rejects_a_clip_without_lane_lines(tmp_path, capsys):
    video = write_road_video(tmp_path / "blank.mov", n_frames=110, fps=10, size=(320, 180), lines=[], **TRUTH)
    info = write_straight_info(tmp_path / "blank.json", 11.0)
    out = tmp_path / "clip"
    assert main(["calibrate", str(video), "--info", str(info), "--out", str(out), "--quiet"]) == 1
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1
    assert err.startswith(f"{video}: rejected (no_key_frames): ")
    m = json.loads((out / "clip.json").read_text())
    assert m["status"] == "rejected"
    assert m["rejection"]["stage"] == "calibration" and m["rejection"]["reason"] == "no_key_frames"
    assert not (out / "calibration.json").exists()


def test_cli_honours_a_lanes_file(road_clip, tmp_path, capsys):
    video, info = road_clip
    other = dict(yaw=math.radians(-1.0), pitch=math.radians(3.0), h=1.3)
    lanes = lanes_of(other["yaw"], other["pitch"], other["h"], step=5)
    path = tmp_path / "lanes.json"
    path.write_text(json.dumps(lanes_to_json(lanes.values(), (W, H), "geometry")))
    out = tmp_path / "clip"
    assert main(["calibrate", str(video), "--info", str(info), "--out", str(out), "--quiet", "--lanes", str(path)]) == 0
    doc = json.loads((out / "calibration.json").read_text())
    # the file's lines, not the video's: the other mount comes out
    assert doc["yaw_deg"] == pytest.approx(-1.0, abs=0.01)  # points are stored to 0.01 px
    assert doc["pitch_deg"] == pytest.approx(3.0, abs=0.01)
    assert doc["camera_height"] == pytest.approx(1.3, rel=1e-3)
    assert doc["method"]["lanes"] == "file" and doc["method"]["frames_decoded"] == 0
    assert main(["calibrate", str(video), "--info", str(info), "--out", str(out), "--quiet", "--lanes", str(tmp_path / "nope.json")]) == 1
    assert "nope.json" in capsys.readouterr().err


# ------------------------------------------------------------------ decisions on lanes input
def run_lanes(lanes, **cfg):
    cfg.setdefault("candidate_step", 10)  # file frames 10 apart (1 s at 10 fps) are the candidates
    return calibrate(None, (W, H), None, CalibrationConfig(**cfg), lanes=lanes, frame_count=120, fps=10.0)


def test_key_frames_disagreeing_reject_the_clip():
    a = lanes_of(math.radians(1.0), math.radians(2.0), 1.4)
    b = lanes_of(math.radians(4.0), math.radians(-1.0), 1.4)
    mixed = {i: (a if (i // 10) % 2 else b)[i] for i in a}
    with pytest.raises(RejectedClip) as e:
        run_lanes(mixed)
    assert e.value.reason == "calibration_disagreement" and e.value.stage == "calibration"
    # a minority of outliers is voted down instead
    few = {i: (b if i in (20, 70) else a)[i] for i in a}
    cal = run_lanes(few)
    assert cal.yaw_deg == pytest.approx(1.0, abs=1e-6)
    assert cal.spread["n_inliers"] == cal.spread["n_key_frames"] - 2


def test_implausible_extrinsic_is_rejected():
    with pytest.raises(RejectedClip) as e:
        run_lanes(lanes_of(0.0, math.radians(20.0), 1.4))
    assert e.value.reason == "implausible_extrinsic"
    with pytest.raises(RejectedClip) as e:  # a 3.6 m lane seen as if from 3 m up
        run_lanes(lanes_of(0.0, math.radians(2.0), 1.4, lane_width=1.6))
    assert e.value.reason == "implausible_extrinsic" and "height" in e.value.message
    assert run_lanes(lanes_of(0.0, math.radians(20.0), 1.4), max_abs_pitch_deg=25.0).pitch_deg == pytest.approx(20.0)


def test_lane_changes_and_curves_are_not_key_frames():
    # drifting 1 m/s sideways during frames 40-55 (10 fps): a lane change
    off = lambda i: 0.1 * (np.clip(i, 40, 55) - 40)  # noqa: E731
    cal = run_lanes(lanes_of(math.radians(1.0), math.radians(2.0), 1.4, offset=off))
    assert cal.candidates["lane_change"] >= 2
    assert not any(41 <= k.index <= 59 for k in cal.key_frames)
    # a bent polyline is a curve
    lanes = lanes_of(math.radians(1.0), math.radians(2.0), 1.4)
    bent = {}
    for i, fl in lanes.items():
        ln = fl.lines[0]
        p = ln.points.copy()
        p[:, 0] += 0.02 * (p[:, 1] - p[:, 1].mean()) ** 2 / 10 if i % 20 == 0 else 0.0
        bent[i] = FrameLanes(i, (LaneLine(p, 0.9, "dashed", "left"), fl.lines[1]), 0.9)
    cal = run_lanes(bent)
    assert cal.candidates.get("curved_line", 0) >= 5
    assert all(k.index % 20 for k in cal.key_frames)


def test_the_cars_heading_in_its_lane_is_taken_out_of_the_yaw():
    """A car heading 0.5 deg left of its lane sees the lane 0.5 deg to the right: without
    the correction that would be mount yaw; the drift in the lane gives it away."""
    mount_yaw, heading = math.radians(1.0), math.radians(0.5)
    lanes = lanes_of(mount_yaw, math.radians(2.0), 1.4, heading=heading, step=2)
    traj = straight_trajectory()
    kw = dict(image_size=(W, H), trajectory=traj, lanes=lanes, frame_count=120, fps=10.0)
    plain = calibrate(None, config=CalibrationConfig(candidate_step=2, heading_correction=False), **kw)
    assert plain.yaw_deg == pytest.approx(1.5, abs=0.01)
    cal = calibrate(None, config=CalibrationConfig(candidate_step=2), **kw)
    assert cal.yaw_deg == pytest.approx(1.0, abs=0.03)
    assert cal.pitch_deg == pytest.approx(2.0, abs=0.01)
    assert all(k.heading == pytest.approx(heading, abs=0.002) for k in cal.key_frames)


# ------------------------------------------------------------------ synthetic clips (bddmap.synth)
@pytest.mark.parametrize("seed", [1, 3])
def test_cli_calibrates_synthetic_clips_within_the_targets(synth_clip, tmp_path, seed, capsys):
    """Small BDD-like clips (12 s, 320x180, straight road, default noise, GPS 1 Hz): the
    whole command (ingest, trajectory, calibration) against the true camera.  The true
    lane width is passed, so the height error is the method's, not the prior's."""
    clip = synth_clip(seed=seed, duration=12.0, width=320, height=180, scenario="straight")
    cam = json.loads(Path(clip.camera).read_text())
    synth = json.loads(Path(clip.synth).read_text())
    lane_width = next(r["lane_width"] for r in synth["world"]["roads"] if r["name"] == "spine")
    out = tmp_path / "clip"
    rc = main(["calibrate", str(clip.video), "--info", str(clip.info), "--out", str(out), "--quiet", "--lane-width", str(lane_width)])
    assert rc == 0, capsys.readouterr().err
    doc = json.loads((out / "calibration.json").read_text())
    validate("calibration", doc)
    assert abs(doc["yaw_deg"] - cam["yaw_deg"]) <= 0.3
    assert abs(doc["pitch_deg"] - cam["pitch_deg"]) <= 0.3
    assert abs(doc["camera_height"] / cam["camera_height"] - 1.0) <= 0.05
    assert doc["spread"]["n_inliers"] >= 5
    assert doc["method"]["frames_decoded"] <= 0.1 * clip.n_frames
    if doc["hood_v"] is not None:  # never inside the hood
        assert doc["hood_v"] <= cam["height"] - cam["hood_rows"] + 1


def test_key_frame_reader_counts_frames_like_the_video_reader(synth_clip):
    """The calibration's cheap reader (seek to I-frames, B-frames skipped, Y plane) gives
    frame i as VideoReader does (x264 with B-frames, as synth writes)."""
    import cv2

    from bddmap.calibration.candidates import _FrameSampler
    from bddmap.core.video import VideoReader

    clip = synth_clip(seed=1, duration=12.0, width=320, height=180, scenario="straight")
    s = _FrameSampler(clip.video)
    good = np.ones(len(s), bool)
    got = {i: img.astype(float) for a, b in s.chunk_starts(good) for i, img, _ in s.read_chunk(a, b, good, 4, 3, 12)}
    s.close()
    assert len(got) >= 4 and s.decoded <= 3 * 12
    with VideoReader(clip.video) as r:
        assert len(s) == r.frame_count
        for i, y in got.items():
            def dist(j):
                ref = cv2.cvtColor(r.read(j), cv2.COLOR_BGR2GRAY).astype(float)
                return 1.0 - np.corrcoef(y.ravel(), ref.ravel())[0, 1]
            near = [j for j in (i - 1, i + 1) if 0 <= j < r.frame_count]
            assert dist(i) < min(dist(j) for j in near)


def test_brent_root_matches_scipy():
    import math

    from scipy.optimize import brentq

    from bddmap.calibration.bev_solve import brent_root

    cases = [(lambda x: x**3 - 2 * x - 5, 2.0, 3.0), (math.cos, 0.0, 3.0), (lambda x: math.atan(x - 0.3), -5.0, 9.0),
             (lambda x: math.exp(x) - 1e-3, -10.0, 1.0), (lambda x: (x - 1e-9) * 1e6, -1.0, 1.0),
             (lambda x: math.tan(x) - 0.02, -1.0, 1.2)]
    for f, a, b in cases:
        r = brent_root(f, a, b)
        assert abs(r - brentq(f, a, b, xtol=1e-15, rtol=1e-15)) < 1e-12 and abs(f(r)) < 1e-9
    with pytest.raises(ValueError):
        brent_root(lambda x: x * x + 1, -1.0, 1.0)


def test_a_lane_bounded_by_one_line_and_the_curb_calibrates(synth_clip, tmp_path, capsys):
    """An urban street without edge lines (bddmap synth --no-edge-lines): the ego lane has a painted line
    on one side and the curb on the other.  Without painted pairs enough the road's edge serves, within
    the targets; neither the lane-width prior's height nor a scale check on it is trusted (the width is
    no lane's): the summary says so instead of warning about the GPS.  Without road edges: rejected."""
    from bddmap.calibration.lane_detector import DetectorConfig

    clip = synth_clip(seed=2, duration=12.0, width=320, height=180, scenario="straight", edge_lines=False)
    cam = json.loads(Path(clip.camera).read_text())
    out = tmp_path / "clip"
    rc = main(["calibrate", str(clip.video), "--info", str(clip.info), "--out", str(out), "--quiet"])
    err = capsys.readouterr().err
    assert rc == 0, err
    doc = json.loads((out / "calibration.json").read_text())
    validate("calibration", doc)
    assert abs(doc["yaw_deg"] - cam["yaw_deg"]) <= 0.3 and abs(doc["pitch_deg"] - cam["pitch_deg"]) <= 0.3
    inl = [k for k in doc["key_frame_estimates"] if k["inlier"]]
    assert len(inl) >= 5 and sum(k.get("road_edge", False) for k in inl) > len(inl) / 2
    assert doc["candidates"]["road_edge_pairs"] > 0 and doc["method"]["road_edge_key_frames"] > len(inl) / 2
    sc = doc["quality"]["gps_to_visual_speed"]
    assert "road edge" in sc["why"] and sc["median"] is None
    assert sc["frames_decoded"] > 0 and sc["seconds"] > 0  # measured, only no verdict: its cost is on record
    assert "GPS speed" not in err
    if doc["method"]["height_source"] == "lane_width":
        assert "road edge" in doc["quality"]["height"]["warning"] and "give --height" in err
    cfg = CalibrationConfig(detector=DetectorConfig(road_edges=False))
    with pytest.raises(RejectedClip) as e:
        calibrate(clip.video, config=cfg, **calibration_inputs(clip.video, clip.info, tmp_path / "again"))
    assert e.value.reason == "no_key_frames"


def test_a_curb_lane_takes_its_height_from_the_scale_check(synth_clip, tmp_path):
    """Where the ego lane is bounded by the curb and the height from motion gives none, the lane-width
    prior's height is no height (the width is no lane's); the scale check measured the road's speed at
    it, so the GPS / visual speed ratio gives the height.  A prior so wrong that its height is
    implausible (2 m lanes: about 0.73 m) is then no reason to reject the clip; without the scale check
    it is."""
    clip = synth_clip(seed=2, duration=12.0, width=320, height=180, scenario="straight", edge_lines=False)
    cam = json.loads(Path(clip.camera).read_text())
    inputs = calibration_inputs(clip.video, clip.info, tmp_path / "clip")
    base = CalibrationConfig(lane_width=2.0, motion=replace(CalibrationConfig().motion, enabled=False))
    cal = calibrate(clip.video, config=base, **inputs)
    assert cal.method["height_source"] == "scale_check"
    q = cal.quality["height"]
    assert q["source"] == "scale_check" and q["prior_height"] < base.min_height  # the prior alone: implausible
    # (checked: 1.48 m against 1.41 m, +4.7 %, the pitch 0.14 deg off; the prior alone 0.73 m, -48 %)
    assert abs(cal.camera_height / cam["camera_height"] - 1) < 0.08, (cal.camera_height, cam["camera_height"])
    assert abs(cal.camera_height - q["prior_height"] * q["gps_to_visual_speed"]) < 1e-3
    # the same BEV width at height 1, now in metres at the new height
    assert abs(cal.residuals["lane_width_m"] / cal.camera_height - base.lane_width / q["prior_height"]) < 0.01
    sc = cal.quality["gps_to_visual_speed"]
    assert sc["median"] is None and "gave the camera height" in sc["why"]
    assert not [w for w in quality_warnings(cal.quality) if "height" in w]  # nothing to give --height for
    doc = cal.to_json("c")
    validate("calibration", doc)
    with pytest.raises(RejectedClip) as e:  # no scale check: the prior's height stands, and is implausible
        calibrate(clip.video, config=replace(base, scale_check=replace(base.scale_check, enabled=False)), **inputs)
    assert e.value.reason == "implausible_extrinsic" and "height" in e.value.message


def test_a_curb_lane_keeps_the_prior_height_when_the_ratio_is_doubtful(synth_clip, tmp_path):
    """The scale check's ratio gives a road-edge lane's height only when it is consistent over the pairs
    and the width it implies is a lane's or two; else the prior's height stays with its warning, and
    its range is then checked (here 0.73 m: implausible)."""
    from types import SimpleNamespace

    from bddmap.calibration.stage import ROAD_EDGE_MAX_RATIO_SPREAD, _road_edge_height

    clip = synth_clip(seed=2, duration=12.0, width=320, height=180, scenario="straight", edge_lines=False)
    inputs = calibration_inputs(clip.video, clip.info, tmp_path / "clip")
    cfg = CalibrationConfig(lane_width=2.0, motion=replace(CalibrationConfig().motion, enabled=False))
    cal = calibrate(clip.video, config=cfg, **inputs)
    q = cal.quality["height"]
    r, h0 = q["gps_to_visual_speed"], q["prior_height"]
    before = replace(cal, camera_height=h0, method={**cal.method, "height_source": "lane_width"},
                     residuals={**cal.residuals, "lane_width_m": cal.residuals["lane_width_m"] / r},
                     quality={**cal.quality, "height": {"source": "lane_width", "road_edge": True, "warning": "w"}})
    no_frames = SimpleNamespace(frames=[], hood_v=None)
    ok = _road_edge_height(before, {"median": r, "iqr": 0.05, "pairs": 20}, h0, {}, no_frames, inputs["trajectory"], cfg)
    assert ok.method["height_source"] == "scale_check" and abs(ok.camera_height - h0 * r) < 1e-9
    for doubtful in ({"median": r, "iqr": 2 * ROAD_EDGE_MAX_RATIO_SPREAD * r, "pairs": 20},  # inconsistent
                     {"median": 12.0 / before.residuals["lane_width_m"], "iqr": 0.05, "pairs": 20}):  # a 12 m "lane"
        with pytest.raises(RejectedClip) as e:
            _road_edge_height(before, doubtful, h0, {}, no_frames, inputs["trajectory"], cfg)
        assert e.value.reason == "implausible_extrinsic" and f"height {h0:.2f} m" in e.value.message


def test_focal_auto_on_a_curb_lane_says_why_it_keeps_the_default(synth_clip, tmp_path):
    """On a lane bounded by the curb the scale check's ratio is no focal-length measure (the width is no
    lane's): --focal auto keeps the default, and its round says why."""
    clip = synth_clip(seed=2, duration=12.0, width=320, height=180, scenario="straight", edge_lines=False)
    cal = calibrate(clip.video, config=CalibrationConfig(focal_auto=True),
                    **calibration_inputs(clip.video, clip.info, tmp_path / "clip"))
    fa = cal.method["focal_auto"]
    assert not fa["estimated"] and cal.method["focal_source"] == "default_700_at_1280"
    assert fa["rounds"][0]["ratio"] is None and "road edge" in fa["rounds"][0]["why"]
    validate("calibration", cal.to_json("c"))
