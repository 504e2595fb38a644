"""Convert OakInk2 primitives (task ids such as ``083f7@0``) into one dexfuture dataset.

Per task: the primitive's mocap span (every involved hand's interval, ``[start, end)``) at every 2nd
120 Hz frame (→ 60 Hz); both hands' MANO keypoints from the user's MANO files; the OakInk2 world moved
onto our table (:func:`world_alignment`); both hands retargeted to ours (:mod:`.retarget`); the right
hand's first object as the tool, the left hand's as the object, further objects of the primitive in
the extra slots (:mod:`.objects`); the episode then recorded through the scene exactly as a procedural
demo is (:func:`dexfuture.data.demos.base.record_demo`: link positions, fingertip distances, entity
fields), with the recorded camera's intrinsics / extrinsics, projections and (optionally) its colour
frames, and velocities from smoothed finite differences. Every task id is resolved and every file
checked before anything is written; the dataset appears atomically when the last episode is in.
"""

from __future__ import annotations

import logging
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
from scipy.signal import savgol_filter

from dexfuture.data.demos.base import PHASES, KinematicDemo, record_demo
from dexfuture.data.io import DatasetWriter
from dexfuture.data.oakink2.annotations import (
    MOCAP_FPS,
    Primitive,
    SequenceAnnotation,
    object_names,
    primitive_of,
    read_annotation,
    read_program_extras,
)
from dexfuture.data.oakink2.hand_fk import HandKinematics
from dexfuture.data.oakink2.layout import OakInk2Error, OakInk2Layout, TaskRef, resolve_task_id
from dexfuture.data.oakink2.mano import ManoModel
from dexfuture.data.oakink2.objects import ObjectModel, load_object
from dexfuture.data.oakink2.retarget import RetargetConfig, Retargeter, RetargetResult
from dexfuture.data.tasks import TaskInfo, get_task_info, registered_tasks
from dexfuture.geometry.rotations import angular_velocity_from_quats, mat_to_quat
from dexfuture.sim.camera import project_points
from dexfuture.sim.entities import NUM_ANCHORS
from dexfuture.sim.scene import HOME_WRIST_POS, TABLE_TOP_Z, Scene, SceneConfig

log = logging.getLogger(__name__)

FPS = 60
MOCAP_STEP = MOCAP_FPS // FPS  # every 2nd mocap frame
MIN_FRAMES = 8
SMOOTH_WINDOW = 9  # frames of the Savitzky–Golay filter behind the velocities (quadratic fit, 0.15 s)
HANDS = ("right", "left")


@dataclass(frozen=True)
class ConvertConfig:
    root: Path
    mano_dir: Path
    tasks: tuple[str, ...]
    camera: str | None = None  # serial or cam_def name; None = the egocentric camera
    rgb: bool = True
    image_size: int = 224
    split: str = "train"  # demo-level split of the converted episodes
    overwrite: bool = False
    mano_origin: str = "wrist"  # what raw_mano's tsl translates (dexfuture.data.oakink2.mano.MANO_ORIGINS)
    retarget: RetargetConfig = RetargetConfig()


@dataclass
class _Job:
    ref: TaskRef
    primitive: Primitive
    info: TaskInfo
    program: dict  # read_program_extras: description, initial condition, task target


def _task_info(ref: TaskRef, prim: Primitive, names: dict[str, str], desc: str) -> TaskInfo:
    embedded = [get_task_info(n) for n in registered_tasks() if get_task_info(n).paper_id == ref.task_id]
    tool_id, obj_id = _hand_objects(prim, ref)
    return TaskInfo(
        name=ref.name, paper_id=ref.task_id, verb=prim.name.split("_")[0] if prim.name else "use",
        tool=names.get(tool_id, tool_id), object=names.get(obj_id, obj_id),
        split=embedded[0].split if embedded else "train", description=desc or prim.name,
        condition="follow_relative_pose", source=f"oakink2:{ref.token}",
    )  # fmt: skip


