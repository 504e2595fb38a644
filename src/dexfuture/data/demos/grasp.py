"""Grasp synthesis by finger closure: curl each finger until its links touch the entity (or the table).

Given the wrist placed next to a tool/object, every finger starts from a pre-shape and flexes its
joints in small increments. When a phalanx comes within ``margin`` of an obstacle, that phalanx and
the ones proximal to it stop and the distal joints keep curling, so the finger wraps around the
handle the way a hand does. The result touches the surface without penetrating it, which is what
makes kinematic demos plausible (no deep hand–tool interpenetration).

A grasp at contact presses with zero force. :func:`press_fingers` turns it into a holding grasp: it
plans normal forces on the touching phalanges (and the palm) that cancel each other on the entity and
sum to a grip sized by the entity's weight (:func:`grip_force`), and moves each flexion joint's target
past contact by the torque those forces need ÷ the joint's PD stiffness. A position-servoed finger
then stops on the surface and presses with about that force: the grasp holds by friction, not by
fingers sunk into the tool.
"""

from __future__ import annotations

from dataclasses import dataclass

import mujoco
import numpy as np
from scipy.optimize import lsq_linear

from dexfuture.sim.scene import Scene

FINGERS = ("index", "middle", "pinky", "ring", "thumb")
FLEX_SUFFIX = {"index": ("1z", "2", "3"), "middle": ("1z", "2", "3"), "pinky": ("1z", "2", "3"),
               "ring": ("1z", "2", "3"), "thumb": ("1z", "2z", "3")}  # fmt: skip
# How fast each flexion joint curls relative to the others (proximal … distal).
FLEX_RATE = {"finger": (1.0, 1.15, 0.85), "thumb": (0.8, 1.0, 1.0)}
FINE_STEP_DIVISOR = 6  # the fine closing pass steps this much smaller than the coarse one


def _fine_margin(margin: float) -> float:
    """Stopping distance of the fine pass: 0.3 × a positive margin (a negative one, pads pressed in, stays)."""
    return 0.3 * margin if margin > 0 else margin


@dataclass
class GraspResult:
    joint_pos: np.ndarray  # (22,) rad, the closed grasp
    contacts: dict[str, bool]  # finger → touched the entity
    min_distance: float  # m, smallest link–entity distance (≥ −margin)

    @property
    def num_fingers_in_contact(self) -> int:
        return int(sum(self.contacts.values()))


def _dof_index(scene: Scene, hand: int, suffix: str) -> int:
    return scene.hands[hand].dof_names.index(f"j_{suffix}")


def close_fingers(
    scene: Scene,
    data: mujoco.MjData,
    hand: int,
    preshape: np.ndarray,
    *,
    entity_slots: tuple[int, ...],
    include_table: bool = True,
    margin: float = 0.001,
    step: float = 0.025,
    fingers: tuple[str, ...] = FINGERS,
) -> GraspResult:
    """Close ``fingers`` of ``hand`` (0 right, 1 left) from ``preshape`` (22,) against the entities in
    ``entity_slots``. ``data`` must hold the wrist and entity poses; only finger joints are changed."""
    m = scene.model
    h = scene.hands[hand]
    obstacles = [g for s in entity_slots for g in scene.entity_geoms(s)]
    touch_obstacles = set(obstacles)
    if include_table:
        obstacles = obstacles + [m.geom("table").id]
    q = np.asarray(preshape, dtype=np.float64).copy()
    lo, hi = h.dof_lower, h.dof_upper
    contacts: dict[str, bool] = {}
    min_dist = np.inf

    for finger in fingers:
        dofs = [_dof_index(scene, hand, f"{finger}{s}") for s in FLEX_SUFFIX[finger]]
        bodies = [scene.link_body_ids[hand, h.link_names.index(f"{finger}{s}")] for s in FLEX_SUFFIX[finger]]
        geoms = [np.flatnonzero(m.geom_bodyid == b) for b in bodies]
        rate = np.asarray(FLEX_RATE["thumb" if finger == "thumb" else "finger"])
        touched = False
        # a coarse pass, then a fine one from where it stopped: the phalanges end within ~0.3 mm of the
        # surface (the coarse steps alone leave gaps of up to ~3 mm, which a press past contact first
        # has to close)
        for stage_step, stage_margin in ((step, margin), (step / FINE_STEP_DIVISOR, _fine_margin(margin))):
            active = [True, True, True]
            for _ in range(400):
                if not any(active):
                    break
                trial = q.copy()
                for k, d in enumerate(dofs):
                    if active[k]:
                        trial[d] = min(hi[d], trial[d] + stage_step * rate[k])
                if np.allclose(trial, q):
                    break  # every active joint at its limit
                _write_fingers(scene, data, hand, trial)
                hit = [_min_distance(m, data, geoms[k], obstacles, touch_obstacles) for k in range(3)]
                blocked = [dist < stage_margin for dist, _ in hit]
                if any(blocked):
                    # freeze the first blocked phalanx and everything proximal to it; retry the rest
                    first = blocked.index(True)
                    touched |= any(t for (dist, t), b in zip(hit, blocked) if b)
                    for k in range(first + 1):
                        active[k] = False
                    continue
                q = trial
        _write_fingers(scene, data, hand, q)
        for k in range(3):
            dist, _ = _min_distance(m, data, geoms[k], obstacles, touch_obstacles, entity_only=True)
            min_dist = min(min_dist, dist)
        contacts[finger] = touched
    q = np.clip(q, lo, hi)
    return GraspResult(joint_pos=q, contacts=contacts, min_distance=float(min_dist))


