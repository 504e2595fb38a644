"""Shear: the right hand cuts along the edge of a paper sheet with scissors, the left hand holds it.

Counterparts of OakInk2 ``e1fa6@0`` (scissors / paper) and ``9bb17@5`` (scissors / paper, second
variant, held out). Both hands hold their entities from the first frame (the OakInk2 primitives start
with scissors and paper already in hand): the thumb and the middle finger pass through the scissors'
rings, the left hand holds the sheet by one edge: lying on the palm-up fingers in
``shear_paper`` (:func:`~dexfuture.data.demos.tasks.helpers.tray_grasp`), pinched between the thumb
and index pads in ``shear_paper_b`` (it hangs).

Kinematic scissors cannot close, so cutting is modelled as the open blades straddling the sheet — one
blade on each side of the paper plane, the paper edge entering the V a centimetre or two in front of
the pivot, where the gap between the blades is a few millimetres — and the scissors advancing along
that edge in small snips (minimum-jerk steps with short pauses).

* ``shear_paper``: the sheet is held roughly horizontal by its left edge; the scissors stand upright
  (thumb ring on top, palm facing left) and snip forward along its right edge, away from the viewer.
* ``shear_paper_b``: the sheet hangs vertically from the left hand, turned towards the viewer; the
  scissors lie flat under it (palm up, thumb ring behind the sheet) and cut along its bottom edge to the
  left and slightly towards the viewer, steering (changing heading) as they go: a curved cut. With
  the table close below, the left hand lifts the sheet off the blades at the end instead of the
  scissors backing out downwards.

Every approach and retreat keeps the blade plane across the sheet with the blades wholly outside it
until the sheet can slide in (or has slid out) within its own plane, so blades never cut through it.
"""

from __future__ import annotations

import numpy as np

from dexfuture.data.demos.script import DemoScript, Pose
from dexfuture.data.demos.tasks.base import TaskGenerator, register_generator
from dexfuture.data.demos.tasks.common import LEFT, RIGHT, preshape, rot, standard_timeline, uniform
from dexfuture.data.demos.tasks.helpers import above_table, first_clear, pinch_grasp, tray_grasp
from dexfuture.geometry.rotations import mat_to_quat, quat_mul, quat_rotate
from dexfuture.sim.entities import EntitySpec, Primitive
from dexfuture.sim.hands.mano import DOF_NAMES
from dexfuture.sim.scene import TABLE_TOP_Z

STEEL = (0.80, 0.82, 0.86, 1.0)
PLASTIC = (0.85, 0.20, 0.18, 1.0)
PAPER = (0.97, 0.96, 0.90, 1.0)

# Scissors grip, designed on the right hand's kinematics (hand frame: x fingers, y volar, z thumb).
# The scissors' blade plane is the hand plane y = GRIP_PLANE_Y (just beyond the palm); with the grip's
# joint angles the thumb's distal phalanx and the middle finger's proximal phalanx cross that plane,
# and each ring is the smallest circle around the crossing that clears the whole hand by 1.5 mm
# (found by a search over ring centres and radii), so those fingers pass through the rings.
GRIP_PLANE_Y = 0.025
THUMB_RING = (0.0773, 0.0643, 0.0195)  # hand x, hand z, radius of the ring's capsule centre line
FINGER_RING = (0.0989, 0.0060, 0.0155)
AXIS_Z = 0.5 * (THUMB_RING[1] + FINGER_RING[1])  # hand z of the scissors' long axis
PIVOT_X = 0.145  # hand x of the pivot (plus a random extra handle length)
GRIP_JOINTS = {
    "thumb1x": 0.43, "thumb1y": 0.44, "thumb1z": -0.48, "thumb2y": -0.22, "thumb2z": 0.70, "thumb3": 1.29,
    "middle1z": 1.3, "middle2": 0.7, "middle3": 0.4, "ring1z": 0.2, "ring2": 0.2, "ring3": 0.1,
    "pinky1z": 0.2, "pinky2": 0.2, "pinky3": 0.1, "index1z": 0.0, "index2": 0.1, "index3": 0.05,
}  # fmt: skip


