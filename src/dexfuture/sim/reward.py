"""Tracking reward as named terms (DESIGN §6; paper appendix, PPO reward).

Per hand, ``w · exp(−k · err)`` for the wrist position and rotation, each fingertip, the mean error of
the level-1 and level-2 link groups, the hand's entity position and rotation, and the velocity terms
(mean absolute error); plus low-power bonuses ``w · exp(−k · power)`` for fingers and wrist. The two
hands' terms are summed. With the policy's action, the paper's energy regulariser ``−β_E ‖a‖²`` is a term
too (``action_l2``; on a residual action it is also what keeps the fingers from squeezing far past the
reference's grasp). Two optional shaping terms aim at what success asks beyond tracking (issue 12):
``contact_kept`` pays, per fingertip the reference has touching its entity, for the simulated tip being
no further from that entity than the reference's (the missing-contact rule, made dense), and ``task_event``
pays at the demo's task frames for the task's own condition holding in the simulation (the completion
criterion, per step). Every term is returned separately so it can be logged.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, field

import numpy as np

from dexfuture.metrics import CONTACT_REF_M
from dexfuture.targets import LiveState, Reference

TIP_TERMS = ("thumb", "index", "middle", "ring", "pinky")  # order of errors["tip_err"][..., :]


@dataclass(frozen=True)
class RewardConfig:
    """(weight, rate k) of each exponential term."""

    wrist_pos: tuple[float, float] = (0.1, 40.0)
    wrist_rot: tuple[float, float] = (0.6, 1.0)
    tips: dict[str, tuple[float, float]] = field(
        default_factory=lambda: {
            "thumb": (0.9, 100.0), "index": (0.8, 90.0), "middle": (0.75, 80.0), "pinky": (0.6, 60.0),
            "ring": (0.6, 60.0),
        }
    )  # fmt: skip
    level1: tuple[float, float] = (0.5, 50.0)
    level2: tuple[float, float] = (0.3, 40.0)
    entity_pos: tuple[float, float] = (5.0, 80.0)
    entity_rot: tuple[float, float] = (1.0, 3.0)
    wrist_vel: tuple[float, float] = (0.1, 1.0)
    wrist_ang_vel: tuple[float, float] = (0.05, 1.0)
    link_vel: tuple[float, float] = (0.1, 1.0)
    entity_vel: tuple[float, float] = (0.1, 1.0)
    entity_ang_vel: tuple[float, float] = (0.1, 1.0)
    finger_power: tuple[float, float] = (0.5, 10.0)
    wrist_power: tuple[float, float] = (0.5, 2.0)
    action_l2: float = 0.1  # β_E of −β_E ‖a‖² over the whole (56,) action in [-1, 1] (trained policies: ‖a‖² ≈ 0.55)
    # pace: w · clip(advance of the judged frame, 0, 1) per step. Under time-aligned judging every other term
    # compares the live state with the demo at the pointer's frame, so a hand that stalls scores like one
    # that keeps the demo's pace; this term pays for the pace (0 = off, as every shipped policy trained)
    pace: float = 0.0
    # contact_kept: (weight per hand, rate per m). Per hand, −w · Σ over the tips the reference has touching its
    # entity (tip→surface ≤ CONTACT_REF_M) of (1 − exp(−k · max(0, sim − ref distance))) / 5: zero while every
    # demanded contact is held, −w when all five are lost far (0 = off, as every shipped policy trained)
    contact_kept: tuple[float, float] = (0.0, 150.0)
    # task_event: w per step at which the demo's frame is a task frame (its completion condition holds within
    # the rule's tolerance) and the simulated tool and object meet the condition too (0 = off)
    task_event: float = 0.0

    @property
    def max_per_step(self) -> float:
        """Reward of perfect tracking at zero power (both hands)."""
        singles = [
            self.wrist_pos, self.wrist_rot, self.level1, self.level2, self.entity_pos, self.entity_rot,
            self.wrist_vel, self.wrist_ang_vel, self.link_vel, self.entity_vel, self.entity_ang_vel,
            self.finger_power, self.wrist_power,
        ]  # fmt: skip
        return 2.0 * (sum(w for w, _ in singles) + sum(w for w, _ in self.tips.values()))


def reward_terms(
    config: RewardConfig,
    reference: Reference | LiveState,
    live: LiveState,
    errors: Mapping[str, np.ndarray],
    finger_power: np.ndarray,
    wrist_power: np.ndarray,
    action: np.ndarray | None = None,
    judged_advance: np.ndarray | None = None,
    tip_entity_dist: tuple[np.ndarray, np.ndarray] | None = None,
    task_event: np.ndarray | None = None,
) -> dict[str, np.ndarray]:
    """Named reward terms, each ``(N,)``. ``errors`` from :func:`dexfuture.metrics.tracking_errors`;
    ``finger_power`` / ``wrist_power`` ``(N, 2)`` in W (|τ·q̇| summed over a hand's joints / wrist);
    ``action`` ``(N, A)`` the policy's action as the env applies it (clipped to [-1, 1]), for the
    ``action_l2`` term (left out without it); ``judged_advance`` ``(N,)`` the frames the judged reference
    frame advanced this step, for the ``pace`` term (left out without it or at weight 0);
    ``tip_entity_dist`` the reference's and the simulation's fingertip→entity-surface distances ``(N, 2, 5)``
    in m, for ``contact_kept``; ``task_event`` ``(N,)`` bool, the demo frame is a task frame and the
    simulation meets its condition, for ``task_event`` (each left out without its input or at weight 0)."""

    def mae(name: str) -> np.ndarray:
        d = np.abs(np.asarray(getattr(reference, name)) - np.asarray(getattr(live, name)))
        return d.reshape(d.shape[:2] + (-1,)).mean(-1)  # (N, 2)

    errs = {
        "wrist_pos": errors["wrist_pos_err"], "wrist_rot": errors["wrist_rot_err"], "level1": errors["level1_err"],
        "level2": errors["level2_err"], "entity_pos": errors["entity_pos_err"], "entity_rot": errors["entity_rot_err"],
        "wrist_vel": mae("wrist_lin_vel"), "wrist_ang_vel": mae("wrist_ang_vel"), "link_vel": mae("link_vel"),
        "entity_vel": mae("entity_lin_vel"), "entity_ang_vel": mae("entity_ang_vel"), "finger_power": finger_power,
        "wrist_power": wrist_power,
    }  # fmt: skip
    cfgs = [getattr(config, name) for name in errs]
    for k, finger in enumerate(TIP_TERMS):
        errs[f"tip_{finger}"] = errors["tip_err"][..., k]
        cfgs.append(config.tips[finger])
    # every term w·exp(−k·e) summed over the hand axis, all terms in one array pass (elementwise: the same
    # numbers as term by term)
    w, k = (np.array(v, dtype=np.float64).reshape(-1, *(1,) * np.ndim(errs["wrist_pos"])) for v in zip(*cfgs))
    values = (w * np.exp(-k * np.stack([np.asarray(e, dtype=np.float64) for e in errs.values()]))).sum(axis=-1)
    terms = dict(zip(errs, values))
    if action is not None:
        a = np.asarray(action, dtype=np.float64)
        terms["action_l2"] = -config.action_l2 * (a * a).sum(axis=-1)
    if judged_advance is not None and config.pace:
        terms["pace"] = config.pace * np.clip(np.asarray(judged_advance, dtype=np.float64), 0.0, 1.0)
    w_contact, k_contact = config.contact_kept
    if tip_entity_dist is not None and w_contact:
        terms["contact_kept"] = -w_contact * contact_lost_share(*tip_entity_dist, k_contact).sum(axis=-1)
    if task_event is not None and config.task_event:
        terms["task_event"] = config.task_event * np.asarray(task_event, dtype=np.float64)
    return terms


def contact_lost_share(ref_tip_dist: np.ndarray, sim_tip_dist: np.ndarray, rate: float) -> np.ndarray:
    """``(..., 2)`` per hand: the mean over its 5 tips of ``1 − exp(−rate · excess)``, where ``excess`` is how
    much further (m) the simulated tip is from its entity than the reference's, counted only where the
    reference touches (tip→surface ≤ ``CONTACT_REF_M``, the missing-contact rule's test); 0 = all held."""
    ref = np.asarray(ref_tip_dist, dtype=np.float64)
    excess = np.maximum(np.asarray(sim_tip_dist, dtype=np.float64) - ref, 0.0)
    lost = np.where(ref <= CONTACT_REF_M, 1.0 - np.exp(-rate * excess), 0.0)
    return lost.mean(axis=-1)
