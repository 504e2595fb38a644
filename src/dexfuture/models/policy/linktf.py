"""Target-conditioned per-link transformer policy (PhysGraph-style tokens, DESIGN §7).

61 tokens: 1 policy token; per hand a hand token (proprioception + privileged), a "current" token
(wrist and entity target terms, entity→link distances, reference tip distances) and 27 link tokens
(Δ position, reference velocity, Δ velocity of each non-wrist link); a tool and an object token
(BPS + mass). Pre-norm transformer encoder (d 64, 4 layers, 8 heads, FF 512); the policy token's
output gives the Gaussian mean. The critic (``PolicyConfig.critic``) is either its own MLP over the whole
observation (``"mlp"``, the default) or a value head on the policy token's output and the privileged
features (``"token"``, DESIGN §7, sharing the trunk).
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn

from dexfuture.models.layers.blocks import PreNormBlock
from dexfuture.models.layers.mlp import elu_mlp
from dexfuture.models.policy.base import ActorCritic, PolicyConfig, register_arch
from dexfuture.spec.layout import PRIVILEGED, PRIVILEGED_DIM, PROPRIO_DIM
from dexfuture.spec.target_layout import target_slice

CURRENT_BLOCKS = (
    "delta_wrist_pos", "wrist_lin_vel", "delta_wrist_lin_vel", "wrist_quat", "delta_wrist_quat", "wrist_ang_vel",
    "delta_wrist_ang_vel", "delta_entity_pos", "entity_lin_vel", "delta_entity_lin_vel", "entity_quat",
    "delta_entity_quat", "entity_ang_vel", "delta_entity_ang_vel", "entity_link_dist", "tip_entity_dist",
)  # fmt: skip
LINK_BLOCKS = ("delta_link_pos", "link_vel", "delta_link_vel")
NUM_LINK_TOKENS = 27
PAD_MULTIPLE = 16  # trunk_fast pads the sequence (61 → 64 tokens): bf16 softmax/matmul kernels want aligned rows
MASS = PRIVILEGED.index("entity_mass")  # the entity's mass inside each hand's privileged block


def _indices(hand: int) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    cur = torch.cat([torch.arange(target_slice(b, hand).start, target_slice(b, hand).stop) for b in CURRENT_BLOCKS])
    links = torch.stack(
        [
            torch.arange(target_slice(b, hand).start, target_slice(b, hand).stop).reshape(NUM_LINK_TOKENS, 3)
            for b in LINK_BLOCKS
        ],
        dim=1,
    ).reshape(NUM_LINK_TOKENS, 9)
    bps = torch.arange(target_slice("entity_bps", hand).start, target_slice("entity_bps", hand).stop)
    return cur, links, bps


@register_arch("linktf")
class LinkTransformerPolicy(ActorCritic):
    CRITICS = ("mlp", "token")

    def __init__(self, config: PolicyConfig):
        super().__init__(config)
        if config.critic not in self.CRITICS:
            raise ValueError(f"PolicyConfig.critic {config.critic!r}: expected one of {', '.join(self.CRITICS)}")
        d = config.d_model
        idx = [_indices(h) for h in range(2)]
        self.register_buffer("cur_idx", torch.stack([i[0] for i in idx]), persistent=False)  # (2, 79)
        self.register_buffer("link_idx", torch.stack([i[1] for i in idx]), persistent=False)  # (2, 27, 9)
        self.register_buffer("bps_idx", torch.stack([i[2] for i in idx]), persistent=False)  # (2, 128)
        hand_in = PROPRIO_DIM // 2 + PRIVILEGED_DIM // 2
        self.hand_proj = nn.Linear(hand_in, d)
        self.cur_proj = nn.Linear(self.cur_idx.shape[1], d)
        self.link_proj = nn.Linear(9, d)
        self.entity_proj = nn.Linear(129, d)
        self.policy_token = nn.Parameter(torch.zeros(1, 1, d))
        n_tokens = 1 + 2 * (2 + NUM_LINK_TOKENS) + 2
        self.token_embed = nn.Parameter(torch.randn(1, n_tokens, d) * 0.02)  # identity of every token slot
        self.blocks = nn.ModuleList(PreNormBlock(d, config.num_heads, config.ff_dim) for _ in range(config.num_layers))
        self.out_norm = nn.LayerNorm(d)
        self.mean_head = nn.Linear(d, config.action_dim)
        nn.init.orthogonal_(self.mean_head.weight, gain=0.01)
        nn.init.zeros_(self.mean_head.bias)
        if config.critic == "token":
            self.value_head = elu_mlp([d + PRIVILEGED_DIM + PROPRIO_DIM, *config.value_hidden], out=1)
            # small heads: kept fp32 by low-precision forwards
            self.fp32_params = ("mean_head.", "value_head.")
        else:
            dims = config.obs_dims
            self.critic = elu_mlp([dims["proprio"] + dims["target"] + dims["privileged"], *config.value_hidden], out=1)
            # the hidden critic layers run in bf16 like the MLP baseline's; its output layer stays fp32
            self.fp32_params = ("mean_head.", f"critic.{len(self.critic) - 1}.")

    def _critic_value(self, obs: dict[str, torch.Tensor], h: torch.Tensor) -> torch.Tensor:
        """Value (B,) from the normalised obs and the policy token's output ``h``, in ``h``'s dtype for the
        token head; the separate critic runs its hidden layers in their parameters' dtype, its output fp32."""
        if self.config.critic == "token":
            head_in = torch.cat([h, obs["privileged"].to(h.dtype), obs["proprio"].to(h.dtype)], -1)
            return self.value_head(head_in)[..., 0]
        dtype = self.critic[0].weight.dtype
        x = torch.cat([obs["proprio"], obs["target"], obs["privileged"]], -1).to(dtype)
        hidden = self.critic[:-1](x)
        return self.critic[-1](hidden.to(self.critic[-1].weight.dtype))[..., 0]

    @property
    def num_tokens(self) -> int:
        return self.token_embed.shape[1]

    def tokens(self, obs: dict[str, torch.Tensor]) -> torch.Tensor:
        """Normalised obs → token sequence (B, 61, d)."""
        target, proprio, priv = obs["target"], obs["proprio"], obs["privileged"]
        b = target.shape[0]
        proprio = proprio.reshape(b, 2, -1)
        priv = priv.reshape(b, 2, -1)
        seq = [self.policy_token.expand(b, -1, -1)]
        for h in range(2):
            seq.append(self.hand_proj(torch.cat([proprio[:, h], priv[:, h]], -1))[:, None])
            seq.append(self.cur_proj(target[:, self.cur_idx[h]])[:, None])
            seq.append(self.link_proj(target[:, self.link_idx[h]]))  # (B, 27, d)
        for h in range(2):  # tool (right hand's entity), object (left hand's)
            ent = torch.cat([target[:, self.bps_idx[h]], priv[:, h, MASS]], -1)
            seq.append(self.entity_proj(ent)[:, None])
        return torch.cat(seq, 1) + self.token_embed

    def trunk(self, obs: dict[str, torch.Tensor]) -> tuple[torch.Tensor, torch.Tensor]:
        x = self.tokens(obs)
        for block in self.blocks:
            x = block(x)
        h = self.out_norm(x)[:, 0]
        return self.mean_head(h), self._critic_value(obs, h)

    # -- low-precision layout (ActorCritic.forward(..., precision="bf16")) -----------------------------
    def tokens_fast(self, obs: dict[str, torch.Tensor]) -> torch.Tensor:
        """:meth:`tokens` with both hands' projections batched and the sequence zero-padded to a multiple
        of ``PAD_MULTIPLE``: normalised obs → (B, 64, d) in the token projections' dtype."""
        dtype = self.token_embed.dtype
        target, proprio, priv = (obs[k].to(dtype) for k in ("target", "proprio", "privileged"))
        b, d = target.shape[0], self.token_embed.shape[-1]
        proprio, priv = proprio.reshape(b, 2, -1), priv.reshape(b, 2, -1)
        hand = self.hand_proj(torch.cat([proprio, priv], -1))[:, :, None]  # (B, 2, 1, d)
        cur = self.cur_proj(target[:, self.cur_idx])[:, :, None]  # (B, 2, 1, d)
        links = self.link_proj(target[:, self.link_idx])  # (B, 2, 27, d)
        entity = self.entity_proj(torch.cat([target[:, self.bps_idx], priv[:, :, MASS]], -1))  # (B, 2, d)
        n = self.num_tokens
        n_pad = -n % PAD_MULTIPLE
        seq = [self.policy_token.expand(b, -1, -1), torch.cat([hand, cur, links], 2).reshape(b, -1, d), entity]
        seq.append(target.new_zeros(b, n_pad, d))
        return torch.cat(seq, 1) + F.pad(self.token_embed, (0, 0, 0, n_pad))

    def trunk_fast(self, obs: dict[str, torch.Tensor]) -> tuple[torch.Tensor, torch.Tensor]:
        """:meth:`trunk` on the padded sequence (pad keys masked) with
        :meth:`~dexfuture.models.layers.blocks.PreNormBlock.forward_fast`; the last block computes only
        the policy token, the one read out."""
        x = self.tokens_fast(obs)
        key_bias = torch.zeros(x.shape[1])
        key_bias[self.num_tokens :] = float("-inf")
        for i, block in enumerate(self.blocks):
            x = block.forward_fast(x, key_bias, num_queries=1 if i == len(self.blocks) - 1 else None)
        h = self.out_norm(x[:, 0]).to(self.mean_head.weight.dtype)
        return self.mean_head(h), self._critic_value(obs, h)