def _ring(center, radius: float, rc: float, z: float, n: int, rgba, role: str) -> list[Primitive]:
    """A closed loop of ``n`` capsules (radius rc) in the scissors plane around ``center`` whose centre
    line stays at least ``radius`` from the centre."""
    prims = []
    ang = np.linspace(0.0, 2 * np.pi, n, endpoint=False)
    rv = radius / np.cos(np.pi / n)
    pts = [np.array([center[0] + rv * np.cos(a), center[1] + rv * np.sin(a)]) for a in ang]
    for i in range(n):
        p, q = pts[i], pts[(i + 1) % n]
        mid = (p + q) / 2
        d = q - p
        quat = _quat_z_to(np.array([d[0], d[1], 0.0]))
        prims.append(Primitive("capsule", (rc, np.linalg.norm(d) / 2), pos=(mid[0], mid[1], z), quat=tuple(quat),
                               rgba=rgba, role=role))  # fmt: skip
    return prims


def _quat_z_to(d: np.ndarray) -> np.ndarray:
    """Rotation taking local z onto the unit vector d."""
    z = d / np.linalg.norm(d)
    x = np.cross([0.0, 0.0, 1.0], z) if abs(z[2]) < 0.9 else np.array([1.0, 0.0, 0.0])
    x /= np.linalg.norm(x)
    return mat_to_quat(np.stack([x, np.cross(z, x), z], axis=1))


def _box_between(p, q, width: float, thick: float, z: float, rgba, role: str) -> Primitive:
    """A box from point p to q (scissors plane xy) of the given width (in-plane) and thickness."""
    p, q = np.asarray(p, float), np.asarray(q, float)
    d = q - p
    yaw = np.arctan2(d[1], d[0])
    mid = (p + q) / 2
    return Primitive("box", (np.linalg.norm(d) / 2, width / 2, thick / 2), pos=(mid[0], mid[1], z),
                     quat=tuple(rot([0, 0, 1], yaw)), rgba=rgba, role=role)  # fmt: skip


def _scissors(rng: np.random.Generator) -> EntitySpec:
    """Open scissors (rigid) in their own frame: pivot at the origin, blades towards +x opening by
    ±half_angle in the xy plane (blade plane), rings behind the pivot: the thumb ring at −y (it drives
    the +y blade), the larger finger ring at +y. A sheet in the xz plane fits between the blades."""
    half = uniform(rng, np.deg2rad(8.0), np.deg2rad(12.0))
    length = uniform(rng, 0.060, 0.080)
    width = uniform(rng, 0.012, 0.015)
    t = uniform(rng, 0.0014, 0.0018)
    extra = uniform(rng, 0.0, 0.008)  # extra handle length
    rc = 0.0035
    ring_a = np.array([THUMB_RING[0] - PIVOT_X - extra, -(THUMB_RING[1] - AXIS_Z)])
    ring_b = np.array([FINGER_RING[0] - PIVOT_X - extra, -(FINGER_RING[1] - AXIS_Z)])
    prims = []
    for sign, z in ((1.0, t / 2), (-1.0, -t / 2)):
        yaw = sign * half
        c, s = np.cos(yaw), np.sin(yaw)
        back = 0.006
        center = np.array(
            [(length - back) / 2 * c - sign * width / 2 * s, (length - back) / 2 * s + sign * width / 2 * c]
        )
        prims.append(Primitive("box", ((length + back) / 2, width / 2, t / 2), pos=(center[0], center[1], z),
                               quat=tuple(rot([0, 0, 1], yaw)), rgba=STEEL, role="blade"))  # fmt: skip
    # handles: the thumb ring (−y) belongs to the +y blade (z > 0), the finger ring (+y) to the −y blade
    for ring, radius, z in ((ring_a, THUMB_RING[2], t / 2), (ring_b, FINGER_RING[2], -t / 2)):
        toward = -ring / np.linalg.norm(ring)
        prims.append(_box_between((-0.003, 0.0), ring + toward * radius, 0.006, 0.003, z, PLASTIC, "handle"))
    prims += _ring(ring_a, THUMB_RING[2], rc, t / 2, 8, PLASTIC, "thumb_ring")
    prims += _ring(ring_b, FINGER_RING[2], rc, -t / 2, 8, PLASTIC, "finger_ring")
    meta = {"half_angle": half, "blade_length": length, "blade_width": width, "blade_thickness": t,
            "handle_extra": extra}  # fmt: skip
    return EntitySpec("scissors", "tool", tuple(prims), mass=uniform(rng, 0.05, 0.08), friction=0.8, meta=meta)


