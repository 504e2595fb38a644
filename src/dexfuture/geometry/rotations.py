"""Quaternion and rotation helpers (numpy, batched over leading axes).

Convention: every quaternion stored or exchanged by dexfuture is **xyzw** (scalar last), as in the
900-D target layout (DESIGN §5) and scipy. MuJoCo uses wxyz; convert only at the MuJoCo boundary with
:func:`wxyz_to_xyzw` / :func:`xyzw_to_wxyz`. All functions accept arrays of shape ``(..., 4)`` /
``(..., 3)`` and broadcast over the leading axes.
"""

from __future__ import annotations

import numpy as np

_EPS = 1e-12


def wxyz_to_xyzw(q_wxyz: np.ndarray) -> np.ndarray:
    q = np.asarray(q_wxyz)
    return np.concatenate([q[..., 1:4], q[..., 0:1]], axis=-1)


def xyzw_to_wxyz(q_xyzw: np.ndarray) -> np.ndarray:
    q = np.asarray(q_xyzw)
    return np.concatenate([q[..., 3:4], q[..., 0:3]], axis=-1)


def quat_normalize(q: np.ndarray) -> np.ndarray:
    q = np.asarray(q, dtype=np.float64)
    return q / np.maximum(np.linalg.norm(q, axis=-1, keepdims=True), _EPS)


def quat_conj(q: np.ndarray) -> np.ndarray:
    """Conjugate; equals the inverse for unit quaternions."""
    q = np.asarray(q)
    return np.concatenate([-q[..., :3], q[..., 3:4]], axis=-1)


