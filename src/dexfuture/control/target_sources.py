"""Where the policy's target comes from, behind one interface (DESIGN §1).

A target source returns the :class:`~dexfuture.targets.Reference` each env should track next (or
``None`` for "no target"); the env composes the 900-D vector with the shared
:class:`~dexfuture.targets.TargetBuilder`, so ``demo`` (privileged), ``none``, and later ``predicted``
(DexFuture) and ``planned`` (CEM) sources all produce the same interface for the policy.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import TYPE_CHECKING, Protocol

import numpy as np

from dexfuture.targets import Reference

if TYPE_CHECKING:
    from dexfuture.sim.env import TrackingEnv


class TargetSource(Protocol):
    name: str

    def reset(self, env: TrackingEnv, env_ids: np.ndarray) -> None:
        """Called when envs ``env_ids`` start a new episode."""

    def reference(self, env: TrackingEnv, frame: np.ndarray) -> Reference | None:
        """Reference of every env at reference frame index ``frame`` (N,), or None for no target."""


class DemoTargets:
    """Privileged oracle: the demonstration's own future state."""

    name = "demo"

    def reset(self, env: TrackingEnv, env_ids: np.ndarray) -> None:
        pass

    def reference(self, env: TrackingEnv, frame: np.ndarray) -> Reference:
        return env.demo_reference(frame)


class NoTargets:
    """No target: the policy sees a zero target vector (the paper's 'no-target' row)."""

    name = "none"

    def reset(self, env: TrackingEnv, env_ids: np.ndarray) -> None:
        pass

    def reference(self, env: TrackingEnv, frame: np.ndarray) -> None:
        return None


_SOURCES: dict[str, Callable[..., TargetSource]] = {"demo": DemoTargets, "none": NoTargets}


def register_target_source(name: str, factory: Callable[..., TargetSource]) -> None:
    if name in _SOURCES:
        raise ValueError(f"target source {name!r} registered twice")
    _SOURCES[name] = factory


def make_target_source(name: str, **kwargs) -> TargetSource:
    if name not in _SOURCES:
        raise KeyError(f"unknown target source {name!r}; registered: {', '.join(sorted(_SOURCES))}")
    return _SOURCES[name](**kwargs)
