"""Synthetic BDD100K-like clips with complete ground truth (``bddmap synth``).

    >>> from bddmap.synth import SynthConfig, generate
    >>> result = generate("out", SynthConfig(seed=1))          # doctest: +SKIP
    >>> result.video, result.info, result.truth_dir             # doctest: +SKIP

``plan(config)`` computes everything except the pixels (world, drive, camera,
GPS, IMU, vehicles) in well under a second; ``generate`` renders and writes the
clip.  Output layout (``data_spec/synth.md``)::

    OUT/videos/<id>.mov          H.264, 30 fps
    OUT/info/<id>.json           BDD100K info JSON (GPS 1 Hz, IMU 50 Hz)
    OUT/truth/<id>/poses.json    true pose of every frame (world = ENU of the first GPS fix)
    OUT/truth/<id>/camera.json   intrinsics, mount, hood rows
    OUT/truth/<id>/map.json      bddmap annotation (source "truth")
    OUT/truth/<id>/synth.json    config, seed, world/drive summary, GPS error applied

``<id>`` is the BDD video id ``rideID[:8] + "-" + filename[:8]``.  Everything is a
function of the config (seed included): the same config gives byte-identical
JSON and identical decoded frames.
"""

from __future__ import annotations

import os
import queue
import tempfile
import threading
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from .. import __version__
from ..core import annotation
from ..core import geometry as G
from ..core.errors import BddmapError, InputError
from ..core.io import atomic_path, read_json, write_json
from ..core.progress import progress
from ..core.schemas import validate
from . import rng as R
from . import video as video_out
from .camera import Camera, draw_camera
from .config import FPS, SCENARIOS, SynthConfig
from .drive import Drive, plan_lateral, plan_longitudinal
from .gps import GpsTrack, draw_ids, draw_place, draw_times, info_json, simulate_gps, simulate_imu
from .render import Renderer
from .truth import FrameChange, poses_json
from .vehicles import Vehicle, draw_vehicles, plan_parked, plan_vehicles
from .world import World, build_world, draw_spec, junction_zones

__all__ = ["SynthConfig", "SynthPlan", "SynthResult", "SCENARIOS", "FPS", "plan", "generate", "render_frames", "is_current"]


@dataclass(frozen=True)
class SynthPlan:
    """Everything about a clip except its pixels."""

    config: SynthConfig
    clip_id: str
    ride_id: str
    filename: str
    start_ms: int
    end_ms: int
    city: str
    true_origin: G.GeoOrigin  # ENU origin of the internal world frame
    geo_origin: G.GeoOrigin  # first GPS fix as reported: origin of the truth frame
    world: World
    drive: Drive
    camera: Camera
    gps: GpsTrack
    gyro: list
    accelerometer: list
    vehicles: list[Vehicle]
    poses_internal: np.ndarray  # (n_frames, 3) x, y, yaw in the internal frame
    speed: np.ndarray  # (n_frames,)

    @property
    def n_frames(self) -> int:
        return len(self.poses_internal)

    @property
    def to_truth(self) -> FrameChange:
        return FrameChange(self.true_origin, self.geo_origin)

    def info(self) -> dict:
        return info_json(self.ride_id, self.filename, self.start_ms, self.end_ms, self.gps, self.gyro, self.accelerometer)


@dataclass(frozen=True)
class SynthResult:
    clip_id: str
    video: Path
    info: Path
    truth_dir: Path
    poses: Path
    camera: Path
    map: Path
    synth: Path
    n_frames: int
    encoder: str
    seconds: float  # wall time of generate()