def scissors_in_hand(scissors: EntitySpec) -> Pose:
    """Pose of the scissors frame in the right hand's wrist frame for the ring grip."""
    o = np.array([PIVOT_X + scissors.meta["handle_extra"], GRIP_PLANE_Y, AXIS_Z])
    r = np.stack([[1.0, 0, 0], [0, 0, -1.0], [0, 1.0, 0]], axis=1)  # columns: scissors x, y, z in hand coords
    return Pose.of(o, mat_to_quat(r))


def _paper(rng: np.random.Generator, *, small: bool = False) -> EntitySpec:
    """A paper sheet (rigid, 1 mm thin box) in its own xy plane; ``small``: a hand-held slip."""
    if small:
        a, b = uniform(rng, 0.065, 0.095), uniform(rng, 0.050, 0.072)
    else:
        a, b = uniform(rng, 0.070, 0.105), uniform(rng, 0.060, 0.095)
    sheet = Primitive("box", (a, b, 0.0005), rgba=PAPER, role="sheet")
    return EntitySpec("paper", "object", (sheet,), mass=uniform(rng, 0.004, 0.008), friction=0.7,
                      meta={"half_extents": (a, b, 0.0005)})  # fmt: skip


def _grip_joints() -> np.ndarray:
    q = preshape(curl=0.15)
    for k, v in GRIP_JOINTS.items():
        q[DOF_NAMES.index("j_" + k)] = v
    return q


def _scissors_in_paper(paper: EntitySpec, s_cut: float, gamma: float, r0: float) -> Pose:
    """Scissors pose in the paper frame with the cut edge (y = −b) crossing the blade line r0 in front
    of the pivot at paper x = s_cut; the blade line enters the sheet at angle gamma. The scissors' y
    axis is −z_paper (thumb ring on the +z face) so the sheet lies on the far side of the blade plane
    from the palm."""
    _, b, _ = paper.meta["half_extents"]
    x_s = np.array([np.cos(gamma), np.sin(gamma), 0.0])
    y_s = np.array([0.0, 0.0, -1.0])
    pivot = np.array([s_cut, -b, 0.0]) - r0 * x_s
    return Pose.of(pivot, mat_to_quat(np.stack([x_s, y_s, np.cross(x_s, y_s)], axis=1)))


def generate_shear(scene, entities: list[EntitySpec], rng: np.random.Generator, *, task: str, seed: int,
                   variant: str):  # fmt: skip
    """A shear demo (re-drawn from the same rng if the kinematic check finds an interpenetration)."""
    return first_clear(scene, lambda: _generate_shear(scene, entities, rng, task=task, seed=seed, variant=variant))


