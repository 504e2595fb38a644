"""Differentiable forward kinematics of one of our hands in torch, read from its compiled MjModel.

The body tree (each body's position and orientation in its parent, its hinge axis and anchor) is read
once from the model, so the torch FK is MuJoCo's ``mj_kinematics`` for the hand's 28 links: the palm
is placed by the floating wrist (position + rotation), each hinge rotates its body about its axis at
its anchor. Batched over any leading shape; retargeting differentiates it.
"""

from __future__ import annotations

import mujoco
import numpy as np
import torch

from dexfuture.geometry.rotations import quat_to_mat, wxyz_to_xyzw
from dexfuture.sim.hands import Hand, get_hand
from dexfuture.sim.hands.mano import standalone_hand_spec


def axis_angle_matrix(axis: torch.Tensor, angle: torch.Tensor) -> torch.Tensor:
    """Rotation about unit ``axis (3,)`` by ``angle (...)`` rad → ``(..., 3, 3)`` (Rodrigues)."""
    k = torch.zeros(3, 3, dtype=axis.dtype)
    k[0, 1], k[0, 2], k[1, 0], k[1, 2], k[2, 0], k[2, 1] = -axis[2], axis[1], axis[2], -axis[0], -axis[1], axis[0]
    s, c = torch.sin(angle)[..., None, None], torch.cos(angle)[..., None, None]
    return torch.eye(3, dtype=axis.dtype) + s * k + (1 - c) * (k @ k)


class HandKinematics:
    """Torch FK of one hand: ``(wrist_pos (..., 3), wrist_rot (..., 3, 3), joint_pos (..., 22))`` →
    link positions ``(..., 28, 3)`` and rotations ``(..., 28, 3, 3)`` in the world frame."""

    def __init__(self, hand: Hand, model: mujoco.MjModel, dtype: torch.dtype = torch.float64):
        self.hand = hand
        body_ids = [model.body(hand.body(i)).id for i in range(hand.num_links)]
        index_of = {b: i for i, b in enumerate(body_ids)}
        dof_of = {model.joint(hand.joint(d)).id: d for d in range(hand.num_dofs)}
        self.parent: list[int] = []
        self.dof: list[int] = []  # hand dof index of the link's hinge, −1 for none
        pos, rot, axis, anchor = [], [], [], []
        for i, b in enumerate(body_ids):
            parent = index_of.get(int(model.body_parentid[b]), -1)
            if i > 0 and not 0 <= parent < i:
                raise ValueError(f"hand {hand.name}: link {hand.link_names[i]} does not follow its parent")
            self.parent.append(parent)
            pos.append(model.body_pos[b])
            rot.append(quat_to_mat(wxyz_to_xyzw(model.body_quat[b])))
            hinges = [j for j in range(model.body_jntadr[b], model.body_jntadr[b] + model.body_jntnum[b])
                      if model.jnt_type[j] == mujoco.mjtJoint.mjJNT_HINGE]  # fmt: skip
            if len(hinges) > 1:
                raise ValueError(f"hand {hand.name}: link {hand.link_names[i]} has {len(hinges)} hinges")
            self.dof.append(dof_of[hinges[0]] if hinges else -1)
            axis.append(model.jnt_axis[hinges[0]] if hinges else np.zeros(3))
            anchor.append(model.jnt_pos[hinges[0]] if hinges else np.zeros(3))
        t = lambda a: torch.as_tensor(np.asarray(a, dtype=np.float64), dtype=dtype)  # noqa: E731
        self.body_pos, self.body_rot, self.axis, self.anchor = t(pos), t(rot), t(axis), t(anchor)
        self.dof_lower, self.dof_upper = t(hand.dof_lower), t(hand.dof_upper)
        self.dtype = dtype
        n = len(self.parent)
        ancestor = np.eye(n, dtype=bool)  # ancestor[i, k]: link k is link i or one of its ancestors
        for i in range(1, n):
            ancestor[i] |= ancestor[self.parent[i]]
        self.dof_link = [self.dof.index(d) for d in range(hand.num_dofs)]  # the link each hinge moves
        self.moves = torch.as_tensor(ancestor[:, self.dof_link], dtype=dtype)  # (28, 22): dof d moves link i

    @staticmethod
    def for_side(side: str, hand_name: str = "mano") -> HandKinematics:
        """The FK of our hand of ``side`` built from a standalone model of that hand."""
        return HandKinematics(get_hand(hand_name, side), standalone_hand_spec(side).compile())

    def __call__(
        self, wrist_pos: torch.Tensor, wrist_rot: torch.Tensor, joint_pos: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor]:
        link_pos, link_rot = [wrist_pos], [wrist_rot]
        for i in range(1, len(self.parent)):
            p_pos, p_rot = link_pos[self.parent[i]], link_rot[self.parent[i]]
            r = p_rot @ self.body_rot[i]
            x = p_pos + (p_rot @ self.body_pos[i][:, None])[..., 0]
            d = self.dof[i]
            if d >= 0:
                r_new = r @ axis_angle_matrix(self.axis[i], joint_pos[..., d])
                x = x + (r @ self.anchor[i][:, None])[..., 0] - (r_new @ self.anchor[i][:, None])[..., 0]
                r = r_new
            link_pos.append(x)
            link_rot.append(r)
        return torch.stack(link_pos, -2), torch.stack(link_rot, -3)

    def joint_jacobian(self, link_pos: torch.Tensor, link_rot: torch.Tensor) -> torch.Tensor:
        """``∂ link_pos / ∂ joint_pos`` at an FK result ``(..., 28, 3)``, ``(..., 28, 3, 3)`` →
        ``(..., 28, 3, 22)``: each hinge turns its descendants about its world axis through its anchor."""
        links = self.dof_link
        axis_w = (link_rot[..., links, :, :] @ self.axis[links][..., None])[..., 0]  # (..., 22, 3)
        anchor_w = link_pos[..., links, :] + (link_rot[..., links, :, :] @ self.anchor[links][..., None])[..., 0]
        lever = link_pos[..., :, None, :] - anchor_w[..., None, :, :]  # (..., 28, 22, 3)
        jac = torch.cross(axis_w[..., None, :, :].expand_as(lever), lever, dim=-1) * self.moves[..., None]
        return jac.transpose(-1, -2)
