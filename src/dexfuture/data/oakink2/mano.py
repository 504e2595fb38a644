"""MANO model files without chumpy, and MANO forward kinematics in torch (both hands).

The official ``mano_v1_2/models/MANO_{RIGHT,LEFT}.pkl`` are Python-2 pickles (read with ``latin1``) that
hold ``chumpy`` arrays and a scipy sparse ``J_regressor``. chumpy does not import on current Python /
numpy, so :func:`load_mano_file` unpickles with a restricted unpickler: every ``chumpy.*`` class becomes
a stand-in that keeps the stored array (state key ``x``), numpy and scipy.sparse objects are rebuilt by
their own reconstruction functions, and any other class is refused with one line (a model file has no
reason to hold code). The files are licence-restricted: the user downloads them; nothing is shipped.

Forward kinematics (:class:`ManoModel`): shape blend (``shapedirs · β``), joints from the regressor,
pose blend from the 15 joint rotations (``posedirs · vec(R − I)``), the kinematic tree, linear blend
skinning, then the root translation. Keypoints are the 16 joints (MANO order: wrist, index 1–3,
middle 1–3, pinky 1–3, ring 1–3, thumb 1–3) followed by 5 fingertip vertices (thumb, index, middle,
ring, pinky: ids 744, 320, 443, 554, 671, the same on both hands). Pose coefficients are OakInk2's: 16
``wxyz`` quaternions per hand (root first), the flat hand at identity (no ``hands_mean`` added), and the
translation places the wrist joint (``origin="wrist"``: the posed hand is first moved so that joint 0 is
at the origin, then by ``tsl``); ``origin="model"`` adds ``tsl`` to the model's own frame instead.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from dexfuture.data.oakink2.layout import OakInk2Error
from dexfuture.data.oakink2.safe_pickle import RestrictedUnpickler, sparse_matrices

NUM_VERTS = 778
NUM_JOINTS = 16
TIP_VERTEX_IDS = {"thumb": 744, "index": 320, "middle": 443, "ring": 554, "pinky": 671}
TIP_ORDER = ("thumb", "index", "middle", "ring", "pinky")
NUM_KEYPOINTS = NUM_JOINTS + len(TIP_ORDER)  # 21
MANO_SIDES = {"right": "MANO_RIGHT.pkl", "left": "MANO_LEFT.pkl"}
MANO_ORIGINS = ("wrist", "model")  # what ``tsl`` translates: the wrist joint, or the model frame's origin
REQUIRED_KEYS = {
    "v_template": (NUM_VERTS, 3),
    "shapedirs": (NUM_VERTS, 3, 10),
    "posedirs": (NUM_VERTS, 3, 135),
    "J_regressor": (NUM_JOINTS, NUM_VERTS),
    "weights": (NUM_VERTS, NUM_JOINTS),
    "kintree_table": (2, NUM_JOINTS),
    "f": (1538, 3),
}
_ROOT_PARENT = 4294967295  # uint32 -1 in kintree_table


class ChumpyStandIn:
    """What a pickled ``chumpy`` object becomes: its stored array in ``x`` (None for a computed node)."""

    def __init__(self, *args, **kwargs) -> None:
        self.x = None

    def __setstate__(self, state) -> None:
        self.x = None
        if isinstance(state, dict) and "x" in state:
            self.x = np.asarray(state["x"])


def _chumpy(module: str, name: str):
    return ChumpyStandIn if module == "chumpy" or module.startswith("chumpy.") else None


def _as_array(value, key: str, path: Path) -> np.ndarray:
    if isinstance(value, ChumpyStandIn):
        if value.x is None:
            raise OakInk2Error(f"{path}: {key} is a computed chumpy node without a stored value")
        value = value.x
    if hasattr(value, "toarray"):  # scipy.sparse
        value = value.toarray()
    return np.asarray(value)


def load_mano_file(path: str | Path) -> dict[str, np.ndarray]:
    """The arrays of a MANO model pickle (chumpy → numpy, sparse → dense), shapes checked."""
    path = Path(path)
    if not path.is_file():
        raise OakInk2Error(f"{path}: MANO model file missing (download MANO v1.2 from mano.is.tue.mpg.de; "
                           "see docs/oakink2.md)")  # fmt: skip
    try:
        with open(path, "rb") as f:
            raw = RestrictedUnpickler(
                f, path=path, what="a MANO model file holds only numpy, scipy.sparse and chumpy arrays",
                allowed=sparse_matrices(), substitute=_chumpy, encoding="latin1",
            ).load()  # fmt: skip
    except OakInk2Error:
        raise
    except Exception as e:
        raise OakInk2Error(f"{path}: cannot read as a MANO model pickle ({type(e).__name__}: {e})") from None
    if not isinstance(raw, dict):
        raise OakInk2Error(f"{path}: expected a dict of MANO arrays, found {type(raw).__name__}")
    out = {}
    for key, shape in REQUIRED_KEYS.items():
        if key not in raw:
            raise OakInk2Error(f"{path}: MANO key {key!r} missing (has {sorted(raw)})")
        arr = _as_array(raw[key], key, path)
        if arr.shape != shape:
            raise OakInk2Error(f"{path}: MANO {key} has shape {list(arr.shape)}, expected {list(shape)}")
        out[key] = arr
    return out


def _quat_wxyz_to_mat(q: torch.Tensor) -> torch.Tensor:
    """``(..., 4)`` wxyz (normalised here) → ``(..., 3, 3)``."""
    q = q / q.norm(dim=-1, keepdim=True).clamp_min(1e-12)
    w, x, y, z = q.unbind(-1)
    row0 = torch.stack([1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)], -1)
    row1 = torch.stack([2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)], -1)
    row2 = torch.stack([2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)], -1)
    return torch.stack([row0, row1, row2], -2)


@dataclass
class ManoOutput:
    vertices: torch.Tensor  # (B, 778, 3) m
    joints: torch.Tensor  # (B, 16, 3) m, MANO joint order
    keypoints: torch.Tensor  # (B, 21, 3): joints then tips (thumb, index, middle, ring, pinky)


class ManoModel:
    """Differentiable MANO forward kinematics of one hand (float64 on CPU by default)."""

    def __init__(
        self, arrays: dict[str, np.ndarray], *, side: str, origin: str = "wrist", dtype: torch.dtype = torch.float64
    ):
        if origin not in MANO_ORIGINS:
            raise ValueError(f"MANO origin must be one of {MANO_ORIGINS}, got {origin!r}")
        self.side = side
        self.origin = origin
        t = lambda a: torch.as_tensor(np.asarray(a, dtype=np.float64), dtype=dtype)  # noqa: E731
        self.v_template = t(arrays["v_template"])
        self.shapedirs = t(arrays["shapedirs"])
        self.posedirs = t(arrays["posedirs"])
        self.j_regressor = t(arrays["J_regressor"])
        self.weights = t(arrays["weights"])
        self.faces = np.asarray(arrays["f"], dtype=np.int64)
        parents = np.asarray(arrays["kintree_table"])[0].astype(np.int64)
        parents[(parents == _ROOT_PARENT) | (parents < 0)] = -1
        if parents[0] != -1 or np.any(parents[1:] < 0) or np.any(parents[1:] >= np.arange(1, NUM_JOINTS)):
            raise OakInk2Error(f"MANO {side}: kintree_table parents {parents.tolist()} are not a tree rooted at 0")
        self.parents = parents.tolist()
        self.tip_ids = [TIP_VERTEX_IDS[f] for f in TIP_ORDER]

    @staticmethod
    def load(mano_dir: str | Path, side: str, *, origin: str = "wrist") -> ManoModel:
        """From ``<mano_dir>/MANO_{RIGHT,LEFT}.pkl`` (``mano_dir`` = ``mano_v1_2/models`` or its parent)."""
        mano_dir = Path(mano_dir)
        name = MANO_SIDES[side]
        path = mano_dir / name if (mano_dir / name).is_file() else mano_dir / "models" / name
        if not path.is_file() and (mano_dir / "mano_v1_2" / "models" / name).is_file():
            path = mano_dir / "mano_v1_2" / "models" / name
        return ManoModel(load_mano_file(path), side=side, origin=origin)

    def forward(self, pose_quat_wxyz: torch.Tensor, betas: torch.Tensor, tsl: torch.Tensor) -> ManoOutput:
        """``pose_quat_wxyz (B, 16, 4)``, ``betas (B, 10)``, ``tsl (B, 3)`` m → :class:`ManoOutput`."""
        dtype = self.v_template.dtype
        pose_quat_wxyz, betas, tsl = (torch.as_tensor(a, dtype=dtype) for a in (pose_quat_wxyz, betas, tsl))
        b = pose_quat_wxyz.shape[0]
        v_shaped = self.v_template + torch.einsum("vci,bi->bvc", self.shapedirs, betas)
        joints_rest = torch.einsum("jv,bvc->bjc", self.j_regressor, v_shaped)
        rot = _quat_wxyz_to_mat(pose_quat_wxyz)  # (B, 16, 3, 3)
        eye = torch.eye(3, dtype=dtype)
        pose_feature = (rot[:, 1:] - eye).reshape(b, -1)  # (B, 135)
        v_posed = v_shaped + torch.einsum("vci,bi->bvc", self.posedirs, pose_feature)
        g_rot, g_pos = [], []
        for j, parent in enumerate(self.parents):
            if parent < 0:
                g_rot.append(rot[:, j])
                g_pos.append(joints_rest[:, j])
            else:
                g_rot.append(g_rot[parent] @ rot[:, j])
                offset = joints_rest[:, j] - joints_rest[:, parent]
                g_pos.append(g_pos[parent] + (g_rot[parent] @ offset[..., None])[..., 0])
        g_rot_t = torch.stack(g_rot, 1)  # (B, 16, 3, 3)
        joints = torch.stack(g_pos, 1)  # (B, 16, 3)
        # skinning transforms map rest-pose points: x ↦ G_R (x − J_rest) + G_p
        skin_t = joints - (g_rot_t @ joints_rest[..., None])[..., 0]
        blend_rot = torch.einsum("vj,bjxy->bvxy", self.weights, g_rot_t)
        blend_t = torch.einsum("vj,bjx->bvx", self.weights, skin_t)
        verts = (blend_rot @ v_posed[..., None])[..., 0] + blend_t
        tsl = tsl[:, None]
        if self.origin == "wrist":
            tsl = tsl - joints[:, :1]
        verts, joints = verts + tsl, joints + tsl
        keypoints = torch.cat([joints, verts[:, self.tip_ids]], dim=1)
        return ManoOutput(vertices=verts, joints=joints, keypoints=keypoints)
