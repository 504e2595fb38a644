"""PPO update (clipped objective, value/advantage normalisation, KL-adaptive learning rate, optional anchor
to the action-0 policy).

``PPOHyperParams.precision = "bf16"`` runs each minibatch's forward and backward in bf16 (manual mixed
precision: the policy's fp32 parameters are cast per step, gradients come back to them in fp32, and the
normalisers, Gaussian head, losses, grad clipping and Adam stay fp32; see
:meth:`dexfuture.models.policy.base.ActorCritic.forward`). fp32 is the default and unchanged.
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import torch
from torch import nn

from dexfuture.models.normalizer import RunningNorm
from dexfuture.models.policy.base import PRECISIONS, ActorCritic
from dexfuture.train.distributed import all_gather_cat, all_mean, average_gradients, dist_info


@dataclass(frozen=True)
class PPOHyperParams:
    gamma: float = 0.99
    lam: float = 0.95
    clip: float = 0.2
    epochs: int = 5
    minibatch: int = 1024
    value_coef: float = 4.0
    entropy_coef: float = 0.0
    max_grad_norm: float = 1.0
    lr: float = 3e-4
    lr_min: float = 1e-5
    lr_max: float = 1e-3
    kl_target: float = 0.008  # KL-adaptive schedule: lr ÷1.5 above 2×target, ×1.5 below target/2
    # ceiling on the policy's learned log std, enforced when PPO takes the policy (a fresh start and every
    # resume) and after every update; a no-op while the std is below it, so resume stays exact. Lowers the
    # exploration noise when fine-tuning a policy whose std was set for training from scratch
    max_log_std: float | None = None
    # compute precision of the update's forward/backward passes: "fp32" | "bf16" (fp32 master weights and
    # Adam either way). bf16: ~2x faster per minibatch for the per-link transformer on an AMX-BF16 CPU,
    # losses within ~1e-3 relative of fp32 (tests/train/test_precision.py). Roll out in the same precision
    # (policy(obs, precision=...)), or the first ratios carry the bf16 error of log π (~2 % for linktf_demo)
    precision: str = "fp32"
    # weight of the anchor term ``coef · E_s[KL(π(·|s) ‖ N(0, σ))]`` = ``coef · E_s[Σ_d μ_d(s)² / (2 σ_d²)]``
    # (σ detached): a direct, low-variance pull of the action mean back to 0, the action-0 policy of the
    # same noise. On the residual action (``EnvConfig.action_base="target"``) that policy is the PD floor,
    # so the learned part moves off it only where the advantages consistently pay for a correction; the
    # −β‖a‖² reward term pulls the same way but through the returns' noise. 0 = off (the update unchanged)
    anchor_coef: float = 0.0


class PPO:
    def __init__(self, policy: ActorCritic, hp: PPOHyperParams):
        self.policy = policy
        if hp.precision not in PRECISIONS:
            raise ValueError(f"PPO precision {hp.precision!r}: expected one of {', '.join(PRECISIONS)}")
        self.hp = hp
        self.lr = hp.lr
        self.optimizer = torch.optim.Adam(policy.parameters(), lr=hp.lr)
        self.value_norm = RunningNorm(1, clip=1e6)
        self._cap_log_std()

    def _cap_log_std(self) -> None:
        if self.hp.max_log_std is not None:
            with torch.no_grad():
                self.policy.log_std.clamp_(max=self.hp.max_log_std)

    def set_max_log_std(self, value: float | None) -> None:
        """Move the log-std ceiling (a schedule) and apply it now."""
        self.hp = replace(self.hp, max_log_std=value)
        self._cap_log_std()

    def state_dict(self) -> dict:
        return {"optimizer": self.optimizer.state_dict(), "value_norm": self.value_norm.state_dict(), "lr": self.lr}

    def load_state_dict(self, state: dict) -> None:
        self.optimizer.load_state_dict(state["optimizer"])
        self.value_norm.load_state_dict(state["value_norm"])
        self.lr = float(state["lr"])
        self._set_lr()

    def _set_lr(self) -> None:
        for g in self.optimizer.param_groups:
            g["lr"] = self.lr

    def denorm_value(self, v: torch.Tensor) -> torch.Tensor:
        """Critic outputs live in normalised return units; this maps them back."""
        return self.value_norm.denormalize(v[..., None])[..., 0]

    def update(self, batch: dict, generator: torch.Generator) -> dict[str, float]:
        """One PPO update over a flattened rollout ``batch`` (obs dict, actions, log_probs, advantages,
        returns, values — all with leading dim B).

        Under ``torchrun`` each rank passes its own rollout (the same B on every rank) and ``minibatch`` is the
        global size (each rank takes ``minibatch / world`` of its samples per step): the advantage and return
        statistics are over every rank's samples, the gradients averaged and the KL (and so the adaptive lr)
        the ranks' mean, so every rank takes the step one process would take on the combined minibatches."""
        hp = self.hp
        world = dist_info()[1]
        if hp.minibatch % world:
            raise ValueError(f"PPO minibatch {hp.minibatch} is not divisible by the {world} torchrun ranks")
        adv = batch["advantages"]
        every = all_gather_cat(adv)
        adv = (adv - every.mean()) / (every.std() + 1e-8)
        self.value_norm.update(all_gather_cat(batch["returns"])[:, None])
        ret_n = self.value_norm(batch["returns"][:, None])[:, 0]
        b = adv.shape[0]
        stats = {"policy_loss": 0.0, "value_loss": 0.0, "entropy": 0.0, "clip_frac": 0.0, "anchor_kl": 0.0}
        n_mb = 0
        kls: list[float] = []
        last_values = torch.full((b,), float("nan"))  # the critic on each sample in the last epoch
        for epoch in range(hp.epochs):
            perm = torch.randperm(b, generator=generator)
            per_rank = hp.minibatch // world
            for start in range(0, b, per_rank):
                idx = perm[start : start + per_rank]
                obs = {k: v[idx] for k, v in batch["obs"].items()}
                dist, value = self.policy.distribution(obs, precision=hp.precision)
                logp = dist.log_prob(batch["actions"][idx]).sum(-1)
                ratio = torch.exp(logp - batch["log_probs"][idx])
                if n_mb > 0:
                    # KL-adaptive lr on the drift so far (rsl_rl style, per minibatch); the first
                    # minibatch sees the rollout policy itself (KL = 0 by construction) and is skipped,
                    # else every epoch of a one-minibatch update would raise the lr regardless
                    with torch.no_grad():
                        kl = all_mean(((ratio - 1) - (logp - batch["log_probs"][idx])).mean().item())
                    kls.append(kl)
                    if kl > 2 * hp.kl_target:
                        self.lr = max(hp.lr_min, self.lr / 1.5)
                    elif kl < hp.kl_target / 2:
                        self.lr = min(hp.lr_max, self.lr * 1.5)
                    self._set_lr()
                a = adv[idx]
                pg = -torch.min(ratio * a, torch.clamp(ratio, 1 - hp.clip, 1 + hp.clip) * a).mean()
                v_loss = 0.5 * (value - ret_n[idx]).pow(2).mean()
                ent = dist.entropy().sum(-1).mean()
                anchor_kl = (dist.loc.pow(2) / (2 * dist.scale.detach().pow(2))).sum(-1).mean()
                loss = pg + hp.value_coef * v_loss - hp.entropy_coef * ent
                if hp.anchor_coef:
                    loss = loss + hp.anchor_coef * anchor_kl
                self.optimizer.zero_grad()
                loss.backward()
                average_gradients(self.policy.parameters())
                nn.utils.clip_grad_norm_(self.policy.parameters(), hp.max_grad_norm)
                self.optimizer.step()
                with torch.no_grad():
                    stats["clip_frac"] += ((ratio - 1).abs() > hp.clip).float().mean().item()
                stats["policy_loss"] += pg.item()
                stats["value_loss"] += v_loss.item()
                stats["entropy"] += ent.item()
                stats["anchor_kl"] += anchor_kl.item()
                if epoch == hp.epochs - 1:
                    last_values[idx] = value.detach()
                n_mb += 1
        self._cap_log_std()
        out = {k: v / max(n_mb, 1) for k, v in stats.items()}
        out["approx_kl"] = sum(kls) / len(kls) if kls else 0.0  # KL(rollout ‖ current) before each step
        # of the critic's predictions in the last epoch, each made just before its minibatch's step: no
        # extra pass over the batch (one was ~15% of an update's time)
        pred = self.denorm_value(last_values)
        var = batch["returns"].var()
        out["explained_variance"] = float(1 - (batch["returns"] - pred).var() / (var + 1e-8))
        out["lr"] = self.lr
        out["action_std"] = float(self.policy.log_std.detach().exp().mean())
        return out
