"""Action-conditioned world model over the structured hand–tool–object state (the DexWM-style baseline).

DexWM predicts the next latent state from the current one and the action with CDiT blocks: the action
conditions every block through adaptive layer norm. Here the state is structured (:mod:`.state`: 2 hand,
56 link and 2 entity tokens, 60 in all) instead of image latents: each token type has its own input
projection, every token a learned identity embedding, and ``num_layers`` AdaLN-Zero blocks (self-attention
+ FFN, scale/shift/gate from the action embedding; the gates start at zero) update them. Each token's
output is the change of its features over one control step, in units of that feature's step-change
spread (``delta_std``); the output projections start at zero, so an untrained model predicts "nothing
moves" — the copy-last-state baseline. Rolled out autoregressively for planning (:meth:`WorldModel.rollout`).
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, fields

import torch
import torch.nn.functional as F
from torch import nn

from dexfuture.models.world_model.state import (
    NUM_TOKENS,
    STATE_DIM,
    TOKEN_GROUPS,
    TOKEN_INVERSE,
    normalise_quaternions,
)  # fmt: skip

ACTION_DIM = 56


@dataclass(frozen=True)
class WorldModelConfig:
    hidden_dim: int = 128
    num_layers: int = 3
    num_heads: int = 4
    ff_ratio: float = 4.0
    action_dim: int = ACTION_DIM

    def __post_init__(self) -> None:
        if self.hidden_dim % self.num_heads:
            raise ValueError(f"WorldModelConfig: hidden_dim {self.hidden_dim} not divisible by num_heads "
                             f"{self.num_heads}")
        if self.num_layers < 1 or self.action_dim < 1:
            raise ValueError("WorldModelConfig: num_layers and action_dim must be ≥ 1")

    def to_dict(self) -> dict:
        return asdict(self)

    @classmethod
    def from_dict(cls, data: dict) -> WorldModelConfig:
        unknown = sorted(set(data) - {f.name for f in fields(cls)})
        if unknown:
            raise ValueError(f"WorldModelConfig: unknown fields {unknown}")
        return cls(**data)


class ActionBlock(nn.Module):
    """AdaLN-Zero transformer block: x + g₁·Attn(LN(x)(1 + s₁) + b₁); x + g₂·FF(LN(x)(1 + s₂) + b₂), with
    (b, s, g) from the action condition; zero gates at initialisation make it the identity."""

    def __init__(self, dim: int, heads: int, ff_ratio: float):
        super().__init__()
        self.heads = heads
        self.norm_sa = nn.LayerNorm(dim, elementwise_affine=False)
        self.norm_ff = nn.LayerNorm(dim, elementwise_affine=False)
        self.qkv = nn.Linear(dim, 3 * dim)
        self.out = nn.Linear(dim, dim)
        hidden = int(dim * ff_ratio)
        self.ff = nn.Sequential(nn.Linear(dim, hidden), nn.GELU(), nn.Linear(hidden, dim))
        self.modulation = nn.Sequential(nn.SiLU(), nn.Linear(dim, 6 * dim))
        nn.init.zeros_(self.modulation[-1].weight)
        nn.init.zeros_(self.modulation[-1].bias)

    def forward(self, x: torch.Tensor, cond: torch.Tensor) -> torch.Tensor:
        """x (B, N, D), cond (B, D) → (B, N, D)."""
        b, n, d = x.shape
        sh_sa, sc_sa, g_sa, sh_ff, sc_ff, g_ff = self.modulation(cond)[:, None, :].chunk(6, dim=-1)
        h = self.norm_sa(x) * (1 + sc_sa) + sh_sa
        q, k, v = self.qkv(h).reshape(b, n, 3, self.heads, d // self.heads).permute(2, 0, 3, 1, 4)
        att = F.scaled_dot_product_attention(q, k, v).transpose(1, 2).reshape(b, n, d)
        x = x + g_sa * self.out(att)
        return x + g_ff * self.ff(self.norm_ff(x) * (1 + sc_ff) + sh_ff)


class WorldModel(nn.Module):
    """``WorldModel(config)``; ``forward(state (B, 476), action (B, 56)) → next state (B, 476)`` in physical units.

    The normalisation (``state_mean``, ``state_std``, ``delta_std``, each (476,)) is part of the weights:
    :meth:`set_normalisation` before training, saved and loaded with the checkpoint."""

    def __init__(self, config: WorldModelConfig = WorldModelConfig()):
        super().__init__()
        self.config = c = config
        d = c.hidden_dim
        self.register_buffer("state_mean", torch.zeros(STATE_DIM))
        self.register_buffer("state_std", torch.ones(STATE_DIM))
        self.register_buffer("delta_std", torch.ones(STATE_DIM))
        for kind, idx in TOKEN_GROUPS.items():
            self.register_buffer(f"index_{kind}", torch.as_tensor(idx), persistent=False)
        self.register_buffer("token_inverse", torch.as_tensor(TOKEN_INVERSE), persistent=False)
        # the hand tokens also read their hand's action (28): the finger targets act joint by joint, more than a
        # block-wide modulation passes on
        extra = {"hand": c.action_dim // 2}
        self.inputs = nn.ModuleDict({k: nn.Linear(idx.shape[1] + extra.get(k, 0), d)
                                     for k, idx in TOKEN_GROUPS.items()})  # fmt: skip
        self.outputs = nn.ModuleDict({k: nn.Linear(d, idx.shape[1]) for k, idx in TOKEN_GROUPS.items()})
        self.token_id = nn.Parameter(torch.randn(NUM_TOKENS, d) * 0.02)
        self.action_in = nn.Sequential(nn.Linear(c.action_dim, d), nn.SiLU(), nn.Linear(d, d))
        self.blocks = nn.ModuleList([ActionBlock(d, c.num_heads, c.ff_ratio) for _ in range(c.num_layers)])
        self.norm_out = nn.LayerNorm(d)
        for head in self.outputs.values():  # start as "nothing moves"
            nn.init.zeros_(head.weight)
            nn.init.zeros_(head.bias)

    def set_normalisation(self, state_mean: torch.Tensor, state_std: torch.Tensor, delta_std: torch.Tensor) -> None:
        for name, value in (("state_mean", state_mean), ("state_std", state_std), ("delta_std", delta_std)):
            value = torch.as_tensor(value, dtype=torch.float32)
            if value.shape != (STATE_DIM,):
                raise ValueError(f"WorldModel.set_normalisation: {name} must be ({STATE_DIM},), "
                                 f"got {tuple(value.shape)}")
            getattr(self, name).copy_(value.clamp_min(1e-6) if name != "state_mean" else value)

    def delta(self, state: torch.Tensor, action: torch.Tensor) -> torch.Tensor:
        """The predicted one-step change, normalised by ``delta_std``: ``(B, 476)``."""
        b = state.shape[0]
        z = (state - self.state_mean) / self.state_std
        tokens = {k: z[:, getattr(self, f"index_{k}")] for k in TOKEN_GROUPS}
        tokens["hand"] = torch.cat([tokens["hand"], action.reshape(b, 2, -1)], dim=-1)
        x = torch.cat([self.inputs[k](tokens[k]) for k in TOKEN_GROUPS], dim=1) + self.token_id
        cond = self.action_in(action)
        for block in self.blocks:
            x = block(x, cond)
        x = self.norm_out(x)
        out, start = [], 0
        for k, idx in TOKEN_GROUPS.items():
            out.append(self.outputs[k](x[:, start : start + len(idx)]).reshape(b, -1))
            start += len(idx)
        return torch.cat(out, dim=1)[:, self.token_inverse]

    def forward(self, state: torch.Tensor, action: torch.Tensor) -> torch.Tensor:
        return normalise_quaternions(state + self.delta(state, action) * self.delta_std)

    def rollout(self, state: torch.Tensor, actions: torch.Tensor) -> torch.Tensor:
        """Autoregressive: ``state (B, 476)``, ``actions (B, T, 56)`` → predicted states ``(B, T, 476)`` after
        each action."""
        out = []
        for t in range(actions.shape[1]):
            state = self(state, actions[:, t])
            out.append(state)
        return torch.stack(out, dim=1)


