"""The seam between an env (or any rollout) and the task-completion criteria (issue 12).

Surviving an episode — tracking within the failure thresholds to the end of the reference — is not the
same as doing the task: a sheet can fall onto the table within the entity threshold, a knife can hover
above the loaf. A *completion judge* decides whether the tracked motion did what the demonstration
did. It sees, for one finished episode, the reference frames the sim states correspond to and the
simulated tool and object poses at those frames; the criteria themselves (per verb: cut, pour, wipe,
shear, stir) live above the simulator (:mod:`dexfuture.data.completion`) and are handed to the env, so
the sim layer never imports them. An episode's ``success`` is ``survived and completed``.

A judge that also implements :class:`StepCompletion` can say, step by step, whether the simulation is
doing the task at a demo task frame: the env's ``task_event`` reward term reads it.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Protocol, runtime_checkable

import numpy as np


@dataclass(frozen=True)
class Completion:
    """Verdict on one episode.

    - ``completed``: the task was done (``share ≥`` the rule's minimum, or nothing to do in the window).
    - ``share``: fraction of the demonstration's task frames inside the tracked window at which the
      simulation also met the task's condition (NaN when the window holds none).
    - ``task_frames``: how many of the demo's task frames the window holds.
    - ``criterion``: the rule's name (the task's verb).
    """

    completed: bool
    share: float
    task_frames: int
    criterion: str


@runtime_checkable
class CompletionJudge(Protocol):
    """Judges finished episodes. ``episode`` has ``task``, ``entities`` (tool first, then object) and the
    demo's ``frames`` (``entity_pos (T, E, 3)``, ``entity_quat (T, E, 4)`` xyzw, world frame)."""

    def judge(self, episode: Any, frames: np.ndarray, entity_pos: np.ndarray, entity_quat: np.ndarray) -> Completion:
        """``frames (t,)`` reference frame index of each simulated state; ``entity_pos (t, 2, 3)`` m and
        ``entity_quat (t, 2, 4)`` the simulated tool (0) and object (1) poses at those frames."""


@runtime_checkable
class StepCompletion(Protocol):
    """The per-step form of a judge's criterion (for a reward term)."""

    def task_event_now(
        self, episodes: Any, frames: np.ndarray, entity_pos: np.ndarray, entity_quat: np.ndarray
    ) -> np.ndarray:
        """``(N,)`` bool: for env i, demo ``episodes[i]``'s frame ``frames[i]`` is within the rule's tolerance of
        one of its task frames and the simulated tool / object poses ``entity_pos[i] (2, 3)``,
        ``entity_quat[i] (2, 4)`` (xyzw, world) meet the task's condition at that frame."""
