"""What the ``scripts/bench_*.py`` share: the machine's load average beside their figures, and
the folder of their generated clips.

Wall-clock figures and their ratios mean little when other processes share the cores;
``print_load()`` prints the 1, 5 and 15 minute load averages and the core count now and,
when the script exits, again.
"""

from __future__ import annotations

import atexit
import contextlib
import json
import os
import shutil
import tempfile
from pathlib import Path


def load_text() -> str:
    one, five, fifteen = os.getloadavg()
    return f"load average {one:.2f} / {five:.2f} / {fifteen:.2f} (1 / 5 / 15 min) on {os.cpu_count()} cores"


def print_load(name: str) -> None:
    """Print the load average now and at exit, prefixed with ``name``."""
    print(f"{name}: at start, {load_text()}", flush=True)
    atexit.register(lambda: print(f"{name}: at end, {load_text()}", flush=True))


@contextlib.contextmanager
def clip_cache(folder: Path | None, prefix: str):
    """The folder that keeps a bench's generated clips: ``folder`` (``--cache``, kept and reused),
    else a temporary folder removed on the way out."""
    if folder is not None:
        folder.mkdir(parents=True, exist_ok=True)
        yield folder
        return
    with tempfile.TemporaryDirectory(prefix=prefix) as tmp:
        yield Path(tmp)


def add_cache_and_json(ap) -> None:
    """``--cache DIR`` (the generated clips, kept between runs) and ``--json OUT`` of a synthetic-clip bench."""
    ap.add_argument("--cache", type=Path, help="folder that keeps the generated clips between runs (default: a temp folder)")
    ap.add_argument("--json", type=Path, metavar="OUT", help="also write the results here")


def rigid_fit(src, dst):
    """Rigid (R 2x2, t 2) minimising |dst - (R src + t)|^2 over the rows (N, 2) finite in both; no scale."""
    import numpy as np

    ok = np.isfinite(src).all(axis=1) & np.isfinite(dst).all(axis=1)
    s, d = src[ok], dst[ok]
    ms, md = s.mean(axis=0), d.mean(axis=0)
    U, _, Vt = np.linalg.svd((d - md).T @ (s - ms))
    R = U @ np.diag([1.0, np.sign(np.linalg.det(U @ Vt))]) @ Vt
    return R, md - R @ ms


def copy_clip(src: Path, dst: Path):
    """A copy of the clip folder ``src`` at ``dst`` (replaced) whose clip.json still names the original
    video and info: a stage can then be rerun on the copy with other settings."""
    from bddmap.core.clipdir import ClipDir

    if dst.exists():
        shutil.rmtree(dst)
    shutil.copytree(src, dst)
    m = json.loads((dst / "clip.json").read_text())
    for key in ("video", "info"):
        if m.get(key):
            m[key] = str((src / m[key]).resolve())
    (dst / "clip.json").write_text(json.dumps(m, indent=1))
    return ClipDir(dst)