def plan(config: SynthConfig) -> SynthPlan:
    """World, drive, camera, sensors and vehicles of the clip (deterministic, no pixels)."""
    config.check()
    seed = config.seed
    g_ids = R.stream(seed, "ids")
    ride, fname, clip_id = draw_ids(g_ids)
    start_ms, end_ms = draw_times(g_ids, config.n_frames)
    city, true_origin = draw_place(g_ids)

    g_world = R.stream(seed, "world")
    spec = draw_spec(g_world, config.scenario)
    g_drive = R.stream(seed, "drive")
    lon = plan_longitudinal(g_drive, config.duration, config.scenario, config.stops, spec.speed_cap)
    s_stop = None
    if config.scenario in ("intersection", "mixed"):
        if lon.stop is not None:
            s_stop = lon.stop["s_stop"]
        elif lon.start_from_rest and g_drive.random() < 0.6:
            s_stop = 0.0
    light = None
    if config.light_shoulder:  # a stream of its own: no other random draw changes (the wider road moves the junctions' approaches)
        g_sh = R.stream(seed, "light_shoulder")
        light = (float(g_sh.uniform(1.5, 2.5)), float(g_sh.uniform(1.3, 1.5)))
    world = build_world(spec, g_world, float(lon.s.min()), float(lon.s.max()), s_stop, config.shadows,
                        config.edge_lines, light, config.paint_wear)
    lat = plan_lateral(g_drive, world.spine, lon, config.duration, junction_zones(world), config.lane_changes)
    drive = Drive(world.spine, lon, lat)

    camera = draw_camera(R.stream(seed, "camera"), config)
    gps = simulate_gps(R.stream(seed, "gps"), drive, true_origin, start_ms, end_ms, config)
    gyro, acc = simulate_imu(R.stream(seed, "imu"), drive, camera, start_ms, end_ms)
    vehicles = plan_vehicles(R.stream(seed, "vehicles"), world, drive, config.duration, config.vehicles)
    vehicles += plan_parked(R.stream(seed, "parked"), world, drive, config.duration, config.parked)

    t = np.arange(config.n_frames) / FPS
    st = drive.poses(t)
    geo_origin = G.GeoOrigin(float(gps.lat[0]), float(gps.lon[0]), 0.0)
    return SynthPlan(
        config=config,
        clip_id=clip_id,
        ride_id=ride,
        filename=fname,
        start_ms=start_ms,
        end_ms=end_ms,
        city=city,
        true_origin=true_origin,
        geo_origin=geo_origin,
        world=world,
        drive=drive,
        camera=camera,
        gps=gps,
        gyro=gyro,
        accelerometer=acc,
        vehicles=vehicles,
        poses_internal=np.c_[st["x"], st["y"], st["yaw"]],
        speed=st["speed"],
    )


def render_frames(p: SynthPlan, renderer=None):
    """Yield the clip's frames (BGR uint8) in order."""
    cfg = p.config
    r = renderer or Renderer(p.world, p.camera, cfg.seed, cfg.sensor_noise, p.n_frames)
    K, C = p.camera.K, p.camera.cam_from_ego
    for i in range(p.n_frames):
        pose = p.poses_internal[i]
        img = np.empty((cfg.height, cfg.width, 3), np.uint8)
        r.ground(img, pose)
        r.background(img, float(pose[2]) + p.camera.yaw)
        draw_vehicles(img, p.vehicles, i / FPS, p.drive, pose, K, C)
        yield r.finish(img, i)


def _prefetch(iterable, depth: int = 3):
    """Run ``iterable`` in a worker thread, ``depth`` items ahead, so rendering (OpenCV and
    numpy release the GIL) overlaps with encoding.  Exceptions are re-raised here."""
    q: queue.Queue = queue.Queue(maxsize=depth)
    stop = threading.Event()
    END = object()

    def work():
        try:
            for item in iterable:
                while not stop.is_set():
                    try:
                        q.put((True, item), timeout=0.1)
                        break
                    except queue.Full:
                        continue
                if stop.is_set():
                    return
            q.put((True, END))
        except BaseException as e:  # handed to the consumer
            q.put((False, e))

    th = threading.Thread(target=work, name="synth-render", daemon=True)
    th.start()
    try:
        while True:
            ok, item = q.get()
            if not ok:
                raise item
            if item is END:
                return
            yield item
    finally:
        stop.set()
        th.join(timeout=5.0)


def _check_writable(out: Path) -> None:
    try:
        out.mkdir(parents=True, exist_ok=True)
        fd, tmp = tempfile.mkstemp(prefix=".bddmap-write-test.", dir=out)
        os.close(fd)
        os.unlink(tmp)
    except OSError as e:
        raise BddmapError(f"cannot write the output folder: {e.strerror or e}", out) from None


