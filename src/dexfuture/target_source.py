"""The seam between an env and whatever supplies the policy's target (DESIGN §1, §9).

A target source never holds the env. At every control step the env builds a :class:`TargetView` — a
narrow, batched, read-only picture of that step — and asks the source for the :class:`Reference` each
env should track next (``None``: no target). The source says up front what it needs
(:class:`SourceNeeds`): the privileged demo reference (only the ``demo`` oracle), a history of live
states, egocentric RGB frames. The view carries exactly that, so a predictor, a planner or a converted
recording plugs in without reaching into MuJoCo, and a source can be written and tested without
importing ``dexfuture.sim`` at all.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import Protocol, runtime_checkable

import numpy as np

from dexfuture.targets import LiveState, Reference


@dataclass(frozen=True)
class SourceNeeds:
    """What a source asks the env to put into its view.

    - ``demo_reference``: privileged access to the demonstration's own reference (the oracle).
    - ``state_history``: number of past live states besides the current one (K; the view holds K + 1).
    - ``rgb_history``: number of past egocentric RGB frames besides the current one (K; 0 with
      ``rgb=False``) of ``rgb_size`` px; rendering costs milliseconds per env, so only sources that need
      pixels ask.
    """

    demo_reference: bool = False
    state_history: int = 0
    rgb: bool = False
    rgb_history: int = 0
    rgb_size: int = 224  # px, square frames

    def __post_init__(self) -> None:
        if self.state_history < 0 or self.rgb_history < 0:
            raise ValueError(f"SourceNeeds: histories must be ≥ 0, got {self.state_history}, {self.rgb_history}")
        if self.rgb_history and not self.rgb:
            raise ValueError("SourceNeeds: rgb_history > 0 needs rgb=True")


@dataclass(frozen=True, eq=False)
class TargetView:
    """One control step as a target source sees it, batched over ``N`` envs.

    - ``frame (N,)``: reference frame index the sim state corresponds to; ``target_frame (N,)`` the frame
      the target is for (``frame + lookahead``); ``episode_length (N,)`` frames in each env's reference.
    - ``live``: :class:`LiveState` with batch ``(N,)`` (world frame, m, rad, xyzw).
    - ``entity_bps (N, 2, 128)``: BPS of each hand's entity (right → tool, left → object).
    - ``task (N,)``: task name of each env's episode; ``episode_start (N,)`` bool: the env started an
      episode since the last view (its histories hold only that episode).
    - ``demo_reference(frames (N,)) -> Reference``: the demo's reference at per-env frames (clamped to the
      episode) — present only for a source whose needs say ``demo_reference``.
    - ``state_history``: :class:`LiveState` with batch ``(N, K + 1)``, oldest first, the last entry is
      ``live`` (at an episode start the first state repeated) — present when asked for.
    - ``rgb (N, K + 1, H, W, 3)`` uint8 egocentric frames, oldest first, with the camera's
      ``intrinsics (N, 3, 3)`` and world→camera ``extrinsics (N, 4, 4)`` — present when asked for.
    """

    frame: np.ndarray
    target_frame: np.ndarray
    episode_length: np.ndarray
    live: LiveState
    entity_bps: np.ndarray
    task: tuple[str, ...]
    episode_start: np.ndarray
    demo_reference: Callable[[np.ndarray], Reference] | None = None
    state_history: LiveState | None = None
    rgb: np.ndarray | None = None
    intrinsics: np.ndarray | None = None
    extrinsics: np.ndarray | None = None

    @property
    def num_envs(self) -> int:
        return len(self.frame)


@runtime_checkable
class TargetSource(Protocol):
    """Supplies the reference each env tracks. ``needs`` is read once, when the env takes the source."""

    name: str
    needs: SourceNeeds

    def reset(self, env_ids: np.ndarray, view: TargetView) -> None:
        """Envs ``env_ids`` started a new episode (``view`` is the first step of it)."""

    def reference(self, view: TargetView) -> Reference | None:
        """Reference of every env for ``view.target_frame`` (batch ``(N,)``), or None for no target."""
