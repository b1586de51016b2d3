from pathlib import Path

import numpy as np
import pytest

# ------------------------------------------------------------------ ingest / trajectory helpers
#: The real BDD100K info files (beside the clone in CI: ../shared/fixtures/bdd100k_info).
BDD_INFO_FIXTURES = Path(__file__).resolve().parents[2] / "shared" / "fixtures" / "bdd100k_info"
BDD_MOVING = "06d501fd-a9ffc960"  # drives ~180 m (7-8 m/s), then turns slowly
BDD_STATIONARY = "06d54ae6-76749641"  # parked: ~4 m of GPS drift, speed 0


def write_test_video(path, n_frames=30, fps=10, size=(64, 48), rotation_ccw=0, faststart=False, frame_fn=None,
                     pix_fmt="yuv420p"):
    """Write a small H.264 ``.mov`` with PyAV.

    ``frame_fn(i) -> (H, W, 3) uint8 RGB`` gives the *coded* frames (default: a flat
    frame of value 4 * i, so the index can be read back); ``rotation_ccw`` sets the
    display matrix (counter-clockwise degrees, like a phone's rotation tag).
    ``size`` = (W, H) of the coded frames; ``pix_fmt`` "yuvj420p" writes full-range video.
    """
    import av

    w, h = size
    if frame_fn is None:
        def frame_fn(i):
            return np.full((h, w, 3), (4 * i) % 256, np.uint8)
    options = {"movflags": "faststart"} if faststart else {}
    with av.open(str(path), "w", options=options) as c:
        s = c.add_stream("libx264", rate=fps)
        s.width, s.height, s.pix_fmt = w, h, pix_fmt
        s.codec_context.gop_size = 12
        s.codec_context.options = {"crf": "10", "preset": "ultrafast"}
        if rotation_ccw:
            s.set_display_rotation(rotation_ccw)
        for i in range(n_frames):
            for p in s.encode(av.VideoFrame.from_ndarray(frame_fn(i), format="rgb24")):
                c.mux(p)
        for p in s.encode():
            c.mux(p)
    return Path(path)


@pytest.fixture
def bdd_info_dir():
    """Folder of the real BDD100K info fixtures; skips when ../shared is absent."""
    if not BDD_INFO_FIXTURES.is_dir():
        pytest.skip("real BDD100K fixtures (../shared/fixtures/bdd100k_info) not available")
    return BDD_INFO_FIXTURES


# ------------------------------------------------------------------ lanes / calibration helpers
_ROAD_TEXTURE = None


