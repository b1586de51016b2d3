"""The ingest stage: a video and its info JSON become a clip folder with ``clip.json``.

``clip.json`` (schema ``data_spec/schemas/clip.schema.json``) is the clip's
manifest and its status: ``accepted`` or ``rejected`` with the stage, a
machine-readable reason (``data_spec/rejections.md``), a message and the
measured figures.  Later stages record their rejections here with
``ClipDir.record_rejection`` and clear their own with ``ClipDir.clear_rejection``.

Ingest checks what can be checked cheaply and fails with one ``InputError``
line otherwise: the video opens and decodes to the end (every frame is
grabbed once; a count short of the container's means a truncated or corrupt
file), the info JSON is found, valid, and belongs to the video (same BDD id
when the name tells it, about the same duration).

Paths in ``clip.json`` are relative to the clip folder when possible, so a
dataset folder can move as a whole; ``ClipDir.source_paths`` resolves them.
"""

from __future__ import annotations

import os
from dataclasses import asdict, dataclass
from pathlib import Path

from ..core.clipdir import ClipDir, check_clip_id, file_fingerprint
from ..core.errors import InputError
from ..core.stage import ClipStage, StageResult, run_clip_stage
from ..core.video import count_decodable, probe
from .info import BDD_ID, check_info_matches, find_info, read_info

__all__ = [
    "IngestConfig",
    "STAGE",
    "default_clip_dir",
    "ingest",
]

STAGE = "ingest"
FORMAT = "bddmap.clip"
FORMAT_VERSION = 1


@dataclass(frozen=True)
class IngestConfig:
    max_missing_frames: int = 2  # decoded frames may fall this many short of the container's count ...
    max_missing_fraction: float = 0.01  # ... plus this fraction of it; more = truncated or corrupt video
    max_duration_mismatch_s: float = 3.0  # info endTime - startTime vs the video's duration (another clip's info?)


#: the ingest stage's files: ``clip.json`` carries its record
INGEST = ClipStage(STAGE, "clip")


#: fewer decodable frames than this is no video clip (a still image, a cut-off file)
MIN_FRAMES = 2

#: what to do when a video's file name gives no usable clip id
VIDEO_NAME_HINT = " (the clip id is the video's file name without its extension): rename the video"


def default_clip_dir(video_path: str | os.PathLike) -> Path:
    """The clip folder of a video when none is given.

    ``X/videos/<id>.mov`` -> ``X/clips/<id>/`` (the synth / BDD layout),
    ``X/videos/<split>/<id>.mov`` -> ``X/clips/<split>/<id>/`` (BDD100K's
    ``videos/train``), anything else ``<video's folder>/<id>/``.
    """
    video = Path(video_path)
    check_clip_id(video.stem, video, VIDEO_NAME_HINT)
    d = video.parent
    if d.name == "videos":
        return d.parent / "clips" / video.stem
    if d.parent.name == "videos":
        return d.parent.parent / "clips" / d.name / video.stem
    return d / video.stem


def _rel(path: Path, root: Path) -> str:
    try:
        return Path(os.path.relpath(path.absolute(), root.absolute())).as_posix()
    except ValueError:  # another drive (Windows)
        return str(path.absolute())


def check_clip_folder(clip: ClipDir, clip_id: str) -> None:
    """Refuse a clip folder that is not this clip's: a file, a folder holding another clip
    (its ``clip.json`` names another id), or a non-empty folder without ``clip.json`` (somebody's
    folder: its files could carry the pipeline's names).  Empty, missing, or this clip's: fine."""
    root = clip.root
    if root.exists() and not root.is_dir():
        raise InputError("clip folder expected, found a file", root)
    if not root.is_dir():
        return
    if clip.path("clip").is_dir():
        raise InputError("clip.json is a folder, not a file", clip.path("clip"))
    if clip.exists("clip"):
        try:
            other = clip.load_json("clip").get("clip_id")
        except (InputError, AttributeError):
            return  # a damaged manifest of ours: ingest writes it anew
        if isinstance(other, str) and other != clip_id:
            raise InputError(f"this folder holds clip {other}, not {clip_id}; choose another --out "
                             "(or delete the folder)", root)
        return
    # what a run killed before clip.json was written may leave: its temporary files, reports
    ours = {"reports"}
    foreign = [p.name for p in root.iterdir()
               if p.name not in ours and not (p.name.startswith(".clip.") and ".tmp" in p.name)]
    if foreign:
        raise InputError(f"folder is not empty and is not a bddmap clip folder (no clip.json; it holds "
                         f"{sorted(foreign)[0]!r}{' and more' if len(foreign) > 1 else ''}); choose another --out "
                         "or an empty folder", root)


