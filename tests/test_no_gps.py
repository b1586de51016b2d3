"""Clips without GPS (``--no-gps``): the trajectory from the camera, no geographic position."""

import json
import math
import shutil

import cv2
import numpy as np
import pytest

from annotation_tool.session import open_review, save_review
from bddmap.cli import main
from bddmap.core import schemas
from bddmap.core.clipdir import ClipDir
from bddmap.trajectory.visual import VisualConfig, chain_poses
from conftest import write_test_video

CLIP = dict(seed=4, scenario="straight", duration=12.0, width=640, height=360, vehicles=0)


@pytest.fixture(scope="module")
def src(synth_clip):
    return synth_clip(**CLIP)


def _video_alone(s, tmp_path):
    """The clip's video in a folder of its own: no info JSON anywhere near it."""
    (tmp_path / "videos").mkdir()
    video = tmp_path / "videos" / s.video.name
    shutil.copy(s.video, video)
    return video, tmp_path / "clips" / s.video.stem


def _similarity_scale(xy, true_xy) -> float:
    a, b = xy - xy.mean(0), true_xy - true_xy.mean(0)
    U, S, Vt = np.linalg.svd(b.T @ a / len(a))
    d = np.sign(np.linalg.det(U @ Vt))
    return float((S[0] + d * S[1]) / a.var(0).sum())


def test_a_video_without_its_info_maps_with_no_gps(src, tmp_path, capsys):
    video, clip_dir = _video_alone(src, tmp_path)
    assert main(["build-pixelmap", str(video), "--quiet"]) == 1  # no info JSON: one line that names the way out
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "--no-gps" in err[0] and str(video) in err[0]
    cam = json.loads(src.camera.read_text())
    assert main(["build-pixelmap", str(video), "--no-gps", "--height", f"{cam['camera_height']:.4f}", "--quiet"]) == 0
    out = capsys.readouterr()
    assert "accepted" in out.out and "trajectory from the camera" in out.err and "no geographic position" in out.err
    for name, kind in [("clip.json", "clip"), ("trajectory.json", "trajectory"), ("calibration.json", "calibration"),
                       ("pixelmap.json", "pixelmap"), ("elements.json", "annotation")]:
        d = json.loads((clip_dir / name).read_text())
        schemas.validate(kind, d, clip_dir / name)
        if kind in ("trajectory", "pixelmap", "annotation"):
            assert d["geo_origin"] is None, name
    assert json.loads((clip_dir / "clip.json").read_text())["info"] is None
    traj = ClipDir(clip_dir).load_trajectory()
    assert traj.report["source"] == "visual_odometry" and traj.report["height_source"] == "user"
    assert traj.report["measured_fraction"] > 0.6
    # the map's scale: the trajectory against the true one after a similarity (the bench: scripts/bench_no_gps.py)
    frames = json.loads(src.poses.read_text())["frames"]
    true_xy = np.array([[f["x"], f["y"]] for f in frames])[: traj.frame_count]
    scale = _similarity_scale(np.c_[traj.x, traj.y], true_xy)
    assert abs(scale - 1.0) < 0.06, scale
    # the world frame is the first frame's ego frame: the car starts at the origin, heading along x
    assert abs(traj.x[0]) < 1e-6 and abs(traj.y[0]) < 1e-6 and abs(traj.yaw[0]) < 1e-6 and traj.x[-1] > 50
    # a rerun skips every stage; with GPS the same folder is rebuilt from the info JSON
    assert main(["build-pixelmap", str(video), "--no-gps", "--height", f"{cam['camera_height']:.4f}", "--quiet"]) == 0
    assert "trajectory skipped" in capsys.readouterr().out
    assert main(["build-pixelmap", str(video), "--info", str(src.info), "--quiet"]) == 0
    capsys.readouterr()
    assert json.loads((clip_dir / "trajectory.json").read_text())["geo_origin"] is not None
    # a GPS clip's records are what they were before --no-gps and --focal auto existed (no rebuild of old folders)
    assert "gps" not in json.loads((clip_dir / "clip.json").read_text())["produced_by"]["config"]
    assert "focal_auto" not in json.loads((clip_dir / "calibration.json").read_text())["produced_by"]["config"]["calibration"]

    # exports: local metres work, GeoJSON says in one line why it cannot
    assert main(["build-pixelmap", str(video), "--no-gps", "--quiet"]) == 0
    capsys.readouterr()
    # the review round trip keeps the null origin: LabelMe document -> annotation.json
    session = open_review(clip_dir)
    assert session.geo_origin is None and save_review(session).ok
    saved = json.loads((clip_dir / "annotation.json").read_text())
    assert saved["geo_origin"] is None and saved["source"] == "review" and saved["elements"]
    for fmt in ("bddmap", "nuscenes", "labelme", "masks"):
        assert main(["export", str(clip_dir), "--format", fmt, "--out", str(tmp_path / fmt), "--quiet"]) == 0, fmt
    capsys.readouterr()
    assert main(["export", str(clip_dir), "--format", "geojson", "--out", str(tmp_path / "gj"), "--quiet"]) == 1
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "without GPS" in err[0] and "annotation.json" in err[0] and "Traceback" not in err[0]
    assert not any((tmp_path / "gj").rglob("*.geojson"))


