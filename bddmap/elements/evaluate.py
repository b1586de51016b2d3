"""Evaluate the elements stage on synthetic clips (``scripts/bench_elements.py``, tests).

* :func:`truth_clip_folder` -- a clip folder whose ``trajectory.json`` and
  ``calibration.json`` are made from a synthetic clip's *true* poses and camera
  (``truth/<id>/poses.json``, ``camera.json``), valid against the same schemas as
  the estimated ones, so every later stage (pixelmap, elements) runs on it unchanged.
* :func:`seen_area` -- the world area a clip's pixel map shows (``pixelmap_source.png``
  != none), as a shapely geometry.
* :func:`truth_in_area` -- the true map clipped to that area: every true line becomes
  the pieces of it inside the area (pieces shorter than ``min_length`` dropped),
  crossings are kept when at least half of them is inside, cut to it when one piece of them
  inside is that large (a reviewer draws what the map shows).
* :func:`evaluate_clip` -- Chamfer AP (``bddmap.metrics.vector``) of a clip folder's
  ``elements.json`` against the clipped truth.
* :func:`truth_on_estimated_map` -- a clip's ``annotation.json`` from the truth, as a
  reviewer would draw it on the pixel map built with the *estimated* poses
  (``scripts/make_synth_dataset.py``).

Convention: world frame of the clip (``data_spec/frames.md``).  The synthetic truth is
written in the frame of the first GPS fix *as reported*, which is also the frame of
the estimated trajectory; with true poses both agree exactly.
"""

from __future__ import annotations

import json
from dataclasses import replace
from pathlib import Path

import cv2
import numpy as np
import shapely
from scipy.spatial import cKDTree
from shapely.geometry import LineString, Polygon
from shapely.ops import linemerge

from ..core.annotation import Annotation, Element, load_annotation, save_annotation
from ..core.clipdir import ClipDir
from ..core.geometry import GeoOrigin, image_from_ego_ground, inverse, transform_points, world_from_ego
from ..core.products import Calibration, Trajectory
from ..core.schemas import validate
from ..ingest.stage import ingest
from ..metrics.vector import chamfer_ap
from ..pixelmap.stage import SHOWN_INSET_M, map_poses, read_source

#: Trajectory report fields (data_spec/schemas/trajectory.schema.json) that do not apply to true poses.
_TRUTH_REPORT = {
    "n_fixes": 0, "n_valid": 0, "n_used": 0, "max_gap_s": None, "median_accuracy_m": None,
    "max_implied_speed_mps": None, "speed_agreement_mps": None, "distance_travelled_m": None,
}


def truth_trajectory(poses_path, moving_speed: float = 0.5):
    """A :class:`bddmap.trajectory.stage.Trajectory` from a synthetic ``poses.json``."""
    P = json.loads(Path(poses_path).read_text())
    fr = P["frames"]
    x = np.array([f["x"] for f in fr], float)
    y = np.array([f["y"] for f in fr], float)
    yaw = np.array([f["yaw"] for f in fr], float)
    speed = np.array([f["speed"] for f in fr], float)
    t = np.array([f["t"] for f in fr], float)
    dist = float(np.hypot(np.diff(x), np.diff(y)).sum()) if len(x) > 1 else 0.0
    report = {**_TRUTH_REPORT, "distance_travelled_m": round(dist, 3), "source": "synthetic truth (poses.json)"}
    return Trajectory(
        fps=float(P["fps"]), start_ms=float(P["start_time_ms"]), origin=GeoOrigin.from_json(P["geo_origin"]),
        t=t, x=x, y=y, yaw=yaw, speed=np.maximum(speed, 0.0), moving=speed > moving_speed, report=report,
    )


