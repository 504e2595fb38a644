"""Named per-hand layouts of the observation groups and of the action (DESIGN §7).

Every flat vector the env hands a policy (``proprio``, ``privileged``) and every action it takes is
``[right hand block, left hand block]``, each block the concatenation of named fields. Code reads a
field by name (:meth:`HandLayout.slice`, :meth:`HandLayout.index`), never by a hard-coded position, and
a checkpoint records :data:`OBS_LAYOUT_VERSION` so a policy trained on another layout refuses to load.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import cached_property

from dexfuture.spec.hands import NUM_JOINTS, NUM_TIPS
from dexfuture.spec.target_layout import NUM_HANDS, TARGET_DIM, TARGET_LAYOUT_VERSION


@dataclass(frozen=True)
class HandLayout:
    """One per-hand block: ``fields`` = ((name, dim), ...) in order; the flat vector holds both hands."""

    name: str
    fields: tuple[tuple[str, int], ...]

    @cached_property
    def offsets(self) -> dict[str, int]:
        out, off = {}, 0
        for field_name, dim in self.fields:
            out[field_name] = off
            off += dim
        return out

    @property
    def hand_dim(self) -> int:
        return sum(d for _, d in self.fields)

    @property
    def dim(self) -> int:
        """Length of the flat two-hand vector."""
        return NUM_HANDS * self.hand_dim

    def index(self, field_name: str) -> slice:
        """Slice of ``field_name`` inside one hand's block (``x.reshape(..., 2, hand_dim)[..., h, s]``)."""
        if field_name not in self.offsets:
            raise KeyError(f"{self.name} layout has no field {field_name!r}; fields: {[n for n, _ in self.fields]}")
        start = self.offsets[field_name]
        return slice(start, start + dict(self.fields)[field_name])

    def slice(self, field_name: str, hand: int) -> slice:
        """Slice of ``field_name`` of ``hand`` (0 right, 1 left) in the flat two-hand vector."""
        if hand not in (0, 1):
            raise ValueError(f"hand must be 0 (right) or 1 (left), got {hand!r}")
        s = self.index(field_name)
        return slice(hand * self.hand_dim + s.start, hand * self.hand_dim + s.stop)


#: Proprioception per hand: what the robot knows about itself.
PROPRIO = HandLayout("proprio", (
    ("joint_pos_unit", NUM_JOINTS),  # finger joint angles mapped to [-1, 1] over each joint's range
    ("joint_vel_scaled", NUM_JOINTS),  # 0.1 × rad/s
    ("wrist_quat", 4),  # world, xyzw
    ("wrist_lin_vel", 3),  # world, m/s
    ("wrist_ang_vel_scaled", 3),  # world, 0.2 × rad/s
    ("wrist_height", 1),  # m above the table top
    ("prev_action", 28),  # the raw action of the previous step (this hand's block of ACTION)
))  # fmt: skip

#: Privileged per hand (the critic's extra view; the tool/object tokens read the mass): the hand's entity.
PRIVILEGED = HandLayout("privileged", (
    ("entity_pos_rel_wrist", 3),  # world axes, m
    ("entity_quat", 4),  # world, xyzw
    ("entity_lin_vel", 3),  # world, m/s
    ("entity_ang_vel_scaled", 3),  # world, 0.2 × rad/s
    ("entity_mass", 1),  # kg (0 when the hand has no entity)
    ("tip_entity_dist", NUM_TIPS),  # m, live fingertip → entity surface, clipped at 0.2
    ("progress", 1),  # reference frame ÷ (episode length − 1)
))  # fmt: skip

#: Action per hand, each entry in [-1, 1]: wrist command (position, rotation vector) then finger joints.
ACTION = HandLayout("action", (
    ("wrist_pos", 3),  # pose mode: m offset / wrist_pos_scale; force mode: N / wrist_force_scale
    ("wrist_rot", 3),  # pose mode: rad rotation vector / wrist_rot_scale; force mode: N·m / wrist_torque_scale
    ("joints", NUM_JOINTS),  # residual, delta or absolute finger joint command (EnvConfig)
))  # fmt: skip

HAND_ACTION_DIM = ACTION.hand_dim
ACTION_DIM = ACTION.dim
PROPRIO_DIM = PROPRIO.dim
PRIVILEGED_DIM = PRIVILEGED.dim
#: Observation groups and their flat sizes, as the env returns them and policies read them.
OBS_DIMS = {"proprio": PROPRIO_DIM, "target": TARGET_DIM, "privileged": PRIVILEGED_DIM}

#: Version of the whole observation/action interface (these layouts and the 900-D target's). Bump it
#: whenever a field moves, changes size, scale or meaning; policies saved with another version refuse to load.
OBS_LAYOUT_VERSION = 1
LAYOUT_VERSIONS = {"observation": OBS_LAYOUT_VERSION, "target": TARGET_LAYOUT_VERSION}

if PROPRIO_DIM != 2 * 83 or PRIVILEGED_DIM != 2 * 20 or ACTION_DIM != 56:
    raise AssertionError(f"layout sizes changed: {PROPRIO_DIM=}, {PRIVILEGED_DIM=}, {ACTION_DIM=}")
