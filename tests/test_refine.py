"""Pose refinement (bddmap/pixelmap/refine.py, ``build-pixelmap --refine``) on real files."""

import json
import subprocess
import sys
from pathlib import Path

import cv2
import numpy as np
import pytest

from bddmap.core.clipdir import ClipDir
from bddmap.core.schemas import validate
from bddmap.elements.evaluate import truth_as_drawn
from bddmap.export.inputs import load_poses
from bddmap.core.errors import InputError
from bddmap.nemo.bev_sources import check_poses
from bddmap.nemo.data import load_scene
from bddmap.pixelmap.registration import RefineConfig, phase_correlate, register_pair
from bddmap.pixelmap.stage import map_poses

#: a short clip with poor GPS (sigma 4 m, tau 10 s); the seed was checked to refine well
REFINE_SYNTH = {"seed": 1, "duration": 10.0, "width": 640, "height": 360, "scenario": "mixed",
                "gps_sigma": 4.0, "gps_tau": 10.0}


def _texture(shape, seed=0):
    """A road-like test image: smooth grain plus a few bright lines (float32)."""
    rng = np.random.default_rng(seed)
    t = cv2.GaussianBlur(rng.normal(0, 1, shape).astype(np.float32), (0, 0), 1.5) * 20
    t[:, 40:43] += 120
    t[90:93, :] += 120
    t[30:150:24, 150:156] += 120
    return t


@pytest.mark.parametrize("shift", [(7.3, -4.6), (-12.0, 3.25), (0.4, 0.0)])
def test_phase_correlation_recovers_a_known_shift(shift):
    a = _texture((200, 260))
    M = np.float32([[1, 0, shift[0]], [0, 1, shift[1]]])
    b = cv2.warpAffine(a, M, (260, 200), flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_REFLECT)
    m = phase_correlate(a, b, 30)
    assert m is not None and m.psr > 10
    assert np.abs(m.shift - shift).max() < 1.0, m.shift  # within 1 px (it is ~0.1 px)
    # the search window is respected: a shift outside it is not found
    far = phase_correlate(a, cv2.warpAffine(a, np.float32([[1, 0, 40], [0, 1, 0]]), (260, 200)), 10)
    assert far is None or np.abs(far.shift).max() <= 10


def test_register_pair_recovers_a_pose_error():
    """Two BEV patches of the same ground, frame i's pose off by (0.30, -0.20) m and 0.5 deg:
    the measured shift and yaw of frame i's content are that error."""
    cfg = RefineConfig()
    rows, cols = int(2 * cfg.y_max / cfg.resolution), int((cfg.x_max - cfg.x_min) / cfg.resolution)
    big = _texture((rows + 400, cols + 400), seed=2)
    from bddmap.pixelmap.registration import ego_from_bev
    from bddmap.core.geometry import world_from_ego

    E = ego_from_bev(cfg)
    # the ground texture lives on a world grid: world = (u, v) * r
    r = cfg.resolution
    world_from_tex = np.array([[r, 0, -200 * r], [0, r, -200 * r], [0, 0, 1.0]])

    def patch(true_pose):
        tex_from_bev = np.linalg.inv(world_from_tex) @ world_from_ego(true_pose) @ E
        g = cv2.warpAffine(big, tex_from_bev[:2], (cols, rows), flags=cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP)
        return cv2.GaussianBlur(g, (0, 0), 0.6) - cv2.GaussianBlur(g, (0, 0), 6.0), np.ones((rows, cols), bool)

    true_j, true_i = np.array([0.0, 0.0, 0.0]), np.array([4.0, 0.2, 0.0])
    err = np.array([0.30, -0.20, np.radians(0.5)])
    m = register_pair(1, 0, patch(true_i), patch(true_j), true_i + err, true_j, cfg)
    assert m is not None
    # content of frame i is carried by its pose error: at the overlap centre it lies err_t + yaw x lever arm away
    lever = m.centre_world - (true_i + err)[:2]
    expect = err[:2] + err[2] * np.array([-lever[1], lever[0]])
    assert np.abs(m.shift_world - expect).max() < cfg.resolution, (m.shift_world, expect)
    assert m.yaw is not None and abs(np.degrees(m.yaw) - 0.5) < 0.1


@pytest.fixture(scope="module")
def refined_clip(synth_clip, tmp_path_factory):
    """(clip folder, SynthResult) of ``build-pixelmap --refine`` through the CLI."""
    synth = synth_clip(**REFINE_SYNTH)
    out = tmp_path_factory.mktemp("refine") / synth.clip_id
    r = subprocess.run([sys.executable, "-m", "bddmap", "build-pixelmap", str(synth.video), "--info", str(synth.info),
                        "--out", str(out), "--refine", "--quiet"], capture_output=True, text=True)
    assert r.returncode == 0, r.stderr
    return out, synth


def test_cli_refine_writes_a_valid_pixelmap_json(refined_clip):
    out, _ = refined_clip
    meta = json.loads((out / "pixelmap.json").read_text())
    validate("pixelmap", meta, out / "pixelmap.json")
    rp = meta["refined_poses"]
    traj = json.loads((out / "trajectory.json").read_text())
    assert rp["frame_count"] == traj["frame_count"] == len(rp["x"])
    assert rp["report"]["used"] > 20 and rp["report"]["inliers"] > 0.8 * rp["report"]["used"]
    assert meta["produced_by"]["config"]["pixelmap"]["refine"] is True
    # trajectory.json is left as the GPS stage wrote it: the refined poses differ from it
    assert not np.allclose(rp["yaw"], traj["frames"]["yaw"])
    assert (out / "pixelmap.png").is_file() and (out / "pixelmap_source.png").is_file()