def truth_calibration(camera_path):
    """A :class:`bddmap.calibration.stage.Calibration` from a synthetic ``camera.json``."""
    C = json.loads(Path(camera_path).read_text())
    H = int(C["height"])
    hood = int(C.get("hood_rows", 0))
    cal = Calibration(
        width=int(C["width"]), height_px=H, focal=float(C["focal"]), yaw=float(C["yaw"]), pitch=float(C["pitch"]),
        roll=float(C["roll"]), camera_height=float(C["camera_height"]),
        spread={"yaw_deg": 0.0, "pitch_deg": 0.0, "n_key_frames": 0, "n_inliers": 0},
        residuals={"parallel_deg_median": 0.0, "axis_deg_median": 0.0},
        method={"name": "lane_bev_parallel", "description": "synthetic truth (camera.json), not estimated",
                "lanes": "builtin", "height_source": "user", "focal_source": "user"},
        hood_v=(H - hood) if hood > 0 else None,
    )
    T = np.asarray(C["camera_from_ego"], float)
    if not np.allclose(cal.camera_from_ego, T, atol=1e-6):
        raise ValueError("camera.json's camera_from_ego does not follow from its yaw/pitch/roll/height")
    return cal


def truth_clip_folder(root, clip_id: str, clip_dir, force: bool = False) -> ClipDir:
    """Ingest ``root/videos/<id>.mov`` into ``clip_dir`` and write ``trajectory.json`` and
    ``calibration.json`` from ``root/truth/<id>/`` (validated against their schemas).

    Later stages (``pixelmap.run_stage``, ``elements.run_stage``) run on it unchanged.
    """
    root = Path(root)
    tdir = root / "truth" / clip_id
    ing = ingest(root / "videos" / f"{clip_id}.mov", info=root / "info" / f"{clip_id}.json", clip_dir=clip_dir,
                 force=force)
    clip = ing.clip
    n = int(ing.manifest["frame_count"])
    traj = truth_trajectory(tdir / "poses.json")
    if traj.frame_count != n:
        raise ValueError(f"truth has {traj.frame_count} poses, the video {n} frames")
    record = {"stage": "truth", "source": str(tdir)}
    tj = traj.to_json(clip_id)
    validate("trajectory", tj, clip.path("trajectory"))
    cal = truth_calibration(tdir / "camera.json").to_json(clip_id)
    validate("calibration", cal, clip.path("calibration"))
    # rewrite only when the content changes, so later stages stay up to date
    for name, obj in (("trajectory", tj), ("calibration", cal)):
        if force or not clip.exists(name) or {k: v for k, v in clip.load_json(name).items() if k != "produced_by"} != json.loads(json.dumps(obj)):
            clip.save_json(name, obj, record, indent=None if name == "trajectory" else 1)
    return clip


