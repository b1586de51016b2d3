"""bddmap.calibration.odometry: ground-plane visual odometry on synthetic clips with the true
camera, and the calibration's scale check (GPS against visual speed) in the commands."""

import json
import math
import shutil
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest
from conftest import calibration_inputs

from bddmap.calibration.candidates import _FrameSampler
from bddmap.calibration.odometry import GroundOdometry, OdometryConfig, frame_pairs, measure_pairs, read_runs
from bddmap.cli import main
from bddmap.core.schemas import validate

CLIP = dict(seed=1, duration=12.0, width=640, height=360, scenario="straight")


def truth(clip):
    P = json.loads(Path(clip.poses).read_text())
    poses = np.array([[r["x"], r["y"], r["yaw"]] for r in P["frames"]], float)
    speed = np.array([r["speed"] for r in P["frames"]], float)
    return poses, speed, float(P["fps"])


def lane_width(clip) -> float:
    synth = json.loads(Path(clip.synth).read_text())
    return next(r["lane_width"] for r in synth["world"]["roads"] if r["name"] == "spine")


def test_odometry_with_the_true_camera_matches_the_true_motion(synth_clip):
    clip = synth_clip(**CLIP)
    cam = json.loads(Path(clip.camera).read_text())
    poses, speed, fps = truth(clip)
    cfg = OdometryConfig()
    s = _FrameSampler(clip.video)
    try:
        frames, decoded = read_runs(s, SimpleNamespace(speed=speed, moving=speed > 0.5), len(poses), cfg)
    finally:
        s.close()
    assert 0 < decoded <= cfg.pairs + 10
    odo = GroundOdometry(cam["K"], cam["camera_from_ego"], (cam["width"], cam["height"]), cam["hood_rows"], cfg)
    pairs = frame_pairs(frames, speed, fps, cfg)
    motions = measure_pairs(frames, pairs, odo)
    assert len(motions) >= 10
    fwd, yaw = [], []
    for m in motions:
        dx, dy = poses[m.b, :2] - poses[m.a, :2]
        c, s_ = math.cos(poses[m.a, 2]), math.sin(poses[m.a, 2])
        fwd.append(m.forward / (c * dx + s_ * dy) - 1.0)
        yaw.append((m.yaw - math.degrees(poses[m.b, 2] - poses[m.a, 2])) / (m.b - m.a))
        assert m.forward > 0.5 and m.psr >= cfg.min_psr
    assert abs(np.median(fwd)) <= 0.03 and np.median(np.abs(fwd)) <= 0.03
    assert np.median(np.abs(yaw)) <= 0.05


def scaled_info(src: Path, dst: Path, factor: float) -> Path:
    """The info JSON with every speed and the spacing of the positions (about the first fix) times ``factor``."""
    doc = json.loads(src.read_text())
    locs = doc["locations"]
    lat0, lon0 = locs[0]["latitude"], locs[0]["longitude"]
    for loc in locs:
        loc["speed"] = loc["speed"] * factor
        loc["latitude"] = lat0 + factor * (loc["latitude"] - lat0)
        loc["longitude"] = lon0 + factor * (loc["longitude"] - lon0)
    dst.write_text(json.dumps(doc))
    return dst


def test_a_normal_clip_passes_the_scale_check(synth_clip, tmp_path, capsys):
    clip = synth_clip(**CLIP)
    out = tmp_path / "clip"
    rc = main(["calibrate", str(clip.video), "--info", str(clip.info), "--out", str(out), "--quiet",
               "--lane-width", str(lane_width(clip))])
    cap = capsys.readouterr()
    assert rc == 0, cap.err
    assert "warning" not in cap.err and "GPS / visual speed" in cap.out
    doc = json.loads((out / "calibration.json").read_text())
    validate("calibration", doc)
    q = doc["quality"]["gps_to_visual_speed"]
    assert q["agrees"] is True and q["pairs"] >= 10 and abs(q["median"] - 1.0) <= 0.05
    assert q["height_source"] == "lane_width"


