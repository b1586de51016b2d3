"""The configuration of one synthetic clip (``bddmap synth``).

Every field has a default that makes a BDD100K-like clip (40 s, 1280x720, 30 fps).
Fields set to ``None`` are drawn from the seed, so ``SynthConfig(seed=n)`` gives a
different but reproducible clip for every ``n``.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass

from ..core.config import strict_from_dict
from ..core.errors import BddmapError

SCENARIOS = ("straight", "curve", "intersection", "mixed")
ENCODERS = ("auto", "libx264", "mp4v")
FPS = 30  # BDD100K videos are 30 fps; not configurable


@dataclass(frozen=True)
class SynthConfig:
    seed: int = 0  # master seed; every random choice of the clip derives from it
    duration: float = 40.0  # clip length in seconds (BDD100K clips are 40 s)
    width: int = 1280  # frame width (px), even
    height: int = 720  # frame height (px), even
    scenario: str = "mixed"  # straight | curve | intersection | mixed
    roll_deg: float = 0.0  # camera mount roll (deg); positive lowers the camera's right side
    gps_sigma: float = 2.5  # std (m) per axis (east, north) of the GPS position error
    gps_tau: float = 30.0  # correlation time (s) of the first-order Gauss-Markov GPS error
    course_freeze: bool = True  # GPS course keeps its last value while the car is stopped
    quirk_repeat: bool = False  # a few fixes repeat the previous fix (stale position)
    quirk_dropout: bool = False  # a gap of 3-6 s without fixes
    gps_speed_bias: float = 0.0  # reported GPS speed = (1 + this) x true speed (a phone's speed bias: +-0.05)
    gps_lag: float = 0.0  # s: a fix stamped t reports the position, speed and course of t - gps_lag
    gps_freeze: bool = False  # once, for 2-5 s while moving, fixes repeat the last position (the speed stays up)
    focal_px: float | None = None  # focal length (px) at this width; None: 700 px at 1280 px width (the paper's)
    vehicles: int | None = None  # other vehicles (moving occluders); None: 0-4 from the seed
    stops: bool | None = None  # the ego stops once during the clip; None: from seed and scenario
    lane_changes: bool | None = None  # the ego changes lanes; None: from the seed (needs 2+ lanes)
    shadows: bool = True  # static shadows (trees, buildings) on the ground
    edge_lines: bool = True  # solid edge lines; False: the outer lanes end at the curb (an urban street)
    light_shoulder: bool = False  # the spine's shoulder 1.5-2.5 m wide and paved lighter than the lanes (the road still ends at the curb)
    paint_wear: float | None = None  # 0 fresh .. 0.9 worn and faded paint; None: 0-0.35 from the seed
    parked: int = 0  # parked cars along the right curb of the spine, half over it (occluding the road's edge)
    hood_frac: float | None = None  # hood height as a fraction of the frame height; None: 0-0.15
    sensor_noise: float = 2.5  # std of the per-pixel sensor noise (8-bit levels)
    encoder: str = "auto"  # auto (libx264, else OpenCV mp4v) | libx264 | mp4v
    preset: str = "veryfast"  # libx264 preset
    crf: int = 23  # libx264 constant rate factor (quality)

    def check(self) -> "SynthConfig":
        """Raise ``BddmapError`` naming the first unusable field."""
        probs = []
        if not isinstance(self.seed, int) or self.seed < 0:
            probs.append(f"seed must be a non-negative integer, got {self.seed!r}")
        if not (isinstance(self.duration, (int, float)) and math.isfinite(self.duration) and 0 < self.duration <= 3600):
            probs.append(f"duration must be in (0, 3600] s, got {self.duration!r}")
        for name in ("width", "height"):
            v = getattr(self, name)
            if not isinstance(v, int) or v < 16 or v > 8192 or v % 2:
                probs.append(f"{name} must be an even integer in [16, 8192], got {v!r}")
        if self.scenario not in SCENARIOS:
            probs.append(f"scenario must be one of {', '.join(SCENARIOS)}, got {self.scenario!r}")
        if not (math.isfinite(self.roll_deg) and abs(self.roll_deg) <= 10):
            probs.append(f"roll_deg must be within +-10 deg, got {self.roll_deg!r}")
        if not (math.isfinite(self.gps_sigma) and 0 <= self.gps_sigma <= 100):
            probs.append(f"gps_sigma must be in [0, 100] m, got {self.gps_sigma!r}")
        if not (math.isfinite(self.gps_tau) and 0 < self.gps_tau <= 3600):
            probs.append(f"gps_tau must be in (0, 3600] s, got {self.gps_tau!r}")
        if not (math.isfinite(self.gps_speed_bias) and abs(self.gps_speed_bias) <= 0.5):
            probs.append(f"gps_speed_bias must be within +-0.5, got {self.gps_speed_bias!r}")
        if not (math.isfinite(self.gps_lag) and 0 <= self.gps_lag <= 10):
            probs.append(f"gps_lag must be in [0, 10] s, got {self.gps_lag!r}")
        if self.focal_px is not None and not (math.isfinite(self.focal_px) and 0.2 * self.width <= self.focal_px <= 3 * self.width):
            probs.append(f"focal_px must be within 0.2-3 x the width, got {self.focal_px!r}")
        if self.vehicles is not None and (not isinstance(self.vehicles, int) or not 0 <= self.vehicles <= 20):
            probs.append(f"vehicles must be an integer in [0, 20], got {self.vehicles!r}")
        if self.paint_wear is not None and not (math.isfinite(self.paint_wear) and 0 <= self.paint_wear <= 0.9):
            probs.append(f"paint_wear must be in [0, 0.9], got {self.paint_wear!r}")
        if not isinstance(self.parked, int) or not 0 <= self.parked <= 10:
            probs.append(f"parked must be an integer in [0, 10], got {self.parked!r}")
        if self.hood_frac is not None and not (0 <= self.hood_frac <= 0.3):
            probs.append(f"hood_frac must be in [0, 0.3], got {self.hood_frac!r}")
        if not (math.isfinite(self.sensor_noise) and 0 <= self.sensor_noise <= 20):
            probs.append(f"sensor_noise must be in [0, 20], got {self.sensor_noise!r}")
        if self.encoder not in ENCODERS:
            probs.append(f"encoder must be one of {', '.join(ENCODERS)}, got {self.encoder!r}")
        if not (isinstance(self.crf, int) and 0 <= self.crf <= 51):
            probs.append(f"crf must be an integer in [0, 51], got {self.crf!r}")
        if probs:
            raise BddmapError("invalid synth config: " + probs[0])
        return self

    @property
    def n_frames(self) -> int:
        return max(1, int(round(self.duration * FPS)))

    @property
    def focal(self) -> float:
        """Focal length (px): ``focal_px``, else 700 px at 1280 px width, scaled with the width."""
        return float(self.focal_px) if self.focal_px is not None else 700.0 * self.width / 1280.0

    def to_json(self) -> dict:
        return dataclasses.asdict(self)

    @classmethod
    def from_json(cls, d: dict) -> "SynthConfig":
        """Build from a dict; unknown keys are refused (not silently ignored)."""
        return strict_from_dict(cls, d, "synth config").check()
