"""Our hand's torch kinematics against MuJoCo, and retargeting keypoints made by our hand at known angles."""

from __future__ import annotations

import mujoco
import numpy as np
import pytest
import torch

from dexfuture.data.oakink2.hand_fk import HandKinematics
from dexfuture.data.oakink2.retarget import KEYPOINT_LINKS, Retargeter
from dexfuture.geometry.rotations import quat_to_mat, xyzw_to_wxyz
from dexfuture.sim.hands.mano import standalone_hand_spec

TIP_RESIDUAL_MM = 0.5  # stated bound on the fixture (exactly representable motion)
ANGLE_ERROR_RAD = 0.05


@pytest.mark.parametrize("side", ["right", "left"])
def test_torch_kinematics_matches_mj_kinematics(side):
    fk = HandKinematics.for_side(side)
    model = standalone_hand_spec(side).compile()
    data = mujoco.MjData(model)
    hand = fk.hand
    rng = np.random.default_rng(3)
    ids = [model.body(hand.body(i)).id for i in range(hand.num_links)]
    for _ in range(5):
        q = rng.uniform(hand.dof_lower, hand.dof_upper)
        quat = rng.normal(size=4)
        quat /= np.linalg.norm(quat)
        pos = rng.normal(size=3)
        adr = model.joint(hand.prefix + "wrist").qposadr[0]
        data.qpos[adr : adr + 3], data.qpos[adr + 3 : adr + 7] = pos, xyzw_to_wxyz(quat)
        for i in range(hand.num_dofs):
            data.qpos[model.joint(hand.joint(i)).qposadr[0]] = q[i]
        mujoco.mj_kinematics(model, data)
        link_pos, link_rot = fk(torch.tensor(pos), torch.tensor(quat_to_mat(quat)), torch.tensor(q))
        np.testing.assert_allclose(link_pos.numpy(), data.xpos[ids], atol=1e-12)
        np.testing.assert_allclose(link_rot.numpy(), data.xmat[ids].reshape(-1, 3, 3), atol=1e-12)


def test_joint_jacobian_matches_finite_differences():
    fk = HandKinematics.for_side("left")
    rng = np.random.default_rng(0)
    q = torch.tensor(rng.uniform(fk.hand.dof_lower, fk.hand.dof_upper))
    pos, rot = torch.tensor([0.1, 0.2, 0.3]), torch.tensor(quat_to_mat(np.array([0.2, 0.1, 0.3, 0.9]) / 0.9695))
    link_pos, link_rot = fk(pos, rot, q)
    jac = fk.joint_jacobian(link_pos, link_rot).numpy()  # (28, 3, 22)
    eps = 1e-6
    for d in range(22):
        dq = q.clone()
        dq[d] += eps
        numeric = (fk(pos, rot, dq)[0] - link_pos).numpy() / eps
        np.testing.assert_allclose(jac[..., d], numeric, atol=1e-5)


def _known_motion(side: str, frames: int, seed: int):
    fk = HandKinematics.for_side(side)
    lo, hi = fk.hand.dof_lower, fk.hand.dof_upper
    rng = np.random.default_rng(seed)
    margin = 0.1 * (hi - lo)
    q0, q1 = rng.uniform(lo + margin, hi - margin), rng.uniform(lo + margin, hi - margin)
    s = np.linspace(0, 1, frames)[:, None]
    q = q0 + (q1 - q0) * s
    pos = np.array([0.1, 0.2, 0.9]) + s * [0.05, 0.0, 0.02]
    rot = np.stack([quat_to_mat(np.array([np.sin(a / 2), 0.0, 0.0, np.cos(a / 2)])) for a in 0.6 * s[:, 0]])
    link_pos, _ = fk(torch.tensor(pos), torch.tensor(rot), torch.tensor(q))
    return fk, q, link_pos.numpy()


@pytest.mark.parametrize("side", ["right", "left"])
def test_retarget_recovers_known_angles(side):
    """Keypoints from our own hand at known angles come back within TIP_RESIDUAL_MM and ANGLE_ERROR_RAD."""
    fk, q, link_pos = _known_motion(side, 48, seed=7)
    result = Retargeter(fk)(link_pos[:, list(KEYPOINT_LINKS)])
    assert result.residual_m.shape == (48, 21)
    assert 1000 * result.residual_m[:, 16:].max() < TIP_RESIDUAL_MM
    assert np.abs(result.joint_pos - q).max() < ANGLE_ERROR_RAD
    assert 1000 * np.abs(result.link_pos - link_pos).max() < TIP_RESIDUAL_MM
    summary = result.summary_mm()
    assert summary["tip_max_mm"] < TIP_RESIDUAL_MM and set(summary["mean_mm"]) >= {"thumb_tip", "wrist"}


def test_retarget_reports_what_it_cannot_reach():
    """A keypoint moved 3 cm off the hand shows up as a residual, and the fit stays within joint limits."""
    fk, _, link_pos = _known_motion("right", 8, seed=1)
    kp = link_pos[:, list(KEYPOINT_LINKS)].copy()
    kp[:, 17] += np.array([0.0, 0.0, 0.03])  # the index tip, 3 cm off
    result = Retargeter(fk)(kp)
    assert result.residual_m[:, 17].min() > 0.005
    lo, hi = fk.hand.dof_lower, fk.hand.dof_upper
    assert np.all(result.joint_pos >= lo - 1e-9) and np.all(result.joint_pos <= hi + 1e-9)
    with pytest.raises(ValueError, match=r"keypoints must be \(T, 21, 3\)"):
        Retargeter(fk)(kp[:, :20])
