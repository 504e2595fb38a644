"""Policy action (N, 56) in [-1, 1] → finger position targets and the wrist command, batched.

Per hand the action is :data:`dexfuture.spec.layout.ACTION` (wrist position, wrist rotation, 22 joints),
smoothed by an exponential moving average. ``action_base="target"`` makes it a residual on the target's
next state (a = 0 follows it: the wrist drive goes to the target's wrist pose, the fingers to its joint
angles squeezed into the grasp); without a target, or with ``action_base="current"``, it is relative to
the current state (wrist offset from the current pose, finger deltas on the previous targets, or
``joint_action="absolute"``: targets mapped onto the joint ranges). ``wrist_action="force"`` makes the
wrist part a wrench (N, N·m), never residual.
"""

from __future__ import annotations

import numpy as np

from dexfuture.geometry.rotations import axis_angle_to_quat, quat_conj, quat_mul, quat_to_axis_angle, wxyz_to_xyzw
from dexfuture.sim.env.config import EnvConfig
from dexfuture.spec.hands import Hand
from dexfuture.spec.layout import ACTION, ACTION_DIM, HAND_ACTION_DIM
from dexfuture.targets import Reference

_POS, _ROT, _JOINTS = ACTION.index("wrist_pos"), ACTION.index("wrist_rot"), ACTION.index("joints")


class ActionDecoder:
    """Holds the smoothed action, the previous raw action and the current finger targets of N envs."""

    def __init__(self, num_envs: int, config: EnvConfig, hands: tuple[Hand, Hand]):
        self.config = config
        self.num_envs = num_envs
        self.lo = np.stack([h.dof_lower for h in hands])  # (2, 22) rad
        self.hi = np.stack([h.dof_upper for h in hands])
        self.squeeze = config.grasp_squeeze * np.stack([h.flexion_mask for h in hands])  # (2, 22) rad
        self.smoothed = np.zeros((num_envs, ACTION_DIM))
        self.prev_action = np.zeros((num_envs, ACTION_DIM))
        self.joint_targets = np.zeros((num_envs, 2, 22))  # current finger position targets (rad)

    def start_targets(self, joint_pos: np.ndarray) -> np.ndarray:
        """Finger targets an episode starts with at joint angles ``(..., 2, 22)``: squeezed into the grasp."""
        return np.clip(joint_pos + self.squeeze, self.lo, self.hi)

    def reset(self, i: int, joint_pos: np.ndarray) -> None:
        """Env ``i`` starts at joint angles ``(2, 22)``: targets there, smoothed action at its neutral value."""
        self.joint_targets[i] = self.start_targets(joint_pos)
        a = np.zeros((2, HAND_ACTION_DIM))
        if self.config.joint_action == "absolute":
            a[:, _JOINTS] = 2 * (joint_pos - self.lo) / (self.hi - self.lo) - 1
        self.smoothed[i] = a.reshape(-1)
        self.prev_action[i] = self.smoothed[i]

    def decode(self, action: np.ndarray, target: Reference | None, wrist_qpos: np.ndarray):
        """Action ``(N, 56)`` → finger targets ``(N, 2, 22)`` rad and the wrist command: a wrench
        ``(N, 2, 6)`` in force mode, else the impedance goal (pos ``(N, 2, 3)``, quat ``(N, 2, 4)`` xyzw).
        ``target``: the reference the policy saw (its next state); ``wrist_qpos (N, 2, 7)`` the palms' free
        joints (the base of a "current" wrist action)."""
        cfg = self.config
        a = np.clip(np.nan_to_num(action, nan=0.0), -1.0, 1.0)
        self.smoothed = cfg.ema * a + (1 - cfg.ema) * self.smoothed
        self.prev_action = a
        per_hand = self.smoothed.reshape(self.num_envs, 2, HAND_ACTION_DIM)
        joints = per_hand[..., _JOINTS]
        ref = target if cfg.action_base == "target" else None
        if ref is not None:  # residual on the target's next joint angles, squeezed into the grasp
            self.joint_targets = np.clip(
                ref.joint_pos + self.squeeze + joints * cfg.joint_residual_scale, self.lo, self.hi
            )
        elif cfg.joint_action == "absolute":
            self.joint_targets = self.lo + (joints + 1) / 2 * (self.hi - self.lo)
        else:
            self.joint_targets = np.clip(self.joint_targets + joints * cfg.joint_delta_scale, self.lo, self.hi)
        if cfg.wrist_action == "force":
            wrench = np.concatenate(
                [per_hand[..., _POS] * cfg.wrist_force_scale, per_hand[..., _ROT] * cfg.wrist_torque_scale], -1
            )
            return self.joint_targets, wrench
        if ref is not None:
            base_pos, base_quat = ref.wrist_pos, ref.wrist_quat
        else:
            base_pos, base_quat = wrist_qpos[..., :3], wxyz_to_xyzw(wrist_qpos[..., 3:])
        goal_pos = base_pos + per_hand[..., _POS] * cfg.wrist_pos_scale
        goal_quat = quat_mul(axis_angle_to_quat(per_hand[..., _ROT] * cfg.wrist_rot_scale), base_quat)
        return self.joint_targets, (goal_pos, goal_quat)

    def get_state(self) -> dict[str, np.ndarray]:
        return {"smoothed": self.smoothed.copy(), "prev_action": self.prev_action.copy(),
                "joint_targets": self.joint_targets.copy()}  # fmt: skip

    def set_state(self, state: dict) -> None:
        for name in ("smoothed", "prev_action", "joint_targets"):
            setattr(self, name, np.array(state[name], copy=True))


