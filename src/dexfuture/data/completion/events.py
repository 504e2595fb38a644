"""Per-verb task conditions: geometric tests on the tool's and the object's world poses at every frame.

Every condition has the signature ``fn(tool, obj, pose, demo, frames) -> (T,) bool``: ``tool`` / ``obj``
are the :class:`~dexfuture.sim.entities.EntitySpec` of the right hand's tool and the left hand's object,
``pose`` the poses to test, ``demo`` the whole demonstration's (:class:`Poses`, world frame, m, xyzw) and
``frames (T,)`` the demonstration frame each row of ``pose`` stands for, for the conditions that are
relative to what the demo did (the pour's tilt, the stir's sweep). Distances use the entities'
own primitives (analytic signed distances, :mod:`dexfuture.geometry.sdf`), so they hold for any tool or
object built from primitives, not only the embedded suite's.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass

import numpy as np

from dexfuture.geometry.rotations import quat_angle, quat_conj, quat_mul, quat_rotate
from dexfuture.geometry.sdf import sdf
from dexfuture.sim.entities import EntitySpec, Primitive
from dexfuture.sim.scene import SceneConfig

CUT_CONTACT_M = 0.003  # the knife's edge at most this far above the food's surface counts as on it
WIPE_CONTACT_M = 0.004  # a bristle-face point at most this far from the board touches it
WIPE_FACE_SHARE = 0.3  # share of the bristle face's sample points that must touch
POUR_TILT_SHARE = 0.75  # the source tilted to at least this share of the demo's largest tilt
POUR_LIP_ABOVE_M = (-0.01, 0.12)  # the lip between 1 cm below and 12 cm above the receiver's rim
STIR_RIM_SLACK_M = 0.005  # the spoon head may sit this far above the rim plane and still be "in" the bowl
STIR_AXIS_M = 0.01  # the demo's head this far off the bowl's axis has an azimuth to follow
STIR_SWEEP_RAD_S = 1.0  # the demo's head turning at least this fast round the axis is stirring
CONTROL_HZ = SceneConfig.control_hz  # frames per second of a reference (the control rate it is tracked at)
STIR_AZIMUTH_RAD = float(np.deg2rad(45.0))  # the simulated head within this of the demo's azimuth
SHEAR_EDGE_SLACK_M = 0.002  # the sheet's extent, plus this, along the scissors' axis
SHEAR_PLANE_M = 0.01  # an axis point this close to the sheet's plane is on it
SHEAR_ENTRY_SHARE = 0.5  # the sheet's edge enters the V within this share of the blade length from the pivot
FOLLOW_CONTACT_M = 0.01  # a recorded tool this close to the object is using it (a task frame)
FOLLOW_POS_M = 0.02  # the simulated tool within this of the recorded tool's position relative to the object
FOLLOW_ROT_RAD = float(np.deg2rad(30.0))  # ... and within this of its orientation relative to the object


@dataclass(frozen=True)
class Poses:
    """World poses of the tool and the object over ``T`` frames."""

    tool_pos: np.ndarray  # (T, 3)
    tool_quat: np.ndarray  # (T, 4) xyzw
    obj_pos: np.ndarray
    obj_quat: np.ndarray

    @staticmethod
    def of(entity_pos: np.ndarray, entity_quat: np.ndarray) -> Poses:
        """From ``(T, E ≥ 2, 3)`` / ``(T, E, 4)`` arrays, tool in slot 0 and object in slot 1."""
        p, q = np.asarray(entity_pos, np.float64), np.asarray(entity_quat, np.float64)
        if p.ndim != 3 or p.shape[1] < 2 or q.shape[:2] != p.shape[:2]:
            raise ValueError(
                f"poses: expected entity_pos (T, 2, 3) and entity_quat (T, 2, 4), got {p.shape}, {q.shape}"
            )
        q = q / np.linalg.norm(q, axis=-1, keepdims=True)
        return Poses(p[:, 0], q[:, 0], p[:, 1], q[:, 1])

    def __len__(self) -> int:
        return len(self.tool_pos)

    def take(self, frames: np.ndarray) -> Poses:
        return Poses(self.tool_pos[frames], self.tool_quat[frames], self.obj_pos[frames], self.obj_quat[frames])


EventFn = Callable[[EntitySpec, EntitySpec, Poses, Poses, np.ndarray], np.ndarray]
_EVENTS: dict[str, EventFn] = {}


def register_event(verb: str) -> Callable[[EventFn], EventFn]:
    def deco(fn: EventFn) -> EventFn:
        if verb in _EVENTS:
            raise ValueError(f"task condition for verb {verb!r} registered twice")
        _EVENTS[verb] = fn
        return fn

    return deco


def registered_verbs() -> list[str]:
    return list(_EVENTS)


def event_fn(verb: str) -> EventFn:
    if verb not in _EVENTS:
        raise KeyError(f"no task-completion condition for verb {verb!r}; known: {', '.join(_EVENTS)}")
    return _EVENTS[verb]


def task_events(
    verb: str, tool: EntitySpec, obj: EntitySpec, pose: Poses, demo: Poses, frames: np.ndarray | None = None
) -> np.ndarray:
    """``(T,)`` bool: the verb's condition at every row of ``pose``, whose rows are the demonstration's
    ``frames (T,)`` (default: ``pose`` is the demonstration itself, frame by frame)."""
    frames = np.arange(len(demo)) if frames is None else np.asarray(frames, dtype=np.int64)
    if len(frames) != len(pose):
        raise ValueError(f"condition {verb!r}: {len(pose)} poses but {len(frames)} demo frames")
    out = np.asarray(event_fn(verb)(tool, obj, pose, demo, frames), dtype=bool)
    if out.shape != (len(pose),):
        raise ValueError(f"condition {verb!r} returned shape {out.shape}, expected ({len(pose)},)")
    return out


# ---- geometry helpers --------------------------------------------------------------------------
def _to_world(pos: np.ndarray, quat: np.ndarray, local: np.ndarray) -> np.ndarray:
    """Entity-frame points ``(K, 3)`` at poses ``(T, 3)``, ``(T, 4)`` → world ``(T, K, 3)``."""
    return pos[:, None] + quat_rotate(quat[:, None], np.asarray(local)[None])


def _to_local(pos: np.ndarray, quat: np.ndarray, world: np.ndarray) -> np.ndarray:
    """World points ``(T, K, 3)`` → the frame of the entity at ``(T, 3)``, ``(T, 4)``."""
    return quat_rotate(quat_conj(quat)[:, None], world - pos[:, None])


def _in_entity(prim: Primitive, local: np.ndarray) -> np.ndarray:
    """Points in a primitive's own frame ``(K, 3)`` → the entity frame."""
    return np.asarray(prim.pos) + quat_rotate(np.asarray(prim.quat), local)


