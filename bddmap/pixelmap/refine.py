"""Pose refinement for the pixel map (``bddmap build-pixelmap --refine``): ground-plane
registration between frames, fused with the GPS trajectory by sparse least squares.

Why: the smoothed 1 Hz phone GPS trajectory (bddmap/trajectory/stage.py) has an error of a
few metres that is *low-frequency*; what blurs and bends the pixel map is its
*relative* error over 0.3-3 s (the same road seen by two frames lands at two places)
and its along-track scale.  The road itself measures that relative error: a frame's
ground patch (IPM, data_spec/frames.md) and the patch of a frame ``k`` frames earlier
overlap, and their residual shift at the overlap is the difference of the two frames'
pose errors there.

Method (data_spec/refine.md):

1. **BEV patches** (pass 1, streaming): every ``step``-th frame is warped once into its
   own ego ground grid (``ego_from_bev``: ego x in [x_min, x_max] forward, y in
   [-y_max, y_max] left, ``resolution`` m per cell), band-passed (difference of
   Gaussians, so paint edges and asphalt grain dominate over exposure and shading) and
   kept in a ring buffer spanning the longest lag; memory is bounded by the lag.
2. **Pairwise registration**: frame i against each earlier frame j = i - lag: patch i
   is carried into frame j's grid with the current poses (``bev_j_from_bev_i``), both
   are multiplied by their feathered common footprint and phase-correlated inside
   +-``max_shift_m``.  The sub-pixel peak gives the shift ``s`` of frame i's content
   relative to frame j's (metres, world axes), the peak-to-sidelobe ratio its
   confidence, and the spread of the peak a 2x2 covariance (a ridge, e.g. only solid
   lines, makes the along-line component weak instead of wrong).  ECC (Euclidean)
   started there adds the relative rotation ``yaw``.
3. **Fusion** (``fuse``): per-frame corrections ``c_i = (dx, dy, dyaw)`` (world) and three
   global calibration terms (kappa, delta, beta) minimise
   ``sum_pairs |L_ij^T (dt_i - dt_j + dyaw_i J(m - t_i) - dyaw_j J(m - t_j) + s_ij
   - kappa d_ij - delta J(d_ij))|^2 + ((dyaw_i - dyaw_j + yaw_ij - beta dpsi_ij) / sigma_yaw)^2``
   (m = overlap centre, d_ij = t_i - t_j, J = rotation by +90 deg, L_ij the Cholesky
   factor of the pair's information) ``+ |c_i / sigma_prior|^2`` (GPS)
   ``+ |(dt_{i+L} - dt_i) / sigma_rel_prior|^2`` (GPS displacement over L frames)
   ``+ |(c_{i-1} - 2 c_i + c_{i+1}) / sigma_smooth|^2``; solved exactly
   (``scipy.sparse.linalg.spsolve`` on the normal equations) and re-weighted (Huber)
   to drop bad matches (moving vehicles, repeated patterns).  Frames between
   registered ones are carried by the smoothness term.
4. The pixel map is then built with ``poses + c`` (bddmap.pixelmap.stage.run_stage).

Steps 1-2 (and :class:`RefineConfig`) live in :mod:`bddmap.pixelmap.registration`; this module
fuses (step 3) and drives the whole (``refine_poses``, ``refine_clip_poses``).

Qt-free; numpy, scipy, OpenCV only.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from typing import Callable, Iterable

import numpy as np
from scipy.sparse import coo_matrix
from scipy.sparse.linalg import spsolve

from ..core.video import VideoReader
from .registration import PairMeasurement, RefineConfig, register_frames


# --------------------------------------------------------------------------- fusion
def _wrap(a):
    return (a + np.pi) % (2 * np.pi) - np.pi


def _J(v: np.ndarray) -> np.ndarray:
    """Rotate (..., 2) by +90 deg: d(R(yaw) p)/dyaw = J(R p)."""
    return np.stack([-v[..., 1], v[..., 0]], axis=-1)


class _Equations:
    """A sparse linear system ``A x = b``, one equation (row of A, entry of b) at a time."""

    def __init__(self, rows=(), cols=(), vals=(), rhs=()):
        self.rows, self.cols, self.vals, self.rhs = list(rows), list(cols), list(vals), list(rhs)

    def add(self, terms, b) -> None:
        """One equation: ``sum(v * x[c] for c, v in terms) = b``."""
        r = len(self.rhs)
        for c, v in terms:
            self.rows.append(r)
            self.cols.append(c)
            self.vals.append(v)
        self.rhs.append(b)

    def copy(self) -> "_Equations":
        return _Equations(self.rows, self.cols, self.vals, self.rhs)

    def least_squares(self, n_unknowns: int) -> np.ndarray:
        """The exact least-squares solution (normal equations: banded smoothness + sparse
        pair blocks, small (3 N); ``spsolve``)."""
        A = coo_matrix((self.vals, (self.rows, self.cols)), shape=(len(self.rhs), n_unknowns)).tocsc()
        return spsolve((A.T @ A).tocsc(), A.T @ np.asarray(self.rhs))


def _prior_equations(idx: np.ndarray, n_cal: int, cfg: RefineConfig) -> _Equations:
    """The fixed part: GPS prior, smoothness, GPS displacement over ``rel_prior_lag`` frames
    and the priors of the global calibration terms (unknowns: 3 per posed frame, then ``n_cal``)."""
    n = len(idx)
    eqs = _Equations()
    sp = (cfg.sigma_prior_m, cfg.sigma_prior_m, np.radians(cfg.sigma_prior_yaw_deg))
    ss = (cfg.sigma_smooth_m, cfg.sigma_smooth_m, np.radians(cfg.sigma_smooth_yaw_deg))
    for k in range(n):
        for d in range(3):
            eqs.add([(3 * k + d, 1.0 / sp[d])], 0.0)
    for k in range(1, n - 1):
        for d in range(3):
            w = 1.0 / ss[d]
            eqs.add([(3 * (k - 1) + d, w), (3 * k + d, -2 * w), (3 * (k + 1) + d, w)], 0.0)
    # the GPS trajectory's relative displacement over rel_prior_lag frames is good to ~sigma_rel_prior_m
    Lr = int(cfg.rel_prior_lag)
    if Lr > 0 and cfg.sigma_rel_prior_m > 0:
        w = 1.0 / cfg.sigma_rel_prior_m
        for k in range(n - Lr):
            if idx[k + Lr] - idx[k] == Lr:
                for d in range(2):
                    eqs.add([(3 * (k + Lr) + d, w), (3 * k + d, -w)], 0.0)
    if n_cal:  # global (kappa, delta, beta): IPM scale, mount-yaw and turn-scale error of the calibration
        eqs.add([(3 * n, 1.0 / cfg.sigma_calib_scale)], 0.0)
        eqs.add([(3 * n + 1, 1.0 / np.radians(cfg.sigma_calib_yaw_deg))], 0.0)
        eqs.add([(3 * n + 2, 1.0 / cfg.sigma_calib_scale)], 0.0)
    return eqs


def _pair_whitening(P, cfg: RefineConfig):
    """Per pair: ``L^T`` with ``L L^T = inv(cov)`` of its shift, and the weight of its yaw
    (weak peaks count less)."""
    Ls, Ly = [], []
    for p, _, _ in P:
        cov = p.cov_world + np.eye(2) * cfg.sigma_match_m**2
        cov = cov * max(1.0, 15.0 / max(p.psr, 1e-6))  # weak peaks count less
        Ls.append(np.linalg.cholesky(np.linalg.inv(cov)).T)
        Ly.append(1.0 / (np.radians(cfg.sigma_match_yaw_deg) * np.sqrt(max(1.0, 15.0 / max(p.psr, 1e-6)))))
    return Ls, Ly


def _add_pair_equations(eqs: _Equations, P, Ls, Ly, robust, poses: np.ndarray, n: int, n_cal: int,
                        cfg: RefineConfig) -> None:
    """The equations of the pair measurements, whitened and weighted by ``robust``."""
    for (p, ci, cj), L, ly, rw in zip(P, Ls, Ly, robust):
        ai = _J(p.centre_world - poses[p.i, :2])
        aj = _J(p.centre_world - poses[p.j, :2])
        Lw = L * np.sqrt(rw)
        dd = poses[p.i, :2] - poses[p.j, :2]
        for e in range(2):
            # residual r = dt_i - dt_j + dyaw_i a_i - dyaw_j a_j + s ;  Lw @ r = 0
            terms = []
            for d in range(2):
                terms += [(3 * ci + d, Lw[e, d]), (3 * cj + d, -Lw[e, d])]
            terms += [(3 * ci + 2, float(Lw[e] @ ai)), (3 * cj + 2, -float(Lw[e] @ aj))]
            if cfg.calibration_terms:  # - kappa d - delta J(d)
                terms += [(3 * n, -float(Lw[e] @ dd)), (3 * n + 1, -float(Lw[e] @ _J(dd)))]
            eqs.add(terms, -float(Lw[e] @ p.shift_world))
        if p.yaw is not None:  # dyaw_i - dyaw_j + yaw - beta dpsi = 0
            wy = np.sqrt(rw) * ly
            terms = [(3 * ci + 2, wy), (3 * cj + 2, -wy)]
            if n_cal:
                terms.append((3 * n + 2, -wy * _wrap(poses[p.i, 2] - poses[p.j, 2])))
            eqs.add(terms, -wy * p.yaw)


def _huber_weights(x: np.ndarray, P, Ls, Ly, poses: np.ndarray, n: int, n_cal: int, cfg: RefineConfig) -> np.ndarray:
    """Huber re-weighting on the whitened residual of each pair at the solution ``x``."""
    robust = np.ones(len(P))
    c = x[: 3 * n].reshape(n, 3)
    kappa, delta, beta = (x[3 * n], x[3 * n + 1], x[3 * n + 2]) if n_cal else (0.0, 0.0, 0.0)
    for k, ((p, ci, cj), L) in enumerate(zip(P, Ls)):
        r = (c[ci, :2] - c[cj, :2] + c[ci, 2] * _J(p.centre_world - poses[p.i, :2])
             - c[cj, 2] * _J(p.centre_world - poses[p.j, :2]) + p.shift_world)
        dd = poses[p.i, :2] - poses[p.j, :2]
        r = r - kappa * dd - delta * _J(dd)
        e = float(np.linalg.norm(L @ r))
        if p.yaw is not None:
            e = max(e, abs(c[ci, 2] - c[cj, 2] + p.yaw - beta * _wrap(poses[p.i, 2] - poses[p.j, 2])) * Ly[k])
        robust[k] = 1.0 if e <= cfg.huber else cfg.huber / e
    return robust


def fuse(poses: np.ndarray, pairs: list[PairMeasurement], cfg: RefineConfig = RefineConfig()):
    """Per-frame corrections (N, 3) = (dx, dy, dyaw) in world, by re-weighted sparse least squares.

    ``poses`` (N, 3) world_from_ego (rows with NaN get no correction).  Returns
    ``(corrections (N, 3), info dict)``; refined poses = ``poses + corrections``.
    """
    N = len(poses)
    ok = np.all(np.isfinite(poses), axis=1)
    idx = np.nonzero(ok)[0]
    col = -np.ones(N, int)
    col[idx] = np.arange(len(idx))
    n = len(idx)
    if n == 0 or not pairs:
        return np.zeros((N, 3)), {"pairs": len(pairs), "used": 0}
    n_cal = 3 if cfg.calibration_terms else 0
    fixed = _prior_equations(idx, n_cal, cfg)
    P = [(p, col[p.i], col[p.j]) for p in pairs if col[p.i] >= 0 and col[p.j] >= 0]
    Ls, Ly = _pair_whitening(P, cfg)
    robust = np.ones(len(P))
    x = np.zeros(3 * n + n_cal)
    for _ in range(max(1, cfg.iterations)):
        eqs = fixed.copy()
        _add_pair_equations(eqs, P, Ls, Ly, robust, poses, n, n_cal, cfg)
        x = eqs.least_squares(3 * n + n_cal)
        robust = _huber_weights(x, P, Ls, Ly, poses, n, n_cal, cfg)
    corr = np.zeros((N, 3))
    corr[idx] = x[: 3 * n].reshape(n, 3)
    inliers = int(np.sum(robust >= 0.999))
    info = {"pairs": len(pairs), "used": len(P), "inliers": inliers}
    if n_cal:
        info["calibration_residual"] = {"scale": float(x[3 * n]), "mount_yaw_deg": float(np.degrees(x[3 * n + 1])),
                                        "turn_scale": float(x[3 * n + 2])}
    return corr, info


@dataclass
class RefineResult:
    """``poses`` (N, 3) refined world_from_ego; ``corrections`` (N, 3) = refined - input;
    ``pairs`` the registrations; ``report`` a JSON summary."""

    poses: np.ndarray
    corrections: np.ndarray
    pairs: list = field(default_factory=list)
    report: dict = field(default_factory=dict)

    def rounded_poses(self) -> np.ndarray:
        """The poses as ``to_json`` keeps them (x, y to 0.1 mm, yaw to 1e-6 rad)."""
        return np.c_[np.round(self.poses[:, :2], 4), np.round(self.poses[:, 2], 6)]

    def to_json(self) -> dict:
        """``refined_poses`` of pixelmap.json: per-frame ``x``, ``y`` (m), ``yaw`` (rad) as
        used for the map (null where the trajectory has no pose) and the ``report``."""
        P = self.rounded_poses()

        def col(v):
            return [float(a) if np.isfinite(a) else None for a in v]

        return {"frame_count": int(len(P)), "x": col(P[:, 0]), "y": col(P[:, 1]), "yaw": col(P[:, 2]),
                "report": self.report}


def refine_poses(frames: Iterable[tuple[int, np.ndarray]], poses: np.ndarray, K, cam_from_ego, hood_rows: int,
                 cfg: RefineConfig = RefineConfig(), on_frame: Callable[[int], None] | None = None) -> RefineResult:
    """Register the frames (``register_frames``) and fuse with the GPS poses (``fuse``).

    ``frames`` (index, BGR) in increasing index (only every ``cfg.step``-th is used);
    ``poses`` (N, 3) world_from_ego from the trajectory; K (3, 3), cam_from_ego (4, 4)
    per data_spec/frames.md; ``hood_rows`` bottom rows never used.
    """
    t0 = time.perf_counter()
    poses = np.asarray(poses, float)
    pairs = register_frames(frames, poses, K, cam_from_ego, hood_rows, cfg, on_frame)
    t1 = time.perf_counter()
    corr, info = fuse(poses, pairs, cfg)
    out = poses + corr
    out[:, 2] = (out[:, 2] + np.pi) % (2 * np.pi) - np.pi
    ok = np.all(np.isfinite(corr), axis=1)
    mag = np.linalg.norm(corr[ok, :2], axis=1) if ok.any() else np.zeros(1)
    report = {
        "method": "bev phase correlation between frames + sparse least squares (bddmap/pixelmap/refine.py)",
        "config": cfg.to_json(),
        **info,
        "psr_median": float(np.median([p.psr for p in pairs])) if pairs else None,
        "correction_m": {"rms": float(np.sqrt(np.mean(mag**2))), "max": float(mag.max())},
        "correction_yaw_deg": {"rms": float(np.degrees(np.sqrt(np.mean(corr[ok, 2] ** 2)))) if ok.any() else 0.0},
        "seconds": {"register": round(t1 - t0, 3), "fuse": round(time.perf_counter() - t1, 3)},
    }
    return RefineResult(poses=out, corrections=corr, pairs=pairs, report=report)


def refine_clip_poses(video, frame_count: int, poses: np.ndarray, K, cam_from_ego, hood_rows: int,
                      cfg: RefineConfig = RefineConfig()) -> RefineResult:
    """``refine_poses`` on a clip's video (decodes frames 0..frame_count-1 once)."""
    with VideoReader(video, frame_count=frame_count) as v:
        return refine_poses(v.iter_frames(0, frame_count, cfg.step), poses, K, cam_from_ego, hood_rows, cfg)
