"""The per-step observer of :func:`evaluate_policy`: it sees every step of each evaluation episode, the last
included (it runs right after the physics, before the env resets a finished env), and reading the state,
contacts included, leaves the metrics rows bit-identical."""

from __future__ import annotations

import mujoco
import numpy as np
import pytest
import torch

from dexfuture.data.demos.generate import iter_demos
from dexfuture.eval.rollout import EvalConfig, evaluate_policy
from dexfuture.sim.contacts import ContactReader
from dexfuture.sim.entities import EntitySpec
from dexfuture.sim.env import EnvConfig, EpisodeData
from dexfuture.sim.scene import Scene
from dexfuture.spec.layout import ACTION_DIM

TASK = "cut_bread"
LENGTHS = (16, 22)  # two short references: the episodes end at different steps


class ZeroPolicy:
    """Acts with zeros (the action base: the target); all the rollout needs of a policy."""

    def act(self, obs: dict[str, torch.Tensor], deterministic: bool = True) -> torch.Tensor:
        return torch.zeros(len(obs["proprio"]), ACTION_DIM)


@pytest.fixture(scope="module")
def episodes() -> list[EpisodeData]:
    frames, _, meta, _ = next(iter_demos([TASK], 1, seed=0, render=False))
    entities = [EntitySpec.from_json(e) for e in meta["entities"]]
    return [
        EpisodeData(i, TASK, {k: v[:n] for k, v in frames.items()}, entities, dict(meta)) for i, n in enumerate(LENGTHS)
    ]


def _evaluate(episodes, observe=None) -> list[dict]:
    return evaluate_policy(
        ZeroPolicy(), episodes, EvalConfig(episodes_per_task=len(episodes), num_envs=len(episodes)),
        env_config=EnvConfig(num_threads=1), observe=observe,
    )  # fmt: skip


def test_observer_sees_every_step_and_changes_nothing(episodes):
    plain = _evaluate(episodes)
    seen: dict[int, list[int]] = {}
    readers: dict[int, ContactReader] = {}
    depth: list[float] = []

    def observe(env_index: int, episode: EpisodeData, frame: int, scene: Scene, data: mujoco.MjData) -> None:
        assert episode is episodes[env_index]  # env i runs chosen episode i
        assert isinstance(scene, Scene) and isinstance(data, mujoco.MjData)
        seen.setdefault(episode.index, []).append(frame)
        reader = readers.setdefault(id(scene.model), ContactReader(scene))
        depth.append(reader.read(data).max_depth_m())  # mj_contactForce reads, never writes

    observed = _evaluate(episodes, observe)
    np.testing.assert_equal(observed, plain)  # bit-identical rows (NaN == NaN)
    assert len(plain) == len(episodes)
    for row in plain:
        assert seen[row["episode"]] == list(range(1, row["steps"] + 1)), row
    assert np.all(np.isfinite(depth))