def signed_distance(entity: EntitySpec, points: np.ndarray, roles: Sequence[str] | None = None) -> np.ndarray:
    """Signed distance (m) from entity-frame points ``(..., 3)`` to the entity's surface (its primitives
    with one of ``roles``; all when None), negative inside."""
    prims = [p for p in entity.primitives if roles is None or p.role in roles]
    if not prims:
        raise ValueError(f"entity {entity.name}: no primitive with role in {roles}")
    out = np.full(np.shape(points)[:-1], np.inf)
    for p in prims:
        local = quat_rotate(quat_conj(np.asarray(p.quat)), np.asarray(points) - np.asarray(p.pos))
        out = np.minimum(out, sdf(p.analytic_kind, local, p.size))
    return out


def _part(entity: EntitySpec, role: str) -> Primitive:
    parts = entity.parts(role)
    if not parts:
        raise ValueError(f"entity {entity.name}: the completion condition needs a primitive with role {role!r}")
    return parts[0]


def _meta(entity: EntitySpec, *keys: str) -> list:
    missing = [k for k in keys if k not in entity.meta]
    if missing:
        raise ValueError(f"entity {entity.name}: the completion condition needs meta {missing}")
    return [entity.meta[k] for k in keys]


# ---- the verbs ---------------------------------------------------------------------------------
@register_event("cut")
def knife_edge_on_food(tool: EntitySpec, obj: EntitySpec, pose: Poses, demo: Poses, frames: np.ndarray) -> np.ndarray:
    """Some point of the blade's edge (the bottom edge of the ``blade`` box) is on or in the food's
    surface (≤ ``CUT_CONTACT_M`` above it) in the food's upper half (above its centre)."""
    blade = _part(tool, "blade")
    sx, _, sz = blade.size
    edge = _in_entity(blade, np.stack([np.linspace(-sx, sx, 13), np.zeros(13), np.full(13, -sz)], 1))
    world = _to_world(pose.tool_pos, pose.tool_quat, edge)  # (T, 13, 3)
    dist = signed_distance(obj, _to_local(pose.obj_pos, pose.obj_quat, world))
    upper = world[..., 2] > pose.obj_pos[:, None, 2]
    return np.any((dist <= CUT_CONTACT_M) & upper, axis=1)


