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
from dexfuture.spec.layout import ACTION, ACTION_DIM, HAND_ACTION_DIM, NUM_HANDS, OBS_DIMS

PRECISIONS = {"fp32": torch.float32, "bf16": torch.bfloat16}  # compute precision of a forward pass


@dataclass
class PolicyConfig:
    arch: str = "linktf"  # linktf | mlp
    obs_dims: dict = field(default_factory=lambda: dict(OBS_DIMS))
    action_dim: int = ACTION_DIM
    init_log_std: float = -2.0  # std 0.135 of the action scale (A/B in docs/policies.md: -1 hurt)
    # initial log std of the finger-joint entries (ACTION's "joints"), None = init_log_std: the grasps of the
    # suite break under far less finger noise than wrist noise (docs/suite.md, benchmarks/action_noise.py)
    init_log_std_fingers: float | None = None
    # per-link transformer (DESIGN §7)
    d_model: int = 64
    num_layers: int = 4
    num_heads: int = 8
    ff_dim: int = 512
    # per-link transformer's critic: "mlp" = its own ELU MLP over proprio + target + privileged (value_hidden),
    # the transformer trunk serving the actor alone, as the MLP baseline's critic; "token" = DESIGN §7's value
    # head on the policy token's output + privileged + proprio, sharing the trunk (the value loss, weighted
    # value_coef = 4, then shapes the actor's features and moves its mean). The MLP baseline's is always "mlp"
    critic: str = "mlp"
    # MLP baseline
    mlp_hidden: tuple = (256, 512, 128, 64)
    value_hidden: tuple = (256, 128)


def initial_log_std(config: PolicyConfig) -> torch.Tensor:
    """``(action_dim,)`` fp32: ``init_log_std``, with the finger-joint entries at ``init_log_std_fingers``."""
    log_std = torch.full((config.action_dim,), float(config.init_log_std))
    if config.init_log_std_fingers is not None:
        if config.action_dim != ACTION_DIM:
            raise ValueError(f"init_log_std_fingers needs the {ACTION_DIM}-D action layout, got {config.action_dim}")
        joints = ACTION.index("joints")
        log_std.view(NUM_HANDS, HAND_ACTION_DIM)[:, joints] = float(config.init_log_std_fingers)
    return log_std


class ActorCritic(nn.Module, abc.ABC):
    """Subclasses implement :meth:`trunk` (normalised obs → action mean, value)."""

    def __init__(self, config: PolicyConfig):
        super().__init__()
        self.config = config
        self.norms = nn.ModuleDict({k: RunningNorm(v) for k, v in config.obs_dims.items()})
        self.log_std = nn.Parameter(initial_log_std(config))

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

    def forward(
        self, obs: dict[str, torch.Tensor], precision: str = "fp32"
    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """→ (mean (B, A), log_std (A,), value (B,)), all fp32.

        ``precision="bf16"`` runs :meth:`trunk_fast` on bf16 casts of the parameters (except
        ``log_std`` and those named in ``fp32_params``); the casts are differentiable, so gradients land
        on the fp32 parameters (fp32 master weights, optimiser untouched). The normalisers and the
        Gaussian head stay fp32. The default is the reference fp32 computation, unchanged."""
        if precision not in PRECISIONS:
            raise ValueError(f"precision {precision!r}: expected one of {', '.join(PRECISIONS)}")
        obs = self.normalize(obs)
        if precision == "fp32":
            mean, value = self.trunk(obs)
        else:
            mean, value = self._trunk_low_precision(obs, PRECISIONS[precision])
        return mean, self.log_std, value

    # parameter-name prefixes a low-precision forward keeps in fp32 (cheap heads whose outputs PPO's
    # ratio and value loss read directly)
    fp32_params: tuple[str, ...] = ()

    def trunk_fast(self, obs: dict[str, torch.Tensor]) -> tuple[torch.Tensor, torch.Tensor]:
        """:meth:`trunk` laid out for low-precision compute (same function, different op order); called
        with the parameters already cast. Default: :meth:`trunk` on obs cast to the parameters' dtype."""
        dtype = next(p.dtype for n, p in self.named_parameters() if n != "log_std")
        return self.trunk({k: v.to(dtype) for k, v in obs.items()})

    def _trunk_low_precision(
        self, obs: dict[str, torch.Tensor], dtype: torch.dtype
    ) -> tuple[torch.Tensor, torch.Tensor]:
        keep = ("log_std", *self.fp32_params)
        cast = {f"policy.{n}": p.to(dtype) for n, p in self.named_parameters() if not n.startswith(keep)}
        mean, value = torch.func.functional_call(_FastTrunk(self), cast, (obs,))
        return mean.float(), value.float()

    def distribution(
        self, obs: dict[str, torch.Tensor], precision: str = "fp32"
    ) -> tuple[torch.distributions.Normal, torch.Tensor]:
        mean, log_std, value = self(obs) if precision == "fp32" else self(obs, precision=precision)
        return torch.distributions.Normal(mean, log_std.exp().expand_as(mean)), value

    @torch.no_grad()
    def act(
        self, obs: dict[str, torch.Tensor], deterministic: bool = False, generator=None, precision: str = "fp32"
    ) -> torch.Tensor:
        mean, log_std, _ = self(obs) if precision == "fp32" else self(obs, precision=precision)
        if deterministic:
            return mean
        noise = torch.randn(mean.shape, generator=generator, dtype=mean.dtype)
        return mean + noise * log_std.exp()


class _FastTrunk(nn.Module):
    """``policy.trunk_fast`` as a module call, for ``torch.func.functional_call`` (built per call, so the
    policy's own modules and state_dict are untouched)."""

    def __init__(self, policy: ActorCritic):
        super().__init__()
        self.policy = policy

    def forward(self, obs: dict[str, torch.Tensor]) -> tuple[torch.Tensor, torch.Tensor]:
        return self.policy.trunk_fast(obs)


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