# --------------------------------------------------------------------------- the evaluated area
def seen_area(clip: ClipDir, step: int = 4, simplify: float = 0.2, inset: float = SHOWN_INSET_M):
    """World area shown by the clip's pixel map (source != none), ``inset`` m in from its
    edge (a curb right at the edge of the view is not really shown), a shapely
    (Multi)Polygon.  The source raster is reduced by ``step`` (a cell is seen when any of
    its pixels is)."""
    meta = clip.load_json("pixelmap_meta")
    src = cv2.imread(str(clip.path("pixelmap_source")), cv2.IMREAD_UNCHANGED)
    seen = (src != meta.get("source_none", 65535)).astype(np.uint8)
    h, w = seen.shape
    H, W = -(-h // step) * step, -(-w // step) * step
    pad = np.zeros((H, W), np.uint8)
    pad[:h, :w] = seen
    small = pad.reshape(H // step, step, W // step, step).max(axis=(1, 3))
    contours, hier = cv2.findContours(small, cv2.RETR_CCOMP, cv2.CHAIN_APPROX_SIMPLE)
    A = np.asarray(meta["world_from_pixelmap"], float)
    polys = []
    if hier is not None:
        for i, c in enumerate(contours):
            if hier[0][i][3] != -1 or len(c) < 3:
                continue
            pts = c[:, 0, :].astype(float) * step + (step - 1) / 2.0  # small cell centre -> pixel
            outer = Polygon(pts @ A[:2, :2].T + A[:2, 2]).buffer(step * meta["resolution"] / 2)
            holes = []
            j = hier[0][i][2]
            while j != -1:
                hc = contours[j][:, 0, :].astype(float) * step + (step - 1) / 2.0
                if len(hc) >= 3:
                    holes.append(Polygon(hc @ A[:2, :2].T + A[:2, 2]))
                j = hier[0][j][0]
            for hp in holes:
                outer = outer.difference(hp.buffer(-step * meta["resolution"] / 2))
            polys.append(outer)
    if not polys:
        return Polygon()
    area = shapely.union_all(polys)
    return (area.buffer(-inset) if inset > 0 else area).simplify(simplify)


def truth_in_area(truth: Annotation, area, min_length: float = 2.0, min_crossing_frac: float = 0.5) -> Annotation:
    """The true elements inside ``area``: lines cut to the area (each piece its own
    instance, pieces shorter than ``min_length`` m dropped), crossings kept when at
    least ``min_crossing_frac`` of their area is inside, cut to the area (a reviewer draws
    the part the map shows)."""
    out = []
    for e in truth.elements:
        g = e.geometry
        if isinstance(g, Polygon):
            inside = g.intersection(area)
            if g.area > 0 and inside.area >= min_crossing_frac * g.area:
                if inside.area < g.area - 1e-9:  # cut to the area: its largest piece, if that alone is enough
                    part = max(getattr(inside, "geoms", [inside]), key=lambda p: getattr(p, "area", 0.0))
                    if isinstance(part, Polygon) and part.is_valid and part.area >= min_crossing_frac * g.area:
                        e = replace(e, geometry=part.simplify(0.02))
                out.append(e)
            continue
        inter = g.intersection(area)
        parts = [inter] if isinstance(inter, LineString) else [p for p in getattr(inter, "geoms", []) if isinstance(p, LineString)]
        if len(parts) > 1:
            merged = linemerge(parts)
            parts = [merged] if isinstance(merged, LineString) else list(merged.geoms)
        for k, p in enumerate(parts):
            if p.length >= min_length:
                out.append(Element(id=f"{e.id}.{k}", cls=e.cls, geometry=p, attributes=e.attributes, confidence=1.0))
    return Annotation(truth.clip_id, truth.geo_origin, tuple(out), source="truth")


def evaluate_clip(clip: ClipDir, truth_map, area=None, thresholds=(0.5, 1.0, 1.5), classes=("divider", "boundary"),
                  **kw) -> dict:
    """Chamfer AP of ``clip``'s ``elements.json`` against ``truth_map`` (a path or an
    Annotation) clipped to ``area`` (default: the clip's own :func:`seen_area`)."""
    truth = truth_map if isinstance(truth_map, Annotation) else load_annotation(truth_map)
    if area is None:
        area = seen_area(clip)
    gt = truth_in_area(truth, area)
    pred = load_annotation(clip.path("elements"))
    res = chamfer_ap(pred.elements, gt.elements, thresholds=thresholds, classes=classes, **kw)
    res["n_truth"] = {c: len(gt.of_class(c)) for c in classes}
    res["n_pred"] = {c: len(pred.of_class(c)) for c in classes}
    return res


# --------------------------------------------------------------------------- truth drawn on the estimated map
def _truth_to_estimated(true_poses: np.ndarray, est: np.ndarray, source: np.ndarray | None = None, grid=None,
                        ground: np.ndarray | None = None):
    """A function moving true world points to where the estimated poses and camera draw them: each
    point goes into the ego frame of a true pose, through the true camera into the image, back onto
    the ground through the estimated camera (``ground``: :func:`ground_as_seen`; None: the same
    camera) and out with that frame's estimated pose -- the frame that wrote the map pixel it lands
    on (``source``, ``pixelmap_source.png`` on ``grid``; :func:`writer_frame_mover`) or, without a
    source map, the nearest frame (:func:`nearest_frame_mover`)."""
    E, W = inverse(world_from_ego(true_poses)), world_from_ego(est)  # (n, 3, 3): true ego <- world, est world <- ego
    M = W @ E  # (n, 3, 3): est_world_from_true_world per frame (the poses alone)
    camera = None if ground is None else (E, W, np.asarray(ground, float))
    if source is not None:
        return writer_frame_mover(true_poses[:, :2], M, source, grid, camera=camera)
    return nearest_frame_mover(true_poses[:, :2], M, camera=camera)


#: no frame draws ground farther than this from it (the pixel map's views reach 22 m ahead): beyond,
#: and near the estimated camera's horizon, a point is moved by its frame's pose alone
DRAWN_RANGE_M = 40.0


def ground_as_seen(true_cal: Calibration, est_cal: Calibration) -> np.ndarray:
    """3x3 homography: a ground point of the ego frame (x, y, 1) -> where the map puts it, in the
    same ego frame: the pixel the true camera sees it at, cast onto the ground with the estimated
    camera (``calibration.json``).  A camera height off by a factor scales the ground about the
    camera by it; a pitch off tilts the far ground nearer or farther.  The identity when both
    cameras are the same."""
    C = np.linalg.inv(image_from_ego_ground(est_cal.K, est_cal.camera_from_ego)) @ image_from_ego_ground(
        true_cal.K, true_cal.camera_from_ego)
    return C / C[2, 2]


def _densified(coords, step: float = 1.0) -> np.ndarray:
    """A polyline's points with points added so that none is more than ``step`` from the next."""
    pts = np.asarray(coords, float)[:, :2]
    out = [pts[0]]
    for a, b in zip(pts[:-1], pts[1:]):
        k = max(1, int(np.ceil(np.linalg.norm(b - a) / step)))
        out.extend(a + (b - a) * t for t in np.arange(1, k + 1) / k)
    return np.asarray(out)


def _moved_by(M: np.ndarray, k: np.ndarray, pts: np.ndarray, camera=None) -> np.ndarray:
    """``pts`` (N, 2), each moved by the rigid 3x3 ``M[k]`` (= ``W[k] E[k]``); with ``camera`` =
    (``E``, ``W``, ``C``) (the frames' true ego-from-world and estimated world-from-ego transforms,
    the ground as the estimated camera draws it: :func:`ground_as_seen`) carried by ``C`` in frame
    ``k``'s ego frame in between, where the frame can have drawn it (within ``DRAWN_RANGE_M``, well
    below the estimated horizon: ``C``'s line at infinity, some h / pitch error away, is never
    crossed)."""
    h = np.c_[pts, np.ones(len(pts))]
    if camera is None:
        return np.einsum("nij,nj->ni", M[k][:, :2, :], h)
    E, W, C = camera
    q = np.einsum("nij,nj->ni", E[k], h)  # in frame k's true ego frame
    s = q @ C.T
    ok = (np.abs(q[:, 0]) <= DRAWN_RANGE_M) & (np.abs(q[:, 1]) <= DRAWN_RANGE_M) & (s[:, 2] > 0.5)
    q[ok] = s[ok] / s[ok, 2:3]
    return np.einsum("nij,nj->ni", W[k][:, :2, :], q)


def nearest_frame_mover(true_xy: np.ndarray, M: np.ndarray, camera=None):
    """A function moving true world points (a polyline's coordinates) by the 3x3 transform ``M[k]``
    of the true position ``true_xy[k]`` nearest each; the points are densified to <= 1 m first,
    so the warp follows the pose error along long elements; ``camera`` (see :func:`_moved_by`): the
    estimated camera's drawing too."""
    tree = cKDTree(true_xy)

    def move(coords):
        pts = _densified(coords)
        return _moved_by(M, tree.query(pts)[1], pts, camera)

    return move


def writer_frame_mover(true_xy: np.ndarray, M: np.ndarray, source: np.ndarray, grid, iterations: int = 3, camera=None):
    """Like :func:`nearest_frame_mover`, but each point is moved by the transform of the frame that
    wrote the map pixel it lands on: the pixel map shows every ground point as the newest frame that
    saw it drew it (``source``: ``pixelmap_source.png``, frame indices on the map's ``grid``), which
    is some metres before the car reaches it, and with a pose error that changes along the clip
    the nearest frame's error is not that frame's.  From the nearest frame's position the writer is
    looked up and the point moved by it, ``iterations`` times (a point whose pixel no frame wrote
    keeps its last move)."""
    tree = cKDTree(true_xy)
    A = grid.pixelmap_from_world()
    H, W = source.shape
    n = len(M)

    def move(coords):
        pts = _densified(coords)
        k = tree.query(pts)[1]
        cur = _moved_by(M, k, pts, camera)
        for _ in range(iterations):
            uv = np.floor(transform_points(A, cur) + 0.5).astype(np.int64)
            inside = (uv[:, 0] >= 0) & (uv[:, 0] < W) & (uv[:, 1] >= 0) & (uv[:, 1] < H)
            s = np.full(len(cur), n, np.int64)  # n: no frame
            s[inside] = source[uv[inside, 1], uv[inside, 0]]
            wrote = s < n  # (SOURCE_NONE and beyond: no frame)
            if np.array_equal(k[wrote], s[wrote]):
                break
            k = np.where(wrote, s, k)
            cur = _moved_by(M, k, pts, camera)
        return cur

    return move


def truth_as_drawn(truth_dir: Path, clip: ClipDir) -> Annotation:
    """The true map of a synthetic clip as a reviewer would draw it on the clip's pixel map: the
    pixel map is built with the *estimated* poses (``pixelmap.stage.map_poses``: the refined ones
    where ``--refine`` made it) and the *estimated* camera, so a marking appears where the frame
    that saw it puts it: seen by the true camera, cast onto the ground by the estimated one
    (:func:`ground_as_seen`; a camera height 9 % high draws a boundary 5 m to the side 0.45 m
    farther out) and placed by that frame's estimated pose (the reviewer's truth,
    ``bddmap.elements.ruler``).  Without ``camera.json`` in ``truth_dir`` or ``calibration.json``
    in the clip, the camera is taken as right."""
    truth_dir = Path(truth_dir)
    truth = load_annotation(truth_dir / "map.json")
    P = json.loads((truth_dir / "poses.json").read_text())
    true_poses = np.array([[f["x"], f["y"], f["yaw"]] for f in P["frames"]])
    traj = clip.load_trajectory()
    est, _ = map_poses(clip, traj.poses)  # the refined poses where --refine drew the map
    n = min(len(true_poses), len(est))
    source = grid = None
    if clip.exists("pixelmap_source") and clip.exists("pixelmap_meta"):
        grid = clip.load_pixelmap(require_image=False).grid
        source = read_source(clip, grid)
    ground = None
    if (truth_dir / "camera.json").is_file() and clip.exists("calibration"):
        ground = ground_as_seen(truth_calibration(truth_dir / "camera.json"), clip.load_calibration())
    move = _truth_to_estimated(true_poses[:n], est[:n], source, grid, ground)
    els = []
    for e in truth.elements:
        if isinstance(e.geometry, Polygon):
            g = Polygon(move(np.asarray(e.geometry.exterior.coords))[:-1])  # every side densified
            if not g.is_valid:  # sides moved by two frames can cross: the outline as the map shows it
                fixed = g.buffer(0)
                if not fixed.is_empty:
                    g = max(getattr(fixed, "geoms", [fixed]), key=lambda p: p.area)
        else:
            g = LineString(move(e.geometry.coords)).simplify(0.02)
        els.append(Element(e.id, e.cls, g, dict(e.attributes), 1.0))
    return Annotation(clip_id=clip.root.name, geo_origin=traj.origin, elements=tuple(els), source="review")


def truth_on_estimated_map(truth_dir: Path, clip_dir: Path) -> int | None:
    """Write the clip's annotation.json: the true map as drawn on its pixel map
    (:func:`truth_as_drawn`; ``scripts/make_synth_dataset.py``).  Returns the number of
    elements written, or None when the clip already has an annotation."""
    clip = ClipDir(clip_dir)
    if clip.exists("annotation"):
        return None  # a person's (or an earlier run's) annotation is never overwritten
    ann = truth_as_drawn(truth_dir, clip)
    save_annotation(clip.path("annotation"), ann)
    return len(ann.elements)

__all__ = ["truth_trajectory", "truth_calibration", "truth_clip_folder", "seen_area", "truth_in_area", "evaluate_clip",
           "ground_as_seen", "nearest_frame_mover", "writer_frame_mover", "truth_as_drawn", "truth_on_estimated_map"]
