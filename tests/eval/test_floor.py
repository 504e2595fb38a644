import mujoco
import numpy as np

from dexfuture.data.demos.base import record_demo
from dexfuture.data.demos.generate import make_demo, scene_config
from dexfuture.eval.floor import live_state, replay_pd
from dexfuture.sim.physics import BatchedSim, apply_controls, sync_kinematics, wrist_pd_wrench


def test_floor_replay_gives_finite_metrics():
    scene, demo = make_demo("cut_bread", 0, scene_config(64))
    frames, _, _ = record_demo(scene, demo)
    meta = {"task": "cut_bread", "seed": 0, "entities": [e.to_json() for e in scene.entities]}
    row = replay_pd(frames, meta)
    assert row["steps"] >= 9  # survives the grace period from a grasp that starts in contact
    for k in ("E_t", "E_r", "E_j", "E_ft"):
        assert np.isfinite(row[k]) and row[k] >= 0
    assert not row["unstable"]


def test_wrist_pd_holds_a_pose_against_gravity():
    scene, demo = make_demo("cut_bread", 0, scene_config(64))
    data = mujoco.MjData(scene.model)
    scene.set_configuration(
        data, wrist_pos=demo.wrist_pos[0] + [0, 0, 0.1], wrist_quat=demo.wrist_quat[0], joint_pos=demo.joint_pos[0],
        entity_pos=demo.entity_pos[0], entity_quat=demo.entity_quat[0],
    )  # fmt: skip
    target = demo.wrist_pos[0] + [0.02, 0.0, 0.12]
    zero = np.zeros((2, 3))
    for _ in range(240):  # 0.5 s
        w = wrist_pd_wrench(scene, data, target, demo.wrist_quat[0], zero, zero)
        apply_controls(scene, data, demo.joint_pos[0], w)
        mujoco.mj_step(scene.model, data)
    sync_kinematics(scene.model, data)
    state = live_state(scene, data)
    np.testing.assert_allclose(state.wrist_pos, target, atol=0.005)


def test_batched_sim_matches_sequential():
    scenes = [make_demo("cut_bread", s, scene_config(64))[0] for s in range(3)]
    sim = BatchedSim(scenes, num_threads=2)
    ref = [mujoco.MjData(s.model) for s in scenes]
    rng = np.random.default_rng(0)
    for _ in range(5):
        fingers = rng.uniform(0, 0.5, size=(3, 2, 22))
        wrench = rng.normal(scale=0.5, size=(3, 2, 6))
        sim.step(fingers, wrench)
        for i, (s, d) in enumerate(zip(scenes, ref)):
            apply_controls(s, d, fingers[i], wrench[i])
            for _ in range(s.config.physics_substeps):
                mujoco.mj_step(s.model, d)
    for d_sim, d_ref in zip(sim.datas, ref):
        np.testing.assert_array_equal(d_sim.qpos, d_ref.qpos)
    sim.close()
