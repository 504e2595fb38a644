"""The egocentric camera sees the whole workspace: every hand link and entity anchor of every task's demo
stays inside the image, the frame has no black void, and the backdrop that fills it is visual only."""

import mujoco
import numpy as np
import pytest

from dexfuture.data.demos.base import record_demo
from dexfuture.data.demos.generate import make_demo, scene_config
from dexfuture.data.tasks import registered_tasks
from dexfuture.sim.camera import Camera, in_image
from dexfuture.sim.render import EgoRenderer
from dexfuture.sim.scene import BACKDROP_BODY, build_spec

MARGIN_PX = 4.0  # at 224 px: a link sphere or fingertip centred this far in is still mostly visible


def test_in_image_margin_and_depth():
    cam = Camera(pos=(0.0, 0.0, 1.0), look_at=(1.0, 0.0, 1.0), fovy_deg=90.0, width=100, height=100)
    k, e = cam.intrinsics, cam.extrinsics
    # optical axis; 0.96 of the half-width to the right (u = 98); behind the camera; an edge point
    pts = np.array([[2.0, 0.0, 1.0], [1.0, -0.96, 1.0], [-2.0, 0.0, 1.0], [1.0, -0.90, 1.0]])
    np.testing.assert_array_equal(in_image(pts, k, e, width=100, height=100), [True, True, False, True])
    np.testing.assert_array_equal(in_image(pts, k, e, width=100, height=100, margin_px=4.0), [True, False, False, True])


@pytest.mark.parametrize("task", registered_tasks())
def test_hands_and_entities_stay_in_frame(task):
    """All 2×28 hand links, every valid entity's anchors and origin, every frame, with the intrinsics and
    extrinsics stored in the recorded frames."""
    scene, demo = make_demo(task, 0, scene_config(224))
    frames, episode, _ = record_demo(scene, demo)
    valid = episode["entity_valid"]
    t_len = demo.num_frames
    points = np.concatenate(
        [
            frames["link_pos"].reshape(t_len, -1, 3),
            frames["anchor_pos"][:, valid].reshape(t_len, -1, 3),
            frames["entity_pos"][:, valid],
        ],
        axis=1,
    )
    cam = scene.config.camera
    inside = np.stack([
        in_image(points[t], frames["cam_intrinsics"][t], frames["cam_extrinsics"][t],
                 width=cam.width, height=cam.height, margin_px=MARGIN_PX)
        for t in range(t_len)
    ])  # fmt: skip
    bad_frames = np.flatnonzero(~inside.all(axis=1))
    assert not len(bad_frames), f"{task}: {len(bad_frames)}/{t_len} frames have points outside, first {bad_frames[:5]}"


def test_rendered_frame_has_no_black_region():
    """The raised-hand task, mid-demo, at 64 px: every row (the top rows looked into void before the
    backdrop) is lit, and almost no pixel is near-black."""
    scene, demo = make_demo("shear_paper_b", 0, scene_config(64))
    data = mujoco.MjData(scene.model)
    t = demo.num_frames // 2
    scene.set_configuration(
        data, wrist_pos=demo.wrist_pos[t], wrist_quat=demo.wrist_quat[t], joint_pos=demo.joint_pos[t],
        entity_pos=demo.entity_pos[t], entity_quat=demo.entity_quat[t],
    )  # fmt: skip
    with EgoRenderer(scene.model, height=64, width=64) as renderer:
        img = renderer.render(data)
    near_black = img.max(axis=2) < 25
    row_black_fraction = near_black.mean(axis=1)
    assert row_black_fraction.max() < 0.05, f"rows with black: {np.flatnonzero(row_black_fraction >= 0.05)}"
    assert img[:8].mean() > 80  # the top rows show the wall, not void
    assert near_black.mean() < 0.01


def test_backdrop_is_visual_only():
    """Scene with and without the backdrop body: same ids for every other body and geom, and a physics
    rollout under random finger commands gives bit-identical qpos and qvel."""
    scene, demo = make_demo("pour_mug", 0, scene_config(64))
    spec = build_spec(scene.entities, scene.config)
    spec.delete(spec.body(BACKDROP_BODY))
    bare = spec.compile()
    full = scene.model
    assert full.nbody == bare.nbody + 1 and full.ngeom > bare.ngeom
    assert (full.nq, full.nv, full.nu, full.neq) == (bare.nq, bare.nv, bare.nu, bare.neq)
    assert [full.geom(i).name for i in range(bare.ngeom)] == [bare.geom(i).name for i in range(bare.ngeom)]
    assert [full.body(i).name for i in range(bare.nbody)] == [bare.body(i).name for i in range(bare.nbody)]
    added = np.flatnonzero(full.geom_bodyid == full.body(BACKDROP_BODY).id)
    assert added.min() == bare.ngeom  # appended after every existing geom
    assert np.all(full.geom_contype[added] == 0) and np.all(full.geom_conaffinity[added] == 0)
    assert full.body_subtreemass[0] == bare.body_subtreemass[0]

    t = demo.num_frames // 2
    start = mujoco.MjData(full)
    scene.set_configuration(
        start, wrist_pos=demo.wrist_pos[t], wrist_quat=demo.wrist_quat[t], joint_pos=demo.joint_pos[t],
        entity_pos=demo.entity_pos[t], entity_quat=demo.entity_quat[t],
    )  # fmt: skip
    trajectories = []
    for model in (bare, full):
        data = mujoco.MjData(model)
        data.qpos[:], data.mocap_pos[:], data.mocap_quat[:] = start.qpos, start.mocap_pos, start.mocap_quat
        mujoco.mj_forward(model, data)
        rng = np.random.default_rng(0)
        states = []
        for _ in range(120):
            data.ctrl[:] = data.ctrl + rng.normal(scale=0.05, size=model.nu)
            mujoco.mj_step(model, data)
            states.append(np.concatenate([data.qpos, data.qvel]))
        trajectories.append(np.array(states))
    np.testing.assert_array_equal(trajectories[0], trajectories[1])


def test_render_after_kinematics_only_uses_the_camera_pose():
    """A pose written with ``forward=False`` (kinematics only) renders the same frame as after mj_forward."""
    scene, demo = make_demo("cut_bread", 0, scene_config(64))
    images = []
    with EgoRenderer(scene.model, height=64, width=64) as renderer:
        for forward in (False, True):
            data = mujoco.MjData(scene.model)
            scene.set_configuration(
                data, wrist_pos=demo.wrist_pos[0], wrist_quat=demo.wrist_quat[0], joint_pos=demo.joint_pos[0],
                entity_pos=demo.entity_pos[0], entity_quat=demo.entity_quat[0], forward=forward,
            )  # fmt: skip
            images.append(renderer.render(data))
    np.testing.assert_array_equal(images[0], images[1])