def _hand_objects(prim: Primitive, ref: TaskRef) -> tuple[str, str]:
    """(tool for the right hand, object for the left hand) of a primitive."""
    pool = list(dict.fromkeys([*prim.obj_list_rh, *prim.obj_list_lh, *prim.obj_list]))
    tool = prim.obj_list_rh[0] if prim.obj_list_rh else None
    obj = next((o for o in prim.obj_list_lh if o != tool), None)
    tool = tool or next((o for o in pool if o != obj), None)
    obj = obj or next((o for o in pool if o != tool), None)
    if tool is None or obj is None:
        raise OakInk2Error(f"task id {ref.task_id!r}: primitive {prim.key} names {len(pool)} object(s) "
                           f"{pool}; a bimanual tool-use task needs a tool and an object")  # fmt: skip
    return tool, obj


def plan(config: ConvertConfig) -> list[_Job]:
    """Resolve every task id and read every program_info (one-line errors before any work)."""
    layout = OakInk2Layout(config.root)
    if not config.tasks:
        raise OakInk2Error("--tasks: give at least one OakInk2 task id, e.g. 083f7@0")
    tokens = layout.tokens()
    names = object_names(layout)
    jobs, seen = [], set()
    for tid in config.tasks:
        ref = resolve_task_id(layout, tid, tokens)
        if ref.task_id in seen:
            raise OakInk2Error(f"--tasks: {ref.task_id} given twice")
        seen.add(ref.task_id)
        prim = primitive_of(layout, ref)
        extras = read_program_extras(layout, ref.token, prim.key)
        jobs.append(_Job(ref, prim, _task_info(ref, prim, names, str(extras.get("description", ""))), extras))
    return jobs


# ---- geometry --------------------------------------------------------------------------------------
def _rot_z(angle: float) -> np.ndarray:
    c, s = np.cos(angle), np.sin(angle)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def _up_to_z(up: np.ndarray) -> np.ndarray:
    """A proper rotation taking the signed world axis ``up`` to +z."""
    axis = int(np.argmax(np.abs(up)))
    sign = float(np.sign(up[axis]))
    if axis == 2:
        return np.eye(3) if sign > 0 else np.diag([1.0, -1.0, -1.0])
    r = np.zeros((3, 3))
    r[2, axis] = sign  # new z = ±old axis
    other = [a for a in range(3) if a != axis]
    r[0, other[0]] = 1.0
    r[1] = np.cross(r[2], r[0])  # right-handed
    return r


def world_alignment(
    cam_extr: np.ndarray, wrist_oak: np.ndarray, entity_points_oak: np.ndarray
) -> tuple[np.ndarray, dict]:
    """4×4 transform OakInk2 world → ours: the camera's up (its −y, snapped to the nearest world axis) to
    +z, the horizontal view direction (camera → the wrists' midpoint) to +x, the wrists' midpoint at the
    first frame over the midpoint of our home wrists, the lowest object point of the span on the table.

    ``cam_extr (4, 4)`` world → camera at the first frame, ``wrist_oak (2, 3)`` wrists at the first frame,
    ``entity_points_oak (N, 3)`` object surface points over the span."""
    r_cam, t_cam = cam_extr[:3, :3], cam_extr[:3, 3]
    centre = -r_cam.T @ t_cam
    up = -r_cam[1]
    snap = _up_to_z(up)
    mid = wrist_oak.mean(axis=0)
    view = snap @ (mid - centre)
    rot = _rot_z(-np.arctan2(view[1], view[0])) @ snap
    home_mid = np.mean(np.asarray(HOME_WRIST_POS), axis=0)
    trans = np.zeros(3)
    trans[:2] = home_mid[:2] - (rot @ mid)[:2]
    trans[2] = TABLE_TOP_Z - float((entity_points_oak @ rot.T)[:, 2].min())
    w = np.eye(4)
    w[:3, :3], w[:3, 3] = rot, trans
    notes = {"camera_up_alignment": float(np.max(np.abs(up)) / max(np.linalg.norm(up), 1e-12))}
    return w, notes


def _points_at(points_local: np.ndarray, poses: np.ndarray) -> np.ndarray:
    """Entity-frame points ``(K, 3)`` at every pose ``(T, 4, 4)`` → world points ``(T · K, 3)``."""
    return (points_local @ np.swapaxes(poses[:, :3, :3], 1, 2) + poses[:, None, :3, 3]).reshape(-1, 3)


