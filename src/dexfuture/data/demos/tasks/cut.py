"""Cut: the right hand saws a knife across the top of an object the left hand holds down.

Counterparts of OakInk2 ``083f7@0`` (chop knife / bread) and ``9fc3e@0`` (fruit knife / apple).
The knife starts in the right hand's power grip (handle across the palm at the base of the fingers,
edge towards the fingertips), held above where it would lie on the table, half rolled; it is brought
over the object with the blade vertical, sawn back and forth along the blade with the edge on the
object's top surface (a few mm of pressure), then lifted back. (A knife lying flat on the table cannot
be picked up by closing the fingers round it: the table stops them above the handle and it slips out
at the lift — the PD floor scored 0 % on both tasks that way.) The left hand holds the object on its
far-left side and slides it towards the knife before the cut:

* bread: palm flat on the top of the loaf's left end, fingers hooked over the end face, thumb rolled
  outwards so that it curls down the far face (with the default opposition it would point down into the
  loaf); the knife cuts a 1.5–2.5 cm slice off the right end;
* apple: a claw from the apple's upper left side, fingers curled over its left flank, thumb on the far
  side; the knife cuts a cap off its right side.

The cut line is placed from the left hand's actual extent (:func:`hand_extent`), at least 1.5–2 cm to
its right, and the stroke is centred a little behind the object so the knife hand stays clear too.
:func:`with_joints`, :func:`hand_extent` and :func:`footprint_gap` are shared with the pour and stir tasks.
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
)  # fmt: skip
from dexfuture.data.demos.tasks.helpers import (
    above_table,
    footprint_gap,
    hand_extent,
    hand_link_geoms,
    solve_gap,
    with_joints,
)
from dexfuture.data.demos.trajectory import smooth_window
from dexfuture.geometry.rotations import mat_to_quat, quat_mul, quat_rotate
from dexfuture.sim.entities import EntitySpec, Primitive
from dexfuture.sim.hands.mano import PALM_RADIUS
from dexfuture.sim.scene import TABLE_TOP_Z

WOOD = (0.35, 0.22, 0.12, 1.0)
# Knife power grip, in the right hand's frame (x to the fingers, y out of the palm, z to the thumb side):
GRIP_X = 0.10  # m, handle axis this far along the fingers from the wrist (just past the MCP joints)
GRIP_CLEARANCE = 0.002  # m, open-hand gap between the palm's volar surface (PALM_RADIUS) and the handle
GRIP_Z = -0.01  # m, handle centre across the palm (index MCP at +0.026, pinky at −0.031)
GRIP_THUMB = 0.95  # thumb opposition of the pre-shape (closes over the handle)
# Apple claw (left hand): fingers pointing right, curled so their tips point down; the middle fingertip
# presses on the apple's top APPLE_PRESS_AT × its radius left of the apex (a near-vertical press that the
# table balances), the palm tipped APPLE_TILT rad down towards the fingers, the knife APPLE_CUT_CLEARANCE
# right of the hand (a claw guides the blade with its knuckles; 1.5 cm put the cut beyond the apple)
APPLE_CLAW = {"1z": 0.3, "2": 1.0, "3": 0.6}  # MCP, PIP, DIP flexion (rad) of every finger
APPLE_PRESS_AT = 0.15
APPLE_TILT = (0.1, 0.2)
APPLE_TOUCH = 0.0002  # m between the middle fingertip and the apple before the press
APPLE_CUT_CLEARANCE = 0.01
APPLE_BASE = 0.35  # radius of the apple's flat base, × its radius
STEEL = (0.78, 0.80, 0.84, 1.0)


def _knife(rng: np.random.Generator, *, kind: str) -> EntitySpec:
    """Knife in its own frame: handle along +x centred at the origin, blade beyond it, blade plane = xz
    (edge along −z) — lying flat on the table the blade plane is horizontal."""
    if kind == "chop":
        hl, hr = uniform(rng, 0.050, 0.060), uniform(rng, 0.011, 0.013)
        bl, bh = uniform(rng, 0.075, 0.090), uniform(rng, 0.035, 0.045)
    else:
        hl, hr = uniform(rng, 0.045, 0.052), uniform(rng, 0.009, 0.011)
        bl, bh = uniform(rng, 0.055, 0.070), uniform(rng, 0.014, 0.018)
    handle = Primitive("capsule", (hr, hl), quat=tuple(rot([0, 1, 0], np.pi / 2)), rgba=WOOD, role="handle")
    blade = Primitive("box", (bl, 0.0015, bh / 2), pos=(hl + hr + bl, 0.0, -(bh / 2 - hr * 0.6)), rgba=STEEL,
                      role="blade")  # fmt: skip
    name = "chop_knife" if kind == "chop" else "fruit_knife"
    meta = {"handle_half_length": hl, "handle_radius": hr, "blade_half_length": bl, "blade_height": bh}
    mass = 0.18 if kind == "chop" else 0.09
    return EntitySpec(name, "tool", (handle, blade), mass=mass, friction=1.0, meta=meta)


def _bread(rng: np.random.Generator) -> EntitySpec:
    half = (uniform(rng, 0.040, 0.050), uniform(rng, 0.060, 0.080), uniform(rng, 0.030, 0.040))
    crust = (0.78, 0.55, 0.28, 1.0)
    return EntitySpec("bread", "object", (Primitive("box", half, rgba=crust, role="body"),), mass=0.15,
                      friction=0.9, meta={"half_extents": half})  # fmt: skip


def _apple(rng: np.random.Generator) -> EntitySpec:
    r = uniform(rng, 0.036, 0.044)
    red = (0.75, 0.12, 0.10, 1.0)
    # a flat base (a disc inside the sphere, flush with its lowest point): an apple stands on its bottom; a
    # bare sphere pressed on its top by the fingertip and the knife squirted out sideways at 10 cm/s
    base = Primitive("cylinder", (APPLE_BASE * r, 0.002), pos=(0.0, 0.0, -r + 0.002), rgba=red, role="base")
    return EntitySpec("apple", "object", (Primitive("sphere", (r,), rgba=red, role="body"), base), mass=0.18,
                      friction=0.9, meta={"radius": r})  # fmt: skip


def _object_top(obj: EntitySpec) -> float:
    """Height of the object's top above its origin (m)."""
    return obj.meta["half_extents"][2] if "half_extents" in obj.meta else obj.meta["radius"]


