"""The OakInk2 directory layout: sequence tokens, where each file of a sequence lives, and task ids.

A sequence token is ``scene_0X__A00Y++seq__<20 hex>__<date-time>`` (the sequence key with ``/`` written
``++``). Under the dataset root::

    anno_preview/<token>.pkl                          per-frame annotation (MANO, objects, cameras)
    program/program_info/<token>.json                 primitives, keyed by "(lh interval, rh interval)"
    program/{desc_info,pdg,initial_condition_info}/<token>.json, program/task_target.json
    object_{raw,preview,repair}/align_ds/<obj_id>/    exactly one .obj or .ply
    object_{raw,preview,repair}/obj_desc.json         obj_id -> {"obj_name": ...}
    data/<token>/<camera serial>/<frame id:06d>.png   colour frames (~30 fps)

A task id ``083f7@0`` is the first 5 hex characters of the sequence hash and the index of a primitive
in its ``program_info`` file's key order. :func:`resolve_task_id` turns one into a :class:`TaskRef`,
failing with one line for an unknown id, an ambiguous prefix or a missing file.
"""

from __future__ import annotations

import re
from dataclasses import dataclass
from pathlib import Path

from dexfuture.data.errors import DatasetError

TOKEN_RE = re.compile(r"^scene_\d+__[A-Za-z]\d+\+\+seq__(?P<hash>[0-9a-f]{20})__(?P<stamp>[0-9][0-9_-]*)$")
TASK_ID_RE = re.compile(r"^(?P<prefix>[0-9a-f]{5})@(?P<index>\d+)$")
HASH_PREFIX_LEN = 5
OBJECT_DIRS = ("object_preview", "object_repair", "object_raw")  # searched in this order
MESH_SUFFIXES = (".obj", ".ply")


class OakInk2Error(DatasetError):
    """An OakInk2 file or id is not what the converter expects (one line naming it)."""


def parse_token(token: str) -> str:
    """The 20-hex sequence hash of a token; OakInk2Error if ``token`` is not one."""
    m = TOKEN_RE.match(token)
    if m is None:
        raise OakInk2Error(f"{token!r}: not an OakInk2 sequence token (expected "
                           "scene_0X__A00Y++seq__<20 hex>__<date-time>)")  # fmt: skip
    return m["hash"]


@dataclass(frozen=True)
class OakInk2Layout:
    """Paths of one OakInk2 root (nothing is read here)."""

    root: Path

    def __post_init__(self) -> None:
        object.__setattr__(self, "root", Path(self.root).absolute())

    def anno_path(self, token: str) -> Path:
        return self.root / "anno_preview" / f"{token}.pkl"

    def program_info_path(self, token: str) -> Path:
        return self.root / "program" / "program_info" / f"{token}.json"

    def program_path(self, kind: str, token: str) -> Path:
        """``program/<kind>/<token>.json`` for kind in desc_info, pdg, initial_condition_info."""
        return self.root / "program" / kind / f"{token}.json"

    @property
    def task_target_path(self) -> Path:
        return self.root / "program" / "task_target.json"

    def color_path(self, token: str, serial: str, frame_id: int) -> Path:
        return self.root / "data" / token / serial / f"{int(frame_id):06d}.png"

    def tokens(self) -> list[str]:
        """Sequence tokens that have an annotation file, sorted."""
        anno = self.root / "anno_preview"
        if not anno.is_dir():
            raise OakInk2Error(f"{anno}: not found (is --root the OakInk2 folder holding anno_preview/?)")
        return sorted(p.stem for p in anno.glob("*.pkl") if TOKEN_RE.match(p.stem))

    def object_mesh_path(self, obj_id: str) -> Path:
        """The one mesh file of ``obj_id`` in the first object folder that has it."""
        tried = []
        for sub in OBJECT_DIRS:
            folder = self.root / sub / "align_ds" / obj_id
            tried.append(str(folder))
            if not folder.is_dir():
                continue
            meshes = sorted(p for p in folder.iterdir() if p.suffix.lower() in MESH_SUFFIXES)
            if len(meshes) != 1:
                raise OakInk2Error(f"{folder}: expected exactly one .obj or .ply mesh, found {len(meshes)}")
            return meshes[0]
        raise OakInk2Error(f"object {obj_id!r}: no mesh folder (tried {', '.join(tried)})")

    def object_desc_paths(self) -> list[Path]:
        return [self.root / sub / "obj_desc.json" for sub in OBJECT_DIRS]


@dataclass(frozen=True)
class TaskRef:
    """One primitive of one sequence: the task id, its token and its position in program_info."""

    task_id: str  # "083f7@0"
    token: str
    primitive_index: int

    @property
    def sequence_hash(self) -> str:
        return parse_token(self.token)

    @property
    def name(self) -> str:
        """Registry name of the converted task (``oakink2_083f7_0``)."""
        return "oakink2_" + self.task_id.replace("@", "_")


def resolve_task_id(layout: OakInk2Layout, task_id: str, tokens: list[str] | None = None) -> TaskRef:
    """``083f7@0`` → :class:`TaskRef`; one-line OakInk2Error for a malformed or unknown id, a prefix that
    matches several sequences, or a sequence without its program_info file. (Whether the primitive index
    exists is checked when program_info is read: :func:`dexfuture.data.oakink2.annotations.read_program_info`.)"""
    m = TASK_ID_RE.match(task_id.strip())
    if m is None:
        raise OakInk2Error(f"task id {task_id!r}: expected <5 hex of the sequence hash>@<primitive index>, "
                           "e.g. 083f7@0")  # fmt: skip
    tokens = layout.tokens() if tokens is None else tokens
    hits = [t for t in tokens if parse_token(t).startswith(m["prefix"])]
    if not hits:
        raise OakInk2Error(f"task id {task_id!r}: no sequence in {layout.root / 'anno_preview'} has a hash "
                           f"starting with {m['prefix']!r} ({len(tokens)} sequences)")  # fmt: skip
    if len(hits) > 1:
        raise OakInk2Error(f"task id {task_id!r}: the prefix {m['prefix']!r} is ambiguous, it matches "
                           f"{', '.join(hits)}")  # fmt: skip
    token = hits[0]
    info = layout.program_info_path(token)
    if not info.is_file():
        raise OakInk2Error(f"{info}: missing (program_info of task {task_id})")
    return TaskRef(task_id=f"{m['prefix']}@{int(m['index'])}", token=token, primitive_index=int(m["index"]))
