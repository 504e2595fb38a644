"""Differentiable quaternion helpers in torch (xyzw, batched over leading axes), mirroring
:mod:`dexfuture.geometry.rotations` for the models that predict orientations."""

from __future__ import annotations

import torch

_EPS = 1e-8


def quat_normalize(q: torch.Tensor) -> torch.Tensor:
    return q / q.norm(dim=-1, keepdim=True).clamp_min(_EPS)


def quat_mul(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """Hamilton product a ⊗ b (apply b first, then a), xyzw."""
    ax, ay, az, aw = a.unbind(-1)
    bx, by, bz, bw = b.unbind(-1)
    return torch.stack(
        [
            aw * bx + ax * bw + ay * bz - az * by,
            aw * by - ax * bz + ay * bw + az * bx,
            aw * bz + ax * by - ay * bx + az * bw,
            aw * bw - ax * bx - ay * by - az * bz,
        ],
        dim=-1,
    )


def axis_angle_to_quat(rotvec: torch.Tensor) -> torch.Tensor:
    """Rotation vector (..., 3) (axis × angle, rad) → unit quaternion (..., 4); smooth at zero."""
    angle = rotvec.norm(dim=-1, keepdim=True)
    half = 0.5 * angle
    # sin(θ/2)/θ with its Taylor expansion near 0 so the gradient stays finite
    small = angle < 1e-4
    safe = torch.where(small, torch.ones_like(angle), angle)
    k = torch.where(small, 0.5 - angle * angle / 48.0, torch.sin(half) / safe)
    return torch.cat([rotvec * k, torch.cos(half)], dim=-1)


def quat_to_axis_angle(q: torch.Tensor) -> torch.Tensor:
    """Unit quaternion (..., 4) → rotation vector (..., 3) of the shortest rotation (angle ≤ π)."""
    q = quat_normalize(q)
    q = torch.where(q[..., 3:4] < 0, -q, q)
    s = q[..., :3].norm(dim=-1, keepdim=True)
    angle = 2.0 * torch.atan2(s, q[..., 3:4])
    small = s < 1e-6
    k = torch.where(small, 2.0 / q[..., 3:4].clamp_min(_EPS), angle / s.clamp_min(_EPS))
    return q[..., :3] * k


def quat_align_sign(q: torch.Tensor, ref: torch.Tensor) -> torch.Tensor:
    """``q`` or ``−q``, whichever lies in the hemisphere of ``ref`` (q and −q are the same rotation)."""
    dot = (q * ref).sum(dim=-1, keepdim=True)
    return torch.where(dot < 0, -q, q)
