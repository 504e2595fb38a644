"""Contract test over every registered task: a valid, plausible demo that renders with hands in view."""

import mujoco
import numpy as np
import pytest

from dexfuture.data.demos.base import PHASES, record_demo
from dexfuture.data.demos.generate import make_demo, scene_config
from dexfuture.data.tasks import demo_split, get_task_info, registered_tasks
from dexfuture.sim.render import EgoRenderer

PAPER_TASKS = {
    "cut_bread", "cut_apple", "pour_mug", "wipe_board_big", "wipe_board_small", "shear_paper", "shear_paper_b",
    "stir_bowl",
}  # fmt: skip


def test_suite_is_the_papers_eight_tasks():
    assert set(registered_tasks()) == PAPER_TASKS
    assert set(registered_tasks("train")) and set(registered_tasks("heldout"))
    assert {demo_split(s) for s in range(10)} == {"train", "heldout"}


@pytest.mark.parametrize("name", sorted(PAPER_TASKS & set(registered_tasks())))
@pytest.mark.parametrize("seed", [0, 3])
def test_task_demo_is_valid_and_plausible(name, seed):
    scene, demo = make_demo(name, seed, scene_config(224))
    demo.validate()
    assert 4.0 <= demo.duration_s <= 10.0
    assert set(np.unique(demo.phase)) == set(range(len(PHASES)))  # grasp → ... → release all present
    frames, episode, report = record_demo(scene, demo)
    assert report.max_penetration_m < 0.01, f"hand–entity penetration {1000 * report.max_penetration_m:.1f} mm"
    assert report.max_attach_drift_m < 1e-6  # a held entity moves rigidly with its hand
    if get_task_info(name).verb != "pour":
        assert report.use_contact_fraction >= 0.5, "the tool must act on the object during the use phase"
    for key in ("link_pos", "link_vel", "link_uv", "entity_pos", "tip_entity_dist"):
        assert np.all(np.isfinite(frames[key])), key
    # the demo is different for a different seed (randomised placement/size/speed)
    _, other = make_demo(name, seed + 1, scene_config(224))
    assert other.num_frames != demo.num_frames or not np.allclose(other.wrist_pos[0], demo.wrist_pos[0])


@pytest.mark.parametrize("name", sorted(PAPER_TASKS & set(registered_tasks())))
def test_task_renders_hands_in_view(name):
    """Pixels at the projected link positions change when the hands are removed from the scene. The
    entities are moved out of the view in both renders: a held board hides the fingers curled behind
    it, which says nothing about the camera model."""
    scene, demo = make_demo(name, 0, scene_config(224))
    data = mujoco.MjData(scene.model)
    t = int(np.flatnonzero(demo.phase == PHASES.index("use"))[0])
    kw = dict(joint_pos=demo.joint_pos[t], entity_pos=demo.entity_pos[t] + [0, 0, 5.0], entity_quat=demo.entity_quat[t])
    with EgoRenderer(scene.model) as r:
        scene.set_configuration(data, wrist_pos=demo.wrist_pos[t], wrist_quat=demo.wrist_quat[t], **kw)
        uv = scene.project(scene.read_pose(data)["link_pos"]).reshape(-1, 2)
        with_hands = r.render(data).astype(int)
        scene.set_configuration(data, wrist_pos=demo.wrist_pos[t] + [0, 0, 5.0], wrist_quat=demo.wrist_quat[t], **kw)
        without = r.render(data).astype(int)
    px = np.floor(uv).astype(int)
    inside = (px[:, 0] >= 0) & (px[:, 0] < 224) & (px[:, 1] >= 0) & (px[:, 1] < 224)
    assert inside.mean() > 0.9, "hands must be in the egocentric view"
    diff = np.abs(with_hands[px[inside, 1], px[inside, 0]] - without[px[inside, 1], px[inside, 0]]).max(axis=1)
    assert (diff > 20).mean() > 0.6, "most links must be visible where the camera model projects them"


def test_pinch_pads_face_each_other_and_flexion_closes_them():
    """The fixed thumb-index pinch (shear_paper_b's hanging sheet): distal pads PINCH_GAP apart near
    the tips, and flexing either finger narrows the gap (the env's grasp squeeze presses them in)."""
    from dexfuture.data.demos.script import DemoScript
    from dexfuture.data.demos.tasks.common import LEFT
    from dexfuture.data.demos.tasks.helpers import PINCH_GAP, pinch_joints, pinch_pads

    scene, _ = make_demo("shear_paper_b", 0, scene_config(64))
    s = DemoScript(scene, scene.entities, task="shear_paper_b", seed=0)
    hand = scene.hands[LEFT]
    q = pinch_joints()

    def gap(joints):
        return pinch_pads(s, LEFT, joints)[2]

    thumb, index, g0, data = pinch_pads(s, LEFT, q)
    assert abs(g0 - PINCH_GAP) < 1e-4  # the joint angles are rounded to 1 mrad
    for finger, pad in (("thumb", thumb), ("index", index)):
        assert np.linalg.norm(pad - data.site(f"{hand.prefix}{finger}_tip").xpos) < 0.01  # pad, not knuckle
        flex = np.array([float(n.startswith(f"j_{finger}")) for n in hand.dof_names]) * hand.flexion_mask
        assert gap(q + 0.05 * flex) < g0 - 0.001, finger
