"""The elements stage (bddmap.elements.stage*) on real clip folders: synthetic truth, a road of
known markings, a road without markings."""

import json
import shutil

import cv2
import numpy as np
import pytest
from shapely.geometry import LineString

from bddmap.elements import stage as elements
from bddmap.pixelmap import stage as pixelmap
from bddmap.core.annotation import load_annotation
from bddmap.core.clipdir import ClipDir
from bddmap.elements.stage import ElementsConfig
from bddmap.elements.detect import EvidenceGrid, FrameEvidence
from bddmap.elements.evaluate import evaluate_clip, seen_area, truth_clip_folder, truth_in_area, truth_on_estimated_map
from bddmap.elements.pieces import link_pieces
from bddmap.elements.polyline import smooth_polyline
from bddmap.core.errors import BddmapError
from bddmap.core.schemas import validate

from conftest import write_road_video, write_straight_info

SYNTH = {"duration": 4.0, "scenario": "straight", "seed": 1}


@pytest.fixture(scope="module")
def truth_clip(synth_clip, tmp_path_factory):
    """A clip folder with the true trajectory and camera of a small synthetic clip, its
    pixel map and its elements."""
    r = synth_clip(**SYNTH)
    clip = truth_clip_folder(r.video.parent.parent, r.clip_id, tmp_path_factory.mktemp("el") / r.clip_id)
    pixelmap.run_stage(clip)
    res = elements.run_stage(clip)
    return r, clip, res


def test_truth_folder_is_valid(truth_clip):
    r, clip, _ = truth_clip
    for name in ("trajectory", "calibration"):
        validate(name, clip.load_json(name), clip.path(name))
    cal = clip.load_json("calibration")
    cam = json.loads(r.camera.read_text())
    assert np.allclose(cal["camera_from_ego"], cam["camera_from_ego"], atol=1e-6)
    traj = clip.load_json("trajectory")
    poses = json.loads(r.poses.read_text())["frames"]
    assert traj["frame_count"] == len(poses)
    assert traj["frames"]["x"][-1] == pytest.approx(poses[-1]["x"], abs=1e-3)


def test_true_poses_find_dividers_and_boundaries(truth_clip):
    r, clip, res = truth_clip
    assert not res.skipped
    ann = load_annotation(clip.path("elements"))  # validates against the annotation schema
    assert ann.source == "elements" and ann.clip_id == r.clip_id
    assert ann.geo_origin == load_annotation(r.map).geo_origin
    ap = evaluate_clip(clip, r.map)
    assert ap["ap"]["divider"]["1"] >= 0.7, ap
    assert ap["ap"]["boundary"]["1.5"] >= 0.5, ap
    for e in ann.elements:
        assert 0.0 < e.confidence < 1.0
        if e.cls == "divider":
            assert e.attributes["style"] in ("solid", "dashed", "double")
            assert e.attributes["color"] in ("white", "yellow")
            assert len(e.geometry.coords) >= 2
    produced = clip.load_json("elements")["produced_by"]
    assert produced["stage"] == "elements" and set(produced["inputs"]) >= {"video", "trajectory", "calibration"}
    rep = clip.load_json("reports/elements.json")
    assert rep["counts"]["divider"] == len(ann.of_class("divider")) and rep["seconds"] > 0
    # light to edit: lines Douglas-Peucker simplified (0.1 m), many fewer vertices than one every 1.5 m
    v = rep["vertices_per_100m"]
    assert v["after"] < 0.5 * v["before"] and v["before"] >= 100 / 1.6


def test_true_map_colour_of_the_centre_line(truth_clip):
    r, clip, _ = truth_clip
    truth = truth_in_area(load_annotation(r.map), seen_area(clip))
    ann = load_annotation(clip.path("elements"))
    assert truth.of_class("divider") and ann.of_class("divider")
    for t in truth.of_class("divider"):
        near = min(ann.of_class("divider"), key=lambda e: e.geometry.distance(t.geometry.interpolate(0.5, normalized=True)))
        assert near.attributes["color"] == t.attributes["color"], (t.attributes, near.attributes)


def test_rerun_skips_when_up_to_date(truth_clip):
    _, clip, _ = truth_clip
    before = clip.path("elements").read_bytes()
    again = elements.run_stage(clip)
    assert again.skipped and clip.path("elements").read_bytes() == before
    assert len(again.annotation.elements) == len(load_annotation(clip.path("elements")).elements)
    other = elements.run_stage(clip, ElementsConfig(frame_step=4))  # another config: redone
    assert not other.skipped
    assert elements.run_stage(clip, ElementsConfig(frame_step=4)).skipped
    assert not elements.run_stage(clip, ElementsConfig(frame_step=4), force=True).skipped


def test_a_newer_vectorizer_redoes_the_elements_of_an_older_one(truth_clip, monkeypatch):
    """Elements made by an older vectorizer (same config) are redone once, then skipped again."""
    _, clip, _ = truth_clip
    elements.run_stage(clip)  # up to date with this version (the tests before may have changed its config)
    assert elements.run_stage(clip).skipped
    monkeypatch.setattr(elements, "METHOD_VERSION", elements.METHOD_VERSION + 1)
    assert not elements.run_stage(clip).skipped
    assert elements.run_stage(clip).skipped


def test_own_decode_gives_what_the_pixel_map_pass_shares(truth_clip, tmp_path):
    """A resumed batch may run the elements stage alone (its pixel map already done): it then
    decodes the frames itself and reads the map's edge from ``pixelmap_source.png``, and must find
    exactly what the shared pixel-map pass found (its frames and the raster it wrote)."""
    import shutil

    from bddmap.core.clipdir import ClipDir
    from bddmap.pixelmap.stage import shown_from_written, shown_mask

    _, clip, _ = truth_clip
    copy = ClipDir(shutil.copytree(clip.root, tmp_path / clip.root.name))
    ev = elements.SharedEvidence()
    pixelmap.run_stage(copy, force=True, frame_consumer=ev)
    blocks, grid = ev.written_blocks
    assert grid == copy.load_pixelmap(require_image=False).grid
    (m1, g1), (m2, g2) = shown_from_written(blocks, grid), shown_mask(copy, grid)
    assert g1 == g2 and np.array_equal(m1, m2) and 0 < m1.mean() < 1
    shared = elements.run_stage(copy, force=True, evidence=ev)
    own = elements.run_stage(copy, force=True)
    assert shared.report["decode"] == "shared with the pixel-map pass" and own.report["decode"] == "own"
    assert shared.annotation.elements
    a, b = (json.loads(json.dumps([e.to_json() for e in r.annotation.elements])) for r in (shared, own))
    assert a == b


def test_truth_on_estimated_map_with_true_poses_is_the_truth(truth_clip, tmp_path):
    """With the true poses as the estimate, the truth drawn on the map is the truth itself;
    an existing annotation is never overwritten."""
    import shutil

    from bddmap.core.clipdir import ClipDir

    r, clip, _ = truth_clip
    dst = ClipDir(tmp_path / r.clip_id).ensure()
    shutil.copy(clip.path("trajectory"), dst.path("trajectory"))
    n = truth_on_estimated_map(r.truth_dir, dst.root)
    truth, ann = load_annotation(r.map), dst.load_annotation()
    assert n == len(truth.elements) == len(ann.elements) > 0
    assert ann.source == "review" and ann.clip_id == r.clip_id and ann.geo_origin == truth.geo_origin
    for a, t in zip(ann.elements, truth.elements):
        assert (a.id, a.cls) == (t.id, t.cls) and a.geometry.hausdorff_distance(t.geometry) < 0.05
    assert truth_on_estimated_map(r.truth_dir, dst.root) is None


