"""bddmap.elements.ruler: the reviewer's ruler on hand-made annotations, and its bad input."""

import pytest
from shapely.geometry import LineString, Polygon

from bddmap.core.annotation import Annotation, Element
from bddmap.core.clipdir import ClipDir
from bddmap.core.errors import InputError
from bddmap.core.geometry import GeoOrigin
from bddmap.elements.ruler import edit_cost, measure, measure_clip, pool, scratch_vertices, vertices_per_100m

ORIGIN = GeoOrigin(40.0, -74.0, 0.0)


def _ann(*elements, clip="c"):
    return Annotation(clip_id=clip, geo_origin=ORIGIN, elements=tuple(elements), source="review")


def _truth():
    curve = LineString([(0, 3.5), (20, 3.5), (30, 4.0), (40, 5.5), (60, 9.0)])
    return _ann(Element("d1", "divider", LineString([(0, 0), (30, 0), (60, 0)])),
                Element("d2", "divider", curve),
                Element("b1", "boundary", LineString([(0, -5), (60, -5)])),
                Element("p1", "ped_crossing", Polygon([(40, -4), (44, -4), (44, 3), (40, 3)])))


def test_an_identical_annotation_scores_ap_1_and_edit_cost_0():
    t = _truth()
    r = measure(t, t)
    for c in ("divider", "ped_crossing", "boundary"):
        assert r[c]["ap"] == 1.0 and r[c]["recall_0.3m"] == pytest.approx(1.0) and r[c]["false_per_100m"] == 0.0
        assert r[c]["edit"]["cost"] == 0 and r[c]["edit_ratio"] == 0.0 and r[c]["edit"]["scratch"] > 0


def test_a_line_shifted_by_1_m_scores_0_at_half_a_metre_and_costs_its_vertices():
    t = _truth()
    shifted = _ann(*[e for e in t.elements if e.id != "b1"],
                   Element("b1", "boundary", LineString([(0, -4.0), (30, -4.0), (60, -4.0)])))
    r = measure(shifted, t)["boundary"]
    assert r["ap_by_threshold"]["0.5"] == 0.0 and r["ap_by_threshold"]["1.5"] == 1.0
    assert r["edit"]["moved"] == 3 and r["edit"]["added"] == 0 and r["edit"]["deleted"] == 0
    assert r["recall_0.3m"] < 0.6


def test_a_missing_line_costs_drawing_it_and_a_spurious_one_one_deletion():
    t = _truth()
    missing = _ann(*[e for e in t.elements if e.id != "d2"],
                   Element("x", "divider", LineString([(0, 30), (50, 30)])))
    r = measure(missing, t)["divider"]
    d2 = next(e for e in t.elements if e.id == "d2").geometry
    assert r["edit"]["drawn"] == scratch_vertices(d2) == 5
    assert r["edit"]["deleted"] == 1 and r["edit"]["cost"] == 5 + 1
    d1 = next(e for e in t.elements if e.id == "d1").geometry
    assert scratch_vertices(d1) == 2  # its middle vertex lies on the line: drawing it takes 2 clicks
    assert r["edit_ratio"] == pytest.approx(6 / (2 + 5))
    assert r["false_per_100m"] == pytest.approx(100 * 50 / (60 + d2.length), rel=0.01)


def test_a_straight_prediction_of_a_curve_adds_the_bend():
    truth = [LineString([(0, 0), (20, 0), (30, 0.6), (40, 2.0)])]
    cost = edit_cost([LineString([(0, 0), (40, 0)])], truth)
    assert cost["moved"] == 1 and cost["added"] >= 1  # the far end dragged onto the bend, a vertex added in it
    dense = LineString([(x, 0.0) for x in range(0, 61)])  # 61 vertices on a straight line
    assert edit_cost([dense], [LineString([(0, 0), (60, 0)])])["cost"] == 0
    assert vertices_per_100m([Element("a", "divider", dense)]) == pytest.approx(100 * 61 / 60)


