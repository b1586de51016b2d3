"""The calibration stage's settings (``CalibrationConfig``), shared by its steps.

What each field decides is told in :mod:`bddmap.calibration.stage` (the method) and
``data_spec/rejections.md`` (the limits that reject a clip).
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, field

from ..core.errors import InputError
from .lane_detector import DetectorConfig
from .motion_height import MotionHeightConfig
from .odometry import OdometryConfig

__all__ = ["CalibrationConfig"]


@dataclass(frozen=True)
class CalibrationConfig:
    focal: float | None = None  # focal length (px); None: 700 * width / 1280
    focal_auto: bool = False  # --focal auto: the focal length from the lane's width and the GPS speed (stage step 10)
    focal_range: tuple = (400.0, 1400.0)  # ... within this range (px at 1280 width)
    focal_rounds: int = 3  # ... re-estimated at most this often (it moves the pitch a little)
    lane_width: float = 3.6  # lane-width prior (m) that fixes the camera height
    height: float | None = None  # camera height (m) given by the user (then lane_width is not used)
    motion: MotionHeightConfig = field(default_factory=MotionHeightConfig)  # camera height from motion (step 7)
    scale_check: OdometryConfig = field(default_factory=OdometryConfig)  # GPS against visual ground speed (step 9)
    height_from_scale_check: bool = True  # ... whose ratio then gives the height where the motion gave none (if it agrees)
    strict: bool = False  # [scale_disagreement] reject a clip whose scale check disagrees (else a warning)
    # candidates
    min_speed_mps: float = 3.0  # the car moves (trajectory speed)
    max_yaw_rate_deg_s: float = 2.5  # ... on a straight path: |net heading change| / time over the window
    yaw_rate_window_s: float = 1.0  # +- this many seconds (the GPS heading is noisy: see _window_yaw_rate)
    candidate_step: int = 4  # frames at least between candidates (x264's default GOP has a P-frame every 4)
    decode_budget: float = 0.08  # at most this fraction of the clip's frames is decoded (B-frames are skipped)
    max_candidates: int = 16  # at most this many candidates are examined, spread over the GOPs
    candidates_retry: float = 3.0  # too few key frames: once more with this x max_candidates and decode_budget (1: off)
    max_key_frames: int = 40  # with a lanes file (nothing to decode): stop after this many line pairs
    min_key_frames: int = 5  # fewer: the clip is rejected (no_key_frames)
    # key frames
    min_line_confidence: float = 0.3  # both ego lines at least this confident
    max_sagitta_px: float = 3.0  # a line's largest deviation from a straight fit (px at 1280 width)
    heading_correction: bool = True  # remove the car's heading in its lane (lateral drift) from the yaw
    heading_window_s: float = 1.5  # ... fitted over key frames within +- this many seconds
    heading_min_span_m: float = 8.0  # ... covering at least this distance (shorter: too noisy)
    max_width_deviation: float = 0.15  # a pair's lane width (image estimate) this far off the median: not the ego lane
    max_lateral_rate: float = 0.12  # lane widths per second the car may drift in its lane
    lateral_window_s: float = 1.5  # neighbouring candidates within +- this many seconds
    # combination and plausibility
    mad_k: float = 3.0  # outliers: farther than mad_k robust sigmas from the median
    mad_floor_deg: float = 0.1  # robust sigma used at least (deg)
    max_spread_deg: float = 1.0  # inlier spread (1.4826 MAD) above this: calibration_disagreement
    min_inlier_fraction: float = 0.6  # fewer inliers among the key frames: calibration_disagreement
    max_abs_yaw_deg: float = 15.0  # implausible_extrinsic beyond these
    max_abs_pitch_deg: float = 15.0
    min_height: float = 0.8  # m
    max_height: float = 2.5  # m
    detector: DetectorConfig = field(default_factory=DetectorConfig)

    def to_json(self) -> dict:
        d = asdict(self)
        if not self.focal_auto:  # the record of a calibration without --focal auto as it always was
            for k in ("focal_auto", "focal_range", "focal_rounds"):
                d.pop(k)
        return d

    def check(self) -> "CalibrationConfig":
        if self.focal is not None and not self.focal > 0:
            raise InputError(f"focal length must be positive, got {self.focal}")
        if self.focal_auto and self.focal is not None:
            raise InputError("--focal is a number or auto, not both")
        if not self.lane_width > 0:
            raise InputError(f"lane width must be positive, got {self.lane_width}")
        if self.height is not None and not self.height > 0:
            raise InputError(f"camera height must be positive, got {self.height}")
        if not self.candidates_retry >= 1:
            raise InputError(f"candidates_retry must be at least 1 (1: no second look), got {self.candidates_retry}")
        return self
