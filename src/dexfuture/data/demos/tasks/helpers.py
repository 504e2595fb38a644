"""Helpers shared by several task scripts: pre-shape editing, hand extents and clearances, release
motions, and the thin-plate edge grasp. Task files import from here, never from each other."""

from __future__ import annotations

import mujoco
import numpy as np

from dexfuture.data.demos.base import PHASES
from dexfuture.data.demos.grasp import FINGERS, FLEX_SUFFIX, close_fingers
from dexfuture.data.demos.script import DemoScript, Pose
from dexfuture.data.demos.tasks.common import LEFT, preshape, uniform
from dexfuture.geometry.rotations import mat_to_quat, quat_rotate
from dexfuture.sim.entities import EntitySpec
from dexfuture.sim.hands.mano import DOF_NAMES
from dexfuture.sim.scene import HAND_ENTITY_SLOT, TABLE_TOP_Z

_GEOM_FROMTO = np.zeros(6)


def with_joints(q: np.ndarray, **angles: float) -> np.ndarray:
    """Copy of a pre-shape (22,) with some joints set by body name, e.g. ``thumb1x=-0.4``."""
    q = np.array(q, dtype=float)
    for name, value in angles.items():
        q[DOF_NAMES.index(f"j_{name}")] = value
    return q


def hand_extent(script: DemoScript, hand: int, direction) -> tuple[float, float]:
    """(min, max) of the closed grasping hand's surface projected on the world ``direction``, relative
    to the origin of its entity at rest (m). Task scripts use it to keep the other hand's tool clear."""
    scene = script.scene
    m = scene.model
    rest = script.entity_rest[HAND_ENTITY_SLOT[hand]]
    g = script.grasps[hand]
    data = script.posed_data(hand, rest.compose(g.wrist_in_entity), g.closed_joints)
    d = np.asarray(direction, float) / np.linalg.norm(direction)
    geoms = np.flatnonzero(np.isin(m.geom_bodyid, scene.hand_body_ids[hand]) & (m.geom_contype > 0))
    centre = data.geom_xpos[geoms] @ d
    half = np.abs(data.geom_xmat[geoms].reshape(-1, 3, 3)[:, :, 2] @ d) * m.geom_size[geoms, 1]  # capsule axis
    radius = m.geom_size[geoms, 0]
    base = rest.pos @ d
    return float((centre - half - radius).min() - base), float((centre + half + radius).max() - base)


def footprint_gap(a: EntitySpec, pose_a: Pose, b: EntitySpec, pose_b: Pose) -> float:
    """Smallest horizontal distance (m) between the surface samples of two entities at the given poses."""
    pa = (quat_rotate(pose_a.quat, a.surface_vertices(512)) + pose_a.pos)[:, :2]
    pb = (quat_rotate(pose_b.quat, b.surface_vertices(512)) + pose_b.pos)[:, :2]
    return float(np.sqrt(((pa[:, None] - pb[None]) ** 2).sum(-1)).min())


MAX_OPEN_SPEED = 3.0  # rad/s: peak joint speed of a hand opening after the release


def hold_then_open(s: DemoScript, hand: int, times: dict[str, float]) -> float:
    """Fingers close during the grasp phase, stay closed while holding and open fully after release
    (back to the pre-shape, which is collision-free at the grasp); returns when they are open.

    The opening takes half the time from release to end, or longer if its largest joint travel would
    otherwise peak above :data:`MAX_OPEN_SPEED` (a minimum-jerk move peaks at 1.875 × its mean speed;
    the bowl grasp's 1.3 rad in 0.25–0.35 s peaked at 8–11 rad/s, and the finger servos lagged 0.5 rad
    behind it). ``times["end"]`` then moves later by as much: callers read it after this call."""
    g = s.grasps[hand]
    loose = g.open_joints * 0.5 + g.closed_joints * 0.5
    after = times["end"] - times["release"]
    opening = max(0.5 * after, 1.875 * float(np.abs(g.grip_joints - g.open_joints).max()) / MAX_OPEN_SPEED)
    t_open = times["release"] + opening
    times["end"] = max(times["end"], t_open + 0.5 * after)
    s.key_fingers(hand, times["grasp"], loose)
    s.key_fingers(hand, times["approach"] - 0.1, g.grip_joints)
    s.key_fingers(hand, times["release"], g.grip_joints)
    s.key_fingers(hand, t_open, g.open_joints)
    s.key_fingers(hand, times["end"], g.open_joints)
    s.hold(hand, times["approach"] - 0.1, times["release"])
    return t_open


