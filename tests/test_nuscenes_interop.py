"""The nuscenes export read by the real nuScenes devkit (1.2.0): loads, same geometry, same masks.

The devkit pins numpy<2 and bddmap needs numpy>=2, so the two never share an environment.
``test_devkit_in_its_own_environment`` follows the users' recipe (``data_spec/formats.md``,
"Reading the export with the devkit"): bddmap exports in its venv, the devkit loads the files
in its own venv (``<venv>/cache/nuscenes-env-1.2.0``, made once with ``pip install
nuscenes-devkit==1.2.0``, numpy 1.x and all; about 1 minute and 600 MB the first time).

The other tests look closer (masks against ours, in one process): they install
``nuscenes-devkit==1.2.0`` with ``--no-deps`` into a cache folder
(``<venv>/cache/nuscenes-devkit-1.2.0``, once, about 4 MB), together with the small pure-Python
modules ``map_api.py`` imports at top level and the venv lacks (descartes,
pyquaternion, cachetools); matplotlib, Pillow, OpenCV, shapely and tqdm come from
the venv.  ``map_api`` also imports ``nuscenes.nuscenes``, which imports
``sklearn.metrics`` (compiled, about 40 MB, used only by ``NuScenes`` rendering
code, never by the map API): when scikit-learn is absent an empty stand-in
module is registered for that import.  No network -> the test is skipped.

Two devkit quirks are worked around exactly as docs/decisions.md notes:
* ``get_map_mask`` = ``get_map_geom`` + ``map_geom_to_mask``; its
  ``mask_for_lines`` iterates a MultiLineString, which Shapely 2 forbids, so
  the clipped geometries are split into their parts between the two calls;
* its masks have row 0 at the patch's *south* edge; vertices are cast with
  ``np.int32`` (lines: truncation, so grid coordinate = c - 0.5 in bddmap's
  pixel-centre convention) or ``round`` (polygons: grid coordinate = c).
"""

import json
import os
import shutil
import subprocess
import sys
import types
from pathlib import Path

import numpy as np
import pytest
import shapely
from shapely.geometry import LineString, Polygon

from bddmap.core.annotation import Annotation, Element, load_annotation, make_elements, save_annotation
from bddmap.cli import main
from bddmap.core.geometry import GeoOrigin, PixelmapGrid
from bddmap.core.io import write_image, write_json
from bddmap.core.rasterize import RasterStyle, rasterize

DEVKIT = "nuscenes-devkit==1.2.0"
EXTRAS = ["descartes==1.1.0", "pyquaternion==0.9.9", "cachetools>=5"]
# a cache inside the venv (it is the venv's test tool), or the user's cache when the venv is read-only
_ROOT = Path(sys.prefix) if os.access(sys.prefix, os.W_OK) else Path.home() / ".cache" / "bddmap"
CACHE = _ROOT / "cache" / "nuscenes-devkit-1.2.0"
GEO = GeoOrigin(42.35, -71.05, 0.0)


def _install() -> Path:
    if (CACHE / "nuscenes" / "map_expansion" / "map_api.py").is_file() and (CACHE / "pyquaternion").is_dir():
        return CACHE
    tmp = CACHE.with_name(CACHE.name + ".partial")
    shutil.rmtree(tmp, ignore_errors=True)
    cmd = [sys.executable, "-m", "pip", "install", "--no-deps", "--quiet", "--disable-pip-version-check"]
    cmd += ["--target", str(tmp), DEVKIT, *EXTRAS]
    try:
        CACHE.parent.mkdir(parents=True, exist_ok=True)
        r = subprocess.run(cmd, capture_output=True, text=True, timeout=300)
    except (OSError, subprocess.TimeoutExpired) as e:
        pytest.skip(f"cannot install {DEVKIT}: {e}")
    if r.returncode != 0:
        pytest.skip(f"cannot install {DEVKIT} (no network?): {r.stderr.strip().splitlines()[-1:]}")
    shutil.rmtree(CACHE, ignore_errors=True)
    tmp.rename(CACHE)
    return CACHE


@pytest.fixture(scope="module")
def devkit():
    path = _install()
    if str(path) not in sys.path:
        sys.path.append(str(path))  # after the venv: its numpy / shapely / cv2 win
    try:
        import sklearn.metrics  # noqa: F401
    except ImportError:
        stub = types.ModuleType("sklearn")
        stub.metrics = types.ModuleType("sklearn.metrics")
        sys.modules.setdefault("sklearn", stub)
        sys.modules.setdefault("sklearn.metrics", stub.metrics)
    import matplotlib

    with matplotlib.rc_context():  # map_api calls plt.style.use(...) at import
        from nuscenes.map_expansion.map_api import NuScenesMap
    return NuScenesMap