def test_a_clip_whose_gps_speed_is_scaled_warns_and_strict_rejects_it(synth_clip, tmp_path, capsys):
    clip = synth_clip(**CLIP)
    (tmp_path / "videos").mkdir()
    (tmp_path / "info").mkdir()
    video = Path(shutil.copy(clip.video, tmp_path / "videos" / Path(clip.video).name))
    info = scaled_info(Path(clip.info), tmp_path / "info" / Path(clip.info).name, 1.5)
    out = tmp_path / "clip"
    args = ["build-pixelmap", str(video), "--info", str(info), "--out", str(out), "--quiet", "--lane-width", str(lane_width(clip))]
    rc = main(args)
    cap = capsys.readouterr()
    assert rc == 0, cap.err
    warnings = [ln for ln in cap.err.splitlines() if "warning" in ln]
    assert len(warnings) == 1 and "GPS speed" in warnings[0] and "focal length" in warnings[0], cap.err
    traj = json.loads((out / "trajectory.json").read_text())
    _, speed, _ = truth(clip)
    moving = speed > 5.0
    assert np.median(np.asarray(traj["frames"]["speed"])[moving] / speed[moving]) == pytest.approx(1.5, rel=0.05)
    q = json.loads((out / "calibration.json").read_text())["quality"]["gps_to_visual_speed"]
    assert q["agrees"] is False and q["median"] == pytest.approx(1.5, rel=0.05)
    assert str(round(q["median"], 2)) in warnings[0]

    assert main(args + ["--strict"]) == 1
    assert "scale_disagreement" in capsys.readouterr().err
    rec = json.loads((out / "clip.json").read_text())
    assert rec["status"] == "rejected" and rec["rejection"]["reason"] == "scale_disagreement"
    assert not (out / "calibration.json").exists()


# ------------------------------------------------------------------ the GPS lag
def _lagged_pairs(lag: float, fps: float = 30.0, n: int = 600, runs=(60, 180, 300, 420, 540), ramp: bool = True):
    """Pairs measured on the road (the true speed) and the trajectory's speed of a receiver ``lag`` s late."""
    from bddmap.calibration.odometry import PairMotion

    t = np.arange(n) / fps
    v_true = np.clip(t - 2.0, 0.0, 8.0) + 2.0 if ramp else np.full(n, 9.0)  # 2 m/s, then +1 m/s^2 to 10 m/s
    v_gps = np.interp(t - lag, t, v_true)  # stamped t: the speed of t - lag
    dist = np.concatenate([[0.0], np.cumsum((v_true[1:] + v_true[:-1]) / 2)]) / fps
    motions = [PairMotion(a, a + 4, float(dist[a + 4] - dist[a]), 0.0, 0.0, 20.0, True)
               for r in runs for a in range(r, r + 6)]
    return motions, v_gps, fps


@pytest.mark.parametrize("lag", [0.0, 1.2, 2.5, -0.8])
def test_the_gps_lag_is_found_where_the_speed_changes(lag):
    from bddmap.calibration.odometry import gps_lag, lag_warning

    motions, v_gps, fps = _lagged_pairs(lag)
    rec = gps_lag(motions, v_gps, fps)
    assert rec["observable"] and rec["seconds"] == pytest.approx(lag, abs=0.05), rec
    assert rec["runs"] == 5 and rec["pairs"] == 30
    w = lag_warning(rec)
    assert (w is not None) == (abs(lag) >= 0.5)
    if w:
        assert f"--gps-lag {rec['seconds']:g}" in w and ("lags" if lag > 0 else "leads") in w


def test_a_constant_speed_or_one_run_says_nothing_about_the_lag():
    from bddmap.calibration.odometry import gps_lag

    motions, v_gps, fps = _lagged_pairs(1.5, ramp=False)
    rec = gps_lag(motions, v_gps, fps)
    assert not rec["observable"] and rec["seconds"] is None and "speed changes too little" in rec["why"]
    motions, v_gps, fps = _lagged_pairs(1.5, runs=(300,))
    rec = gps_lag(motions + motions[:5], v_gps, fps)
    assert not rec["observable"] and "runs only" in rec["why"]


