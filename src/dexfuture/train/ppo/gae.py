"""Generalised advantage estimation with time-out bootstrapping."""

from __future__ import annotations

import torch


def compute_gae(
    rewards: torch.Tensor,
    values: torch.Tensor,
    terminated: torch.Tensor,
    truncated: torch.Tensor,
    next_values: torch.Tensor,
    last_value: torch.Tensor,
    *,
    gamma: float,
    lam: float,
) -> tuple[torch.Tensor, torch.Tensor]:
    """Advantages and returns, each ``(T, N)``.

    Args:
        rewards, values, terminated, truncated: ``(T, N)``; ``values[t]`` = V(s_t).
        next_values: ``(T, N)`` V of the observation that *ended* a truncated episode at step t
            (``info["final_obs"]``), used only where ``truncated[t]``: a time-out or reaching the end
            of the reference is not a terminal state, so its value is bootstrapped.
        last_value: ``(N,)`` V(s_T) of the observation after the last step.

    A terminated step contributes ``r_t − V(s_t)``; a truncated one ``r_t + γ V(final) − V(s_t)``;
    either way the recursion does not flow across the episode boundary.
    """
    t_len = rewards.shape[0]
    adv = torch.zeros_like(rewards)
    gae = torch.zeros_like(last_value)
    for t in reversed(range(t_len)):
        v_next = last_value if t == t_len - 1 else values[t + 1]
        done = terminated[t] | truncated[t]
        boot = torch.where(truncated[t], next_values[t], torch.where(terminated[t], torch.zeros_like(v_next), v_next))
        delta = rewards[t] + gamma * boot - values[t]
        gae = delta + gamma * lam * (~done).float() * gae
        adv[t] = gae
    return adv, adv + values
