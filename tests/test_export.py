"""bddmap export / import-labelme on hand-made clip folders: round trips, files, bad input."""

import json
import os

import cv2
import numpy as np
import pytest
from shapely.geometry import LineString, Polygon

from bddmap.core.annotation import Annotation, load_annotation, make_elements, save_annotation
from bddmap.cli import main
from bddmap.export import geojson as gj
from bddmap.export import labelme as lm
from bddmap.export.nuscenes import LAYERS, NuscenesConfig, road_area, to_nuscenes
from bddmap.core.geometry import GeoOrigin, PixelmapGrid, transform_points
from bddmap.core.io import write_image, write_json
from bddmap.core.rasterize import RasterStyle, bev_masks, scene_masks, unpack_masks

GEO = GeoOrigin(40.7, -74.0, 0.0)


def sample_annotation(clip_id="clipA", source="elements"):
    els = make_elements(
        [
            ("divider", LineString([(-5.0, 0.0), (20.0, 0.3), (60.0, 0.0)]), {"style": "dashed", "color": "white"}),
            ("divider", LineString([(-5.0, 1.8), (60.0, 1.8)]), {"style": "solid", "color": "yellow"}),
            ("boundary", LineString([(-5.0, -4.0), (60.0, -4.0)]), {}),
            ("boundary", LineString([(-5.0, 5.5), (30.0, 5.5), (60.0, 5.8)]), {}),
            ("ped_crossing", Polygon([(30.0, -4.0), (34.0, -4.0), (34.0, 5.5), (30.0, 5.5)]), {"kind": "zebra"}),
        ]
    )
    els = tuple(e if i != 1 else type(e)(e.id, e.cls, e.geometry, e.attributes, 0.8123456) for i, e in enumerate(els))
    return Annotation(clip_id, GEO, els, source=source)


def trajectory_doc(clip_id, x, y, yaw, fps=30.0):
    n = len(x)
    return {
        "format": "bddmap.trajectory", "version": 1, "clip_id": clip_id, "frame": "world", "geo_origin": GEO.to_json(),
        "fps": fps, "frame_count": n, "start_ms": 0.0,
        "frames": {"index": list(range(n)), "t": (np.arange(n) / fps).tolist(), "x": [float(v) for v in x],
                   "y": [float(v) for v in y], "yaw": [float(v) for v in yaw], "speed": [5.0] * n, "moving": [True] * n},
        "report": {"n_fixes": 0, "n_valid": 0, "n_used": 0, "max_gap_s": None, "median_accuracy_m": None,
                   "max_implied_speed_mps": None, "speed_agreement_mps": None, "distance_travelled_m": None},
    }  # fmt: skip


def make_clip(root, clip_id="clipA", review=False, trajectory=True, res=0.1):
    """A clip folder: elements.json (or annotation.json), pixelmap.json + .png, trajectory.json."""
    root.mkdir(parents=True, exist_ok=True)
    ann = sample_annotation(clip_id, "review" if review else "elements")
    save_annotation(root / ("annotation.json" if review else "elements.json"), ann)
    grid = PixelmapGrid.covering(-10.0, -10.0, 65.0, 12.0, res)
    img = np.random.default_rng(0).integers(0, 120, (grid.height, grid.width, 3), dtype=np.uint8)
    write_image(root / "pixelmap.png", img)
    write_json(
        root / "pixelmap.json",
        {
            "clip_id": clip_id, "image": "pixelmap.png", "source_image": "pixelmap_source.png",
            "width": grid.width, "height": grid.height, "resolution": res,
            "world_from_pixelmap": grid.world_from_pixelmap().tolist(), "geo_origin": GEO.to_json(),
            "frames_written": 10, "source_none": 65535,
        },
    )  # fmt: skip
    if trajectory:
        n = 40
        write_json(root / "trajectory.json", trajectory_doc(clip_id, np.linspace(-3, 40, n), np.full(n, 1.0), np.zeros(n)))
    return ann, grid


