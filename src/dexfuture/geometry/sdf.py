"""Analytic signed distances (m) from points to MuJoCo primitives, each in the primitive's own frame.

``p (..., 3)`` points in the primitive frame, ``size (..., 3)`` MuJoCo sizes (box half-extents; capsule /
cylinder radius and half-length along z; sphere radius; ellipsoid semi-axes) → ``(...)``, negative inside.
The ellipsoid's is the first-order approximation (exact on its axes). Used by the scene's fingertip
distances and by the task-completion criteria.
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np


def _norm3(x: np.ndarray, y: np.ndarray, z: np.ndarray) -> np.ndarray:
    return np.sqrt(x * x + y * y + z * z)


# Component-wise arithmetic throughout: a reduction over a trailing axis of length 3 costs NumPy several
# times more than three element-wise products (these run on every control step for the whole batch).
def sdf_sphere(p: np.ndarray, size: np.ndarray) -> np.ndarray:
    return _norm3(p[..., 0], p[..., 1], p[..., 2]) - size[..., 0]


def sdf_capsule(p: np.ndarray, size: np.ndarray) -> np.ndarray:
    z = np.clip(p[..., 2], -size[..., 1], size[..., 1])
    return _norm3(p[..., 0], p[..., 1], p[..., 2] - z) - size[..., 0]


def sdf_cylinder(p: np.ndarray, size: np.ndarray) -> np.ndarray:
    dr = np.hypot(p[..., 0], p[..., 1]) - size[..., 0]
    dz = np.abs(p[..., 2]) - size[..., 1]
    return np.minimum(np.maximum(dr, dz), 0.0) + np.hypot(np.maximum(dr, 0.0), np.maximum(dz, 0.0))


def sdf_box(p: np.ndarray, size: np.ndarray) -> np.ndarray:
    qx, qy, qz = (np.abs(p[..., k]) - size[..., k] for k in range(3))
    outside = _norm3(np.maximum(qx, 0.0), np.maximum(qy, 0.0), np.maximum(qz, 0.0))
    return outside + np.minimum(np.maximum(np.maximum(qx, qy), qz), 0.0)


def sdf_ellipsoid(p: np.ndarray, size: np.ndarray) -> np.ndarray:
    ux, uy, uz = (p[..., k] / size[..., k] for k in range(3))
    k0 = _norm3(ux, uy, uz)
    k1 = _norm3(ux / size[..., 0], uy / size[..., 1], uz / size[..., 2])
    return k0 * (k0 - 1.0) / np.maximum(k1, 1e-9)


SDF_BY_KIND: dict[str, Callable[[np.ndarray, np.ndarray], np.ndarray]] = {
    "sphere": sdf_sphere, "capsule": sdf_capsule, "cylinder": sdf_cylinder, "box": sdf_box, "ellipsoid": sdf_ellipsoid,
}  # fmt: skip


def sdf(kind: str, p: np.ndarray, size) -> np.ndarray:
    """Signed distance of points ``p (..., 3)`` (primitive frame) to a primitive ``kind`` of MuJoCo ``size``."""
    if kind not in SDF_BY_KIND:
        raise ValueError(f"unsupported primitive kind {kind!r} for distance queries; known: {', '.join(SDF_BY_KIND)}")
    s = np.zeros(3)
    s[: len(size)] = size
    return SDF_BY_KIND[kind](np.asarray(p, np.float64), s)