def test_calibrate_and_trajectory_without_gps(src, tmp_path, capsys):
    video, clip_dir = _video_alone(src, tmp_path)
    assert main(["trajectory", str(video), "--no-gps", "--quiet"]) == 1  # the camera's trajectory needs the calibration
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "calibrate" in err[0] and "Traceback" not in err[0]
    assert main(["calibrate", str(video), "--no-gps", "--quiet"]) == 0
    out = capsys.readouterr().out
    assert "lane_width" in out and "no GPS" in out
    assert main(["trajectory", str(video), "--no-gps", "--quiet"]) == 0
    assert "trajectory from the camera" in capsys.readouterr().out
    assert (clip_dir / "trajectory.json").is_file()
    assert main(["calibrate", str(video), "--no-gps", "--info", str(src.info), "--quiet"]) == 1  # both: refused
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "exclude each other" in err[0]


def test_build_dataset_without_gps(src, tmp_path, capsys):
    video, _ = _video_alone(src, tmp_path)
    out = tmp_path / "ds"
    assert main(["build-dataset", str(video.parent), "--out", str(out), "--quiet"]) == 2  # INFO_DIR or --no-gps
    assert "INFO_DIR" in capsys.readouterr().err
    assert main(["build-dataset", str(video.parent), "--no-gps", "--out", str(out), "--workers", "1", "--quiet"]) == 0
    assert "1 of 1 clips accepted" in capsys.readouterr().out
    rows = json.loads((out / "index.json").read_text())["clips"]
    assert rows[0]["status"] == "accepted"
    assert json.loads((out / "clips" / src.video.stem / "trajectory.json").read_text())["geo_origin"] is None


def test_a_static_camera_without_gps_is_rejected_in_one_line(src, tmp_path, capsys):
    """One frame of the clip, shown for 12 s: the calibration sees lanes, the camera never moves."""
    cap = cv2.VideoCapture(str(src.video))
    cap.set(cv2.CAP_PROP_POS_FRAMES, 60)
    ok, frame = cap.read()
    cap.release()
    assert ok
    rgb = cv2.cvtColor(frame, cv2.COLOR_BGR2RGB)
    (tmp_path / "videos").mkdir()
    video = write_test_video(tmp_path / "videos" / "parked.mov", n_frames=360, fps=30, size=(640, 360),
                             frame_fn=lambda i: rgb)
    assert main(["build-pixelmap", str(video), "--no-gps", "--quiet"]) == 1
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "rejected" in err[0] and "Traceback" not in err[0]
    clip = tmp_path / "clips" / "parked"
    m = json.loads((clip / "clip.json").read_text())
    # the calibration sees the lanes; every pair is "standing still" (measured: zero motion), so nothing to map
    assert m["status"] == "rejected" and m["rejection"]["reason"] == "stationary"
    assert m["rejection"]["details"]["measured_fraction"] > 0.9 and m["rejection"]["details"]["distance_travelled_m"] == 0.0
    assert (clip / "calibration.json").is_file()  # the calibration came first and stays
    assert not (clip / "pixelmap.png").exists() and not (clip / "trajectory.json").exists()


