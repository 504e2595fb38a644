"""Field registry of the dexfuture on-disk dataset format (schema version 1).

One format serves procedural demos, OakInk2 conversions and policy rollouts, so the
set of fields, their per-frame shapes, dtypes and units is declared once here and
both :class:`~dexfuture.data.io.DatasetWriter` and
:class:`~dexfuture.data.io.DemoDataset` validate against it.

Shapes are per frame (``per="frame"``; stored as ``(num_frames, *shape)``) or per
episode (``per="episode"``; stored as ``(num_episodes, *shape)``). A shape entry is an
``int`` or one of the symbols resolved from ``info.json``:

- ``E``: entity slots (index 0 = the right hand's tool, 1 = the left hand's object)
- ``A``: anchor points per entity
- ``H``, ``W``: egocentric image height and width in pixels

Hand index 0 is the right hand, 1 the left. Quaternions are ``xyzw``. Positions and
velocities are in the MuJoCo world frame unless the doc says otherwise.
"""

from __future__ import annotations

from collections.abc import Iterable, Mapping
from dataclasses import dataclass, replace

import numpy as np

SCHEMA_VERSION = 1
FORMAT_NAME = "dexfuture-dataset"
SPLITS = ("train", "heldout")
NUM_HANDS = 2
NUM_LINKS = 28
NUM_JOINTS = 22
NUM_FINGERTIPS = 5
BPS_SIZE = 128
ENTITY_TYPES = {"tool": 0, "object": 1}

Dim = int | str


@dataclass(frozen=True)
class FieldSpec:
    """Declaration of one stored array.

    ``shape`` excludes the leading frame/episode axis and may contain the symbols
    ``E``, ``A``, ``H``, ``W`` (see module doc). ``kind="image"`` marks large fields
    that are chunked finely and read on demand instead of cached.
    """

    name: str
    shape: tuple[Dim, ...]
    dtype: str
    unit: str
    doc: str
    per: str = "frame"
    required: bool = True
    kind: str = "array"

    def __post_init__(self) -> None:
        if self.per not in ("frame", "episode"):
            raise ValueError(f"field {self.name}: per must be 'frame' or 'episode', got {self.per!r}")
        if self.kind not in ("array", "image"):
            raise ValueError(f"field {self.name}: kind must be 'array' or 'image', got {self.kind!r}")
        object.__setattr__(self, "shape", tuple(self.shape))
        object.__setattr__(self, "dtype", np.dtype(self.dtype).name)

    @property
    def is_float(self) -> bool:
        return np.issubdtype(np.dtype(self.dtype), np.floating)

    def to_json(self, dims: Mapping[str, int]) -> dict:
        """The ``info.json`` entry, with the shape resolved to integers."""
        return {
            "shape": list(resolve_shape(self, dims)),
            "dtype": self.dtype,
            "unit": self.unit,
            "doc": self.doc,
            "per": self.per,
            "kind": self.kind,
        }

    @classmethod
    def from_json(cls, name: str, entry: Mapping) -> FieldSpec:
        """Inverse of :meth:`to_json` (``required`` is not stored; it is a schema property)."""
        known = FRAME_FIELDS.get(name) or EPISODE_FIELDS.get(name)
        return cls(
            name=name,
            shape=tuple(int(d) for d in entry["shape"]),
            dtype=str(entry["dtype"]),
            unit=str(entry.get("unit", "")),
            doc=str(entry.get("doc", "")),
            per=str(entry.get("per", "frame")),
            required=known.required if known is not None else False,
            kind=str(entry.get("kind", "array")),
        )


def resolve_shape(spec: FieldSpec, dims: Mapping[str, int]) -> tuple[int, ...]:
    """Replace the symbols in ``spec.shape`` by their sizes from ``dims``.

    Raises ValueError naming the field if a symbol is undefined (e.g. ``H`` when the
    dataset has no images).
    """
    out = []
    for d in spec.shape:
        if isinstance(d, str):
            if dims.get(d) is None:
                raise ValueError(f"field {spec.name}: shape symbol {d!r} is not defined")
            out.append(int(dims[d]))
        else:
            out.append(int(d))
    return tuple(out)


def _registry(specs: Iterable[FieldSpec]) -> dict[str, FieldSpec]:
    return {s.name: s for s in specs}