def test_truth_on_estimated_map_follows_the_estimated_camera(truth_clip, tmp_path):
    """With the true poses but a calibration whose camera height is 8 % high, every truth point is
    drawn 8 % farther from the frame that saw it (here the nearest: no source map) -- where the
    map shows it."""
    import shutil

    import numpy as np
    import shapely
    from shapely.geometry import Polygon

    from bddmap.core.clipdir import ClipDir
    from bddmap.core.products import Calibration

    r, clip, _ = truth_clip
    dst = ClipDir(tmp_path / r.clip_id).ensure()
    shutil.copy(clip.path("trajectory"), dst.path("trajectory"))
    cal = clip.load_calibration()
    high = Calibration.from_json({**cal.to_json(r.clip_id), "camera_height": 1.08 * cal.camera_height})
    dst.save_json("calibration", high.to_json(r.clip_id), {"stage": "test"})
    assert dst.load_calibration().camera_height == pytest.approx(1.08 * cal.camera_height)
    truth_on_estimated_map(r.truth_dir, dst.root)
    frames = shapely.points(clip.load_trajectory().poses[:, :2])
    truth, ann = load_annotation(r.map), dst.load_annotation()
    checked = 0
    for a, t in zip(ann.elements, truth.elements):
        line_t, line_a = (g.exterior if isinstance(g, Polygon) else g for g in (t.geometry, a.geometry))
        k = int(np.argmin(shapely.distance(frames, line_t)))  # the frame nearest the line is the nearest of its nearest point
        d_t, d_a = line_t.distance(frames[k]), line_a.distance(frames[k])
        if d_t > 3.0:
            assert d_a == pytest.approx(1.08 * d_t, abs=0.05), (t.id, d_t, d_a)
            checked += 1
    assert checked >= 2


def test_a_pitch_error_does_not_fold_the_far_truth_onto_the_map(truth_clip, tmp_path):
    """The estimated camera's horizon lies some h / pitch error from each frame (160 m for 0.5 deg);
    true lines run farther than that past the clip's ends (the world's roads go on), and carried
    through the camera there they would fold back over the map.  Within what the map shows the
    truth keeps its elements and its length (a pitch error moves the far ground, not what is near)."""
    import math
    import shutil

    from bddmap.core.clipdir import ClipDir
    from bddmap.core.products import Calibration
    from bddmap.elements.evaluate import seen_area, truth_as_drawn, truth_in_area

    r, clip, _ = truth_clip
    truth = load_annotation(r.map)
    traj = clip.load_trajectory()
    end = np.array([traj.x[-1], traj.y[-1]])
    far = max(float(np.max(np.hypot(*(np.asarray(e.geometry.coords)[:, :2] - end).T)))
              for e in truth.elements if e.cls != "ped_crossing")
    assert far > 200.0  # the truth runs on beyond the horizon of a camera 0.5 deg off

    def drawn(pitch_error_deg: float):
        copy = ClipDir(shutil.copytree(clip.root, tmp_path / f"p{pitch_error_deg}"))
        cal = clip.load_calibration()
        off = Calibration.from_json({**cal.to_json(r.clip_id), "pitch": cal.pitch + math.radians(pitch_error_deg)})
        copy.save_json("calibration", off.to_json(r.clip_id), {"stage": "test"})
        t = truth_in_area(truth_as_drawn(r.truth_dir, copy), seen_area(copy))
        return len(t.elements), sum(e.geometry.length for e in t.elements if e.cls != "ped_crossing"), t

    n0, len0, _ = drawn(0.0)
    for err in (-0.5, 1.0):
        n, length, t = drawn(err)
        assert n == n0 and length == pytest.approx(len0, rel=0.05), (err, n, n0, length, len0)
        assert max(abs(c) for e in t.elements for c in np.asarray(e.geometry.bounds)) < 1e4


def test_config_refuses_unknown_keys():
    assert ElementsConfig.from_json({"frame_step": 2}).frame_step == 2
    with pytest.raises(BddmapError, match="unknown key"):
        ElementsConfig.from_json({"frame_stpe": 2})


# --------------------------------------------------------------------------- a road of known markings
def _known_clip(tmp_path, lines, n_frames=75, speed=10.0, size=(640, 360)):
    """Clip folder of ``conftest.write_road_video``: the car drives due east at ``speed``
    along world y = 0 with an exactly known camera; lines at world y (ego y at start)."""
    from bddmap.core.products import Calibration
    from bddmap.core.geometry import GeoOrigin
    from bddmap.ingest.stage import ingest
    from bddmap.core.products import Trajectory

    video = write_road_video(tmp_path / "road.mov", n_frames=n_frames, size=size, lines=lines, speed=speed)
    info = write_straight_info(tmp_path / "road.json", n_frames / 30.0, speed=speed)
    clip = ingest(video, info=info, clip_dir=tmp_path / "clip").clip
    m = clip.load_json("clip")
    n = int(m["frame_count"])
    t = np.arange(n) / 30.0
    traj = Trajectory(fps=30.0, start_ms=float(m["start_ms"]), origin=GeoOrigin(40.0, -74.0, 0.0), t=t, x=speed * t,
                      y=np.zeros(n), yaw=np.zeros(n), speed=np.full(n, speed), moving=np.ones(n, bool),
                      report={"n_fixes": 0, "n_valid": 0, "n_used": 0, "max_gap_s": None, "median_accuracy_m": None,
                              "max_implied_speed_mps": None, "speed_agreement_mps": None, "distance_travelled_m": None})
    tj = traj.to_json(m["clip_id"])
    validate("trajectory", tj)
    clip.save_json("trajectory", tj)
    W, H = size
    cal = Calibration(width=W, height_px=H, focal=700.0 * W / 1280.0, yaw=0.0, pitch=0.0, roll=0.0, camera_height=1.4,
                      spread={"yaw_deg": 0.0, "pitch_deg": 0.0, "n_key_frames": 0, "n_inliers": 0},
                      residuals={"parallel_deg_median": 0.0, "axis_deg_median": 0.0},
                      method={"name": "lane_bev_parallel", "lanes": "builtin", "height_source": "user", "focal_source": "user"})
    cj = cal.to_json(m["clip_id"])
    validate("calibration", cj)
    clip.save_json("calibration", cj)
    return clip


def test_known_markings_position_and_style(tmp_path):
    clip = _known_clip(tmp_path, lines=[(1.8, "dashed"), (-1.8, "dashed"), (5.4, "solid"), (-5.4, "solid")])
    res = elements.run_stage(clip)  # no pixelmap.json: the hood is estimated (none here)
    div = res.annotation.of_class("divider")
    found = {}
    for e in div:
        xy = np.asarray(e.geometry.coords)
        y = float(np.median(xy[:, 1]))
        assert np.abs(xy[:, 1] - y).max() < 0.4  # straight along x (ends at the edge of the view bend a little)
        found[round(y / 1.8) * 1.8] = (y, e)
    assert sorted(found) == pytest.approx([-5.4, -1.8, 1.8, 5.4])
    for y0, (y, e) in found.items():
        assert y == pytest.approx(y0, abs=0.1)
        assert e.attributes["style"] == ("solid" if abs(y0) > 3 else "dashed")
        assert e.attributes["color"] == "white"
        assert e.geometry.length > 15.0  # dashes 9 m apart are one line
    # the asphalt reaches 40 m to each side: no boundary (at most short, unconfident
    # pieces where the view ends -- data_spec/elements.md, limits)
    for b in res.annotation.of_class("boundary"):
        assert b.geometry.length < 10.0 and b.confidence < 0.4, b


