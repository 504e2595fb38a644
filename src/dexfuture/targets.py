"""Reference quantities → the 900-D policy target (DESIGN §5).

The low-level policy consumes a 900-D *target*: per hand 450 numbers that mix reference values (where
the hand, its links and its entity should be), deltas between the reference and the *live* simulator
state, current-state terms (entity→link distances) and constants (the entity's BPS descriptor).
Whoever supplies the reference — a demonstration (``demo``), the DexFuture predictor (``predicted``)
or a planner (``planned``) — supplies only the :class:`Reference` quantities; one
:class:`TargetBuilder` composes the vector, so every target source goes through the same code. Without a
reference (``none``) :meth:`TargetBuilder.build_current` keeps the current-state blocks and zeroes every
block derived from the reference (:data:`~dexfuture.spec.target_layout.CURRENT_STATE_BLOCKS` /
:data:`~dexfuture.spec.target_layout.REFERENCE_BLOCKS`).

Conventions
-----------
- Hand axis of size 2: index 0 = right hand, 1 = left hand. Full target = ``[right 450, left 450]``.
- Each hand has *its* entity: the right hand's is the tool (dataset entity slot 0), the left hand's
  the object (slot 1). In :class:`Reference` / :class:`LiveState` the ``entity_*`` fields are already
  gathered per hand (``(..., 2, 3)``); :meth:`LiveState.from_frames` does the gathering.
- Quaternions are ``xyzw`` (see :mod:`dexfuture.geometry.rotations`).
- Every array has arbitrary leading batch dims ``...`` (e.g. ``(N,)`` envs or ``(N, T)`` windows).
- Quaternion entries of the target (reference quats and Δ quats) are normalised and put in the
  canonical hemisphere ``w ≥ 0``: ``q`` and ``−q`` are the same rotation, and the policy should see one
  input per rotation. ``Δq = q_cur ⊗ q_ref⁻¹`` is therefore the identity ``(0, 0, 0, 1)`` when the live
  orientation equals the reference.
- Computation is float64; :meth:`TargetBuilder.build` returns float32.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass, fields
from typing import TYPE_CHECKING, Any, TypeVar

import numpy as np

from dexfuture.geometry.rotations import quat_conj, quat_mul, quat_normalize, quat_positive_w, quat_slerp
from dexfuture.spec.hands import NUM_JOINTS, NUM_LINKS, NUM_TIPS
from dexfuture.spec.target_layout import (  # noqa: F401  (the target's layout, re-exported with its builder)
    BPS_DIM,
    CURRENT_STATE_BLOCKS,
    HAND_TARGET_DIM,
    HANDS,
    NUM_HANDS,
    REFERENCE_BLOCKS,
    TARGET_DIM,
    TARGET_FIELD_SHAPES,
    TARGET_FIELDS,
    TARGET_LAYOUT_VERSION,
    TARGET_OFFSETS,
    join_target,
    split_target,
    target_slice,
)

if TYPE_CHECKING:
    from dexfuture.spec.hands import Hand


# ---------------------------------------------------------------------------------------------------
# State containers
# ---------------------------------------------------------------------------------------------------

_S = TypeVar("_S", bound="LiveState")

#: Trailing (non-batch) shape of every per-hand state field.
STATE_FIELD_SHAPES: dict[str, tuple[int, ...]] = {
    "wrist_pos": (NUM_HANDS, 3),
    "wrist_quat": (NUM_HANDS, 4),
    "wrist_lin_vel": (NUM_HANDS, 3),
    "wrist_ang_vel": (NUM_HANDS, 3),
    "link_pos": (NUM_HANDS, NUM_LINKS, 3),
    "link_vel": (NUM_HANDS, NUM_LINKS, 3),
    "entity_pos": (NUM_HANDS, 3),
    "entity_quat": (NUM_HANDS, 4),
    "entity_lin_vel": (NUM_HANDS, 3),
    "entity_ang_vel": (NUM_HANDS, 3),
    "tip_entity_dist": (NUM_HANDS, NUM_TIPS),
    "joint_pos": (NUM_HANDS, NUM_JOINTS),
}
#: Fields whose last axis is an ``xyzw`` quaternion (slerped, not lerped).
QUAT_FIELDS = ("wrist_quat", "entity_quat")
#: Dataset frame fields indexed by entity slot ``(..., E, d)`` rather than by hand.
ENTITY_FIELDS = ("entity_pos", "entity_quat", "entity_lin_vel", "entity_ang_vel")


@dataclass(frozen=True, eq=False)
class LiveState:
    """Current simulator state of both hands and of each hand's entity.

    Shapes (``...`` = any batch dims, the same for every field; hand axis = (right, left)):

    - ``wrist_pos (..., 2, 3)`` m, ``wrist_quat (..., 2, 4)`` xyzw, ``wrist_lin_vel (..., 2, 3)`` m/s,
      ``wrist_ang_vel (..., 2, 3)`` rad/s — all world frame.
    - ``link_pos (..., 2, 28, 3)`` m, ``link_vel (..., 2, 28, 3)`` m/s; link 0 is the wrist.
    - ``entity_pos (..., 2, 3)``, ``entity_quat (..., 2, 4)``, ``entity_lin_vel (..., 2, 3)``,
      ``entity_ang_vel (..., 2, 3)``: the hand's entity (hand 0 → tool, hand 1 → object).
    """

    wrist_pos: np.ndarray
    wrist_quat: np.ndarray
    wrist_lin_vel: np.ndarray
    wrist_ang_vel: np.ndarray
    link_pos: np.ndarray
    link_vel: np.ndarray
    entity_pos: np.ndarray
    entity_quat: np.ndarray
    entity_lin_vel: np.ndarray
    entity_ang_vel: np.ndarray

    def __post_init__(self) -> None:
        batch: tuple[int, ...] | None = None
        for name in self.fields():
            arr = np.asarray(getattr(self, name))
            if not np.issubdtype(arr.dtype, np.floating):
                arr = arr.astype(np.float64)
            trail = STATE_FIELD_SHAPES[name]
            if arr.ndim < len(trail) or arr.shape[arr.ndim - len(trail) :] != trail:
                raise ValueError(
                    f"{type(self).__name__}.{name}: expected shape (..., {', '.join(map(str, trail))}), got {arr.shape}"
                )
            b = arr.shape[: arr.ndim - len(trail)]
            if batch is None:
                batch = b
            elif b != batch:
                raise ValueError(f"{type(self).__name__}.{name}: batch shape {b} != {batch} of other fields")
            object.__setattr__(self, name, arr)

    # -- introspection ------------------------------------------------------------------------------

    @classmethod
    def fields(cls) -> tuple[str, ...]:
        """Field names in declaration order."""
        names = cls.__dict__.get("_field_names")
        if names is None:  # computed once per class (this runs several times per env step)
            names = tuple(f.name for f in fields(cls))
            type.__setattr__(cls, "_field_names", names)
        return names

    @classmethod
    def trusted(cls: type[_S], **arrays: np.ndarray) -> _S:
        """Build from float arrays the caller guarantees have the field shapes, without the per-field checks
        of the constructor (the env's batched readers build several per step); the field names are checked."""
        if arrays.keys() != set(cls.fields()):
            raise TypeError(f"{cls.__name__}.trusted: fields {sorted(arrays)} != {sorted(cls.fields())}")
        obj = object.__new__(cls)
        for name, arr in arrays.items():
            object.__setattr__(obj, name, arr)
        return obj

    @classmethod
    def field_shapes(cls) -> dict[str, tuple[int, ...]]:
        """Trailing (per-sample) shape of each field."""
        return {name: STATE_FIELD_SHAPES[name] for name in cls.fields()}

    @property
    def batch_shape(self) -> tuple[int, ...]:
        arr = self.wrist_pos
        return arr.shape[:-2]

    # -- conversion ---------------------------------------------------------------------------------

    def to_dict(self) -> dict[str, np.ndarray]:
        """Flat ``{field: array}`` (arrays are not copied)."""
        return {name: getattr(self, name) for name in self.fields()}

    @classmethod
    def from_dict(cls: type[_S], data: Mapping[str, Any]) -> _S:
        """Build from a flat dict with (at least) the field names as keys; extra keys are ignored."""
        missing = [name for name in cls.fields() if name not in data]
        if missing:
            raise KeyError(f"{cls.__name__}.from_dict: missing fields {missing}")
        return cls(**{name: data[name] for name in cls.fields()})

    @classmethod
    def from_frames(cls: type[_S], frames: Mapping[str, Any], entity_of_hand: Sequence[int] = (0, 1)) -> _S:
        """Build from dataset frame fields (DESIGN §4 / ``dexfuture.data.schema``).

        Hand fields are taken as they are (``(..., 2, ...)``). Entity fields are stored per entity slot,
        ``entity_pos (..., E, 3)`` etc. (slot 0 = tool, 1 = object); the hand's entity is gathered from
        the slot axis: hand ``h`` gets slot ``entity_of_hand[h]``.
        """
        if len(entity_of_hand) != NUM_HANDS:
            raise ValueError(f"entity_of_hand must name one slot per hand, got {entity_of_hand}")
        slots = np.asarray(entity_of_hand, dtype=np.intp)
        data = {}
        for name in cls.fields():
            if name not in frames:
                raise KeyError(f"{cls.__name__}.from_frames: frame field {name!r} missing")
            arr = np.asarray(frames[name])
            if name in ENTITY_FIELDS:
                arr = np.take(arr, slots, axis=-2)
            data[name] = arr
        return cls(**data)

    # -- batch manipulation -------------------------------------------------------------------------

    def index(self: _S, idx: Any) -> _S:
        """Index / slice the leading batch dims of every field (``idx`` must not touch trailing dims)."""
        if idx is Ellipsis or (isinstance(idx, tuple) and any(i is Ellipsis for i in idx)):
            raise IndexError("Ellipsis is ambiguous here: index the batch dims explicitly")
        return type(self)(**{name: getattr(self, name)[idx] for name in self.fields()})

    __getitem__ = index

    @classmethod
    def stack(cls: type[_S], items: Sequence[_S], axis: int = 0) -> _S:
        """Stack along a new batch axis ``axis`` (0 ≤ axis ≤ batch ndim)."""
        if not items:
            raise ValueError("stack needs at least one item")
        nb = len(items[0].batch_shape)
        if not 0 <= axis <= nb:
            raise ValueError(f"stack axis must be in [0, {nb}] (batch dims only), got {axis}")
        return cls(**{n: np.stack([getattr(it, n) for it in items], axis=axis) for n in cls.fields()})

    def map(self: _S, fn) -> _S:
        """Apply ``fn(array) -> array`` to every field (e.g. ``lambda a: a.astype(np.float32)``)."""
        return type(self)(**{name: fn(getattr(self, name)) for name in self.fields()})


@dataclass(frozen=True, eq=False)
class Reference(LiveState):
    """Reference quantities a target is composed from (what a demo provides and the predictor predicts).

    Everything :class:`LiveState` has (so a reference can also stand in as a live state, e.g. to get
    zero deltas), plus ``tip_entity_dist (..., 2, 5)`` m: distance of each fingertip (thumb, index,
    middle, ring, pinky) to the surface of its hand's entity, and ``joint_pos (..., 2, 22)`` rad: the
    finger joint angles of that state (not part of the 900-D target; the low-level controller uses them
    as the base of its residual finger action). In the target only links 1..27 of ``link_pos`` /
    ``link_vel`` are used (link 0 is the wrist, carried by the wrist fields).
    """

    tip_entity_dist: np.ndarray
    joint_pos: np.ndarray


# ---------------------------------------------------------------------------------------------------
# Builder
# ---------------------------------------------------------------------------------------------------


def _canonical_quat(q: np.ndarray) -> np.ndarray:
    return quat_positive_w(quat_normalize(q))


def _delta_quat(q_cur: np.ndarray, q_ref: np.ndarray) -> np.ndarray:
    """``q_cur ⊗ q_ref⁻¹`` (normalised, w ≥ 0): the rotation that takes the reference to the current."""
    return _canonical_quat(quat_mul(quat_normalize(q_cur), quat_conj(quat_normalize(q_ref))))


class TargetBuilder:
    """Composes the 900-D target from (reference, live state, entity BPS); DESIGN §5.

    The hands are needed only to check that their link layout matches the target layout (28 links,
    link 0 = wrist); all link-indexed blocks follow each hand's ``link_names`` order.
    """

    def __init__(self, hand_right: Hand, hand_left: Hand) -> None:
        for side, hand in zip(HANDS, (hand_right, hand_left), strict=True):
            if hand.side != side:
                raise ValueError(f"TargetBuilder: expected a {side} hand, got {hand.name}/{hand.side}")
            if hand.num_links != NUM_LINKS:
                raise ValueError(
                    f"TargetBuilder: the 900-D layout needs {NUM_LINKS} links per hand, "
                    f"{hand.name}/{hand.side} has {hand.num_links}"
                )
        self.hands = (hand_right, hand_left)

    def build_blocks(self, reference: Reference, live: LiveState, entity_bps: np.ndarray) -> dict[str, np.ndarray]:
        """The target's named blocks, float64, ``{name: (..., 2, *TARGET_FIELD_SHAPES[name])}``.

        ``...`` is the broadcast of the reference's, the live state's and ``entity_bps``'s batch shapes.
        """
        f8 = np.float64
        r = {k: np.asarray(getattr(reference, k), dtype=f8) for k in Reference.fields()}
        c = {k: np.asarray(getattr(live, k), dtype=f8) for k in LiveState.fields()}
        current = self._current_state_blocks(live, entity_bps)
        # the wrist and entity quaternions in one pass (hand axis [wrist r, wrist l, entity r, entity l])
        r_quat = np.concatenate([r["wrist_quat"], r["entity_quat"]], axis=-2)
        ref_quat = _canonical_quat(r_quat)
        delta_quat = _delta_quat(np.concatenate([c["wrist_quat"], c["entity_quat"]], axis=-2), r_quat)
        blocks = {
            "delta_wrist_pos": r["wrist_pos"] - c["wrist_pos"],
            "wrist_lin_vel": r["wrist_lin_vel"],
            "delta_wrist_lin_vel": r["wrist_lin_vel"] - c["wrist_lin_vel"],
            "wrist_quat": ref_quat[..., :2, :],
            "delta_wrist_quat": delta_quat[..., :2, :],
            "wrist_ang_vel": r["wrist_ang_vel"],
            "delta_wrist_ang_vel": r["wrist_ang_vel"] - c["wrist_ang_vel"],
            "delta_link_pos": r["link_pos"][..., 1:, :] - c["link_pos"][..., 1:, :],
            "link_vel": r["link_vel"][..., 1:, :],
            "delta_link_vel": r["link_vel"][..., 1:, :] - c["link_vel"][..., 1:, :],
            "delta_entity_pos": r["entity_pos"] - c["entity_pos"],
            "entity_lin_vel": r["entity_lin_vel"],
            "delta_entity_lin_vel": r["entity_lin_vel"] - c["entity_lin_vel"],
            "entity_quat": ref_quat[..., 2:, :],
            "delta_entity_quat": delta_quat[..., 2:, :],
            "entity_ang_vel": r["entity_ang_vel"],
            "delta_entity_ang_vel": r["entity_ang_vel"] - c["entity_ang_vel"],
            "tip_entity_dist": r["tip_entity_dist"],
            **current,
        }
        return {name: blocks[name] for name, _ in TARGET_FIELDS}

    @staticmethod
    def _current_state_blocks(live: LiveState, entity_bps: np.ndarray) -> dict[str, np.ndarray]:
        """The :data:`CURRENT_STATE_BLOCKS`, float64: the same numbers with or without a reference."""
        bps = np.asarray(entity_bps, dtype=np.float64)
        if bps.shape[-2:] != (NUM_HANDS, BPS_DIM):
            raise ValueError(f"entity_bps must have shape (..., {NUM_HANDS}, {BPS_DIM}), got {bps.shape}")
        entity_pos = np.asarray(live.entity_pos, dtype=np.float64)
        link_pos = np.asarray(live.link_pos, dtype=np.float64)
        d = entity_pos[..., None, :] - link_pos  # the float operations of np.linalg.norm(d, axis=-1)
        entity_link_dist = np.sqrt(d[..., 0] * d[..., 0] + d[..., 1] * d[..., 1] + d[..., 2] * d[..., 2])
        return {"entity_link_dist": entity_link_dist, "entity_bps": bps}

    def build_current_blocks(self, live: LiveState, entity_bps: np.ndarray) -> dict[str, np.ndarray]:
        """The blocks of the target without a reference, float64: the :data:`CURRENT_STATE_BLOCKS` as
        :meth:`build_blocks` computes them, every :data:`REFERENCE_BLOCKS` entry 0 — not the live values
        (a "reference" equal to the live state would label the present as the future) and not the
        identity quaternion (Δq = identity says "on the reference"). ``{name: (..., 2, *shape)}`` with
        ``...`` the broadcast of the live state's and ``entity_bps``'s batch shapes."""
        current = self._current_state_blocks(live, entity_bps)
        batch = np.broadcast_shapes(current["entity_link_dist"].shape[:-2], current["entity_bps"].shape[:-2])
        zeros = {name: np.zeros(batch + (NUM_HANDS, *TARGET_FIELD_SHAPES[name])) for name in REFERENCE_BLOCKS}
        blocks = {**zeros, **{name: np.broadcast_to(v, batch + v.shape[-2:]) for name, v in current.items()}}
        return {name: blocks[name] for name, _ in TARGET_FIELDS}

    def build_current(self, live: LiveState, entity_bps: np.ndarray) -> np.ndarray:
        """Target ``(..., 900)`` float32 without a reference (the "no target" row): the current state only;
        see :meth:`build_current_blocks`."""
        return join_target(self.build_current_blocks(live, entity_bps), dtype=np.float32)

    def build(self, reference: Reference, live: LiveState, entity_bps: np.ndarray) -> np.ndarray:
        """Target ``(..., 900)`` float32 = ``[right 450, left 450]``, blocks in :data:`TARGET_FIELDS` order.

        Args:
            reference: reference quantities, batch ``...``.
            live: current simulator state, batch broadcastable with the reference's.
            entity_bps: ``(..., 2, 128)`` BPS of each hand's entity (right → tool, left → object);
                usually ``(2, 128)``, broadcast over the batch.
        """
        return join_target(self.build_blocks(reference, live, entity_bps), dtype=np.float32)


# ---------------------------------------------------------------------------------------------------
# Receding-horizon interpolation (DESIGN §9)
# ---------------------------------------------------------------------------------------------------


def interpolate_references(
    refs_at_horizons: Reference, horizons: Sequence[float] | np.ndarray, delta: float | np.ndarray
) -> Reference:
    """Reference at step ``delta`` from references predicted at sparse horizons.

    Args:
        refs_at_horizons: :class:`Reference` with leading axis ``M`` (one per horizon), batch ``(M, ...)``.
        horizons: ``(M,)`` strictly increasing horizon steps, e.g. ``(0, 2, ..., 16)``.
        delta: step offset since the prediction, a scalar or an array broadcastable to the batch ``...``
            (per-env offsets). Clamped to ``[horizons[0], horizons[-1]]``.

    Returns:
        :class:`Reference` with batch ``...`` (the ``M`` axis removed): linear interpolation between
        the neighbouring horizons ``h_a ≤ δ ≤ h_b`` with ``η = (δ − h_a) / (h_b − h_a)`` for vector
        fields, slerp (shortest arc, normalised) for the quaternion fields.
    """
    h = np.asarray(horizons, dtype=np.float64)
    m = refs_at_horizons.batch_shape[0] if refs_at_horizons.batch_shape else 0
    if h.ndim != 1 or h.shape[0] != m or m == 0:
        raise ValueError(f"horizons must be (M,), M = leading axis of the references ({m}); got {h.shape}")
    if m > 1 and np.any(np.diff(h) <= 0):
        raise ValueError(f"horizons must be strictly increasing, got {h}")
    batch = refs_at_horizons.batch_shape[1:]
    d = np.broadcast_to(np.clip(np.asarray(delta, dtype=np.float64), h[0], h[-1]), batch)
    if m == 1:
        return refs_at_horizons.index(0)
    b = np.clip(np.searchsorted(h, d, side="right"), 1, m - 1)
    a = b - 1
    eta = (d - h[a]) / (h[b] - h[a])

    out = {}
    for name, arr in refs_at_horizons.to_dict().items():
        arr = np.asarray(arr, dtype=np.float64)
        trail = (1,) * len(STATE_FIELD_SHAPES[name])
        lo = np.take_along_axis(arr, a.reshape((1,) + batch + trail), axis=0)[0]
        hi = np.take_along_axis(arr, b.reshape((1,) + batch + trail), axis=0)[0]
        e = eta.reshape(batch + trail)
        if name in QUAT_FIELDS:
            out[name] = quat_slerp(lo, hi, np.broadcast_to(e[..., 0], lo.shape[:-1]))
        else:
            out[name] = (1.0 - e) * lo + e * hi
    return type(refs_at_horizons)(**out)