def test_a_video_without_road_texture_is_rejected_in_one_line(tmp_path, capsys):
    (tmp_path / "videos").mkdir()
    video = write_test_video(tmp_path / "videos" / "fog.mov", n_frames=330, fps=30, size=(320, 180),
                             frame_fn=lambda i: np.full((180, 320, 3), 128, np.uint8))
    assert main(["build-pixelmap", str(video), "--no-gps", "--quiet"]) == 1
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "rejected" in err[0]
    clip = tmp_path / "clips" / "fog"
    assert json.loads((clip / "clip.json").read_text())["status"] == "rejected"
    assert not (clip / "pixelmap.png").exists()


class _Motion:
    def __init__(self, forward, lateral=0.0, yaw=0.0):
        self.forward, self.lateral, self.yaw = forward, lateral, yaw


def test_chain_poses_carries_gaps_and_holds_stops():
    """The chain of pair motions: a steady turn integrates to its arc; an unmatched span is carried
    at the last velocity; a car that stops (nothing matches from the start) stays put."""
    fps, step = 30.0, 3
    idx = list(range(0, 301, step))
    per_frame = (0.4, 0.0, 0.1)  # m, m, deg per frame: 12 m/s, 3 deg/s

    def steady(a, b, yaws):
        g = b - a
        assert any(abs(y - per_frame[2] * g) < 0.6 for y in yaws) or a == 0  # the turn so far is tried
        return _Motion(per_frame[0] * g, 0.0, per_frame[2] * g)

    poses, st = chain_poses(idx, steady, fps)
    assert st["pairs"] == len(idx) - 1 and st["measured_s"] == pytest.approx(10.0)
    end = poses[300]
    assert math.degrees(end[2]) == pytest.approx(30.0, abs=1e-6)
    # chord of a 120 m arc turning 30 deg: 2 R sin(15 deg), R = 120 / (pi / 6)
    R = 120.0 / math.radians(30.0)
    assert math.hypot(end[0], end[1]) == pytest.approx(2 * R * math.sin(math.radians(15.0)), rel=2e-3)

    def gappy(a, b, yaws):  # frames 150-210 never match
        return None if 150 < b <= 210 else _Motion(0.4 * (b - a))

    poses, st = chain_poses(idx, gappy, fps, VisualConfig(max_hold_s=0.5, max_carry_s=2.0))
    assert poses[300][0] == pytest.approx(120.0, rel=1e-6) and st["measured_s"] < 10.0
    poses, _ = chain_poses(idx, gappy, fps, VisualConfig(max_hold_s=0.5, max_carry_s=1.0))  # then taken as a stop
    assert poses[300][0] == pytest.approx(120.0 - 0.4 * 30, rel=1e-6)

    poses, st = chain_poses(idx, lambda a, b, yaws: None, fps)
    assert st["pairs"] == 0 and np.allclose(poses[300], 0.0)


@pytest.mark.parametrize("false_peak", [(0.0, 2.0, 4.0), (-0.6, 0.0, 0.0), (2.9, 0.0, 0.0), (1.0, 0.0, -1.8)],
                         ids=["sideways", "backwards", "a speed jump", "a sudden turn"])
def test_a_false_peak_is_not_believed(false_peak):
    """10 m/s, then at frame 30 a match no car makes (a lead car to the side, cross traffic at a stop
    moving back, 29 m/s out of 10, 18 deg/s out of a straight): carried over at the car's speed instead."""
    fps, idx = 30.0, list(range(0, 61, 3))

    def measure(a, b, yaws):
        if b == 30:
            return _Motion(*false_peak)
        return _Motion(1.0 * (b - a) / 3)

    poses, st = chain_poses(idx, measure, fps)
    assert abs(poses[60][1]) < 1e-9 and poses[60][0] == pytest.approx(20.0, rel=1e-6)
    assert st["pairs"] == len(idx) - 2