def assert_same_elements(a: Annotation, b: Annotation, tol=1e-6):
    assert [(e.id, e.cls, e.attributes) for e in a.elements] == [(e.id, e.cls, e.attributes) for e in b.elements]
    for x, y in zip(a.elements, b.elements):
        assert abs(x.confidence - y.confidence) < 1e-9
        assert type(x.geometry) is type(y.geometry)
        cx = np.asarray(x.geometry.exterior.coords if isinstance(x.geometry, Polygon) else x.geometry.coords)
        cy = np.asarray(y.geometry.exterior.coords if isinstance(y.geometry, Polygon) else y.geometry.coords)
        if isinstance(x.geometry, Polygon):
            assert x.geometry.hausdorff_distance(y.geometry) < tol and abs(x.geometry.area - y.geometry.area) < 1e-4
        else:
            assert cx.shape == cy.shape and np.abs(cx - cy).max() < tol


def run_cli(args, capsys):
    code = main([str(a) for a in args])
    out, err = capsys.readouterr()
    return code, out, err


# --------------------------------------------------------------------------- bddmap
def test_bddmap_format_prefers_the_review(tmp_path, capsys):
    clip = tmp_path / "clipA"
    ann, _ = make_clip(clip)
    code, out, _ = run_cli(["export", clip, "--format", "bddmap", "--out", tmp_path / "o1"], capsys)
    assert code == 0 and "using elements.json" in out
    back = load_annotation(tmp_path / "o1" / "clipA" / "annotation.json")
    assert back.source == "elements"
    assert_same_elements(ann, back)
    save_annotation(clip / "annotation.json", Annotation("clipA", GEO, ann.elements[:2], source="review"))
    code, out, _ = run_cli(["export", clip, "--format", "bddmap", "--out", tmp_path / "o2"], capsys)
    assert code == 0 and "using annotation.json" in out
    assert len(load_annotation(tmp_path / "o2" / "clipA" / "annotation.json").elements) == 2
    code, out, _ = run_cli(["export", clip, "--format", "bddmap", "--out", tmp_path / "o3", "--source", "elements"], capsys)
    assert code == 0 and "using elements.json" in out


# --------------------------------------------------------------------------- geojson
def test_geojson_round_trip_and_rfc7946_order(tmp_path, capsys):
    clip = tmp_path / "c"
    ann, _ = make_clip(clip)
    code, _, _ = run_cli(["export", clip, "--format", "geojson", "--out", tmp_path / "o"], capsys)
    assert code == 0
    doc = json.loads((tmp_path / "o" / "clipA" / "elements.geojson").read_text())
    assert doc["type"] == "FeatureCollection" and len(doc["features"]) == 5
    lon, lat, _ = doc["features"][0]["geometry"]["coordinates"][0]
    assert abs(lon - -74.0) < 1e-3 and abs(lat - 40.7) < 1e-3  # [lon, lat] order
    ring = doc["features"][4]["geometry"]["coordinates"][0]
    assert ring[0] == ring[-1] and Polygon([p[:2] for p in ring]).exterior.is_ccw
    assert doc["features"][1]["properties"] == {
        "class": "divider", "class_id": 0, "id": "e0001",
        "attributes": {"style": "solid", "color": "yellow"}, "confidence": 0.8123456,
    }  # fmt: skip
    back = gj.from_geojson(doc)
    assert back.clip_id == "clipA" and back.geo_origin == GEO
    assert_same_elements(ann, back, tol=1e-6)


def test_geojson_far_from_origin_is_exact():
    # 3 km away the ellipsoid drops ~0.7 m below the ENU plane: heights keep the round trip exact
    ann = Annotation("far", GEO, make_elements([("boundary", LineString([(3000.0, -2500.0), (3100.0, -2400.0)]), {})]))
    assert_same_elements(ann, gj.from_geojson(json.loads(json.dumps(gj.to_geojson(ann)))), tol=1e-6)


