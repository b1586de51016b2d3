"""bddmap.calibration.lanes: the classical detector on rendered frames, and the lanes JSON format."""

import json
import time

import numpy as np
import pytest
from conftest import render_road_frame

from bddmap.core import geometry as G
from bddmap.core.errors import InputError
from bddmap.calibration.lane_detector import DetectorConfig, LaneDetector
from bddmap.calibration.lanes import FrameLanes, LaneLine, ego_pair, fit_image_line, lanes_to_json, load_lanes, save_lanes
from bddmap.core.schemas import validate


def true_image_line(K, T, y):
    """Normalised homogeneous image line of the ground line ego y = const."""
    uv, _ = G.project_ego_points(K, T, np.array([[5.0, y, 0.0], [60.0, y, 0.0]]))
    l = np.cross(np.r_[uv[0], 1.0], np.r_[uv[1], 1.0])
    return l / np.hypot(l[0], l[1])


def max_distance(points, l):
    return float(np.abs(np.c_[points, np.ones(len(points))] @ l).max())


@pytest.mark.parametrize("seed", [0, 1, 2, 3])
def test_detector_finds_the_two_ego_lines(seed):
    rng = np.random.default_rng(seed)
    yaw, pitch = np.radians(rng.uniform(-4, 4)), np.radians(rng.uniform(-1, 4))
    h, off = rng.uniform(1.2, 1.6), rng.uniform(-0.4, 0.4)
    hood = int(rng.integers(0, 80))
    img, K, T = render_road_frame(1280, 720, yaw, pitch, h, offset=off, phase=rng.uniform(0, 12), hood_rows=hood, seed=seed)
    det = LaneDetector((1280, 720), hood_v=720 - hood if hood else None)
    res = det.detect(img, index=7)
    assert res.index == 7
    left, right = res.ego_lines()
    assert left is not None and right is not None
    assert res.confidence >= 0.3
    assert max_distance(left.points, true_image_line(K, T, off + 1.8)) < 2.0
    assert max_distance(right.points, true_image_line(K, T, off - 1.8)) < 2.0
    # polylines run from the bottom (near) to the top (far), inside the image
    for ln in (left, right):
        assert ln.points[0, 1] > ln.points[-1, 1]
        assert ln.type in ("dashed", "solid")
    # the solid outer lines are found too, and typed solid
    others = [ln for ln in res.lines if ln.side is None]
    assert any(ln.type == "solid" for ln in others)


@pytest.mark.parametrize("seed", [0, 1])
def test_a_lane_with_one_painted_line_takes_the_road_edge(seed):
    """A dashed line on the left and the asphalt's edge on the right (a curb, no edge line): the right ego
    line is the edge (type boundary) where it is on the ground; with a painted line inside it, the paint."""
    rng = np.random.default_rng(seed)
    yaw, pitch = np.radians(rng.uniform(-3, 3)), np.radians(rng.uniform(0, 3))
    h, off, curb = rng.uniform(1.2, 1.6), rng.uniform(-0.3, 0.3), -float(rng.uniform(2.0, 2.6))
    img, K, T = render_road_frame(1280, 720, yaw, pitch, h, offset=off, phase=rng.uniform(0, 12), seed=seed,
                                  lines=[(off + 1.8, "dashed"), (off + 5.4, "solid")], curb=curb)
    left, right = LaneDetector((1280, 720)).detect(img).ego_lines()
    assert left is not None and left.type == "dashed" and max_distance(left.points, true_image_line(K, T, off + 1.8)) < 2.0
    assert right is not None and right.type == "boundary"
    assert max_distance(right.points, true_image_line(K, T, curb)) < 3.0
    painted, _, _ = render_road_frame(1280, 720, yaw, pitch, h, offset=off, seed=seed,
                                      lines=[(off + 1.8, "dashed"), (off - 1.8, "solid")], curb=curb)
    _, right = LaneDetector((1280, 720)).detect(painted).ego_lines()
    assert right.type == "solid" and max_distance(right.points, true_image_line(K, T, off - 1.8)) < 2.0
    no_edges = LaneDetector((1280, 720), config=DetectorConfig(road_edges=False)).detect(img)
    assert no_edges.ego_lines()[1] is None
    # no paint at all: two road edges make no pair (the edge only stands in for one missing line)
    bare, _, _ = render_road_frame(1280, 720, yaw, pitch, h, offset=off, seed=seed, lines=[], curb=curb)
    assert LaneDetector((1280, 720)).detect(bare).ego_lines() == (None, None)


def test_detector_on_a_road_without_markings_finds_no_pair():
    img, _, _ = render_road_frame(1280, 720, 0.02, 0.03, lines=[])
    res = LaneDetector((1280, 720)).detect(img)
    assert res.confidence == 0.0
    assert res.ego_lines() == (None, None)
    assert LaneDetector((1280, 720)).detect(np.zeros((720, 1280), np.uint8)).lines == ()


