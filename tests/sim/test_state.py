"""The batched state reader equals the per-env Scene readers bit for bit, on every task's scene."""

import mujoco
import numpy as np
import pytest

from dexfuture.data.demos.generate import make_demo, scene_config
from dexfuture.data.tasks import registered_tasks
from dexfuture.sim.physics import BatchedSim, drive_wrench, is_unstable, weld_forces
from dexfuture.sim.state import StateBuffers
from dexfuture.targets import LiveState


@pytest.fixture(scope="module", params=["impedance", "wrench"])
def stepped(request):
    """One scene of every task (different entity counts and geoms), held near its demo and stepped a while."""
    scenes, demos = [], []
    for k, task in enumerate(registered_tasks()):
        scene, demo = make_demo(task, k, scene_config(64))
        if request.param == "wrench":
            from dataclasses import replace

            from dexfuture.sim.scene import Scene

            scene = Scene(scene.entities, replace(scene.config, wrist_drive="wrench"))
        scenes.append(scene)
        demos.append(demo)
    sim = BatchedSim(scenes, num_threads=2)
    buffers = StateBuffers(scenes)
    t = 30
    for s, d, dm in zip(scenes, sim.datas, demos):
        s.set_configuration(d, wrist_pos=dm.wrist_pos[t], wrist_quat=dm.wrist_quat[t], joint_pos=dm.joint_pos[t],
                            entity_pos=dm.entity_pos[t], entity_quat=dm.entity_quat[t])  # fmt: skip
    fingers = np.stack([dm.joint_pos[t] + 0.1 for dm in demos])
    rng = np.random.default_rng(0)
    for _ in range(5):
        if request.param == "impedance":
            goal = (np.stack([dm.wrist_pos[t] for dm in demos]) + rng.normal(0, 0.01, (len(demos), 2, 3)),
                    np.stack([dm.wrist_quat[t] for dm in demos]))  # fmt: skip
            sim.step(fingers, wrist_goal=goal, after=buffers.capture)
        else:
            sim.step(fingers, wrist_wrench=rng.normal(0, 1.0, (len(demos), 2, 6)), after=buffers.capture)
    yield scenes, sim, buffers
    sim.close()


def test_live_state_equals_the_scene_readers(stepped):
    scenes, sim, buffers = stepped
    live = buffers.live_state()
    for i, (s, d) in enumerate(zip(scenes, sim.datas)):
        one = LiveState.from_frames({**s.read_pose(d, anchors=False), **s.read_velocities(d)})
        for name in LiveState.fields():
            np.testing.assert_array_equal(getattr(live, name)[i], getattr(one, name), err_msg=f"{name}, env {i}")
        np.testing.assert_array_equal(buffers.joint_pos()[i], d.qpos[s.joint_qpos_adr])
        np.testing.assert_array_equal(buffers.joint_vel()[i], d.qvel[s.joint_dof_adr])


def test_tip_distances_power_wrench_and_stability_equal_the_scene_readers(stepped):
    scenes, sim, buffers = stepped
    tips = buffers.tip_entity_distances()
    power = buffers.finger_power()
    wrench = buffers.drive_wrench()
    assert np.any(tips < 0.2), "some fingertip should be near its entity"
    for i, (s, d) in enumerate(zip(scenes, sim.datas)):
        np.testing.assert_array_equal(tips[i], s.tip_entity_distances(d, max_dist=0.2), err_msg=f"env {i}")
        tau = d.actuator_force[s.actuator_ids]
        np.testing.assert_array_equal(power[i], np.abs(tau * d.qvel[s.joint_dof_adr]).sum(-1))
        np.testing.assert_array_equal(wrench[i], drive_wrench(s, d))
        if s.wrist_weld_ids is not None:  # the direct read of rows 0..11 equals the lookup by constraint id
            np.testing.assert_array_equal(wrench[i], weld_forces(d, s.wrist_weld_ids, only_welds=False))
        mass = [s.entity_mass[h] if h < s.num_entities else 0.0 for h in range(2)]
        np.testing.assert_array_equal(buffers.entity_mass()[i], mass)
    if scenes[0].config.wrist_drive == "impedance":
        assert np.abs(wrench).max() > 0, "the impedance drive should be pushing"
    assert not buffers.unstable().any()
    d = sim.datas[3]
    d.qvel[0] = np.nan
    buffers.capture(3, d)
    assert buffers.unstable().tolist() == [is_unstable(x) for x in sim.datas]


def test_a_smaller_scene_replacing_a_larger_one_leaves_no_stale_padding():
    scenes = [make_demo(task, 0, scene_config(64))[0] for task in registered_tasks()]
    size = [len(s._tip_query[0]) for s in scenes]
    big, small = scenes[int(np.argmax(size))], scenes[int(np.argmin(size))]
    assert len(big._tip_query[0]) > len(small._tip_query[0])  # scenes differ in their entities' geoms
    buffers = StateBuffers([big])
    d = mujoco.MjData(big.model)
    mujoco.mj_forward(big.model, d)
    buffers.capture(0, d)
    buffers.set_scene(0, small)
    d2 = mujoco.MjData(small.model)
    mujoco.mj_forward(small.model, d2)
    buffers.capture(0, d2)
    one = LiveState.from_frames({**small.read_pose(d2, anchors=False), **small.read_velocities(d2)})
    live = buffers.live_state()
    for name in LiveState.fields():
        np.testing.assert_array_equal(getattr(live, name)[0], getattr(one, name), err_msg=name)
    np.testing.assert_array_equal(buffers.tip_entity_distances()[0], small.tip_entity_distances(d2, max_dist=0.2))
    assert buffers.unstable().tolist() == [False]


def test_replace_reuses_freed_mjdata_and_keeps_at_most_one_spare_per_slot():
    scenes = [make_demo(task, 0, scene_config(64))[0] for task in registered_tasks()[:4]]
    sim = BatchedSim(scenes[:2], num_threads=1)
    first = sim.datas[0]
    mujoco.mj_step(scenes[0].model, first)
    sim.replace(0, scenes[2])  # slot 0's data is kept for scene 0's model
    assert sim.datas[0] is not first
    data = sim.replace(1, scenes[0])  # ... and handed to the next slot that gets scene 0, reset
    assert data is first and sim.datas[1] is first and data.time == 0.0 and not data.qvel.any()
    for k in range(8):  # churn through the scenes: the pool never holds more than one spare per slot
        sim.replace(k % 2, scenes[k % 4])
        assert sum(len(v) for _, v in sim._spare.values()) <= len(sim.scenes)
    sim.close()
