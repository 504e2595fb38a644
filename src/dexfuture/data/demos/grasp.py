"""Grasp synthesis by finger closure: curl each finger until its links touch the entity (or the table).

Given the wrist placed next to a tool/object, every finger starts from a pre-shape and flexes its
joints in small increments. When a phalanx comes within ``margin`` of an obstacle, that phalanx and
the ones proximal to it stop and the distal joints keep curling, so the finger wraps around the
handle the way a hand does. The result touches the surface without penetrating it, which is what
makes kinematic demos plausible (no deep hand–tool interpenetration) and gives the policy a reference
grasp that physically holds once it squeezes.
"""

from __future__ import annotations

from dataclasses import dataclass

import mujoco
import numpy as np

from dexfuture.sim.scene import Scene

FINGERS = ("index", "middle", "pinky", "ring", "thumb")
FLEX_SUFFIX = {"index": ("1z", "2", "3"), "middle": ("1z", "2", "3"), "pinky": ("1z", "2", "3"),
               "ring": ("1z", "2", "3"), "thumb": ("1z", "2z", "3")}  # fmt: skip
# How fast each flexion joint curls relative to the others (proximal … distal).
FLEX_RATE = {"finger": (1.0, 1.15, 0.85), "thumb": (0.8, 1.0, 1.0)}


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
        active = [True, True, True]
        touched = False
        for _ in range(400):
            if not any(active):
                break
            trial = q.copy()
            for k, d in enumerate(dofs):
                if active[k]:
                    trial[d] = min(hi[d], trial[d] + step * rate[k])
            if np.allclose(trial, q):
                break  # every active joint at its limit
            _write_fingers(scene, data, hand, trial)
            hit = [_min_distance(m, data, geoms[k], obstacles, touch_obstacles) for k in range(3)]
            blocked = [dist < margin for dist, _ in hit]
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