def _apply(w: np.ndarray, points: np.ndarray) -> np.ndarray:
    return points @ w[:3, :3].T + w[:3, 3]


def _smooth_derivative(x: np.ndarray, dt: float) -> np.ndarray:
    """Savitzky–Golay first derivative along axis 0 (plain central differences for very short clips)."""
    t = len(x)
    window = min(SMOOTH_WINDOW, t if t % 2 else t - 1)
    if window < 5:
        return np.gradient(x, dt, axis=0) if t > 1 else np.zeros_like(x)
    return savgol_filter(x, window, 2, deriv=1, delta=dt, axis=0, mode="interp")


def _smooth(x: np.ndarray) -> np.ndarray:
    t = len(x)
    window = min(SMOOTH_WINDOW, t if t % 2 else t - 1)
    return savgol_filter(x, window, 2, axis=0, mode="interp") if window >= 5 else x


def _angular_velocity(quat: np.ndarray, dt: float) -> np.ndarray:
    """Smoothed world angular velocity of quaternions ``(T, ..., 4)`` xyzw → ``(T, ..., 3)``."""
    t = len(quat)
    if t < 2:
        return np.zeros(quat.shape[:-1] + (3,))
    nxt = np.concatenate([quat[1:], quat[-1:]])
    prv = np.concatenate([quat[:1], quat[:-1]])
    span = np.full((t,) + (1,) * (quat.ndim - 1), 2.0 * dt)
    span[0] = span[-1] = dt
    return _smooth(angular_velocity_from_quats(prv, nxt, 1.0) / span)


# ---- images ----------------------------------------------------------------------------------------
def _crop_intrinsics(k: np.ndarray, src_hw: tuple[int, int], size: int) -> np.ndarray:
    """Intrinsics after a centre square crop of a ``src_hw`` image resized to ``size × size``."""
    h, w = src_hw
    side = min(h, w)
    s = size / side
    out = np.array(k, dtype=np.float64, copy=True)
    out[..., 0, 2] -= (w - side) / 2
    out[..., 1, 2] -= (h - side) / 2
    out[..., :2, :] *= s
    out[..., 0, 2] += 0.5 * s - 0.5
    out[..., 1, 2] += 0.5 * s - 0.5
    return out


def _read_frame(path: Path, size: int) -> np.ndarray:
    from PIL import Image

    if not path.is_file():
        raise OakInk2Error(f"{path}: colour frame missing (convert with --no-rgb to skip images)")
    with Image.open(path) as img:
        img = img.convert("RGB")
        w, h = img.size
        side = min(w, h)
        left, top = (w - side) // 2, (h - side) // 2
        img = img.crop((left, top, left + side, top + side)).resize((size, size), Image.BILINEAR)
        return np.asarray(img, dtype=np.uint8)


def _source_image_hw(layout: OakInk2Layout, token: str, serial: str, k: np.ndarray) -> tuple[int, int]:
    from PIL import Image

    folder = layout.root / "data" / token / serial
    first = next(iter(sorted(folder.glob("*.png"))), None) if folder.is_dir() else None
    if first is not None:
        with Image.open(first) as img:
            return img.size[1], img.size[0]
    return int(round(2 * k[1, 2])), int(round(2 * k[0, 2]))


# ---- one task --------------------------------------------------------------------------------------
@dataclass
class ConvertedEpisode:
    frames: dict[str, np.ndarray]
    episode: dict[str, np.ndarray]
    meta: dict
    retarget: tuple[RetargetResult, RetargetResult]


def _mano_keypoints(mano: dict[str, ManoModel], anno: SequenceAnnotation, rows: np.ndarray) -> np.ndarray:
    """``(T, 2, 21, 3)`` MANO keypoints (OakInk2 world) at annotation rows ``rows``."""
    out = []
    for h, side in enumerate(HANDS):
        with torch.no_grad():
            kp = mano[side].forward(anno.mano_pose_quat_wxyz[rows, h], anno.mano_betas[rows, h], anno.mano_tsl[rows, h])
        out.append(kp.keypoints.numpy())
    return np.stack(out, axis=1)