def _generate_shear(scene, entities: list[EntitySpec], rng: np.random.Generator, *, task: str, seed: int,
                    variant: str):  # fmt: skip
    scissors, paper = entities[0], entities[1]
    s = DemoScript(scene, entities, task=task, seed=seed)
    a, b, _ = paper.meta["half_extents"]
    half = scissors.meta["half_angle"]
    blade_len = scissors.meta["blade_length"]

    # Paper orientation during the cut (x: along the cut edge, y: towards the held edge, z: normal).
    if variant == "a":
        q_paper = quat_mul(rot([0, 0, 1], uniform(rng, -0.2, 0.2)), rot([1, 0, 0], uniform(rng, -0.2, 0.1)))
        center = np.array([uniform(rng, 0.05, 0.11), uniform(rng, -0.01, 0.04), TABLE_TOP_Z + uniform(rng, 0.10, 0.15)])
    else:
        kappa = uniform(rng, np.deg2rad(10), np.deg2rad(30))
        x_p = np.array([-np.sin(kappa), np.cos(kappa), 0.0])
        y_p = np.array([0.0, 0.0, 1.0])
        q_paper = mat_to_quat(np.stack([x_p, y_p, np.cross(x_p, y_p)], axis=1))
        lean = uniform(rng, 0.25, 0.5)  # top edge leaning away from the viewer: the sheet faces the camera
        q_paper = quat_mul(q_paper, rot([1, 0, 0], lean))
        center = np.array([uniform(rng, -0.02, 0.04), uniform(rng, -0.005, 0.04),
                           TABLE_TOP_Z + uniform(rng, 0.10, 0.12) + b * np.cos(lean)])  # fmt: skip
    paper_use = Pose.of(center, q_paper)

    # Grasps (computed high above the table; the poses are relative so they carry over).
    s.place(0, (0.0, -0.3), (0.0, 0.0, 0.0, 1.0), z=TABLE_TOP_Z + 0.4)
    s.place(1, (0.1, 0.3), q_paper, z=TABLE_TOP_Z + 0.4)
    s.grasp(RIGHT, scissors_in_hand(scissors).inverse(), _grip_joints())
    if variant == "a":  # lying on the palm-up fingers
        tray_grasp(s, paper, rng)
    else:  # hanging: friction alone holds it, the pads must face each other
        pinch_grasp(s, paper, rng)

    # Cut: crossing point, snips along the edge, blade-line angle (steering in variant b).
    r0 = uniform(rng, 0.012, 0.02)
    n_snips = int(rng.integers(3, 8))
    step = uniform(rng, 0.008, 0.014)
    s0 = -a + uniform(rng, 0.015, 0.03)
    step = min(step, (a - 0.02 - s0) / n_snips)
    g0 = uniform(rng, np.deg2rad(12), np.deg2rad(20))
    if variant == "b":
        g1 = uniform(rng, np.deg2rad(8), np.deg2rad(24))
        bend = uniform(rng, -1, 1) * np.deg2rad(6)
        gammas = [g0 + (g1 - g0) * k / n_snips + bend * np.sin(np.pi * k / n_snips) for k in range(n_snips + 1)]
    else:
        gammas = [g0] * (n_snips + 1)
    gammas = [max(g, np.deg2rad(10)) for g in gammas]
    # the blades' thickness shifts where the sheet edge meets them towards the pivot: keep a margin
    r0 = max(r0, scissors.meta["blade_thickness"] / np.tan(min(gammas)) + 0.006)
    t_snip = uniform(rng, 0.22, 0.35)
    t_pause = uniform(rng, 0.08, 0.22)
    times = standard_timeline(s, rng, use_s=n_snips * (t_snip + t_pause))
    t_a, t_u, t_r, t_l, t_end = times["approach"], times["use"], times["retreat"], times["release"], times["end"]

    def sc_world(paper_pose: Pose, s_cut: float, gamma: float, off=(0.0, 0.0, 0.0)) -> Pose:
        """Scissors pose for a crossing at s_cut, moved by ``off`` (scissors frame) away from it."""
        p = paper_pose.compose(_scissors_in_paper(paper, s_cut, gamma, r0))
        return Pose(p.pos + quat_rotate(p.quat, np.asarray(off, float)), p.quat)

    # Left hand: sheet in hand from the start (lower, turned a little), presented for the cut, held
    # still while cutting, lowered afterwards.
    q_start = quat_mul(rot([0, 0, 1], uniform(rng, -0.2, 0.2)), q_paper)
    # (moved away from the cut edge, so the sheet never swings into the approaching scissors)
    away = [uniform(rng, -0.03, 0.0), uniform(rng, 0.015, 0.035), 0.0] if variant == "a" else \
        [uniform(rng, 0.0, 0.03), uniform(rng, 0.01, 0.02), uniform(rng, -0.01, 0.01)]  # fmt: skip
    start_pos = center + quat_rotate(q_paper, away) - [0.0, 0.0, uniform(rng, 0.02, 0.04) if variant == "a" else 0.0]
    paper_start = above_table(s, LEFT, paper, Pose.of(start_pos, q_start))
    s.place(1, paper_start.pos, paper_start.quat, z=paper_start.pos[2])
    s.key_entity(LEFT, 0.0, paper_start)
    s.key_entity(LEFT, t_a, paper_start)
    s.key_entity(LEFT, t_a + 0.5 * (t_u - t_a), paper_use)
    if variant == "a":
        s.key_entity(LEFT, t_r + 0.45, paper_use)  # until the blades are clear of the sheet
    else:  # lift the sheet (in its plane) off the blades
        s.key_entity(LEFT, t_r, paper_use)
        lift = (blade_len - r0) * np.sin(max(gammas)) + 0.015
        paper_lifted = Pose(paper_use.pos + quat_rotate(q_paper, [0.0, lift, 0.0]), q_paper)
        s.key_entity(LEFT, t_r + 0.4, paper_lifted)
    paper_end = Pose(0.5 * (paper_use.pos + paper_start.pos), paper_use.quat) if variant == "a" else paper_lifted
    s.key_entity(LEFT, t_l + 0.3, paper_end)
    s.key_entity(LEFT, t_end, paper_end)

    # Right hand: scissors held beside the sheet, lined up with it (blade plane across the sheet, blades
    # wholly outside it: their tips below the cut edge in a, beyond the sheet's end in b where the table
    # leaves no room below), slid in (the sheet enters the open blades), snipped along the edge, pulled
    # out within the sheet's plane, moved away.
    margin = 0.012
    if variant == "a":  # shift across the edge, away from the sheet (−z_s: to the right)
        shift = ((blade_len - r0) * np.sin(gammas[0]) + margin) / np.cos(gammas[0])
        lined_up = sc_world(paper_use, s0, gammas[0], (0.0, 0.0, -shift - uniform(rng, 0.0, 0.01)))
        aside = sc_world(paper_use, s0, gammas[0], (-uniform(rng, 0.02, 0.05), 0.0, -shift - uniform(rng, 0.02, 0.04)))
        aside = Pose(aside.pos - [0.0, 0.0, uniform(rng, 0.02, 0.04)], aside.quat)  # and lower (out of plane)
    else:  # slide along the edge: start with the blade tips beyond the sheet's end
        s_line = -a - margin - (blade_len - r0) * np.cos(gammas[0])
        lined_up = sc_world(paper_use, s_line, gammas[0], (0.0, 0.0, -0.004))
        aside = sc_world(paper_use, s_line - uniform(rng, 0.0, 0.02), gammas[0], (0.0, 0.0, -0.008))
        aside = Pose(aside.pos - quat_rotate(q_paper, [0.0, 0.0, uniform(rng, 0.03, 0.05)]), aside.quat)  # nearer
    sc_start = Pose(aside.pos, quat_mul(rot([0, 0, 1], uniform(rng, -0.1, 0.1)), aside.quat))
    sc_start = above_table(s, RIGHT, scissors, sc_start)
    s.place(0, sc_start.pos, sc_start.quat, z=sc_start.pos[2])
    s.key_entity(RIGHT, 0.0, sc_start)
    s.key_entity(RIGHT, t_a + 0.3 * (t_u - t_a), sc_start)
    s.key_entity(RIGHT, t_u - 0.4, lined_up)
    t = t_u
    for k in range(n_snips + 1):
        pose = sc_world(paper_use, s0 + k * step, gammas[k])
        if k == 0:
            s.key_entity(RIGHT, t, pose)
        else:
            t += t_snip
            s.key_entity(RIGHT, t, pose)
            t += t_pause
            s.key_entity(RIGHT, min(t, t_r), pose)
    s_last = s0 + n_snips * step
    # Pull out within the sheet's plane until the sheet edge is clear of the blades (sideways in a,
    # back along the blades in b where the table is below), then move away.
    if variant == "a":
        pull_off = (-0.03, 0.0, -((blade_len - r0) * np.tan(gammas[-1]) + 0.012))
    else:  # the table is close below: the left hand lifts the sheet off the blades instead
        pull_off = (-0.02, 0.0, -0.005)
    pull = above_table(s, RIGHT, scissors, sc_world(paper_use, s_last, gammas[-1], pull_off))
    s.key_entity(RIGHT, t_r + 0.45, pull)
    away = [0.0, 0.0, -0.02] if variant == "a" else [-uniform(rng, 0.02, 0.04), 0.0, 0.0]
    back = above_table(s, RIGHT, scissors, Pose(pull.pos + away, pull.quat))
    s.key_entity(RIGHT, t_l + 0.3, back)
    s.key_entity(RIGHT, t_end, back)

    for h in (RIGHT, LEFT):
        g = s.grasps[h]
        s.key_fingers(h, 0.0, g.grip_joints)
        s.key_fingers(h, t_end, g.grip_joints)
        s.hold(h, 0.0, t_end + 1.0)
    s.params.update(
        variant=variant, n_snips=n_snips, snip_m=float(step), crossing_m=float(r0),
        blade_gap_m=float(2 * r0 * np.sin(half)),
        heading_deg=[float(np.rad2deg(g)) for g in gammas],
    )  # fmt: skip
    return s.build(t_end)


register_generator(TaskGenerator(
    name="shear_paper",
    make_entities=lambda rng: [_scissors(rng), _paper(rng)],
    generate=lambda scene, ents, rng, seed=0: generate_shear(scene, ents, rng, task="shear_paper", seed=seed,
                                                             variant="a"),
))  # fmt: skip
register_generator(TaskGenerator(
    name="shear_paper_b",
    make_entities=lambda rng: [_scissors(rng), _paper(rng, small=True)],
    generate=lambda scene, ents, rng, seed=0: generate_shear(scene, ents, rng, task="shear_paper_b", seed=seed,
                                                             variant="b"),
))  # fmt: skip
