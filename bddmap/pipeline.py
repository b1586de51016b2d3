"""One clip through the whole pipeline: ingest -> trajectory -> calibration -> pixelmap -> elements
(without GPS: ingest -> calibration -> trajectory from the camera -> pixelmap -> elements).

Used by ``bddmap build-pixelmap`` (one clip) and ``bddmap build-dataset`` (many).
Each stage skips itself when its output is up to date; ``force`` redoes them.
A rejection is a result (recorded in ``clip.json``), not an exception.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from pathlib import Path

from .calibration import stage as calibration
from .calibration.config import CalibrationConfig
from .core.clipdir import ClipDir
from .core.errors import RejectedClip
from .elements import stage as elements
from .ingest.stage import ingest
from .pixelmap import stage as pixelmap
from .pixelmap.ipm import PixelmapConfig
from .trajectory import stage as trajectory
from .trajectory.config import TrajectoryConfig


@dataclass(frozen=True)
class PipelineConfig:
    trajectory: TrajectoryConfig = TrajectoryConfig()
    calibration: CalibrationConfig = CalibrationConfig()
    pixelmap: PixelmapConfig = PixelmapConfig()
    lanes_path: Path | None = None  # per-frame lane lines from another detector (data_spec/lanes.md)
    no_gps: bool = False  # the video alone: no info JSON read, the trajectory from the camera


@dataclass
class ClipResult:
    clip: ClipDir
    status: str  # "accepted" | "rejected"
    reason: str | None = None
    message: str | None = None
    seconds: float = 0.0
    stages: dict = field(default_factory=dict)  # stage -> "done" | "skipped"
    pixelmap: dict | None = None


def process_clip(video, info=None, clip_dir=None, config: PipelineConfig = PipelineConfig(),
                 force: bool = False, quiet: bool = True) -> ClipResult:
    """Run every stage on one clip; returns its status (InputError propagates).  ``config.no_gps``:
    the video alone (the calibration first, then the trajectory from the camera)."""
    t0 = time.perf_counter()
    no_gps = config.no_gps
    ing = ingest(video, info=info, clip_dir=clip_dir, force=force, quiet=quiet, no_gps=no_gps)
    clip = ing.clip
    clip.remove_stale_temps()  # what a killed earlier run may have left (never a final file)
    res = ClipResult(clip, "accepted")
    res.stages["ingest"] = "skipped" if ing.skipped else "done"
    try:
        stages = {"trajectory": lambda: trajectory.run_stage(clip, config.trajectory, force=force, quiet=quiet),
                  "calibration": lambda: calibration.run_stage(clip, config.calibration, lanes_path=config.lanes_path,
                                                               force=force, quiet=quiet)}
        for name in (("calibration", "trajectory") if no_gps else ("trajectory", "calibration")):
            res.stages[name] = "skipped" if stages[name]().skipped else "done"
        # when the pixel map is rebuilt, the elements stage takes its frames from the same
        # decoding pass (the video is decoded once for both)
        shared = None
        if force or not pixelmap.is_up_to_date(clip, config.pixelmap):
            shared = elements.SharedEvidence()
        r = pixelmap.run_stage(clip, config.pixelmap, force=force, quiet=quiet, frame_consumer=shared)
        res.stages["pixelmap"] = "skipped" if r.skipped else "done"
        res.pixelmap = r.meta
        r = elements.run_stage(clip, force=force or shared is not None, quiet=quiet, evidence=shared)
        res.stages["elements"] = "skipped" if r.skipped else "done"
    except RejectedClip as rej:
        res.status, res.reason, res.message = "rejected", rej.reason, rej.message
    res.seconds = time.perf_counter() - t0
    return res
