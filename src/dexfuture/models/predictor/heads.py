"""Prediction heads D_θ: predicted future tokens Ẑ → physical future states and reference quantities.

Every quantity is predicted as a change from the current frame's value, in units of a per-horizon scale
(the training data's spread of that change at that horizon, stored with the model as buffers ``scale_*``),
so near and far horizons, metres and pixels all enter the loss at comparable size and an untrained head
predicts "no change". Orientations change by a predicted rotation vector, ``q̂ = exp(ω̂) ⊗ q_now``, so
they are unit quaternions by construction.

What each token decodes (``M`` horizons; hand axis (right, left)):

- link tokens (56): ``link_pos`` x (m), ``link_uv`` u (px), ``link_vel`` v (m/s);
- the wrist's link token of each hand additionally: ``wrist_quat`` (xyzw) and ``wrist_ang_vel`` (rad/s);
- per hand, from [wrist token, mean of the hand's link tokens]: ``joint_pos`` (22 rad; the low-level
  controller's action base) and ``tip_entity_dist`` (5, m);
- the tool and object tokens: ``entity_pos``/``entity_uv``/``entity_lin_vel``/``entity_quat``/
  ``entity_ang_vel`` — index 0 is the right hand's entity (the tool), 1 the left hand's (the object).
"""

from __future__ import annotations

import torch
from torch import nn

from dexfuture.geometry.rotations_torch import axis_angle_to_quat, quat_mul, quat_normalize
from dexfuture.models.predictor.config import NUM_HAND_LINKS, NUM_LINK_TOKENS, PredictorConfig

NUM_JOINTS, NUM_TIPS = 22, 5
#: change scales per horizon, one scalar per quantity (``scale_<name>`` buffers of shape (M,))
SCALE_NAMES = (
    "link_pos", "link_uv", "link_vel", "wrist_rot", "wrist_ang_vel", "joint_pos", "tip_entity_dist",
    "entity_pos", "entity_uv", "entity_lin_vel", "entity_rot", "entity_ang_vel",
)  # fmt: skip
#: floors of the scales (the change at h = 0 is 0): m, px, m/s, rad, rad/s, rad, m, ...
SCALE_FLOORS = {
    "link_pos": 1e-3, "link_uv": 0.5, "link_vel": 1e-2, "wrist_rot": 1e-3, "wrist_ang_vel": 1e-2,
    "joint_pos": 1e-3, "tip_entity_dist": 5e-4, "entity_pos": 1e-3, "entity_uv": 0.5, "entity_lin_vel": 1e-2,
    "entity_rot": 1e-3, "entity_ang_vel": 1e-2,
}  # fmt: skip


def _mlp(dim_in: int, dim_out: int, hidden: int) -> nn.Sequential:
    head = nn.Sequential(nn.Linear(dim_in, hidden), nn.GELU(), nn.Linear(hidden, dim_out))
    nn.init.zeros_(head[-1].weight)  # an untrained head predicts "no change"
    nn.init.zeros_(head[-1].bias)
    return head


