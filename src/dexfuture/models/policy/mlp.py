"""ManipTrans-style MLP baseline: per-group feature fusion, then [256, 512, 128, 64] with ELU (DESIGN §7)."""

from __future__ import annotations

import torch
from torch import nn

from dexfuture.models.layers.mlp import elu_mlp
from dexfuture.models.policy.base import ActorCritic, PolicyConfig, register_arch


@register_arch("mlp")
class MLPPolicy(ActorCritic):
    def __init__(self, config: PolicyConfig):
        super().__init__(config)
        if config.critic != "mlp":
            raise ValueError(f"PolicyConfig.critic {config.critic!r}: the MLP policy's critic is an MLP ('mlp')")
        dims = config.obs_dims
        self.proprio_enc = elu_mlp([dims["proprio"], 256])
        self.target_enc = elu_mlp([dims["target"], 512, 256])
        self.actor = elu_mlp([512, *config.mlp_hidden])
        self.mean_head = nn.Linear(config.mlp_hidden[-1], config.action_dim)
        nn.init.orthogonal_(self.mean_head.weight, gain=0.01)
        nn.init.zeros_(self.mean_head.bias)
        self.critic = elu_mlp([dims["proprio"] + dims["target"] + dims["privileged"], *config.value_hidden], out=1)

    def trunk(self, obs: dict[str, torch.Tensor]) -> tuple[torch.Tensor, torch.Tensor]:
        fused = torch.cat([self.proprio_enc(obs["proprio"]), self.target_enc(obs["target"])], -1)
        mean = self.mean_head(self.actor(fused))
        value = self.critic(torch.cat([obs["proprio"], obs["target"], obs["privileged"]], -1)).squeeze(-1)
        return mean, value

    fp32_params = ("mean_head.", "critic.4.")  # the last layers, read directly by PPO's ratio and value loss

    def trunk_fast(self, obs: dict[str, torch.Tensor]) -> tuple[torch.Tensor, torch.Tensor]:
        """:meth:`trunk` with the hidden layers in the parameters' dtype (bf16) and the output layers fp32."""
        dtype = self.actor[0].weight.dtype
        proprio, target, priv = (obs[k].to(dtype) for k in ("proprio", "target", "privileged"))
        fused = torch.cat([self.proprio_enc(proprio), self.target_enc(target)], -1)
        mean = self.mean_head(self.actor(fused).float())
        hidden = self.critic[:-1](torch.cat([proprio, target, priv], -1))
        return mean, self.critic[-1](hidden.float()).squeeze(-1)