def back_away(
    s: DemoScript, hand: int, t_open: float, t_end: float, rest_entity: Pose, out: float = 0.015, up: float = 0.03
) -> None:
    """After the fingers opened, the wrist withdraws a little along its palm normal (off the handle or
    wall) and rises."""
    w = s.wrist_for_entity(hand, rest_entity)
    volar = quat_rotate(w.quat, np.array([0.0, 1.0, 0.0]))
    s.key_wrist(hand, t_open, w)
    s.key_wrist(hand, t_end, Pose(w.pos - out * volar + np.array([0.0, 0.0, up]), w.quat))


def min_entity_distance(scene, demo, t0: float, t1: float, stride: int = 3) -> float:
    """Smallest distance (m) between the tool's and the object's geoms over frames in [t0, t1]."""
    m = scene.model
    data = mujoco.MjData(m)
    best = np.inf
    first, last = int(t0 * demo.fps), min(int(t1 * demo.fps), demo.num_frames - 1)
    for t in range(first, last + 1, stride):
        scene.set_configuration(data, wrist_pos=demo.wrist_pos[t], wrist_quat=demo.wrist_quat[t],
                                joint_pos=demo.joint_pos[t], entity_pos=demo.entity_pos[t],
                                entity_quat=demo.entity_quat[t], forward=False)  # fmt: skip
        for a in scene.entity_geoms(0):
            for b in scene.entity_geoms(1):
                best = min(best, mujoco.mj_geomDistance(m, data, int(a), int(b), 0.02, _GEOM_FROMTO))
    return float(best)


def settle_hand(
    script: DemoScript,
    hand: int,
    slot: int,
    wrist: Pose,
    joints,
    direction,
    *,
    max_dist: float = 0.2,
    step: float = 0.001,
    margin: float = 0.0015,
) -> Pose:
    """Slide the hand (pose ``wrist``, fingers at ``joints``) along ``direction`` from a clear start
    until one of its geoms comes within ``margin`` of the resting entity ``slot`` or the table."""
    m = script.scene.model
    data = script.posed_data(hand, wrist, joints)
    hand_geoms = np.flatnonzero(np.isin(m.geom_bodyid, script.scene.hand_body_ids[hand]))
    obstacles = list(script.scene.entity_geoms(slot)) + [m.geom("table").id]
    u = np.asarray(direction, float) / np.linalg.norm(direction)
    a = script.scene.wrist_qpos_adr[hand]
    fromto = np.zeros(6)
    k = 0
    for k in range(int(max_dist / step) + 1):
        data.qpos[a : a + 3] = wrist.pos + u * k * step
        mujoco.mj_kinematics(m, data)
        worst = min(
            mujoco.mj_geomDistance(m, data, int(g), int(o), 0.05, fromto) for g in hand_geoms for o in obstacles
        )
        if worst < margin:
            k = max(k - 1, 0)
            break
    return Pose(wrist.pos + u * k * step, wrist.quat)


def hand_points_in_entity(script: DemoScript, hand: int, n_per_geom: int = 5) -> tuple[np.ndarray, np.ndarray]:
    """Points along the hand's collision capsules (closed grasp) in its entity's frame, and their radii."""
    g = script.grasps[hand]
    rest = script.entity_rest[HAND_ENTITY_SLOT[hand]]
    data = script.posed_data(hand, rest.compose(g.wrist_in_entity), g.closed_joints)
    m = script.scene.model
    inv = rest.inverse()
    pts, rad = [], []
    for gid in np.flatnonzero(np.isin(m.geom_bodyid, script.scene.hand_body_ids[hand])):
        axis = data.geom_xmat[gid].reshape(3, 3)[:, 2]
        half = m.geom_size[gid, 1]
        for s in np.linspace(-1.0, 1.0, n_per_geom):
            p = data.geom_xpos[gid] + axis * half * s
            pts.append(inv.pos + quat_rotate(inv.quat, p))
            rad.append(m.geom_size[gid, 0])
    return np.array(pts), np.array(rad)


