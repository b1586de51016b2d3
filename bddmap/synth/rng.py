"""Deterministic randomness for the synthetic clip.

Two kinds:

* ``stream(seed, name)``: an independent ``numpy.random.Generator`` per part of the
  generator (world, drive, camera, gps, ...), so changing one part does not shift
  the random numbers of the others.  No global RNG is used anywhere.
* ``value_noise``: smooth noise that is a pure function of *world* coordinates
  (hashed integer lattice, bicubic interpolation).  Texture tiles rendered
  separately therefore join without seams and do not depend on render order.
"""

from __future__ import annotations

import zlib

import cv2
import numpy as np

_M1 = np.uint64(0x9E3779B97F4A7C15)
_M2 = np.uint64(0xC2B2AE3D27D4EB4F)
_M3 = np.uint64(0xBF58476D1CE4E5B9)
_M4 = np.uint64(0x94D049BB133111EB)


def stream(seed: int, name: str) -> np.random.Generator:
    """Independent generator for part ``name`` of the clip with master ``seed``."""
    return np.random.default_rng(np.random.SeedSequence([int(seed), zlib.crc32(name.encode())]))


def key(seed: int, name: str) -> int:
    """A 63-bit integer key for the hash noise of layer ``name``."""
    ss = np.random.SeedSequence([int(seed), zlib.crc32(name.encode()), 7])
    return int(ss.generate_state(1, dtype=np.uint64)[0] >> np.uint64(1))


def hash_unit(k: int, i, j) -> np.ndarray:
    """Uniform [0, 1) float32 per integer pair (i, j) (arrays broadcast), keyed by ``k``."""
    i = np.atleast_1d(np.asarray(i, dtype=np.int64)).view(np.uint64)
    j = np.atleast_1d(np.asarray(j, dtype=np.int64)).view(np.uint64)
    with np.errstate(over="ignore"):  # wrap-around multiplication is the hash
        h = (i * _M1) ^ (j * _M2) ^ np.uint64(k)
        h ^= h >> np.uint64(30)
        h *= _M3
        h ^= h >> np.uint64(27)
        h *= _M4
        h ^= h >> np.uint64(31)
    return ((h >> np.uint64(40)).astype(np.float32)) * np.float32(1.0 / (1 << 24))


def value_noise(k: int, world_from_texel: np.ndarray, shape: tuple[int, int], scale: float) -> np.ndarray:
    """Smooth noise in [-1, 1] (float32, ``shape``) sampled at texel centres.

    ``world_from_texel`` (3x3 affine) maps texel (u, v) to world (x, y); the noise
    lattice has spacing ``scale`` metres in the world, so the value at a world point
    is the same whichever tile or level samples it.
    """
    h, w = shape
    A = np.asarray(world_from_texel, dtype=float)
    corners = np.array([[0, 0, 1], [w - 1, 0, 1], [0, h - 1, 1], [w - 1, h - 1, 1]], float) @ A.T
    gx = corners[:, 0] / scale
    gy = corners[:, 1] / scale
    i0, i1 = int(np.floor(gx.min())) - 2, int(np.ceil(gx.max())) + 3
    j0, j1 = int(np.floor(gy.min())) - 2, int(np.ceil(gy.max())) + 3
    ii, jj = np.meshgrid(np.arange(i0, i1), np.arange(j0, j1))
    lattice = hash_unit(k, ii, jj) * 2.0 - 1.0  # (rows = j, cols = i)
    # texel (u, v) -> lattice (col, row) = (x / scale - i0, y / scale - j0)
    L = np.diag([1.0 / scale, 1.0 / scale, 1.0]) @ A
    L[0, 2] -= i0
    L[1, 2] -= j0
    return cv2.warpAffine(
        lattice, L[:2], (w, h), flags=cv2.INTER_CUBIC | cv2.WARP_INVERSE_MAP, borderMode=cv2.BORDER_REPLICATE
    )


def fbm(k: int, world_from_texel: np.ndarray, shape: tuple[int, int], scales, weights) -> np.ndarray:
    """Sum of ``value_noise`` octaves (one key per octave), roughly in [-1, 1].

    Octaves finer than two texels are left out (they would only alias); the
    normalisation keeps them counted, so coarse levels show their average (0).
    """
    out = np.zeros(shape, np.float32)
    total = float(sum(weights))
    texel = float(np.hypot(world_from_texel[0, 0], world_from_texel[1, 0]))
    for n, (s, wgt) in enumerate(zip(scales, weights)):
        if s < 2.0 * texel:
            continue
        out += np.float32(wgt / total) * value_noise(k + 7919 * (n + 1), world_from_texel, shape, s)
    return out
