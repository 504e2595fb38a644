"""The policy's observation groups for N envs, assembled by name (:mod:`dexfuture.spec.layout`).

``proprio (N, 2·83)``, ``privileged (N, 2·20)`` and ``target (N, 900)`` float32, every field computed
for the whole batch at once; NaN/inf never leave (they become 0). Without a reference (the ``none``
source) the target holds the current state only (:meth:`~dexfuture.targets.TargetBuilder.build_current`:
entity→link distances and BPS, every reference-derived entry 0), so the "no target" row observes all the
oracle does except the future reference.
"""

from __future__ import annotations

import numpy as np

from dexfuture.sim.scene import TABLE_TOP_Z
from dexfuture.spec.layout import PRIVILEGED, PROPRIO, HandLayout
from dexfuture.targets import LiveState, Reference, TargetBuilder


def _assemble(layout: HandLayout, fields: dict[str, np.ndarray]) -> np.ndarray:
    """``{field: (N, 2, dim)}`` → ``(N, 2 · hand_dim)`` float32 in the layout's order (every field required),
    each field cast into its slice of the output."""
    missing = [name for name, _ in layout.fields if name not in fields]
    if missing:
        raise KeyError(f"{layout.name} observation: fields {missing} not computed")
    n = len(next(iter(fields.values())))
    out = np.empty((n, 2, layout.hand_dim), np.float32)
    for name, dim in layout.fields:
        off = layout.offsets[name]
        out[:, :, off : off + dim] = fields[name]
    return out.reshape(n, -1)


class ObservationBuilder:
    """Builds the named observation groups from the batch's live state and the target reference."""

    def __init__(self, builder: TargetBuilder, joint_lower: np.ndarray, joint_upper: np.ndarray):
        self.builder = builder
        self.lo, self.hi = joint_lower, joint_upper  # (2, 22) rad

    def build(
        self,
        *,
        live: LiveState,
        joint_pos: np.ndarray,
        joint_vel: np.ndarray,
        prev_action: np.ndarray,
        entity_mass: np.ndarray,
        tip_entity_dist: np.ndarray,
        progress: np.ndarray,
        reference: Reference | None,
        entity_bps: np.ndarray,
    ) -> dict[str, np.ndarray]:
        """All arrays batch ``(N,)``: joints ``(N, 2, 22)``, ``prev_action (N, 56)``, ``entity_mass (N, 2)`` kg,
        ``tip_entity_dist (N, 2, 5)`` m, ``progress (N,)``, ``entity_bps (N, 2, 128)``; ``reference`` None →
        the current-state target (:data:`~dexfuture.spec.target_layout.NO_REFERENCE_TARGET`)."""
        n = len(progress)
        proprio = _assemble(PROPRIO, {
            "joint_pos_unit": 2 * (joint_pos - self.lo) / (self.hi - self.lo) - 1,
            "joint_vel_scaled": 0.1 * joint_vel,
            "wrist_quat": live.wrist_quat,
            "wrist_lin_vel": live.wrist_lin_vel,
            "wrist_ang_vel_scaled": 0.2 * live.wrist_ang_vel,
            "wrist_height": live.wrist_pos[..., 2:3] - TABLE_TOP_Z,
            "prev_action": prev_action.reshape(n, 2, -1),
        })  # fmt: skip
        privileged = _assemble(PRIVILEGED, {
            "entity_pos_rel_wrist": live.entity_pos - live.wrist_pos,
            "entity_quat": live.entity_quat,
            "entity_lin_vel": live.entity_lin_vel,
            "entity_ang_vel_scaled": 0.2 * live.entity_ang_vel,
            "entity_mass": np.asarray(entity_mass, np.float64)[..., None],
            "tip_entity_dist": tip_entity_dist,
            "progress": np.broadcast_to(np.asarray(progress, np.float64)[:, None, None], (n, 2, 1)),
        })  # fmt: skip
        if reference is None:
            target = self.builder.build_current(live, entity_bps)
        else:
            target = self.builder.build(reference, live, entity_bps)
        obs = {"proprio": proprio, "target": target, "privileged": privileged}  # fresh float32 arrays: cleaned in place
        return {k: np.nan_to_num(v.astype(np.float32, copy=False), copy=False, nan=0.0, posinf=0.0, neginf=0.0)
                for k, v in obs.items()}  # fmt: skip