def test_pool_weights_by_length():
    t = _truth()
    one, two = measure(t, t), measure(_ann(*t.elements[2:]), t)
    p = pool([one, two])
    assert p["divider"]["clips"] == 2 and p["divider"]["recall_0.3m"] == pytest.approx(0.5, abs=0.01)
    assert p["boundary"]["edit_ratio"] == 0.0


def test_bad_input_ends_in_one_clear_line(tmp_path):
    t = _truth()
    with pytest.raises(InputError, match="no elements"):
        measure(t, _ann())
    with pytest.raises(InputError, match="clip"):
        measure(_ann(*t.elements, clip="other"), t)
    clip = ClipDir(tmp_path / "clip").ensure()
    with pytest.raises(InputError, match="no pixelmap.json") as e:
        measure_clip(clip, tmp_path / "truth")
    assert "\n" not in str(e.value) and str(clip.root) in str(e.value)


def test_a_partial_or_broken_line_is_extended_not_redrawn():
    truth = [LineString([(0, 0), (60, 0)])]
    half = edit_cost([LineString([(0, 0.05), (30, 0.05)])], truth)
    assert half == {"moved": 0, "added": 1, "deleted": 0, "drawn": 0, "cost": 1, "scratch": 2}  # its far end added
    broken = edit_cost([LineString([(0, 0), (25, 0)]), LineString([(28, 0), (60, 0)])], truth)
    assert broken["deleted"] == 1 and broken["drawn"] == 0 and broken["cost"] == 2  # one piece deleted, the other extended
    off = edit_cost([LineString([(0, 3), (30, 3)])], truth)  # 3 m away: along no truth
    assert off["deleted"] == 1 and off["drawn"] == 2


def test_a_reviewer_redraws_what_would_take_longer_to_edit():
    truth = [LineString([(0, 0), (60, 0)])]  # drawn in 2 clicks
    zigzag = LineString([(x, 0.5 * (-1) ** k) for k, x in enumerate(range(0, 61, 5))])  # 13 vertices 0.5 m off
    cost = edit_cost([zigzag], truth)
    assert cost == {"moved": 0, "added": 0, "deleted": 1, "drawn": 2, "cost": 3, "scratch": 2}


def test_the_truth_moves_with_the_frame_that_wrote_its_pixel():
    """Two frames 10 m apart whose pose errors differ (the second 1 m off east): a point beside
    the first frame but drawn on the map by the second moves with the second; where no frame
    wrote the pixel it keeps the nearest frame's move."""
    import numpy as np

    from bddmap.core.geometry import PixelmapGrid
    from bddmap.elements.evaluate import nearest_frame_mover, writer_frame_mover
    from bddmap.pixelmap.mosaic import SOURCE_NONE

    true_xy = np.array([[0.0, 0.0], [10.0, 0.0]])
    M = np.stack([np.eye(3), np.eye(3)])
    M[1, 0, 2] = 1.0  # frame 1's estimated pose: 1 m east of its true one
    g = PixelmapGrid(x0=-5.0, y0=5.0, resolution=0.1, width=200, height=100)
    source = np.full((g.height, g.width), 1, np.uint16)  # frame 1 drew the north half (y > 0) ...
    source[50:] = 0  # ... frame 0 the south half ...
    source[:, :30] = SOURCE_NONE  # ... and no frame the westmost 3 m (x < -2)
    line = [(1.0, 0.5), (2.0, 0.5)]
    assert np.allclose(nearest_frame_mover(true_xy, M)(line), [(1.0, 0.5), (2.0, 0.5)])
    assert np.allclose(writer_frame_mover(true_xy, M, source, g)(line), [(2.0, 0.5), (3.0, 0.5)])
    south = [(1.0, -0.5), (2.0, -0.5)]  # drawn by frame 0: not moved; near frame 1, by frame 0 too
    assert np.allclose(writer_frame_mover(true_xy, M, source, g)(south), south)
    assert np.allclose(writer_frame_mover(true_xy, M, source, g)([(9.0, -2.0)]), [(9.0, -2.0)])
    assert np.allclose(nearest_frame_mover(true_xy, M)([(9.0, -2.0)]), [(10.0, -2.0)])
    assert np.allclose(writer_frame_mover(true_xy, M, source, g)([(-4.0, 0.5)]), [(-4.0, 0.5)])
    # a point on frame 1's pixels moves with it even where that move lands beyond them; one beside
    # them, on unwritten ground, keeps the nearest frame's move
    source[:, :] = SOURCE_NONE
    source[:, 50:60] = 1  # only x in [0, 1) written by frame 1
    assert np.allclose(writer_frame_mover(true_xy, M, source, g)([(0.5, 0.5)]), [(1.5, 0.5)])
    assert np.allclose(writer_frame_mover(true_xy, M, source, g)([(-0.5, 0.5)]), [(-0.5, 0.5)])


