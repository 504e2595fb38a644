"""A small scripting layer for bimanual kinematic demos.

Task scripts think in *entity* poses ("the knife blade goes here"); :class:`DemoScript` turns them into
wrist poses through each hand's grasp (the wrist pose in the entity frame, found once by placing the
hand and closing its fingers), keeps a held entity rigidly attached to its wrist, and leaves a released
entity where it was put down. Timeline: grasp → approach → use → retreat → release (DESIGN §3).
"""

from __future__ import annotations

from dataclasses import dataclass

import mujoco
import numpy as np

from dexfuture.data.demos.base import PHASES, KinematicDemo
from dexfuture.data.demos.grasp import GraspResult, PressResult, close_fingers, press_fingers
from dexfuture.data.demos.trajectory import PoseTrack, VectorTrack
from dexfuture.geometry.rotations import quat_conj, quat_mul, quat_rotate
from dexfuture.sim.entities import EntitySpec
from dexfuture.sim.scene import HAND_ENTITY_SLOT, TABLE_TOP_Z, Scene


@dataclass(frozen=True)
class Pose:
    pos: np.ndarray  # (3,)
    quat: np.ndarray  # (4,) xyzw

    def compose(self, other: Pose) -> Pose:
        """self ⊗ other: ``other`` expressed in self's frame → world."""
        return Pose(self.pos + quat_rotate(self.quat, other.pos), quat_mul(self.quat, other.quat))

    def inverse(self) -> Pose:
        qi = quat_conj(self.quat)
        return Pose(-quat_rotate(qi, self.pos), qi)

    @staticmethod
    def of(pos, quat=(0.0, 0.0, 0.0, 1.0)) -> Pose:
        return Pose(np.asarray(pos, dtype=np.float64), np.asarray(quat, dtype=np.float64))


def resting_height(entity: EntitySpec, quat) -> float:
    """World z of the entity origin that puts its lowest surface point on the table (+0.5 mm)."""
    verts = quat_rotate(np.asarray(quat, dtype=np.float64), entity.surface_vertices(4096))
    return TABLE_TOP_Z - verts[:, 2].min() + 0.0005


@dataclass
class HandGrasp:
    wrist_in_entity: Pose  # wrist pose in the entity frame
    open_joints: np.ndarray  # (22,) pre-shape
    closed_joints: np.ndarray  # (22,) contact grasp: the fingers touch the entity (geometry queries use it)
    result: GraspResult
    grip_joints: np.ndarray  # (22,) holding targets: touching phalanges pressed past contact (scripts hold with it)
    press: PressResult
    squeeze_rad: float = 0.0  # grip_joints close the fingers' flexion joints this much past the press (rad)
    squeeze_thumb: bool = False  # … and the thumb's