def test_geojson_bad_input_names_the_json_path():
    doc = gj.to_geojson(sample_annotation())
    doc["features"][2]["geometry"]["type"] = "Polygon"
    with pytest.raises(Exception, match=r"\$\.features\[2\]\.geometry\.type"):
        gj.from_geojson(doc, "x.geojson")


# --------------------------------------------------------------------------- labelme
def test_labelme_pixel_convention():
    grid = PixelmapGrid(x0=10.0, y0=20.0, resolution=0.5, width=8, height=6)
    ann = Annotation("c", GEO, make_elements([("divider", LineString([(10.0, 20.0), (11.0, 19.0)]), {})]))
    doc = lm.to_labelme(ann, grid)
    # the centre of pixel (0, 0) is LabelMe (0.5, 0.5); pixel (2, 2) -> (2.5, 2.5)
    assert doc["shapes"][0]["points"] == [[0.5, 0.5], [2.5, 2.5]]
    assert doc["imageWidth"] == 8 and doc["imageHeight"] == 6 and doc["imageData"] is None


def test_labelme_round_trip_through_labelme_loader(tmp_path, capsys):
    from labelme._label_file import LabelFile

    clip = tmp_path / "c"
    ann, grid = make_clip(clip, res=0.05)
    code, _, _ = run_cli(["export", clip, "--format", "labelme", "--out", tmp_path / "o"], capsys)
    assert code == 0
    path = tmp_path / "o" / "clipA" / "labelme.json"
    assert (tmp_path / "o" / "clipA" / "pixelmap.png").is_file()
    lf = LabelFile(str(path))  # labelme's own loader (reads the image via imagePath)
    assert [s["label"] for s in lf.shapes] == [e.cls for e in ann.elements]
    assert lf.shapes[1]["other_data"]["bddmap"]["confidence"] == 0.8123456 and lf.other_data["bddmap"]["clip_id"] == "clipA"
    # save as the GUI does (labelme.app._shape_to_dict: other_data + the fields) and read it back
    keys = ("label", "points", "group_id", "description", "shape_type", "flags")
    shapes = [{**s["other_data"], **{k: s[k] for k in keys}, "mask": None} for s in lf.shapes]
    resaved = tmp_path / "o" / "clipA" / "resaved.json"
    lf.save(str(resaved), shapes=shapes, image_path=lf.image_path, image_height=grid.height, image_width=grid.width,
            other_data=lf.other_data)  # fmt: skip
    for f in (path, resaved):
        code, out, err = run_cli(["import-labelme", f, clip, "--out", tmp_path / f"{f.stem}.annotation.json"], capsys)
        assert code == 0, err
        back = load_annotation(tmp_path / f"{f.stem}.annotation.json")
        assert back.source == "review" and back.clip_id == "clipA"
        assert_same_elements(ann, back, tol=1e-6)
    # what a reviewer writes in LabelMe's own shape fields survives the import and the next export
    shapes[0].update(description="curb hidden by a parked car", group_id=3, flags={"occluded": True})
    lf.save(str(resaved), shapes=shapes, image_path=lf.image_path, image_height=grid.height, image_width=grid.width,
            other_data=lf.other_data)  # fmt: skip
    assert run_cli(["import-labelme", resaved, clip], capsys)[0] == 0
    back = load_annotation(clip / "annotation.json")
    want = {"description": "curb hidden by a parked car", "group_id": 3, "flags": {"occluded": True}}
    assert {k: back.elements[0].attributes[k] for k in want} == want
    assert not set(want) & set(back.elements[1].attributes)
    assert run_cli(["export", clip, "--format", "labelme", "--out", tmp_path / "o2"], capsys)[0] == 0
    again = json.loads((tmp_path / "o2" / "clipA" / "labelme.json").read_text())["shapes"][0]
    assert {k: again[k] for k in want} == want and not set(want) & set(again["bddmap"]["attributes"])
    # a field emptied in LabelMe removes it
    shapes[0].update(description="", group_id=None, flags={})
    lf.save(str(resaved), shapes=shapes, image_path=lf.image_path, image_height=grid.height, image_width=grid.width,
            other_data=lf.other_data)  # fmt: skip
    assert run_cli(["import-labelme", resaved, clip, "--overwrite"], capsys)[0] == 0
    assert not set(want) & set(load_annotation(clip / "annotation.json").elements[0].attributes)


