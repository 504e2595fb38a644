"""Pour: the right hand pours from a mug into a second mug that the left hand holds.

Counterpart of OakInk2 ``1292e@0`` (mug / mug). Both mugs stand on the table with their handles
facing outwards (the right mug's to the right, the left mug's to the left). Each hand takes its mug by
the handle in a hook grip: the bar lies on the proximal phalanges, the fingers wrap round it into the
gap between bar and wall, and the index finger sits right under the handle's upper arm, so a lifted mug
hangs on it (a grip lower on the vertical bar holds by friction only: the mug slid out at the lift and
the PD floor scored 0 %). The left hand lifts its mug a little and brings it towards
the middle; the right hand lifts its mug over to the receiving mug, tilts it 60–110° towards it with
the pouring lip just above the receiving rim, holds (pouring), tilts back, puts the mug down where it
came from and lets go; the left hand puts its mug down too.
"""

from __future__ import annotations

import numpy as np

from dexfuture.data.demos.script import DemoScript, Pose
from dexfuture.data.demos.tasks.base import TaskGenerator, register_generator
from dexfuture.data.demos.tasks.common import LEFT, RIGHT, hand_frame, preshape, rot, standard_timeline, uniform
from dexfuture.data.demos.tasks.helpers import back_away, hold_then_open, min_entity_distance, with_joints
from dexfuture.data.demos.trajectory import PoseTrack
from dexfuture.geometry.rotations import quat_mul, quat_rotate
from dexfuture.sim.entities import EntitySpec, Primitive
from dexfuture.sim.hands.mano import FINGER_GEOMETRY

MUG_HEIGHT = (0.108, 0.118)  # m; lower mugs put the handle's upper arm too low for the index-finger hook
GRIP_ALONG = (0.105, 0.115)  # m, handle bar this far along the fingers from the wrist (on the proximal phalanges)
GRIP_OUT = (0.016, 0.018)  # m, and this far out of the palm (resting on them)
PINKY_CLEAR_Z = 0.048  # m, lowest grip height at which the little finger's palm ray clears the table
CERAMIC = ((0.90, 0.88, 0.82, 1.0), (0.25, 0.45, 0.70, 1.0), (0.80, 0.35, 0.25, 1.0), (0.35, 0.60, 0.40, 1.0))


def make_mug(rng: np.random.Generator, *, name: str = "mug", type: str = "tool") -> EntitySpec:
    """Mug in its own frame: origin at the centre of the bottom face, axis +z, handle on the +x side.

    Bottom disc + ring of thin boxes (the wall) + handle of three capsules (two arms leaving the wall,
    one vertical bar). ``meta`` has radius (outer), height, wall thickness and the handle bar position."""
    radius = uniform(rng, 0.036, 0.044)
    height = uniform(rng, *MUG_HEIGHT)
    wall = uniform(rng, 0.004, 0.006)
    n_wall = int(rng.integers(8, 13))
    colour = CERAMIC[int(rng.integers(len(CERAMIC)))]
    bottom_h = 0.006
    prims = [Primitive("cylinder", (radius, bottom_h / 2), pos=(0.0, 0.0, bottom_h / 2), rgba=colour, role="bottom")]
    half_chord = radius * np.tan(np.pi / n_wall) * 1.02  # slight overlap between neighbouring panels
    for k in range(n_wall):
        a = 2 * np.pi * (k + 0.5) / n_wall  # panels between the handle arms, none straight under them
        centre = (radius - wall / 2) * np.array([np.cos(a), np.sin(a)])
        prims.append(Primitive("box", (wall / 2, half_chord, height / 2), pos=(centre[0], centre[1], height / 2),
                               quat=tuple(rot([0, 0, 1], a)), rgba=colour, role="wall"))  # fmt: skip
    reach = uniform(rng, 0.030, 0.034)  # bar axis distance from the wall's outer surface
    bar_r = uniform(rng, 0.0055, 0.0065)
    z_lo, z_hi = 0.22 * height, 0.86 * height
    bar_x = radius + reach
    for z in (z_lo, z_hi):  # arms, along x
        arm_half = (reach + 0.004) / 2  # from just inside the wall to the bar
        prims.append(Primitive("capsule", (bar_r, arm_half), pos=(radius - 0.004 + arm_half, 0.0, z),
                               quat=tuple(rot([0, 1, 0], np.pi / 2)), rgba=colour, role="handle"))  # fmt: skip
    prims.append(Primitive("capsule", (bar_r, (z_hi - z_lo) / 2), pos=(bar_x, 0.0, (z_lo + z_hi) / 2), rgba=colour,
                           role="handle"))  # fmt: skip
    meta = {"radius": radius, "height": height, "wall": wall, "n_wall": n_wall, "bar_x": bar_x, "bar_radius": bar_r,
            "handle_z": (z_lo, z_hi)}  # fmt: skip
    return EntitySpec(name, type, tuple(prims), mass=uniform(rng, 0.25, 0.35), friction=0.9, meta=meta)