def _left_grasp(s: DemoScript, obj: EntitySpec, obj_rest: Pose, rng: np.random.Generator):
    """Left hand holds the object on its far-left side, away from where the knife comes down."""
    if "half_extents" in obj.meta:
        # bread: palm flat on the top of its left (+y) end, fingers over the end face, thumb rolled so it
        # curls down the far (+x) face instead of into the top
        hx, hy, hz = obj.meta["half_extents"]
        wrist = Pose.of(obj_rest.pos + [hx - 0.008, hy - uniform(rng, 0.072, 0.082), hz + 0.016],
                        hand_frame([0.0, 1.0, 0.0], [0, 0, -1]))  # fmt: skip
        mcp = uniform(rng, 0.3, 0.5)
        shape = with_joints(
            preshape(curl=0.15, thumb_opposition=0.2),
            index1z=mcp,
            middle1z=mcp,
            ring1z=mcp,
            pinky1z=mcp,
            thumb1x=uniform(rng, -0.5, -0.3),
            thumb1y=uniform(rng, 0.0, 0.3),
        )
    else:
        _apple_claw(s, obj, obj_rest, rng)
        return
    s.grasp(LEFT, obj_rest.inverse().compose(wrist), shape)


def _apple_claw(s: DemoScript, apple: EntitySpec, apple_rest: Pose, rng: np.random.Generator) -> None:
    """Left hand's claw on the apple: the middle fingertip on the top, pressing it onto the table.

    The earlier claw came from the side, fingers over the left flank: every contact pushed towards the
    knife and rolled the apple away, and tipped far enough to reach the flank it put the fingers into
    the table. Here the hand is placed by its fingertip: the curled middle finger's tip is put
    :data:`APPLE_TOUCH` off the apple at :data:`APPLE_PRESS_AT` × r left of the apex (the placement
    corrected by the measured gap), and only the middle finger closes and presses; the others keep the
    claw, clear of the apple."""
    r = apple.meta["radius"]
    tilt = uniform(rng, *APPLE_TILT)
    fingers = np.array([0.0, -np.cos(tilt), -np.sin(tilt)])
    q = hand_frame(fingers, [0.0, np.sin(tilt), -np.cos(tilt)])
    claw = {f + k: v for f in ("index", "middle", "ring", "pinky") for k, v in APPLE_CLAW.items()}
    shape = with_joints(preshape(curl=0.3, thumb_opposition=0.8), **claw)
    posed = s.posed_data(LEFT, Pose.of([0.0, 0.0, 0.0]), shape)  # hand frame = world
    tip = posed.body(s.scene.hands[LEFT].prefix + "middle_tip").xpos.copy()
    direction = np.array([0.0, APPLE_PRESS_AT, 1.0]) / np.hypot(APPLE_PRESS_AT, 1.0)  # apple centre → press point

    def wrist_at(reach: float) -> Pose:  # the middle fingertip ``reach`` from the apple's centre
        return Pose.of(apple_rest.pos + direction * reach - quat_rotate(q, tip), q)

    reach = solve_gap(s, LEFT, shape, hand_link_geoms(s, LEFT, ["middle3"]), wrist_at, r, APPLE_TOUCH, iterations=4)
    wrist = wrist_at(reach)
    s.grasp(LEFT, apple_rest.inverse().compose(wrist), shape, standoff=False, fingers=("middle",))