def test_import_labelme_new_shapes_and_errors(tmp_path, capsys):
    clip = tmp_path / "c"
    ann, grid = make_clip(clip)
    doc = lm.to_labelme(ann, grid)
    doc["shapes"].append({"label": "boundary", "points": [[1.0, 2.0], [30.5, 2.0]], "shape_type": "linestrip",
                          "group_id": None, "description": "", "flags": {}})  # fmt: skip
    f = tmp_path / "edited.json"
    write_json(f, doc)
    code, out, err = run_cli(["import-labelme", f, clip], capsys)
    assert code == 0, err
    back = load_annotation(clip / "annotation.json")
    assert len(back.elements) == 6 and back.elements[-1].id == "e0005" and back.elements[-1].confidence == 1.0
    w = transform_points(lm.world_from_labelme(grid), np.array([[1.0, 2.0]]))[0]
    assert np.allclose(back.elements[-1].geometry.coords[0], w, atol=1e-6)
    # the review exists now: no overwrite without --overwrite
    code, _, err = run_cli(["import-labelme", f, clip], capsys)
    assert code == 1 and "--overwrite" in err and "annotation.json" in err
    # --overwrite replaces it, but the reviewed file is kept in review/history/ and said so
    before = (clip / "annotation.json").read_bytes()
    code, out, _ = run_cli(["import-labelme", f, clip, "--overwrite"], capsys)
    kept = sorted((clip / "review" / "history").glob("annotation-*.json"))
    assert code == 0 and len(kept) == 1 and kept[0].read_bytes() == before and str(kept[0]) in out
    assert json.loads((clip / "annotation.json").read_text())["produced_by"]["previous"] == str(kept[0])

    bad = json.loads(json.dumps(doc))
    bad["shapes"][2]["label"] = "curb"
    write_json(f, bad)
    code, _, err = run_cli(["import-labelme", f, clip, "--out", tmp_path / "x.json"], capsys)
    assert code == 1 and "$.shapes[2].label" in err and str(f) in err and len(err.strip().splitlines()) == 1
    bad = json.loads(json.dumps(doc))
    bad["shapes"][4]["shape_type"] = "linestrip"
    write_json(f, bad)
    code, _, err = run_cli(["import-labelme", f, clip, "--out", tmp_path / "x.json"], capsys)
    assert code == 1 and "$.shapes[4].shape_type" in err
    bad = json.loads(json.dumps(doc))
    bad["shapes"][0]["points"] = [[1.0, "a"]]
    write_json(f, bad)
    code, _, err = run_cli(["import-labelme", f, clip, "--out", tmp_path / "x.json"], capsys)
    assert code == 1 and "labelme schema" in err and "$.shapes[0].points[0][1]" in err
    bad = json.loads(json.dumps(doc))
    bad["imageWidth"] += 1
    write_json(f, bad)
    code, _, err = run_cli(["import-labelme", f, clip, "--out", tmp_path / "x.json"], capsys)
    assert code == 1 and "$.imageWidth" in err
    bad = json.loads(json.dumps(doc))
    bad["bddmap"]["clip_id"] = "other"
    write_json(f, bad)
    code, _, err = run_cli(["import-labelme", f, clip, "--out", tmp_path / "x.json"], capsys)
    assert code == 1 and "$.bddmap.clip_id" in err
    assert not (tmp_path / "x.json").exists()