_PLANNER_SPACE = ("current", "absolute", "pose", 1.0)


def _check_planner_space(config: EnvConfig, who: str) -> None:
    if (config.action_base, config.joint_action, config.wrist_action, config.ema) != _PLANNER_SPACE:
        raise ValueError(f"{who}: needs EnvConfig(action_base='current', joint_action='absolute', "
                         "wrist_action='pose', ema=1.0) (the planner's action space)")


def decode_planner_action(
    action: np.ndarray, wrist_pos: np.ndarray, wrist_quat: np.ndarray, *, config: EnvConfig, lo: np.ndarray,
    hi: np.ndarray,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """:meth:`ActionDecoder.decode` in the planner's action space, stateless and batched over ``...``:
    ``action (..., 56)`` from wrists at ``wrist_pos (..., 2, 3)``, ``wrist_quat (..., 2, 4)`` xyzw → finger
    targets ``(..., 2, 22)`` rad, wrist goal pos ``(..., 2, 3)`` and quat ``(..., 2, 4)``."""
    _check_planner_space(config, "decode_planner_action")
    a = np.clip(np.nan_to_num(np.asarray(action, np.float64), nan=0.0), -1.0, 1.0)
    per_hand = a.reshape(*a.shape[:-1], 2, HAND_ACTION_DIM)
    fingers = lo + (per_hand[..., _JOINTS] + 1) / 2 * (hi - lo)
    goal_pos = wrist_pos + per_hand[..., _POS] * config.wrist_pos_scale
    goal_quat = quat_mul(axis_angle_to_quat(per_hand[..., _ROT] * config.wrist_rot_scale), wrist_quat)
    return fingers, goal_pos, goal_quat


def command_to_action(
    joint_targets: np.ndarray,
    goal_pos: np.ndarray,
    goal_quat: np.ndarray,
    wrist_pos: np.ndarray,
    wrist_quat: np.ndarray,
    *,
    config: EnvConfig,
    lo: np.ndarray,
    hi: np.ndarray,
) -> np.ndarray:
    """The action ``(N, 56)`` in [-1, 1] that makes :meth:`ActionDecoder.decode` command these finger targets
    ``(N, 2, 22)`` rad and this wrist goal (pos ``(N, 2, 3)`` m, quat ``(N, 2, 4)`` xyzw) from the wrists at
    ``wrist_pos``/``wrist_quat`` — its inverse for the planner's parametrisation (``action_base="current"``,
    ``joint_action="absolute"``, ``ema=1``, pose wrist). A goal beyond the action's reach (farther than
    ``wrist_pos_scale`` / ``wrist_rot_scale``) is clipped to it; that is what the env would execute."""
    _check_planner_space(config, "command_to_action")
    joints = 2 * (np.clip(joint_targets, lo, hi) - lo) / (hi - lo) - 1
    pos = (goal_pos - wrist_pos) / config.wrist_pos_scale
    rot = quat_to_axis_angle(quat_mul(goal_quat, quat_conj(wrist_quat))) / config.wrist_rot_scale
    per_hand = np.zeros((*np.shape(joint_targets)[:-1], HAND_ACTION_DIM))
    per_hand[..., _POS], per_hand[..., _ROT], per_hand[..., _JOINTS] = pos, rot, joints
    return np.clip(per_hand.reshape(*per_hand.shape[:-2], ACTION_DIM), -1.0, 1.0)