ENV = _ROOT / "cache" / "nuscenes-env-1.2.0"

#: run in the devkit's own environment: what NuScenesMap reads from an export (JSON on stdout)
DEVKIT_READ = """
import json, sys
import matplotlib
matplotlib.use("Agg")
import numpy as np
from nuscenes.map_expansion.map_api import NuScenesMap

root, tokens = sys.argv[1], json.loads(sys.argv[2])
nmap = NuScenesMap(dataroot=root, map_name="boston-seaport")
lines = {eid: np.asarray(nmap.extract_line(nmap.get(t["layer"], t["token"])["line_token"]).coords).tolist()
         for eid, t in tokens.items() if t["layer"] in ("lane_divider", "road_divider")}
x, y = (float(v) for v in sys.argv[3:5])
print(json.dumps({"numpy": np.__version__, "version": nmap.version, "canvas_edge": list(nmap.canvas_edge),
                  "counts": {k: len(getattr(nmap, k)) for k in ("lane_divider", "road_divider", "ped_crossing",
                                                                   "road_segment", "drivable_area")},
                  "lines": lines, "on_road": nmap.layers_on_point(x, y, ["road_segment"])["road_segment"]}))
"""


def _devkit_env() -> Path:
    """The devkit's own virtual environment (made once, then reused); skips the test without network."""
    py = ENV / "bin" / "python"
    if (ENV / "bddmap-ready").is_file() and py.is_file():
        return py
    tmp = ENV.with_name(ENV.name + ".partial")
    shutil.rmtree(tmp, ignore_errors=True)
    try:
        ENV.parent.mkdir(parents=True, exist_ok=True)
        r = subprocess.run([sys.executable, "-m", "venv", str(tmp)], capture_output=True, text=True, timeout=300)
        if r.returncode == 0:
            r = subprocess.run([str(tmp / "bin" / "python"), "-m", "pip", "install", "--quiet",
                                "--disable-pip-version-check", DEVKIT], capture_output=True, text=True, timeout=900)
    except (OSError, subprocess.TimeoutExpired) as e:
        pytest.skip(f"cannot make the devkit's environment: {e}")
    if r.returncode != 0:
        pytest.skip(f"cannot install {DEVKIT} in its own venv (no network?): {r.stderr.strip().splitlines()[-1:]}")
    (tmp / "bddmap-ready").write_text(DEVKIT + "\n")
    shutil.rmtree(ENV, ignore_errors=True)
    tmp.rename(ENV)
    return py


def make_clip(root: Path, clip_id="bdd-0001"):
    """A curved two-carriageway road with a crossing, a median curb, dashed/solid/yellow dividers."""
    t = np.linspace(0.0, 1.0, 60)
    centre = np.c_[-40 + 120 * t, 15 * np.sin(2.5 * t)]  # ~120 m, gently curved
    normal = np.c_[-np.gradient(centre[:, 1]), np.gradient(centre[:, 0])]
    normal /= np.linalg.norm(normal, axis=1, keepdims=True)

    def offset(d, a=0, b=60):
        return LineString(centre[a:b] + d * normal[a:b])

    items = [
        ("boundary", offset(-7.5), {}),
        ("boundary", offset(7.5), {}),
        ("boundary", offset(0.4, 5, 25), {"kind": "median curb"}),
        ("divider", offset(-3.6), {"style": "dashed", "color": "white"}),
        ("divider", offset(3.6), {"style": "solid", "color": "white"}),
        ("divider", offset(0.0, 30, 60), {"style": "double", "color": "yellow"}),
    ]
    i = 40
    c, n = centre[i], normal[i]
    tangent = np.array([n[1], -n[0]])
    corners = [c + s * 2.0 * tangent + d * 7.4 * n for s, d in ((-1, -1), (1, -1), (1, 1), (-1, 1))]
    items.append(("ped_crossing", Polygon(corners), {}))
    ann = Annotation(clip_id, GEO, make_elements(items))
    root.mkdir(parents=True)
    save_annotation(root / "elements.json", ann)
    grid = PixelmapGrid.covering(-45, -15, 85, 30, 0.1)
    write_image(root / "pixelmap.png", np.zeros((grid.height, grid.width, 3), np.uint8))
    write_json(root / "pixelmap.json", {
        "clip_id": clip_id, "image": "pixelmap.png", "source_image": "pixelmap_source.png", "width": grid.width,
        "height": grid.height, "resolution": 0.1, "world_from_pixelmap": grid.world_from_pixelmap().tolist(),
        "geo_origin": GEO.to_json(), "frames_written": 1, "source_none": 65535,
    })  # fmt: skip
    return ann


