"""Kinematic demonstrations and their conversion to dataset frames.

A :class:`KinematicDemo` is what a task script produces: wrist poses, finger joint angles and entity
poses at the control rate, plus which hand holds its entity when. :func:`record_demo` plays it
through the scene's kinematics and returns every per-frame field of the dataset schema (link
positions, projections, finite-difference velocities, tip–entity distances, optional RGB), the
per-episode fields, and a plausibility report (penetration, rigid attachment, tool–object contact).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import mujoco
import numpy as np

from dexfuture.geometry.rotations import (
    angular_velocity_from_quats,
    quat_angle,
    quat_conj,
    quat_mul,
    quat_rotate,
)
from dexfuture.sim.scene import HAND_ENTITY_SLOT, Scene

PHASES = ("grasp", "approach", "use", "retreat", "release")


@dataclass
class KinematicDemo:
    """A scripted bimanual demo. Shapes: T frames, n entities (slot order), hands (right, left)."""

    task: str
    seed: int
    fps: float
    wrist_pos: np.ndarray  # (T, 2, 3) m world
    wrist_quat: np.ndarray  # (T, 2, 4) xyzw
    joint_pos: np.ndarray  # (T, 2, 22) rad
    entity_pos: np.ndarray  # (T, n, 3)
    entity_quat: np.ndarray  # (T, n, 4) xyzw
    phase: np.ndarray  # (T,) int8 index into PHASES
    attached: np.ndarray  # (T, 2) bool: hand h rigidly holds its entity at frame t
    params: dict = field(default_factory=dict)

    @property
    def num_frames(self) -> int:
        return len(self.wrist_pos)

    @property
    def duration_s(self) -> float:
        return self.num_frames / self.fps

    def validate(self) -> None:
        t = self.num_frames
        shapes = {
            "wrist_pos": (t, 2, 3), "wrist_quat": (t, 2, 4), "joint_pos": (t, 2, 22),
            "phase": (t,), "attached": (t, 2),
        }  # fmt: skip
        for name, shape in shapes.items():
            got = getattr(self, name).shape
            if got != shape:
                raise ValueError(f"demo {self.task}/{self.seed}: {name} has shape {got}, expected {shape}")
        for name in ("entity_pos", "entity_quat"):
            arr = getattr(self, name)
            if arr.shape[0] != t:
                raise ValueError(f"demo {self.task}/{self.seed}: {name} has {arr.shape[0]} frames, expected {t}")
        for name in ("wrist_pos", "wrist_quat", "joint_pos", "entity_pos", "entity_quat"):
            if not np.all(np.isfinite(getattr(self, name))):
                raise ValueError(f"demo {self.task}/{self.seed}: {name} contains NaN/inf")


@dataclass
class PlausibilityReport:
    max_penetration_m: float  # deepest hand–entity interpenetration over the demo
    max_attach_drift_m: float  # how far a held entity drifts from rigid attachment to its hand
    use_contact_fraction: float  # fraction of "use" frames with tool–object distance < 5 mm
    min_tool_object_dist_m: float  # over the use phase
    num_frames: int

    def as_dict(self) -> dict:
        return dict(self.__dict__)


def _angular_velocity(quat: np.ndarray, dt: float) -> np.ndarray:
    """Central-difference world angular velocity of a quaternion sequence (T, ..., 4) → (T, ..., 3)."""
    t = len(quat)
    if t < 2:
        return np.zeros(quat.shape[:-1] + (3,))
    nxt = np.concatenate([quat[1:], quat[-1:]], axis=0)
    prv = np.concatenate([quat[:1], quat[:-1]], axis=0)
    span = np.full((t,) + (1,) * (quat.ndim - 2), 2.0 * dt)
    span[0] = span[-1] = dt
    return angular_velocity_from_quats(prv, nxt, 1.0) / span[..., None]


def record_demo(
    scene: Scene,
    demo: KinematicDemo,
    *,
    task_index: int = 0,
    renderer=None,
    contact_tolerance: float = 0.005,
) -> tuple[dict[str, np.ndarray], dict[str, np.ndarray], PlausibilityReport]:
    """Play ``demo`` through ``scene`` → (frames, episode_fields, report). RGB only if ``renderer``."""
    demo.validate()
    m = scene.model
    data = mujoco.MjData(m)
    t_len = demo.num_frames
    dt = 1.0 / demo.fps
    e_max = scene.config.entity_slots
    n_ent = scene.num_entities
    hand_geoms = np.zeros(m.ngeom, bool)
    for ids in scene.hand_body_ids:
        hand_geoms |= np.isin(m.geom_bodyid, ids)
    ent_geom_slot = np.full(m.ngeom, -1)
    for s in range(n_ent):
        ent_geom_slot[scene.entity_geoms(s)] = s

    link_pos = np.zeros((t_len, 2, 28, 3))
    anchor_pos = np.zeros((t_len, e_max, scene.entity_anchors_local.shape[1], 3))
    entity_pos = np.zeros((t_len, e_max, 3))
    entity_quat = np.tile([0.0, 0.0, 0.0, 1.0], (t_len, e_max, 1))
    tip_dist = np.zeros((t_len, 2, 5))
    rgb = [] if renderer is not None else None
    max_pen = 0.0
    use_dist = []
    for t in range(t_len):
        scene.set_configuration(
            data,
            wrist_pos=demo.wrist_pos[t],
            wrist_quat=demo.wrist_quat[t],
            joint_pos=demo.joint_pos[t],
            entity_pos=demo.entity_pos[t],
            entity_quat=demo.entity_quat[t],
            forward=True,
        )
        pose = scene.read_pose(data)
        link_pos[t] = pose["link_pos"]
        anchor_pos[t] = pose["anchor_pos"]
        entity_pos[t] = pose["entity_pos"]
        entity_quat[t] = pose["entity_quat"]
        tip_dist[t] = scene.tip_entity_distances(data)
        con = data.contact
        if data.ncon:
            g1, g2, dist = con.geom1[: data.ncon], con.geom2[: data.ncon], con.dist[: data.ncon]
            hand_ent = (hand_geoms[g1] & (ent_geom_slot[g2] >= 0)) | (hand_geoms[g2] & (ent_geom_slot[g1] >= 0))
            if np.any(hand_ent):
                max_pen = max(max_pen, float(-dist[hand_ent].min()))
        if PHASES[demo.phase[t]] == "use" and n_ent >= 2:
            use_dist.append(_entity_distance(m, data, scene.entity_geoms(0), scene.entity_geoms(1)))
        if rgb is not None:
            rgb.append(renderer.render(data))

    joint_pos = demo.joint_pos.astype(np.float64)
    wrist_quat = demo.wrist_quat.astype(np.float64)
    link_vel = np.gradient(link_pos, dt, axis=0)
    frames: dict[str, np.ndarray] = {
        "wrist_pos": link_pos[:, :, 0],
        "wrist_quat": wrist_quat,
        "wrist_lin_vel": link_vel[:, :, 0],
        "wrist_ang_vel": _angular_velocity(wrist_quat, dt),
        "joint_pos": joint_pos,
        "joint_vel": np.gradient(joint_pos, dt, axis=0),
        "link_pos": link_pos,
        "link_vel": link_vel,
        "link_uv": scene.project(link_pos),
        "entity_pos": entity_pos,
        "entity_quat": entity_quat,
        "entity_lin_vel": np.gradient(entity_pos, dt, axis=0),
        "entity_ang_vel": _angular_velocity(entity_quat, dt),
        "entity_uv": scene.project(entity_pos),
        "anchor_pos": anchor_pos,
        "anchor_uv": scene.project(anchor_pos),
        "tip_entity_dist": tip_dist,
        "cam_intrinsics": np.broadcast_to(scene.intrinsics, (t_len, 3, 3)),
        "cam_extrinsics": np.broadcast_to(scene.extrinsics, (t_len, 4, 4)),
        "task_index": np.full(t_len, task_index, np.int32),
        "frame_index": np.arange(t_len, dtype=np.int32),
        "timestamp": (np.arange(t_len) * dt).astype(np.float32),
    }
    frames = {
        k: (v.astype(np.float32) if v.dtype == np.float64 else np.ascontiguousarray(v)) for k, v in frames.items()
    }
    if rgb is not None:
        frames["rgb"] = np.stack(rgb).astype(np.uint8)
    episode = {
        "entity_valid": scene.entity_valid.copy(),
        "entity_type": scene.entity_type.copy(),
        "entity_bps": scene.entity_bps.copy(),
        "entity_anchors_local": scene.entity_anchors_local.copy(),
        "entity_mass": scene.entity_mass.copy(),
    }
    use_dist = np.asarray(use_dist) if use_dist else np.array([np.inf])
    report = PlausibilityReport(
        max_penetration_m=max_pen,
        max_attach_drift_m=attachment_drift(demo),
        use_contact_fraction=float(np.mean(use_dist < contact_tolerance)),
        min_tool_object_dist_m=float(use_dist.min()),
        num_frames=t_len,
    )
    return frames, episode, report


def attachment_drift(demo: KinematicDemo) -> float:
    """Largest deviation (m, at the entity origin; rotations as 0.1 m lever) of a held entity's pose
    in its hand's wrist frame from the pose at the start of each holding interval."""
    worst = 0.0
    for h in range(2):
        slot = HAND_ENTITY_SLOT[h]
        held = demo.attached[:, h]
        if slot >= demo.entity_pos.shape[1] or not held.any():
            continue
        inv = quat_conj(demo.wrist_quat[:, h])
        rel_pos = quat_rotate(inv, demo.entity_pos[:, slot] - demo.wrist_pos[:, h])
        rel_quat = quat_mul(inv, demo.entity_quat[:, slot])
        start = None
        for t in range(demo.num_frames):
            if held[t] and start is None:
                start = t
            if not held[t]:
                start = None
                continue
            d_pos = np.linalg.norm(rel_pos[t] - rel_pos[start])
            d_rot = quat_angle(quat_mul(rel_quat[t], quat_conj(rel_quat[start])))
            worst = max(worst, float(d_pos + 0.1 * d_rot))
    return worst


_FROMTO = np.zeros(6)


def _entity_distance(m, data, geoms_a, geoms_b) -> float:
    best = np.inf
    for a in geoms_a:
        for b in geoms_b:
            best = min(best, mujoco.mj_geomDistance(m, data, int(a), int(b), 0.2, _FROMTO))
    return float(best)