def test_a_lagging_gps_is_measured_warned_and_fixed_with_gps_lag(synth_clip, tmp_path, capsys):
    """A receiver 1.5 s late (synth --gps-lag 1.5) on a drive that stops and starts: the calibration
    measures the lag and says how to fix it; with --gps-lag the trajectory follows the true path."""
    clip = synth_clip(seed=52, duration=20.0, width=640, height=360, scenario="straight", gps_lag=1.5)
    out = tmp_path / "clip"
    args = ["calibrate", str(clip.video), "--info", str(clip.info), "--out", str(out), "--quiet"]
    assert main(args) == 0
    err = capsys.readouterr().err
    doc = json.loads((out / "calibration.json").read_text())
    validate("calibration", doc)
    lag = doc["quality"]["gps_lag"]
    assert lag["observable"] and lag["seconds"] == pytest.approx(1.5, abs=0.25), lag
    assert f"--gps-lag {lag['seconds']:g}" in err and "lags the video" in err
    poses, _, _ = truth(clip)

    def error():
        f = json.loads((out / "trajectory.json").read_text())["frames"]
        d = np.stack([np.asarray(f["x"]) - poses[:, 0], np.asarray(f["y"]) - poses[:, 1]], 1)
        return float(np.median(np.hypot(*(d - d.mean(0)).T)))  # the GPS's constant offset aside

    before = error()
    assert main(args + ["--gps-lag", str(lag["seconds"]), "--force"]) == 0
    err = capsys.readouterr().err
    again = json.loads((out / "calibration.json").read_text())["quality"]["gps_lag"]
    assert "--gps-lag" not in err and (not again["observable"] or abs(again["seconds"]) < 0.3), again
    assert error() < 0.3 * before
    traj = json.loads((out / "trajectory.json").read_text())
    assert traj["produced_by"]["config"]["trajectory"]["gps_lag_s"] == lag["seconds"]


# ------------------------------------------------------------------ the second look at the candidates
#: candidates too few for 5 key frames at the first look (3 candidates, 1 % of the frames decoded)
NARROW = dict(max_candidates=3, decode_budget=0.01)


def test_a_second_look_at_more_candidates_calibrates_what_the_first_rejects(synth_clip, tmp_path):
    from bddmap.calibration.config import CalibrationConfig
    from bddmap.calibration.stage import calibrate
    from bddmap.core.errors import RejectedClip

    clip = synth_clip(**CLIP)
    cam = json.loads(Path(clip.camera).read_text())
    kw = calibration_inputs(clip.video, clip.info, tmp_path / "clip")
    lw = lane_width(clip)
    with pytest.raises(RejectedClip) as e:
        calibrate(clip.video, config=CalibrationConfig(**NARROW, candidates_retry=1.0, lane_width=lw), **kw)
    assert e.value.reason == "no_key_frames" and e.value.details["key_frames"] < 5
    assert "first_look_key_frames" not in e.value.details  # no second look
    cal = calibrate(clip.video, config=CalibrationConfig(**NARROW, candidates_retry=8.0, lane_width=lw), **kw)
    retry = cal.method["candidates_retry"]
    assert retry["first_look_key_frames"] < 5 <= cal.spread["n_key_frames"] and retry["max_candidates"] == 24
    assert abs(cal.yaw_deg - cam["yaw_deg"]) <= 0.3 and abs(cal.pitch_deg - cam["pitch_deg"]) <= 0.3
    assert cal.quality["gps_to_visual_speed"]["agrees"] is True
    # the clips that calibrate at the first look are untouched: no second look, no record of one
    plain = calibrate(clip.video, config=CalibrationConfig(lane_width=lw), **kw)
    assert "candidates_retry" not in plain.method


def test_a_second_look_that_the_gps_speed_contradicts_is_rejected(synth_clip, tmp_path):
    """GPS speeds 1.5 x the truth: at the first look the clip calibrates with a warning (the
    scale check's); a calibration found only at the second look is not trusted."""
    from bddmap.calibration.config import CalibrationConfig
    from bddmap.calibration.stage import calibrate
    from bddmap.core.errors import RejectedClip

    clip = synth_clip(**CLIP)
    info = scaled_info(Path(clip.info), tmp_path / "scaled.json", 1.5)
    kw = calibration_inputs(clip.video, info, tmp_path / "clip")
    lw = lane_width(clip)
    first = calibrate(clip.video, config=CalibrationConfig(lane_width=lw), **kw)
    assert first.quality["gps_to_visual_speed"]["agrees"] is False
    with pytest.raises(RejectedClip) as e:
        calibrate(clip.video, config=CalibrationConfig(**NARROW, candidates_retry=8.0, lane_width=lw), **kw)
    d = e.value.details
    assert e.value.reason == "no_key_frames" and d["first_look_key_frames"] < 5 <= d["second_look_key_frames"]
    assert d["second_look_gps_to_visual_speed"] == pytest.approx(1.5, rel=0.05) and "not the ego lane" in str(e.value)


def test_candidates_retry_below_one_is_refused():
    from bddmap.calibration.config import CalibrationConfig
    from bddmap.core.errors import InputError

    assert CalibrationConfig(candidates_retry=1.0).check().candidates_retry == 1.0
    with pytest.raises(InputError, match="candidates_retry"):
        CalibrationConfig(candidates_retry=0.5).check()


