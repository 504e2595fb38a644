"""Actor-critic base: observation normalisers, Gaussian action head, architecture registry.

A policy consumes the env's named observation groups (``proprio``, ``target``, ``privileged``),
normalises each with running statistics stored inside the module, and returns a diagonal Gaussian over
the 56-D bimanual action plus a value estimate. Saving and loading (weights *and* normaliser stats, with
the env config the policy acts in) live in :mod:`dexfuture.models.checkpoint`.
"""

from __future__ import annotations

import abc
from dataclasses import dataclass, field

import torch
from torch import nn

from dexfuture.models.normalizer import RunningNorm
from dexfuture.spec.layout import ACTION_DIM, OBS_DIMS


@dataclass
class PolicyConfig:
    arch: str = "linktf"  # linktf | mlp
    obs_dims: dict = field(default_factory=lambda: dict(OBS_DIMS))
    action_dim: int = ACTION_DIM
    init_log_std: float = -2.0  # std 0.135 of the action scale (A/B in docs/policies.md: -1 hurt)
    # per-link transformer (DESIGN §7)
    d_model: int = 64
    num_layers: int = 4
    num_heads: int = 8
    ff_dim: int = 512
    # MLP baseline
    mlp_hidden: tuple = (256, 512, 128, 64)
    value_hidden: tuple = (256, 128)


class ActorCritic(nn.Module, abc.ABC):
    """Subclasses implement :meth:`trunk` (normalised obs → action mean, value)."""

    def __init__(self, config: PolicyConfig):
        super().__init__()
        self.config = config
        self.norms = nn.ModuleDict({k: RunningNorm(v) for k, v in config.obs_dims.items()})
        self.log_std = nn.Parameter(torch.full((config.action_dim,), float(config.init_log_std)))

    @abc.abstractmethod
    def trunk(self, obs: dict[str, torch.Tensor]) -> tuple[torch.Tensor, torch.Tensor]:
        """Normalised obs → (action mean (B, A), value (B,))."""

    # -- shared --------------------------------------------------------------------------------
    def normalize(self, obs: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
        return {k: self.norms[k](obs[k].float()) for k in self.norms}

    @torch.no_grad()
    def update_normalizers(self, obs: dict[str, torch.Tensor]) -> None:
        for k, norm in self.norms.items():
            norm.update(obs[k])

    def forward(self, obs: dict[str, torch.Tensor]) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """→ (mean (B, A), log_std (A,), value (B,))."""
        mean, value = self.trunk(self.normalize(obs))
        return mean, self.log_std, value

    def distribution(self, obs: dict[str, torch.Tensor]) -> tuple[torch.distributions.Normal, torch.Tensor]:
        mean, log_std, value = self(obs)
        return torch.distributions.Normal(mean, log_std.exp().expand_as(mean)), value

    @torch.no_grad()
    def act(self, obs: dict[str, torch.Tensor], deterministic: bool = False, generator=None) -> torch.Tensor:
        mean, log_std, _ = self(obs)
        if deterministic:
            return mean
        noise = torch.randn(mean.shape, generator=generator, dtype=mean.dtype)
        return mean + noise * log_std.exp()


_ARCHS: dict[str, type[ActorCritic]] = {}


def register_arch(name: str):
    def wrap(cls):
        _ARCHS[name] = cls
        return cls

    return wrap


def make_policy(config: PolicyConfig) -> ActorCritic:
    if config.arch not in _ARCHS:
        raise KeyError(f"unknown policy arch {config.arch!r}; registered: {', '.join(sorted(_ARCHS))}")
    return _ARCHS[config.arch](config)