def convert_task(
    job: _Job,
    layout: OakInk2Layout,
    anno: SequenceAnnotation,
    mano: dict[str, ManoModel],
    fks: dict[str, HandKinematics],
    config: ConvertConfig,
    *,
    task_index: int,
    seed: int,
) -> ConvertedEpisode:
    ref, prim = job.ref, job.primitive
    start, end = prim.mocap_span
    rows = np.flatnonzero((anno.mocap_frame_ids >= start) & (anno.mocap_frame_ids < end))[::MOCAP_STEP]
    if len(rows) < MIN_FRAMES:
        raise OakInk2Error(f"task id {ref.task_id!r}: the interval [{start}, {end}) holds {len(rows)} frames at "
                           f"{FPS} Hz in {anno.path.name}; at least {MIN_FRAMES} are needed")  # fmt: skip
    mocap_ids = anno.mocap_frame_ids[rows]
    t_len = len(rows)
    dt = 1.0 / FPS

    tool_id, obj_id = _hand_objects(prim, ref)
    extra = [o for o in dict.fromkeys(prim.obj_list) if o not in (tool_id, obj_id)]
    names = object_names(layout)
    slots = SceneConfig().entity_slots
    ids = [tool_id, obj_id, *extra][:slots]
    objects: list[ObjectModel] = []
    for slot, oid in enumerate(ids):
        objects.append(load_object(layout.object_mesh_path(oid), oid, name=names.get(oid, oid),
                                   entity_type="tool" if slot == 0 else "object", slot=slot))  # fmt: skip
    ent_oak = [o.entity_pose(anno.object_pose(o.obj_id, mocap_ids)) for o in objects]  # (T, 4, 4) each

    cam_key = anno.camera_key(config.camera)
    color_ids = anno.nearest_color_frames(mocap_ids)
    k_src, extr_oak = anno.camera(cam_key, color_ids)
    keypoints_oak = _mano_keypoints(mano, anno, rows)  # (T, 2, 21, 3)

    surface = np.concatenate([_points_at(o.surface_vertices_mesh[::8], pose) for o, pose in zip(objects, ent_oak)])
    w, align_notes = world_alignment(extr_oak[0], keypoints_oak[0, :, 0], surface)
    keypoints = _apply(w, keypoints_oak)
    ent_pose = [w @ pose for pose in ent_oak]
    extrinsics = extr_oak @ np.linalg.inv(w)

    fits = tuple(Retargeter(fks[side], config.retarget)(keypoints[:, h]) for h, side in enumerate(HANDS))
    n_ent = len(objects)
    entity_pos = np.stack([p[:, :3, 3] for p in ent_pose], axis=1)  # (T, n, 3)
    entity_quat = np.stack([mat_to_quat(p[:, :3, :3]) for p in ent_pose], axis=1)
    demo = KinematicDemo(
        task=job.info.name, seed=seed, fps=FPS,
        wrist_pos=np.stack([f.wrist_pos for f in fits], 1), wrist_quat=np.stack([f.wrist_quat for f in fits], 1),
        joint_pos=np.stack([f.joint_pos for f in fits], 1), entity_pos=entity_pos, entity_quat=entity_quat,
        phase=np.full(t_len, PHASES.index("use"), np.int8), attached=np.zeros((t_len, 2), bool),
    )  # fmt: skip
    scene = Scene([o.spec for o in objects], SceneConfig())
    frames, episode, report = record_demo(scene, demo, task_index=task_index)

    serial = anno.camera_serial(cam_key)
    src_hw = _source_image_hw(layout, ref.token, serial, k_src[0])
    intrinsics = _crop_intrinsics(k_src, src_hw, config.image_size)

    def project(points: np.ndarray) -> np.ndarray:  # (T, ..., 3) with the per-frame camera
        return np.stack([project_points(points[t], intrinsics[t], extrinsics[t]) for t in range(t_len)])

    frames.update(
        wrist_lin_vel=_smooth_derivative(frames["wrist_pos"].astype(np.float64), dt),
        wrist_ang_vel=_angular_velocity(frames["wrist_quat"].astype(np.float64), dt),
        joint_vel=_smooth_derivative(frames["joint_pos"].astype(np.float64), dt),
        link_vel=_smooth_derivative(frames["link_pos"].astype(np.float64), dt),
        entity_lin_vel=_smooth_derivative(frames["entity_pos"].astype(np.float64), dt),
        link_uv=project(frames["link_pos"]), entity_uv=project(frames["entity_pos"]),
        anchor_uv=project(frames["anchor_pos"]), cam_intrinsics=intrinsics, cam_extrinsics=extrinsics,
    )  # fmt: skip
    ang = np.zeros_like(frames["entity_lin_vel"])
    ang[:, :n_ent] = _angular_velocity(frames["entity_quat"][:, :n_ent].astype(np.float64), dt)
    frames["entity_ang_vel"] = ang
    if config.rgb:
        frames["rgb"] = np.stack([_read_frame(layout.color_path(ref.token, serial, c), config.image_size)
                                  for c in color_ids])  # fmt: skip
    frames = {k: (v.astype(np.float32) if np.asarray(v).dtype == np.float64 else np.ascontiguousarray(v))
              for k, v in frames.items()}  # fmt: skip
    summary = {side: fit.summary_mm() for side, fit in zip(HANDS, fits)}
    meta = {
        "task": job.info.name, "split": config.split, "seed": seed,
        "entities": [e.to_json() for e in scene.entities], "task_info": job.info.to_json(),
        "task_split": job.info.split, "paper_id": ref.task_id, "verb": job.info.verb,
        "source": {"dataset": "oakink2", "token": ref.token, "primitive": prim.name, "primitive_key": prim.key,
                   "primitive_index": ref.primitive_index, "mocap_frames": [int(mocap_ids[0]), int(mocap_ids[-1])],
                   "mocap_step": MOCAP_STEP, "camera": cam_key, "camera_serial": serial,
                   "color_clock": anno.color_clock(), "program": job.program,
                   "world_from_oakink2": w.round(9).tolist(), **align_notes},
        "retarget_residual": summary, "plausibility": report.as_dict(),
    }  # fmt: skip
    return ConvertedEpisode(frames, episode, meta, fits)