def test_detector_is_fast_on_720p():
    img, _, _ = render_road_frame(1280, 720, 0.02, 0.03, phase=3.0)
    det = LaneDetector((1280, 720))
    det.detect(img)
    t = time.perf_counter()
    for _ in range(20):
        det.detect(img)
    ms = (time.perf_counter() - t) / 20 * 1000
    assert ms < 15.0, f"{ms:.1f} ms per 1280x720 frame"


def test_detector_refuses_a_frame_of_another_size():
    with pytest.raises(ValueError, match="expects 1280x720"):
        LaneDetector((1280, 720)).detect(np.zeros((360, 640, 3), np.uint8))


def test_fit_image_line_and_straightness():
    p = np.array([[0.0, 0.0], [1.0, 2.0], [2.0, 4.0], [3.0, 6.0]])
    l, rms, sag = fit_image_line(p)
    assert rms < 1e-9 and sag < 1e-9
    assert abs(l @ [4.0, 8.0, 1.0]) < 1e-9
    bent = np.array([[0.0, 0.0], [1.0, 10.0], [0.0, 20.0]])
    assert fit_image_line(bent)[2] > 0.3


def test_ego_pair_without_side_takes_the_innermost_lines():
    W, H = 1280, 720
    mk = lambda ub: LaneLine(np.array([[ub, 719.0], [640 + (ub - 640) * 0.1, 380.0]]), 0.9)  # noqa: E731
    fl = FrameLanes(3, (mk(100.0), mk(420.0), mk(900.0), mk(1200.0), LaneLine(np.array([[500.0, 719.0], [640.0, 380.0]]), 0.9, "boundary")))
    left, right = ego_pair(fl, (W, H))
    assert left.points[0, 0] == 420.0 and right.points[0, 0] == 900.0
    assert ego_pair(FrameLanes(3, (mk(420.0),)), (W, H)) is None
    assert ego_pair(fl, (W, H), min_confidence=0.95) is None


def test_lanes_json_round_trip_and_scaling(tmp_path):
    img, K, T = render_road_frame(1280, 720, 0.03, 0.02)
    res = LaneDetector((1280, 720)).detect(img, index=12)
    path = save_lanes(tmp_path / "lanes.json", [res, FrameLanes(20)], (1280, 720), "bddmap.lanes.LaneDetector")
    doc = json.loads(path.read_text())
    validate("lanes", doc)
    back = load_lanes(path, (1280, 720))
    assert sorted(back) == [12, 20]
    assert back[20].lines == ()
    assert len(res.lines) >= 2 and len(back[12].lines) == len(res.lines)  # the ego lines at least
    for a, b in zip(back[12].lines, res.lines):
        np.testing.assert_allclose(a.points, b.points, atol=0.01)
        assert (a.side, a.type) == (b.side, b.type)
    # a file for half-size frames is scaled to the video's size
    half = lanes_to_json([FrameLanes(5, (LaneLine(np.array([[10.0, 300.0], [200.0, 200.0]])),))], (640, 360), "x")
    (tmp_path / "half.json").write_text(json.dumps(half))
    got = load_lanes(tmp_path / "half.json", (1280, 720))
    np.testing.assert_allclose(got[5].lines[0].points, [[20.0, 600.0], [400.0, 400.0]])
    assert got[5].lines[0].confidence == 1.0


def test_lanes_json_errors_name_the_file(tmp_path):
    p = tmp_path / "bad.json"
    p.write_text(json.dumps({"format": "bddmap.lanes", "format_version": 1, "image_size": [1280, 720],
                             "frames": [{"index": 1, "lines": [{"points": [[1, 2]]}]}]}))
    with pytest.raises(InputError, match="bad.json"):
        load_lanes(p)
    doc = lanes_to_json([FrameLanes(1), FrameLanes(1)], (1280, 720), "x")
    p.write_text(json.dumps(doc))
    with pytest.raises(InputError, match="frame 1 is listed twice"):
        load_lanes(p)
    p.write_text(json.dumps(lanes_to_json([FrameLanes(1)], (1000, 1000), "x")))
    with pytest.raises(InputError, match="aspect ratio"):
        load_lanes(p, (1280, 720))
    two_left = {"format": "bddmap.lanes", "format_version": 1, "image_size": [1280, 720],
                "frames": [{"index": 3, "lines": [{"points": [[100, 700], [600, 400]], "side": "left"},
                                                  {"points": [[1100, 700], [700, 400]], "side": "left"}]}]}
    p.write_text(json.dumps(two_left))
    with pytest.raises(InputError, match="frame 3: more than one line has side 'left'"):
        load_lanes(p)
