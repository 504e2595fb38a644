"""Wipe: the right hand wipes a whiteboard with a brush while the left hand holds the board.

Counterparts of OakInk2 ``817fb@0`` (big brush / whiteboard) and ``fc88d@0`` (small brush /
whiteboard). The brush rests face down on the table to the right; the right hand grips its handle from
above (fingers wrapped round the handle, thumb along it towards the head), lifts it, turns the
bristle face onto the board and wipes back-and-forth strokes (broadside, optionally drifting sideways:
zig-zag) with the bristles pressed a millimetre or two into the board surface, then puts the brush
back and lets go. The left hand either

* ``tilted``: holds the board by its left edge (thumb on the writing face, fingers behind it), lifted
  off the table, and tilts it up 20–60° towards the viewer for the wiping; the board is in the hand
  from the first frame (the OakInk2 primitive starts with the board already picked up), or
* ``flat``: pins the board, lying on the table, down at its near-left corner with its fingertips.

Only ``flat`` is drawn today (``TILTED_SHARE = 0``): the tilted board falls out of its edge pinch at
physical grip forces (see :func:`_generate_wipe`).

The thin-plate :func:`~dexfuture.data.demos.tasks.helpers.edge_grasp` it uses is shared with the shear tasks.
"""

from __future__ import annotations

import mujoco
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
from dexfuture.data.demos.tasks.helpers import (
    edge_grasp,
    first_clear,
    frame_quat,
    hand_points_in_entity,
    settle_hand,
    with_joints,
)
from dexfuture.geometry.rotations import quat_mul, quat_rotate, quat_slerp
from dexfuture.sim.entities import EntitySpec, Primitive
from dexfuture.sim.scene import TABLE_TOP_Z

WOOD = (0.55, 0.36, 0.20, 1.0)
BRISTLE = (0.20, 0.20, 0.22, 1.0)
WHITE = (0.95, 0.95, 0.93, 1.0)

# Thumb pre-shape that starts extended above the palm plane (dorsal), so that closing it brings the
# thumb down onto a handle or face instead of pointing it into the object (see common.preshape).
THUMB_ALONG = {"thumb1x": 0.0, "thumb1y": 0.5, "thumb1z": -0.4, "thumb2y": 0.0, "thumb2z": -0.2, "thumb3": 0.0}
# m: the brush grasp's fingers stay this far above the bristle face (the board under it while wiping is
# pressed 1–2.5 mm into the bristles' plane; a fingertip on that plane was pushed 0.6 rad off by the board)
BRUSH_FINGER_CLEARANCE = 0.004
# rad: the brush grip's fingers close this much past their planned press (DemoScript.grasp): dragged over the board,
# the brush slips and turns in a grip sized by its weight (floor on 24 validation demos each: big 1 and small 0
# wiped at 0, 19 and 13 at 0.05; the thumb, along the handle, keeps its press)
BRUSH_GRIP_SQUEEZE = 0.05