# --------------------------------------------------------------------------- masks + overlay
def test_masks_export(tmp_path, capsys):
    clip = tmp_path / "c"
    ann, grid = make_clip(clip)
    code, out, _ = run_cli(["export", clip, "--format", "masks", "--out", tmp_path / "o", "--frame-step", "3", "-q"], capsys)
    assert code == 0
    d = tmp_path / "o" / "clipA"
    meta = json.loads((d / "masks.json").read_text())
    assert meta["channels"] == ["background", "divider", "ped_crossing", "boundary"]
    assert meta["style"] == {"thickness": 5, "ped_crossing": "outline", "labels": "onehot", "subpixel": True}
    sc = np.load(d / "scene_masks.npz")
    H, W = meta["scene"]["height"], meta["scene"]["width"]
    scene = unpack_masks(sc["masks"], W)
    assert scene.shape == (4, H, W) and (scene.sum(axis=0) == 1).all()
    sgrid = PixelmapGrid(meta["scene"]["world_from_grid"][0][2], meta["scene"]["world_from_grid"][1][2], 0.15, W, H)
    assert np.array_equal(scene, scene_masks(ann, sgrid))
    assert sc["visibility"].shape == (H, W) and sc["visibility"].max() > 0
    # --snapped: HDMapNet's own drawing (vertices cast to cells), recorded in masks.json
    code, _, _ = run_cli(["export", clip, "--format", "masks", "--out", tmp_path / "s", "--snapped", "-q"], capsys)
    assert code == 0
    snapped = json.loads((tmp_path / "s" / "clipA" / "masks.json").read_text())
    assert snapped["style"]["subpixel"] is False
    hd = unpack_masks(np.load(tmp_path / "s" / "clipA" / "scene_masks.npz")["masks"], W)
    assert np.array_equal(hd, scene_masks(ann, sgrid, RasterStyle(subpixel=False))) and not np.array_equal(hd, scene)
    fr = np.load(d / "frames.npz")
    assert fr["masks"].shape == (14, 4, 200, 25) and fr["frame_index"].tolist() == list(range(0, 40, 3))
    frames = unpack_masks(fr["masks"], 200)
    assert np.array_equal(frames[5], bev_masks(ann, fr["poses"][5]))
    # overlay: the yellow divider at y = 1.8 is drawn red on the pixel map
    ov = cv2.imread(str(d / "overlay.png"))
    assert ov.shape[1] == grid.width and grid.height + 20 < ov.shape[0] < grid.height + 200
    u, v = np.floor(transform_points(grid.pixelmap_from_world(), np.array([[10.0, 1.8]])) + 0.5).astype(int)[0]
    b, g, r = ov[v, u].tolist()
    assert r > 200 and g < 60 and b < 60
    # below the map (its pixels in place), a white legend strip with the three class colours and dark text
    strip = ov[grid.height:].astype(int)
    assert np.median(strip) == 255
    for col in ((0, 0, 255), (0, 200, 0), (255, 0, 0)):
        assert (np.abs(strip - col).sum(-1) < 40).sum() > 20, col
    assert (strip.sum(-1) < 100).sum() > 50  # the labels


def test_masks_without_trajectory_or_pixelmap(tmp_path, capsys):
    clip = tmp_path / "c"
    make_clip(clip, trajectory=False)
    for name in ("pixelmap.json", "pixelmap.png"):
        (clip / name).unlink()
    code, out, _ = run_cli(["export", clip, "--format", "masks", "--out", tmp_path / "o"], capsys)
    assert code == 0 and "no trajectory.json" in out
    d = tmp_path / "o" / "clipA"
    assert (d / "scene_masks.npz").is_file() and (d / "overlay.png").is_file() and not (d / "frames.npz").exists()
    assert "visibility" not in np.load(d / "scene_masks.npz")