def lowest_point(s: DemoScript, hand: int, entity: EntitySpec, quat) -> float:
    """Lowest z (relative to the entity origin) of the entity and the hand holding it, for orientation quat."""
    pts, rad = hand_points_in_entity(s, hand)
    verts = entity.surface_vertices(512)
    z = np.concatenate([quat_rotate(np.asarray(quat), verts)[:, 2], quat_rotate(np.asarray(quat), pts)[:, 2] - rad])
    return float(z.min())


def above_table(s: DemoScript, hand: int, entity: EntitySpec, pose: Pose, clear: float = 0.02) -> Pose:
    """``pose`` raised if needed so the entity and the hand holding it stay ``clear`` above the table."""
    z_min = TABLE_TOP_Z + clear - lowest_point(s, hand, entity, pose.quat)
    return Pose(np.array([pose.pos[0], pose.pos[1], max(pose.pos[2], z_min)]), pose.quat)


def kinematic_clearance(scene, demo, *, stride: int = 2) -> float:
    """Deepest unwanted interpenetration (m, ≥ 0) over the demo, every ``stride``-th frame: hands in the
    table or in the other hand's entity, and tool–object outside the use phase (pressing the tool into
    the object while using it is wanted and checked by the plausibility report instead)."""
    m = scene.model
    data = mujoco.MjData(m)
    which = np.full(m.ngeom, -1)  # 0/1: hand, 10+s: entity slot s, 20: table
    for h in range(2):
        which[np.isin(m.geom_bodyid, scene.hand_body_ids[h])] = h
    for slot in range(scene.num_entities):
        which[scene.entity_geoms(slot)] = 10 + slot
    which[m.geom("table").id] = 20
    use = PHASES.index("use")
    worst = 0.0
    for t in range(0, demo.num_frames, stride):
        scene.set_configuration(data, wrist_pos=demo.wrist_pos[t], wrist_quat=demo.wrist_quat[t],
                                joint_pos=demo.joint_pos[t], entity_pos=demo.entity_pos[t],
                                entity_quat=demo.entity_quat[t], forward=False)  # fmt: skip
        mujoco.mj_collision(m, data)
        n = data.ncon
        if not n:
            continue
        a, b = which[data.contact.geom1[:n]], which[data.contact.geom2[:n]]
        a, b = np.minimum(a, b), np.maximum(a, b)
        bad = ((a == 0) & (b == 11)) | ((a == 1) & (b == 10)) | ((a <= 1) & (b == 20))
        if demo.phase[t] != use:
            bad |= (a == 10) & (b == 11)
        if bad.any():
            worst = max(worst, float(-data.contact.dist[:n][bad].min()))
    return worst


def first_clear(scene, make, *, tolerance: float = 0.003, attempts: int = 6):
    """Call ``make()`` (a demo generator drawing from its rng) until :func:`kinematic_clearance` of
    the demo is within ``tolerance``; return the clearest demo if no attempt is."""
    best = None
    for _ in range(attempts):
        demo = make()
        depth = kinematic_clearance(scene, demo)
        if depth <= tolerance:
            return demo
        if best is None or depth < best[0]:
            best = (depth, demo)
    return best[1]


def frame_quat(x, z) -> np.ndarray:
    """Quaternion of the right-handed frame with (orthogonal) axes x and z."""
    x = np.asarray(x, float) / np.linalg.norm(x)
    z = np.asarray(z, float) / np.linalg.norm(z)
    return mat_to_quat(np.stack([x, np.cross(z, x), z], axis=1))