def render_road_frame(width=1280, height=720, yaw=0.0, pitch=0.0, camera_height=1.4, focal=None,
                      lane_width=3.6, offset=0.0, phase=0.0, hood_rows=0, noise=3.0, seed=0, lines=None, curb=None):
    """A BGR frame of a straight flat road seen by a camera of known mount (``bddmap.core.geometry``).

    The ego lane's lines lie at ego ``y = offset +- lane_width / 2`` (dashed 3 m / 9 m gap,
    shifted back by ``phase`` metres), the next lines out are solid; ``lines`` replaces them
    with ``[(y, "solid"|"dashed"), ...]`` (``[]``: a road without markings).  Painted lines
    are 0.15 m wide, drawn as anti-aliased polygons (clipped to the camera's near plane).
    ``curb`` (a y < 0): the asphalt ends there on the right, a light grey sidewalk beyond.
    Returns ``(frame (H, W, 3) uint8, K, camera_from_ego)``.
    """
    import cv2
    from shapely.geometry import Polygon, box

    from bddmap.core import geometry as G

    rng = np.random.default_rng(seed)
    f = 700.0 * width / 1280.0 if focal is None else focal
    K = G.image_from_camera(f, width, height)
    T = G.camera_from_ego(yaw, pitch, 0.0, camera_height)
    Hm = G.image_from_ego_ground(K, T)
    img = np.full((height, width, 3), (200, 170, 150), np.uint8)

    def poly(xy):
        d = xy @ T[2, :2] + T[2, 3] - 0.5  # depth - 0.5 m: clip against the near plane
        out = []
        for i in range(len(xy)):
            a, b, da, db = xy[i], xy[(i + 1) % len(xy)], d[i], d[(i + 1) % len(xy)]
            if da >= 0:
                out.append(a)
            if (da >= 0) != (db >= 0):
                out.append(a + (b - a) * (da / (da - db)))
        if len(out) < 3:
            return None
        p = np.c_[np.array(out), np.ones(len(out))] @ Hm.T
        p = Polygon(p[:, :2] / p[:, 2:3]).intersection(box(-50, -50, width + 50, height + 50))
        if p.is_empty or p.geom_type != "Polygon":
            return None
        return np.round(np.asarray(p.exterior.coords)[:-1] * 16).astype(np.int32)

    def fill(xs, ys, colour):
        p = poly(np.c_[xs, ys])
        if p is not None and len(p) >= 3:
            cv2.fillPoly(img, [p], colour, cv2.LINE_AA, 4)

    fill([0.5, 300, 300, 0.5], [-40, -40, 40, 40], (90, 90, 90))
    # asphalt texture fixed on the ground (it moves through the frames like the dashes):
    # a smooth random image at 0.1 m per texel, 60 m periodic along x, warped in
    ground = img[:, :, 0] == 90
    global _ROAD_TEXTURE
    if _ROAD_TEXTURE is None:
        t = np.random.default_rng(12345).normal(0.0, 1.0, (400, 600)).astype(np.float32)
        t = cv2.GaussianBlur(t, (0, 0), 2.0)
        t = (t / t.std() * 10.0).astype(np.float32)
        _ROAD_TEXTURE = np.concatenate([t, t, t], axis=1)  # x in [0, 180) m
    ego_from_texel = np.array([[0.1, 0.0, -(phase % 60.0)], [0.0, -0.1, 20.0], [0.0, 0.0, 1.0]])
    tex = cv2.warpPerspective(_ROAD_TEXTURE, Hm @ ego_from_texel, (width, height), flags=cv2.INTER_LINEAR,
                              borderMode=cv2.BORDER_CONSTANT, borderValue=0.0)
    img[ground] = np.clip(90.0 + tex[ground], 0, 255).astype(np.uint8)[:, None]
    if curb is not None:
        fill([0.5, 300, 300, 0.5], [-40, -40, curb, curb], (160, 160, 160))
    if lines is None:
        lines = [(offset + lane_width / 2, "dashed"), (offset - lane_width / 2, "dashed"),
                 (offset + 1.5 * lane_width, "solid"), (offset - 1.5 * lane_width, "solid")]
    for y, kind in lines:
        segs = [(0.5, 300.0)] if kind == "solid" else [(x0, x0 + 3.0) for x0 in np.arange(-(phase % 12.0) - 12.0, 300, 12.0)]
        for x0, x1 in segs:
            x0 = max(x0, 0.5)
            if x1 > x0:
                fill([x0, x1, x1, x0], [y - 0.075, y - 0.075, y + 0.075, y + 0.075], (230, 230, 230))
    img = np.clip(img + rng.normal(0, noise, img.shape), 0, 255).astype(np.uint8)
    if hood_rows:
        img[-hood_rows:] = (30, 30, 35)
    return img, K, T


def write_straight_info(path, duration_s, speed=10.0, start_ms=1_500_000_000_000, lat=40.0, lon=-74.0):
    """A BDD-style info JSON: driving due east at ``speed`` m/s, one fix a second."""
    import json

    fixes = []
    for k in range(int(np.ceil(duration_s)) + 2):
        fixes.append({"timestamp": start_ms + 1000 * k, "latitude": lat,
                      "longitude": lon + speed * k / (111_320.0 * np.cos(np.radians(lat))),
                      "speed": speed, "course": 90.0, "accuracy": 5.0})
    doc = {"startTime": start_ms, "endTime": start_ms + int(duration_s * 1000), "locations": fixes}
    Path(path).write_text(json.dumps(doc))
    return Path(path)


def write_road_video(path, n_frames=90, fps=30, size=(640, 360), yaw=0.0, pitch=0.0, camera_height=1.4,
                     hood_rows=0, lines=None, gop=10, speed=10.0):
    """An H.264 ``.mov`` of a straight road (``render_road_frame``) driven at ``speed`` m/s."""
    w, h = size

    def frame_fn(i):
        img, _, _ = render_road_frame(w, h, yaw, pitch, camera_height, phase=speed * i / fps, hood_rows=hood_rows,
                                      seed=i, lines=lines)
        return np.ascontiguousarray(img[:, :, ::-1])

    import av

    with av.open(str(path), "w") as c:
        s = c.add_stream("libx264", rate=fps)
        s.width, s.height, s.pix_fmt = w, h, "yuv420p"
        s.codec_context.gop_size = gop
        s.codec_context.options = {"crf": "18", "preset": "ultrafast"}
        for i in range(n_frames):
            for p in s.encode(av.VideoFrame.from_ndarray(frame_fn(i), format="rgb24")):
                c.mux(p)
        for p in s.encode():
            c.mux(p)
    return Path(path)


# ------------------------------------------------------------------ synthetic clips (bddmap synth)
_SYNTH_CLIPS: dict = {}
SYNTH_SMALL = {"duration": 3.0, "width": 320, "height": 180}