_F = "float32"
FRAME_FIELDS: dict[str, FieldSpec] = _registry(
    [
        FieldSpec("wrist_pos", (2, 3), _F, "m", "wrist position, world frame; [0]=right, [1]=left hand"),
        FieldSpec("wrist_quat", (2, 4), _F, "xyzw", "wrist orientation quaternion (x,y,z,w), world frame"),
        FieldSpec("wrist_lin_vel", (2, 3), _F, "m/s", "wrist linear velocity, world frame"),
        FieldSpec("wrist_ang_vel", (2, 3), _F, "rad/s", "wrist angular velocity, world frame"),
        FieldSpec("joint_pos", (2, 22), _F, "rad", "hinge joint angles of the 22 MANO DoF per hand"),
        FieldSpec("joint_vel", (2, 22), _F, "rad/s", "hinge joint velocities"),
        FieldSpec("link_pos", (2, 28, 3), _F, "m", "link origins, world frame; link 0 = wrist/palm"),
        FieldSpec("link_vel", (2, 28, 3), _F, "m/s", "link linear velocities, world frame"),
        FieldSpec("link_uv", (2, 28, 2), _F, "px", "link projections in the ego image (u right, v down)"),
        FieldSpec("entity_pos", ("E", 3), _F, "m", "entity origin, world frame; slot 0 = tool, 1 = object"),
        FieldSpec("entity_quat", ("E", 4), _F, "xyzw", "entity orientation (x,y,z,w), world frame"),
        FieldSpec("entity_lin_vel", ("E", 3), _F, "m/s", "entity linear velocity, world frame"),
        FieldSpec("entity_ang_vel", ("E", 3), _F, "rad/s", "entity angular velocity, world frame"),
        FieldSpec("entity_uv", ("E", 2), _F, "px", "projection of the entity centre in the egocentric image"),
        FieldSpec("anchor_pos", ("E", "A", 3), _F, "m", "entity anchor points, world frame"),
        FieldSpec("anchor_uv", ("E", "A", 2), _F, "px", "anchor projections in the egocentric image"),
        FieldSpec(
            "tip_entity_dist",
            (2, 5),
            _F,
            "m",
            "fingertip distance to the surface of its hand's entity (right->tool, left->object)",
        ),
        FieldSpec("cam_intrinsics", (3, 3), _F, "px", "pinhole intrinsics K of the egocentric camera"),
        FieldSpec("cam_extrinsics", (4, 4), _F, "m", "world->camera transform, OpenCV convention"),
        FieldSpec("rgb", ("H", "W", 3), "uint8", "rgb", "egocentric RGB image", required=False, kind="image"),
        FieldSpec("task_index", (), "int32", "", "index into info.json task_names"),
        FieldSpec("frame_index", (), "int32", "", "frame index within the episode"),
        FieldSpec("timestamp", (), _F, "s", "time since episode start"),
    ]
)

EPISODE_FIELDS: dict[str, FieldSpec] = _registry(
    [
        FieldSpec("entity_valid", ("E",), "bool", "", "slot holds a real entity", per="episode"),
        FieldSpec("entity_type", ("E",), "int8", "", "0 = tool, 1 = object", per="episode"),
        FieldSpec("entity_bps", ("E", 128), _F, "m", "basis-point-set shape descriptor", per="episode"),
        FieldSpec("entity_anchors_local", ("E", "A", 3), _F, "m", "anchors, entity frame", per="episode"),
        FieldSpec("entity_mass", ("E",), _F, "kg", "entity mass", per="episode"),
    ]
)

#: Frame fields the writer fills in itself when the caller leaves them out.
DERIVED_FRAME_FIELDS = ("task_index", "frame_index", "timestamp")


def schema_fields(*, has_images: bool, extra: Iterable[FieldSpec] = ()) -> dict[str, FieldSpec]:
    """All fields a dataset declares: the schema's (rgb only with images) plus ``extra``.

    Extra fields are never required and must not reuse a schema name.
    """
    out = {**FRAME_FIELDS, **EPISODE_FIELDS}
    if not has_images:
        out.pop("rgb")
    else:
        out["rgb"] = replace(out["rgb"], required=True)
    for spec in extra:
        if spec.name in FRAME_FIELDS or spec.name in EPISODE_FIELDS or spec.name in out:
            raise ValueError(f"extra field {spec.name!r} collides with an existing field")
        out[spec.name] = replace(spec, required=False)
    return out
