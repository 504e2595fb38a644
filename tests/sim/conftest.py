"""Shared by the env tests: a module's one-demo dataset, loaded as env episodes."""

from __future__ import annotations

import pytest

from dexfuture.data.demos.generate import iter_demos
from dexfuture.data.io import DatasetWriter, DemoDataset
from dexfuture.sim.entities import NUM_ANCHORS
from dexfuture.sim.env import EpisodeData, load_episodes


@pytest.fixture(scope="module")
def cut_bread_episode(tmp_path_factory) -> list[EpisodeData]:
    """Seed 0 of cut_bread (no RGB), one dataset per test module."""
    out = tmp_path_factory.mktemp("demos") / "demos"
    with DatasetWriter(out, entity_slots=4, num_anchors=NUM_ANCHORS, task_names=["cut_bread"]) as w:
        for frames, episode, meta, _ in iter_demos(["cut_bread"], 1, seed=0, render=False):
            w.add_episode(frames, episode, meta)
    return load_episodes(DemoDataset(out))


@pytest.fixture(scope="session")
def two_per_task_episodes(tmp_path_factory) -> list[EpisodeData]:
    """Seeds 1 and 2 of every task of the suite (no RGB), shared by the session: the structure and
    physics-backend tests (pour_mug's and stir_bowl's two demos draw different part counts)."""
    from dexfuture.data.tasks import registered_tasks

    tasks = list(registered_tasks())
    out = tmp_path_factory.mktemp("demos_all") / "demos"
    with DatasetWriter(out, entity_slots=4, num_anchors=NUM_ANCHORS, task_names=tasks) as w:
        for frames, episode, meta, _ in iter_demos(tasks, 2, seed=1, render=False):
            w.add_episode(frames, episode, meta)
    return load_episodes(DemoDataset(out))
