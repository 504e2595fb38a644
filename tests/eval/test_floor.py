from dataclasses import replace

import mujoco
import numpy as np
import pytest

from dexfuture.data.demos.base import record_demo
from dexfuture.data.demos.generate import make_demo, scene_config
from dexfuture.eval.floor import live_state, replay_pd
from dexfuture.geometry.rotations import quat_mul
from dexfuture.sim.physics import (
    GRASP_SQUEEZE,
    BatchedSim,
    apply_controls,
    control_step,
    settle_grasp,
    sync_kinematics,
    wrist_pd_wrench,
)  # fmt: skip


def test_floor_replay_gives_finite_metrics():
    scene, demo = make_demo("cut_bread", 0, scene_config(64))
    frames, _, _ = record_demo(scene, demo)
    meta = {"task": "cut_bread", "seed": 0, "entities": [e.to_json() for e in scene.entities]}
    row = replay_pd(frames, meta)
    assert row["steps"] >= 9  # survives the grace period from a grasp that starts in contact
    for k in ("E_t", "E_r", "E_j", "E_ft"):
        assert np.isfinite(row[k]) and row[k] >= 0
    assert not row["unstable"]


@pytest.mark.parametrize(
    "task, seeds",
    [
        ("cut_bread", (0, 1)),
        ("cut_apple", (0, 1)),
        ("pour_mug", (0, 1)),
        ("shear_paper_b", (2, 4)),
        ("wipe_board_big", (2, 5)),  # the flat board; the brush slips out during the wipe on most other seeds
    ],
)
def test_tool_grasps_hold_through_the_lift_in_physics(task, seeds):
    """Regression for grasps that did not hold in physics (knife picked off the table, mug held by
    three fingertips, hanging sheet touched by one pad first and knocked out, tilted board pivoting
    out of its edge grip: all slipped out at the first steps or the lift): with the grasps as they
    are now the PD floor carries tool and object through the whole demo on these seeds (survival;
    not every seed of every task: docs/suite.md has the floor's rates)."""
    for seed in seeds:
        scene, demo = make_demo(task, seed, scene_config(64))
        frames, _, _ = record_demo(scene, demo)
        row = replay_pd(frames, {"task": task, "seed": seed, "entities": [e.to_json() for e in scene.entities]})
        assert row["survived"], (task, seed, row["failed_at"], row["frames"])


def _hands_raised(wrist_drive: str):
    """cut_bread seed 0 with both hands 10 cm above their grasps (holding nothing)."""
    scene, demo = make_demo("cut_bread", 0, replace(scene_config(64), wrist_drive=wrist_drive))
    data = mujoco.MjData(scene.model)
    scene.set_configuration(
        data, wrist_pos=demo.wrist_pos[0] + [0, 0, 0.1], wrist_quat=demo.wrist_quat[0], joint_pos=demo.joint_pos[0],
        entity_pos=demo.entity_pos[0], entity_quat=demo.entity_quat[0],
    )  # fmt: skip
    return scene, demo, data


def test_wrist_pd_holds_a_pose_against_gravity():
    scene, demo, data = _hands_raised("wrench")
    target = demo.wrist_pos[0] + [0.02, 0.0, 0.12]
    zero = np.zeros((2, 3))
    for _ in range(240):  # 0.5 s
        w = wrist_pd_wrench(scene, data, target, demo.wrist_quat[0], zero, zero)
        apply_controls(scene, data, demo.joint_pos[0], w)
        mujoco.mj_step(scene.model, data)
    sync_kinematics(scene.model, data)
    state = live_state(scene, data)
    np.testing.assert_allclose(state.wrist_pos, target, atol=0.005)


def test_impedance_drive_reaches_a_goal_pose():
    scene, demo, data = _hands_raised("impedance")
    goal = demo.wrist_pos[0] + [0.02, 0.0, 0.12]
    turn = np.array([0.0, 0.0, np.sin(0.15), np.cos(0.15)])  # 0.3 rad about z
    goal_quat = np.stack([quat_mul(turn, q) for q in demo.wrist_quat[0]])
    for _ in range(30):  # 0.5 s of control steps
        scene.set_wrist_goal(data, goal, goal_quat)
        apply_controls(scene, data, demo.joint_pos[0], np.zeros((2, 6)))
        mujoco.mj_step(scene.model, data, scene.config.physics_substeps)
    sync_kinematics(scene.model, data)
    state = live_state(scene, data)
    np.testing.assert_allclose(state.wrist_pos, goal, atol=0.003)
    for q, g in zip(state.wrist_quat, goal_quat):
        assert abs(abs(np.dot(q, g)) - 1) < 1e-4


