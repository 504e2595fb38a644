import mujoco
import numpy as np
import pytest

from dexfuture.sim.hands import get_hand, registered_hands
from dexfuture.sim.hands.mano import LEVEL1_LINKS, LEVEL2_LINKS, standalone_hand_spec


@pytest.fixture(scope="module", params=["right", "left"])
def hand_model(request):
    side = request.param
    model = standalone_hand_spec(side).compile()
    return side, get_hand("mano", side), model


def test_registry():
    assert "mano" in registered_hands()
    with pytest.raises(KeyError, match="unknown hand"):
        get_hand("nope", "right")
    with pytest.raises(ValueError):
        get_hand("mano", "middle")


def test_topology(hand_model):
    side, hand, model = hand_model
    assert hand.num_links == 28 and hand.num_dofs == 22
    assert model.nbody == 1 + 28  # world + links
    assert model.nu == 22 and model.nv == 6 + 22
    for i in range(28):
        model.body(hand.body(i))  # every link is a body of the compiled model
    hinges = [j for j in range(model.njnt) if model.jnt_type[j] == mujoco.mjtJoint.mjJNT_HINGE]
    assert len(hinges) == 22
    tips = hand.tip_indices
    assert tips == (27, 5, 10, 20, 15)
    for t in tips:  # fingertips are fixed bodies (no joint)
        assert model.body_jntnum[model.body(hand.body(t)).id] == 0
    assert set(LEVEL1_LINKS).isdisjoint(LEVEL2_LINKS) and not set(tips) & set(LEVEL1_LINKS + LEVEL2_LINKS)
    assert len(hand.non_tip_links) == 22


def test_limits_compiled_in_radians(hand_model):
    _, hand, model = hand_model
    for i in range(22):
        j = model.joint(hand.joint(i))
        np.testing.assert_allclose(j.range, [hand.dof_lower[i], hand.dof_upper[i]], atol=1e-9)
        assert hand.dof_lower[i] < hand.dof_upper[i]


def test_adult_proportions():
    model = standalone_hand_spec("right").compile()
    data = mujoco.MjData(model)
    mujoco.mj_kinematics(model, data)
    hand = get_hand("mano", "right")
    wrist = data.xpos[model.body(hand.body(0)).id]
    middle_tip = data.xpos[model.body(hand.body(10)).id]
    assert 0.17 < np.linalg.norm(middle_tip - wrist) < 0.21  # wrist → middle tip of an adult hand
    assert 0.25 < model.body_subtreemass[model.body(hand.body(0)).id] < 0.6  # kg


def _link_positions(side: str, joint_pos: np.ndarray) -> np.ndarray:
    model = standalone_hand_spec(side).compile()
    data = mujoco.MjData(model)
    hand = get_hand("mano", side)
    data.qpos[[model.joint(hand.joint(i)).qposadr[0] for i in range(22)]] = joint_pos
    mujoco.mj_kinematics(model, data)
    return np.stack([data.xpos[model.body(hand.body(i)).id] for i in range(28)])


def test_mirror_symmetric_kinematics():
    hand = get_hand("mano", "right")
    rng = np.random.default_rng(0)
    for _ in range(5):
        q = rng.uniform(hand.dof_lower, hand.dof_upper)
        right = _link_positions("right", q)
        left = _link_positions("left", q)
        np.testing.assert_allclose(left, right * [1, 1, -1], atol=1e-9)


def test_position_actuator_tracks_target():
    model = standalone_hand_spec("right").compile()
    model.opt.gravity[:] = 0
    data = mujoco.MjData(model)
    hand = get_hand("mano", "right")
    k = hand.dof_names.index("j_index2")
    data.ctrl[k] = 1.0
    for _ in range(1500):
        mujoco.mj_step(model, data)
    assert abs(data.qpos[model.joint(hand.joint(k)).qposadr[0]] - 1.0) < 0.05
