"""The clip folder: the one place that knows file names and provenance.

A clip folder holds one file per pipeline stage (the README's "The clip folder"; formats in ``data_spec/formats.md`` and ``data_spec/schemas/``)::

    clip.json               ingest      manifest + status (accepted / rejected + reason)
    trajectory.json         trajectory  one pose per video frame + validation report
    calibration.json        calibration K, mount yaw/pitch/roll, height, key frames
    pixelmap.png            pixelmap    ground-plane mosaic (newest frame overwrites)
    pixelmap_source.png     pixelmap    uint16: index of the frame that wrote each pixel
    pixelmap.json           pixelmap    georeference (world_from_pixelmap, resolution, size)
    elements.json           elements    vectorized pre-annotations
    annotation.json         review      the reviewed annotation (a person's work)
    review/labelme.json     review      the LabelMe document being edited
    review/pixelmap_view.*  review      the map as the review shows it (downscaled when large)
    review/history/         review      every replaced annotation.json / draft
    reports/<stage>.json    timings and counts per stage

Stage code never builds paths: it calls the typed loaders (``load_manifest``,
``load_trajectory``, ``load_calibration``, ``load_pixelmap``, ``load_elements``,
``load_annotation``), ``clip.path(name)``, ``clip.load_json(name)`` and
``clip.save_json(name, obj, record)``.  Every stage JSON carries a
``produced_by`` record (stage, bddmap version, config, input fingerprints); a
rerun skips a stage whose record matches (``is_up_to_date``), ``--force`` redoes it.
"""

from __future__ import annotations

import hashlib
import json
import os
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from .. import __version__
from .annotation import Annotation, load_annotation
from .errors import BddmapError, InputError, RejectedClip
from .geometry import PixelmapGrid, origin_from_json
from .io import png_size, read_json, write_json
from .products import Calibration, PixelmapInfo, Trajectory
from .schemas import remember_valid, validate, validate_file

FILES = {
    "clip": "clip.json",
    "trajectory": "trajectory.json",
    "calibration": "calibration.json",
    "pixelmap": "pixelmap.png",
    "pixelmap_source": "pixelmap_source.png",
    "pixelmap_meta": "pixelmap.json",
    "elements": "elements.json",
    "annotation": "annotation.json",
    "lanes": "lanes.json",
    "review_labelme": "review/labelme.json",
    "review_view": "review/pixelmap_view.png",
    "review_view_meta": "review/pixelmap_view.json",
}

#: the folder of the review's files, and of the copies of every replaced annotation / draft
REVIEW_DIR = "review"
HISTORY_DIR = "review/history"


#: stems of the files the pipeline stages write (their stale temporary files are removed); not the
#: annotation, which a review or an import writes
PIPELINE_TEMPS = frozenset(Path(v).stem for k, v in FILES.items() if k != "annotation")


def _typed(from_json, d: dict, path):
    """``from_json(d)`` of a document its schema passed; a value the schema lets through but the
    type cannot take (a null where a number belongs) is one ``InputError`` on ``path`` too."""
    try:
        return from_json(d)
    except (TypeError, ValueError, KeyError, IndexError) as e:
        raise InputError(f"not a usable {path.name}: {type(e).__name__}: {str(e)[:160]}", path) from None


def check_clip_id(clip_id: str, path, hint: str = "") -> str:
    """``clip_id`` when it can name a clip folder (one safe path component: not empty, no leading
    '.', no path separator or control character, at most 200 bytes), else an ``InputError`` on
    ``path``; ``hint`` says what to do (rename the video ...)."""
    why = None
    if not isinstance(clip_id, str) or not clip_id:
        why = "it is empty"
    elif clip_id.startswith("."):
        why = "it starts with '.'"
    elif "/" in clip_id or "\\" in clip_id or os.sep in clip_id:
        why = "it holds a path separator"
    elif any(ord(c) < 32 or ord(c) == 127 for c in clip_id):
        why = "it holds a control character"
    elif len(clip_id.encode("utf-8", "surrogateescape")) > 200:
        why = "it is longer than 200 bytes"
    if why:
        raise InputError(f"{str(clip_id)[:80]!r} cannot be a clip id: {why}{hint}", path)
    return clip_id


def file_fingerprint(path: str | os.PathLike) -> dict:
    """Cheap, content-sensitive fingerprint: size, mtime and a hash of the first and last MiB."""
    p = Path(path)
    st = p.stat()
    h = hashlib.sha256()
    with open(p, "rb") as f:
        h.update(f.read(1 << 20))
        if st.st_size > (2 << 20):
            f.seek(-(1 << 20), os.SEEK_END)
            h.update(f.read(1 << 20))
    return {"size": st.st_size, "sha256_head_tail": h.hexdigest()}


def config_hash(config: Any) -> str:
    return hashlib.sha256(json.dumps(config, sort_keys=True, default=str).encode()).hexdigest()[:16]


