"""Hand–entity contact reading, and physical grasps at reset: fingers on the surface, grips of a few × the weight."""

import mujoco
import numpy as np
import pytest

from dexfuture.data.demos.base import record_demo
from dexfuture.data.demos.generate import make_demo, scene_config
from dexfuture.data.demos.tasks import registered_generators
from dexfuture.sim.contacts import ContactReader
from dexfuture.sim.physics import settle_reference_frame, squeezed_fingers

MAX_DEPTH_M = 0.002  # deepest hand–entity penetration allowed after the reset's settling
MAX_GRIP_N = 30.0  # summed normal force of a hand on its entity
MAX_GRIP_RATIO = 30.0  # … and that force over the entity's weight
# a tool gripped for its use (the brush, the spoon: DemoScript.grasp's squeeze) is held against the board's or the
# bowl's push, not its weight: its grip is bounded in N only (a firm human tool grip, tens of N)
MAX_USE_GRIP_N = 50.0
MIN_LIFTED_RATIO = 0.95  # a hand holding its entity off the table presses about its weight or more (a sheet
# lying on the palm-up fingers, shear_paper, is carried by normal forces of 0.99 × its weight)


def _settled(scene, frames, t: int) -> mujoco.MjData:
    """Reference frame ``t`` written and settled the way the env and the floor start an episode, at rest."""
    data = mujoco.MjData(scene.model)
    targets = squeezed_fingers(scene, frames["joint_pos"][t])
    settle_reference_frame(scene, data, frames, t, targets)
    data.ctrl[scene.actuator_ids.reshape(-1)] = targets.reshape(-1)
    mujoco.mj_forward(scene.model, data)
    return data


def test_contact_reader_matches_mujoco():
    scene, demo = make_demo("cut_bread", 0, scene_config(64))
    frames, _, _ = record_demo(scene, demo)
    data = _settled(scene, frames, 0)
    contacts = ContactReader(scene).read(data)
    assert len(contacts.depth_m) > 0
    knife = set(scene.entity_geoms(0).tolist())
    right = set(np.flatnonzero(np.isin(scene.model.geom_bodyid, scene.hand_body_ids[0])).tolist())
    total, depths, f = 0.0, [], np.zeros(6)
    for i, c in enumerate(data.contact[: data.ncon]):
        if {c.geom1, c.geom2} & knife and {c.geom1, c.geom2} & right:
            mujoco.mj_contactForce(scene.model, data, i, f)
            total += f[0]
            depths.append(-c.dist)
    np.testing.assert_allclose(contacts.grip_force_n[0, 0], total)
    np.testing.assert_allclose(np.sort(contacts.depth_m[(contacts.hand == 0) & (contacts.slot == 0)]), np.sort(depths))
    weight = scene.model.body_subtreemass[scene.entity_body_ids[0]] * 9.81
    np.testing.assert_allclose(contacts.grip_ratio[0, 0], total / weight)
    force, ratio = contacts.own_grip()
    assert force[0] == contacts.grip_force_n[0, 0] and ratio[1] == contacts.grip_ratio[1, 1]
    assert contacts.max_depth_m() >= contacts.max_depth_m(hand=1) >= 0.0


@pytest.mark.parametrize("task", registered_generators())
def test_reset_grasps_press_on_the_surface(task):
    """At frame 0 and at the first frame each hand holds its entity, after the reset's settling: no
    finger more than 2 mm inside a tool or object (measured: 0.2–1.4 mm, seed 0; with the 0.15 rad
    uniform squeeze and entities pinned during the settling it was 2–8 mm), and each holding hand grips
    with at most 30 N and 30 × its entity's weight, at least once the weight if the entity is off the
    table (measured 1.2–13 ×; before: up to 55 N, 700 × on the scissors). A grip squeezed for its tool's use
    presses at most 50 N (measured 22–45 N: 31–56 × the weight of a 40–150 g brush or spoon)."""
    scene, demo = make_demo(task, 0, scene_config(64))
    frames, _, _ = record_demo(scene, demo)
    reader = ContactReader(scene)
    table = scene.model.geom("table").id
    first_hold = [int(np.flatnonzero(demo.attached[:, h])[0]) for h in range(2)]
    for t in sorted({0, *first_hold}):
        data = _settled(scene, frames, t)
        contacts = reader.read(data)
        assert contacts.max_depth_m() <= MAX_DEPTH_M, (task, t, contacts.max_depth_m())
        force, ratio = contacts.own_grip()
        for h in np.flatnonzero(demo.attached[t]):
            if demo.params["grasp_press"][h]["squeeze_rad"] > 0.0:
                assert force[h] <= MAX_USE_GRIP_N, (task, t, h, force[h])
            else:
                assert force[h] <= MAX_GRIP_N and ratio[h] <= MAX_GRIP_RATIO, (task, t, h, force[h], ratio[h])
            gap = min(
                mujoco.mj_geomDistance(scene.model, data, int(g), table, 0.05, np.zeros(6))
                for g in scene.entity_geoms(h)
            )
            if gap > 0.005:
                assert ratio[h] >= MIN_LIFTED_RATIO, (task, t, h, ratio[h])
