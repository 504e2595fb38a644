"""Reading one OakInk2 sequence: the annotation pickle and its program_info primitives.

``anno_preview/<token>.pkl`` is a plain pickle of nested dicts holding torch tensors; it is read with a
restricted unpickler (:mod:`.safe_pickle`: tensors, numpy arrays and containers only, nothing that runs
code). Mocap frame ids run at 120 Hz; colour frames at about 30 Hz (:data:`COLOR_FPS`). Colour frame ids
are either numbered on the mocap clock (a subset of mocap ids: they span about the same range) or
counted at 30 Hz (frame ``k`` at ``k / 30`` s, i.e. mocap frame ``4k``); :meth:`SequenceAnnotation.color_clock`
tells which from the ranges, and the converter takes the colour frame nearest to each 60 Hz frame.
"""

from __future__ import annotations

import ast
import json
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from dexfuture.data.oakink2.layout import OakInk2Error, OakInk2Layout, TaskRef
from dexfuture.data.oakink2.safe_pickle import RestrictedUnpickler, torch_tensors

MOCAP_FPS = 120
COLOR_FPS = 30
SIDES = ("rh", "lh")  # dataset hand index 0 = right, 1 = left
ANNO_KEYS = ("cam_def", "cam_selection", "frame_id_list", "cam_intr", "cam_extr", "mocap_frame_id_list",
             "obj_list", "obj_transf", "raw_mano")  # fmt: skip
MANO_FIELDS = {"pose_coeffs": (16, 4), "tsl": (3,), "betas": (10,)}  # per hand, after the leading [1]


def _array(value: Any, where: str, shape: tuple[int, ...] | None = None) -> np.ndarray:
    """A torch tensor / array / list as float64 numpy; one-line OakInk2Error on a wrong shape."""
    try:
        arr = value.detach().cpu().numpy() if hasattr(value, "detach") else np.asarray(value)
        arr = np.asarray(arr, dtype=np.float64)
    except (TypeError, ValueError) as e:
        raise OakInk2Error(f"{where}: expected a numeric tensor, got {type(value).__name__} ({e})") from None
    if shape is not None and arr.shape != shape:
        raise OakInk2Error(f"{where}: shape {list(arr.shape)}, expected {list(shape)}")
    if not np.all(np.isfinite(arr)):
        raise OakInk2Error(f"{where}: contains NaN/inf")
    return arr