# ---- entities ---------------------------------------------------------------------------------
def _brush(rng: np.random.Generator, *, kind: str) -> EntitySpec:
    """Brush in its own frame: the bristle face is the z = 0 plane (bristles point −z), the head's long
    axis is x; the handle leaves the back of the head towards −x, pitched up so fingers fit under it."""
    if kind == "big":
        bx, by, bz = uniform(rng, 0.055, 0.065), uniform(rng, 0.022, 0.026), uniform(rng, 0.008, 0.010)
        back = uniform(rng, 0.006, 0.008)
        hl, hw, hh = uniform(rng, 0.050, 0.060), uniform(rng, 0.011, 0.013), uniform(rng, 0.008, 0.010)
        mass = uniform(rng, 0.13, 0.17)
    else:
        bx, by, bz = uniform(rng, 0.032, 0.040), uniform(rng, 0.014, 0.017), uniform(rng, 0.006, 0.008)
        back = uniform(rng, 0.005, 0.006)
        hl, hw, hh = uniform(rng, 0.045, 0.052), uniform(rng, 0.009, 0.011), uniform(rng, 0.007, 0.008)
        mass = uniform(rng, 0.05, 0.07)
    pitch = uniform(rng, 0.22, 0.32)  # rad, handle rising towards its end
    top = 2 * bz + 2 * back
    start = np.array([-bx + 0.012, 0.0, top - hh])  # where the handle axis leaves the head
    axis = np.array([-np.cos(pitch), 0.0, np.sin(pitch)])
    center = start + axis * hl
    bristles = Primitive("box", (bx, by, bz), pos=(0.0, 0.0, bz), rgba=BRISTLE, role="bristles")
    head = Primitive("box", (bx + 0.002, by + 0.002, back), pos=(0.0, 0.0, 2 * bz + back), rgba=WOOD, role="head")
    handle = Primitive("box", (hl, hw, hh), pos=tuple(center), quat=tuple(rot([0, 1, 0], pitch)), rgba=WOOD,
                       role="handle")  # fmt: skip
    meta = {"bristle_half_extents": (bx, by, bz), "handle_center": tuple(center), "handle_axis": tuple(axis),
            "handle_half_extents": (hl, hw, hh), "handle_pitch": pitch}  # fmt: skip
    name = "big_brush" if kind == "big" else "small_brush"
    return EntitySpec(name, "tool", (bristles, head, handle), mass=mass, friction=1.0, meta=meta)


def _whiteboard(rng: np.random.Generator) -> EntitySpec:
    """Whiteboard: a thin white plate in its own xy plane (writing face +z), centred at the origin."""
    a, b, c = uniform(rng, 0.100, 0.130), uniform(rng, 0.130, 0.160), uniform(rng, 0.004, 0.006)
    plate = Primitive("box", (a, b, c), rgba=WHITE, role="surface")
    return EntitySpec("whiteboard", "object", (plate,), mass=uniform(rng, 0.15, 0.25), friction=0.6,
                      meta={"half_extents": (a, b, c)})  # fmt: skip


# ---- demo -------------------------------------------------------------------------------------
def _brush_grasp(s: DemoScript, brush: EntitySpec, rng: np.random.Generator) -> None:
    """Right hand over the handle: fingers across it (brush −y), palm rolled to the handle's pitch,
    handle under the proximal phalanges, thumb along the handle towards the head."""
    hc = np.asarray(brush.meta["handle_center"])
    ax = np.asarray(brush.meta["handle_axis"])
    hl, _, hh = brush.meta["handle_half_extents"]
    phi = brush.meta["handle_pitch"]
    gp = hc + ax * hl * uniform(rng, 0.2, 0.35)
    fingers = np.array([uniform(rng, -0.08, 0.08), -1.0, 0.0])
    volar = np.array([-np.sin(phi), 0.0, -np.cos(phi)])
    q = hand_frame(fingers, volar)
    x_loc = quat_rotate(q, [1.0, 0.0, 0.0])
    y_loc = quat_rotate(q, [0.0, 1.0, 0.0])
    wrist = gp - x_loc * uniform(rng, 0.097, 0.104) - y_loc * (hh + 0.0125)
    shape = with_joints(preshape(curl=0.15), **THUMB_ALONG)
    # Closed without the table: the fingers wrap round the thin handle, their tips under it (closing
    # against the table stopped them beside the handle where their curl first dips towards it, and the
    # brush, pressed from above with nothing under it, slid out of the hand at the lift). The wrapped
    # grasp is used if it clears the table (and so the board under the bristles) by BRUSH_FINGER_CLEARANCE.
    g = s.grasp(RIGHT, Pose.of(wrist, q), shape, include_table=False, squeeze=BRUSH_GRIP_SQUEEZE)
    data = s.posed_data(RIGHT, s.entity_rest[0].compose(g.wrist_in_entity), g.grip_joints)
    m = s.scene.model
    hand_geoms = np.flatnonzero(np.isin(m.geom_bodyid, s.scene.hand_body_ids[RIGHT]))
    fromto = np.zeros(6)
    clearance = min(mujoco.mj_geomDistance(m, data, int(h), m.geom("table").id, 0.05, fromto) for h in hand_geoms)
    if clearance < BRUSH_FINGER_CLEARANCE:
        s.grasp(RIGHT, g.wrist_in_entity, shape, standoff=False, squeeze=BRUSH_GRIP_SQUEEZE)