def _write_fingers(scene: Scene, data: mujoco.MjData, hand: int, joint_pos: np.ndarray) -> None:
    data.qpos[scene.joint_qpos_adr[hand]] = joint_pos
    mujoco.mj_kinematics(scene.model, data)


_FROMTO = np.zeros(6)


def _min_distance(m, data, geoms, obstacles, touch_set, entity_only: bool = False) -> tuple[float, bool]:
    """Smallest signed distance between ``geoms`` and ``obstacles``; also whether the closest obstacle
    is an entity geom (a touch that counts as contact with the tool/object, not the table)."""
    best, best_is_entity = np.inf, False
    for g in geoms:
        for o in obstacles:
            if entity_only and o not in touch_set:
                continue
            dist = mujoco.mj_geomDistance(m, data, int(g), int(o), 0.05, _FROMTO)
            if dist < best:
                best, best_is_entity = dist, o in touch_set
    return best, best_is_entity


# Grip sizing: the summed normal force of the fingers on a held entity is GRIP_SAFETY × its weight ÷ the
# hand's friction coefficient (what two-sided friction needs to carry it, with margin for the motion),
# × (1 + lever / GRIP_LEVER_SCALE) for a centre of mass ``lever`` m away from the grip (its weight also
# twists the tool in the grip: a brush held at the handle's end), within [MIN_GRIP_N, MAX_GRIP_N] (a
# light sheet still gets a definite pinch, a heavy mug no crushing grip).
GRIP_SAFETY = 6.0
GRIP_LEVER_SCALE = 0.03
MIN_GRIP_N = 1.0
MAX_GRIP_N = 25.0
HAND_FRICTION = 1.2  # sliding friction of the hand geoms, which win every contact (priority 1)
PRESS_TOLERANCE = 0.002  # m: a phalanx this close to the entity touches it
PALM_TOLERANCE = 0.005  # m: the palm within this distance takes up what the fingers push (a passive support)
# weights of "every touching phalanx presses alike" and "they sum to the grip" against "the forces cancel"
# (which a grasp cannot always meet: fingers pressing a tool into the palm, or onto the table it lies on)
EQUAL_SHARE_WEIGHT = 0.5
TOTAL_WEIGHT = 3.0
# m: a phalanx's target is at most this far past the surface (its planned force is capped so): the distal
# phalanges less, so that the reference's fingertips still look like touching the surface
MAX_OVERLAP = {"distal": 0.002, "other": 0.005}
MAX_PRESS = 0.25  # rad: bound on a joint's offset past contact
_TORQUE_LEVER = 0.05  # m: torque balance rows are scaled by 1 / this (N·m → N)


@dataclass
class PressResult:
    joint_pos: np.ndarray  # (22,) rad, targets past contact
    contact_forces: np.ndarray  # (K,) N, the planned normal force of each touching hand geom
    contact_links: np.ndarray  # (K,) int, hand link index of each touching geom (0 = palm)
    net_force_n: float  # |sum of the planned forces| on the entity (N; without the table's push)
    weight_n: float = 0.0  # the gripped entities' weight (N)
    supported: bool = False  # the entity rests on the table, which takes part of the net force


def grip_force(mass_kg: float, lever_m: float = 0.0, gravity: float = 9.81) -> float:
    """Summed normal force (N) the fingers grip an entity of ``mass_kg`` with, its centre of mass
    ``lever_m`` from the grip."""
    need = GRIP_SAFETY * mass_kg * gravity / HAND_FRICTION * (1.0 + lever_m / GRIP_LEVER_SCALE)
    return float(np.clip(need, MIN_GRIP_N, MAX_GRIP_N))