@pytest.fixture(scope="module")
def exported(tmp_path_factory):
    base = tmp_path_factory.mktemp("nusc")
    make_clip(base / "clip")
    ann = load_annotation(base / "clip" / "elements.json")  # what the export read (coordinates rounded to 1e-6)
    assert main(["export", str(base / "clip"), "--format", "nuscenes", "--out", str(base / "out")]) == 0
    root = base / "out" / ann.clip_id
    return ann, root, json.loads((root / "bddmap_nuscenes.json").read_text())


def iou(a, b):
    a, b = a.astype(bool), b.astype(bool)
    return (a & b).sum() / max(1, (a | b).sum())


def devkit_masks(nmap, layers, patch_box, canvas):
    ex = nmap.explorer
    geom = ex.get_map_geom(patch_box, 0.0, layers)
    geom = [(name, [p for g in gs for p in shapely.get_parts(g)]) for name, gs in geom]  # Shapely-2 workaround
    masks = ex.map_geom_to_mask(geom, (0.0, 0.0, patch_box[2], patch_box[3]), canvas)
    return dict(zip(layers, masks))


def test_devkit_loads_the_export(devkit, exported):
    ann, root, side = exported
    nmap = devkit(dataroot=str(root), map_name="boston-seaport")
    assert nmap.version == "1.3" and nmap.canvas_edge == side["canvas_edge"]
    assert len(nmap.lane_divider) == 2 and len(nmap.road_divider) == 1 and len(nmap.ped_crossing) == 1
    assert len(nmap.road_segment) >= 2 and nmap.lane == [] and nmap.drivable_area[0]["polygon_tokens"]
    off = np.array(side["nuscenes_from_world"])[:2, 2]
    tokens = side["element_tokens"]
    for e in ann.elements:
        dense = shapely.segmentize(e.geometry, 1.0)
        if e.cls == "divider":
            rec = tokens[e.id]
            got = nmap.extract_line(nmap.get(rec["layer"], rec["token"])["line_token"])
            assert np.abs(np.asarray(got.coords) - (np.asarray(dense.coords) + off)).max() < 1e-6
        elif e.cls == "ped_crossing":
            got = nmap.extract_polygon(nmap.get("ped_crossing", tokens[e.id]["token"])["polygon_token"])
            want = np.asarray(dense.exterior.coords) + off  # nodes are written to 1e-6 m
            assert np.abs(np.asarray(got.exterior.coords) - want).max() < 1e-6
    # ego positions are found on the road, as the devkit sees it
    x, y = 10.0 + off[0], 15 * np.sin(2.5 * 50 / 120) + off[1]
    assert nmap.layers_on_point(x, y, ["road_segment"])["road_segment"] != ""


def test_devkit_in_its_own_environment(exported):
    """The recipe of data_spec/formats.md: exported here (numpy 2), read by the devkit in its venv (numpy 1)."""
    py = _devkit_env()
    ann, root, side = exported
    off = np.array(side["nuscenes_from_world"])[:2, 2]
    x, y = 10.0 + off[0], 15 * np.sin(2.5 * 50 / 120) + off[1]  # on the road
    r = subprocess.run([str(py), "-c", DEVKIT_READ, str(root), json.dumps(side["element_tokens"]), str(x), str(y)],
                       capture_output=True, text=True, timeout=300, env={**os.environ, "PYTHONNOUSERSITE": "1"})
    assert r.returncode == 0, r.stderr
    got = json.loads(r.stdout.strip().splitlines()[-1])
    assert got["numpy"].startswith("1.") and np.__version__.startswith("2.")  # two environments indeed
    assert got["version"] == "1.3" and got["canvas_edge"] == side["canvas_edge"]
    assert got["counts"]["lane_divider"] == 2 and got["counts"]["road_divider"] == 1
    assert got["counts"]["ped_crossing"] == 1 and got["counts"]["road_segment"] >= 2
    assert got["counts"]["drivable_area"] >= 1 and got["on_road"] != ""
    dividers = [e for e in ann.elements if e.cls == "divider"]
    assert sorted(got["lines"]) == sorted(e.id for e in dividers)
    for e in dividers:
        want = np.asarray(shapely.segmentize(e.geometry, 1.0).coords) + off
        assert np.abs(np.asarray(got["lines"][e.id]) - want).max() < 1e-6