def _tilt(quat: np.ndarray) -> np.ndarray:
    """Angle (rad) between the entity's +z axis and the world's up."""
    z = quat_rotate(quat, np.array([0.0, 0.0, 1.0]))
    return np.arccos(np.clip(z[..., 2], -1.0, 1.0))


@register_event("pour")
def lip_over_receiver(tool: EntitySpec, obj: EntitySpec, pose: Poses, demo: Poses, frames: np.ndarray) -> np.ndarray:
    """The source (tool) tilted to at least ``POUR_TILT_SHARE`` of the demo's largest tilt, with the
    lowest point of its rim over the receiver's (object's) opening: inside the receiver's inner radius,
    between 1 cm below and 12 cm above its rim."""
    r_s, h_s = _meta(tool, "radius", "height")
    r_r, h_r, wall_r = _meta(obj, "radius", "height", "wall")
    phi = np.linspace(0.0, 2 * np.pi, 24, endpoint=False)
    rim = np.stack([r_s * np.cos(phi), r_s * np.sin(phi), np.full_like(phi, h_s)], 1)
    world = _to_world(pose.tool_pos, pose.tool_quat, rim)  # (T, 24, 3)
    lip = world[np.arange(len(world)), np.argmin(world[..., 2], axis=1)]  # (T, 3) where it would pour from
    local = _to_local(pose.obj_pos, pose.obj_quat, lip[:, None])[:, 0]
    over = np.hypot(local[:, 0], local[:, 1]) < r_r - wall_r
    lo, hi = POUR_LIP_ABOVE_M
    height_ok = (local[:, 2] > h_r + lo) & (local[:, 2] < h_r + hi)
    tilted = _tilt(pose.tool_quat) >= POUR_TILT_SHARE * _tilt(demo.tool_quat).max()
    return tilted & over & height_ok


@register_event("wipe")
def bristles_on_board(tool: EntitySpec, obj: EntitySpec, pose: Poses, demo: Poses, frames: np.ndarray) -> np.ndarray:
    """At least ``WIPE_FACE_SHARE`` of the bristle face (the bottom of the ``bristles`` box) is within
    ``WIPE_CONTACT_M`` of the board."""
    bristles = _part(tool, "bristles")
    sx, sy, sz = bristles.size
    gx, gy = np.meshgrid(np.linspace(-sx, sx, 5), np.linspace(-sy, sy, 3))
    face = _in_entity(bristles, np.stack([gx.ravel(), gy.ravel(), np.full(gx.size, -sz)], 1))
    world = _to_world(pose.tool_pos, pose.tool_quat, face)
    dist = signed_distance(obj, _to_local(pose.obj_pos, pose.obj_quat, world))
    return (dist <= WIPE_CONTACT_M).mean(axis=1) >= WIPE_FACE_SHARE


def _head_in_bowl(tool: EntitySpec, obj: EntitySpec, pose: Poses) -> tuple[np.ndarray, np.ndarray]:
    """→ inside ``(T,)`` bool, head centre in the bowl's frame ``(T, 3)``."""
    r_bot, r_top, depth, base = _meta(obj, "bottom_radius", "top_radius", "depth", "base")
    head = np.asarray(_part(tool, "head").pos)[None]
    local = _to_local(pose.obj_pos, pose.obj_quat, _to_world(pose.tool_pos, pose.tool_quat, head))[:, 0]
    z = local[:, 2] - base
    radius_at = r_bot + (r_top - r_bot) * np.clip(z / depth, 0.0, 1.0)
    inside = (z > 0.0) & (z < depth + STIR_RIM_SLACK_M) & (np.hypot(local[:, 0], local[:, 1]) < radius_at)
    return inside, local