def edge_grasp(
    s: DemoScript, plate: EntitySpec, rng: np.random.Generator, *, lean: tuple[float, float] = (0.5, 0.75)
) -> None:
    """Left hand on a thin plate's +y edge (plate half extents in ``meta``): palm facing the edge,
    fingers along it (towards +x) and curled behind the plate (−z face), thumb on the other face. The
    plate leans into the curled fingers by ``lean`` rad (default 30–45°), so it must lie on them (a
    horizontal sheet, a tilted board); a hanging sheet needs :func:`pinch_grasp`. A heavy plate needs
    a steeper lean (more of its weight on the fingers): a 150–250 g board at 30–45° pivots out of the
    grip at once. Compute it with the plate high in the air: the table is an obstacle of the closure.

    Two things make it hold in physics. The hand sits along the edge so that the curled fingertips
    touch behind the plate 1.5–3 cm short of the centre of mass (along the edge, on the wrist's side):
    the thumb, pressing from the other face nearer the wrist still, and the weight beyond them then
    balance about the fingertips (with the hand wherever the edge point fell, 10–45 % of the
    half-length off the middle, the weight often acted on the thumb's side and the plate tipped out of
    the grip). And the thumb's pre-shape is chosen (:func:`_opposed_thumb`) so that its pad closes
    onto the free face nearer the edge than the fingertips: the plate is clamped by a lever against
    its weight's torque about the edge. With the pre-shape alone the thumb met the face with its base
    and stopped 6–11 mm off it, and a sheet held that way pivoted out of the grip in the first steps."""
    a, b, c = plate.meta["half_extents"]
    beta = uniform(rng, *lean)
    cb, sb = np.cos(beta), np.sin(beta)
    plate_axes_in_hand = np.stack([[1, 0, 0], [0, -cb, -sb], [0, sb, -cb]], axis=1)
    r_hand = plate_axes_in_hand.T  # hand axes in plate coordinates (columns)
    p_hand = np.array([0.07, uniform(rng, 0.03, 0.037), -0.0355 - c - 0.001])
    shape = preshape(curl=0.2, thumb_opposition=uniform(rng, 0.5, 0.7))
    centre_x = -uniform(rng, 0.015, 0.03)  # where the fingertips' support lands along the edge
    g = s.grasp(LEFT, Pose.of(np.array([0.0, b, 0.0]) - r_hand @ p_hand, mat_to_quat(r_hand)), shape)
    tips = [p for _, d, p in _distal_contacts(s, LEFT, g) if d < _PAD_TOUCH]
    shift = centre_x - (np.mean(tips, axis=0)[0] if tips else 0.0)
    shift = float(np.clip(shift, -0.9 * a, 0.9 * a))
    g = s.grasp(LEFT, Pose(g.wrist_in_entity.pos + np.array([shift, 0.0, 0.0]), g.wrist_in_entity.quat), shape)
    s.grasp(LEFT, g.wrist_in_entity, _opposed_thumb(s, LEFT, g), standoff=False)


# Thumb-index pad pinch of the MANO hand: with these joint angles the distal pads of thumb and index
# face each other 0.4 mm apart, 8–9 mm from the tips, and flexing either finger closes the gap (found
# offline by minimising the pad gap's error with both constraints as penalties). Middle, ring and
# little finger stay tucked out of the way.
PINCH_JOINTS = dict(index1z=0.892, index2=0.892, index3=0.446, thumb1x=-0.263, thumb1y=-0.003, thumb1z=0.509,
                    thumb2z=0.203, thumb3=0.473, middle1z=1.2, middle2=1.3, middle3=0.8,
                    ring1z=1.2, ring2=1.3, ring3=0.8, pinky1z=1.2, pinky2=1.3, pinky3=0.8)  # fmt: skip
PINCH_GAP = 0.0004  # m between the pads: a 1 mm sheet is squeezed 0.3 mm into each


def pinch_joints() -> np.ndarray:
    """The (22,) joint angles of the fixed pinch."""
    return with_joints(preshape(curl=0.3, thumb_opposition=1.0), **PINCH_JOINTS)