def calibration_inputs(video, info, clip_root) -> dict:
    """``bddmap.calibration.stage.calibrate``'s keyword arguments for ``video`` with ``info``: the
    clip ingested into ``clip_root`` and its trajectory built (as ``bddmap calibrate`` does)."""
    from bddmap.ingest.stage import ingest
    from bddmap.trajectory.stage import run_stage as run_trajectory

    ing = ingest(video, info=info, clip_dir=clip_root)
    m = ing.manifest
    return dict(image_size=(m["width"], m["height"]), trajectory=run_trajectory(ing.clip).trajectory,
                rotation=m["rotation"], frame_count=m["frame_count"], fps=m["fps"])


def make_synth_clip(tmp_path_factory, **config):
    """A synthetic clip (``bddmap.synth.SynthResult``), generated once per test session
    and config.  Defaults: 3 s at 320x180 (``SYNTH_SMALL``); any ``SynthConfig`` field
    overrides them, e.g. ``make_synth_clip(tmp_path_factory, seed=3, scenario="intersection")``.
    The files are shared between tests: do not modify them (copy first)."""
    from bddmap.synth import SynthConfig, generate

    cfg = {**SYNTH_SMALL, **config}
    key = tuple(sorted(cfg.items()))
    if key not in _SYNTH_CLIPS:
        _SYNTH_CLIPS[key] = generate(tmp_path_factory.mktemp("synth"), SynthConfig(**cfg))
    return _SYNTH_CLIPS[key]


#: the frontend config (``FrontendConfig(**TINY_FRONTEND)``) of the training tests: a coarse grid
#: (30 m at 0.625 m) so that the fusion trains in seconds
TINY_FRONTEND = dict(preset="tiny", rows=48, cols=48, resolution=0.625, supersample=4)


@pytest.fixture(scope="session")
def synth_clip(tmp_path_factory):
    """Factory fixture: ``synth_clip(**config) -> SynthResult`` (cached, see ``make_synth_clip``)."""

    def make(**config):
        return make_synth_clip(tmp_path_factory, **config)

    return make


# ------------------------------------------------------------------ review (annotation_tool) helpers
def truth_clip_dir(synth, clip_root, hood_margin: int = 4, elements: bool = True):
    """A clip folder built from a synthetic clip's *truth* (no trajectory or calibration
    estimation, so it never depends on those stages succeeding).

    ``clip.json`` by ``bddmap.ingest.stage``; ``trajectory.json`` with the true poses (the GPS
    stage's report and fixes kept when it runs, placeholders otherwise);
    ``calibration.json`` with the true camera; the pixel map by the real pixel-map stage
    (``bddmap.pixelmap.stage.run_stage``, hood = true hood rows + ``hood_margin``); and with
    ``elements`` an ``elements.json`` = the true dividers and boundaries (source
    ``elements``; ped crossings left out, for a person to add).  Returns the folder.
    """
    import json

    from bddmap.core.annotation import Annotation, load_annotation, save_annotation
    from bddmap.core.clipdir import ClipDir
    from bddmap.elements.evaluate import truth_calibration
    from bddmap.core.geometry import GeoOrigin
    from bddmap.ingest.stage import ingest
    from bddmap.pixelmap.ipm import PixelmapConfig
    from bddmap.pixelmap.stage import run_stage
    from bddmap.core.products import Trajectory

    clip = ClipDir(Path(clip_root)).ensure()
    ingest(synth.video, synth.info, clip.root)
    P = json.loads(Path(synth.poses).read_text())
    C = json.loads(Path(synth.camera).read_text())
    f = P["frames"]
    speed = np.array([r["speed"] for r in f], float)
    traj = Trajectory(
        fps=float(P["fps"]), start_ms=float(P["start_time_ms"]), origin=GeoOrigin.from_json(P["geo_origin"]),
        t=np.array([r["t"] for r in f], float), x=np.array([r["x"] for r in f], float),
        y=np.array([r["y"] for r in f], float), yaw=np.array([r["yaw"] for r in f], float),
        speed=speed, moving=speed > 0.5,
        report={"n_fixes": 0, "n_valid": 0, "n_used": 0, "max_gap_s": None, "median_accuracy_m": None,
                "max_implied_speed_mps": None, "speed_agreement_mps": None, "distance_travelled_m": None,
                "source": "synthetic truth (tests/conftest.py truth_clip_dir)"},
    )
    clip.save_json("trajectory", traj.to_json(P["clip_id"]), indent=None)
    cal = truth_calibration(synth.camera)
    clip.save_json("calibration", cal.to_json(P["clip_id"]))
    run_stage(clip, PixelmapConfig(hood_rows=int(C["hood_rows"]) + hood_margin), force=True)
    if elements:
        truth = load_annotation(synth.map)
        keep = tuple(e for e in truth.elements if e.cls != "ped_crossing")
        save_annotation(clip.path("elements"), Annotation(truth.clip_id, truth.geo_origin, keep, source="elements"))
    return clip.root


