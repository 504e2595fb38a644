"""Shared building blocks of the task scripts: hand orientations, pre-shapes, randomisation helpers."""

from __future__ import annotations

import numpy as np

from dexfuture.data.demos.script import DemoScript, Pose
from dexfuture.geometry.rotations import axis_angle_to_quat, mat_to_quat, quat_mul
from dexfuture.sim.hands.mano import DOF_NAMES

RIGHT, LEFT = 0, 1


def hand_frame(fingers, volar) -> np.ndarray:
    """Wrist quaternion (xyzw) whose local x points along ``fingers`` and local y along ``volar``
    (out of the palm), both in world coordinates; ``volar`` is orthogonalised against ``fingers``.
    Works for both sides: the left hand's local z (thumb side) is mirrored by construction."""
    x = np.asarray(fingers, float)
    x /= np.linalg.norm(x)
    y = np.asarray(volar, float)
    y = y - y.dot(x) * x
    y /= np.linalg.norm(y)
    return mat_to_quat(np.stack([x, y, np.cross(x, y)], axis=1))


def rot(axis, angle: float) -> np.ndarray:
    """Quaternion (xyzw) of ``angle`` rad about ``axis``."""
    a = np.asarray(axis, float)
    return axis_angle_to_quat(a / np.linalg.norm(a) * angle)


def rotate_pose(pose: Pose, q_world) -> Pose:
    """Rotate the orientation of ``pose`` by the world-frame rotation q_world (position kept)."""
    return Pose(pose.pos, quat_mul(np.asarray(q_world, float), pose.quat))


def preshape(*, spread: float = 0.0, curl: float = 0.15, thumb_opposition: float = 0.6) -> np.ndarray:
    """Open-hand pre-shape (22,) rad: slight curl, spread fingers, thumb rotated towards the palm."""
    q = np.zeros(len(DOF_NAMES))
    for i, name in enumerate(DOF_NAMES):
        b = name[2:]
        if b.startswith("thumb"):
            q[i] = {"1x": 0.5 * thumb_opposition, "1y": 0.3 * thumb_opposition, "1z": 0.2, "2y": 0.0,
                    "2z": 0.1, "3": 0.1}[b[5:]]  # fmt: skip
        elif b.endswith("1y"):
            q[i] = spread * {"index": -1.0, "middle": 0.0, "ring": 0.6, "pinky": 1.0}[b[:-2]]
        else:
            q[i] = curl
    return q


def uniform(rng: np.random.Generator, lo: float, hi: float) -> float:
    return float(rng.uniform(lo, hi))


def standard_timeline(script: DemoScript, rng: np.random.Generator, *, use_s: float) -> dict[str, float]:
    """Randomised phase start times (s): grasp, approach, use, retreat, release, end."""
    t_grasp = 0.0
    t_approach = t_grasp + uniform(rng, 0.45, 0.7)
    t_use = t_approach + uniform(rng, 1.0, 1.6)
    t_retreat = t_use + use_s
    t_release = t_retreat + uniform(rng, 0.9, 1.4)
    t_end = t_release + uniform(rng, 0.5, 0.7)
    times = dict(grasp=t_grasp, approach=t_approach, use=t_use, retreat=t_retreat, release=t_release, end=t_end)
    for name in ("grasp", "approach", "use", "retreat", "release"):
        script.mark_phase(name, times[name])
    return times


def grasp_and_hold(script: DemoScript, hand: int, times: dict[str, float]) -> None:
    """Fingers close during the grasp phase, stay closed while holding, open at release."""
    g = script.grasps[hand]
    loose = g.open_joints * 0.5 + g.closed_joints * 0.5  # on the closure path, so collision-free
    script.key_fingers(hand, times["grasp"], loose)
    script.key_fingers(hand, times["approach"] - 0.1, g.grip_joints)
    script.key_fingers(hand, times["release"], g.grip_joints)
    script.key_fingers(hand, times["release"] + 0.6 * (times["end"] - times["release"]), loose)
    script.key_fingers(hand, times["end"], loose)
    script.hold(hand, times["approach"] - 0.1, times["release"])


def lift_away(script: DemoScript, hand: int, times: dict[str, float], rest_entity: Pose, height: float = 0.03) -> None:
    """After release the fingers loosen first, then the wrist rises straight up."""
    w = script.wrist_for_entity(hand, rest_entity)
    t_open = times["release"] + 0.6 * (times["end"] - times["release"])
    script.key_wrist(hand, t_open, w)
    script.key_wrist(hand, times["end"], Pose(w.pos + np.array([0.0, 0.0, height]), w.quat))
