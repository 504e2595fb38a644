"""Stir: the right hand stirs circles with a spoon in a bowl that the left hand holds steady.

Counterpart of OakInk2 ``cde36@1`` (spoon / bowl). The spoon starts where it was left, in the bowl: head
on the bottom, handle leaning on the rim and sticking out over the bowl's right side. The right hand
takes the protruding handle overhand (palm on top, fingers round it, thumb along it towards the head),
pulls the spoon out along its handle, turns it head-down (a pen-like grip, thumb down the handle, the
hand on the viewer's side of the spoon, handle leaning 8–25° towards the viewer), lowers the head to
1.5–3.5 mm above the bottom and stirs 2–5 circles round the centre, radius chosen so that the head never
comes within 4 mm of the wall; then it lifts the spoon out and lays it back in the bowl as it was. The
left hand holds the bowl by its left side (palm against the outer wall at the rim, fingers round the
wall, thumb over the rim), draws it a little towards the middle once the spoon is out and holds it still.
"""

from __future__ import annotations

import numpy as np

from dexfuture.data.demos.script import DemoScript, Pose
from dexfuture.data.demos.tasks.base import TaskGenerator, register_generator
from dexfuture.data.demos.tasks.common import (
    LEFT,
    RIGHT,
    grasp_and_hold,
    hand_frame,
    lift_away,
    preshape,
    rot,
    standard_timeline,
    uniform,
)
from dexfuture.data.demos.tasks.helpers import back_away, hold_then_open, with_joints
from dexfuture.data.demos.trajectory import smooth_window
from dexfuture.geometry.rotations import mat_to_quat, quat_from_two_vectors, quat_mul, quat_rotate, quat_to_mat
from dexfuture.sim.entities import EntitySpec, Primitive

METAL = (0.80, 0.81, 0.84, 1.0)
# rad: the spoon grip closes this much past its planned press (DemoScript.grasp), the thumb on the handle's top
# too: dragged through the bowl, the spoon turns in a grip sized by its weight (floor on 24 validation demos: 14
# stirred at 0, 16 with the fingers squeezed, 21 with the thumb as well)
SPOON_GRIP_SQUEEZE = 0.05
GLAZE = ((0.92, 0.90, 0.85, 1.0), (0.70, 0.30, 0.25, 1.0), (0.30, 0.45, 0.65, 1.0), (0.85, 0.70, 0.30, 1.0))


def make_spoon(rng: np.random.Generator) -> EntitySpec:
    """Spoon in its own frame: handle along x centred at the origin, flattened ellipsoid head beyond its
    +x end (thin axis = z), so it lies flat on the table."""
    hl, hr = uniform(rng, 0.060, 0.070), uniform(rng, 0.0055, 0.0070)
    a, b, c = uniform(rng, 0.019, 0.023), uniform(rng, 0.012, 0.015), uniform(rng, 0.0040, 0.0050)
    handle = Primitive("capsule", (hr, hl), quat=tuple(rot([0, 1, 0], np.pi / 2)), rgba=METAL, role="handle")
    head = Primitive("ellipsoid", (a, b, c), pos=(hl + 0.8 * a, 0.0, 0.0), rgba=METAL, role="head")
    meta = {"handle_half_length": hl, "handle_radius": hr, "head_axes": (a, b, c), "head_x": hl + 0.8 * a}
    return EntitySpec("spoon", "tool", (handle, head), mass=uniform(rng, 0.03, 0.05), friction=0.8, meta=meta)