def pinch_pads(s: DemoScript, hand: int, joints: np.ndarray) -> tuple[np.ndarray, np.ndarray, float, mujoco.MjData]:
    """Closest points of the thumb and index distal pads (hand frame, m) with the fingers at
    ``joints``, their signed gap (m, < 0 when they overlap) and the posed data (wrist at the origin:
    hand frame = world)."""
    m = s.scene.model
    prefix = s.scene.hands[hand].prefix
    data = s.posed_data(hand, Pose.of([0.0, 0.0, 0.0]), joints)
    thumb, index = (int(np.flatnonzero(m.geom_bodyid == data.body(prefix + f).id)[0]) for f in ("thumb3", "index3"))
    fromto = np.zeros(6)
    gap = mujoco.mj_geomDistance(m, data, thumb, index, 0.1, fromto)
    return fromto[:3], fromto[3:], gap, data


def pinch_grasp(s: DemoScript, plate: EntitySpec, rng: np.random.Generator, hand: int = LEFT) -> None:
    """``hand`` pinches a thin plate near its +y edge between the thumb and index pads, the pads
    opposite each other across the plate. A hanging sheet is held by friction alone: the two contacts
    must face each other and exist from the first frame (a 5 g sheet that one pad touches first is
    knocked out before the other arrives), so the plate's mid-plane is put halfway between the pads
    of the fixed pinch (:data:`PINCH_JOINTS`, pads :data:`PINCH_GAP` apart) and each pad starts
    0.3 mm into it. The +z face is on the index side; the pinch sits 1.2–2 cm in from the edge,
    within 5 % of the edge's middle (the centre of mass hangs under it: a two-pad pinch has little
    torsional grip), the hand turned up to ±0.3 rad about the pinch axis."""
    a, b, _ = plate.meta["half_extents"]
    pinch = pinch_joints()
    thumb_pad, index_pad, _, data = pinch_pads(s, hand, pinch)
    mid = 0.5 * (thumb_pad + index_pad)
    z = (index_pad - thumb_pad) / np.linalg.norm(index_pad - thumb_pad)  # across the plate
    to_palm = data.site(s.scene.hands[hand].prefix + "palm_center").xpos - mid
    y = to_palm - (to_palm @ z) * z
    y /= np.linalg.norm(y)
    roll = uniform(rng, -0.3, 0.3)
    y = np.cos(roll) * y + np.sin(roll) * np.cross(z, y)
    x = np.cross(y, z)
    edge_point = mid + uniform(rng, 0.012, 0.02) * y  # where the plate's +y edge crosses the pinch
    centre = edge_point - b * y - uniform(rng, -0.05, 0.05) * a * x
    wrist_in_plate = Pose.of(centre, mat_to_quat(np.stack([x, y, z], axis=1))).inverse()
    # the pads already press in: closing stops at once and marks them as touching
    s.grasp(hand, wrist_in_plate, pinch, standoff=False, fingers=("thumb", "index"), margin=-0.0002)


# thumb pre-shapes tried by _opposed_thumb: CMC (1x, 1y) and MCP abduction (2y) angles, rad
_THUMB_GRID = {"thumb1x": np.linspace(-0.6, 0.7, 6), "thumb1y": np.linspace(-0.5, 0.6, 5), "thumb2y": (-0.3, 0.0, 0.3)}
_PAD_TOUCH = 0.0015  # m: the thumb's distal phalanx this close to the face touches it
_RIM_CLEAR = 0.003  # m: the thumb's contact at least this far in from the edge (on the rim it pushes the plate out)
_EDGE_LEVER = 0.015  # m: wanted distance (towards the edge) of the thumb's contact from the fingertips' ones


def _distal_contacts(s: DemoScript, hand: int, g, joints=None, fingers=("index", "middle", "ring", "pinky")):
    """[(finger, distance m, closest plate point in the entity frame)] of each finger's distal phalanx
    for grasp ``g`` (fingers at ``joints``, default its contact pose)."""
    scene = s.scene
    m = scene.model
    slot = HAND_ENTITY_SLOT[hand]
    rest = s.entity_rest[slot]
    inv = rest.inverse()
    names = scene.hands[hand].link_names
    data = s.posed_data(hand, rest.compose(g.wrist_in_entity), g.closed_joints if joints is None else joints)
    out = []
    for finger in fingers:
        best = (np.inf, np.zeros(3))
        for gg in np.flatnonzero(m.geom_bodyid == scene.link_body_ids[hand, names.index(f"{finger}3")]):
            for e in scene.entity_geoms(slot):
                d = mujoco.mj_geomDistance(m, data, int(gg), int(e), 0.05, _GEOM_FROMTO)
                if d < best[0]:
                    best = (d, inv.pos + quat_rotate(inv.quat, _GEOM_FROMTO[3:]))
        out.append((finger, *best))
    return out


