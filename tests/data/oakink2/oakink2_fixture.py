"""Writes a small dataset in the exact OakInk2 layout, plus MANO-like model files, into a folder.

Nothing here comes from OakInk2 or MANO: the MANO-like model is random (real keys, shapes and pickle
structure: chumpy objects from stand-in classes registered as ``chumpy.ch`` only while writing, a scipy
sparse regressor, protocol 2) except that it is built around *our* hand, so that its kinematics at the
sequence's pose puts every MANO keypoint exactly on the link of our hand that stands for it:

- the rest joints are our rest links (``J_regressor`` averages 4 vertices placed symmetrically around
  each), the fingertip vertices sit on our rest fingertips, skinned wholly to their distal joint, with no
  shape or pose blend on them;
- the sequence's MANO joint rotations are our links' world rotations relative to their rest rotations.

So a conversion must recover the joint angles the fixture drove our hand with (:class:`FixtureTruth`).
The OakInk2 world is y-up and offset from ours, like a mocap room's, so the converter's alignment is
exercised too.
"""

from __future__ import annotations

import json
import pickle
import sys
import types
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import scipy.sparse as sp
import torch

from dexfuture.data.oakink2.hand_fk import HandKinematics
from dexfuture.data.oakink2.mano import TIP_VERTEX_IDS
from dexfuture.data.oakink2.retarget import KEYPOINT_LINKS
from dexfuture.geometry.rotations import mat_to_quat, xyzw_to_wxyz
from dexfuture.sim.scene import DEFAULT_CAMERA, HOME_WRIST_POS

HASH = "083f7a1b2c3d4e5f6a7b"
TOKEN = f"scene_01__A001++seq__{HASH}__2023-04-28-20-25-10"
TOOL_ID, OBJECT_ID = "O01@0001@00001", "O02@0007@00003"
EGO_SERIAL, TOP_SERIAL = "103422071983", "022132421018"
IMAGE_HW = (480, 848)
N_MOCAP = 96
# program_info keys in file order; the first is NOT the earliest interval (ids index the file's order)
PROGRAM = {
    "((24, 96), (24, 96))": {"primitive": "cut_with_knife", "obj_list": [TOOL_ID, OBJECT_ID],
                             "interaction_mode": "bh_main", "primitive_lh": "hold", "primitive_rh": "cut",
                             "obj_list_lh": [OBJECT_ID], "obj_list_rh": [TOOL_ID]},
    "(None, (0, 24))": {"primitive": "grasp_knife", "obj_list": [TOOL_ID], "interaction_mode": "rh_main",
                        "primitive_lh": None, "primitive_rh": "grasp", "obj_list_lh": [], "obj_list_rh": [TOOL_ID]},
}  # fmt: skip
MANO_PARENTS = [-1, 0, 1, 2, 0, 4, 5, 0, 7, 8, 0, 10, 11, 0, 13, 14]
TIP_LINK = {"thumb": 27, "index": 5, "middle": 10, "ring": 20, "pinky": 15}
TIP_JOINT = {"thumb": 15, "index": 3, "middle": 6, "ring": 12, "pinky": 9}
# OakInk2 world = A @ ours + B: y-up, offset like a mocap room's origin
A_OAK = np.array([[0.0, 1.0, 0.0], [0.0, 0.0, 1.0], [1.0, 0.0, 0.0]])
B_OAK = np.array([0.3, -0.5, 1.2])
MODEL_OFFSET = np.array([0.012, -0.02, 0.008])  # the MANO-like model's rest wrist is not at its origin (as MANO's)


@dataclass
class FixtureTruth:
    """What the fixture drove our hands with, per mocap frame (120 Hz), in our world frame."""

    joint_pos: np.ndarray  # (N, 2, 22)
    link_pos: np.ndarray  # (N, 2, 28, 3)
    mano_dir: Path


# ---- MANO-like model ----------------------------------------------------------------------------------
class _Ch:
    """Stand-in for chumpy.ch.Ch: pickles like it (class path chumpy.ch.Ch, state dict with 'x')."""

    def __init__(self, x):
        self.x = np.asarray(x)

    def __getstate__(self):
        return {"x": self.x, "_cache": {}, "_depends_on_deps": {}}