# --------------------------------------------------------------------------- nuscenes (structure; the devkit test is separate)
def test_nuscenes_structure(tmp_path, capsys):
    clip = tmp_path / "c"
    ann, _ = make_clip(clip)
    code, out, _ = run_cli(["export", clip, "--format", "nuscenes", "--out", tmp_path / "o"], capsys)
    assert code == 0
    d = tmp_path / "o" / "clipA"
    doc = json.loads((d / "maps" / "expansion" / "boston-seaport.json").read_text())
    side = json.loads((d / "bddmap_nuscenes.json").read_text())
    assert doc["version"] == "1.3" and all(isinstance(doc[k], list) for k in LAYERS)
    assert doc["arcline_path_3"] == {} and doc["connectivity"] == {}
    assert side["clip_id"] == doc["bddmap"]["clip_id"] == "clipA" and side["map_name"] == "boston-seaport"
    xy = np.array([[n["x"], n["y"]] for n in doc["node"]])
    assert (xy > 0).all() and (xy < np.array(doc["canvas_edge"])).all()
    nodes = {n["token"]: (n["x"], n["y"]) for n in doc["node"]}
    lines = {ln["token"]: ln["node_tokens"] for ln in doc["line"]}
    polys = {p["token"]: p for p in doc["polygon"]}
    assert len(nodes) == len(doc["node"])  # unique tokens
    for ln in doc["line"]:  # densified: a vertex at least every metre
        c = np.array([nodes[t] for t in ln["node_tokens"]])
        assert np.linalg.norm(np.diff(c, axis=0), axis=1).max() <= 1.0 + 1e-6
    assert len(doc["road_divider"]) == 1 and len(doc["lane_divider"]) == 1  # yellow -> road_divider
    ld = doc["lane_divider"][0]
    assert [s["node_token"] for s in ld["lane_divider_segments"]] == lines[ld["line_token"]]
    assert {s["segment_type"] for s in ld["lane_divider_segments"]} == {"DOUBLE_DASHED_WHITE"}
    (rs,) = doc["road_segment"]
    (da,) = doc["drivable_area"]
    assert da["polygon_tokens"] == [rs["polygon_token"]] and rs["drivable_area_token"] == da["token"]
    pc = doc["ped_crossing"][0]
    assert pc["polygon_token"] in polys and pc["road_segment_token"] == rs["token"]
    ext = polys[pc["polygon_token"]]["exterior_node_tokens"]
    assert ext[0] != ext[-1]  # closing node not repeated
    off = np.array(side["nuscenes_from_world"])[:2, 2]
    road = Polygon([nodes[t] for t in polys[rs["polygon_token"]]["exterior_node_tokens"]])
    # the road area lies between the two boundaries (y = -4 .. 5.5) along the mapped stretch
    assert abs(road.area - 65 * 9.5) < 0.05 * 65 * 9.5
    assert road.contains(LineString(np.array([[0.0, 1.0], [55.0, 1.0]]) + off))
    assert side["road_area"]["boundary_coverage"] > 0.99 and len(side["road_area"]["closing_edges"]) == 2
    assert set(side["element_tokens"]) == {e.id for e in ann.elements}


def test_road_area_drops_faces_off_the_road():
    # a closed block (curb all round) north of the road: a face without trajectory or dividers
    items = [
        ("boundary", LineString([(0, 0), (50, 0)]), {}),
        ("boundary", LineString([(0, 8), (50, 8)]), {}),
        ("boundary", LineString([(10, 20), (40, 20), (40, 40), (10, 40), (10, 20)]), {}),
        ("divider", LineString([(0, 4), (50, 4)]), {}),
    ]
    ann = Annotation("c", GEO, make_elements(items))
    ra = road_area(ann)
    assert len(ra.polygons) == 1 and ra.polygons[0].contains(LineString([(1, 4), (49, 4)]))
    assert ra.evidence == "dividers"
    doc, side = to_nuscenes(ann, NuscenesConfig(map_name="singapore-onenorth"))
    assert side["map_file"] == "maps/expansion/singapore-onenorth.json" and len(doc["road_segment"]) == 1


