"""Pinhole egocentric camera: intrinsics, extrinsics (OpenCV convention) and projection.

The camera frame follows OpenCV: x right, y down, z forward; image coordinates ``uv`` are pixels with
u to the right and v down, origin at the top-left pixel corner (pixel centres at +0.5). MuJoCo cameras
look along their local −z with y up; :meth:`Camera.mujoco_quat_wxyz` converts.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from dexfuture.geometry.rotations import mat_to_quat, xyzw_to_wxyz


@dataclass(frozen=True)
class Camera:
    """A look-at pinhole camera. ``fovy_deg`` is the vertical field of view."""

    pos: tuple[float, float, float]
    look_at: tuple[float, float, float]
    fovy_deg: float = 58.0
    width: int = 224
    height: int = 224
    up: tuple[float, float, float] = (0.0, 0.0, 1.0)

    @property
    def rot_cam_to_world(self) -> np.ndarray:
        """Columns are the OpenCV camera axes (x right, y down, z forward) in world coordinates."""
        fwd = np.asarray(self.look_at, float) - np.asarray(self.pos, float)
        fwd /= np.linalg.norm(fwd)
        right = np.cross(fwd, np.asarray(self.up, float))
        right /= np.linalg.norm(right)
        down = np.cross(fwd, right)
        return np.stack([right, down, fwd], axis=1)

    @property
    def intrinsics(self) -> np.ndarray:
        """K (3, 3): square pixels, principal point at the image centre."""
        f = 0.5 * self.height / np.tan(np.deg2rad(self.fovy_deg) / 2)
        return np.array([[f, 0, self.width / 2], [0, f, self.height / 2], [0, 0, 1.0]])

    @property
    def extrinsics(self) -> np.ndarray:
        """World → camera homogeneous transform (4, 4)."""
        r = self.rot_cam_to_world.T
        t = -r @ np.asarray(self.pos, float)
        e = np.eye(4)
        e[:3, :3] = r
        e[:3, 3] = t
        return e

    def mujoco_quat_wxyz(self) -> list[float]:
        # MuJoCo camera axes: x right, y up, z backward = OpenCV axes with y and z flipped.
        r = self.rot_cam_to_world @ np.diag([1.0, -1.0, -1.0])
        return xyzw_to_wxyz(mat_to_quat(r)).tolist()


def project_points(points_world: np.ndarray, intrinsics: np.ndarray, extrinsics: np.ndarray) -> np.ndarray:
    """Project world points (..., 3) → pixel coordinates (..., 2). Points behind the camera get NaN-free
    but meaningless values; check ``depth`` with :func:`camera_depth` if that matters."""
    p = np.asarray(points_world, dtype=np.float64)
    cam = p @ extrinsics[:3, :3].T + extrinsics[:3, 3]
    z = np.maximum(cam[..., 2:3], 1e-6)
    uv_h = (cam / z) @ intrinsics.T
    return uv_h[..., :2]


def camera_depth(points_world: np.ndarray, extrinsics: np.ndarray) -> np.ndarray:
    """Depth (m) along the optical axis of world points (..., 3) → (...)."""
    p = np.asarray(points_world, dtype=np.float64)
    return p @ extrinsics[2, :3] + extrinsics[2, 3]


def in_image(
    points_world: np.ndarray,
    intrinsics: np.ndarray,
    extrinsics: np.ndarray,
    *,
    width: int,
    height: int,
    margin_px: float = 0.0,
    min_depth: float = 0.05,
) -> np.ndarray:
    """Whether world points (..., 3) project inside the ``width × height`` image, at least
    ``margin_px`` from every border and ``min_depth`` m in front of the camera → bool (...)."""
    uv = project_points(points_world, intrinsics, extrinsics)
    u, v = uv[..., 0], uv[..., 1]
    inside = (u >= margin_px) & (u <= width - margin_px) & (v >= margin_px) & (v <= height - margin_px)
    return inside & (camera_depth(points_world, extrinsics) >= min_depth)