@dataclass
class SequenceAnnotation:
    """One sequence's annotation. Mocap arrays are in ``mocap_frame_ids`` order (N frames, 120 Hz)."""

    token: str
    path: Path
    mocap_frame_ids: np.ndarray  # (N,) int
    color_frame_ids: np.ndarray  # (F,) int, the camera frames that have intrinsics/extrinsics
    cam_def: dict[str, str]  # camera serial -> name
    cam_selection: list[str]
    cam_intr: Mapping[str, Mapping[int, Any]]  # cam -> colour frame id -> (3, 3)
    cam_extr: Mapping[str, Mapping[int, Any]]  # cam -> colour frame id -> (4, 4) world -> camera
    obj_list: list[str]
    obj_transf: Mapping[str, Mapping[int, Any]]  # obj -> mocap frame id -> (4, 4) object -> world
    mano_pose_quat_wxyz: np.ndarray  # (N, 2, 16, 4): [:, 0] right, [:, 1] left; root first, MANO joint order
    mano_tsl: np.ndarray  # (N, 2, 3) m
    mano_betas: np.ndarray  # (N, 2, 10)

    def object_pose(self, obj_id: str, mocap_ids: np.ndarray) -> np.ndarray:
        """``(T, 4, 4)`` object → world transforms of ``obj_id`` at the given mocap frame ids."""
        if obj_id not in self.obj_transf:
            raise OakInk2Error(f"{self.path}: obj_transf has no object {obj_id!r} (has {sorted(self.obj_transf)})")
        table = self.obj_transf[obj_id]
        out = []
        for fid in mocap_ids:
            if int(fid) not in table:
                raise OakInk2Error(f"{self.path}: obj_transf[{obj_id!r}] has no mocap frame {int(fid)}")
            out.append(_array(table[int(fid)], f"{self.path}: obj_transf[{obj_id!r}][{int(fid)}]", (4, 4)))
        return np.stack(out)

    def camera_key(self, camera: str | None) -> str:
        """The ``cam_intr`` key of ``camera`` (a serial or a cam_def name; None = the egocentric camera if
        cam_def names one, else the first selected camera)."""
        keys = list(self.cam_intr)
        by_name = {name: serial for serial, name in self.cam_def.items()}
        if camera is None:
            ego = [s for s, name in self.cam_def.items() if "ego" in str(name).lower()]
            candidates = ego + list(self.cam_selection) + keys
        else:
            candidates = [camera, by_name.get(camera, camera)]
        for c in candidates:
            if c in self.cam_intr:
                return c
            if c in by_name and by_name[c] in self.cam_intr:
                return by_name[c]
            if c in self.cam_def and self.cam_def[c] in self.cam_intr:
                return self.cam_def[c]
        raise OakInk2Error(f"{self.path}: camera {camera!r} not in cam_intr (cameras: {keys}, cam_def: {self.cam_def})")

    def camera_serial(self, key: str) -> str:
        """The serial (colour-frame folder name) of a ``cam_intr`` key."""
        if key in self.cam_def:
            return key
        for serial, name in self.cam_def.items():
            if name == key:
                return serial
        return key

    def camera(self, key: str, color_ids: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """``(T, 3, 3)`` intrinsics and ``(T, 4, 4)`` world → camera extrinsics at colour frame ids."""
        intr, extr = [], []
        for fid in color_ids:
            fid = int(fid)
            if fid not in self.cam_intr[key] or fid not in self.cam_extr.get(key, {}):
                raise OakInk2Error(f"{self.path}: cam_intr/cam_extr[{key!r}] has no frame {fid}")
            intr.append(_array(self.cam_intr[key][fid], f"{self.path}: cam_intr[{key!r}][{fid}]", (3, 3)))
            extr.append(_array(self.cam_extr[key][fid], f"{self.path}: cam_extr[{key!r}][{fid}]", (4, 4)))
        return np.stack(intr), np.stack(extr)

    def color_clock(self) -> str:
        """``"mocap"`` if colour frame ids are mocap ids (their range covers most of the mocap range), else
        ``"color"`` (ids count colour frames at ``COLOR_FPS``)."""
        if len(self.color_frame_ids) == 0:
            raise OakInk2Error(f"{self.path}: frame_id_list is empty (no camera frames)")
        span = float(self.mocap_frame_ids.max() - self.mocap_frame_ids.min()) or 1.0
        covered = float(self.color_frame_ids.max() - self.color_frame_ids.min()) / span
        return "mocap" if covered > 0.5 * (1 + COLOR_FPS / MOCAP_FPS) else "color"

    def nearest_color_frames(self, mocap_ids: np.ndarray) -> np.ndarray:
        """The colour frame id nearest in time to each mocap frame id (see :meth:`color_clock`)."""
        color = np.sort(self.color_frame_ids)
        scale = 1.0 if self.color_clock() == "mocap" else COLOR_FPS / MOCAP_FPS
        want = np.asarray(mocap_ids, float) * scale
        idx = np.clip(np.searchsorted(color, want), 1, len(color) - 1) if len(color) > 1 else np.zeros(len(want), int)
        if len(color) > 1:
            left = color[idx - 1]
            idx = np.where(np.abs(want - left) <= np.abs(color[idx] - want), idx - 1, idx)
        return color[idx]


def read_annotation(layout: OakInk2Layout, token: str) -> SequenceAnnotation:
    """Load and check ``anno_preview/<token>.pkl``; one-line OakInk2Error for a missing file or a layout this
    reader does not understand (missing keys, wrong shapes)."""
    path = layout.anno_path(token)
    if not path.is_file():
        raise OakInk2Error(f"{path}: missing (annotation of sequence {token})")
    try:
        with open(path, "rb") as f:
            raw = RestrictedUnpickler(f, path=path, what="an OakInk2 annotation holds only tensors, arrays and "
                                      "containers", allowed=torch_tensors()).load()  # fmt: skip
    except OakInk2Error:
        raise
    except Exception as e:  # a truncated or foreign file
        raise OakInk2Error(f"{path}: cannot unpickle ({type(e).__name__}: {e})") from None
    if not isinstance(raw, Mapping):
        raise OakInk2Error(f"{path}: expected a dict, found {type(raw).__name__}")
    missing = [k for k in ANNO_KEYS if k not in raw]
    if missing:
        raise OakInk2Error(f"{path}: not an OakInk2 anno_preview layout, missing key(s) {missing} "
                           f"(has {sorted(map(str, raw))})")  # fmt: skip
    mocap_ids = np.asarray([int(i) for i in raw["mocap_frame_id_list"]], dtype=np.int64)
    if len(mocap_ids) == 0:
        raise OakInk2Error(f"{path}: mocap_frame_id_list is empty")
    mano = raw["raw_mano"]
    pose = np.zeros((len(mocap_ids), 2, 16, 4))
    tsl = np.zeros((len(mocap_ids), 2, 3))
    betas = np.zeros((len(mocap_ids), 2, 10))
    for t, fid in enumerate(mocap_ids):
        if int(fid) not in mano:
            raise OakInk2Error(f"{path}: raw_mano has no entry for mocap frame {int(fid)}")
        entry = mano[int(fid)]
        for h, side in enumerate(SIDES):
            for name, shape in MANO_FIELDS.items():
                key = f"{side}__{name}"
                if key not in entry:
                    raise OakInk2Error(f"{path}: raw_mano[{int(fid)}] has no {key!r} (has {sorted(entry)})")
                value = _array(entry[key], f"{path}: raw_mano[{int(fid)}][{key!r}]", (1, *shape))[0]
                {"pose_coeffs": pose, "tsl": tsl, "betas": betas}[name][t, h] = value
    for cam_field in ("cam_intr", "cam_extr", "obj_transf"):
        if not isinstance(raw[cam_field], Mapping):
            raise OakInk2Error(f"{path}: {cam_field} must be a dict, found {type(raw[cam_field]).__name__}")
    cam_def = raw["cam_def"]
    return SequenceAnnotation(
        token=token, path=path, mocap_frame_ids=mocap_ids,
        color_frame_ids=np.asarray([int(i) for i in raw["frame_id_list"]], dtype=np.int64),
        cam_def={str(k): str(v) for k, v in (cam_def.items() if isinstance(cam_def, Mapping) else [])},
        cam_selection=[str(c) for c in raw["cam_selection"]], cam_intr=raw["cam_intr"], cam_extr=raw["cam_extr"],
        obj_list=[str(o) for o in raw["obj_list"]], obj_transf=raw["obj_transf"],
        mano_pose_quat_wxyz=pose, mano_tsl=tsl, mano_betas=betas,
    )  # fmt: skip


@dataclass(frozen=True)
class Primitive:
    """One entry of program_info: the hands' mocap intervals (None = hand not involved) and its objects."""

    key: str  # the JSON key as written, e.g. "((21, 38), (21, 38))"
    lh_interval: tuple[int, int] | None
    rh_interval: tuple[int, int] | None
    name: str
    obj_list: tuple[str, ...]
    obj_list_lh: tuple[str, ...]
    obj_list_rh: tuple[str, ...]
    interaction_mode: str

    @property
    def mocap_span(self) -> tuple[int, int]:
        """``[start, end)`` mocap ids covering every involved hand's interval."""
        spans = [s for s in (self.lh_interval, self.rh_interval) if s is not None]
        return min(s[0] for s in spans), max(s[1] for s in spans)


def _interval(value: Any, where: str) -> tuple[int, int] | None:
    if value is None:
        return None
    if (isinstance(value, tuple | list) and len(value) == 2 and all(isinstance(v, int) for v in value)
            and value[0] < value[1]):  # fmt: skip
        return int(value[0]), int(value[1])
    raise OakInk2Error(f"{where}: interval {value!r} is not (start, end) mocap ids with start < end, or None")


def read_program_info(layout: OakInk2Layout, token: str) -> list[Primitive]:
    """The primitives of a sequence in the file's key order (the order task ids index)."""
    path = layout.program_info_path(token)
    if not path.is_file():
        raise OakInk2Error(f"{path}: missing (program_info of sequence {token})")
    try:
        raw = json.loads(path.read_text())
    except (OSError, ValueError) as e:
        raise OakInk2Error(f"{path}: not valid JSON ({e})") from None
    if not isinstance(raw, dict):
        raise OakInk2Error(f"{path}: expected a JSON object keyed by interval pairs")
    out = []
    for key, value in raw.items():
        where = f"{path}: key {key!r}"
        try:
            pair = ast.literal_eval(key)
        except (ValueError, SyntaxError):
            raise OakInk2Error(f'{where}: not an interval pair such as "((21, 38), (21, 38))"') from None
        if not (isinstance(pair, tuple) and len(pair) == 2) or pair == (None, None):
            raise OakInk2Error(f"{where}: expected (lh interval | None, rh interval | None), not both None")
        if not isinstance(value, dict) or "primitive" not in value:
            raise OakInk2Error(f"{where}: value must be an object with a 'primitive' entry")
        lists = {}
        for name in ("obj_list", "obj_list_lh", "obj_list_rh"):
            items = value.get(name) or []
            if not isinstance(items, list) or not all(isinstance(o, str) for o in items):
                raise OakInk2Error(f"{where}: {name} must be a list of object ids")
            lists[name] = tuple(items)
        out.append(Primitive(
            key=key, lh_interval=_interval(pair[0], where), rh_interval=_interval(pair[1], where),
            name=str(value["primitive"]), interaction_mode=str(value.get("interaction_mode", "")), **lists,
        ))  # fmt: skip
    return out


def primitive_of(layout: OakInk2Layout, ref: TaskRef) -> Primitive:
    """The primitive a task id names; one line if its index is past the end of program_info."""
    prims = read_program_info(layout, ref.token)
    if not 0 <= ref.primitive_index < len(prims):
        raise OakInk2Error(f"task id {ref.task_id!r}: {layout.program_info_path(ref.token)} has "
                           f"{len(prims)} primitive(s) (indices 0..{len(prims) - 1})")  # fmt: skip
    return prims[ref.primitive_index]


def _optional_json(path: Path):
    if not path.is_file():
        return None
    try:
        return json.loads(path.read_text())
    except (OSError, ValueError) as e:
        raise OakInk2Error(f"{path}: not valid JSON ({e})") from None


def read_program_extras(layout: OakInk2Layout, token: str, primitive_key: str) -> dict:
    """What the other program files say about one primitive (each file optional): its description
    (``desc_info``), initial condition (``initial_condition_info``), the sequence's task target
    (``task_target.json``, keyed by the sequence key ``<scene>/<seq>``) and whether a ``pdg`` exists."""
    out: dict[str, Any] = {}
    for kind, field in (("desc_info", "description"), ("initial_condition_info", "initial_condition")):
        raw = _optional_json(layout.program_path(kind, token))
        if raw is not None and not isinstance(raw, dict):
            raise OakInk2Error(f"{layout.program_path(kind, token)}: expected an object keyed by interval pairs")
        entry = (raw or {}).get(primitive_key)
        if isinstance(entry, dict) and kind == "desc_info":
            entry = entry.get("seg_desc", "")
        if entry not in (None, "", {}):
            out[field] = entry
    target = _optional_json(layout.task_target_path)
    if isinstance(target, dict):
        value = target.get(token.replace("++", "/"), target.get(token))
        if value is not None:
            out["task_target"] = value
    out["has_pdg"] = layout.program_path("pdg", token).is_file()
    return out


def object_names(layout: OakInk2Layout) -> dict[str, str]:
    """obj_id → object name from every ``obj_desc.json`` present (first folder wins)."""
    names: dict[str, str] = {}
    for path in reversed(layout.object_desc_paths()):
        if not path.is_file():
            continue
        try:
            raw = json.loads(path.read_text())
        except (OSError, ValueError) as e:
            raise OakInk2Error(f"{path}: not valid JSON ({e})") from None
        if not isinstance(raw, dict):
            raise OakInk2Error(f"{path}: expected an object keyed by obj_id")
        for oid, item in raw.items():
            names[str(oid)] = str(item.get("obj_name", oid)) if isinstance(item, dict) else str(item)
    return names
