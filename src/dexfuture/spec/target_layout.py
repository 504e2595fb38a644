"""The 900-D policy target's layout (DESIGN §5): per-hand blocks, their offsets and shapes, named slices.

Per hand 450 numbers in the order of :data:`TARGET_FIELDS`; the full target is ``[right 450, left 450]``.
Only the layout lives here (no NumPy state, no MuJoCo): :mod:`dexfuture.targets` composes the values, and
policies slice their inputs by name with :func:`target_slice`. :data:`CURRENT_STATE_BLOCKS` and
:data:`REFERENCE_BLOCKS` say which blocks describe the present and which the future reference. Bump
:data:`TARGET_LAYOUT_VERSION` when a block moves, changes size or changes meaning: checkpoints record it
and refuse another one.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

import numpy as np

from dexfuture.spec.hands import NUM_LINKS, NUM_TIPS

TARGET_LAYOUT_VERSION = 1
NUM_HANDS = 2
BPS_DIM = 128  # entity shape descriptor: distances from a fixed 128-point sphere grid (DESIGN §3)
HANDS = ("right", "left")
# ---------------------------------------------------------------------------------------------------
# Target layout
# ---------------------------------------------------------------------------------------------------

_NL = NUM_LINKS - 1  # non-wrist links in the Δ-link blocks

#: Per-hand target blocks in DESIGN §5 order: (name, dim).
TARGET_FIELDS: tuple[tuple[str, int], ...] = (
    ("delta_wrist_pos", 3),  # ref − cur
    ("wrist_lin_vel", 3),  # ref
    ("delta_wrist_lin_vel", 3),  # ref − cur
    ("wrist_quat", 4),  # ref, xyzw, w ≥ 0
    ("delta_wrist_quat", 4),  # cur ⊗ ref⁻¹, w ≥ 0
    ("wrist_ang_vel", 3),  # ref
    ("delta_wrist_ang_vel", 3),  # ref − cur
    ("delta_link_pos", _NL * 3),  # links 1..27, ref − cur
    ("link_vel", _NL * 3),  # links 1..27, ref
    ("delta_link_vel", _NL * 3),  # links 1..27, ref − cur
    ("delta_entity_pos", 3),  # ref − cur
    ("entity_lin_vel", 3),  # ref
    ("delta_entity_lin_vel", 3),  # ref − cur
    ("entity_quat", 4),  # ref, xyzw, w ≥ 0
    ("delta_entity_quat", 4),  # cur ⊗ ref⁻¹, w ≥ 0
    ("entity_ang_vel", 3),  # ref
    ("delta_entity_ang_vel", 3),  # ref − cur
    ("entity_link_dist", NUM_LINKS),  # current state: ‖entity_pos − link_pos‖, links 0..27
    ("tip_entity_dist", NUM_TIPS),  # ref
    ("entity_bps", BPS_DIM),  # constant
)
#: Per-sample shape of each block as :func:`split_target` returns it (after the hand axis).
TARGET_FIELD_SHAPES: dict[str, tuple[int, ...]] = {
    name: ((_NL, 3) if name in ("delta_link_pos", "link_vel", "delta_link_vel") else (dim,))
    for name, dim in TARGET_FIELDS
}
HAND_TARGET_DIM = 450
TARGET_DIM = NUM_HANDS * HAND_TARGET_DIM

TARGET_OFFSETS: dict[str, int] = {}
_off = 0
for _name, _dim in TARGET_FIELDS:
    TARGET_OFFSETS[_name] = _off
    _off += _dim
    if int(np.prod(TARGET_FIELD_SHAPES[_name])) != _dim:
        raise AssertionError(f"target field {_name}: shape {TARGET_FIELD_SHAPES[_name]} != dim {_dim}")
if _off != HAND_TARGET_DIM:
    raise AssertionError(f"per-hand target dims sum to {_off}, DESIGN §5 says {HAND_TARGET_DIM}")
del _off, _name, _dim

#: Blocks that describe the present: entity→link distances of the live state and the entity's shape
#: descriptor (a constant of the scene). Everything else is derived from the future reference.
CURRENT_STATE_BLOCKS: tuple[str, ...] = ("entity_link_dist", "entity_bps")
#: Blocks derived from the future reference: its values (positions, velocities, orientations, fingertip
#: distances) and their deltas to the live state. Without a reference (the "no target" row) all are 0.
REFERENCE_BLOCKS: tuple[str, ...] = (
    "delta_wrist_pos", "wrist_lin_vel", "delta_wrist_lin_vel", "wrist_quat", "delta_wrist_quat", "wrist_ang_vel",
    "delta_wrist_ang_vel", "delta_link_pos", "link_vel", "delta_link_vel", "delta_entity_pos", "entity_lin_vel",
    "delta_entity_lin_vel", "entity_quat", "delta_entity_quat", "entity_ang_vel", "delta_entity_ang_vel",
    "tip_entity_dist",
)  # fmt: skip
if sorted(CURRENT_STATE_BLOCKS + REFERENCE_BLOCKS) != sorted(TARGET_OFFSETS):
    raise AssertionError("CURRENT_STATE_BLOCKS and REFERENCE_BLOCKS must partition the target blocks")

#: What the target holds when a source gives no reference, as policy checkpoints record it
#: (``tracking.json``): "current_state" = the :data:`CURRENT_STATE_BLOCKS`, every :data:`REFERENCE_BLOCKS`
#: entry 0. Checkpoints from before it was recorded saw "zeros": the whole 900-D target 0.
NO_REFERENCE_TARGET = "current_state"
NO_REFERENCE_TARGETS = ("current_state", "zeros")


def _hand_index(hand: int | str) -> int:
    if isinstance(hand, str):
        if hand not in HANDS:
            raise ValueError(f"hand must be one of {HANDS} or 0/1, got {hand!r}")
        return HANDS.index(hand)
    if hand not in (0, 1):
        raise ValueError(f"hand must be 0 (right) or 1 (left), got {hand!r}")
    return int(hand)


def target_slice(name: str, hand: int | str = 0) -> slice:
    """Slice of block ``name`` of ``hand`` (0/'right' or 1/'left') in the full 900-D vector."""
    if name not in TARGET_OFFSETS:
        raise KeyError(f"unknown target field {name!r}; known: {[n for n, _ in TARGET_FIELDS]}")
    start = _hand_index(hand) * HAND_TARGET_DIM + TARGET_OFFSETS[name]
    return slice(start, start + dict(TARGET_FIELDS)[name])


def split_target(target: np.ndarray) -> dict[str, np.ndarray]:
    """Named blocks of ``target (..., 900)``: ``{name: (..., 2, *TARGET_FIELD_SHAPES[name])}``.

    E.g. ``delta_link_pos (..., 2, 27, 3)``, ``entity_bps (..., 2, 128)``. Views into ``target`` where
    numpy can make them.
    """
    target = np.asarray(target)
    if target.shape[-1:] != (TARGET_DIM,):
        raise ValueError(f"target must have shape (..., {TARGET_DIM}), got {target.shape}")
    per_hand = target.reshape(target.shape[:-1] + (NUM_HANDS, HAND_TARGET_DIM))
    out = {}
    for name, dim in TARGET_FIELDS:
        off = TARGET_OFFSETS[name]
        out[name] = per_hand[..., off : off + dim].reshape(per_hand.shape[:-1] + TARGET_FIELD_SHAPES[name])
    return out


def join_target(blocks: Mapping[str, np.ndarray], dtype: Any = np.float32) -> np.ndarray:
    """Inverse of :func:`split_target`: ``{name: (..., 2, *shape)}`` → ``(..., 900)``."""
    missing = [n for n, _ in TARGET_FIELDS if n not in blocks]
    if missing:
        raise KeyError(f"join_target: missing blocks {missing}")
    leading = {np.shape(blocks[n])[: np.ndim(blocks[n]) - 1 - len(TARGET_FIELD_SHAPES[n])] for n in TARGET_OFFSETS}
    batch = leading.pop() if len(leading) == 1 else np.broadcast_shapes(*leading)
    out = np.empty(batch + (NUM_HANDS, HAND_TARGET_DIM), dtype=dtype)
    for name, dim in TARGET_FIELDS:  # each block written (broadcast, cast) into its slice of the output
        arr = np.asarray(blocks[name], dtype=np.float64)
        expect = (NUM_HANDS, *TARGET_FIELD_SHAPES[name])
        if arr.shape[arr.ndim - len(expect) :] != expect:
            raise ValueError(f"block {name}: expected shape (..., {expect}), got {arr.shape}")
        off = TARGET_OFFSETS[name]
        out[..., off : off + dim] = arr.reshape(arr.shape[: arr.ndim - len(expect)] + (NUM_HANDS, dim))
    return out.reshape(batch + (TARGET_DIM,))