def _opposed_thumb(s: DemoScript, hand: int, g) -> np.ndarray:
    """The pre-shape (22,) of edge grasp ``g`` with the thumb CMC/MCP abduction angles (from
    :data:`_THUMB_GRID`) whose closing brings the thumb's distal phalanx onto the free face, level
    with the touching fingertips behind it (along the edge) and :data:`_EDGE_LEVER` nearer the edge
    than they are. Candidates are skipped whose open thumb already penetrates the plate, whose thumb
    ends off it, on its rim (within :data:`_RIM_CLEAR` of the edge: its press would push the plate out
    of the hand) or on the fingers' face, or whose proximal phalanx closes into the plate (the thumb's
    base across the edge); ``g``'s pre-shape is kept if none is left. (The thumb reaches the face only
    a few cm from the fingertips, towards the wrist: the closest it gets wins.)"""
    scene = s.scene
    slot = HAND_ENTITY_SLOT[hand]
    tips = [p for _, d, p in _distal_contacts(s, hand, g) if d < _PAD_TOUCH]
    if not tips:
        return g.open_joints
    target = np.mean(tips, axis=0)  # plate frame: x along the edge, y towards the edge, fingers at z = −c
    b_half, c_half = s.entities[slot].meta["half_extents"][1:]
    wrist = s.entity_rest[slot].compose(g.wrist_in_entity)
    thumb = np.char.startswith(np.array(DOF_NAMES), "j_thumb")
    thumb_geoms = hand_link_geoms(s, hand, [n for n in s.scene.hands[hand].link_names if n.startswith("thumb")])
    best, best_cost = g.open_joints, np.inf
    for a in _THUMB_GRID["thumb1x"]:
        for b in _THUMB_GRID["thumb1y"]:
            for c in _THUMB_GRID["thumb2y"]:
                open_q = with_joints(g.open_joints, thumb1x=a, thumb1y=b, thumb2y=c)
                start = np.where(thumb, open_q, g.closed_joints)
                data = s.posed_data(hand, wrist, start)
                if entity_gap(s, hand, data, thumb_geoms) < 0.0:
                    continue
                closed = close_fingers(scene, data, hand, start, entity_slots=(slot,), fingers=("thumb",)).joint_pos
                _, d, point = _distal_contacts(s, hand, g, closed, ("thumb",))[0]
                if d >= _PAD_TOUCH or point[2] < 0.5 * c_half or point[1] > b_half - _RIM_CLEAR:
                    continue  # not touching, or on the rim or the fingers' face instead of the free one
                if entity_gap(s, hand, s.posed_data(hand, wrist, closed), thumb_geoms) < -_PAD_TOUCH:
                    continue  # a proximal phalanx closed into the plate (the thumb's base across its edge)
                lever = point[1] - target[1]  # > 0: the thumb nearer the edge than the fingertips
                cost = abs(point[0] - target[0]) + 2.0 * max(0.0, _EDGE_LEVER - lever)
                if cost < best_cost:
                    best, best_cost = open_q, cost
    return best


def hand_link_geoms(s: DemoScript, hand: int, links) -> np.ndarray:
    """Indices of the colliding geoms of ``hand``'s links named in ``links`` (``LINK_NAMES`` names)."""
    m = s.scene.model
    names = s.scene.hands[hand].link_names
    bodies = [s.scene.link_body_ids[hand, names.index(n)] for n in links]
    return np.flatnonzero(np.isin(m.geom_bodyid, bodies) & (m.geom_contype > 0))


