"""Actor-critic base: observation normalisers, Gaussian action head, save/load, architecture registry.

A policy consumes the env's named observation groups (``proprio``, ``target``, ``privileged``),
normalises each with running statistics stored inside the module, and returns a diagonal Gaussian over
the 56-D bimanual action plus a value estimate. ``save(dir)`` writes ``config.json`` + ``model.safetensors``
(weights *and* normaliser stats); ``load_policy(dir)`` alone rebuilds it.
"""

from __future__ import annotations

import abc
import json
import os
import tempfile
from dataclasses import asdict, dataclass, field
from pathlib import Path

import torch
from safetensors.torch import load_file, save_file
from torch import nn

from dexfuture.models.normalizer import RunningNorm
from dexfuture.spec.layout import ACTION_DIM, OBS_DIMS

POLICY_SCHEMA_VERSION = 1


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

    def to_json(self) -> dict:
        d = asdict(self)
        d["schema_version"] = POLICY_SCHEMA_VERSION
        return d

    @classmethod
    def from_json(cls, d: dict) -> PolicyConfig:
        d = dict(d)
        version = d.pop("schema_version", None)
        if version != POLICY_SCHEMA_VERSION:
            raise ValueError(
                f"policy config schema_version {version} is not supported (expected {POLICY_SCHEMA_VERSION})"
            )
        for k in ("mlp_hidden", "value_hidden"):
            d[k] = tuple(d[k])
        return cls(**d)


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

    def save(self, directory: str | Path, extra: dict[str, dict] | None = None) -> Path:
        """Atomically write ``config.json``, ``model.safetensors`` and the JSON files in ``extra``
        (``{file name: content}``, e.g. the tracking settings the policy was trained with) into
        ``directory``."""
        directory = Path(directory)
        directory.parent.mkdir(parents=True, exist_ok=True)
        tmp = Path(tempfile.mkdtemp(prefix=directory.name + ".tmp-", dir=directory.parent))
        (tmp / "config.json").write_text(json.dumps(self.config.to_json(), indent=1))
        for name, content in (extra or {}).items():
            (tmp / name).write_text(json.dumps(content, indent=1))
        save_file({k: v.contiguous() for k, v in self.state_dict().items()}, str(tmp / "model.safetensors"))
        if directory.exists():
            old = directory.with_name(directory.name + ".old")
            os.replace(directory, old)
            os.replace(tmp, directory)
            for f in old.iterdir():
                f.unlink()
            old.rmdir()
        else:
            os.replace(tmp, directory)
        return directory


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


def load_policy(directory: str | Path) -> ActorCritic:
    directory = Path(directory)
    cfg_path, weights = directory / "config.json", directory / "model.safetensors"
    for p in (cfg_path, weights):
        if not p.is_file():
            raise FileNotFoundError(f"{p}: missing (expected a policy checkpoint folder)")
    try:
        config = PolicyConfig.from_json(json.loads(cfg_path.read_text()))
    except (json.JSONDecodeError, TypeError) as e:
        raise ValueError(f"{cfg_path}: not a valid policy config ({e})") from None
    policy = make_policy(config)
    state = load_file(str(weights))
    missing, unexpected = policy.load_state_dict(state, strict=False)
    if missing or unexpected:
        raise ValueError(
            f"{weights}: weights do not match arch {config.arch!r} (missing {missing[:3]}, unexpected {unexpected[:3]})"
        )
    return policy
