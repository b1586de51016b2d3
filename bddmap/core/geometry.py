"""Coordinate frames and transforms of bddmap (the single source of truth).

Every frame is described in ``data_spec/frames.md``; this module implements
exactly those matrices.  Transforms are named ``a_from_b``: a matrix that maps
coordinates of frame ``b`` into frame ``a``.

Convention:
    geo       WGS84 latitude/longitude (degrees), ellipsoidal height (m).
    world     clip-local ENU (m): origin = first valid GPS fix, x east, y north, z up.
    ego       per frame, origin on the ground under the camera; x forward, y left, z up.
              A pose is ``world_from_ego`` = (x, y, yaw), yaw counter-clockwise from
              east (rad).  BDD ``course`` is degrees clockwise from north.
    body      the camera's mount frame: equal to ego rotated by the mount angles
              ``ego_from_body = Rz(yaw) @ Ry(pitch) @ Rx(roll)`` and translated to
              (0, 0, height).  Positive mount yaw turns the camera to the left,
              positive pitch tilts it down, positive roll lowers its right side.
    camera    OpenCV: x right, y down, z forward (optical axis).
              ``camera_from_body`` is the fixed axis permutation ``CAMERA_FROM_BODY``.
    image     pixels, u right, v down; pixel (0, 0) is the centre of the top-left
              pixel (OpenCV).  ``image_from_camera = K``.
    pixelmap  north-up raster of the world ground plane; ``world_from_pixelmap``
              maps (u, v, 1) (pixel centres) to world (x, y, 1).
    bev       ego-centric grid of NeMO: (u = column, v = row), row 0 farthest ahead,
              column 0 farthest left; ``ego_from_bev`` maps (u, v, 1) to ego (x, y, 1).

All functions accept numpy arrays; leading batch dimensions broadcast where stated.

Example:
    >>> import numpy as np
    >>> T = world_from_ego(np.array([10.0, 5.0, np.pi / 2]))
    >>> transform_points(T, np.array([[1.0, 0.0]]))   # 1 m ahead of an ego facing north
    array([[10.,  6.]])
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import pymap3d

__all__ = [
    "CAMERA_FROM_BODY",
    "BevGrid",
    "GeoOrigin",
    "origin_from_json",
    "origin_to_json",
    "PixelmapGrid",
    "camera_from_ego",
    "course_from_yaw",
    "ego_from_body",
    "image_from_camera",
    "image_from_ego_ground",
    "inverse",
    "parabola_peak_offset",
    "pose_from_matrix",
    "project_ego_points",
    "rot_x",
    "rot_y",
    "rot_z",
    "transform_points",
    "unproject_to_ground",
    "world_from_ego",
    "wrap_angle",
    "yaw_from_course",
]

#: ``camera_from_body`` rotation: camera x = -body y (right), camera y = -body z (down),
#: camera z = body x (forward).
CAMERA_FROM_BODY = np.array([[0.0, -1.0, 0.0], [0.0, 0.0, -1.0], [1.0, 0.0, 0.0]])


# --------------------------------------------------------------------------- sub-sample peaks
def parabola_peak_offset(a: float, b: float, c: float) -> float:
    """Offset in [-0.5, 0.5] of the vertex of the parabola through (-1, a), (0, b), (1, c): the sub-sample
    position of a maximum ``b`` between its neighbours ``a`` and ``c``; 0 where the parabola has no maximum."""
    den = a - 2.0 * b + c
    if not (den < 0 and math.isfinite(den) and math.isfinite(a - c)):
        return 0.0
    return float(min(0.5, max(-0.5, 0.5 * (a - c) / den)))


# --------------------------------------------------------------------------- angles
def wrap_angle(a):
    """Wrap angles (rad) to [-pi, pi).  Shape preserved."""
    return (np.asarray(a, dtype=float) + np.pi) % (2.0 * np.pi) - np.pi


def yaw_from_course(course_deg):
    """BDD ``course`` (degrees clockwise from north) -> yaw (rad, CCW from east).

    >>> float(yaw_from_course(90.0))   # heading east
    0.0
    >>> round(float(yaw_from_course(0.0)), 6)  # heading north
    1.570796
    """
    return wrap_angle(np.pi / 2.0 - np.radians(np.asarray(course_deg, dtype=float)))


def course_from_yaw(yaw):
    """Inverse of :func:`yaw_from_course`; result in [0, 360) degrees."""
    return np.degrees(np.pi / 2.0 - np.asarray(yaw, dtype=float)) % 360.0


# --------------------------------------------------------------------------- SE(2)
def world_from_ego(pose):
    """Pose(s) (..., 3) = (x, y, yaw) -> homogeneous 2-D matrices (..., 3, 3)."""
    pose = np.asarray(pose, dtype=float)
    x, y, yaw = pose[..., 0], pose[..., 1], pose[..., 2]
    c, s = np.cos(yaw), np.sin(yaw)
    out = np.zeros(pose.shape[:-1] + (3, 3))
    out[..., 0, 0], out[..., 0, 1], out[..., 0, 2] = c, -s, x
    out[..., 1, 0], out[..., 1, 1], out[..., 1, 2] = s, c, y
    out[..., 2, 2] = 1.0
    return out


def pose_from_matrix(m):
    """(..., 3, 3) SE(2) matrices -> poses (..., 3) = (x, y, yaw)."""
    m = np.asarray(m, dtype=float)
    return np.stack([m[..., 0, 2], m[..., 1, 2], np.arctan2(m[..., 1, 0], m[..., 0, 0])], axis=-1)


def inverse(m):
    """Inverse of rigid transforms (..., n, n) (SE(2) as 3x3 or SE(3) as 4x4)."""
    m = np.asarray(m, dtype=float)
    n = m.shape[-1] - 1
    r = np.swapaxes(m[..., :n, :n], -1, -2)
    t = m[..., :n, n:]
    out = np.zeros_like(m)
    out[..., :n, :n] = r
    out[..., :n, n:] = -r @ t
    out[..., n, n] = 1.0
    return out


def transform_points(m, pts):
    """Apply a homogeneous (d+1)x(d+1) transform to points (..., d).

    For a projective 3x3 acting on 2-D points the result is dehomogenised.
    """
    m = np.asarray(m, dtype=float)
    pts = np.asarray(pts, dtype=float)
    d = m.shape[-1] - 1
    h = pts @ np.swapaxes(m[..., :d, :d], -1, -2) + m[..., :d, d]
    w = pts @ m[..., d, :d] + m[..., d, d]
    if np.all(w == 1.0):
        return h
    return h / w[..., None]


# --------------------------------------------------------------------------- rotations
def rot_x(a):
    c, s = np.cos(a), np.sin(a)
    return np.array([[1.0, 0.0, 0.0], [0.0, c, -s], [0.0, s, c]])


def rot_y(a):
    c, s = np.cos(a), np.sin(a)
    return np.array([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]])


def rot_z(a):
    c, s = np.cos(a), np.sin(a)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


# --------------------------------------------------------------------------- camera
def ego_from_body(yaw: float, pitch: float, roll: float = 0.0):
    """Mount rotation (3x3): ``Rz(yaw) @ Ry(pitch) @ Rx(roll)``, angles in rad.

    Positive pitch tilts the optical axis down (body x towards -z), positive yaw
    turns it left, positive roll lowers the camera's right side.
    """
    return rot_z(yaw) @ rot_y(pitch) @ rot_x(roll)


def camera_from_ego(yaw: float, pitch: float, roll: float, height: float):
    """4x4 rigid transform ego -> OpenCV camera for a camera at (0, 0, height) in ego."""
    r = CAMERA_FROM_BODY @ ego_from_body(yaw, pitch, roll).T
    c = np.array([0.0, 0.0, float(height)])
    out = np.eye(4)
    out[:3, :3] = r
    out[:3, 3] = -r @ c
    return out


def image_from_camera(focal: float, width: int, height: int):
    """Intrinsics K (3x3): square pixels, principal point at the image centre.

    The centre in the pixel-centre convention is ((W - 1) / 2, (H - 1) / 2).
    """
    return np.array(
        [[focal, 0.0, (width - 1) / 2.0], [0.0, focal, (height - 1) / 2.0], [0.0, 0.0, 1.0]]
    )


def image_from_ego_ground(K, cam_from_ego):
    """Homography (3x3) from ego ground-plane points (x, y, 1) (z = 0) to image (u, v, 1)."""
    P = np.asarray(K) @ np.asarray(cam_from_ego)[:3, :]
    return P[:, [0, 1, 3]]


def project_ego_points(K, cam_from_ego, pts):
    """Project ego points (N, 3) to pixels.  Returns (uv (N, 2), depth (N,)).

    Points with depth <= 0 (behind the camera) get NaN pixel coordinates.
    """
    pts = np.asarray(pts, dtype=float)
    pc = pts @ np.asarray(cam_from_ego)[:3, :3].T + np.asarray(cam_from_ego)[:3, 3]
    z = pc[:, 2]
    with np.errstate(divide="ignore", invalid="ignore"):
        uvw = pc @ np.asarray(K).T
        uv = uvw[:, :2] / uvw[:, 2:3]
    uv[z <= 0] = np.nan
    return uv, z


def unproject_to_ground(K, cam_from_ego, uv):
    """Cast pixel rays (N, 2) onto the ego ground plane z = 0.

    Returns (xy (N, 2), valid (N,)); ``valid`` is False for rays that do not hit the
    ground in front of the camera (at or above the horizon).
    """
    uv = np.asarray(uv, dtype=float).reshape(-1, 2)
    Kinv = np.linalg.inv(K)
    rays_c = np.c_[uv, np.ones(len(uv))] @ Kinv.T
    ego_from_cam = inverse(cam_from_ego)
    rays_e = rays_c @ ego_from_cam[:3, :3].T
    origin = ego_from_cam[:3, 3]
    dz = rays_e[:, 2]
    valid = dz < -1e-9
    with np.errstate(divide="ignore", invalid="ignore"):
        t = -origin[2] / dz
    xy = origin[:2] + t[:, None] * rays_e[:, :2]
    xy[~valid] = np.nan
    return xy, valid


# --------------------------------------------------------------------------- grids
@dataclass(frozen=True)
class BevGrid:
    """NeMO's ego-centric grid (paper fcam: 30 m x 30 m at 0.15 m = 200 x 200).

    The grid covers ego x in [x_min, x_min + rows*res] (forward) and
    y in [-cols*res/2, +cols*res/2] (left positive).  Cell (u = column, v = row)
    has its centre at ``ego_from_bev @ (u, v, 1)``.
    """
    rows: int = 200
    cols: int = 200
    resolution: float = 0.15
    x_min: float = 0.0

    @property
    def x_max(self) -> float:
        return self.x_min + self.rows * self.resolution

    @property
    def y_max(self) -> float:
        return self.cols * self.resolution / 2.0

    def ego_from_bev(self):
        r = self.resolution
        return np.array(
            [[0.0, -r, self.x_max - r / 2.0], [-r, 0.0, self.y_max - r / 2.0], [0.0, 0.0, 1.0]]
        )

    def cell_centres_ego(self):
        """(rows, cols, 2) ego (x, y) of every cell centre."""
        v, u = np.mgrid[0 : self.rows, 0 : self.cols]
        uv = np.stack([u, v], axis=-1).astype(float)
        return transform_points(self.ego_from_bev(), uv)


@dataclass(frozen=True)
class PixelmapGrid:
    """North-up raster of the world ground plane.

    Pixel (u, v) has its centre at world (x0 + res*u, y0 - res*v): ``x0, y0`` are the
    world coordinates of the centre of pixel (0, 0) (top-left, north-west).
    """
    x0: float
    y0: float
    resolution: float
    width: int
    height: int

    def world_from_pixelmap(self):
        r = self.resolution
        return np.array([[r, 0.0, self.x0], [0.0, -r, self.y0], [0.0, 0.0, 1.0]])

    def pixelmap_from_world(self):
        return np.linalg.inv(self.world_from_pixelmap())

    @classmethod
    def covering(cls, xmin: float, ymin: float, xmax: float, ymax: float, resolution: float):
        """Smallest grid covering the world box, pixel edges snapped to multiples of res."""
        r = float(resolution)
        c0 = int(np.floor(xmin / r))
        c1 = int(np.ceil(xmax / r))
        r0 = int(np.floor(ymin / r))
        r1 = int(np.ceil(ymax / r))
        return cls(
            x0=(c0 + 0.5) * r,
            y0=(r1 - 0.5) * r,
            resolution=r,
            width=max(1, c1 - c0),
            height=max(1, r1 - r0),
        )


@dataclass(frozen=True)
class GeoOrigin:
    """Geodetic origin of a clip's world (ENU) frame.  Conversions use pymap3d."""
    latitude: float
    longitude: float
    height: float = 0.0

    def world_from_geo(self, lat, lon, h=None):
        """(lat, lon[, h]) degrees/m -> world (x east, y north, z up) arrays."""
        lat = np.asarray(lat, dtype=float)
        lon = np.asarray(lon, dtype=float)
        h = np.zeros_like(lat) + self.height if h is None else np.asarray(h, dtype=float)
        e, n, u = pymap3d.geodetic2enu(lat, lon, h, self.latitude, self.longitude, self.height)
        return np.asarray(e), np.asarray(n), np.asarray(u)

    def geo_from_world(self, x, y, z=None):
        """World ENU -> (lat, lon, h) degrees/m."""
        x = np.asarray(x, dtype=float)
        y = np.asarray(y, dtype=float)
        z = np.zeros_like(x) if z is None else np.asarray(z, dtype=float)
        lat, lon, h = pymap3d.enu2geodetic(x, y, z, self.latitude, self.longitude, self.height)
        return np.asarray(lat), np.asarray(lon), np.asarray(h)

    def to_json(self) -> dict:
        return {"latitude": self.latitude, "longitude": self.longitude, "height": self.height}

    @classmethod
    def from_json(cls, d: dict) -> "GeoOrigin":
        return cls(float(d["latitude"]), float(d["longitude"]), float(d.get("height", 0.0)))


def origin_to_json(origin: GeoOrigin | None) -> dict | None:
    """``geo_origin`` of a file: null for a clip mapped without GPS (its world frame is the first
    frame's ego frame, placed nowhere on Earth)."""
    return None if origin is None else origin.to_json()


def origin_from_json(d: dict | None) -> GeoOrigin | None:
    """The inverse of :func:`origin_to_json`."""
    return None if d is None else GeoOrigin.from_json(d)
