"""The vectorised-environment contract a learner is written against (rsl_rl / Gymnasium vector style).

A runner takes any object with this shape as an injected dependency; the tracking env of
:mod:`dexfuture.sim.env` is one, a test's stub another.

- ``reset() -> obs``: every env starts an episode; ``obs`` = ``{group: (N, dim) float32}`` with the groups
  and sizes of ``obs_dims``.
- ``step(action (N, action_dim)) -> (obs, reward (N,), terminated (N,), truncated (N,), info)``. Envs whose
  episode ended are reset inside ``step`` and ``obs`` holds their first observation of the next one.
  ``terminated`` = a terminal state (failure, instability: no value bootstrap); ``truncated`` = the episode
  was cut without reaching a terminal state (end of the reference, time-out: bootstrap from
  ``info["final_obs"]``, the observation that ended it, present whenever any env is truncated).
  ``info["episodes"]``: one metrics row (dict of plain scalars, with ``task`` and ``success``) per episode
  that ended at this step; ``info["reward_terms"]``: ``{term: mean over envs}``; ``info["log"]``: further
  ``{name: float}`` figures the env wants logged (may be empty).
- ``get_state() -> dict`` / ``set_state(dict)``: everything needed to continue bit-identically (RNG,
  episode bookkeeping, physics), picklable with ``torch.save``.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any, Protocol, runtime_checkable

import numpy as np

Obs = dict[str, np.ndarray]
StepResult = tuple[Obs, np.ndarray, np.ndarray, np.ndarray, dict[str, Any]]


@runtime_checkable
class VecEnv(Protocol):
    num_envs: int
    obs_dims: Mapping[str, int]
    action_dim: int

    def reset(self) -> Obs: ...

    def step(self, action: np.ndarray) -> StepResult: ...

    def get_state(self) -> dict: ...

    def set_state(self, state: dict) -> None: ...

    def close(self) -> None: ...