# --------------------------------------------------------------------------- overwrite, atomicity, bad input
def test_no_overwrite_without_flag(tmp_path, capsys):
    clip = tmp_path / "c"
    make_clip(clip)
    out = tmp_path / "o"
    assert run_cli(["export", clip, "--format", "geojson", "--out", out], capsys)[0] == 0
    f = out / "clipA" / "elements.geojson"
    f.write_text("sentinel")
    code, _, err = run_cli(["export", clip, "--format", "geojson", "--out", out], capsys)
    assert code == 1 and "--overwrite" in err and str(f) in err and len(err.strip().splitlines()) == 1
    assert f.read_text() == "sentinel"
    assert run_cli(["export", clip, "--format", "geojson", "--out", out, "--overwrite"], capsys)[0] == 0
    assert json.loads(f.read_text())["type"] == "FeatureCollection"
    assert not [p for p in out.rglob("*") if ".tmp" in p.name]


def test_export_into_the_clip_folder_itself_is_refused(tmp_path, capsys):
    """--out the folder holding the clips (a dataset's clips/): the bddmap export of a clip would be
    its own annotation.json; refused even with --overwrite, and the review is untouched."""
    clips = tmp_path / "clips"
    make_clip(clips / "clipA", review=True)
    before = (clips / "clipA" / "annotation.json").read_bytes()
    for extra in ([], ["--overwrite"]):
        code, _, err = run_cli(["export", clips / "clipA", "--format", "bddmap", "--out", clips, *extra], capsys)
        assert code == 1 and "clip folder" in err and len(err.strip().splitlines()) == 1, err
    assert (clips / "clipA" / "annotation.json").read_bytes() == before
    assert run_cli(["export", clips / "clipA", "--format", "bddmap", "--out", tmp_path / "o"], capsys)[0] == 0


def test_annotation_of_another_clip_is_refused(tmp_path, capsys):
    """annotation.json naming another clip than its folder's clip.json: refused, nothing exported."""
    clip = tmp_path / "c"
    make_clip(clip, review=True)
    write_json(clip / "clip.json", {"clip_id": "clipB"})
    code, _, err = run_cli(["export", clip, "--format", "geojson", "--out", tmp_path / "o"], capsys)
    assert code == 1 and "clipB" in err and "$.clip_id" in err and len(err.strip().splitlines()) == 1
    assert not (tmp_path / "o").exists()


def test_all_clips_checked_before_anything_is_written(tmp_path, capsys):
    a, b = tmp_path / "a", tmp_path / "b"
    make_clip(a, "clipA")
    make_clip(b, "clipB")
    (b / "elements.json").write_text('{"format": "bddmap.annotation"}')
    code, _, err = run_cli(["export", a, b, "--format", "nuscenes", "--out", tmp_path / "o"], capsys)
    assert code == 1 and str(b / "elements.json") in err
    assert not (tmp_path / "o").exists()
    make_clip(b, "clipA")  # same clip id twice
    code, _, err = run_cli(["export", a, b, "--format", "bddmap", "--out", tmp_path / "o"], capsys)
    assert code == 1 and "collide" in err
    make_clip(b, "clipB")
    code, out, _ = run_cli(["export", a, b, "--format", "masks", "--out", tmp_path / "o", "-q"], capsys)
    assert code == 0 and (tmp_path / "o" / "clipB" / "frames.npz").is_file()


def _break(clip, name, fn):
    p = clip / name
    d = json.loads(p.read_text())
    fn(d)
    p.write_text(json.dumps(d))
    return p