def press_fingers(
    scene: Scene,
    data: mujoco.MjData,
    hand: int,
    joint_pos: np.ndarray,
    *,
    entity_slots: tuple[int, ...],
    force_n: float | None = None,
    supported: bool = False,
) -> PressResult:
    """Targets (22,) that make the touching phalanges of ``hand`` (fingers at ``joint_pos``, at contact)
    press the entity in ``entity_slots`` with summed normal force about ``force_n`` (default:
    :func:`grip_force` of the entities' mass and the distance of their centre of mass from the
    touching phalanges' centroid).

    Normal forces f ≥ 0 are planned on every phalanx within :data:`PRESS_TOLERANCE` of the entity
    (non-negative least squares): alike on every touching phalanx, and with net force and torque on the
    entity as small as they can be made, the palm within :data:`PALM_TOLERANCE` and (``supported``: the
    entity rests on the table) the table's upward push taking part as passive supports. Each flexion
    joint's offset is (J^T f n) ÷ its PD stiffness plus what closes the phalanx's remaining gap; fingers
    that touch nothing keep their angles. ``data`` holds the wrist and entity poses; its finger joints
    are left at ``joint_pos``."""
    m = scene.model
    h = scene.hands[hand]
    _write_fingers(scene, data, hand, joint_pos)
    mujoco.mj_comPos(m, data)
    ent_geoms = [g for s in entity_slots for g in scene.entity_geoms(s)]
    centre = np.mean([data.xipos[scene.entity_body_ids[s]] for s in entity_slots], axis=0)
    contacts = []  # (gap, point, normal, body, link)
    fromto = np.zeros(6)
    for k, body in enumerate(scene.link_body_ids[hand]):
        for g in np.flatnonzero((m.geom_bodyid == body) & (m.geom_contype > 0)):
            best = (np.inf, None)
            for o in ent_geoms:
                dist = mujoco.mj_geomDistance(m, data, int(g), int(o), 0.05, fromto)
                if dist < best[0]:
                    best = (dist, fromto.copy())
            dist, ft = best
            if ft is None or dist >= (PALM_TOLERANCE if k == 0 else PRESS_TOLERANCE):
                continue
            gap = ft[3:] - ft[:3]
            if np.linalg.norm(gap) > 1e-6:
                normal = np.sign(dist if dist != 0 else 1.0) * gap / np.linalg.norm(gap)  # hand → entity
            else:
                normal = (centre - data.geom_xpos[g]) / np.linalg.norm(centre - data.geom_xpos[g])
            contacts.append((dist, 0.5 * (ft[:3] + ft[3:]), normal, int(body), k))
    q0 = np.asarray(joint_pos, float).copy()
    fingers = [i for i, c in enumerate(contacts) if c[4] != 0]
    mass = float(sum(m.body_subtreemass[scene.entity_body_ids[s]] for s in entity_slots))
    weight = mass * 9.81
    if not fingers:
        return PressResult(q0, np.zeros(len(contacts)), np.array([c[4] for c in contacts], int), 0.0, weight, supported)
    p = np.array([c[1] for c in contacts])
    n = np.array([c[2] for c in contacts])
    if force_n is None:
        force_n = grip_force(mass, float(np.linalg.norm(p[fingers].mean(0) - centre)))
    balance = np.concatenate([n.T, np.cross(p - centre, n).T / _TORQUE_LEVER], axis=0)  # (6, K)
    if supported:  # the table pushes up under the entity (no torque: it spans the footprint)
        balance = np.concatenate([balance, np.array([[0, 0, 1.0, 0, 0, 0]]).T], axis=1)
    dofs = scene.joint_dof_adr[hand]
    flex = h.flexion_mask.astype(bool)
    kp = m.actuator_gainprm[scene.actuator_ids[hand], 0]
    jacp = np.zeros((3, m.nv))
    along = np.zeros((len(contacts), len(dofs)))  # normal speed of each contact point per rad of each flexion joint
    for i in fingers:
        mujoco.mj_jac(m, data, jacp, None, contacts[i][1], contacts[i][3])
        along[i] = np.where(flex, contacts[i][2] @ jacp[:, dofs], 0.0)
    compliance = (along**2 / kp).sum(1)  # m/N: how far past the surface a target must be per N of press
    upper = np.full(balance.shape[1], np.inf)
    distal = np.array([h.link_names[contacts[i][4]].endswith("3") for i in fingers])
    cap = np.where(distal, MAX_OVERLAP["distal"], MAX_OVERLAP["other"])
    upper[fingers] = cap / np.maximum(compliance[fingers], 1e-9)
    share = np.zeros((len(fingers), balance.shape[1]))
    share[np.arange(len(fingers)), fingers] = np.sqrt(EQUAL_SHARE_WEIGHT)
    total = np.zeros((1, balance.shape[1]))
    total[0, fingers] = TOTAL_WEIGHT
    share_n = force_n / len(fingers)
    target = np.r_[np.zeros(6), np.full(len(fingers), np.sqrt(EQUAL_SHARE_WEIGHT) * share_n), TOTAL_WEIGHT * force_n]
    forces = lsq_linear(np.concatenate([balance, share, total]), target, bounds=(0.0, upper)).x
    contact_forces = forces[: len(contacts)]
    offset = np.zeros(len(dofs))
    for i in fingers:
        gap = contacts[i][0]
        offset += along[i] * contact_forces[i] / kp  # press: τ = J^T f n
        if gap > 0 and contact_forces[i] > 0 and along[i] @ along[i] > 1e-12:
            offset += along[i] * gap / (along[i] @ along[i])  # close the gap first (least-norm joint motion)
    pressed = np.clip(q0 + np.clip(offset, -MAX_PRESS, MAX_PRESS), h.dof_lower, h.dof_upper)
    net = float(np.linalg.norm(n.T @ contact_forces))
    return PressResult(pressed, contact_forces, np.array([c[4] for c in contacts], int), net, weight, supported)