def test_where_the_motion_gives_no_height_the_scale_check_does(synth_clip, tmp_path):
    """A painted lane whose height from motion is not clear (here switched off) and a lane-width
    prior 6 % wide: the prior's height is 6 % high, the scale check's ratio (about 0.94, within its
    10 %) gives the height the GPS agrees with; switched off, the prior's height stays.  A prior so
    far off that the ratio disagrees keeps the prior's height (and its warning)."""
    from dataclasses import replace

    from bddmap.calibration.config import CalibrationConfig
    from bddmap.calibration.stage import calibrate

    clip = synth_clip(**CLIP)
    true_h = json.loads(Path(clip.camera).read_text())["camera_height"]
    inputs = calibration_inputs(clip.video, clip.info, tmp_path / "clip")
    base = CalibrationConfig(lane_width=1.06 * lane_width(clip), motion=replace(CalibrationConfig().motion, enabled=False))
    prior = calibrate(clip.video, config=replace(base, height_from_scale_check=False), **inputs)
    assert prior.method["height_source"] == "lane_width" and "height" not in prior.quality
    assert prior.camera_height == pytest.approx(1.06 * true_h, rel=0.02)
    cal = calibrate(clip.video, config=base, **inputs)
    validate("calibration", cal.to_json("c"))
    q, sc = cal.quality["height"], cal.quality["gps_to_visual_speed"]
    assert cal.method["height_source"] == "scale_check" and q["source"] == "scale_check" and q["road_edge"] is False
    assert sc["agrees"] is True and sc["median"] == pytest.approx(1 / 1.06, abs=0.02)
    assert cal.camera_height == pytest.approx(q["prior_height"] * q["gps_to_visual_speed"], rel=1e-3)
    assert abs(cal.camera_height / true_h - 1) < 0.02 < abs(prior.camera_height / true_h - 1)
    assert cal.residuals["lane_width_m"] == pytest.approx(lane_width(clip), rel=0.02)
    far = calibrate(clip.video, config=replace(base, lane_width=1.3 * lane_width(clip)), **inputs)
    assert far.quality["gps_to_visual_speed"]["agrees"] is False
    assert far.method["height_source"] == "lane_width" and "height" not in far.quality


def test_the_scale_check_height_needs_a_consistent_plausible_ratio_and_not_no_motion_height():
    """The ratio gives the height only when it agrees, is consistent over the pairs and puts the
    height in the plausible range; --no-motion-height (the prior only) leaves it out."""
    import argparse
    from dataclasses import replace

    from bddmap.calibration.config import CalibrationConfig
    from bddmap.calibration.stage import ROAD_EDGE_MAX_RATIO_SPREAD, _scale_check_height
    from bddmap.commands.common import camera_config
    from bddmap.core.products import Calibration

    cfg = CalibrationConfig()
    cal = Calibration(width=640, height_px=360, focal=350.0, yaw=0.0, pitch=0.05, roll=0.0, camera_height=1.5,
                      residuals={"lane_width_m": 3.6}, method={"height_source": "lane_width"})
    ok = {"median": 0.95, "iqr": 0.05, "agrees": True, "pairs": 30}
    got = _scale_check_height(cal, ok, 1.5, cfg)
    assert got.camera_height == pytest.approx(1.425) and got.residuals["lane_width_m"] == pytest.approx(3.42)
    assert got.method["height_source"] == "scale_check" and got.quality["height"]["road_edge"] is False
    for bad in ({**ok, "agrees": False}, {**ok, "iqr": 2 * ROAD_EDGE_MAX_RATIO_SPREAD * 0.95}, {**ok, "iqr": None},
                {**ok, "median": None}):
        assert _scale_check_height(cal, bad, 1.5, cfg) is cal
    high = replace(cal, camera_height=2.45)
    assert cfg.max_height == 2.5 and _scale_check_height(high, {**ok, "median": 1.05}, 2.45, cfg) is high  # 2.57 m
    assert _scale_check_height(high, {**ok, "median": 1.02}, 2.45, cfg).camera_height == pytest.approx(2.499)
    args = argparse.Namespace(focal=None, lane_width=3.6, height=None, no_motion_height=False, strict=False)
    assert camera_config(args).height_from_scale_check
    assert not camera_config(argparse.Namespace(**{**vars(args), "no_motion_height": True})).height_from_scale_check