#: The synthetic clip the review tests use: 6 s at 640x360, an intersection with crossings.
REVIEW_SYNTH = {"seed": 3, "duration": 6.0, "width": 640, "height": 360, "scenario": "mixed"}


@pytest.fixture(scope="session")
def reviewed_clip_dir(tmp_path_factory):
    """(clip folder, SynthResult) of a clip built from synthetic truth (``truth_clip_dir``),
    ready for ``bddmap review``; shared by the session: copy it before modifying."""
    synth = make_synth_clip(tmp_path_factory, **REVIEW_SYNTH)
    root = tmp_path_factory.mktemp("review_clip") / synth.clip_id
    return truth_clip_dir(synth, root), synth


def copy_clip_dir(src, dst):
    """Copy a clip folder (e.g. ``reviewed_clip_dir``'s) to ``dst`` for a test that writes
    into it; ``clip.json``'s video and info paths are made absolute so they still resolve."""
    import json
    import shutil

    src, dst = Path(src), Path(dst)
    shutil.copytree(src, dst)
    m = json.loads((dst / "clip.json").read_text())
    for key in ("video", "info"):
        m[key] = str((src / m[key]).resolve())
    (dst / "clip.json").write_text(json.dumps(m, indent=1))
    return dst


# ------------------------------------------------------------------ NeMO training data (dataset folders)
#: The two synthetic clips of the NeMO training tests: 5 s at 320x180, no vehicles.
NEMO_SYNTH = ({"seed": 21, "scenario": "straight", "duration": 5.0, "vehicles": 0},
              {"seed": 22, "scenario": "intersection", "duration": 5.0, "vehicles": 0})


def make_truth_dataset(root, synths, val: int = 1):
    """A dataset folder (``bddmap build-dataset`` layout) of clip folders built from the synthetic
    truth (``truth_clip_dir``), each with ``annotation.json`` = the truth map, and a minimal
    ``index.json`` / ``splits.json`` (``scene_split`` with ``val`` scenes in val,
    ``training_clips`` of the train scenes: T = D = 4 at 2.5 Hz).  Returns the folder."""
    import json
    import shutil

    from bddmap.core.datasetdir import training_clips
    from bddmap.dataset.build import scene_split

    root = Path(root)
    ids, counts, fps = [], {}, {}
    for s in synths:
        clip = truth_clip_dir(s, root / "clips" / s.clip_id, elements=False)
        shutil.copy(s.map, clip / "annotation.json")
        m = json.loads((clip / "clip.json").read_text())
        ids.append(s.clip_id)
        counts[s.clip_id], fps[s.clip_id] = int(m["frame_count"]), float(m["fps"])
    split = scene_split(ids, val_fraction=val / max(1, len(ids)))
    (root / "index.json").write_text(json.dumps({"format": "bddmap.dataset_index", "version": 1, "clips": [
        {"clip_id": c, "status": "accepted", "reason": None} for c in sorted(ids)]}))
    (root / "splits.json").write_text(json.dumps({
        "format": "bddmap.splits", "version": 1, "val_fraction": val / max(1, len(ids)),
        "train": split["train"], "val": split["val"],
        "training_clips": {"T": 4, "D": 4, "sample_hz": 2.5,
                           "clips": training_clips({c: counts[c] for c in split["train"]}, fps, 4, 4, 2.5)}}))
    return root


@pytest.fixture(scope="session")
def nemo_dataset(tmp_path_factory):
    """A 2-scene dataset folder (1 train, 1 val) from ``NEMO_SYNTH``; shared by the session
    (the caches under ``cache/`` are shared too): copy it (``copy_dataset``) before changing it."""
    synths = [make_synth_clip(tmp_path_factory, **c) for c in NEMO_SYNTH]
    return make_truth_dataset(tmp_path_factory.mktemp("nemo_ds"), synths)


def copy_dataset(src, dst):
    """Copy a dataset folder; every clip's ``clip.json`` video/info paths are made absolute."""
    import json
    import shutil

    src, dst = Path(src), Path(dst)
    shutil.copytree(src, dst, ignore=shutil.ignore_patterns("cache"))
    for cj in sorted((dst / "clips").glob("*/clip.json")):
        m = json.loads(cj.read_text())
        for key in ("video", "info"):
            m[key] = str((src / "clips" / cj.parent.name / m[key]).resolve())
        cj.write_text(json.dumps(m, indent=1))
    return dst