def test_no_markings_gives_an_empty_valid_file(tmp_path):
    clip = _known_clip(tmp_path, lines=[], n_frames=45)
    res = elements.run_stage(clip)
    ann = load_annotation(clip.path("elements"))
    assert ann.elements == () and res.report["counts"] == {"divider": 0, "ped_crossing": 0, "boundary": 0}


# --------------------------------------------------------------------------- pieces
def test_dashes_link_into_one_line_on_a_curve():
    R = 60.0
    dashes = []
    for s0 in np.arange(0.0, 60.0, 12.0):
        a = np.linspace(s0, s0 + 3.0, 7) / R
        dashes.append(np.c_[R * np.sin(a), R - R * np.cos(a)])
    dashes.append(np.array([[0.0, 3.5], [3.0, 3.5]]))  # a neighbour line's dash: not linked
    chains = link_pieces(dashes, ElementsConfig())
    lengths = sorted(len(c) for c in chains)
    assert lengths == [1, 5]
    main = max(chains, key=len)
    assert [p for p, _ in main] in ([0, 1, 2, 3, 4], [4, 3, 2, 1, 0])


def test_smooth_polyline_keeps_ends_and_spacing():
    x = np.linspace(0, 30, 61)
    p = np.c_[x, 0.05 * np.sin(3 * x)]
    q = smooth_polyline(p, 1.0, 1.5)
    assert np.allclose(q[0], p[0], atol=0.05) and np.allclose(q[-1], p[-1], atol=0.05)
    assert np.abs(q[1:-1, 1]).max() < 0.03  # the wiggle is smoothed away (the ends stay put)
    assert np.allclose(np.hypot(*np.diff(q, axis=0).T), LineString(q).length / (len(q) - 1), rtol=0.05)


def test_evidence_grid_memory_follows_the_area():
    g = EvidenceGrid(0.1, tile=64)
    ones = np.ones((10, 10), bool)
    f32 = np.zeros((10, 10), np.float32)
    for r0, c0 in ((0, 0), (5000, 5000)):  # two far-apart patches
        g.add(FrameEvidence(r0, c0, ones, ones, ~ones, f32 + 80, f32, f32 + 90))
    assert len(g.tiles) == 2  # not the 5000 x 5000 cell box between them
    g.add(FrameEvidence(0, 0, ones, ~ones, ~ones, f32 + 100, f32, f32))
    d = g.dense()
    assert d["visits"][0, 0] == 2 and d["paint"][0, 0] == 128 and d["bg"][0, 0] == 90


def test_evidence_counts_saturate_and_the_sums_go_on():
    """Past 65535 frames a count stays at 65535 (uint16) while the other cells and the sums go on."""
    g = EvidenceGrid(0.1, tile=4)
    seen = np.array([[True, True, False]])
    paint = np.array([[True, False, False]])
    f32 = np.ones((1, 3), np.float32)
    ev = FrameEvidence(0, 0, seen, paint, ~seen, f32, f32, f32)
    g.frames = 65533  # as if that many frames had been added: 3 more reach the ceiling
    t = g._get((0, 0))
    t["visits"][0, 0] = t["paint"][0, 0] = 65533
    for _ in range(3):
        g.add(ev)
    assert t["visits"][0, 0] == 65535 and t["paint"][0, 0] == 65535  # not wrapped to 0
    assert t["visits"][0, 1] == 3 and t["paint"][0, 1] == 0 and t["visits"][0, 2] == 0
    assert t["bg"][0, 0] == 3 and t["bg"][0, 2] == 0  # a cell not seen adds nothing
    assert g.frames == 65536


def test_simplification_keeps_every_line_within_its_tolerance(truth_clip, tmp_path):
    """Without simplification vertices come every ~1.5 m; with it (the default) each line stays
    within 0.1 m of that dense line, keeps its ends, and a reviewer has far fewer vertices to drag."""
    from bddmap.elements.ruler import vertices_per_100m

    _, clip, _ = truth_clip
    copy = ClipDir(tmp_path / "c")
    shutil.copytree(clip.root, copy.root)
    m = json.loads(copy.path("clip").read_text())  # the copy finds the video and info where they are
    m["video"], m["info"] = str((clip.root / m["video"]).resolve()), str((clip.root / m["info"]).resolve())
    copy.path("clip").write_text(json.dumps(m))
    # (ends not moved onto the map's edge afterwards, which follows each line's own end tangent)
    dense = elements.run_stage(copy, ElementsConfig(simplify_tolerance=0.0, extend_to_map=False), force=True).annotation
    light = elements.run_stage(copy, ElementsConfig(extend_to_map=False), force=True).annotation
    by_id = {e.id: e for e in dense.elements}
    for e in light.elements:
        d = by_id[e.id].geometry
        if e.cls == "ped_crossing":
            continue
        seg = np.hypot(*np.diff(np.asarray(d.coords), axis=0).T)
        assert seg.max() <= 1.6  # the dense line: vertices every ~1.5 m
        assert d.hausdorff_distance(e.geometry) <= 0.1 + 1e-9
        assert e.geometry.coords[0] == d.coords[0] and e.geometry.coords[-1] == d.coords[-1]
    assert vertices_per_100m(list(light.elements)) < 0.5 * vertices_per_100m(list(dense.elements))


# --------------------------------------------------------------------------- the asphalt's edge
def _edge_scene(edge_y: float, shadow: bool, step: float = 30.0, seed: int = 0, sidewalk_shadow: bool = False):
    """Fine rasters (0.1 m) of a straight road edge at world y = ``edge_y`` (asphalt below, a
    lighter shoulder above, textured), optionally a 3 m shadow over the edge at x = 20 m that
    darkens both sides to asphalt grey, or (``sidewalk_shadow``) a tree's shadow 7 m long and 2 m
    deep on the shoulder alone at x = 20 m, darker than the asphalt; the coarse road mask (0.2 m)
    of a threshold between the two, as the vectorizer makes it (its outline quantized, bulging
    into the shadow)."""
    from bddmap.core.geometry import PixelmapGrid

    rng = np.random.default_rng(seed)
    g = PixelmapGrid(x0=0.0, y0=6.0, resolution=0.1, width=400, height=120)  # x 0..40, y 6..-6
    x = g.x0 + g.resolution * np.arange(g.width)
    y = g.y0 - g.resolution * np.arange(g.height)
    X, Y = np.meshgrid(x, y)
    # the share of each 0.1 m cell above the edge (an area-averaged step, as the views blur it)
    frac = np.clip((Y + 0.05 - edge_y) / 0.1, 0.0, 1.0)
    bg = 85.0 + step * frac + rng.normal(0.0, 4.0, X.shape)
    if shadow:
        bg = np.where(np.hypot(X - 20.0, Y - edge_y) < 1.5, 0.72 * bg, bg)
    if sidewalk_shadow:
        blob = np.hypot((X - 20.0) / 3.5, (Y - edge_y) / 2.0) < 1.0
        bg = np.where(blob & (Y > edge_y), 0.6 * bg, bg)
    d = {"seen": np.ones(X.shape, np.uint8), "bg": np.clip(bg, 0, 255).astype(np.uint8),
         "chroma": np.full(X.shape, 3, np.uint8)}
    fr = 2
    gc = PixelmapGrid(x0=g.x0 + (fr - 1) * g.resolution / 2, y0=g.y0 - (fr - 1) * g.resolution / 2,
                      resolution=0.2, width=200, height=60)
    coarse = cv2.resize(bg.astype(np.float32), (gc.width, gc.height), interpolation=cv2.INTER_AREA)
    road = (coarse < 85.0 + step / 2).astype(np.uint8)
    return d, g, road, gc