def test_batched_sim_matches_sequential():
    scenes = [make_demo("cut_bread", s, replace(scene_config(64), wrist_drive="wrench"))[0] for s in range(3)]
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


def test_batched_sim_drives_impedance_goals():
    scenes = [make_demo("stir_bowl", s, scene_config(64))[0] for s in range(2)]
    sim = BatchedSim(scenes, num_threads=2)
    ref = [mujoco.MjData(s.model) for s in scenes]
    goal_pos = np.stack([d.xpos[s.wrist_body_ids] + [0.0, 0.0, 0.01] for s, d in zip(scenes, sim.datas)])
    goal_quat = np.tile([0.0, 0.0, 0.0, 1.0], (2, 2, 1))
    fingers = np.zeros((2, 2, 22))
    for _ in range(3):
        sim.step(fingers, wrist_goal=(goal_pos, goal_quat))
        for i, (s, d) in enumerate(zip(scenes, ref)):
            s.set_wrist_goal(d, goal_pos[i], goal_quat[i])
            apply_controls(s, d, fingers[i], np.zeros((2, 6)))
            mujoco.mj_step(s.model, d, s.config.physics_substeps)
    for d_sim, d_ref in zip(sim.datas, ref):
        np.testing.assert_array_equal(d_sim.qpos, d_ref.qpos)
    with pytest.raises(ValueError, match="exactly one"):
        sim.step(fingers)
    sim.close()


def _held_start(settle_steps: int):
    """shear_paper_b seed 2 at frame 0 (scissors and hanging sheet both in hand), settled or not."""
    cfg = replace(scene_config(64), grasp_settle_steps=settle_steps)
    scene, demo = make_demo("shear_paper_b", 2, cfg)
    data = mujoco.MjData(scene.model)
    scene.set_configuration(
        data, wrist_pos=demo.wrist_pos[0], wrist_quat=demo.wrist_quat[0], joint_pos=demo.joint_pos[0],
        entity_pos=demo.entity_pos[0], entity_quat=demo.entity_quat[0],
    )  # fmt: skip
    squeeze = GRASP_SQUEEZE * np.stack([h.flexion_mask for h in scene.hands])
    fingers = demo.joint_pos[0] + squeeze
    written = data.qpos.copy()
    settle_grasp(scene, data, fingers, settle_steps)
    return scene, demo, data, fingers, written


def _grip_force(scene, data, slot: int) -> float:
    """Total normal contact force (N) between the hands and the entity in ``slot``."""
    ent = set(scene.entity_geoms(slot).tolist())
    total, f = 0.0, np.zeros(6)
    for i, c in enumerate(data.contact[: data.ncon]):
        if (c.geom1 in ent) != (c.geom2 in ent):
            mujoco.mj_contactForce(scene.model, data, i, f)
            total += abs(f[0])
    return total


def test_settle_grasp_preloads_held_tools_with_the_palms_in_place():
    scene, demo, data, fingers, written = _held_start(24)
    for a in scene.wrist_qpos_adr:  # palms exactly where the frame put them, everything at rest
        np.testing.assert_array_equal(data.qpos[a : a + 7], written[a : a + 7])
    assert np.all(data.qvel == 0.0)
    mujoco.mj_forward(scene.model, data)
    # the settled grasps carry load (the entities are free under gravity and settle into their grips)
    for slot in (0, 1):
        assert _grip_force(scene, data, slot) > 0.2, slot
    _, _, raw, _, _ = _held_start(0)
    # and over the first control steps the tools stay near the reference, the hanging sheet nearer than
    # from the unsettled start (zero-residual fingers, wrists at the reference)
    drops = []
    for d in (data, raw):
        for _ in range(8):
            control_step(scene, d, fingers, wrist_goal=(demo.wrist_pos[0], demo.wrist_quat[0]))
        drops.append(np.linalg.norm(d.xpos[scene.entity_body_ids] - demo.entity_pos[0], axis=-1))
    assert np.all(drops[0] < 0.008) and drops[0][1] < 0.7 * drops[1][1], drops  # measured: 2.5, 6.1 vs 12.8 mm