def ingest(
    video: str | os.PathLike,
    info: str | os.PathLike | None = None,
    clip_dir: str | os.PathLike | None = None,
    config: IngestConfig = IngestConfig(),
    force: bool = False,
    quiet: bool = True,
    no_gps: bool = False,
) -> StageResult:
    """Ingest ``video`` (and its info JSON, found by ``bddmap.ingest.info.find_info`` unless
    given) into ``clip_dir`` (default ``default_clip_dir(video)``).  ``no_gps``: no info
    JSON is read (one beside the video is ignored); ``clip.json``'s ``info`` is null and the
    trajectory comes from the camera (``bddmap.trajectory.visual``)."""
    video = Path(video)
    if not video.is_file():
        raise InputError("video not found" if not video.exists() else "video expected, found a folder", video)
    if no_gps and info is not None:
        raise InputError("--no-gps and --info exclude each other: map with the info JSON, or without GPS", Path(info))
    info_path = None if no_gps else find_info(video, info)
    check_clip_id(video.stem, video, VIDEO_NAME_HINT)
    clip = ClipDir(Path(clip_dir) if clip_dir is not None else default_clip_dir(video))
    check_clip_folder(clip, video.stem)
    cfg = {**asdict(config), "gps": False} if no_gps else asdict(config)  # (a GPS clip's record as before)
    inputs = {"video": video, "info": info_path} if info_path is not None else {"video": video}

    def is_current() -> bool:
        return (clip.is_up_to_date("clip", STAGE, cfg, inputs)
                and clip.source_paths(clip.load_json("clip"))[0].resolve() == video.resolve())

    def save(manifest: dict, record: dict) -> dict:
        clip.save_json("clip", manifest, record, schema="clip")
        return {**manifest, "produced_by": record}

    return run_clip_stage(
        clip, INGEST, cfg, inputs, compute=lambda: _manifest(clip, video, info_path, config, quiet), save=save,
        load=lambda: clip.load_json("clip"), is_current=is_current, force=force, clear_rejection=False,
        report=lambda m, seconds: {"seconds": round(seconds, 3), "frames_decoded": m["frame_count_decoded"]},
    )


def _manifest(clip: ClipDir, video: Path, info_path: Path | None, config: IngestConfig, quiet: bool) -> dict:
    """``clip.json`` of a video that decodes and an info JSON that belongs to it."""
    meta = probe(video)
    decoded = count_decodable(video, meta.frame_count, quiet=quiet)
    if decoded == 0:
        raise InputError("video is corrupt: no frame decodes", video)
    if decoded < MIN_FRAMES:  # a still image renamed .mov, a one-frame file: the video is at fault
        raise InputError(f"not a video clip: only {decoded} frame decodes ({meta.codec or 'unknown codec'}, "
                         f"{meta.width}x{meta.height})", video)
    missing = meta.frame_count - decoded
    if meta.frame_count and missing > config.max_missing_frames + config.max_missing_fraction * meta.frame_count:
        raise InputError(
            f"video is truncated or corrupt: the container lists {meta.frame_count} frames, only {decoded} decode",
            video,
        )
    warnings = []
    if meta.frame_count and missing:
        warnings.append(f"the container lists {meta.frame_count} frames, {decoded} decode")
    duration = decoded / meta.fps
    bdd_id, start_ms, start_from, end_ms = None, 0.0, None, None
    if info_path is not None:
        inf = read_info(info_path)
        check_info_matches(inf, video.stem, duration, config.max_duration_mismatch_s)
        start_ms = inf.reference_ms()
        if start_ms is None:
            raise InputError("info JSON has no startTime and no timestamped sample", info_path)
        bdd_id = inf.clip_id if inf.clip_id and BDD_ID.match(inf.clip_id) else None
        start_from, end_ms = ("startTime" if inf.start_ms is not None else "first_sample"), inf.end_ms
    clip.ensure()
    manifest = {
        "format": FORMAT,
        "version": FORMAT_VERSION,
        "clip_id": video.stem,
        "bdd_id": bdd_id,
        "video": _rel(video, clip.root),
        "video_fingerprint": file_fingerprint(video),
        "info": None if info_path is None else _rel(info_path, clip.root),
        "codec": meta.codec,
        "fps": meta.fps,
        "frame_count": decoded,
        "frame_count_container": meta.frame_count,
        "frame_count_decoded": decoded,
        "width": meta.width,
        "height": meta.height,
        "coded_width": meta.coded_width,
        "coded_height": meta.coded_height,
        "rotation": meta.rotation,
        "duration": round(duration, 6),
        "container_duration": round(meta.duration, 6),
        "start_ms": start_ms,
        "start_from": start_from,
        "end_ms": end_ms,
        "warnings": warnings,
        "status": "accepted",
        "rejection": None,
    }
    return manifest

