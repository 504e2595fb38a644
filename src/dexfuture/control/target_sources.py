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


class ReanchoredDemoTargets:
    """Privileged diagnostic: a *perfect receding-horizon predictor*. Every ``refresh_stride`` steps (and at an
    episode start) it anchors at the demo frame the live state is judged at (``view.judged_frame``: the
    progress pointer under time-aligned judging) and, until the next refresh, returns the demo's reference
    ``anchor + (target_frame − refresh frame)`` — the demo's own future from where the closed loop is,
    which is what a predictor trained on closed-loop windows (DAgger) is taught to forecast. Under the
    clock's judging the anchor is the clock and this is the demo target. It tells what the predictor's
    receding horizon costs a tracker that lags: re-anchoring drops the lag every refresh."""

    name = "demo_reanchored"
    needs = SourceNeeds(demo_reference=True)

    def __init__(self, refresh_stride: int = 4) -> None:
        if refresh_stride < 1:
            raise ValueError(f"refresh_stride: expected ≥ 1 control steps, got {refresh_stride}")
        self.refresh_stride = int(refresh_stride)
        self._anchor = self._refresh_frame = np.zeros(0, np.int64)
        self._due = np.zeros(0, bool)

    def _allocate(self, n: int) -> None:
        if len(self._anchor) != n:
            self._anchor, self._refresh_frame = np.zeros(n, np.int64), np.zeros(n, np.int64)
            self._due = np.ones(n, bool)

    def reset(self, env_ids: np.ndarray, view: TargetView) -> None:
        self._allocate(view.num_envs)
        self._due[np.asarray(env_ids, dtype=np.int64)] = True

    def get_state(self) -> dict:
        return {"anchor": self._anchor.copy(), "refresh_frame": self._refresh_frame.copy(), "due": self._due.copy()}

    def set_state(self, state: dict) -> None:
        self._anchor = np.array(state["anchor"], copy=True)
        self._refresh_frame = np.array(state["refresh_frame"], copy=True)
        self._due = np.array(state["due"], copy=True)

    def reference(self, view: TargetView) -> Reference:
        self._allocate(view.num_envs)
        due = self._due | (view.frame - self._refresh_frame >= self.refresh_stride)
        judged = view.frame if view.judged_frame is None else view.judged_frame
        self._anchor[due], self._refresh_frame[due] = judged[due], view.frame[due]
        self._due[:] = False
        return view.demo_reference(self._anchor + (view.target_frame - self._refresh_frame))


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


_SOURCES: dict[str, Callable[..., TargetSource]] = {
    "demo": DemoTargets, "none": NoTargets, "predicted": _predicted, "demo_reanchored": ReanchoredDemoTargets,
}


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