def _outline(road, gc):
    """The mask's top edge per column (world), as the road outline gives it."""
    from bddmap.elements.polyline import cells_to_world

    cols = np.arange(road.shape[1])
    rows = np.array([np.argmax(road[:, c] > 0) for c in cols], float) - 0.5  # between cells
    return cells_to_world(gc, rows, cols)


@pytest.mark.parametrize("edge_y", [0.0, 0.37, -0.52])
def test_refine_edge_finds_the_asphalt_edge_to_a_few_centimetres(edge_y):
    from bddmap.elements.road import refine_edge

    d, g, road, gc = _edge_scene(edge_y, shadow=True)
    line = _outline(road, gc)[5:-5]
    coarse_err = np.abs(line[:, 1] - edge_y)
    out, moved = refine_edge(line, d, g, road, gc, ElementsConfig())
    assert moved
    err = np.abs(out[:, 1] - edge_y)
    assert np.median(err) < 0.03, np.median(err)
    # in the shadow the shadow's own rim is a step too: the edge stays within 0.2 m there
    assert err[np.abs(out[:, 0] - 20.0) > 2.5].max() < 0.05 and err.max() < 0.2, err.max()
    # the coarse outline is quantized to its 0.2 m cells and bulges into the shadow
    assert coarse_err.max() > 1.0 and np.median(coarse_err) > 2 * np.median(err)


def test_refine_edge_cuts_off_a_bulge_into_a_shadow_on_the_sidewalk():
    """A shadow on the shoulder alone, darker than the asphalt: the road's outline bulges 2 m into
    it over 7 m and the shadow's rim is a step as strong as the edge's; the refined edge stays on
    the asphalt's edge across it (within 0.3 m), which it follows without the opened reference."""
    from bddmap.elements.road import refine_edge

    d, g, road, gc = _edge_scene(0.37, shadow=False, sidewalk_shadow=True)
    line = _outline(road, gc)[5:-5]
    assert np.abs(line[:, 1] - 0.37).max() > 1.5  # the outline's bulge
    out, moved = refine_edge(line, d, g, road, gc, ElementsConfig())
    assert moved
    err = np.abs(out[:, 1] - 0.37)
    assert err.max() < 0.3 and np.median(err) < 0.03, (err.max(), np.median(err))
    old, _ = refine_edge(line, d, g, road, gc, ElementsConfig(edge_open_length=0.0))
    assert np.abs(old[:, 1] - 0.37).max() > 0.5  # the smoothed outline alone: on the shadow's rim


def test_the_opened_reference_keeps_a_corner():
    """An L-shaped road whose outer edge runs 45 m east, then turns north round a curb of 3 m
    radius, with a shadow on the sidewalk at x = 20 m, traced as the pipeline traces it: the refined
    edge leaves the shadow's bulge out, and at the corner (where the outline stands out of a long
    copy as a bump would) it is what the smoothed outline alone gives; without the corner test the
    opening cuts the corner off."""
    from shapely.geometry import LineString, Point

    from bddmap.core.geometry import PixelmapGrid
    from bddmap.elements.road import boundaries_from_road, join_boundaries, refine_edge

    rng = np.random.default_rng(0)
    g = PixelmapGrid(x0=0.0, y0=12.0, resolution=0.1, width=800, height=240)  # x 0..80, y 12..-12
    X, Y = np.meshgrid(g.x0 + g.resolution * np.arange(g.width), g.y0 - g.resolution * np.arange(g.height))
    s0, xe, r = -6.0, 45.0, 3.0  # the outer edge: y = s0 up to the corner, then x = xe
    road_t = ((Y > s0) & (Y <= 0.37) & (X < xe)) | ((X >= 37.0) & (X < xe) & (Y > s0))
    road_t &= ~((X > xe - r) & (Y < s0 + r) & (np.hypot(X - (xe - r), Y - (s0 + r)) > r))
    bg = np.where(road_t, 85.0, 115.0) + rng.normal(0.0, 4.0, X.shape)
    bg = np.where((np.hypot((X - 20.0) / 3.5, (Y - s0) / 2.0) < 1.0) & (Y < s0), 0.6 * bg, bg)  # the shadow
    bg = cv2.GaussianBlur(bg.astype(np.float32), (0, 0), 0.7)
    d = {"seen": np.ones(X.shape, np.uint8), "bg": np.clip(bg, 0, 255).astype(np.uint8),
         "chroma": np.full(X.shape, 3, np.uint8)}
    gc = PixelmapGrid(x0=g.x0 + 0.05, y0=g.y0 - 0.05, resolution=0.2, width=400, height=120)
    road = (cv2.resize(bg, (gc.width, gc.height), interpolation=cv2.INTER_AREA) < 100).astype(np.uint8)
    cfg = ElementsConfig()
    runs = join_boundaries(boundaries_from_road(road, np.ones(road.shape, bool), gc, cfg), cfg)
    line = min(runs, key=lambda b: np.hypot(*(b - [20.0, s0]).T).min())  # the outer edge
    arc = [(xe - r + r * np.sin(t), s0 + r - r * np.cos(t)) for t in np.linspace(0, np.pi / 2, 50)]
    truth = LineString([(0.0, s0), *arc, (xe, 12.0)])

    def errors(kw):
        out, moved = refine_edge(line, d, g, road, gc, ElementsConfig(**kw))
        e = np.array([truth.distance(Point(p)) for p in out])
        at_corner = (out[:, 0] > xe - r - 3.0) & (out[:, 1] < s0 + r + 3.0)
        return moved, e[np.abs(out[:, 0] - 20.0) < 5.0].max(), e[at_corner].max()

    moved, shadow, corner = errors({})
    _, shadow_old, corner_old = errors({"edge_open_length": 0.0})
    _, _, corner_unguarded = errors({"edge_open_max_turn": 180.0})
    assert moved and shadow < 0.3 and shadow_old > 1.5, (shadow, shadow_old)
    assert abs(corner - corner_old) < 0.02 and corner < 0.3, (corner, corner_old)
    assert corner_unguarded > 1.0, corner_unguarded


def test_refine_edge_keeps_the_outline_where_the_ground_shows_no_edge():
    from bddmap.elements.road import refine_edge

    d, g, road, gc = _edge_scene(0.37, shadow=False, step=30.0)
    line = _outline(road, gc)[5:-5]
    d["bg"][:] = 90  # the rasters show no step at all: nothing to move onto
    out, moved = refine_edge(line, d, g, road, gc, ElementsConfig())
    assert not moved and out is line
    _, moved = refine_edge(line, *_edge_scene(0.37, shadow=False)[:2], road, gc, ElementsConfig(edge_reach=0.0))
    assert not moved  # edge_reach 0: off