def make_bowl(rng: np.random.Generator) -> EntitySpec:
    """Bowl in its own frame: origin at the centre of the bottom face, axis +z; a bottom disc and a ring of
    boxes tilted outwards (the wall), 12–16 panels."""
    r_bot, r_top = uniform(rng, 0.045, 0.055), uniform(rng, 0.075, 0.090)
    depth, wall, base = uniform(rng, 0.048, 0.062), uniform(rng, 0.004, 0.006), 0.006
    n = int(rng.integers(12, 17))
    colour = GLAZE[int(rng.integers(len(GLAZE)))]
    prims = [Primitive("cylinder", (r_bot + wall, base / 2), pos=(0.0, 0.0, base / 2), rgba=colour, role="bottom")]
    lean = np.arctan2(r_top - r_bot, depth)  # outward tilt of the wall from vertical
    slant = np.hypot(depth, r_top - r_bot)
    half_chord = (r_top + wall) * np.tan(np.pi / n) * 1.02
    r_mid = 0.5 * (r_bot + r_top) + 0.5 * wall * np.cos(lean)  # panel centre (its inner face is the wall)
    for k in range(n):
        phi = 2 * np.pi * k / n
        q = quat_mul(rot([0, 0, 1], phi), rot([0, 1, 0], lean))  # box x = wall normal, z = along the slant
        centre = (r_mid * np.cos(phi), r_mid * np.sin(phi), base + depth / 2 - 0.5 * wall * np.sin(lean))
        prims.append(Primitive("box", (wall / 2, half_chord, slant / 2), pos=centre, quat=tuple(q), rgba=colour,
                               role="wall"))  # fmt: skip
    meta = {"bottom_radius": r_bot, "top_radius": r_top, "depth": depth, "wall": wall, "base": base, "n_wall": n,
            "lean": float(lean)}  # fmt: skip
    return EntitySpec("bowl", "object", tuple(prims), mass=uniform(rng, 0.25, 0.40), friction=0.9, meta=meta)


def _bowl_grasp(bowl: EntitySpec, rng: np.random.Generator, attempt: int = 0) -> tuple[Pose, np.ndarray]:
    """Left hand on the bowl's left (+y) side, in the bowl frame: palm against the outside of the wall
    with its centre level with the rim, fingers forward and a little down round the wall, thumb over
    the rim. Later ``attempt``s put the hand higher and its fingers more level (clear of the table)."""
    m = bowl.meta
    lean = m["lean"]
    out = np.array([0.0, np.cos(lean), -np.sin(lean)])  # outer wall normal on the +y side
    up_slant = np.array([0.0, np.sin(lean), np.cos(lean)])
    rim_out = np.array([uniform(rng, -0.04, -0.02), m["top_radius"], m["base"] + m["depth"]]) + m["wall"] * out
    palm_centre = rim_out + uniform(rng, 0.010, 0.018) * up_slant
    palm_centre[2] = max(palm_centre[2], 0.058 + 0.006 * attempt)  # little finger clear of the table
    fingers = np.array([1.0, 0.0, -uniform(rng, 0.2, 0.3) * (1.0 - 0.3 * attempt)])
    fingers /= np.linalg.norm(fingers)
    wrist = palm_centre - 0.055 * fingers + 0.03 * out
    shape = with_joints(preshape(curl=0.3, thumb_opposition=0.5), thumb1x=uniform(rng, -0.4, -0.25))
    return Pose.of(wrist, hand_frame(fingers, -out)), shape


def _lowest_offset(quat, axes) -> float:
    """Depth (m) of an ellipsoid's lowest point below its centre for orientation ``quat``."""
    r = quat_to_mat(np.asarray(quat, float))
    return float(np.sqrt(((r[2] * np.asarray(axes)) ** 2).sum()))


def _half_width(quat, axes) -> float:
    """Largest horizontal half-extent (m) of an ellipsoid for orientation ``quat`` (x or y direction)."""
    r = quat_to_mat(np.asarray(quat, float))
    return float(max(np.sqrt(((r[i] * np.asarray(axes)) ** 2).sum()) for i in (0, 1)))


def _resting_spoon(spoon: EntitySpec, bowl: EntitySpec, bowl_pose: Pose, rng: np.random.Generator) -> Pose:
    """Spoon left in the bowl: head on the bottom, handle leaning on the rim on the bowl's right (−y)
    side, rising 35–45° out over it."""
    m = bowl.meta
    n = m["n_wall"]
    yaw_b = _yaw_of(bowl_pose.quat)
    want = -np.pi / 2 - uniform(rng, 0.0, 0.5)  # exit direction: right, a little towards the viewer
    k = np.round((want - yaw_b) / (2 * np.pi / n))  # rest the handle on the middle of a wall panel
    exit_az = yaw_b + 2 * np.pi * k / n
    out = np.array([np.cos(exit_az), np.sin(exit_az), 0.0])
    beta = np.deg2rad(uniform(rng, 35.0, 45.0))
    e = -np.cos(beta) * out - np.sin(beta) * np.array([0.0, 0.0, 1.0])  # spoon x: towards the head
    up = np.array([0.0, 0.0, 1.0]) - e[2] * e
    up /= np.linalg.norm(up)
    q = mat_to_quat(np.stack([e, np.cross(up, e), up], axis=1))
    rim = bowl_pose.pos + m["top_radius"] * out + np.array([0.0, 0.0, m["base"] + m["depth"]])
    on_rim = rim + (spoon.meta["handle_radius"] + 0.0005) * up  # a point of the handle axis
    head_z = bowl_pose.pos[2] + m["base"] + 0.0005 + _lowest_offset(q, spoon.meta["head_axes"])
    head = on_rim + (head_z - on_rim[2]) / e[2] * e
    return Pose(head - spoon.meta["head_x"] * e, q)