def quat_mul(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Hamilton product a ⊗ b (apply b first, then a), xyzw."""
    a = np.asarray(a)
    b = np.asarray(b)
    ax, ay, az, aw = (a[..., i] for i in range(4))
    bx, by, bz, bw = (b[..., i] for i in range(4))
    out = np.empty(np.broadcast_shapes(a.shape, b.shape), dtype=np.result_type(a, b))
    out[..., 0] = aw * bx + ax * bw + ay * bz - az * by
    out[..., 1] = aw * by - ax * bz + ay * bw + az * bx
    out[..., 2] = aw * bz + ax * by - ay * bx + az * bw
    out[..., 3] = aw * bw - ax * bx - ay * by - az * bz
    return out


def quat_rotate(q: np.ndarray, v: np.ndarray) -> np.ndarray:
    """Rotate vectors ``v (..., 3)`` by unit quaternions ``q (..., 4)``."""
    q = np.asarray(q)
    v = np.asarray(v)
    u = q[..., :3]
    w = q[..., 3:4]
    t = 2.0 * np.cross(u, v)
    return v + w * t + np.cross(u, t)


def quat_to_mat(q: np.ndarray) -> np.ndarray:
    """Unit quaternion (..., 4) → rotation matrix (..., 3, 3)."""
    q = quat_normalize(q)
    x, y, z, w = (q[..., i] for i in range(4))
    m = np.empty(q.shape[:-1] + (3, 3))
    m[..., 0, 0] = 1 - 2 * (y * y + z * z)
    m[..., 0, 1] = 2 * (x * y - z * w)
    m[..., 0, 2] = 2 * (x * z + y * w)
    m[..., 1, 0] = 2 * (x * y + z * w)
    m[..., 1, 1] = 1 - 2 * (x * x + z * z)
    m[..., 1, 2] = 2 * (y * z - x * w)
    m[..., 2, 0] = 2 * (x * z - y * w)
    m[..., 2, 1] = 2 * (y * z + x * w)
    m[..., 2, 2] = 1 - 2 * (x * x + y * y)
    return m


def mat_to_quat(m: np.ndarray) -> np.ndarray:
    """Rotation matrix (..., 3, 3) → unit quaternion (..., 4) with w ≥ 0 (Shepperd's method)."""
    m = np.asarray(m, dtype=np.float64)
    batch = m.shape[:-2]
    m = m.reshape(-1, 3, 3)
    tr = m[:, 0, 0] + m[:, 1, 1] + m[:, 2, 2]
    # Candidate denominators: 4w², 4x², 4y², 4z²; pick the largest for numerical stability.
    cand = np.stack([tr, m[:, 0, 0], m[:, 1, 1], m[:, 2, 2]], axis=-1)
    k = np.argmax(cand, axis=-1)
    q = np.empty((m.shape[0], 4))
    for case in range(4):
        sel = k == case
        if not np.any(sel):
            continue
        r = m[sel]
        if case == 0:
            s = np.sqrt(np.maximum(1.0 + tr[sel], _EPS)) * 2
            q[sel] = np.stack(
                [(r[:, 2, 1] - r[:, 1, 2]) / s, (r[:, 0, 2] - r[:, 2, 0]) / s, (r[:, 1, 0] - r[:, 0, 1]) / s, s / 4],
                -1,
            )
        elif case == 1:
            s = np.sqrt(np.maximum(1.0 + r[:, 0, 0] - r[:, 1, 1] - r[:, 2, 2], _EPS)) * 2
            q[sel] = np.stack(
                [s / 4, (r[:, 0, 1] + r[:, 1, 0]) / s, (r[:, 0, 2] + r[:, 2, 0]) / s, (r[:, 2, 1] - r[:, 1, 2]) / s],
                -1,
            )
        elif case == 2:
            s = np.sqrt(np.maximum(1.0 + r[:, 1, 1] - r[:, 0, 0] - r[:, 2, 2], _EPS)) * 2
            q[sel] = np.stack(
                [(r[:, 0, 1] + r[:, 1, 0]) / s, s / 4, (r[:, 1, 2] + r[:, 2, 1]) / s, (r[:, 0, 2] - r[:, 2, 0]) / s],
                -1,
            )
        else:
            s = np.sqrt(np.maximum(1.0 + r[:, 2, 2] - r[:, 0, 0] - r[:, 1, 1], _EPS)) * 2
            q[sel] = np.stack(
                [(r[:, 0, 2] + r[:, 2, 0]) / s, (r[:, 1, 2] + r[:, 2, 1]) / s, s / 4, (r[:, 1, 0] - r[:, 0, 1]) / s],
                -1,
            )
    q = quat_positive_w(quat_normalize(q))
    return q.reshape(batch + (4,))


def quat_positive_w(q: np.ndarray) -> np.ndarray:
    """Flip sign so that w ≥ 0 (q and −q are the same rotation)."""
    q = np.asarray(q)
    return np.where(q[..., 3:4] < 0, -q, q)


def quat_align_sign(q: np.ndarray, ref: np.ndarray) -> np.ndarray:
    """Flip ``q`` into the hemisphere of ``ref`` (dot ≥ 0), e.g. before a loss or interpolation."""
    q = np.asarray(q)
    dot = np.sum(q * np.asarray(ref), axis=-1, keepdims=True)
    return np.where(dot < 0, -q, q)


def axis_angle_to_quat(axis_angle: np.ndarray) -> np.ndarray:
    """Rotation vector (..., 3) (axis × angle, rad) → quaternion (..., 4)."""
    v = np.asarray(axis_angle, dtype=np.float64)
    angle = np.linalg.norm(v, axis=-1, keepdims=True)
    half = 0.5 * angle
    # sin(half)/angle → 0.5 as angle → 0
    scale = np.where(angle > 1e-8, np.sin(half) / np.maximum(angle, _EPS), 0.5 - angle**2 / 48.0)
    return np.concatenate([v * scale, np.cos(half)], axis=-1)


def quat_to_axis_angle(q: np.ndarray) -> np.ndarray:
    """Quaternion (..., 4) → rotation vector (..., 3), angle in [0, π]."""
    q = quat_positive_w(quat_normalize(q))
    xyz = q[..., :3]
    s = np.linalg.norm(xyz, axis=-1, keepdims=True)
    angle = 2.0 * np.arctan2(s, q[..., 3:4])
    scale = np.where(s > 1e-8, angle / np.maximum(s, _EPS), 2.0)
    return xyz * scale


def quat_angle(q: np.ndarray) -> np.ndarray:
    """Rotation angle (rad, in [0, π]) of each quaternion (..., 4) → (...)."""
    q = quat_normalize(q)
    return 2.0 * np.arctan2(np.linalg.norm(q[..., :3], axis=-1), np.abs(q[..., 3]))


def quat_angle_between(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Geodesic angle (rad) between orientations a and b (..., 4) → (...)."""
    dot = np.abs(np.sum(quat_normalize(a) * quat_normalize(b), axis=-1))
    return 2.0 * np.arccos(np.clip(dot, 0.0, 1.0))


def quat_from_two_vectors(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Shortest-arc rotation taking direction a (3,) onto direction b (3,)."""
    a = np.asarray(a, dtype=np.float64) / np.linalg.norm(a)
    b = np.asarray(b, dtype=np.float64) / np.linalg.norm(b)
    c = np.cross(a, b)
    d = float(np.dot(a, b))
    if d < -1 + 1e-9:  # opposite: rotate π about any axis orthogonal to a
        ortho = np.cross(a, [1.0, 0.0, 0.0])
        if np.linalg.norm(ortho) < 1e-6:
            ortho = np.cross(a, [0.0, 1.0, 0.0])
        ortho /= np.linalg.norm(ortho)
        return np.array([*ortho, 0.0])
    q = np.array([*c, 1.0 + d])
    return q / np.linalg.norm(q)


def quat_slerp(a: np.ndarray, b: np.ndarray, t: np.ndarray | float) -> np.ndarray:
    """Spherical linear interpolation between unit quaternions (..., 4) at fraction t (broadcast)."""
    a = quat_normalize(a)
    b = quat_align_sign(quat_normalize(b), a)
    t = np.asarray(t, dtype=np.float64)[..., None] if np.ndim(t) else float(t)
    dot = np.clip(np.sum(a * b, axis=-1, keepdims=True), -1.0, 1.0)
    theta = np.arccos(dot)
    sin_theta = np.sin(theta)
    near = sin_theta < 1e-6
    wa = np.where(near, 1.0 - t, np.sin((1.0 - t) * theta) / np.where(near, 1.0, sin_theta))
    wb = np.where(near, t, np.sin(t * theta) / np.where(near, 1.0, sin_theta))
    return quat_normalize(wa * a + wb * b)


def angular_velocity_from_quats(q_prev: np.ndarray, q_next: np.ndarray, dt: float) -> np.ndarray:
    """World-frame angular velocity (rad/s) that takes q_prev to q_next in dt: ω = log(q_next ⊗ q_prev⁻¹)/dt."""
    dq = quat_mul(q_next, quat_conj(q_prev))
    return quat_to_axis_angle(dq) / dt


def euler_xyz_to_quat(euler: np.ndarray) -> np.ndarray:
    """Intrinsic X→Y→Z Euler angles (..., 3) rad → quaternion (same as scipy 'XYZ')."""
    e = np.asarray(euler, dtype=np.float64)
    qx = axis_angle_to_quat(np.stack([e[..., 0], 0 * e[..., 0], 0 * e[..., 0]], -1))
    qy = axis_angle_to_quat(np.stack([0 * e[..., 1], e[..., 1], 0 * e[..., 1]], -1))
    qz = axis_angle_to_quat(np.stack([0 * e[..., 2], 0 * e[..., 2], e[..., 2]], -1))
    return quat_mul(quat_mul(qx, qy), qz)