class PredictionHeads(nn.Module):
    def __init__(self, config: PredictorConfig):
        super().__init__()
        d = config.token_dim
        self.config = config
        m = len(config.horizons)
        for name in SCALE_NAMES:
            self.register_buffer(f"scale_{name}", torch.full((m,), SCALE_FLOORS[name] * 10.0))
        self.link = _mlp(d, 3 + 2 + 3, d)
        self.wrist = _mlp(d, 3 + 3, d)
        self.hand = _mlp(2 * d, NUM_JOINTS + NUM_TIPS, d)
        self.scene = _mlp(d, 3 + 2 + 3 + 3 + 3, d)

    def scale(self, name: str, horizon_ids: torch.Tensor | None = None) -> torch.Tensor:
        """Change scale (M,) of ``name``, or (M',) at the schedule's indices ``horizon_ids``."""
        value = getattr(self, f"scale_{name}")
        return value if horizon_ids is None else value[horizon_ids]

    def set_scales(self, scales: dict[str, torch.Tensor]) -> None:
        """Per-horizon change scales (M,) per quantity; floored at :data:`SCALE_FLOORS`."""
        for name in SCALE_NAMES:
            value = torch.as_tensor(scales[name], dtype=torch.float32).clamp_min(SCALE_FLOORS[name])
            self.scale(name).copy_(value)

    def forward(
        self, z_hat: torch.Tensor, now: dict[str, torch.Tensor], horizon_ids: torch.Tensor | None = None
    ) -> dict[str, torch.Tensor]:
        """z_hat (B, M, 58, d); ``now``: the current frame's state (B, ...) — ``link_pos``, ``link_uv``,
        ``link_vel``, ``wrist_quat``, ``wrist_ang_vel``, ``joint_pos``, ``tip_entity_dist`` per hand and
        ``entity_pos``/``entity_uv``/``entity_lin_vel``/``entity_quat``/``entity_ang_vel`` per hand's
        entity (B, 2, ...); ``horizon_ids`` (M,): the schedule's indices of z_hat's horizons (default all).
        Returns the same names with a horizon axis (B, M, ...), float32."""
        z_hat = z_hat.float()
        b, m = z_hat.shape[:2]

        def s(name: str, extra_dims: int) -> torch.Tensor:  # (M,) → (1, M, 1, ...)
            return self.scale(name, horizon_ids).reshape((1, m) + (1,) * extra_dims)

        out: dict[str, torch.Tensor] = {}
        links = z_hat[:, :, :NUM_LINK_TOKENS].reshape(b, m, 2, NUM_HAND_LINKS, -1)
        dl = self.link(links)  # (B, M, 2, 28, 8)
        out["link_pos"] = now["link_pos"][:, None] + dl[..., 0:3] * s("link_pos", 3)
        out["link_uv"] = now["link_uv"][:, None] + dl[..., 3:5] * s("link_uv", 3)
        out["link_vel"] = now["link_vel"][:, None] + dl[..., 5:8] * s("link_vel", 3)

        wrist = links[:, :, :, 0]  # (B, M, 2, d)
        dw = self.wrist(wrist)
        out["wrist_quat"] = _rotate(now["wrist_quat"], dw[..., 0:3] * s("wrist_rot", 2))
        out["wrist_ang_vel"] = now["wrist_ang_vel"][:, None] + dw[..., 3:6] * s("wrist_ang_vel", 2)

        dh = self.hand(torch.cat([wrist, links.mean(dim=3)], dim=-1))  # (B, M, 2, 27)
        out["joint_pos"] = now["joint_pos"][:, None] + dh[..., :NUM_JOINTS] * s("joint_pos", 2)
        out["tip_entity_dist"] = now["tip_entity_dist"][:, None] + dh[..., NUM_JOINTS:] * s("tip_entity_dist", 2)

        ds = self.scene(z_hat[:, :, NUM_LINK_TOKENS:])  # (B, M, 2, 14): tool, object
        out["entity_pos"] = now["entity_pos"][:, None] + ds[..., 0:3] * s("entity_pos", 2)
        out["entity_uv"] = now["entity_uv"][:, None] + ds[..., 3:5] * s("entity_uv", 2)
        out["entity_lin_vel"] = now["entity_lin_vel"][:, None] + ds[..., 5:8] * s("entity_lin_vel", 2)
        out["entity_quat"] = _rotate(now["entity_quat"], ds[..., 8:11] * s("entity_rot", 2))
        out["entity_ang_vel"] = now["entity_ang_vel"][:, None] + ds[..., 11:14] * s("entity_ang_vel", 2)
        return out


def _rotate(quat_now: torch.Tensor, rotvec: torch.Tensor) -> torch.Tensor:
    """exp(rotvec) ⊗ q_now (world-frame change); quat_now (B, 2, 4), rotvec (B, M, 2, 3) → (B, M, 2, 4)."""
    return quat_normalize(quat_mul(axis_angle_to_quat(rotvec), quat_normalize(quat_now)[:, None]))