def entity_gap(s: DemoScript, hand: int, data: mujoco.MjData, geoms) -> float:
    """Smallest signed distance (m, < 0 inside) between the hand geoms ``geoms`` and the hand's entity,
    as posed in ``data`` (distances beyond 0.1 m read as 0.1)."""
    m = s.scene.model
    return min(mujoco.mj_geomDistance(m, data, int(g), int(e), 0.1, _GEOM_FROMTO)
               for g in geoms for e in s.scene.entity_geoms(HAND_ENTITY_SLOT[hand]))  # fmt: skip


def solve_gap(s: DemoScript, hand: int, joints: np.ndarray, geoms, wrist_at, start: float, gap: float, *,
              iterations: int, tolerance: float | None = None) -> float:  # fmt: skip
    """The parameter ``x`` of a wrist placement ``wrist_at(x)`` (world pose) at which ``geoms`` (fingers
    at ``joints``) are ``gap`` m from the hand's entity: ``x`` starts at ``start`` and moves by the
    measured gap's error, ``iterations`` times or until within ``tolerance``; the last ``x`` measured
    is returned. Along the surface normal one step is nearly exact."""
    x = start
    for _ in range(iterations):
        error = gap - entity_gap(s, hand, s.posed_data(hand, wrist_at(x), joints), geoms)
        if (tolerance is not None and abs(error) < tolerance) or _ == iterations - 1:
            break
        x += error
    return x


def tray_grasp(s: DemoScript, plate: EntitySpec, rng: np.random.Generator) -> None:
    """The left hand carries a horizontal thin plate by its +y edge on its palm-up fingers: the fingers
    nearly straight under the plate, pointing into it (towards −y), the edge over the palm's distal end.

    The plate's weight rests on the fingers along a span that reaches past its centre of mass, so it
    cannot tip about the edge, and the four fingers side by side keep it from rolling about their axis.
    Friction on them holds it through the demo's slow motions. (The edge grasp, fingers along the edge,
    balanced a sheet on two or three points, and it pivoted out during the reset settling.)

    The thumb stays open above the edge. No thumb pre-shape of :func:`_opposed_thumb`'s grid reaches
    the top face here without its base crossing the edge: on seeds 0–23 none touched, and those that
    came down onto the face had a proximal phalanx 3–7 mm inside the sheet, which threw it 8–11 cm at
    the reset. Compute the grasp with the plate high in the air."""
    _, b, c = plate.meta["half_extents"]
    slot = HAND_ENTITY_SLOT[LEFT]
    rest = s.entity_rest[slot]
    shape = preshape(curl=uniform(rng, 0.0, 0.08), thumb_opposition=uniform(rng, 0.8, 1.0))
    # plate axes in the left hand's coordinates (x fingers, y volar, z towards the little finger): plate
    # x = −hand z, plate y (towards the held edge) = −hand x, plate z = hand y (up)
    r_plate = np.stack([[0.0, 0.0, -1.0], [-1.0, 0.0, 0.0], [0.0, 1.0, 0.0]], axis=1)
    edge_x = uniform(rng, *_TRAY_EDGE_X)  # hand x of the held edge
    across = uniform(rng, -0.01, 0.01)  # hand z of the plate's centre line
    fingers = hand_link_geoms(s, LEFT, [f + k for f in FINGERS[:4] for k in FLEX_SUFFIX[f]])

    def wrist_in_plate(plane: float) -> Pose:  # plane: hand y of the plate's lower face
        return Pose.of([edge_x + b, plane + c, across], mat_to_quat(r_plate)).inverse()

    # 0.02: a first guess of the plane, corrected from the measured gap
    plane = solve_gap(s, LEFT, shape, fingers, lambda y: rest.compose(wrist_in_plate(y)), 0.02, _TRAY_GAP,
                      iterations=3, tolerance=1e-4)  # fmt: skip
    wrist = wrist_in_plate(plane)
    s.grasp(LEFT, wrist, shape, standoff=True)


_TRAY_EDGE_X = (0.07, 0.085)  # m: hand x of the held edge, over the palm's distal end (the fingers start at ~0.088)
_TRAY_GAP = 0.0005  # m between the open fingers and the plate's lower face before they close
