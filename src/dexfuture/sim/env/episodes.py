"""Reference episodes, their references gathered for a whole batch at once, and the episode sampler."""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from dexfuture.sim.entities import EntitySpec
from dexfuture.sim.env.config import EnvConfig
from dexfuture.targets import Reference


@dataclass
class EpisodeData:
    """One reference episode: frames (no RGB), entity specs and the dataset's per-episode metadata."""

    index: int
    task: str
    frames: dict[str, np.ndarray]
    entities: list[EntitySpec]
    meta: dict

    @property
    def length(self) -> int:
        return len(self.frames["wrist_pos"])

    @staticmethod
    def from_dataset(dataset, index: int) -> EpisodeData:
        """Episode ``index`` of a dataset (anything with ``frame_fields``, ``episodes`` and ``episode(i, fields)``,
        e.g. :class:`dexfuture.data.io.DemoDataset`)."""
        fields = [f for f in dataset.frame_fields if f != "rgb"]
        meta = dataset.episodes[index]
        frames = dataset.episode(index, fields=fields)
        return EpisodeData(index, meta["task"], frames, [EntitySpec.from_json(e) for e in meta["entities"]], meta)


def load_episodes(dataset, *, split: str | None = None, tasks: Sequence[str] | None = None) -> list[EpisodeData]:
    idx = dataset.episode_indices(split=split, tasks=list(tasks) if tasks else None)
    if not idx:
        raise ValueError(f"{dataset.path}: no episodes for split={split!r}, tasks={tasks}")
    return [EpisodeData.from_dataset(dataset, i) for i in idx]


class ReferenceBank:
    """Every episode's :class:`Reference` (entity fields gathered per hand), concatenated over time, so the
    references of N envs at N frames are one fancy index per field instead of N × fields lookups."""

    def __init__(self, episodes: Sequence[EpisodeData]):
        refs = [Reference.from_frames(ep.frames).to_dict() for ep in episodes]
        self.lengths = np.array([ep.length for ep in episodes], dtype=np.int64)
        self.offsets = np.concatenate([[0], np.cumsum(self.lengths)[:-1]]).astype(np.int64)
        self.fields = {k: np.concatenate([r[k] for r in refs]) for k in Reference.fields()}

    def gather(self, episode: np.ndarray, frame: np.ndarray) -> Reference:
        """Reference at per-env ``frame (N,)`` of per-env ``episode (N,)``, each clamped to its episode's end."""
        episode = np.asarray(episode)
        rows = self.offsets[episode] + np.minimum(np.asarray(frame), self.lengths[episode] - 1)
        return Reference.trusted(**{k: v[rows] for k, v in self.fields.items()})


class EpisodeSampler:
    """Which episode a new env episode replays and where in it it starts.

    Tasks are drawn uniformly over episodes, or (``task_sampling="failure"``) ∝ 1 − running SR of the task +
    ``failure_floor``, then uniformly within the task; with ``random_start`` the start frame is uniform over
    the episode minus ``start_margin`` frames (frame 0 with probability ``first_frame_start``). All draws use
    the env's one ``rng`` in a fixed order, so a restored RNG state replays the same episodes.
    """

    def __init__(self, episodes: Sequence[EpisodeData], config: EnvConfig, rng: np.random.Generator):
        self.config = config
        self.rng = rng
        self.tasks = sorted({ep.task for ep in episodes})
        self.task_of_episode = np.array([self.tasks.index(ep.task) for ep in episodes])
        self.lengths = np.array([ep.length for ep in episodes], dtype=np.int64)
        self.task_success = np.full(len(self.tasks), 0.5)  # running success rate per task

    def task_probs(self) -> np.ndarray:
        """(num_tasks,) probability that a new episode is of each task."""
        if self.config.task_sampling == "uniform":
            return np.bincount(self.task_of_episode, minlength=len(self.tasks)) / len(self.task_of_episode)
        weight = 1.0 - self.task_success + self.config.failure_floor
        return weight / weight.sum()

    def episode(self) -> int:
        if self.config.task_sampling == "uniform":
            return int(self.rng.integers(0, len(self.task_of_episode)))
        task = self.rng.choice(len(self.tasks), p=self.task_probs())
        members = np.flatnonzero(self.task_of_episode == task)
        return int(members[self.rng.integers(0, len(members))])

    def start_frame(self, episode: int) -> int:
        cfg, length = self.config, int(self.lengths[episode])
        start = 0
        if cfg.random_start and length > cfg.start_margin + 1:
            start = int(self.rng.integers(0, length - cfg.start_margin))
            if cfg.first_frame_start > 0 and self.rng.random() < cfg.first_frame_start:
                start = 0
        return start

    def record(self, episode: int, success: bool) -> None:
        """A finished episode moves its task's running success rate."""
        k = self.task_of_episode[episode]
        self.task_success[k] += self.config.failure_ema * (float(success) - self.task_success[k])