def generate_cut(scene, entities: list[EntitySpec], rng: np.random.Generator, *, task: str, seed: int):
    knife, obj = entities[0], entities[1]
    s = DemoScript(scene, entities, task=task, seed=seed)
    # Knife flat on the table, pointing forward (+x), to the right; object ahead-left.
    knife_yaw = uniform(rng, -0.25, 0.1)
    q_flat = rot([1, 0, 0], np.pi / 2)  # blade plane horizontal
    q_knife = quat_mul(rot([0, 0, 1], knife_yaw), q_flat)
    knife_rest = s.place(0, (uniform(rng, -0.06, 0.0), uniform(rng, -0.16, -0.12)), q_knife)
    obj_xy = np.array([uniform(rng, 0.10, 0.16), uniform(rng, 0.01, 0.06)])
    obj_rest = s.place(1, obj_xy)
    while footprint_gap(knife, knife_rest, obj, obj_rest) < 0.02:  # keep 2 cm between them on the table
        obj_xy[1] += 0.005
        obj_rest = s.place(1, obj_xy)

    # Right grasp: a power grip, the handle across the palm at the base of the fingers (knife x along the
    # hand's thumb side, the edge towards the fingertips), closed with the knife high above the table so
    # the fingers wrap around it. The knife starts in this grip: a knife lying flat on the table cannot be
    # grasped by closing the fingers around it (the table stops them above the handle; it slips out).
    hr = knife.meta["handle_radius"]
    s.place(0, (0.0, -0.3), q_knife, z=TABLE_TOP_Z + 0.4)
    knife_axes_in_hand = np.stack([[0.0, 0.0, 1.0], [0.0, 1.0, 0.0], [-1.0, 0.0, 0.0]], axis=1)
    knife_in_hand = Pose.of([GRIP_X, PALM_RADIUS + hr + GRIP_CLEARANCE, GRIP_Z], mat_to_quat(knife_axes_in_hand))
    # No use squeeze (DemoScript.grasp), unlike the brush and the spoon: at 0.05 rad the floor cut the bread in 21 / 24
    # validation demos against 20 / 24, for a 66 N grip on a 180 g knife, and a knife that no longer gives in the
    # hand dragged the apple, held down by one fingertip, out of the claw (1 / 24 cut against 24 / 24).
    s.grasp(RIGHT, knife_in_hand.inverse(), preshape(curl=0.1, thumb_opposition=GRIP_THUMB), include_table=False)
    _left_grasp(s, obj, obj_rest, rng)

    # The blade comes down right of the left hand (−y), leaving a slice of 1.5–2.5 cm of bread or a
    # cap of the apple, at least 1.5 cm from the hand.
    top = _object_top(obj)
    hand_min_y, _ = hand_extent(s, LEFT, [0.0, 1.0, 0.0])
    if "half_extents" in obj.meta:
        hy = obj.meta["half_extents"][1]
        cut_offset_y = min(-hy + uniform(rng, 0.015, 0.025), hand_min_y - 0.02)
    else:
        r = obj.meta["radius"]
        cut_offset_y = min(-uniform(rng, 0.4, 0.5) * r, hand_min_y - APPLE_CUT_CLEARANCE)

    n_strokes = int(rng.integers(2, 5))
    stroke_hz = uniform(rng, 0.9, 1.4)
    use_s = n_strokes / stroke_hz
    times = standard_timeline(s, rng, use_s=use_s)
    grasp_and_hold(s, LEFT, times)

    # Object: slides a few cm towards the knife during the approach (staying clear of the knife's resting
    # footprint below its start pose), held still during the cut. The apple stays where it lies: a
    # fingertip on top cannot slide a sphere (it rolls under the finger and lagged 2.7 cm behind).
    slide = np.array([0.0, -uniform(rng, 0.01, 0.04) if "half_extents" in obj.meta else 0.0, 0.0])
    while slide[1] < 0 and footprint_gap(knife, knife_rest, obj, Pose(obj_rest.pos + slide, obj_rest.quat)) < 0.015:
        slide[1] = min(0.0, slide[1] + 0.005)
    obj_cut = Pose(obj_rest.pos + slide, obj_rest.quat)
    s.key_entity(LEFT, times["grasp"], obj_rest)
    s.key_entity(LEFT, times["approach"], obj_rest)
    s.key_entity(LEFT, times["use"] - 0.2, obj_cut)
    s.key_entity(LEFT, times["retreat"] + 0.3, obj_cut)
    s.key_entity(LEFT, times["release"], obj_cut)
    lift_away(s, LEFT, times, obj_cut)

    # Knife: lift, roll the blade upright above the object with the edge on its top surface.
    bl = knife.meta["blade_half_length"]
    bh = knife.meta["blade_height"]
    blade_center_x = knife.meta["handle_half_length"] + hr + bl
    cut_dir = np.array([1.0, uniform(rng, -0.1, 0.1), 0.0])
    cut_dir /= np.linalg.norm(cut_dir)
    surf = top  # height of the object's surface under the edge
    if "radius" in obj.meta:  # highest point of the sphere under the (slanted, 3 mm thick) blade
        surf = np.sqrt(obj.meta["radius"] ** 2 - ((abs(cut_offset_y) - 0.0015) * cut_dir[0]) ** 2)
    q_cut = _knife_upright(cut_dir)  # knife x along cut_dir, edge (−z_knife) down
    edge_depth = bh - hr * 0.6  # edge below the knife origin in the upright pose
    press = uniform(rng, 0.001, 0.003)
    amp = uniform(rng, 0.02, 0.035) * min(1.0, bl / 0.07)
    # stroke centre a little behind the object's centre: the knife hand stays clear of the left hand
    behind = min(uniform(rng, 0.01, 0.02), bl - amp - 0.015)
    knife_origin_cut = (obj_cut.pos + np.array([0, cut_offset_y, surf + edge_depth - press])
                        - cut_dir * (blade_center_x + behind))  # fmt: skip
    # in hand from the first frame: 8 cm above where it would lie, half rolled towards upright
    q_half = quat_mul(rot([0, 0, 1], knife_yaw), rot([1, 0, 0], np.pi / 4))
    start = above_table(s, RIGHT, knife, Pose(knife_rest.pos + [0, 0, 0.08], q_half))
    s.place(0, start.pos, start.quat, z=start.pos[2])
    above = Pose(knife_origin_cut + [0, 0, 0.05], q_cut)
    on_top = Pose(knife_origin_cut, q_cut)
    t_a, t_u, t_r, t_l = times["approach"], times["use"], times["retreat"], times["release"]
    s.key_entity(RIGHT, 0.0, start)
    s.key_entity(RIGHT, t_a, start)
    s.key_entity(RIGHT, t_u - 0.25, above)
    s.key_entity(RIGHT, t_u, on_top)
    s.key_entity(RIGHT, t_r, on_top)
    s.key_entity(RIGHT, t_r + 0.3 * (t_l - t_r), above)
    s.key_entity(RIGHT, t_l, start)
    s.key_entity(RIGHT, times["end"], start)
    closed = s.grasps[RIGHT].grip_joints
    s.key_fingers(RIGHT, 0.0, closed)
    s.key_fingers(RIGHT, times["end"], closed)
    s.hold(RIGHT, 0.0, times["end"] + 1.0)

    t0, t1 = times["use"], times["retreat"]
    ramp = min(0.25, 0.3 * (t1 - t0))

    def saw(t: np.ndarray) -> np.ndarray:
        phase = np.clip((t - t0) / (t1 - t0), 0, 1)
        envelope = smooth_window(t, t0, t1, ramp)
        return (amp * np.sin(2 * np.pi * n_strokes * phase) * envelope)[:, None] * cut_dir

    s.add_wrist_offset(RIGHT, saw)
    s.params.update(n_strokes=n_strokes, stroke_amplitude_m=amp, press_m=press, slide_m=float(-slide[1]),
                    cut_offset_m=float(cut_offset_y))  # fmt: skip
    return s.build(times["end"])


def _knife_upright(cut_dir) -> np.ndarray:
    """Knife orientation with its x axis along ``cut_dir`` (horizontal) and the blade plane vertical."""
    x = np.asarray(cut_dir, float)
    z = np.array([0.0, 0.0, 1.0])
    y = np.cross(z, x)
    return mat_to_quat(np.stack([x, y, z], axis=1))


register_generator(TaskGenerator(
    name="cut_bread",
    make_entities=lambda rng: [_knife(rng, kind="chop"), _bread(rng)],
    generate=lambda scene, ents, rng, seed=0: generate_cut(scene, ents, rng, task="cut_bread", seed=seed),
))  # fmt: skip
register_generator(TaskGenerator(
    name="cut_apple",
    make_entities=lambda rng: [_knife(rng, kind="fruit"), _apple(rng)],
    generate=lambda scene, ents, rng, seed=0: generate_cut(scene, ents, rng, task="cut_apple", seed=seed),
))  # fmt: skip