@register_event("stir")
def spoon_head_sweeping_in_bowl(
    tool: EntitySpec, obj: EntitySpec, pose: Poses, demo: Poses, frames: np.ndarray
) -> np.ndarray:
    """At a frame where the demo's spoon head sweeps round the bowl (inside it, off its axis by more
    than ``STIR_AXIS_M``, azimuth turning at least ``STIR_SWEEP_RAD_S``), the simulated head is inside
    the bowl (above its floor, below its rim plus ``STIR_RIM_SLACK_M``, inside the wall's cone at that
    height) at the demo's azimuth within ``STIR_AZIMUTH_RAD``: the spoon stirs the demo's circles, a
    spoon resting in the bowl does not."""
    inside, local = _head_in_bowl(tool, obj, pose)
    demo_inside, ref = _head_in_bowl(tool, obj, demo)
    ref_az = np.unwrap(np.arctan2(ref[:, 1], ref[:, 0]))
    speed = np.abs(np.gradient(ref_az)) * CONTROL_HZ if len(ref_az) > 1 else np.zeros(len(ref_az))
    sweeping = demo_inside & (np.hypot(ref[:, 0], ref[:, 1]) > STIR_AXIS_M) & (speed >= STIR_SWEEP_RAD_S)
    d_az = np.angle(np.exp(1j * (np.arctan2(local[:, 1], local[:, 0]) - ref_az[frames])))
    return sweeping[frames] & inside & (np.abs(d_az) <= STIR_AZIMUTH_RAD)


@register_event("shear")
def sheet_between_blades(tool: EntitySpec, obj: EntitySpec, pose: Poses, demo: Poses, frames: np.ndarray) -> np.ndarray:
    """The sheet's edge is in the open blades' V: the two blades' outer halves lie on opposite sides of
    the sheet's plane, and along the scissors' axis (the V's bisector, pivot at the origin along +x) the
    pivot is outside the sheet while a point between it and ``SHEAR_ENTRY_SHARE`` of the blade length
    is on the sheet (within its extent and ``SHEAR_PLANE_M`` of its plane): the edge is deep in the V,
    where the gap between the blades is a few millimetres, not caught by the tips."""
    half, length = _meta(tool, "half_angle", "blade_length")
    a, b, _ = _meta(obj, "half_extents")[0]
    s = np.linspace(0.4 * length, length, 5)
    sides = []
    for sign in (1.0, -1.0):
        line = np.stack([s * np.cos(half), sign * s * np.sin(half), np.zeros_like(s)], 1)
        local = _to_local(pose.obj_pos, pose.obj_quat, _to_world(pose.tool_pos, pose.tool_quat, line))
        sides.append(local[..., 2].mean(axis=1))  # (T,) mean height over the sheet's plane
    straddle = sides[0] * sides[1] < 0.0
    axis = np.stack([np.linspace(0.0, SHEAR_ENTRY_SHARE * length, 9), np.zeros(9), np.zeros(9)], 1)
    local = _to_local(pose.obj_pos, pose.obj_quat, _to_world(pose.tool_pos, pose.tool_quat, axis))  # (T, 13, 3)
    slack = SHEAR_EDGE_SLACK_M
    on_sheet = (np.abs(local[..., 0]) <= a + slack) & (np.abs(local[..., 1]) <= b + slack)
    on_sheet &= np.abs(local[..., 2]) <= SHEAR_PLANE_M
    return straddle & ~on_sheet[:, 0] & on_sheet[:, 1:].any(axis=1)


@register_event("follow_relative_pose")
def tool_follows_recorded_use(
    tool: EntitySpec, obj: EntitySpec, pose: Poses, demo: Poses, frames: np.ndarray
) -> np.ndarray:
    """For recordings whose entities are scanned meshes (no tagged blade / bristles / ... parts): at the
    frames where the recorded tool touches the object (some surface point within ``FOLLOW_CONTACT_M`` of
    the object's parts, their bounding boxes), the simulated tool's pose relative to the object is within
    ``FOLLOW_POS_M`` and ``FOLLOW_ROT_RAD`` of the recorded one: the tool does to the object what the
    person did."""
    surface = tool.surface_vertices(256)
    demo_local = _to_local(demo.obj_pos, demo.obj_quat, _to_world(demo.tool_pos, demo.tool_quat, surface))
    touching = signed_distance(obj, demo_local).min(axis=1) <= FOLLOW_CONTACT_M
    rel_pos = quat_rotate(quat_conj(pose.obj_quat), pose.tool_pos - pose.obj_pos)
    ref_pos = quat_rotate(quat_conj(demo.obj_quat[frames]), demo.tool_pos[frames] - demo.obj_pos[frames])
    rel_quat = quat_mul(quat_conj(pose.obj_quat), pose.tool_quat)
    ref_quat = quat_mul(quat_conj(demo.obj_quat[frames]), demo.tool_quat[frames])
    angle = quat_angle(quat_mul(rel_quat, quat_conj(ref_quat)))
    return touching[frames] & (np.linalg.norm(rel_pos - ref_pos, axis=1) <= FOLLOW_POS_M) & (angle <= FOLLOW_ROT_RAD)