def test_refine_crossing_puts_its_sides_on_the_stripes_edges():
    """Six 0.5 m stripes 3 m long, 0.5 m apart, blurred as the views blur them: a rectangle 0.25 m
    too large on every side (what a low paint threshold gives) is moved onto the stripes' edges."""
    from scipy.ndimage import gaussian_filter
    from shapely.geometry import Polygon

    from bddmap.core.geometry import PixelmapGrid
    from bddmap.elements.crossings import refine_crossing

    g = PixelmapGrid(x0=-5.0, y0=5.0, resolution=0.1, width=100, height=100)
    fine = 10  # coverage computed on 0.01 m samples, averaged into the 0.1 m cells
    xs = g.x0 + g.resolution * (np.arange(g.width * fine) + 0.5) / fine - g.resolution / 2
    ys = g.y0 - g.resolution * (np.arange(g.height * fine) + 0.5) / fine + g.resolution / 2
    X, Y = np.meshgrid(xs, ys)
    x0 = -2.73  # the first stripe's left edge: off the cell grid
    cover = ((X - x0) % 1.0 < 0.5) & (X >= x0) & (X <= x0 + 5.5) & (np.abs(Y - 0.31) <= 1.5)
    cell = cover.reshape(g.height, fine, g.width, fine).mean(axis=(1, 3))
    grey = gaussian_filter(70.0 + 130.0 * cell, 1.0)
    d = {"seen": np.ones(cell.shape, np.uint8), "gray": np.clip(grey, 0, 255).astype(np.uint8)}
    a0, a1, b0, b1 = x0, x0 + 5.5, 0.31 - 1.5, 0.31 + 1.5
    big = Polygon([(a0 - 0.25, b0 - 0.25), (a1 + 0.25, b0 - 0.25), (a1 + 0.25, b1 + 0.25), (a0 - 0.25, b1 + 0.25)])
    out = refine_crossing(big, np.array([0.0, 1.0]), d, g)
    minx, miny, maxx, maxy = out.bounds
    assert np.allclose([minx, maxx, miny, maxy], [a0, a1, b0, b1], atol=0.06), out.bounds
    # no contrast (the stripes unseen): the rectangle stays as it was, also one turned off the
    # stripes' direction (its sides are never re-drawn in another frame)
    d["seen"][:] = 0
    assert refine_crossing(big, np.array([0.0, 1.0]), d, g).equals(big)
    from shapely import affinity

    turned = affinity.rotate(big, 20.0)
    along = np.array([np.sin(np.radians(-23.0)), np.cos(np.radians(-23.0))])  # 3 degrees off its own axis
    assert refine_crossing(turned, along, d, g).equals(turned)


def test_the_paint_test_uses_the_near_views_where_there_are_enough():
    """Three near views see no paint, three far ones (pose error) do: the near ones decide; a cell
    with too few near views is decided by every view."""
    g = EvidenceGrid(0.1, tile=16)
    one = np.ones((1, 2), bool)
    f32 = np.zeros((1, 2), np.float32)
    near_only_first = np.array([[True, False]])
    for k in range(6):
        near = k < 3
        g.add(FrameEvidence(0, 0, one, one & (not near), ~one, f32 + 80, f32, f32 + 90,
                            near_only_first if near else ~one))
    d = g.dense(min_visits=3)
    assert d["paint"][0, 0] == 0  # 3 near views, none painted
    assert d["paint"][0, 1] == 128  # no near view: 3 of 6 views painted


def test_near_cells_are_measured_along_the_heading():
    from bddmap.elements.detect import _near

    # cells of 1 m from row 0 / col 0: centres at x = 0.5, 1.5 ..., y = -0.5, -1.5 ...
    m = _near((1, 20), 0, 0, 1.0, (0.0, -0.5, 0.0), 12.0)  # heading east along the row
    assert m[0].tolist() == [True] * 12 + [False] * 8
    m = _near((20, 1), 0, 0, 1.0, (0.5, 0.0, -np.pi / 2), 5.0)  # heading south down the column
    assert m[:, 0].tolist() == [True] * 5 + [False] * 15


# --------------------------------------------------------------------------- paved shoulders
def _shoulder_scene(profile, line_grey: float = 250.0, seed: int = 0):
    """Fine rasters (0.1 m) across a straight solid edge line along y = 0 (x 0..40 m): asphalt
    (grey 80) below it, and above it the bands of ``profile`` [(width m, grey), ...] outwards from
    the line's outer edge; the line one 0.1 m row wide (``line_grey``, painted in every view), blurred a
    little as the views blur it.  ``bg`` is the paint-free ground (the line's cells take the grey
    on their side), ``gray`` the ground with the paint."""
    from scipy.ndimage import gaussian_filter

    from bddmap.core.geometry import PixelmapGrid

    rng = np.random.default_rng(seed)
    g = PixelmapGrid(x0=0.0, y0=6.0, resolution=0.1, width=400, height=120)  # x 0..40, y 6..-6
    y = g.y0 - g.resolution * np.arange(g.height)
    col = np.full(len(y), 80.0)
    edge = 0.075
    for width, grey in profile:
        col[y >= edge] = grey
        edge += width
    bg = np.repeat(col[:, None], g.width, 1) + rng.normal(0.0, 3.0, (g.height, g.width))
    on_line = np.abs(y) < 0.075
    gray = np.where(on_line[:, None], line_grey, bg)
    bg, gray = (gaussian_filter(a, 0.8) for a in (bg, gray))
    paint = np.repeat(np.where(on_line, 255, 0)[:, None], g.width, 1)
    d = {"seen": np.ones(bg.shape, np.uint8), "chroma": np.full(bg.shape, 3, np.uint8),
         "bg": np.clip(bg, 0, 255).astype(np.uint8), "gray": np.clip(gray, 0, 255).astype(np.uint8),
         "paint": gaussian_filter(paint.astype(float), 0.8).astype(np.uint8)}
    q = np.c_[np.arange(2.0, 38.01, 1.0), np.zeros(37)]
    return d, g, q, np.tile([0.0, 1.0], (len(q), 1))  # left normals: +y


@pytest.mark.parametrize("width", [1.4, 2.3])
def test_a_paved_shoulder_lighter_than_the_asphalt_is_measured_to_its_curb(width):
    from bddmap.elements.road import paved_shoulder

    d, g, q, n = _shoulder_scene([(width, 112.0), (0.2, 150.0), (3.0, 135.0)])  # shoulder, curb, sidewalk
    w = paved_shoulder(q, n, 1, d, g, 80.0, ElementsConfig())
    assert w is not None and abs(w - (0.075 + width)) < 0.15, w
    assert paved_shoulder(q, n, -1, d, g, 80.0, ElementsConfig()) is None  # the asphalt side
    assert paved_shoulder(q, n, 1, d, g, 80.0, ElementsConfig(paved_shoulder_max=0.0)) is None  # off


@pytest.mark.parametrize("profile, line_grey", [
    ([(0.4, 80.0), (0.2, 150.0), (2.0, 135.0), (3.0, 95.0)], 250.0),  # a strip of asphalt, the curb, a sidewalk, dirt
    ([(1.8, 112.0), (3.0, 110.0)], 250.0),  # a light shoulder that fades into a sidewalk of its own grey
    ([(2.0, 140.0), (3.0, 95.0)], 175.0),  # a curb taken for a line: its sidewalk is nearly as light
                                          # (the same band beyond a painted line is a shoulder: next test)
    ([(1.8, 190.0), (3.0, 120.0)], 250.0),  # beyond the line a band brighter than any shoulder
])
def test_no_paved_shoulder_where_the_ground_beyond_the_line_says_otherwise(profile, line_grey):
    from bddmap.elements.road import paved_shoulder

    d, g, q, n = _shoulder_scene(profile, line_grey)
    assert paved_shoulder(q, n, 1, d, g, 80.0, ElementsConfig()) is None


