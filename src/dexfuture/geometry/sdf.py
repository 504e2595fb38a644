"""Analytic signed distances (m) from points to MuJoCo primitives, each in the primitive's own frame.

Sizes are MuJoCo's: box half-extents; capsule / cylinder radius and half-length along z; sphere radius;
ellipsoid semi-axes. Negative inside. The ellipsoid's is the first-order approximation (exact on its
axes). One implementation, compiled with Numba: :func:`sdf_point` for one point (callable from other
compiled kernels: the env's fingertip distances, ``dexfuture.sim.scene.tip_entity_distances``) and
:func:`sdf` for arrays of points (the task-completion criteria).
"""

from __future__ import annotations

import math

import numba
import numpy as np

#: Primitive kinds with an SDF, and the integer code compiled kernels take for each.
KINDS = ("sphere", "capsule", "ellipsoid", "cylinder", "box")
KIND_CODE = {kind: code for code, kind in enumerate(KINDS)}


@numba.njit(cache=True)
def sdf_point(kind: int, x: float, y: float, z: float, s0: float, s1: float, s2: float) -> float:
    """Signed distance of the point ``(x, y, z)`` (primitive frame) to a primitive of kind code ``kind``
    (:data:`KIND_CODE`) and size ``(s0, s1, s2)``; ``inf`` for an unknown code."""
    if kind == 0:  # sphere
        return math.sqrt(x * x + y * y + z * z) - s0
    if kind == 1:  # capsule: segment along z of half-length s1, radius s0
        zc = min(max(z, -s1), s1)
        return math.sqrt(x * x + y * y + (z - zc) * (z - zc)) - s0
    if kind == 2:  # ellipsoid
        ux, uy, uz = x / s0, y / s1, z / s2
        k0 = math.sqrt(ux * ux + uy * uy + uz * uz)
        vx, vy, vz = ux / s0, uy / s1, uz / s2
        k1 = math.sqrt(vx * vx + vy * vy + vz * vz)
        return k0 * (k0 - 1.0) / max(k1, 1e-9)
    if kind == 3:  # cylinder along z: radius s0, half-length s1
        dr = math.hypot(x, y) - s0
        dz = abs(z) - s1
        return min(max(dr, dz), 0.0) + math.hypot(max(dr, 0.0), max(dz, 0.0))
    if kind == 4:  # box of half-extents s
        qx, qy, qz = abs(x) - s0, abs(y) - s1, abs(z) - s2
        ox, oy, oz = max(qx, 0.0), max(qy, 0.0), max(qz, 0.0)
        return math.sqrt(ox * ox + oy * oy + oz * oz) + min(max(max(qx, qy), qz), 0.0)
    return math.inf


@numba.njit(cache=True)
def _sdf_points(kind: int, p: np.ndarray, size: np.ndarray) -> np.ndarray:
    out = np.empty(p.shape[0])
    for i in range(p.shape[0]):
        out[i] = sdf_point(kind, p[i, 0], p[i, 1], p[i, 2], size[0], size[1], size[2])
    return out


def sdf(kind: str, p: np.ndarray, size) -> np.ndarray:
    """Signed distance of points ``p (..., 3)`` (primitive frame) to a primitive ``kind`` of MuJoCo ``size``."""
    if kind not in KIND_CODE:
        raise ValueError(f"unsupported primitive kind {kind!r} for distance queries; known: {', '.join(KINDS)}")
    s = np.zeros(3)
    s[: len(size)] = size
    p = np.asarray(p, np.float64)
    flat = np.ascontiguousarray(p.reshape(-1, 3))
    return _sdf_points(KIND_CODE[kind], flat, s).reshape(p.shape[:-1])