def _pickle_with_chumpy_stand_in(obj, path: Path, protocol: int = 2) -> None:
    chumpy, chumpy_ch = types.ModuleType("chumpy"), types.ModuleType("chumpy.ch")
    _Ch.__module__, _Ch.__qualname__, _Ch.__name__ = "chumpy.ch", "Ch", "Ch"
    chumpy_ch.Ch = _Ch
    chumpy.ch = chumpy_ch
    saved = {k: sys.modules.get(k) for k in ("chumpy", "chumpy.ch")}
    sys.modules["chumpy"], sys.modules["chumpy.ch"] = chumpy, chumpy_ch
    try:
        with open(path, "wb") as f:
            pickle.dump(obj, f, protocol=protocol)
    finally:
        for k, v in saved.items():
            if v is None:
                sys.modules.pop(k, None)
            else:
                sys.modules[k] = v


def rest_links(side: str) -> tuple[np.ndarray, np.ndarray]:
    """Our hand at zero angles, palm at the origin: link positions (28, 3), rotations (28, 3, 3)."""
    fk = HandKinematics.for_side(side)
    pos, rot = fk(torch.zeros(3, dtype=torch.float64), torch.eye(3, dtype=torch.float64),
                  torch.zeros(22, dtype=torch.float64))  # fmt: skip
    return pos.numpy(), rot.numpy()


def mano_like_model(side: str, rng: np.random.Generator) -> dict:
    pos, _ = rest_links(side)
    pos = pos + MODEL_OFFSET
    joints = pos[list(KEYPOINT_LINKS[:16])]
    v = pos[0] + rng.normal(scale=0.03, size=(778, 3)) + np.array([0.05, 0.0, 0.0])
    tip_ids = set(TIP_VERTEX_IDS.values())
    free = [i for i in range(778) if i not in tip_ids]
    reg = np.zeros((16, 778))
    d = 0.004
    offsets = np.array([[d, 0, 0], [-d, 0, 0], [0, d, 0], [0, -d, 0]])
    pinned = list(tip_ids)
    for j in range(16):
        ids = free[4 * j : 4 * j + 4]
        v[ids] = joints[j] + offsets
        reg[j, ids] = 0.25
        pinned += ids
    weights = rng.dirichlet(np.ones(16), size=778)
    for finger, vid in TIP_VERTEX_IDS.items():
        v[vid] = pos[TIP_LINK[finger]]
        weights[vid] = np.eye(16)[TIP_JOINT[finger]]
    shapedirs = rng.normal(scale=1e-3, size=(778, 3, 10))
    posedirs = rng.normal(scale=1e-3, size=(778, 3, 135))
    shapedirs[pinned] = 0.0
    posedirs[list(tip_ids)] = 0.0
    kintree = np.array([[4294967295] + MANO_PARENTS[1:], list(range(16))], dtype=np.int64)
    return {
        "v_template": _Ch(v), "shapedirs": _Ch(shapedirs), "posedirs": posedirs,
        "J_regressor": sp.csc_matrix(reg), "weights": weights, "kintree_table": kintree,
        "f": rng.integers(0, 778, size=(1538, 3)).astype(np.uint32), "J": joints,
        "hands_components": rng.normal(size=(45, 45)), "hands_mean": np.zeros(45),
        "hands_coeffs": rng.normal(size=(1554, 45)), "bs_style": "lbs", "bs_type": "lrotmin",
    }  # fmt: skip


def write_mano_files(mano_dir: Path, seed: int = 0) -> Path:
    models = mano_dir / "mano_v1_2" / "models"
    models.mkdir(parents=True, exist_ok=True)
    rng = np.random.default_rng(seed)
    for side, name in (("right", "MANO_RIGHT.pkl"), ("left", "MANO_LEFT.pkl")):
        _pickle_with_chumpy_stand_in(mano_like_model(side, rng), models / name)
    return models


# ---- the sequence -----------------------------------------------------------------------------------
def _palm_down() -> np.ndarray:
    return np.array([[1.0, 0.0, 0.0], [0.0, 0.0, 1.0], [0.0, -1.0, 0.0]])  # columns: fingers +x, volar −z