def handle_grasp(hand: int, mug: EntitySpec, rng: np.random.Generator) -> tuple[Pose, np.ndarray]:
    """Wrist pose in the mug frame and pre-shape for a hook grip on the handle bar (handle at +x): palm
    on the outside of the bar facing the mug, fingers horizontal along the bar's side (right hand towards
    local +y, left hand towards −y, so both thumbs point up), the index finger under the upper arm."""
    _, zh = mug.meta["handle_z"]
    # the index finger right under the upper arm, so the mug hangs on it when lifted (a grip lower on the
    # vertical bar holds it by friction alone and it slides out); never so low the little finger meets
    # the table
    index = FINGER_GEOMETRY["index"]  # MCP height on the thumb side of the palm centre, proximal radius
    index_top = index.mcp_pos[2] + index.radii[0] + uniform(rng, 0.001, 0.003)
    bar = np.array([mug.meta["bar_x"], 0.0, max(zh - mug.meta["bar_radius"] - index_top, PINKY_CLEAR_Z)])
    side = 1.0 if hand == RIGHT else -1.0
    fingers = np.array([0.0, side, 0.0])
    volar = np.array([-1.0, 0.0, 0.0])
    wrist = bar - uniform(rng, *GRIP_ALONG) * fingers - uniform(rng, *GRIP_OUT) * volar
    shape = with_joints(preshape(curl=0.1, thumb_opposition=uniform(rng, 0.3, 0.8)), thumb1x=uniform(rng, 0.0, 0.4))
    return Pose.of(wrist, hand_frame(fingers, volar)), shape


def lip_local(mug: EntitySpec, yaw_quat, direction) -> np.ndarray:
    """Rim point of an upright mug (rotated by ``yaw_quat``) facing the world ``direction``, mug frame."""
    d = quat_rotate(np.r_[-np.asarray(yaw_quat)[:3], yaw_quat[3]], np.asarray(direction, float))
    return mug.meta["radius"] * d + np.array([0.0, 0.0, mug.meta["height"]])