def test_the_truth_is_seen_by_the_true_camera_and_drawn_by_the_estimated_one():
    """A camera height 10 % high draws the ground 10 % farther from the camera, to the side as
    ahead; a pitch too low draws the far ground farther still; the same camera draws it in place."""
    from dataclasses import replace

    import numpy as np

    from bddmap.core.geometry import transform_points
    from bddmap.core.products import Calibration
    from bddmap.elements.evaluate import ground_as_seen

    cam = Calibration(width=640, height_px=360, focal=350.0, yaw=0.01, pitch=0.06, roll=0.0, camera_height=1.4)
    pts = np.array([[6.0, 0.0], [10.0, 5.0], [20.0, -3.5]])
    assert np.allclose(transform_points(ground_as_seen(cam, cam), pts), pts)
    high = replace(cam, camera_height=1.54)
    assert np.allclose(transform_points(ground_as_seen(cam, high), pts), 1.1 * pts)
    low = transform_points(ground_as_seen(cam, replace(cam, pitch=0.05)), pts)
    far = np.hypot(*low.T) / np.hypot(*pts.T)
    assert far[0] > 1.0 and far[2] > far[1] > far[0]  # the farther, the more


def test_what_a_map_shows_stops_short_of_its_edges(tmp_path):
    """``shown_mask``: the written pixels of pixelmap_source.png 1 m in from their edge, the image's
    own border included (the image is cropped to what was written); a hole no frame wrote too."""
    import numpy as np

    from bddmap.core.geometry import PixelmapGrid
    from bddmap.core.io import write_image
    from bddmap.elements.polyline import sample_mask
    from bddmap.pixelmap.mosaic import SOURCE_NONE
    from bddmap.pixelmap.stage import shown_mask

    clip = ClipDir(tmp_path / "c")
    clip.ensure()
    src = np.full((100, 401), 7, np.uint16)  # 0.05 m pixels: 5 m x 20 m, all written ...
    src[40:60, 200:220] = SOURCE_NONE  # ... but a 1 m hole (x 10-11 m, y -2..-3 m)
    write_image(clip.path("pixelmap_source"), src)
    clip.path("pixelmap_meta").write_text('{"source_none": 65535}')
    g = PixelmapGrid(x0=0.0, y0=0.0, resolution=0.05, width=401, height=100)
    m, mg = shown_mask(clip, g, 1.0)

    def shown(*xy):
        return sample_mask(m, mg, np.array(xy, float)).tolist()

    assert shown((5.0, -2.5), (15.0, -2.5), (1.4, -1.4), (18.6, -3.6)) == [True] * 4
    assert shown((0.6, -2.5), (19.4, -2.5), (5.0, -0.6), (5.0, -4.4)) == [False] * 4  # the border
    assert shown((10.5, -2.5), (9.4, -2.5), (11.6, -2.5), (10.5, -1.4)) == [False] * 4  # the hole
    assert shown((8.5, -2.5), (12.6, -2.5)) == [True] * 2
    m0, _ = shown_mask(clip, g, 0.0)
    assert m0.sum() == m0.size - 25  # only the hole's 5 x 5 blocks unwritten