def _board_press_grasp(s: DemoScript, board_rest: Pose, board: EntitySpec, rng: np.random.Generator) -> None:
    """Left hand pinning the board (on the table) at its near-left corner with its fingertips."""
    a, b, c = board.meta["half_extents"]
    fingers = quat_rotate(board_rest.quat, [1.0, uniform(rng, -0.25, -0.05), -uniform(rng, 0.08, 0.14)])
    q = hand_frame(fingers, [0.0, 0.0, -1.0])
    corner = board_rest.pos + quat_rotate(board_rest.quat, [-a, b, c])
    inset = quat_rotate(board_rest.quat, [uniform(rng, -0.03, 0.03), -uniform(rng, 0.025, 0.04), 0.12])
    joints = with_joints(preshape(curl=uniform(rng, 0.25, 0.35)), thumb1y=0.3, thumb1z=-0.3)
    wrist = settle_hand(s, LEFT, 1, Pose.of(corner + inset, q), joints, [0.0, 0.0, -1.0])
    s.grasp(LEFT, board_rest.inverse().compose(wrist), joints)


def _free_boxes(s: DemoScript, board: EntitySpec, margin: float) -> list[tuple[np.ndarray, np.ndarray]]:
    """Boxes (lo, hi) in board xy coordinates clear of the left hand (on the writing-face side): the
    board right of the hand, and the parts beyond each of its points along x, right of the rest."""
    a, b, c = board.meta["half_extents"]
    pts, rad = hand_points_in_entity(s, LEFT)
    p, r = pts[pts[:, 2] > -c], rad[pts[:, 2] > -c] + margin  # on or above the writing face
    on_board = (p[:, 0] + r > -a) & (p[:, 0] - r < a) & (p[:, 1] + r > -b) & (p[:, 1] - r < b)
    p, r = p[on_board], r[on_board]
    boxes = []
    for x_lo in np.r_[-a, p[:, 0] + r]:
        blocking = p[:, 0] + r > x_lo + 1e-9
        y_hi = min(b, float((p[blocking, 1] - r[blocking]).min())) if blocking.any() else b
        boxes.append((np.array([x_lo, -b]), np.array([a, y_hi])))
    return boxes


def generate_wipe(scene, entities: list[EntitySpec], rng: np.random.Generator, *, task: str, seed: int):
    """A wipe demo; placements and motion are re-drawn (same rng stream) in the rare case that the
    kinematic check finds a hand or the brush passing through something."""
    return first_clear(scene, lambda: _generate_wipe(scene, entities, rng, task=task, seed=seed))


TILTED_SHARE = 0.0  # share of demos with the board held up (it was 0.6 while grasps were held by penetration)