def test_the_band_a_curb_hides_is_a_shoulder_beyond_paint():
    from bddmap.elements.road import paved_shoulder

    d, g, q, n = _shoulder_scene([(2.0, 140.0), (3.0, 95.0)], 250.0)
    w = paved_shoulder(q, n, 1, d, g, 80.0, ElementsConfig())
    assert w is not None and abs(w - 2.075) < 0.15, w


def test_a_curb_at_the_end_of_the_search_is_found():
    from bddmap.elements.road import paved_shoulder

    d, g, q, n = _shoulder_scene([(3.1, 112.0), (0.2, 150.0), (3.0, 135.0)])  # the curb 3.175 m out
    w = paved_shoulder(q, n, 1, d, g, 80.0, ElementsConfig())
    assert w is not None and abs(w - 3.175) < 0.15, w
    assert paved_shoulder(q, n, 1, d, g, 80.0, ElementsConfig(paved_shoulder_max=2.5)) is None  # beyond its reach


def test_edge_bands_give_the_paved_shoulder_to_the_road():
    from bddmap.elements.road import coarsen, edge_bands

    d, g, q, n = _shoulder_scene([(1.9, 112.0), (0.2, 150.0), (3.0, 135.0)])
    dc, paint_c, gc = coarsen(d, d["paint"] > 89, g, 2)
    road_like = (dc["bg"] < 100) | paint_c  # the asphalt only: the light shoulder is above any road threshold
    line = np.c_[np.arange(1.0, 39.01, 0.5), np.zeros(77)]
    bands, info, paved = edge_bands(road_like, gc, [line], ElementsConfig(), (), d, g, 80.0)
    assert [i["side"] for i in info] == ["left"] and info[0]["paved"] and len(paved) == 1
    assert abs(info[0]["shoulder_m"] - 1.975) < 0.15
    xy = np.asarray(paved[0].exterior.coords)
    assert xy[:, 1].min() > -0.01 and abs(xy[:, 1].max() - info[0]["shoulder_m"]) < 1e-6
    assert xy[:, 0].min() >= -1.0 - 1e-6 and xy[:, 0].max() <= 41.0 + 1e-6  # the cut's stretch: 2 m past the ends
    assert all(b.bounds[1] >= info[0]["shoulder_m"] + 0.3 - 1e-6 for b in bands)  # the cut starts beyond it
    # without the fine rasters the shoulder is the road-like cells' extent, as before
    _, info0, paved0 = edge_bands(road_like, gc, [line], ElementsConfig(), ())
    assert not paved0 and info0[0]["shoulder_m"] < 0.4 and not info0[0]["paved"]


# --------------------------------------------------------------------------- worn yellow lines
def _faded_scene(chroma: float, contrast: float, painted: bool = False):
    """0.1 m rasters of a road (asphalt grey 80, chroma 3) with a line 0.2 m wide along y = 0 whose
    mean grey stands ``contrast`` above the paint-free ground, with mean chroma ``chroma``; the paint
    test found it (``painted``) or not; grass (chroma 40, specks 12 levels bright) beyond y = 4 m,
    off the road.  Returns (d, paint, road on 0.2 m cells, g, gc)."""
    from bddmap.core.geometry import PixelmapGrid

    rng = np.random.default_rng(0)
    g = PixelmapGrid(x0=0.0, y0=6.0, resolution=0.1, width=300, height=120)  # x 0..30, y 6..-6
    gc = PixelmapGrid(x0=0.05, y0=5.95, resolution=0.2, width=150, height=60)
    y = g.y0 - g.resolution * np.arange(g.height)
    line = np.abs(y) < 0.1
    grass = y > 4.0
    shape = (g.height, g.width)
    bg = np.full(shape, 80.0) + rng.normal(0, 1.0, shape)
    gray = bg + np.where(line, contrast, 0.0)[:, None] + np.where(grass[:, None], 12.0 * (rng.random(shape) < 0.2), 0.0)
    ch = np.broadcast_to(np.where(line, chroma, 3.0)[:, None] + np.where(grass, 37.0, 0.0)[:, None], shape)
    d = {"seen": np.ones(shape, np.uint8), "bg": bg.astype(np.uint8), "gray": np.clip(gray, 0, 255).astype(np.uint8),
         "chroma": np.clip(ch, 0, 255).astype(np.uint8)}
    paint = np.repeat(line[:, None], g.width, 1) if painted else np.zeros(shape, bool)
    yc = gc.y0 - gc.resolution * np.arange(gc.height)
    road = np.repeat((yc < 3.9)[:, None], gc.width, 1).astype(np.uint8)
    return d, paint, road, g, gc


def test_a_worn_yellow_line_the_paint_test_misses_is_found_by_its_colour():
    from bddmap.elements.dividers import faded_yellow

    d, paint, road, g, gc = _faded_scene(chroma=30.0, contrast=11.0)
    out = faded_yellow(d, paint, road, g, gc, (), ElementsConfig())
    y = g.y0 - g.resolution * np.arange(g.height)
    assert out[np.abs(y) < 0.1].mean() > 0.95  # the line
    assert not out[np.abs(y) >= 0.15].any()  # nothing else: not the asphalt, not the grass off the road
    assert not faded_yellow(d, paint, road, g, gc, (), ElementsConfig(faded_contrast=0.0)).any()  # off


@pytest.mark.parametrize("chroma, contrast, painted", [
    (3.0, 11.0, False),  # a faint grey line: the colour test is what makes a faded line safe to add
    (30.0, 4.0, False),  # yellow but no brighter than its ground
    (30.0, 11.0, True),  # the paint test found it: nothing to add next to it
])
def test_no_faded_yellow_without_colour_contrast_or_where_paint_was_found(chroma, contrast, painted):
    from bddmap.elements.dividers import faded_yellow

    d, paint, road, g, gc = _faded_scene(chroma, contrast, painted)
    assert not faded_yellow(d, paint, road, g, gc, (), ElementsConfig()).any()


def test_faded_yellow_keeps_clear_of_found_paint_and_of_crossings():
    from shapely.geometry import box

    from bddmap.elements.dividers import faded_yellow

    d, paint, road, g, gc = _faded_scene(chroma=30.0, contrast=11.0)
    y = g.y0 - g.resolution * np.arange(g.height)
    x = g.x0 + g.resolution * np.arange(g.width)
    paint = np.zeros(paint.shape, bool)
    paint[np.argmin(np.abs(y - 0.2)), x < 10.0] = True  # found paint 0.2 m beside the line's first 10 m
    paint[np.argmin(np.abs(y - 0.5)), (x >= 10.0) & (x < 20.0)] = True  # and 0.5 m beside the next 10 m
    out = faded_yellow(d, paint, road, g, gc, [box(24.0, -2.0, 28.0, 2.0)], ElementsConfig())
    on_line = out[np.argmin(np.abs(y))]
    assert not on_line[x < 10.0].any()  # within 0.3 m of found paint: left to the paint's own pieces
    assert on_line[(x >= 10.5) & (x < 19.5)].all()  # 0.5 m away: added
    assert not on_line[(x > 23.6) & (x < 28.4)].any() and on_line[(x > 20.5) & (x < 23.4)].all()  # not in a crossing