def _rot_z(a: float) -> np.ndarray:
    c, s = np.cos(a), np.sin(a)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def hand_motion(n: int, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Known motion of both hands over ``n`` mocap frames: wrist pos (n, 2, 3), rot (n, 2, 3, 3), angles (n, 2, 22)."""
    s = np.linspace(0.0, 1.0, n)[:, None]
    pos, rot, q = np.zeros((n, 2, 3)), np.zeros((n, 2, 3, 3)), np.zeros((n, 2, 22))
    for h, side in enumerate(("right", "left")):
        fk = HandKinematics.for_side(side)
        lo, hi = fk.hand.dof_lower, fk.hand.dof_upper
        margin = 0.15 * (hi - lo)
        q0, q1 = rng.uniform(lo + margin, hi - margin), rng.uniform(lo + margin, hi - margin)
        q[:, h] = q0 + (q1 - q0) * (0.5 - 0.5 * np.cos(np.pi * s))
        pos[:, h] = np.asarray(HOME_WRIST_POS[h]) + s * np.array([0.04, 0.02 * (1 - 2 * h), 0.03])
        for t in range(n):
            rot[t, h] = _rot_z(0.3 * (1 - 2 * h) * s[t, 0]) @ _palm_down()
    return pos, rot, q


def _box_obj(path: Path, half: tuple[float, float, float]) -> None:
    import trimesh

    trimesh.creation.box(extents=2 * np.asarray(half)).export(path)


def _bowl_ply(path: Path) -> None:
    import trimesh

    trimesh.creation.annulus(r_min=0.05, r_max=0.07, height=0.05).export(path)


def write_oakink2_fixture(root: Path, *, with_rgb: bool = True, seed: int = 0) -> FixtureTruth:
    """The OakInk2 layout under ``root`` and MANO-like files under ``root / 'mano'`` → the ground truth."""
    rng = np.random.default_rng(seed)
    mano_dir = write_mano_files(root / "mano", seed)
    rest = {side: rest_links(side) for side in ("right", "left")}
    pos, rot, q = hand_motion(N_MOCAP, rng)
    link_pos = np.zeros((N_MOCAP, 2, 28, 3))
    raw_mano = {}
    betas = rng.normal(size=(2, 10))
    for h, side in enumerate(("right", "left")):
        fk = HandKinematics.for_side(side)
        lp, lr = fk(torch.as_tensor(pos[:, h]), torch.as_tensor(rot[:, h]), torch.as_tensor(q[:, h]))
        link_pos[:, h] = lp.numpy()
        lr_oak = A_OAK @ lr.numpy()  # (N, 28, 3, 3) link rotations in the OakInk2 world
        rest_rot = rest[side][1]
        links = list(KEYPOINT_LINKS[:16])
        g = lr_oak[:, links] @ np.swapaxes(rest_rot[links], -1, -2)  # MANO global joint rotations
        local = np.array(g, copy=True)
        for j in range(1, 16):
            local[:, j] = np.swapaxes(g[:, MANO_PARENTS[j]], -1, -2) @ g[:, j]
        quat_wxyz = xyzw_to_wxyz(mat_to_quat(local))  # (N, 16, 4)
        tsl = lp.numpy()[:, 0] @ A_OAK.T + B_OAK  # the wrist's world position (OakInk2's convention)
        for t in range(N_MOCAP):
            entry = raw_mano.setdefault(t, {})
            prefix = "rh" if side == "right" else "lh"
            entry[f"{prefix}__pose_coeffs"] = torch.tensor(quat_wxyz[t][None], dtype=torch.float32)
            entry[f"{prefix}__tsl"] = torch.tensor(tsl[t][None], dtype=torch.float32)
            entry[f"{prefix}__betas"] = torch.tensor(betas[h][None], dtype=torch.float32)

    # objects: a knife-like box held under the right palm, a bowl beside the left hand on the table
    def to_oak(transform: np.ndarray) -> np.ndarray:
        out = np.eye(4)
        out[:3, :3], out[:3, 3] = A_OAK @ transform[:3, :3], A_OAK @ transform[:3, 3] + B_OAK
        return out

    obj_transf = {TOOL_ID: {}, OBJECT_ID: {}}
    for t in range(N_MOCAP):
        tool = np.eye(4)
        tool[:3, :3] = rot[t, 0]
        tool[:3, 3] = pos[t, 0] + rot[t, 0] @ np.array([0.06, 0.04, 0.0])
        bowl = np.eye(4)
        bowl[:3, 3] = np.array([0.12, 0.18, 0.725])
        obj_transf[TOOL_ID][t] = torch.tensor(to_oak(tool), dtype=torch.float32)
        obj_transf[OBJECT_ID][t] = torch.tensor(to_oak(bowl), dtype=torch.float32)

    color_ids = list(range(0, N_MOCAP // 4))
    k = np.array([[600.0, 0.0, 424.0], [0.0, 600.0, 240.0], [0.0, 0.0, 1.0]])
    inv = np.eye(4)
    inv[:3, :3], inv[:3, 3] = A_OAK.T, -A_OAK.T @ B_OAK  # OakInk2 world → ours
    extr = {EGO_SERIAL: DEFAULT_CAMERA.extrinsics @ inv, TOP_SERIAL: DEFAULT_CAMERA.extrinsics @ inv}
    anno = {
        "cam_def": {EGO_SERIAL: "egocentric", TOP_SERIAL: "allocentric_top"},
        "cam_selection": [TOP_SERIAL, EGO_SERIAL],
        "frame_id_list": color_ids,
        "cam_intr": {c: {f: torch.tensor(k, dtype=torch.float32) for f in color_ids} for c in extr},
        "cam_extr": {c: {f: torch.tensor(e, dtype=torch.float32) for f in color_ids} for c, e in extr.items()},
        "mocap_frame_id_list": list(range(N_MOCAP)),
        "obj_list": [TOOL_ID, OBJECT_ID],
        "obj_transf": obj_transf,
        "raw_mano": raw_mano,
        "raw_smplx": {t: {"body_pose": torch.zeros(1, 21, 3)} for t in range(N_MOCAP)},
    }
    (root / "anno_preview").mkdir(parents=True, exist_ok=True)
    with open(root / "anno_preview" / f"{TOKEN}.pkl", "wb") as f:
        pickle.dump(anno, f)
    program = root / "program"
    for kind in ("program_info", "desc_info", "pdg", "initial_condition_info"):
        (program / kind).mkdir(parents=True, exist_ok=True)
    (program / "program_info" / f"{TOKEN}.json").write_text(json.dumps(PROGRAM))
    (program / "desc_info" / f"{TOKEN}.json").write_text(json.dumps({key: {"seg_desc": f"step {i}"}
                                                                      for i, key in enumerate(PROGRAM)}))  # fmt: skip
    (program / "pdg" / f"{TOKEN}.json").write_text(json.dumps({"id_map": {}, "edges": []}))
    (program / "initial_condition_info" / f"{TOKEN}.json").write_text(json.dumps({k: {} for k in PROGRAM}))
    (program / "task_target.json").write_text(json.dumps({TOKEN.replace("++", "/"): "cut the bowl"}))
    for sub, oid, writer, ext in (("object_preview", TOOL_ID, lambda p: _box_obj(p, (0.1, 0.015, 0.01)), "obj"),
                                  ("object_repair", OBJECT_ID, _bowl_ply, "ply")):  # fmt: skip
        folder = root / sub / "align_ds" / oid
        folder.mkdir(parents=True, exist_ok=True)
        writer(folder / f"{oid}.{ext}")
    (root / "object_preview" / "obj_desc.json").write_text(json.dumps({TOOL_ID: {"obj_name": "chop knife"}}))
    (root / "object_repair" / "obj_desc.json").write_text(json.dumps({OBJECT_ID: {"obj_name": "bowl"}}))
    if with_rgb:
        from PIL import Image

        folder = root / "data" / TOKEN / EGO_SERIAL
        folder.mkdir(parents=True, exist_ok=True)
        for f in color_ids:
            img = np.zeros((*IMAGE_HW, 3), np.uint8)
            img[..., 0] = 10 * f
            img[:, IMAGE_HW[1] // 2 :, 1] = 200  # right half green: the centre crop keeps both halves
            Image.fromarray(img).save(folder / f"{f:06d}.png")
    return FixtureTruth(joint_pos=q, link_pos=link_pos, mano_dir=mano_dir)
