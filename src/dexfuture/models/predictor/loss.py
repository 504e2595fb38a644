"""The predictor's training objective (paper appendix "Predictor Training Objective").

``L = λ_z L_z + λ_state L_state + λ_target L_target``:

- ``L_z``: latent consistency, Smooth-L1 between the predicted tokens at horizon 0 and the observed
  current tokens (the latter detached: they are the anchor, not a second prediction); only when 0 is in
  the horizon schedule.
- ``L_state``: future hand-link and scene (tool, object) positions x, projections u and velocities v,
  links and scene weighted separately.
- ``L_target``: component-wise over the reference quantities the 900-D target is built from (wrist,
  links, entity pose and velocity, fingertip distances) plus the finger joint angles the low-level action
  is based on. The target's remaining entries are deltas of these to the live state, current-state terms
  or constants, so supervising the reference supervises every target entry a predictor can influence.
  Quaternions are normalised and sign-aligned before the difference (q and −q are one rotation).

Every difference is divided by that quantity's per-horizon change scale (``heads.scale_*``) and goes
through Smooth-L1 (β = 1), so terms in metres, pixels and radians are comparable. Horizons whose future
frame lies past the demo's end (``future_mask`` False) are left out.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F

from dexfuture.geometry.rotations_torch import quat_align_sign, quat_normalize
from dexfuture.models.predictor.config import PredictorConfig
from dexfuture.models.predictor.heads import PredictionHeads

#: target component → (prediction key, scale name); wrist pos/vel are link 0's
TARGET_COMPONENTS = {
    "wrist_pos": ("link_pos", "link_pos"),
    "wrist_quat": ("wrist_quat", "wrist_rot"),
    "wrist_lin_vel": ("link_vel", "link_vel"),
    "wrist_ang_vel": ("wrist_ang_vel", "wrist_ang_vel"),
    "link_pos": ("link_pos", "link_pos"),
    "link_vel": ("link_vel", "link_vel"),
    "entity_pos": ("entity_pos", "entity_pos"),
    "entity_quat": ("entity_quat", "entity_rot"),
    "entity_lin_vel": ("entity_lin_vel", "entity_lin_vel"),
    "entity_ang_vel": ("entity_ang_vel", "entity_ang_vel"),
    "tip_entity_dist": ("tip_entity_dist", "tip_entity_dist"),
    "joint_pos": ("joint_pos", "joint_pos"),
}
#: state terms: (prediction key, scale name, group, x/u/v)
STATE_TERMS = (
    ("link_pos", "link_pos", "link", "x"),
    ("link_uv", "link_uv", "link", "u"),
    ("link_vel", "link_vel", "link", "v"),
    ("entity_pos", "entity_pos", "scene", "x"),
    ("entity_uv", "entity_uv", "scene", "u"),
    ("entity_lin_vel", "entity_lin_vel", "scene", "v"),
)


def quat_difference(pred: torch.Tensor, true: torch.Tensor) -> torch.Tensor:
    """pred − true after normalising both and moving ``true`` into ``pred``'s hemisphere; (..., 4).
    Each component is about half the angle between them (rad) for small errors."""
    p = quat_normalize(pred)
    return p - quat_align_sign(quat_normalize(true), p)


def _masked_smooth_l1(diff: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
    """Mean Smooth-L1 of ``diff`` (B, M, ...) over the valid (B, M) entries and every trailing element."""
    per = F.smooth_l1_loss(diff, torch.zeros_like(diff), reduction="none", beta=1.0)
    per = per.reshape(per.shape[0], per.shape[1], -1).mean(dim=-1)
    w = mask.to(per.dtype)
    # divided by every (B, M) entry, not the valid ones: a mean over equal slices of a batch is then the
    # mean over the batch (torchrun ranks average their gradients)
    return (per * w).sum() / w.numel()


def predictor_loss(
    out: dict, targets: dict[str, torch.Tensor], heads: PredictionHeads, config: PredictorConfig
) -> tuple[torch.Tensor, dict[str, float]]:
    """``out``: :meth:`FuturePredictor.forward`'s dict; ``targets``: :func:`~.batch.model_targets` over the
    whole horizon schedule (when ``out`` holds a subset of the horizons, ``out["horizon_ids"]``, the targets
    are taken at those). Returns the scalar loss and its terms (floats, for logging)."""
    pred = out["pred"]
    ids = out.get("horizon_ids")
    m_all = targets["future_mask"].shape[1]
    if ids is not None and len(ids) != m_all:
        targets = {k: v.index_select(1, ids) for k, v in targets.items()}
    else:
        ids = None
    mask = targets["future_mask"]
    m = mask.shape[1]
    logs: dict[str, float] = {}

    def scaled(name: str, diff: torch.Tensor) -> torch.Tensor:
        return diff / heads.scale(name, ids).reshape((1, m) + (1,) * (diff.dim() - 2))

    total = torch.zeros((), dtype=torch.float32, device=mask.device)
    # latent consistency
    chosen = list(config.horizons) if ids is None else [config.horizons[int(i)] for i in ids]
    if 0 in chosen and config.loss_latent > 0:
        j = chosen.index(0)
        l_z = F.smooth_l1_loss(out["z_hat"][:, j].float(), out["tokens"][:, -1].detach().float())
        total = total + config.loss_latent * l_z
        logs["loss/latent"] = float(l_z.detach())
    # future states
    weights = {"link": config.state_link, "scene": config.state_scene}
    kinds = {"x": config.state_x, "u": config.state_u, "v": config.state_v}
    l_state = torch.zeros_like(total)
    for key, scale, group, kind in STATE_TERMS:
        term = _masked_smooth_l1(scaled(scale, pred[key] - targets[key]), mask)
        l_state = l_state + weights[group] * kinds[kind] * term
        logs[f"state/{group}_{kind}"] = float(term.detach())
    total = total + config.loss_state * l_state
    # target components
    l_target = torch.zeros_like(total)
    for comp, weight in config.target_weights.items():
        key, scale = TARGET_COMPONENTS[comp]
        p = pred[key]
        if comp in ("wrist_pos", "wrist_lin_vel"):
            p = p[..., 0, :]
        if comp.endswith("_quat"):
            diff = 2.0 * quat_difference(p, targets[comp])  # ≈ the rotation error in rad
        else:
            diff = p - targets[comp]
        term = _masked_smooth_l1(scaled(scale, diff), mask)
        l_target = l_target + weight * term
        logs[f"target/{comp}"] = float(term.detach())
    total = total + config.loss_target * l_target
    logs["loss/state"] = float(l_state.detach())
    logs["loss/target"] = float(l_target.detach())
    logs["loss/total"] = float(total.detach())
    return total, logs