def test_config_refuses_unusable_shoulder_and_faded_settings():
    for bad in ({"paved_shoulder_max": 0.5}, {"faded_clearance": -0.1}, {"faded_contrast": -1.0},
                {"edge_open_length": 0.5}, {"edge_open_length": -1.0}, {"edge_open_max_turn": 0.0},
                {"edge_open_min_bump": -0.1}):
        with pytest.raises(BddmapError, match="invalid elements config"):
            ElementsConfig(**bad).check()
    ElementsConfig(paved_shoulder_max=0.0, faded_contrast=0.0, edge_open_length=0.0).check()  # all off


def _worn_centre_line_grid(n_frames: int = 10):
    """An evidence grid of a straight 8 m road (x 0..40 m, y -2..-10 m; asphalt grey 80) between
    sidewalks (grey 140): solid white edge lines at y = -2.5 and -9.5 m that every view paints, and
    a worn yellow centre line at y = -6 m that no view paints but whose mean grey stands 11 levels
    above the ground with a yellow's chroma.  Returns (grid, poses of a drive along y = -4.2 m)."""
    H, W = 120, 400
    y = -(np.arange(H) + 0.5) * 0.1  # the grid's row centres (bddmap.elements.detect.grid_from_world)
    road = (y <= -2.0) & (y >= -10.0)
    edge = (np.abs(y + 2.5) < 0.1) | (np.abs(y + 9.5) < 0.1)
    worn = np.abs(y + 6.0) < 0.1
    col = lambda v: np.repeat(v.astype(np.float32)[:, None], W, 1)  # noqa: E731
    bg = col(np.where(road, 80.0, 140.0))
    gray = col(np.where(road, 80.0, 140.0) + np.where(edge, 130.0, 0.0) + np.where(worn, 11.0, 0.0))
    chroma = col(np.where(worn, 30.0, 3.0))
    paint = col(edge) > 0
    seen = np.ones((H, W), bool)
    g = EvidenceGrid(0.1)
    for _ in range(n_frames):
        g.add(FrameEvidence(0, 0, seen, paint, np.zeros((H, W), bool), bg, chroma, gray, seen))
    x = np.arange(1.0, 39.01, 0.5)
    return g, np.c_[x, np.full(len(x), -4.2), np.zeros(len(x))]


def test_vectorize_gives_a_worn_yellow_centre_line_as_a_yellow_divider():
    from bddmap.elements.vector import vectorize

    grid, poses = _worn_centre_line_grid()

    def centre_lines(cfg):
        els, stats = vectorize(grid, poses, cfg)
        return [e for e in els if e.cls == "divider" and abs(np.mean(np.asarray(e.geometry.coords)[:, 1]) + 6.0) < 0.3], els

    found, els = centre_lines(ElementsConfig())
    assert len(found) == 1 and found[0].attributes["color"] == "yellow" and found[0].geometry.length > 30.0
    edges = [e for e in els if e.cls == "divider" and e not in found]
    assert len(edges) == 2 and all(e.attributes["color"] == "white" for e in edges)  # the painted lines as before
    off, els_off = centre_lines(ElementsConfig(faded_contrast=0.0))
    assert off == [] and len([e for e in els_off if e.cls == "divider"]) == 2


def test_vectorize_puts_the_boundary_at_the_curb_beyond_a_light_paved_shoulder():
    """An evidence grid of a straight 6 m road (asphalt 80 between white edge lines at y = -5 and
    -11 m), a paved shoulder 2 m wide beyond each (grey 112, above any road threshold), a curb
    (150) and a sidewalk (135): the boundaries lie on the curbs, not on the edge lines."""
    from bddmap.elements.vector import vectorize

    H, W = 160, 400
    y = -(np.arange(H) + 0.5) * 0.1
    grey = np.full(H, 135.0)
    grey[(y <= -2.8) & (y > -3.0)] = grey[(y <= -13.0) & (y > -13.2)] = 150.0
    grey[(y <= -3.0) & (y > -13.0)] = 112.0
    grey[(y <= -5.0) & (y >= -11.0)] = 80.0
    edge = (np.abs(y + 5.0) < 0.1) | (np.abs(y + 11.0) < 0.1)
    col = lambda v: np.repeat(np.asarray(v, np.float32)[:, None], W, 1)  # noqa: E731
    seen = np.ones((H, W), bool)
    grid = EvidenceGrid(0.1)
    for _ in range(10):
        grid.add(FrameEvidence(0, 0, seen, col(edge) > 0, np.zeros((H, W), bool), col(grey), col(np.full(H, 3.0)),
                               col(grey + np.where(edge, 130.0, 0.0)), seen))
    x = np.arange(1.0, 39.01, 0.5)
    poses = np.c_[x, np.full(len(x), -6.5), np.zeros(len(x))]

    def boundary_ys(cfg):
        els, stats = vectorize(grid, poses, cfg)
        return sorted(float(np.mean(np.asarray(e.geometry.coords)[:, 1])) for e in els if e.cls == "boundary"), stats

    ys, stats = boundary_ys(ElementsConfig())
    assert [e["paved"] for e in stats["edge_lines"]] == [True, True]
    assert len(ys) == 2 and abs(ys[0] + 13.0) < 0.2 and abs(ys[1] + 3.0) < 0.2, ys  # on the curbs
    ys_off, _ = boundary_ys(ElementsConfig(paved_shoulder_max=0.0))
    assert len(ys_off) == 2 and abs(ys_off[0] + 11.0) < 0.5 and abs(ys_off[1] + 5.0) < 0.5, ys_off  # at the lines


def test_a_crossing_whose_stripes_smear_together_is_found_at_a_stricter_cut():
    """Six 0.5 m stripes 3 m long, 0.5 m apart, painted in 90 % of the frames; the frames' pose
    errors smear paint into the gaps at one end (45 % of the frames): cut at a third of the frames
    the stripes are one comb and no crossing, cut at 60 % they are six stripes and a crossing,
    whose comb piece is then no divider piece."""
    from bddmap.core.geometry import PixelmapGrid
    from bddmap.elements.crossings import crossings_at_ratios
    from bddmap.elements.pieces import paint_pieces

    g = PixelmapGrid(x0=-5.0, y0=5.0, resolution=0.1, width=100, height=100)
    X, Y = np.meshgrid(g.x0 + g.resolution * np.arange(g.width), g.y0 - g.resolution * np.arange(g.height))
    ratio = np.zeros(X.shape)
    stripes = ((X + 3.0) % 1.0 < 0.5) & (X >= -3.0) & (X < 2.5) & (np.abs(Y) <= 1.5)
    ratio[(X >= -3.0) & (X < 2.5) & (Y > 1.0) & (Y <= 1.5)] = 0.45  # the smear, across the gaps at one end
    ratio[stripes] = 0.9

    def pieces_at(r):
        return [p for p in paint_pieces(ratio >= r, g, 4)[1] if p["length"] >= 0.5]

    cfg = ElementsConfig()
    base = pieces_at(cfg.paint_ratio)
    assert len(base) == 1  # one comb
    polys, used = crossings_at_ratios(base, pieces_at, ElementsConfig(crossing_paint_ratios=()))
    assert polys == [] and used == set()
    polys, used = crossings_at_ratios(base, pieces_at, cfg)
    assert len(polys) == 1 and used == {0}
    minx, miny, maxx, maxy = polys[0].bounds
    assert np.allclose([minx, maxx, miny, maxy], [-3.0, 2.5, -1.5, 1.5], atol=0.25), polys[0].bounds
    with pytest.raises(BddmapError, match="crossing_paint_ratios"):
        ElementsConfig(crossing_paint_ratios=(0.2,)).check()
    assert ElementsConfig.from_json({**cfg.to_json(), "crossing_paint_ratios": [0.6, 0.7]}) == cfg


