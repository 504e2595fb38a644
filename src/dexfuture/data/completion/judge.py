"""Completion of an episode: the simulation met the task's condition at most of the demo's task frames.

The window judged runs from the episode's first tracked frame to the end of the demonstration, so an
episode that fails early also misses the task frames it never reached (completion is then False unless
the window holds too few task frames to judge). A simulated condition counts for a demo task frame when
it holds within ``tolerance_frames`` of it (a tracker a few frames late still cut).
"""

from __future__ import annotations

from collections import OrderedDict
from dataclasses import dataclass
from typing import Any

import numpy as np

from dexfuture.completion import Completion
from dexfuture.data.completion.events import Poses, task_events
from dexfuture.data.tasks import get_task_info

CACHE_EPISODES = 512  # demos whose task frames are kept (an env's dataset; the floor's one at a time)


@dataclass(frozen=True)
class CompletionRule:
    min_share: float = 0.6  # "most of the demo's task frames"
    tolerance_frames: int = 4  # ± frames (60 Hz) between a demo task frame and the simulated condition
    min_task_frames: int = 10  # a window with fewer demo task frames has nothing to judge: completed

    def __post_init__(self) -> None:
        if not 0.0 < self.min_share <= 1.0:
            raise ValueError(f"CompletionRule.min_share must be in (0, 1], got {self.min_share}")
        if self.tolerance_frames < 0 or self.min_task_frames < 1:
            raise ValueError("CompletionRule: tolerance_frames must be ≥ 0 and min_task_frames ≥ 1")


@dataclass(frozen=True)
class _DemoEntry:
    """What the rule reads of one demonstration, computed once per episode."""

    episode: Any
    poses: Poses  # the demo's tool and object poses
    task_frames: np.ndarray  # (T,) bool: the demo meets its condition
    near_task_frames: np.ndarray  # (T,) bool: within the rule's tolerance of a task frame


class TaskCompletion:
    """The :class:`dexfuture.completion.CompletionJudge` of the registered tasks (by their verb)."""

    def __init__(self, rule: CompletionRule = CompletionRule()):
        self.rule = rule
        self._demo: OrderedDict[int, _DemoEntry] = OrderedDict()  # id(episode) → what the rule reads of its demo

    @staticmethod
    def _parts(episode: Any):
        if len(episode.entities) < 2:
            raise ValueError(f"episode of task {episode.task!r}: completion needs a tool and an object entity")
        return get_task_info(episode.task).completion_condition, episode.entities[0], episode.entities[1]

    @staticmethod
    def _demo_poses(episode: Any) -> Poses:
        return Poses.of(episode.frames["entity_pos"], episode.frames["entity_quat"])

    def _entry(self, episode: Any) -> _DemoEntry:
        hit = self._demo.get(id(episode))
        if hit is None or hit.episode is not episode:
            verb, tool, obj = self._parts(episode)
            demo = self._demo_poses(episode)
            task = task_events(verb, tool, obj, demo, demo)
            hit = self._demo[id(episode)] = _DemoEntry(episode, demo, task, dilate(task, self.rule.tolerance_frames))
            while len(self._demo) > CACHE_EPISODES:  # the episode is kept alive while cached, so its id is its own
                self._demo.popitem(last=False)
        self._demo.move_to_end(id(episode))
        return hit

    def demo_task_frames(self, episode: Any) -> np.ndarray:
        """``(T,)`` bool: the frames at which the demonstration itself meets its task's condition."""
        return self._entry(episode).task_frames

    def near_task_frames(self, episode: Any) -> np.ndarray:
        """``(T,)`` bool: the frames within ``tolerance_frames`` of one of the demo's task frames."""
        return self._entry(episode).near_task_frames

    def task_event_now(
        self, episodes: Any, frames: np.ndarray, entity_pos: np.ndarray, entity_quat: np.ndarray
    ) -> np.ndarray:
        """The per-step criterion (:class:`dexfuture.completion.StepCompletion`): ``(N,)`` bool."""
        out = np.zeros(len(episodes), bool)
        for i, episode in enumerate(episodes):
            entry = self._entry(episode)
            f = int(np.clip(frames[i], 0, len(entry.near_task_frames) - 1))
            if not entry.near_task_frames[f]:
                continue
            verb, tool, obj = self._parts(episode)
            pose = Poses.of(np.asarray(entity_pos[i])[None], np.asarray(entity_quat[i])[None])
            out[i] = bool(task_events(verb, tool, obj, pose, entry.poses, np.array([f]))[0])
        return out

    def judge(self, episode: Any, frames: np.ndarray, entity_pos: np.ndarray, entity_quat: np.ndarray) -> Completion:
        verb, tool, obj = self._parts(episode)
        entry = self._entry(episode)
        demo_mask = entry.task_frames
        frames = np.asarray(frames, dtype=np.int64)
        if frames.ndim != 1 or len(frames) != len(entity_pos):
            raise ValueError(
                f"judge: frames {frames.shape} and entity_pos {np.shape(entity_pos)} must have one row each"
            )
        if len(frames) == 0:
            return Completion(False, float("nan"), 0, verb)
        t_len = len(demo_mask)
        frames = np.clip(frames, 0, t_len - 1)
        sim = task_events(verb, tool, obj, Poses.of(entity_pos, entity_quat), entry.poses, frames)
        met = np.zeros(t_len, bool)
        met[frames[sim]] = True
        met = dilate(met, self.rule.tolerance_frames)  # a condition met within ± tol frames of a task frame counts
        window = np.arange(t_len) >= frames.min()
        task = demo_mask & window
        n = int(task.sum())
        if n < self.rule.min_task_frames:
            return Completion(True, float("nan"), n, verb)
        share = float((met & task).sum() / n)
        return Completion(share >= self.rule.min_share, share, n, verb)


def dilate(mask: np.ndarray, tol: int) -> np.ndarray:
    """``(T,)`` bool: true within ± ``tol`` frames of a true frame of ``mask``."""
    if not tol:
        return np.asarray(mask, bool)
    t_len = len(mask)
    c = np.concatenate([[0], np.cumsum(mask)])
    lo, hi = np.clip(np.arange(t_len) - tol, 0, t_len), np.clip(np.arange(t_len) + tol + 1, 0, t_len)
    return (c[hi] - c[lo]) > 0