def _generate_wipe(scene, entities: list[EntitySpec], rng: np.random.Generator, *, task: str, seed: int):
    brush, board = entities[0], entities[1]
    s = DemoScript(scene, entities, task=task, seed=seed)
    # The tilted variant is kept in the code but not drawn: with grip forces in a physical range (issue 12)
    # a board held up by one edge between thumb and fingers falls out of the pinch in the first 8 steps
    # under the PD floor on every seed tried (10 of 10); it needs a grasp that supports the board from below.
    style = "tilted" if rng.uniform() < TILTED_SHARE else "flat"
    a, b, c = board.meta["half_extents"]
    bx, by, _ = brush.meta["bristle_half_extents"]

    # Brush face down on the table to the right, head pointing left (+y).
    brush_yaw = np.pi / 2 + uniform(rng, -0.2, 0.2)
    brush_rest = s.place(0, (uniform(rng, -0.12, -0.08), uniform(rng, -0.05, 0.0)), rot([0, 0, 1], brush_yaw))
    _brush_grasp(s, brush, rng)

    # Board: its pose during the use phase (world) and the left-hand grasp. Everything of the board
    # (and the hand holding it) stays beyond x_clear, in front of the resting brush and its hand.
    x_clear = _extent(s, RIGHT, brush_rest, brush)[1][0] + 0.025
    yaw = uniform(rng, -0.15, 0.15)
    if style == "tilted":
        alpha = uniform(rng, np.deg2rad(20), np.deg2rad(60))
        q_use = _board_quat(yaw, alpha)
        s.place(1, (0.1, 0.1), q_use, z=TABLE_TOP_Z + 0.3)  # grasp computed well above the table
        edge_grasp(s, board, rng, lean=(0.95, 1.05))  # at 0.5–0.75 the board pivots out at frame 0
        board_use = _held_board_pose(s, board, q_use, x_clear + uniform(rng, 0.0, 0.03), uniform(rng, -0.06, -0.02),
                                     uniform(rng, 0.015, 0.035))  # fmt: skip
        q0 = _board_quat(yaw + uniform(rng, -0.1, 0.1), uniform(rng, 0.05, 0.25))
        y0 = board_use.pos[1] + uniform(rng, 0.02, 0.05)
        board_start = _held_board_pose(s, board, q0, x_clear + uniform(rng, 0.0, 0.02), y0, uniform(rng, 0.015, 0.03))
        # the board turns on its way between the two poses: keep the sweep beyond x_clear as well
        lo_x = min(
            _extent(s, LEFT, Pose(board_start.pos + f * (board_use.pos - board_start.pos),
                                  _slerp(board_start.quat, board_use.quat, f)), board)[0][0]
            for f in np.linspace(0.0, 1.0, 6)
        )  # fmt: skip
        shift = np.array([max(0.0, x_clear - lo_x), 0.0, 0.0])
        board_use, board_start = Pose(board_use.pos + shift, board_use.quat), Pose(board_start.pos + shift, q0)
        s.place(1, board_start.pos, board_start.quat, z=board_start.pos[2])
    else:
        alpha = 0.0
        q_use = rot([0, 0, 1], yaw)
        lo_x = _extent_of_points(board.surface_vertices(512), np.zeros(512), Pose.of([0, 0, 0], q_use))[0][0]
        board_use = s.place(1, (x_clear - lo_x + uniform(rng, 0.0, 0.03), uniform(rng, -0.06, -0.02)), q_use)
        board_start = board_use
        _board_press_grasp(s, board_use, board, rng)

    # Wiping: brush axis in the board plane at angle psi from +y_board (towards −x_board = down the
    # slope / towards the viewer), broadside strokes along the brush's y axis, optional sideways drift.
    # A few candidate angles are tried; the one leaving the longest strokes on the free board wins.
    psi_range = (-1.0, 0.15) if style == "tilted" else (-1.9, 0.15)
    candidates = []
    for lo0, hi0 in _free_boxes(s, board, margin=0.02):
        if style == "tilted":
            hi0[0] = min(hi0[0], 0.35 * a)  # keep the brush hand low enough to stay in view
        grid = np.linspace(*psi_range, 8)
        for psi in grid + rng.uniform(-0.5, 0.5, 8) * (grid[1] - grid[0]):
            x_br = np.array([np.sin(psi), np.cos(psi), 0.0])
            y_br = np.cross([0.0, 0.0, 1.0], x_br)
            ext = np.abs(x_br[:2]) * bx + np.abs(y_br[:2]) * by + 0.008  # face footprint half-extents
            lo, hi = lo0 + ext, hi0 - ext
            if np.any(hi < lo):
                continue
            center2 = (lo + hi) / 2 + rng.uniform(-0.15, 0.15, 2) * (hi - lo)
            reach_s = _reach(center2, y_br[:2], lo, hi)
            candidates.append((reach_s, psi, x_br, y_br, center2, _reach(center2, x_br[:2], lo, hi)))
    if not candidates:
        raise RuntimeError(f"{task}/{seed}: no room on the board for the brush")
    top = max(c_[0] for c_ in candidates)
    good = [c_ for c_ in candidates if c_[0] >= min(0.8 * top, 0.045)]
    best = good[int(rng.integers(len(good)))]
    reach_s, psi, x_br, y_br, center2, reach_d = best
    amp = min(uniform(rng, 0.03, 0.06), 0.95 * reach_s)
    zigzag = bool(rng.uniform() < 0.4) and reach_d > 0.01
    drift = min(uniform(rng, 0.015, 0.04), 0.9 * reach_d) if zigzag else 0.0
    press = uniform(rng, 0.001, 0.0025)
    brush_in_board = Pose.of([center2[0], center2[1], c - press], frame_quat(x_br, [0.0, 0.0, 1.0]))
    on_board = board_use.compose(brush_in_board)
    normal = quat_rotate(board_use.quat, [0.0, 0.0, 1.0])
    stroke_dir = quat_rotate(board_use.quat, y_br)
    drift_dir = quat_rotate(board_use.quat, x_br)

    n_strokes = int(rng.integers(2, 6))
    use_s = min(n_strokes / uniform(rng, 0.8, 1.4), 5.5)
    times = standard_timeline(s, rng, use_s=use_s)
    t_a, t_u, t_r, t_l = times["approach"], times["use"], times["retreat"], times["release"]

    # Right hand: brush lift → turn → hover over the board → on the board → strokes → back.
    grasp_and_hold(s, RIGHT, times)
    rest_above = Pose(brush_rest.pos + [0, 0, uniform(rng, 0.06, 0.08)], brush_rest.quat)
    hover = Pose(on_board.pos + normal * uniform(rng, 0.03, 0.045), on_board.quat)
    # over the top between the two: well above both, so the brush clears the board edge and the left hand
    mid_pos = (rest_above.pos + hover.pos) / 2
    mid_pos[2] = max(rest_above.pos[2], hover.pos[2]) + uniform(rng, 0.04, 0.06)
    mid = Pose(mid_pos, _slerp(brush_rest.quat, on_board.quat, 0.5))
    s.key_entity(RIGHT, times["grasp"], brush_rest)
    s.key_entity(RIGHT, t_a, brush_rest)
    s.key_entity(RIGHT, t_a + 0.3 * (t_u - t_a), rest_above)
    s.key_entity(RIGHT, t_a + 0.6 * (t_u - t_a), mid)
    s.key_entity(RIGHT, t_u - 0.3, hover)
    s.key_entity(RIGHT, t_u, on_board)
    s.key_entity(RIGHT, t_r, on_board)
    s.key_entity(RIGHT, t_r + 0.22 * (t_l - t_r), hover)
    s.key_entity(RIGHT, t_r + 0.55 * (t_l - t_r), mid)
    s.key_entity(RIGHT, t_r + 0.8 * (t_l - t_r), rest_above)
    s.key_entity(RIGHT, t_l, brush_rest)
    lift_away(s, RIGHT, times, brush_rest)

    def strokes(t: np.ndarray) -> np.ndarray:
        ph = np.clip((t - t_u) / (t_r - t_u), 0.0, 1.0)
        on = ((t >= t_u) & (t <= t_r))[:, None]
        back_forth = amp * np.sin(2 * np.pi * n_strokes * ph)[:, None] * stroke_dir
        side = drift * np.sin(np.pi * ph)[:, None] * drift_dir if zigzag else 0.0
        return (back_forth + side) * on

    s.add_wrist_offset(RIGHT, strokes)

    # Left hand.
    if style == "tilted":
        g = s.grasps[LEFT]
        for t_k in (times["grasp"], times["end"]):
            s.key_fingers(LEFT, t_k, g.grip_joints)
        s.hold(LEFT, 0.0, times["end"] + 1.0)
        s.key_entity(LEFT, times["grasp"], board_start)
        s.key_entity(LEFT, t_a, board_start)
        # the board is up before the brush comes over and stays until the brush is back over its rest
        s.key_entity(LEFT, t_a + 0.45 * (t_u - t_a), board_use)
        s.key_entity(LEFT, t_r + 0.8 * (t_l - t_r), board_use)
        back = Pose((board_use.pos + board_start.pos) / 2, _slerp(board_use.quat, board_start.quat, 0.6))
        s.key_entity(LEFT, times["end"], back)
    else:
        grasp_and_hold(s, LEFT, times)
        w = s.wrist_for_entity(LEFT, board_use)
        s.key_wrist(LEFT, times["grasp"], Pose(w.pos + [0, 0, 0.06], w.quat))
        s.key_wrist(LEFT, t_a - 0.1, w)
        s.key_wrist(LEFT, t_l, w)
        lift_away(s, LEFT, times, board_use, height=0.05)

    s.params.update(
        style=style, tilt_deg=float(np.rad2deg(alpha)), n_strokes=n_strokes, stroke_amplitude_m=float(amp),
        zigzag=zigzag, drift_m=float(drift), press_m=press, brush_angle_rad=float(psi),
    )  # fmt: skip
    return s.build(times["end"])


