"""The clip folder: the one place that knows file names and provenance.

A clip folder holds one file per pipeline stage (``data_spec/clip_folder.md``)::

    clip.json               ingest      manifest + status (accepted / rejected + reason)
    trajectory.json         trajectory  one pose per video frame + validation report
    calibration.json        calibration K, mount yaw/pitch/roll, height, key frames
    pixelmap.png            pixelmap    ground-plane mosaic (newest frame overwrites)
    pixelmap_source.png     pixelmap    uint16: index of the frame that wrote each pixel
    pixelmap.json           pixelmap    georeference (world_from_pixelmap, resolution, size)
    elements.json           elements    vectorized pre-annotations
    annotation.json         review      the reviewed annotation (a person's work)
    reports/<stage>.json    timings and counts per stage

Stage code never builds paths: it calls ``clip.path(name)``, ``clip.load_json(name)``
and ``clip.save_json(name, obj, record)``.  Every stage JSON carries a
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

from . import __version__
from .errors import InputError
from .io import read_json, write_json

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
}


#: stems of the files the pipeline stages write (their stale temporary files are removed); not the
#: annotation, which a review or an import writes
PIPELINE_TEMPS = frozenset(Path(v).stem for k, v in FILES.items() if k != "annotation")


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
        """Path of a named file (see ``FILES``) or of a plain relative name."""
        return self.root / FILES.get(name, name)

    def exists(self, name: str) -> bool:
        return self.path(name).is_file()

    def ensure(self) -> "ClipDir":
        self.root.mkdir(parents=True, exist_ok=True)
        return self

    def remove_stale_temps(self) -> int:
        """Delete temporary files a killed pipeline run left behind (``.<name>.<random>.tmp<ext>``,
        see ``bddmap.io.atomic_path``) of the pipeline's own files (``PIPELINE_TEMPS``) and reports;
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
            from .schemas import remember_valid, validate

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
