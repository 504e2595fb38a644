"""Where the policy's target comes from: the registered target sources (DESIGN §1).

Every source implements :class:`dexfuture.target_source.TargetSource`: from the env's per-step
:class:`~dexfuture.target_source.TargetView` it returns the :class:`~dexfuture.targets.Reference` each env
should track next (or ``None`` for "no target"); the env composes the 900-D vector with the shared
:class:`~dexfuture.targets.TargetBuilder`, so ``demo`` (privileged), ``none``, ``predicted``
(DexFuture, :mod:`dexfuture.control.predicted`) and later ``planned`` (CEM) all give the policy the same
interface. Without a reference the target keeps its current-state blocks and every reference-derived
entry is 0 (:data:`~dexfuture.spec.target_layout.CURRENT_STATE_BLOCKS`).
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np

from dexfuture.target_source import SourceNeeds, TargetSource, TargetView
from dexfuture.targets import Reference


class DemoTargets:
    """Privileged oracle: the demonstration's own future state."""

    name = "demo"
    needs = SourceNeeds(demo_reference=True)

    def reset(self, env_ids: np.ndarray, view: TargetView) -> None:
        pass

    def reference(self, view: TargetView) -> Reference:
        return view.demo_reference(view.target_frame)


class NoTargets:
    """No target (the paper's 'no-target' row): no future reference. The policy still sees the present —
    proprioception, the entities' pose and velocity, and the target's current-state blocks (entity→link
    distances, BPS) — with every reference-derived entry of the target 0; the action falls back to the
    current state (``EnvConfig.action_base``)."""

    name = "none"
    needs = SourceNeeds()

    def reset(self, env_ids: np.ndarray, view: TargetView) -> None:
        pass

    def reference(self, view: TargetView) -> None:
        return None


def _predicted(**kwargs) -> TargetSource:
    """DexFuture's predicted targets (:mod:`dexfuture.control.predicted`; imports torch only when asked for)."""
    from dexfuture.control.predicted import PredictedTargets

    return PredictedTargets(**kwargs)


_SOURCES: dict[str, Callable[..., TargetSource]] = {"demo": DemoTargets, "none": NoTargets, "predicted": _predicted}


def register_target_source(name: str, factory: Callable[..., TargetSource]) -> None:
    if name in _SOURCES:
        raise ValueError(f"target source {name!r} registered twice")
    _SOURCES[name] = factory


def registered_target_sources() -> list[str]:
    return sorted(_SOURCES)


def make_target_source(name: str, **kwargs) -> TargetSource:
    if name not in _SOURCES:
        raise KeyError(f"unknown target source {name!r}; registered: {', '.join(sorted(_SOURCES))}")
    return _SOURCES[name](**kwargs)