@pytest.mark.parametrize("res", [0.1, 0.15])
def test_devkit_masks_match_ours(devkit, exported, res):
    ann, root, side = exported
    nmap = devkit(dataroot=str(root), map_name="boston-seaport")
    off = np.array(side["nuscenes_from_world"])[:2, 2]
    # a custom extent: the mapped stretch, not the whole canvas
    xmin, ymin, w, h = off[0] - 40.0, off[1] - 12.0, 108.0, 36.0
    patch = (xmin + w / 2, ymin + h / 2, h, w)
    canvas = (int(round(h / res)), int(round(w / res)))
    dk = devkit_masks(nmap, ["lane_divider", "road_divider", "ped_crossing", "road_segment", "drivable_area"], patch, canvas)
    s = 1.0 / res
    lines_grid = np.array([[s, 0, (off[0] - xmin) * s - 0.5], [0, s, (off[1] - ymin) * s - 0.5], [0, 0, 1]])
    poly_grid = lines_grid + np.array([[0, 0, 0.5], [0, 0, 0.5], [0, 0, 0]])
    # the devkit's mask_for_lines: thickness 2, vertices cast to int (our snapped rule)
    devkit_style = RasterStyle(thickness=2, labels="multilabel", ped_crossing="filled", subpixel=False)
    # the same geometry the JSON carries (densified to 1 m vertices; the shape is unchanged)
    dense = [Element(e.id, e.cls, shapely.segmentize(e.geometry, 1.0)) for e in ann.elements]
    ours_lines = rasterize(dense, lines_grid, canvas, devkit_style)
    ours_polys = rasterize(dense, poly_grid, canvas, devkit_style)
    assert iou(dk["lane_divider"] | dk["road_divider"], ours_lines[1]) >= 0.95
    assert iou(dk["ped_crossing"], ours_polys[2]) >= 0.95
    # road area: the devkit's road_segment / drivable_area masks vs our fill of the exported polygons
    from bddmap.export.nuscenes import road_area

    road = [Element(f"r{i}", "ped_crossing", shapely.segmentize(p, 1.0)) for i, p in enumerate(road_area(ann).polygons)]
    ours_road = rasterize(road, poly_grid, canvas, devkit_style)[2]
    assert iou(dk["road_segment"], ours_road) >= 0.95 and iou(dk["drivable_area"], ours_road) >= 0.95
    # every layer the devkit rasterizes is non-trivial
    assert all(m.sum() > 100 for m in dk.values())


def test_hdmapnet_boundaries_from_road_segments(devkit, exported):
    """HDMapNet's contour: exteriors and holes of union(road_segment + lane) polygons.
    Our boundary lines must lie on it (the closing edges at the two ends are extra)."""
    ann, root, side = exported
    nmap = devkit(dataroot=str(root), map_name="boston-seaport")
    off = np.array(side["nuscenes_from_world"])[:2, 2]
    res, (xmin, ymin, w, h) = 0.15, (off[0] - 40.0, off[1] - 12.0, 108.0, 36.0)
    patch = (xmin + w / 2, ymin + h / 2, h, w)
    polys = nmap.explorer._get_layer_polygon(patch, 0.0, "road_segment") + nmap.explorer._get_layer_polygon(patch, 0.0, "lane")
    union = shapely.unary_union(polys)  # local coordinates: centred on the patch
    rings = [LineString(p.exterior.coords) for p in shapely.get_parts(union)]
    rings += [LineString(r.coords) for p in shapely.get_parts(union) for r in p.interiors]
    canvas = (int(round(h / res)), int(round(w / res)))
    s = 1.0 / res
    local_grid = np.array([[s, 0, w / 2 * s - 0.5], [0, s, h / 2 * s - 0.5], [0, 0, 1]])
    world_grid = local_grid @ np.array([[1, 0, off[0] - patch[0]], [0, 1, off[1] - patch[1]], [0, 0, 1]])
    multi = RasterStyle(labels="multilabel")
    contour = rasterize([Element(f"c{i}", "boundary", r) for i, r in enumerate(rings)], local_grid, canvas, multi)[3]
    ours = rasterize(ann, world_grid, canvas, multi)[3]
    recall = (contour.astype(bool) & ours.astype(bool)).sum() / ours.astype(bool).sum()
    assert recall >= 0.95  # including the median curb inside the road area (kept by the slit)
    assert side["road_area"]["boundary_coverage"] > 0.95