def test_a_camera_that_stands_still_is_told_from_one_that_moves(src):
    """The stillness of two BEV patches: the same frame twice (a parked camera) against frames 0.1 s
    apart at speed."""
    from bddmap.calibration.odometry import GroundOdometry
    from bddmap.core.video import VideoReader
    from bddmap.trajectory.visual import ODOMETRY, _stillness

    cam = json.loads(src.camera.read_text())
    odo = GroundOdometry(cam["K"], cam["camera_from_ego"], (cam["width"], cam["height"]), cam["hood_rows"], ODOMETRY)
    with VideoReader(src.video) as r:
        a, b = (cv2.cvtColor(r.read(i), cv2.COLOR_BGR2GRAY) for i in (150, 153))
    pa, pb = odo.patch(150, a), odo.patch(153, b)
    assert _stillness(pa, pa) == 0.0
    assert _stillness(pa, pb) > VisualConfig().still_ratio


def test_a_rejected_calibration_without_gps_leaves_no_trajectory(src, tmp_path, capsys):
    """Without GPS the trajectory comes after the calibration: a calibration rejected on a rerun removes it."""
    video, clip_dir = _video_alone(src, tmp_path)
    assert main(["build-pixelmap", str(video), "--no-gps", "--quiet"]) == 0
    assert (clip_dir / "trajectory.json").is_file()
    capsys.readouterr()
    # a 1.5 m lane puts the camera about 0.6 m up, below what the calibration accepts (0.8 m)
    assert main(["build-pixelmap", str(video), "--no-gps", "--lane-width", "1.5", "--quiet"]) == 1
    assert "implausible_extrinsic" in capsys.readouterr().err
    for name in ("calibration.json", "trajectory.json", "pixelmap.json", "pixelmap.png", "elements.json"):
        assert not (clip_dir / name).exists(), name


def test_the_visual_trajectory_holds_a_window_of_patches_not_the_clip(src, monkeypatch):
    """Memory does not grow with the clip: the patches behind the reference and the background window go."""
    from bddmap.calibration.config import CalibrationConfig
    from bddmap.calibration.odometry import GroundOdometry
    from bddmap.calibration.stage import calibrate
    from bddmap.trajectory.visual import visual_trajectory

    cam = json.loads(src.camera.read_text())
    cal = calibrate(src.video, config=CalibrationConfig(height=cam["camera_height"]))
    held = []
    measure = GroundOdometry.measure

    def counting(self, *args, **kw):
        held.append(len(self._patches))
        return measure(self, *args, **kw)

    monkeypatch.setattr(GroundOdometry, "measure", counting)
    traj = visual_trajectory(src.video, cal, 30.0, 360)
    v = VisualConfig()
    window = v.background_window * v.background_stride + int(v.max_hold_s * 10) + 4  # samples
    assert held and max(held) <= window < 120 / 2  # (120 samples in the clip)
    assert traj.report["distance_travelled_m"] > 50


def test_a_rebuilt_visual_trajectory_warns_for_the_annotation_drawn_on_the_old_one(src, tmp_path, capsys):
    """Without GPS the trajectory is the world frame: rebuilt with another camera height, it scales the
    world about the first frame, and a reviewed annotation.json no longer lines up: the command says so."""
    video, clip_dir = _video_alone(src, tmp_path)
    cam = json.loads(src.camera.read_text())
    h = cam["camera_height"]
    assert main(["build-pixelmap", str(video), "--no-gps", "--height", f"{h:.4f}", "--quiet"]) == 0
    assert save_review(open_review(clip_dir)).ok  # the reviewer's work, in this trajectory's world
    capsys.readouterr()
    assert main(["build-pixelmap", str(video), "--no-gps", "--height", f"{h * 1.1:.4f}", "--quiet"]) == 0
    err = capsys.readouterr().err
    assert "warning" in err and "annotation.json" in err and "review it again" in err
    rep = json.loads((clip_dir / "trajectory.json").read_text())["report"]
    assert rep["world_moved_m"] > 1.0  # 10 % of a trajectory over 50 m long
    assert (clip_dir / "annotation.json").is_file()  # the work itself is never touched