def generate_stir(scene, entities: list[EntitySpec], rng: np.random.Generator, *, task: str, seed: int):
    spoon, bowl = entities[0], entities[1]
    s = DemoScript(scene, entities, task=task, seed=seed)
    bowl_rest = s.place(
        1, (uniform(rng, 0.03, 0.09), uniform(rng, -0.01, 0.03)), rot([0, 0, 1], uniform(rng, -np.pi, np.pi))
    )
    rest_pose = _resting_spoon(spoon, bowl, bowl_rest, rng)
    spoon_rest = s.place(0, rest_pose.pos[:2], rest_pose.quat, z=rest_pose.pos[2])
    spoon_in_bowl = bowl_rest.inverse().compose(spoon_rest)

    # Right grasp: overhand on the part of the handle that sticks out over the rim: palm on top,
    # fingers round it, thumb along the handle towards the head.
    hr = spoon.meta["handle_radius"]
    e = quat_rotate(spoon_rest.quat, np.array([1.0, 0.0, 0.0]))
    up = quat_rotate(spoon_rest.quat, np.array([0.0, 0.0, 1.0]))
    fingers = np.cross(e, [0.0, 0.0, 1.0])
    fingers /= np.linalg.norm(fingers)
    grip = spoon_rest.pos + e * uniform(rng, -0.05, -0.04)
    wrist = Pose.of(grip - fingers * uniform(rng, 0.07, 0.08) + up * (hr + 0.0135), hand_frame(fingers, -up))
    shape = with_joints(
        preshape(curl=0.15, thumb_opposition=0.6),
        thumb1x=uniform(rng, -0.4, 0.0),
        thumb1y=uniform(rng, 0.3, 0.45),
        thumb1z=-0.3,
    )  # thumb laid along the handle's top
    s.grasp(RIGHT, spoon_rest.inverse().compose(wrist), shape, squeeze=SPOON_GRIP_SQUEEZE, squeeze_thumb=True)
    # the bowl grasp is defined on the +y side of the bowl frame: turn it to the world's left
    to_left = rot([0, 0, 1], -_yaw_of(bowl_rest.quat) + uniform(rng, -0.15, 0.15))
    for attempt in range(4):
        wrist_b, shape_b = _bowl_grasp(bowl, rng, attempt)
        try:
            s.grasp(LEFT, Pose(quat_rotate(to_left, wrist_b.pos), quat_mul(to_left, wrist_b.quat)), shape_b)
            break
        except RuntimeError:  # the placement touched the table or the wall: retry higher
            if attempt == 3:
                raise

    n_turns = int(rng.integers(2, 6))
    turn_hz = uniform(rng, 0.8, 1.5)
    use_s = float(np.clip(n_turns / turn_hz, 2.0, 4.5))
    times = standard_timeline(s, rng, use_s=use_s)
    grasp_and_hold(s, RIGHT, times)
    t_open = hold_then_open(s, LEFT, times)  # may move times["end"] later (a slow enough opening)
    t_a, t_u, t_r, t_l, t_e = (times[k] for k in ("approach", "use", "retreat", "release", "end"))

    # Bowl: held steady; drawn a little towards the middle once the spoon is out of it.
    t_out = t_a + 0.3 * (t_u - t_a)
    bowl_use = Pose(bowl_rest.pos + np.array([uniform(rng, -0.015, 0.01), -uniform(rng, 0.0, 0.015), 0.0]),
                    bowl_rest.quat)  # fmt: skip
    s.key_entity(LEFT, times["grasp"], bowl_rest)
    s.key_entity(LEFT, t_out, bowl_rest)
    s.key_entity(LEFT, t_u - 0.2, bowl_use)
    s.key_entity(LEFT, t_l, bowl_use)
    back_away(s, LEFT, t_open, t_e, bowl_use, out=0.03, up=0.025)  # clear of the flaring wall

    # Spoon: pulled out along its handle, turned head-down with the handle leaning 8–25° towards the
    # viewer (pen grip, thumb down the handle), lowered until the head is 1.5–3.5 mm above the bottom,
    # circles round the centre well inside the wall, then back the same way into the bowl.
    q_stir = quat_mul(quat_from_two_vectors(e, [0.0, 0.0, -1.0]), spoon_rest.quat)  # head straight down
    lean_dir = np.array([-1.0, -uniform(rng, 0.3, 1.0), 0.0])
    lean_dir /= np.linalg.norm(lean_dir)
    tau = np.deg2rad(uniform(rng, 8.0, 25.0))
    top = np.cos(tau) * np.array([0.0, 0.0, 1.0]) + np.sin(tau) * lean_dir
    # turned about the vertical so that the hand is on the near side of the spoon, wrist to the right
    turn = rot([0, 0, 1], np.pi / 2 + uniform(rng, 0.2, 0.6))
    q_stir = quat_mul(quat_from_two_vectors([0.0, 0.0, 1.0], top), quat_mul(turn, q_stir))
    axes = spoon.meta["head_axes"]
    head_local = np.array([spoon.meta["head_x"], 0.0, 0.0])
    gap = uniform(rng, 0.0015, 0.0035)
    head_centre = bowl_use.pos.copy()
    head_centre[2] += bowl.meta["base"] + gap + _lowest_offset(q_stir, axes)
    radius_max = bowl.meta["bottom_radius"] - _half_width(q_stir, axes) - 0.004
    r_circle = uniform(rng, 0.6, 1.0) * min(0.025, radius_max)
    spoon_in = Pose(head_centre - quat_rotate(q_stir, head_local), q_stir)
    rise = bowl.meta["depth"] + 0.02
    spoon_high = Pose(spoon_in.pos + np.array([0.0, 0.0, rise]), q_stir)
    spoon_back = bowl_use.compose(spoon_in_bowl)
    pull = uniform(rng, 0.06, 0.075)

    def pulled(p: Pose) -> Pose:
        return Pose(p.pos - pull * quat_rotate(p.quat, np.array([1.0, 0.0, 0.0])) + [0, 0, 0.02], p.quat)

    s.key_entity(RIGHT, times["grasp"], spoon_rest)
    s.key_entity(RIGHT, t_a, spoon_rest)
    s.key_entity(RIGHT, t_out, pulled(spoon_rest))
    s.key_entity(RIGHT, t_a + 0.7 * (t_u - t_a), spoon_high)
    s.key_entity(RIGHT, t_u, spoon_in)
    s.key_entity(RIGHT, t_r, spoon_in)
    s.key_entity(RIGHT, t_r + 0.3 * (t_l - t_r), spoon_high)
    s.key_entity(RIGHT, t_r + 0.7 * (t_l - t_r), pulled(spoon_back))
    s.key_entity(RIGHT, t_l, spoon_back)
    lift_away(s, RIGHT, times, spoon_back)

    direction = 1.0 if rng.uniform() < 0.5 else -1.0
    phase0 = uniform(rng, 0.0, 2 * np.pi)
    ramp = min(0.4, 0.25 * use_s)

    def circles(t: np.ndarray) -> np.ndarray:
        radius = r_circle * smooth_window(t, t_u, t_r, ramp)
        angle = phase0 + direction * 2 * np.pi * n_turns * np.clip((t - t_u) / (t_r - t_u), 0.0, 1.0)
        return np.stack([radius * np.cos(angle), radius * np.sin(angle), 0.0 * t], axis=1)

    s.add_wrist_offset(RIGHT, circles)
    s.params.update(n_turns=n_turns, circle_radius_m=r_circle, direction=direction,
                    spoon_lean_deg=float(np.rad2deg(tau)), head_gap_m=gap)  # fmt: skip
    return s.build(t_e)


def _yaw_of(q) -> float:
    x = quat_rotate(np.asarray(q, float), np.array([1.0, 0.0, 0.0]))
    return float(np.arctan2(x[1], x[0]))


register_generator(TaskGenerator(
    name="stir_bowl",
    make_entities=lambda rng: [make_spoon(rng), make_bowl(rng)],
    generate=lambda scene, ents, rng, seed=0: generate_stir(scene, ents, rng, task="stir_bowl", seed=seed),
))  # fmt: skip