def _clip_paths(out: Path, cid: str) -> tuple[Path, Path, Path, dict[str, Path]]:
    """(video, info JSON, truth folder, {poses, camera, map, synth: truth file}) of clip ``cid`` under ``out``."""
    tdir = out / "truth" / cid
    return out / "videos" / f"{cid}.mov", out / "info" / f"{cid}.json", tdir, {
        k: tdir / f"{k}.json" for k in ("poses", "camera", "map", "synth")}


def _write_video(p: SynthPlan, video: Path, quiet: bool) -> tuple[str, Renderer]:
    """Render and encode the clip's frames into ``video`` (atomically); returns (encoder, renderer)."""
    cfg = p.config
    renderer = Renderer(p.world, p.camera, cfg.seed, cfg.sensor_noise, p.n_frames)
    with atomic_path(video) as tmp:
        with video_out.VideoWriter(tmp, cfg.width, cfg.height, FPS, cfg.encoder, cfg.preset, cfg.crf) as vw:
            frames = _prefetch(render_frames(p, renderer))
            for frame in progress(frames, total=p.n_frames, desc=f"synth {p.clip_id}", quiet=quiet, unit="frame"):
                vw.write(frame)
            encoder = vw.encoder
    return encoder, renderer


def _write_info_and_truth(p: SynthPlan, info: Path, paths: dict[str, Path], made: list[Path]) -> None:
    """The info JSON, then the truth's poses, camera and map (``synth.json`` is the caller's, last);
    each file is added to ``made`` once written."""
    cid, fc = p.clip_id, p.to_truth
    write_json(info, p.info(), indent=None)
    made.append(info)
    x, y, yaw = fc.poses(p.poses_internal[:, 0], p.poses_internal[:, 1], p.poses_internal[:, 2])
    poses = poses_json(cid, p.geo_origin, p.start_ms, FPS, x, y, yaw, p.speed)
    validate("synth_truth_poses", poses, paths["poses"])
    write_json(paths["poses"], poses)
    made.append(paths["poses"])
    cam = {"format": "bddmap.synth_truth_camera", "version": 1, "clip_id": cid, **p.camera.to_json()}
    validate("synth_truth_camera", cam, paths["camera"])
    write_json(paths["camera"], cam)
    made.append(paths["camera"])
    elements = tuple(
        annotation.Element(id=f"t{i:04d}", cls=c, geometry=fc.geometry(g), attributes=a)
        for i, (c, g, a) in enumerate(p.world.elements)
    )
    ann = annotation.Annotation(clip_id=cid, geo_origin=p.geo_origin, elements=elements, source="truth")
    record = {"stage": "synth", "bddmap_version": __version__, "config": p.config.to_json()}
    annotation.save_annotation(paths["map"], ann, record=record)
    made.append(paths["map"])


def generate(out_dir: str | os.PathLike, config: SynthConfig = SynthConfig(), *, quiet: bool = True, overwrite: bool = False) -> SynthResult:
    """Render and write one synthetic clip with its truth under ``out_dir``.

    Raises ``BddmapError`` for an invalid config, an unwritable ``out_dir``, or an
    existing clip of the same id (unless ``overwrite``).
    """
    t0 = time.perf_counter()
    config.check()
    out = Path(out_dir)
    _check_writable(out)
    p = plan(config)
    video, info, tdir, paths = _clip_paths(out, p.clip_id)
    if not overwrite and (video.exists() or paths["synth"].exists()):
        raise BddmapError("a clip with this id already exists (use --force to overwrite)", video)
    for d in (video.parent, info.parent, tdir):
        _check_writable(d)

    # A clip is its video, info and four truth files; synth.json is written last. If anything fails
    # (or the run is interrupted) the files this call wrote are removed again, so no half clip is left
    # that a rerun would refuse as "already exists" or a pipeline would read without its truth
    # (with ``overwrite``, once the new video has replaced the old one, the old clip's files too).
    made: list[Path] = []  # files this call has written
    try:
        encoder, renderer = _write_video(p, video, quiet)
        made.append(video)
        _write_info_and_truth(p, info, paths, made)
        write_json(paths["synth"], synth_json(p, encoder, renderer))
    except BaseException:
        # with overwrite, once the new video is in place the old clip is gone: remove all of it
        for f in [video, info, *paths.values()] if (overwrite and made) else made:
            f.unlink(missing_ok=True)
        try:
            tdir.rmdir()
        except OSError:
            pass
        raise
    return SynthResult(clip_id=p.clip_id, video=video, info=info, truth_dir=tdir, poses=paths["poses"],
                       camera=paths["camera"], map=paths["map"], synth=paths["synth"], n_frames=p.n_frames,
                       encoder=encoder, seconds=time.perf_counter() - t0)


