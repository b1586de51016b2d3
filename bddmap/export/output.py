"""Export outputs as data first, written later: every file atomic, nothing overwritten unasked.

An exporter returns a list of :class:`Output` (a relative path and its content);
:func:`write_outputs` checks that none exists (unless ``overwrite``), then writes
each through a temporary file and ``os.replace`` (``bddmap.core.io``), so a crash or an
error never leaves a half-written file.
"""

from __future__ import annotations

import contextlib
import os
import shutil
import tempfile
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Iterable

import numpy as np

from ..core.annotation import CLASSES, Annotation
from ..core.clipdir import check_clip_id
from ..core.errors import InputError
from ..core.geometry import origin_to_json
from ..core.io import atomic_path, write_image, write_json

KINDS = ("json", "npz", "png", "copy")


@dataclass(frozen=True)
class Output:
    """One file of an export: ``relpath`` under the clip's output folder.

    ``kind``: ``json`` (a JSON-able object), ``npz`` (a dict of arrays, compressed),
    ``png`` (an image array for OpenCV) or ``copy`` (the path of a file to copy).
    """

    relpath: str
    kind: str
    data: Any


def check_free(paths: Iterable[Path], overwrite: bool) -> None:
    """Refuse (one clear error) when an output exists and ``overwrite`` is not set."""
    if overwrite:
        return
    existing = [p for p in paths if p.exists()]
    if existing:
        more = f" (and {len(existing) - 1} more)" if len(existing) > 1 else ""
        raise InputError(f"output exists{more}; use --overwrite to replace it", existing[0])


def _write_npz(path: Path, arrays: dict) -> None:
    with atomic_path(path) as tmp:
        with open(tmp, "wb") as f:
            np.savez_compressed(f, **arrays)


def _copy(path: Path, src: Path) -> None:
    with atomic_path(path) as tmp:
        shutil.copyfile(src, tmp)


def _write_one(o: Output, path: Path) -> None:
    if o.kind == "json":
        write_json(path, o.data)
    elif o.kind == "npz":
        _write_npz(path, o.data)
    elif o.kind == "png":
        write_image(path, o.data)
    elif o.kind == "copy":
        _copy(path, Path(o.data))
    else:  # pragma: no cover - programming error
        raise ValueError(f"unknown output kind {o.kind!r}")


def write_outputs(root: Path, outputs: list[Output], overwrite: bool = False) -> list[Path]:
    """Write ``outputs`` under ``root`` as a whole; returns the written paths.

    Every file is first written into a temporary folder inside ``root`` and only when all
    of them are there moved into place, so a full disk or any other failure leaves no part
    of a multi-file output (LabelMe's JSON without its image) that would block the rerun."""
    root = Path(root)
    targets = [root / o.relpath for o in outputs]
    check_free(targets, overwrite)
    created = not root.exists()
    try:
        root.mkdir(parents=True, exist_ok=True)
        staging = Path(tempfile.mkdtemp(prefix=".export.", suffix=".tmp", dir=root))
    except OSError as e:
        raise InputError(f"cannot write here: {e.strerror or e}", root) from None
    done = False
    try:
        for o, path in zip(outputs, targets):
            try:
                _write_one(o, staging / o.relpath)
            except InputError as e:  # named by its final path, not the staging one
                raise InputError(e.message, path) from None
        for o, path in zip(outputs, targets):
            try:
                path.parent.mkdir(parents=True, exist_ok=True)
                os.replace(staging / o.relpath, path)
            except OSError as e:
                raise InputError(f"cannot write: {e.strerror or e}", path) from None
        done = True
    finally:
        shutil.rmtree(staging, ignore_errors=True)
        if created and not done:
            with contextlib.suppress(OSError):
                root.rmdir()  # only when empty: the folder this call made
    return targets


def safe_folder_name(clip_id: str, path) -> str:
    """A clip id used as an output folder name must not climb out of ``--out``."""
    try:
        return check_clip_id(clip_id, path)
    except InputError:
        raise InputError(f"$.clip_id: {str(clip_id)[:80]!r} cannot be used as an output folder name", path) from None


def annotation_record(fmt: str, version: int, ann: Annotation) -> dict:
    """The ``bddmap`` record of an exported file: its format and version, and the annotation's
    clip, world frame, source and class names."""
    return {
        "format": fmt,
        "version": version,
        "clip_id": ann.clip_id,
        "geo_origin": origin_to_json(ann.geo_origin),
        "source": ann.source,
        "classes": list(CLASSES),
    }