BAD_INPUTS = [
    # (file, how to break it, format, what the one-line error must say)
    ("elements.json", lambda d: d["elements"][2].pop("class_id"), "bddmap", "$.elements[2]"),
    ("elements.json", lambda d: d["elements"][4]["geometry"].update(type="LineString"), "geojson", "$.elements[4]"),
    ("elements.json", lambda d: d["elements"][0]["geometry"]["coordinates"][0].append(3.0), "bddmap", "$.elements[0].geometry"),
    ("pixelmap.json", lambda d: d["world_from_pixelmap"][1].__setitem__(1, 0.1), "labelme", "$.world_from_pixelmap[1][1]"),
    ("pixelmap.json", lambda d: d.update(width=d["width"] + 1), "labelme", "$.width"),
    ("pixelmap.json", lambda d: d.update(clip_id="other"), "masks", "$.clip_id"),
    ("pixelmap.json", lambda d: d["geo_origin"].update(latitude=41.0), "nuscenes", "$.geo_origin.latitude"),
    ("pixelmap.json", lambda d: d.pop("resolution"), "labelme", "pixelmap schema"),
    ("trajectory.json", lambda d: d["frames"]["yaw"].pop(), "masks", "$.frames"),
    ("trajectory.json", lambda d: d["frames"]["x"].__setitem__(3, "a"), "masks", "$.frames.x[3]"),
    ("trajectory.json", lambda d: d.update(clip_id="other"), "nuscenes", "$.clip_id"),
]


@pytest.mark.parametrize("name, breaker, fmt, expect", BAD_INPUTS)
def test_bad_input_is_one_clear_line(tmp_path, capsys, name, breaker, fmt, expect):
    clip = tmp_path / "c"
    make_clip(clip)
    bad = _break(clip, name, breaker)
    code, _, err = run_cli(["export", clip, "--format", fmt, "--out", tmp_path / "o"], capsys)
    assert code == 1
    lines = err.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("bddmap export: error: ")
    assert (str(bad) if name != "pixelmap.json" or "width" not in expect else "pixelmap") in lines[0]
    assert expect in lines[0]
    assert not (tmp_path / "o").exists()


def test_other_bad_inputs(tmp_path, capsys):
    clip = tmp_path / "c"
    make_clip(clip)
    (clip / "pixelmap.png").write_bytes(b"not a png")
    code, _, err = run_cli(["export", clip, "--format", "labelme", "--out", tmp_path / "o"], capsys)
    assert code == 1 and "pixelmap.png: not a PNG" in err
    (clip / "elements.json").unlink()
    code, _, err = run_cli(["export", clip, "--format", "bddmap", "--out", tmp_path / "o"], capsys)
    assert code == 1 and "no annotation.json or elements.json" in err
    code, _, err = run_cli(["export", tmp_path / "nope", "--format", "bddmap", "--out", tmp_path / "o"], capsys)
    assert code == 1 and "clip folder not found" in err
    (tmp_path / "file").write_text("x")
    make_clip(clip)
    code, _, err = run_cli(["export", clip, "--format", "bddmap", "--out", tmp_path / "file"], capsys)
    assert code == 1 and "--out must be a folder" in err
    (clip / "elements.json").write_text("{ not json")
    code, _, err = run_cli(["export", clip, "--format", "bddmap", "--out", tmp_path / "o"], capsys)
    assert code == 1 and "malformed" in err and str(clip / "elements.json") in err
    with pytest.raises(SystemExit) as e:
        main(["export", str(clip), "--format", "shapefile", "--out", str(tmp_path / "o")])
    assert e.value.code == 2


def test_outputs_are_schema_valid(tmp_path, capsys):
    from bddmap.core.schemas import errors

    clip = tmp_path / "c"
    make_clip(clip)
    for fmt in ("bddmap", "labelme"):
        assert run_cli(["export", clip, "--format", fmt, "--out", tmp_path / "o"], capsys)[0] == 0
    assert errors("annotation", json.loads((tmp_path / "o" / "clipA" / "annotation.json").read_text())) == []
    assert errors("labelme", json.loads((tmp_path / "o" / "clipA" / "labelme.json").read_text())) == []
    assert os.path.getsize(tmp_path / "o" / "clipA" / "pixelmap.png") == os.path.getsize(clip / "pixelmap.png")