def generate_pour(scene, entities: list[EntitySpec], rng: np.random.Generator, *, task: str, seed: int):
    src, dst = entities[0], entities[1]
    s = DemoScript(scene, entities, task=task, seed=seed)
    # Mugs upright, handles outwards and turned a little towards the viewer.
    q_src = rot([0, 0, 1], -np.pi / 2 + uniform(rng, -0.45, 0.1))
    q_dst = rot([0, 0, 1], np.pi / 2 - uniform(rng, -0.1, 0.45))
    src_rest = s.place(0, (uniform(rng, -0.03, 0.04), uniform(rng, -0.12, -0.08)), q_src)
    dst_rest = s.place(1, (uniform(rng, 0.0, 0.06), uniform(rng, 0.04, 0.09)), q_dst)
    for hand, mug in ((RIGHT, src), (LEFT, dst)):
        wrist, shape = handle_grasp(hand, mug, rng)
        s.grasp(hand, wrist, shape)

    use_s = uniform(rng, 1.2, 2.6)
    times = standard_timeline(s, rng, use_s=use_s)
    t_open = {h: hold_then_open(s, h, times) for h in (RIGHT, LEFT)}
    t_a, t_u, t_r, t_l, t_e = (times[k] for k in ("approach", "use", "retreat", "release", "end"))

    # Receiving mug: lifted by up to 1.5 cm and brought a little towards the middle, held still, put back
    # down (the pour stays low: the hand on top of the tilted mug must stay in the camera's view).
    lift_dst = uniform(rng, 0.0, 0.015)
    dst_use = Pose(dst_rest.pos + np.array([uniform(rng, -0.01, 0.02), -uniform(rng, 0.01, 0.03), lift_dst]), q_dst)
    dst_down = Pose(dst_rest.pos + np.array([uniform(rng, -0.01, 0.01), dst_use.pos[1] - dst_rest.pos[1], 0.0]),
                    q_dst)  # fmt: skip
    s.key_entity(LEFT, times["grasp"], dst_rest)
    s.key_entity(LEFT, t_a, dst_rest)
    s.key_entity(LEFT, t_a + 0.6 * (t_u - t_a), dst_use)
    s.key_entity(LEFT, t_r + 0.2 * (t_l - t_r), dst_use)
    s.key_entity(LEFT, t_l, dst_down)
    back_away(s, LEFT, t_open[LEFT], t_e, dst_down)

    # Pouring mug: tilted about the horizontal axis perpendicular to the pour direction, its lip held
    # just inside the receiving rim on the near (right) side and 1.2–3 cm above it (more for shallow
    # tilts, where the wall below the lip slopes down over the receiving rim).
    d = np.array([0.0, 1.0, 0.0])
    axis = np.cross([0.0, 0.0, 1.0], d)
    lip = lip_local(src, q_src, d)
    r_dst, h_dst = dst.meta["radius"], dst.meta["height"]
    inset = uniform(rng, 0.3, 0.5)
    lip_target = dst_use.pos + np.array([uniform(rng, -0.3, 0.3) * r_dst, -inset * r_dst, h_dst])
    tilt0 = np.deg2rad(uniform(rng, 62.0, 95.0))
    tilt1 = min(np.deg2rad(108.0), tilt0 + np.deg2rad(uniform(rng, 0.0, 20.0)))  # tips further as it empties
    lip_height = max(uniform(rng, 0.012, 0.03), (1.0 - inset) * r_dst / np.tan(tilt0) + 0.008)
    tilt_pre, tilt_post = tilt0 - np.deg2rad(uniform(rng, 15.0, 25.0)), tilt1 - np.deg2rad(uniform(rng, 20.0, 30.0))

    def pour_pose(tilt: float, height: float, back: float = 0.0) -> Pose:
        q = quat_mul(rot(axis, tilt), q_src)
        target = lip_target + np.array([0.0, 0.0, height]) - back * d
        return Pose(target - quat_rotate(q, lip), q)

    lifted = Pose(0.5 * (src_rest.pos + pour_pose(0.0, 0.06, 0.04).pos) + np.array([0.0, 0.0, 0.03]), q_src)

    def key_pour(lip_h: float) -> None:
        s.key_entity(RIGHT, times["grasp"], src_rest)
        s.key_entity(RIGHT, t_a, src_rest)
        s.key_entity(RIGHT, t_a + 0.4 * (t_u - t_a), lifted)
        s.key_entity(RIGHT, t_a + 0.75 * (t_u - t_a), pour_pose(tilt_pre, lip_h + 0.035, 0.015))
        s.key_entity(RIGHT, t_u, pour_pose(tilt0, lip_h))
        s.key_entity(RIGHT, 0.5 * (t_u + t_r), pour_pose(0.5 * (tilt0 + tilt1), lip_h))
        s.key_entity(RIGHT, t_r, pour_pose(tilt1, lip_h))
        s.key_entity(RIGHT, t_r + 0.3 * (t_l - t_r), pour_pose(tilt_post, lip_h + 0.02, 0.03))
        s.key_entity(RIGHT, t_r + 0.7 * (t_l - t_r), Pose(src_rest.pos + np.array([0.0, 0.0, 0.03]), q_src))
        s.key_entity(RIGHT, t_l, src_rest)
        back_away(s, RIGHT, t_open[RIGHT], t_e, src_rest, out=0.01, up=0.02)

    # The keyframes are safe at the poses; the motion between them is checked and the pour raised if the
    # mugs come closer than 4 mm on the way (rarely needed).
    key_pour(lip_height)
    for _ in range(6):
        if lip_height > 0.045 or min_entity_distance(scene, s.build(t_e), t_a, t_l) > 0.004:
            break
        lip_height += 0.005
        s.wrist[RIGHT] = PoseTrack()
        key_pour(lip_height)
    s.params.update(tilt_deg=(float(np.rad2deg(tilt0)), float(np.rad2deg(tilt1))), lip_height_m=float(lip_height),
                    receiver_lift_m=lift_dst)  # fmt: skip
    return s.build(t_e)


register_generator(TaskGenerator(
    name="pour_mug",
    make_entities=lambda rng: [make_mug(rng, name="mug", type="tool"), make_mug(rng, name="mug_b", type="object")],
    generate=lambda scene, ents, rng, seed=0: generate_pour(scene, ents, rng, task="pour_mug", seed=seed),
))  # fmt: skip
