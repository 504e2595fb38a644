"""Keyframe trajectories for kinematic demonstrations: minimum-jerk timing, slerp for orientations.

A :class:`PoseTrack` holds keyframes ``(time_s, pos (3,), quat (4,) xyzw)`` and samples them at the
control rate; a :class:`VectorTrack` does the same for joint-angle vectors. Between keyframes the
progress follows the minimum-jerk profile ``10s³ − 15s⁴ + 6s⁵`` (zero velocity and acceleration at
each keyframe), which is how human reaching motions look and keeps finite-difference velocities
smooth. Periodic tool-use motions (sawing, wiping, stirring) are added on top as offsets.
"""

from __future__ import annotations

import numpy as np

from dexfuture.geometry.rotations import quat_align_sign, quat_normalize, quat_slerp


def min_jerk(s: np.ndarray) -> np.ndarray:
    s = np.clip(s, 0.0, 1.0)
    return s**3 * (10 - 15 * s + 6 * s**2)


def _segments(key_times: np.ndarray, t: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Segment index (T,) and min-jerk progress (T,) of each sample time within the keyframes."""
    idx = np.clip(np.searchsorted(key_times, t, side="right") - 1, 0, len(key_times) - 2)
    span = np.maximum(key_times[idx + 1] - key_times[idx], 1e-9)
    return idx, min_jerk((t - key_times[idx]) / span)


class VectorTrack:
    """Piecewise minimum-jerk interpolation of vectors (e.g. 22 joint angles)."""

    def __init__(self) -> None:
        self.times: list[float] = []
        self.values: list[np.ndarray] = []

    def add(self, time_s: float, value) -> VectorTrack:
        if self.times and time_s < self.times[-1]:
            raise ValueError(f"keyframes must be added in time order ({time_s} < {self.times[-1]})")
        self.times.append(float(time_s))
        self.values.append(np.asarray(value, dtype=np.float64))
        return self

    def hold(self, time_s: float) -> VectorTrack:
        """Keep the last value until ``time_s``."""
        return self.add(time_s, self.values[-1])

    def sample(self, t: np.ndarray) -> np.ndarray:
        kt = np.asarray(self.times)
        kv = np.stack(self.values)
        if len(kt) == 1:
            return np.repeat(kv[:1], len(t), axis=0)
        idx, s = _segments(kt, t)
        return kv[idx] + (kv[idx + 1] - kv[idx]) * s[:, None]


class PoseTrack:
    """Piecewise minimum-jerk position + slerp orientation keyframes → (T, 3), (T, 4)."""

    def __init__(self) -> None:
        self.pos = VectorTrack()
        self.quats: list[np.ndarray] = []

    def add(self, time_s: float, pos, quat) -> PoseTrack:
        q = quat_normalize(np.asarray(quat, dtype=np.float64))
        if self.quats:
            q = quat_align_sign(q, self.quats[-1])
        self.pos.add(time_s, pos)
        self.quats.append(q)
        return self

    def hold(self, time_s: float) -> PoseTrack:
        return self.add(time_s, self.pos.values[-1], self.quats[-1])

    @property
    def last(self) -> tuple[np.ndarray, np.ndarray]:
        return self.pos.values[-1], self.quats[-1]

    def sample(self, t: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        pos = self.pos.sample(t)
        kt = np.asarray(self.pos.times)
        kq = np.stack(self.quats)
        if len(kt) == 1:
            return pos, np.repeat(kq[:1], len(t), axis=0)
        idx, s = _segments(kt, t)
        return pos, quat_slerp(kq[idx], kq[idx + 1], s)


def smooth_window(t: np.ndarray, start: float, end: float, ramp: float) -> np.ndarray:
    """Envelope (T,) that rises from 0 to 1 over ``ramp`` s after ``start`` and falls back before ``end``.

    Multiplies periodic tool motions so they start and stop without velocity jumps."""
    up = min_jerk((t - start) / max(ramp, 1e-9))
    down = min_jerk((end - t) / max(ramp, 1e-9))
    return np.minimum(up, down) * ((t >= start) & (t <= end))


def finite_difference(x: np.ndarray, dt: float) -> np.ndarray:
    """Velocity of a sampled signal (T, ...) by central differences (one-sided at the ends)."""
    x = np.asarray(x, dtype=np.float64)
    if len(x) < 2:
        return np.zeros_like(x)
    return np.gradient(x, dt, axis=0)