@dataclass
class ClipDir:
    """Accessor for one clip folder (created on demand)."""

    root: Path

    def __post_init__(self):
        self.root = Path(self.root)

    # ------------------------------------------------------------------ paths
    def path(self, name: str) -> Path:
        """Path of a named file (see ``FILES``) or of a plain relative name inside the folder."""
        rel = Path(FILES.get(name, name))
        if rel.is_absolute() or ".." in rel.parts:
            raise ValueError(f"not a name inside the clip folder: {name!r}")
        return self.root / rel

    def exists(self, name: str) -> bool:
        return self.path(name).is_file()

    def ensure(self) -> "ClipDir":
        self.root.mkdir(parents=True, exist_ok=True)
        return self

    def remove_stale_temps(self) -> int:
        """Delete temporary files a killed pipeline run left behind (``.<name>.<random>.tmp<ext>``,
        see ``bddmap.core.io.atomic_path``) of the pipeline's own files (``PIPELINE_TEMPS``) and reports;
        the final files are never touched, nor any other file, nor the temporary file of an
        annotation being saved by a review.  Call it only while no pipeline stage works on this clip."""
        n = 0
        for d, stems in ((self.root, PIPELINE_TEMPS), (self.root / "reports", None)):
            if d.is_dir():
                for p in d.glob(".*.tmp*"):
                    if p.is_file() and (stems is None or p.name.split(".")[1] in stems):
                        p.unlink(missing_ok=True)
                        n += 1
        return n

    # ------------------------------------------------------------------ json
    def load_json(self, name: str) -> Any:
        return read_json(self.path(name), what=f"{FILES.get(name, name)}")

    def save_json(self, name: str, obj: dict, record: dict | None = None, indent: int | None = 1,
                  schema: str | None = None) -> Path:
        """Write ``obj`` (a dict) atomically, with ``produced_by`` = ``record`` when given.

        ``indent=None`` writes one compact line (large per-frame arrays).  ``schema``: the
        whole document is validated against that schema first (nothing is written when it
        does not match), and this process then reads the file back without validating it
        again (``schemas.validate_file``)."""
        self.ensure()
        if record is not None:
            obj = {**obj, "produced_by": record}
        path = self.path(name)
        if schema is not None:
            validate(schema, obj, path)
        out = write_json(path, obj, indent=indent)
        if schema is not None:
            remember_valid(schema, path)
        return out

    # ------------------------------------------------------------------ provenance
    def make_record(self, stage: str, config: Any, inputs: dict[str, str | os.PathLike]) -> dict:
        """Provenance record: stage, version, config (and its hash), input fingerprints."""
        fps = {}
        for key, p in inputs.items():
            p = Path(p)
            if not p.is_file():
                raise InputError(f"input of stage {stage!r} is missing", p)
            fps[key] = file_fingerprint(p)
        return {
            "stage": stage,
            "bddmap_version": __version__,
            "config": config,
            "config_hash": config_hash(config),
            "inputs": fps,
            "created": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
        }

    def is_up_to_date(self, name: str, stage: str, config: Any, inputs: dict, outputs: tuple[str, ...] = ()) -> bool:
        """True when ``name`` exists with a record of the same stage, config and inputs,
        and every extra output file in ``outputs`` exists and still has the
        fingerprint recorded under ``produced_by.outputs`` (so a file damaged or
        replaced after a crash is rebuilt)."""
        if not self.exists(name) or any(not self.exists(o) for o in outputs):
            return False
        try:
            old = self.load_json(name).get("produced_by") or {}
            new = self.make_record(stage, config, inputs)
        except (InputError, AttributeError):
            return False
        recorded = old.get("outputs") or {}
        try:
            outputs_ok = all(file_fingerprint(self.path(o)) == recorded[o] for o in outputs if o in recorded)
        except OSError:
            return False
        return (
            old.get("stage") == stage
            and old.get("bddmap_version") == __version__
            and old.get("config_hash") == new["config_hash"]
            and old.get("inputs") == new["inputs"]
            and outputs_ok
        )

    # ------------------------------------------------------------------ reports
    def save_report(self, stage: str, report: dict) -> Path:
        return write_json(self.root / "reports" / f"{stage}.json", report)

    def load_report(self, stage: str) -> dict:
        """``reports/<stage>.json``, or ``{}`` when it is missing or unreadable (reports are informative)."""
        try:
            rep = self.load_json(f"reports/{stage}.json")
        except BddmapError:
            return {}
        return rep if isinstance(rep, dict) else {}

    # ------------------------------------------------------------------ review/
    @property
    def review_dir(self) -> Path:
        return self.root / REVIEW_DIR

    @property
    def history_dir(self) -> Path:
        """Where a replaced ``annotation.json`` (or a superseded draft) is copied first."""
        return self.root / HISTORY_DIR

    # ------------------------------------------------------------------ clip.json
    def load_manifest(self) -> dict:
        """``clip.json``, validated; ``InputError`` when missing (run ingest first) or invalid."""
        if not self.exists("clip"):
            raise InputError("no clip.json: not an ingested clip folder (run `bddmap trajectory` first)", self.root)
        m = self.load_json("clip")
        validate_file("clip", m, self.path("clip"))
        return m

    def require_accepted(self, what: str) -> None:
        """``InputError`` naming the rejection when ``clip.json`` says the clip was rejected
        (its outputs are stale or missing: ``what`` -- export, review, benchmark -- needs an
        accepted clip).  A folder without ``clip.json`` (an annotation alone) passes."""
        if not self.exists("clip"):
            return
        m = self.load_json("clip")
        if isinstance(m, dict) and m.get("status") == "rejected":
            rej = m.get("rejection") if isinstance(m.get("rejection"), dict) else {}
            msg = " ".join(str(rej.get("message") or "").split())[:200]
            raise InputError(f"clip was rejected by its {rej.get('stage', 'unknown')} stage "
                             f"({rej.get('reason', 'unknown')}{': ' + msg if msg else ''}); {what} needs an "
                             "accepted clip (fix the input and rerun build-pixelmap)", self.path("clip"))

    def source_paths(self, manifest: dict | None = None) -> tuple[Path, Path | None]:
        """(video, info) paths recorded in ``clip.json``, resolved against the clip folder (info None:
        a clip mapped without GPS)."""
        m = manifest if manifest is not None else self.load_manifest()
        return self.root / m["video"], (None if m.get("info") is None else self.root / m["info"])

    def record_rejection(self, rejection: RejectedClip) -> dict:
        """Mark the clip rejected in ``clip.json`` (stage, reason, message, details); returns
        the updated manifest.  The ingest provenance record is kept, so ingest stays up to date."""
        m = self.load_manifest()
        m["status"] = "rejected"
        m["rejection"] = {
            "stage": rejection.stage or "unknown",
            "reason": rejection.reason or "unknown",
            "message": rejection.message,
            "details": rejection.details,
        }
        self.save_json("clip", m)
        return m

    def clear_rejection(self, stage: str) -> dict:
        """Mark the clip accepted again when its rejection came from ``stage`` (that stage
        now succeeded); a rejection by another stage stays."""
        m = self.load_manifest()
        rej = m.get("rejection")
        if rej is not None and rej.get("stage") == stage:
            m["status"], m["rejection"] = "accepted", None
            self.save_json("clip", m)
        return m

    # ------------------------------------------------------------------ stage products
    def load_trajectory(self) -> Trajectory:
        """Read and validate ``trajectory.json``."""
        d = self.load_json("trajectory")
        validate_file("trajectory", d, self.path("trajectory"))
        bad = [k for k, v in d["frames"].items() if len(v) != d["frame_count"]]
        if bad:
            raise InputError(f"frames.{bad[0]} has {len(d['frames'][bad[0]])} values, not frame_count = {d['frame_count']}",
                             self.path("trajectory"))
        return _typed(Trajectory.from_json, d, self.path("trajectory"))

    def load_calibration(self) -> Calibration:
        """Read and validate ``calibration.json``."""
        d = self.load_json("calibration")
        validate_file("calibration", d, self.path("calibration"))
        return _typed(Calibration.from_json, d, self.path("calibration"))

    def load_pixelmap(self, require_image: bool = True) -> PixelmapInfo:
        """Read and check ``pixelmap.json``; with ``require_image`` also that ``pixelmap.png``
        exists and has the stated size."""
        meta_path = self.path("pixelmap_meta")
        meta = self.load_json("pixelmap_meta")
        validate("pixelmap", meta, meta_path)
        m = np.asarray(meta["world_from_pixelmap"], dtype=float)
        r = float(meta["resolution"])
        expect = np.array([[r, 0.0, m[0, 2]], [0.0, -r, m[1, 2]], [0.0, 0.0, 1.0]])
        bad = np.argwhere(~np.isclose(m, expect, rtol=1e-9, atol=1e-12))
        if len(bad):
            i, j = bad[0]
            raise InputError(
                f"$.world_from_pixelmap[{i}][{j}]: {float(m[i, j])!r} is not a north-up grid of resolution {r} "
                f"(expected {float(expect[i, j])!r})",
                meta_path,
            )
        grid = PixelmapGrid(
            x0=float(m[0, 2]), y0=float(m[1, 2]), resolution=r, width=int(meta["width"]), height=int(meta["height"])
        )
        image_path = self.path("pixelmap")
        if require_image:
            w, h = png_size(image_path)
            if (w, h) != (grid.width, grid.height):
                raise InputError(
                    f"image is {w}x{h} but {meta_path.name} says $.width x $.height = {grid.width}x{grid.height}",
                    image_path,
                )
        return PixelmapInfo(grid, str(meta["clip_id"]), origin_from_json(meta.get("geo_origin")), meta_path, image_path, meta)

    def load_elements(self) -> Annotation:
        """``elements.json``: the automatic pre-annotation."""
        return load_annotation(self.path("elements"))

    def load_annotation(self) -> Annotation:
        """``annotation.json``: the reviewed annotation (a person's work)."""
        return load_annotation(self.path("annotation"))
