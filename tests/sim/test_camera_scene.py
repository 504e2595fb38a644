import mujoco
import numpy as np
import pytest

from dexfuture.geometry.rotations import quat_rotate
from dexfuture.sim.camera import Camera, camera_depth, project_points
from dexfuture.sim.entities import EntitySpec, Primitive, bps_basis
from dexfuture.sim.render import EgoRenderer
from dexfuture.sim.scene import TABLE_TOP_Z, Scene, SceneConfig


def _entities():
    tool = EntitySpec("stick", "tool", (Primitive("capsule", (0.012, 0.05), role="handle"),), mass=0.1)
    obj = EntitySpec("block", "object", (Primitive("box", (0.04, 0.03, 0.02), rgba=(0.9, 0.1, 0.1, 1)),), mass=0.2)
    return [tool, obj]


@pytest.fixture(scope="module")
def scene():
    return Scene(_entities())


def test_projection_of_known_points():
    cam = Camera(pos=(0.0, 0.0, 1.0), look_at=(1.0, 0.0, 1.0), fovy_deg=90.0, width=200, height=100)
    k, e = cam.intrinsics, cam.extrinsics
    assert np.allclose(k[0, 0], 50.0)  # f = (H/2) / tan(45°)
    uv = project_points(np.array([[2.0, 0.0, 1.0], [2.0, -1.0, 1.5]]), k, e)
    np.testing.assert_allclose(uv[0], [100.0, 50.0])  # optical axis → principal point
    # 1 m right (−y world for a camera looking along +x), 0.5 m up, 2 m ahead → u = 100 + 50·0.5, v = 50 − 50·0.25
    np.testing.assert_allclose(uv[1], [125.0, 37.5])
    assert camera_depth(np.array([3.0, 0.0, 1.0]), e) == pytest.approx(3.0)


def test_render_matches_projection():
    """A red ball rendered alone: its pixel centroid is where the camera model projects its centre."""
    tool = _entities()[0]
    ball = EntitySpec("ball", "object", (Primitive("sphere", (0.02,), rgba=(0.9, 0.1, 0.1, 1)),), mass=0.1)
    scene = Scene([tool, ball])
    data = mujoco.MjData(scene.model)
    far = np.array([[5.0, -5.0, 3.0], [5.0, 5.0, 3.0]])
    centre = np.array([0.15, -0.05, TABLE_TOP_Z + 0.02])
    scene.set_configuration(
        data, wrist_pos=far, wrist_quat=np.tile([0, 0, 0, 1.0], (2, 1)), joint_pos=np.zeros((2, 22)),
        entity_pos=np.array([[5.0, 0, 3.0], centre]), entity_quat=np.tile([0, 0, 0, 1.0], (2, 1)),
    )  # fmt: skip
    with EgoRenderer(scene.model) as r:
        img = r.render(data).astype(int)
    red = (img[..., 0] > 150) & (img[..., 1] < 80) & (img[..., 2] < 80)
    assert red.sum() > 30
    v, u = np.nonzero(red)
    uv = scene.project(centre)
    # the visible top face biases the centroid up slightly; 3 px at 224 px is well within a link radius
    assert abs(u.mean() + 0.5 - uv[0]) < 1.5 and abs(v.mean() + 0.5 - uv[1]) < 1.5  # shading biases v


def test_entity_slots_bps_anchors(scene):
    assert scene.entity_valid.tolist() == [True, True, False, False]
    assert scene.entity_type[:2].tolist() == [0, 1]
    assert scene.entity_bps.shape == (4, 128) and np.all(scene.entity_bps[:2] > 0)
    assert np.all(scene.entity_bps[2:] == 0)
    assert bps_basis().shape == (128, 3) and np.linalg.norm(bps_basis(), axis=1).max() <= 0.2
    # deterministic anchors/BPS, and anchors lie on the surface of the box
    again = Scene(_entities())
    np.testing.assert_array_equal(again.entity_anchors_local, scene.entity_anchors_local)
    np.testing.assert_array_equal(again.entity_bps, scene.entity_bps)
    a = scene.entity_anchors_local[1]
    on_face = np.isclose(np.abs(a), [0.04, 0.03, 0.02], atol=1e-6).any(axis=1)
    assert on_face.all()
    # BPS of a box: basis point at the centre would be 0.02 m from the surface; check a known point
    e = _entities()[1]
    assert e.bps().min() >= 0


def _posed(scene):
    """Hands 0.9 m up, tool and object at known positions (entity 1 box centred at (0.2, 0.1, 1.0))."""
    data = mujoco.MjData(scene.model)
    scene.set_configuration(
        data, wrist_pos=np.array([[0.0, -0.2, 0.9], [0.0, 0.2, 0.9]]), wrist_quat=np.tile([0, 0, 0, 1.0], (2, 1)),
        joint_pos=np.zeros((2, 22)), entity_pos=np.array([[0.1, -0.1, 1.0], [0.2, 0.1, 1.0]]),
        entity_quat=np.tile([0, 0, 0, 1.0], (2, 1)),
    )  # fmt: skip
    return data


def test_state_extraction_velocities_match_finite_differences():
    # free palms (no drive force in the step) and a fine step, so one-step finite differences are accurate
    scene = Scene(_entities(), SceneConfig(wrist_drive="wrench", physics_substeps=8))
    data = _posed(scene)
    data.qvel[:] = np.random.default_rng(0).normal(scale=0.3, size=scene.model.nv)
    mujoco.mj_forward(scene.model, data)
    before = scene.read_pose(data)
    vel = scene.read_velocities(data)
    mujoco.mj_step(scene.model, data)
    mujoco.mj_kinematics(scene.model, data)  # mj_step leaves xpos at the pre-step state
    after = scene.read_pose(data)
    dt = scene.model.opt.timestep
    fd = (after["link_pos"] - before["link_pos"]) / dt
    # (the finger servos' damping changes the random joint speeds within the step by up to ~2.5 cm/s at the tips)
    np.testing.assert_allclose(vel["link_vel"], fd, atol=0.03)
    np.testing.assert_allclose(
        vel["entity_lin_vel"][:2], (after["entity_pos"] - before["entity_pos"])[:2] / dt, atol=0.03
    )
    uv = scene.project(before["link_pos"])
    assert uv.shape == (2, 28, 2)
    # anchors follow the entity pose
    expect = quat_rotate(before["entity_quat"][1], scene.entity_anchors_local[1]) + before["entity_pos"][1]
    np.testing.assert_allclose(before["anchor_pos"][1], expect, atol=1e-9)


def test_tip_entity_distance_analytic(scene):
    data = _posed(scene)
    d = scene.tip_entity_distances(data)
    hand = scene.hands[1]
    tips = data.xpos[scene.link_body_ids[1, list(hand.tip_indices)]]
    box_half = np.array([0.04, 0.03, 0.02])
    q = np.abs(tips - [0.2, 0.1, 1.0]) - box_half
    expect = np.linalg.norm(np.maximum(q, 0), axis=1)
    np.testing.assert_allclose(d[1], expect, atol=1e-9)


def test_scene_rejects_bad_entities():
    tool, obj = _entities()
    with pytest.raises(ValueError, match="slot 0 = tool"):
        Scene([obj, tool])
    with pytest.raises(ValueError, match="mass"):
        EntitySpec("x", "tool", (Primitive("sphere", (0.01,)),), mass=0.0)
    with pytest.raises(ValueError, match="size"):
        Primitive("box", (0.1, 0.1))