def is_current(synth_path: str | os.PathLike) -> bool:
    """Whether the clip whose truth ``synth.json`` this is was encoded as :func:`generate` encodes
    today (``video.x264_params``); a cache of clips (the benches' ``--cache``) regenerates the others."""
    try:
        doc = read_json(synth_path, "synth.json")
    except InputError:
        return False
    v = doc.get("video") if isinstance(doc, dict) else None
    if not isinstance(v, dict):
        return False
    return v.get("encoder") != "libx264" or v.get("x264_params") == video_out.X264_PARAMS


def synth_json(p: SynthPlan, encoder: str, renderer=None) -> dict:
    """Everything else the truth needs: config, seed, world and drive summaries, GPS error."""
    fc = p.to_truth
    cfg = p.config
    world = p.world.summary()
    for j, js in zip(p.world.junctions, world["intersections"]):
        c = fc.points(p.world.spine.path.offset_points(j.s_spine, 0.0))[0]
        js["centre"] = [round(float(c[0]), 6), round(float(c[1]), 6)]
    gps = p.gps
    fixes = [
        {
            "timestamp": int(gps.timestamps[k]),
            "east": round(float(gps.applied_error[k, 0]), 6),
            "north": round(float(gps.applied_error[k, 1]), 6),
            "model_east": round(float(gps.model_error[k, 0]), 6),
            "model_north": round(float(gps.model_error[k, 1]), 6),
            "repeated": bool(gps.repeated[k]),
            "accuracy": float(gps.accuracy[k]),
        }
        for k in range(len(gps.timestamps))
    ]
    out = {
        "format": "bddmap.synth_truth",
        "version": 1,
        "clip_id": p.clip_id,
        "bddmap_version": __version__,
        "seed": cfg.seed,
        "scenario": cfg.scenario,
        "config": cfg.to_json(),
        "ride_id": p.ride_id,
        "filename": p.filename,
        "start_time_ms": p.start_ms,
        "end_time_ms": p.end_ms,
        "n_frames": p.n_frames,
        "fps": FPS,
        "city": p.city,
        "true_origin": p.true_origin.to_json(),
        "geo_origin": p.geo_origin.to_json(),
        "world_frame": "ENU at geo_origin = the first GPS fix as reported (locations[0])",
        "world": world,
        "drive": {**p.drive.lon.summary(), **p.drive.lat.summary()},
        "vehicles": [v.summary() for v in p.vehicles],
        "gps": {
            "model": "first-order Gauss-Markov per axis (east, north)",
            "sigma_m": cfg.gps_sigma,
            "tau_s": cfg.gps_tau,
            "course_freeze": cfg.course_freeze,
            "quirks": {"repeat": cfg.quirk_repeat, "dropout": cfg.quirk_dropout},
            "dropped_timestamps": list(gps.dropped),
            "lag_s": cfg.gps_lag,
            "speed_bias": cfg.gps_speed_bias,
            "frozen_timestamps": list(gps.frozen),
            "fixes": fixes,
            "stats": gps.stats(),
        },
        "video": {"encoder": encoder, "container": "mov", "pix_fmt": "yuv420p",
                  "x264_params": video_out.X264_PARAMS if encoder == "libx264" else None},
    }
    if renderer is not None:
        out["render"] = {
            "levels": [{"resolution": lv.res, "rows": [a, b]} for lv, a, b in renderer.levels],
            "tiles_rendered": renderer.tiles_rendered(),
        }
    return out