def _board_quat(yaw: float, alpha: float) -> np.ndarray:
    """Board orientation: yaw about z, writing face tilted up by ``alpha`` towards the viewer (−x)."""
    return quat_mul(rot([0, 0, 1], yaw), rot([0, 1, 0], -alpha))


def _extent_of_points(pts: np.ndarray, rad: np.ndarray, pose: Pose) -> tuple[np.ndarray, np.ndarray]:
    """World bounding box (lo, hi) of points (entity frame) with radii, for the entity at ``pose``."""
    w = pose.pos + quat_rotate(pose.quat, pts)
    return (w - rad[:, None]).min(axis=0), (w + rad[:, None]).max(axis=0)


def _extent(s: DemoScript, hand: int, pose: Pose, entity: EntitySpec) -> tuple[np.ndarray, np.ndarray]:
    """World bounding box of the hand's entity at ``pose`` together with the hand holding it."""
    pts, rad = hand_points_in_entity(s, hand)
    verts = entity.surface_vertices(512)
    return _extent_of_points(np.concatenate([verts, pts]), np.concatenate([np.zeros(len(verts)), rad]), pose)


def _held_board_pose(s: DemoScript, board: EntitySpec, quat, x_min: float, y: float, z_min: float) -> Pose:
    """Board pose with orientation ``quat`` whose box with the holding hand starts at ``x_min`` (world x)
    and ``z_min`` above the table, the board centre at world ``y``."""
    lo, _ = _extent(s, LEFT, Pose.of([0.0, 0.0, 0.0], quat), board)
    return Pose.of([x_min - lo[0], y, TABLE_TOP_Z + z_min - lo[2]], quat)


def _reach(p, d, lo, hi) -> float:
    """How far one can go from p along ±d (unit, 2-D) and stay in the box [lo, hi]."""
    best = np.inf
    for k in range(2):
        if abs(d[k]) > 1e-9:
            best = min(best, (p[k] - lo[k]) / abs(d[k]), (hi[k] - p[k]) / abs(d[k]))
    return float(max(best, 0.0))


def _slerp(q0, q1, t: float) -> np.ndarray:
    return quat_slerp(np.asarray(q0), np.asarray(q1), t)


register_generator(TaskGenerator(
    name="wipe_board_big",
    make_entities=lambda rng: [_brush(rng, kind="big"), _whiteboard(rng)],
    generate=lambda scene, ents, rng, seed=0: generate_wipe(scene, ents, rng, task="wipe_board_big", seed=seed),
))  # fmt: skip
register_generator(TaskGenerator(
    name="wipe_board_small",
    make_entities=lambda rng: [_brush(rng, kind="small"), _whiteboard(rng)],
    generate=lambda scene, ents, rng, seed=0: generate_wipe(scene, ents, rng, task="wipe_board_small", seed=seed),
))  # fmt: skip