class DemoScript:
    """Accumulates keyframes for both hands; entity poses follow from attachment."""

    def __init__(self, scene: Scene, entities: list[EntitySpec], *, task: str, seed: int, fps: float = 60.0):
        self.scene = scene
        self.entities = entities
        self.task = task
        self.seed = seed
        self.fps = fps
        self.wrist = [PoseTrack(), PoseTrack()]
        self.fingers = [VectorTrack(), VectorTrack()]
        self.entity_rest: list[Pose] = []
        self.grasps: list[HandGrasp | None] = [None, None]
        self.hold_intervals: list[tuple[float, float]] = [(0.0, 0.0), (0.0, 0.0)]
        self.phase_times: list[tuple[str, float]] = []
        self.offsets: list[list] = [[], []]  # extra wrist-position offset functions per hand
        self.params: dict = {}

    # ---- set-up -------------------------------------------------------------------------------
    def place(self, slot: int, xy, quat=(0.0, 0.0, 0.0, 1.0), z: float | None = None) -> Pose:
        """Put entity ``slot`` at rest on the table at ``xy`` (or at height ``z``)."""
        ent = self.entities[slot]
        zz = resting_height(ent, quat) if z is None else z
        pose = Pose.of([xy[0], xy[1], zz], quat)
        while len(self.entity_rest) <= slot:
            self.entity_rest.append(Pose.of([0, 0, -1]))
        self.entity_rest[slot] = pose
        return pose

    def grasp(
        self,
        hand: int,
        wrist_in_entity: Pose,
        open_joints: np.ndarray,
        *,
        standoff: bool = True,
        squeeze: float = 0.0,
        squeeze_thumb: bool = False,
        **close_kw,
    ) -> HandGrasp:
        """Place hand ``hand``'s wrist at ``wrist_in_entity`` relative to its resting entity and close
        the fingers from ``open_joints`` until they touch it. ``standoff`` first backs the open hand
        out of any penetration; a grasp that is exact by construction (a pinch) turns it off.
        ``squeeze`` (rad) closes the four fingers' flexion joints of the holding targets further than the
        planned press (and the thumb's, with ``squeeze_thumb``): a tool that its use pushes and twists in the
        hand (a brush dragged over a board, a spoon through a bowl) needs a firmer grip than its weight
        sizes. A thumb laid along a handle may go into it rather than round it (the brush's: its reference
        tip 10-12 mm inside the handle at 0.05 rad), so it keeps its press unless asked."""
        slot = HAND_ENTITY_SLOT[hand]
        data = self.posed_data(hand, self.entity_rest[slot].compose(wrist_in_entity), open_joints)
        if standoff:
            wrist_in_entity = self._clear_standoff(data, hand, slot, wrist_in_entity)
        res = close_fingers(self.scene, data, hand, open_joints, entity_slots=(slot,), **close_kw)
        press = press_fingers(
            self.scene, data, hand, res.joint_pos, entity_slots=(slot,), supported=self._on_table(data, slot)
        )
        h = self.scene.hands[hand]
        fingers = h.flexion_mask * np.array([squeeze_thumb or not n.startswith("j_thumb") for n in h.dof_names])
        grip = np.clip(press.joint_pos + squeeze * fingers, h.dof_lower, h.dof_upper)
        g = HandGrasp(
            wrist_in_entity, np.asarray(open_joints, float), res.joint_pos, res, grip, press, squeeze, squeeze_thumb
        )
        self.grasps[hand] = g
        return g

    def _on_table(self, data: mujoco.MjData, slot: int, tolerance: float = 0.002) -> bool:
        """Whether entity ``slot`` (posed in ``data``) rests on the table."""
        m = self.scene.model
        table = m.geom("table").id
        fromto = np.zeros(6)
        return any(
            mujoco.mj_geomDistance(m, data, int(g), table, 0.01, fromto) < tolerance
            for g in self.scene.entity_geoms(slot)
        )

    def posed_data(self, hand: int, wrist: Pose, joints: np.ndarray) -> mujoco.MjData:
        """Fresh MjData for kinematic queries: entities at rest, ``hand`` at ``wrist`` with finger
        angles ``joints`` (22,), the other hand parked far away so it cannot get in the way."""
        data = mujoco.MjData(self.scene.model)
        self._write_rest(data)
        a = self.scene.wrist_qpos_adr[hand]
        data.qpos[a : a + 3] = wrist.pos
        data.qpos[a + 3 : a + 7] = np.r_[wrist.quat[3], wrist.quat[:3]]
        o = self.scene.wrist_qpos_adr[1 - hand]
        data.qpos[o : o + 3] = [-1.0, 2.0 * (hand - 0.5) * 2, 2.0]
        data.qpos[self.scene.joint_qpos_adr[hand]] = joints
        mujoco.mj_kinematics(self.scene.model, data)
        return data

    def _clear_standoff(
        self,
        data: mujoco.MjData,
        hand: int,
        slot: int,
        wrist_in_entity: Pose,
        margin: float = 0.001,
        step: float = 0.002,
        max_back: float = 0.12,
    ) -> Pose:
        """Back the open hand away along its palm normal until no hand geom penetrates the entity or the
        table: task scripts give an approximate placement, this makes it collision-free."""
        m = self.scene.model
        hand_geoms = np.flatnonzero(np.isin(m.geom_bodyid, self.scene.hand_body_ids[hand]))
        obstacles = list(self.scene.entity_geoms(slot)) + [m.geom("table").id]
        a = self.scene.wrist_qpos_adr[hand]
        fromto = np.zeros(6)
        for _ in range(int(max_back / step)):
            worst = min(
                mujoco.mj_geomDistance(m, data, int(g), int(o), 0.02, fromto) for g in hand_geoms for o in obstacles
            )
            if worst >= margin:
                break
            volar = data.xmat[self.scene.wrist_body_ids[hand]].reshape(3, 3)[:, 1]
            data.qpos[a : a + 3] -= volar * step
            mujoco.mj_kinematics(m, data)
        else:
            raise RuntimeError(f"{self.task}/{self.seed}: hand {hand} still penetrates after backing off {max_back} m")
        q = data.qpos[a + 3 : a + 7]
        wrist = Pose.of(data.qpos[a : a + 3].copy(), np.r_[q[1:4], q[0]])
        return self.entity_rest[slot].inverse().compose(wrist)

    def _write_rest(self, data: mujoco.MjData) -> None:
        for s, pose in enumerate(self.entity_rest):
            a = self.scene.entity_qpos_adr[s]
            data.qpos[a : a + 3] = pose.pos
            data.qpos[a + 3 : a + 7] = np.r_[pose.quat[3], pose.quat[:3]]

    # ---- keyframes ----------------------------------------------------------------------------
    def wrist_for_entity(self, hand: int, entity_pose: Pose) -> Pose:
        """Wrist pose that holds the hand's entity at ``entity_pose``."""
        return entity_pose.compose(self.grasps[hand].wrist_in_entity)

    def key_entity(self, hand: int, t: float, entity_pose: Pose) -> None:
        """Keyframe: at time t the hand's held entity is at ``entity_pose``."""
        w = self.wrist_for_entity(hand, entity_pose)
        self.wrist[hand].add(t, w.pos, w.quat)

    def key_wrist(self, hand: int, t: float, wrist_pose: Pose) -> None:
        self.wrist[hand].add(t, wrist_pose.pos, wrist_pose.quat)

    def key_fingers(self, hand: int, t: float, joints) -> None:
        self.fingers[hand].add(t, joints)

    def hold(self, hand: int, start: float, end: float) -> None:
        """The hand holds its entity rigidly from ``start`` to ``end`` (s)."""
        self.hold_intervals[hand] = (start, end)

    def mark_phase(self, name: str, start: float) -> None:
        if name not in PHASES:
            raise ValueError(f"unknown phase {name!r}")
        self.phase_times.append((name, start))

    def add_wrist_offset(self, hand: int, fn) -> None:
        """``fn(t (T,)) -> (T, 3)`` world offset added to the hand's wrist (and its held entity)."""
        self.offsets[hand].append(fn)

    # ---- output -------------------------------------------------------------------------------
    def build(self, duration: float) -> KinematicDemo:
        n = int(round(duration * self.fps))
        t = np.arange(n) / self.fps
        wrist_pos = np.zeros((n, 2, 3))
        wrist_quat = np.zeros((n, 2, 4))
        joints = np.zeros((n, 2, 22))
        attached = np.zeros((n, 2), bool)
        n_ent = len(self.entities)
        ent_pos = np.zeros((n, n_ent, 3))
        ent_quat = np.zeros((n, n_ent, 4))
        for s in range(n_ent):
            ent_pos[:, s] = self.entity_rest[s].pos
            ent_quat[:, s] = self.entity_rest[s].quat
        for h in range(2):
            p, q = self.wrist[h].sample(t)
            for fn in self.offsets[h]:
                p = p + fn(t)
            wrist_pos[:, h], wrist_quat[:, h] = p, q
            joints[:, h] = self.fingers[h].sample(t)
            start, end = self.hold_intervals[h]
            attached[:, h] = (t >= start) & (t <= end)
            slot = HAND_ENTITY_SLOT[h]
            g = self.grasps[h]
            if g is None or not attached[:, h].any():
                continue
            ent_in_wrist = g.wrist_in_entity.inverse()
            held_pos = wrist_pos[:, h] + quat_rotate(wrist_quat[:, h], ent_in_wrist.pos)
            held_quat = quat_mul(wrist_quat[:, h], ent_in_wrist.quat)
            # the entity is held between start and end, rests before, and stays where it was left after
            idx = np.flatnonzero(attached[:, h])
            ent_pos[idx, slot] = held_pos[idx]
            ent_quat[idx, slot] = held_quat[idx]
            ent_pos[idx[-1] + 1 :, slot] = held_pos[idx[-1]]
            ent_quat[idx[-1] + 1 :, slot] = held_quat[idx[-1]]
        phase = np.zeros(n, np.int8)
        for name, start in sorted(self.phase_times, key=lambda x: x[1]):
            phase[t >= start] = PHASES.index(name)
        return KinematicDemo(
            task=self.task, seed=self.seed, fps=self.fps,
            wrist_pos=wrist_pos, wrist_quat=wrist_quat, joint_pos=joints,
            entity_pos=ent_pos, entity_quat=ent_quat, phase=phase, attached=attached,
            params={
                **self.params,
                "grasp_contacts": {  # which fingers each hand's grasp closed onto its entity
                    h: dict(g.result.contacts) for h, g in enumerate(self.grasps) if g is not None},
                "grasp_press": {  # the holding press each hand plans: total and unbalanced force, N
                    h: {"planned_n": float(g.press.contact_forces.sum()), "net_n": g.press.net_force_n,
                        "weight_n": g.press.weight_n, "supported": g.press.supported,
                        "squeeze_rad": float(g.squeeze_rad), "squeeze_thumb": bool(g.squeeze_thumb)}
                    for h, g in enumerate(self.grasps) if g is not None},
            },
        )  # fmt: skip