def _rpe(est, true, lag):
    dp = (est[lag:, :2] - est[:-lag, :2]) - (true[lag:, :2] - true[:-lag, :2])
    dy = (est[lag:, 2] - est[:-lag, 2]) - (true[lag:, 2] - true[:-lag, 2])
    dy = (dy + np.pi) % (2 * np.pi) - np.pi
    return float(np.sqrt(np.mean(np.sum(dp**2, axis=1)))), float(np.degrees(np.sqrt(np.mean(dy**2))))


def test_refinement_lowers_the_one_second_relative_pose_error(refined_clip):
    out, synth = refined_clip
    P = json.loads(Path(synth.poses).read_text())
    true = np.array([[f["x"], f["y"], f["yaw"]] for f in P["frames"]])
    traj = json.loads((out / "trajectory.json").read_text())["frames"]
    gps = np.c_[traj["x"], traj["y"], traj["yaw"]]
    rp = json.loads((out / "pixelmap.json").read_text())["refined_poses"]
    ref = np.c_[rp["x"], rp["y"], rp["yaw"]].astype(float)
    (t0, y0), (t1, y1) = _rpe(gps, true, 30), _rpe(ref, true, 30)
    # the heading, the GPS trajectory's weak point, improves by far (checked: 0.95 -> 0.41 deg), the
    # position too (0.208 -> 0.165 m)
    print(f"RPE 1 s: {t0:.3f} m {y0:.3f} deg -> {t1:.3f} m {y1:.3f} deg")
    assert y1 < 0.6 * y0, (y0, y1)
    assert t1 < t0 - 0.015, (t0, t1)


def test_what_lies_on_a_refined_map_uses_its_refined_poses(refined_clip):
    """The pre-annotations, the review's frame lookup and the reviewer's truth all lie on
    pixelmap.png, which --refine drew with the refined poses, not trajectory.json's."""
    from annotation_tool.frames import FrameLocator

    out, synth = refined_clip
    clip = ClipDir(out)
    poses, source = map_poses(clip)
    rp = json.loads((out / "pixelmap.json").read_text())["refined_poses"]
    assert source == "pixelmap_refined"
    np.testing.assert_allclose(poses[:, 2], np.asarray(rp["yaw"], float))
    traj = clip.load_trajectory()
    assert np.abs(poses[:, :2] - traj.poses[:, :2]).max() > 0.05  # (else this test could not tell them apart)
    np.testing.assert_allclose(FrameLocator.from_clip(out).poses, poses)
    np.testing.assert_allclose(load_poses(clip), poses)  # the nuScenes and mask exports' per-frame poses
    scene = load_scene(clip, synth.clip_id)  # NeMO's
    assert scene.pose_source == "pixelmap_refined"
    np.testing.assert_allclose(scene.poses, poses)
    # predictions made on this clip (poses from the scene) pass the fusion's pose check; the
    # trajectory's own poses, which the map was not drawn with, are further off than its tolerance here
    check_poses(poses[::3], np.arange(0, len(poses), 3), map_poses(clip)[0], out / "p.npz", out / "pixelmap.json")
    with pytest.raises(InputError, match="disagree"):
        check_poses(traj.poses[::3], np.arange(0, len(poses), 3), poses, out / "p.npz", out / "pixelmap.json",
                    tolerance=(0.05, 0.05))
    assert json.loads((out / "reports" / "elements.json").read_text())["decode"] == "shared with the pixel-map pass"
    assert json.loads((out / "reports" / "elements.json").read_text())["poses"] == "pixelmap_refined"
    # the truth as a reviewer draws it on this map moves with the refined poses
    drawn = truth_as_drawn(Path(synth.poses).parent, clip)
    raw = (out / "pixelmap.json").read_bytes()
    meta = json.loads(raw)
    (out / "pixelmap.json").write_text(json.dumps({k: v for k, v in meta.items() if k != "refined_poses"}))
    try:
        assert map_poses(clip)[1] == "trajectory"
        plain = truth_as_drawn(Path(synth.poses).parent, clip)
        # refined poses that are not one per frame: one clear error naming pixelmap.json
        bad = {**meta, "refined_poses": {**meta["refined_poses"], "yaw": meta["refined_poses"]["yaw"][:-1]}}
        (out / "pixelmap.json").write_text(json.dumps(bad))
        with pytest.raises(InputError, match="refined_poses") as e:
            map_poses(clip)
        assert e.value.path == str(out / "pixelmap.json") or Path(e.value.path) == out / "pixelmap.json"
    finally:
        (out / "pixelmap.json").write_bytes(raw)
    moved = [a.geometry.hausdorff_distance(b.geometry) for a, b in zip(drawn.elements, plain.elements)]
    assert max(moved) > 0.05, moved


def test_build_dataset_refine_draws_its_maps_with_refined_poses(refined_clip, tmp_path):
    """``build-dataset --refine`` fuses each clip's poses as ``build-pixelmap --refine`` does."""
    out, synth = refined_clip
    ds = tmp_path / "ds"
    r = subprocess.run([sys.executable, "-m", "bddmap", "build-dataset", str(Path(synth.video).parent),
                        str(Path(synth.info).parent), "--out", str(ds), "--workers", "1", "--refine", "--quiet"],
                       capture_output=True, text=True)
    assert r.returncode == 0, r.stderr
    meta = json.loads((ds / "clips" / synth.clip_id / "pixelmap.json").read_text())
    assert meta["produced_by"]["config"]["pixelmap"]["refine"] is True
    single = json.loads((out / "pixelmap.json").read_text())["refined_poses"]
    np.testing.assert_allclose(meta["refined_poses"]["yaw"], single["yaw"], atol=1e-6)