def convert(
    out: str | Path, config: ConvertConfig, *, progress: bool = True, on_episode: Callable | None = None
) -> Path:
    """Convert ``config.tasks`` into the dataset directory ``out`` (see the module doc) → ``out``."""
    from tqdm import tqdm

    layout = OakInk2Layout(config.root)
    jobs = plan(config)
    mano = {side: ManoModel.load(config.mano_dir, side, origin=config.mano_origin) for side in HANDS}
    annos: dict[str, SequenceAnnotation] = {}
    for job in jobs:  # every annotation parses before anything is written
        if job.ref.token not in annos:
            annos[job.ref.token] = read_annotation(layout, job.ref.token)
    fks = {side: HandKinematics.for_side(side) for side in HANDS}
    image = (config.image_size, config.image_size) if config.rgb else None
    with DatasetWriter(
        out, fps=FPS, hand="mano", entity_slots=SceneConfig().entity_slots, num_anchors=NUM_ANCHORS,
        image_size=image, task_names=[j.info.name for j in jobs], overwrite=config.overwrite,
    ) as writer:  # fmt: skip
        bar = tqdm(jobs, desc="oakink2", unit="task", disable=not progress)
        for ti, job in enumerate(bar):
            t0 = time.time()
            seed = int(job.ref.sequence_hash[:5], 16) * 100 + job.ref.primitive_index
            ep = convert_task(job, layout, annos[job.ref.token], mano, fks, config, task_index=ti, seed=seed)
            writer.add_episode(ep.frames, ep.episode, ep.meta)
            tips = max(ep.meta["retarget_residual"][s]["tip_mean_mm"] for s in HANDS)
            bar.set_postfix(task=job.ref.task_id, frames=len(ep.frames["wrist_pos"]), tip_mm=f"{tips:.1f}")
            log.info("%s: %d frames in %.1f s, tip residual %.2f mm", job.ref.task_id,
                     len(ep.frames["wrist_pos"]), time.time() - t0, tips)  # fmt: skip
            if on_episode is not None:
                on_episode(ep)
        bar.close()
    return Path(out)


def parse_task_ids(text: str | Sequence[str]) -> tuple[str, ...]:
    items = text.split(",") if isinstance(text, str) else list(text)
    return tuple(t.strip() for t in items if t.strip())