def test_crossings_side_by_side_are_one_and_those_along_the_road_stay_two():
    """A crossing across a road (stripes along y, 3 m long) found in two pieces with 1.5 m of
    worn stripes between them is one; the crossing 15 m up the road, the one of a side road
    (stripes along x) and a piece 4 m off are not merged with it."""
    from shapely.geometry import box

    from bddmap.elements.crossings import merge_pieces_of_one

    along_y, along_x = np.array([0.0, 1.0]), np.array([1.0, 0.0])
    left, right = box(-4.0, -1.5, -1.0, 1.5), box(0.5, -1.4, 4.0, 1.6)
    out = merge_pieces_of_one([(left, along_y), (right, along_y)], 2.5)
    assert len(out) == 1
    assert np.allclose(out[0][0].bounds, (-4.0, -1.5, 4.0, 1.6), atol=1e-9)
    up_the_road, side_road, far = box(-4.0, 13.5, 4.0, 16.5), box(6.0, 3.0, 9.0, 10.0), box(8.0, -1.5, 11.0, 1.5)
    out = merge_pieces_of_one([(left, along_y), (up_the_road, along_y), (side_road, along_x), (right, along_y),
                               (far, along_y)], 2.5)
    assert len(out) == 4 and sum(p.area > 22 for p, _ in out) == 2  # the merged one and the one up the road
    assert len(merge_pieces_of_one([(left, along_y), (right, along_y)], 0.0)) == 2  # 0: off
    with pytest.raises(BddmapError, match="crossing_merge_gap"):
        ElementsConfig(crossing_merge_gap=-1.0).check()


def test_line_ends_meet_the_edge_of_what_the_map_shows(truth_clip):
    """The straight clip's lines run through the whole map: their ends lie where the pixel map
    stops showing the ground (its written pixels, 1 m in); a copy 2 m short of that is carried on
    to it, one 2 m beyond it is cut back to it."""
    from dataclasses import replace

    from shapely.ops import substring

    from bddmap.elements.polyline import end_tangent, sample_mask
    from bddmap.pixelmap.stage import shown_mask

    _, clip, _ = truth_clip
    shown, grid = shown_mask(clip, clip.load_pixelmap(require_image=False).grid)
    ann = load_annotation(clip.path("elements"))
    lines = [e for e in ann.elements if e.cls in ("divider", "boundary")]
    assert lines
    e = max(lines, key=lambda e: e.geometry.length)
    xy = np.asarray(e.geometry.coords)
    assert sample_mask(shown, grid, xy[[0, -1]]).all()  # both ends shown ...
    t = end_tangent(xy, True, reach=3.0)
    t0 = end_tangent(xy, False, reach=3.0)
    assert not sample_mask(shown, grid, np.vstack([xy[-1] + 0.5 * t, xy[0] + 0.5 * t0])).any()  # ... 0.5 m beyond: not
    short = replace(e, geometry=substring(e.geometry, 0.0, e.geometry.length - 2.0))
    beyond = replace(e, geometry=LineString(np.vstack([xy, xy[-1] + 2.0 * t])))
    out, n = elements.extend_to_map((short, beyond), clip, ElementsConfig())
    assert n == 2
    for o in out:
        assert np.linalg.norm(np.asarray(o.geometry.coords)[-1] - xy[-1]) < 0.3
    assert elements.extend_to_map((e,), clip, ElementsConfig())[1] == 0  # already there: unchanged


def test_worn_dashes_of_a_metre_make_one_line():
    """Six worn dashes, each only a 1.2 m piece of paint, 10 m apart: linked into one 51 m line
    (at ``link_min_piece`` 2 m short pieces could only join a line, and none was there)."""
    from bddmap.elements.dividers import divider_chains

    pieces = [{"line": np.array([[x, 0.02 * k], [x + 1.2, 0.02 * k]]), "length": 1.2, "rows": np.array([0]),
               "cols": np.array([0]), "area": 0.15 * 1.2} for k, x in enumerate(np.arange(6) * 10.0)]
    d = {"paint": np.full((1, 1), 200, np.uint8), "yellow": np.zeros((1, 1), np.uint8)}
    items = divider_chains(pieces, d, [], 0.1, ElementsConfig())
    assert len(items) == 1 and items[0]["pieces"] == 6 and items[0]["length"] == pytest.approx(51.2, abs=0.1)
    assert items[0]["painted"] == pytest.approx(7.2)
    assert divider_chains(pieces, d, [], 0.1, ElementsConfig(link_min_piece=2.0)) == []


def _run_with_turned_ends(x0: float, x1: float, rng) -> np.ndarray:
    """A road-outline run along y = 0 on 0.2 m cells (a staircase of +-0.1 m) whose first and last
    0.6 m turn 0.5 m towards the road, as where the view's edge meets the road's edge."""
    x = np.arange(x0, x1 + 1e-9, 0.2)
    y = np.round(rng.uniform(-0.1, 0.1, len(x)) / 0.1) * 0.1
    bend = np.clip(0.6 - np.minimum(x - x0, x1 - x), 0.0, None) / 0.6
    return np.c_[x, y - 0.5 * bend]


def test_join_boundaries_links_the_pieces_of_one_edge_whose_ends_turn_along_the_unseen():
    from bddmap.elements.road import join_boundaries

    rng = np.random.default_rng(3)
    runs = [_run_with_turned_ends(a, b, rng) for a, b in ((0.0, 30.0), (33.5, 60.0), (63.0, 90.0))]
    joined = join_boundaries(runs, ElementsConfig())
    assert len(joined) == 1
    ln = LineString(joined[0])
    assert ln.length > 87.0 and ln.hausdorff_distance(LineString([(0.0, 0.0), (90.0, 0.0)])) < 0.7  # the runs, joined
    xy = np.asarray(ln.coords)
    inner = (xy[:, 0] > 1.0) & (xy[:, 0] < 89.0)
    assert np.abs(xy[inner, 1]).max() < 0.15 and np.all(np.diff(xy[:, 0]) > 0)  # no turn left at a joint, no step back
    # a sparse run (two points, 10 m) beside a dense one: trimmed by interpolation, joined
    sparse = [np.array([[0.0, 0.0], [10.0, 0.0]]), _run_with_turned_ends(13.0, 40.0, rng)]
    assert len(join_boundaries(sparse, ElementsConfig())) == 1
    # with the ends as they are, the turns read as a bend and no piece links
    assert len(join_boundaries(runs, ElementsConfig(boundary_end_trim=0.0))) == 3
    # a run across the road's direction stays apart
    across = np.c_[np.full(40, 31.7), np.linspace(1.0, 9.0, 40)]
    assert len(join_boundaries(runs[:2] + [across], ElementsConfig())) == 2

