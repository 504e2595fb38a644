"""Env contract over every registered task, and exact resume of PPO training."""

import json

import numpy as np
import pytest

from dexfuture.data.dataset import DatasetWriter, DemoDataset
from dexfuture.data.demos.generate import iter_demos
from dexfuture.sim.entities import NUM_ANCHORS
from dexfuture.sim.env import ACTION_DIM, OBS_DIMS, EnvConfig, TrackingEnv, load_episodes
from dexfuture.sim.tasks import registered_tasks
from dexfuture.train.ppo.algorithm import PPOHyperParams
from dexfuture.train.ppo.runner import PPORunner, TrainConfig


@pytest.fixture(scope="module")
def suite_dataset(tmp_path_factory):
    out = tmp_path_factory.mktemp("suite") / "demos"
    tasks = registered_tasks()
    with DatasetWriter(out, entity_slots=4, num_anchors=NUM_ANCHORS, task_names=tasks) as w:
        for frames, episode, meta, _ in iter_demos(tasks, 1, seed=0, render=False):
            w.add_episode(frames, episode, meta)
    return out


def test_env_contract_every_task(suite_dataset):
    ds = DemoDataset(suite_dataset)
    for task in ds.task_names:
        env = TrackingEnv(load_episodes(ds, tasks=[task]), EnvConfig(num_envs=2, random_start=True, seed=1))
        obs = env.reset()
        assert {k: v.shape for k, v in obs.items()} == {k: (2, d) for k, d in OBS_DIMS.items()}
        rng = np.random.default_rng(0)
        ends = 0
        for _ in range(500):  # 2 envs × 500 steps = 1000 random-action env steps per task
            obs, rew, term, trunc, info = env.step(rng.uniform(-1, 1, size=(2, ACTION_DIM)))
            assert rew.shape == (2,) and np.all(np.isfinite(rew)), task
            assert all(np.all(np.isfinite(v)) for v in obs.values()), task
            assert not np.any(term & trunc)
            assert set(info["reward_terms"]) >= {"wrist_pos", "entity_pos", "tip_thumb", "finger_power"}
            ends += int((term | trunc).sum())
        assert ends > 0 and len(env.completed) == ends
        env.close()


def _train(data, out, iterations, resume=True):
    cfg = TrainConfig(data=str(data), out=str(out), arch="mlp", num_envs=4, horizon=8, iterations=iterations,
                      checkpoint_every=2, split="all", seed=3, ppo=PPOHyperParams(minibatch=16, epochs=2))  # fmt: skip
    return PPORunner(cfg, resume=resume).train(progress=False)


def test_resume_continues_identically(suite_dataset, tmp_path):
    straight = _train(suite_dataset, tmp_path / "a", 4)
    _train(suite_dataset, tmp_path / "b", 2)
    resumed = _train(suite_dataset, tmp_path / "b", 4)  # picks up at iteration 2
    assert [r["iteration"] for r in resumed] == [3, 4]
    for a, b in zip(straight[2:], resumed):
        for key in ("reward/total", "policy_loss", "value_loss", "approx_kl", "lr"):
            assert a[key] == b[key], key
    lines = (tmp_path / "b" / "metrics.jsonl").read_text().splitlines()
    assert len(lines) == 4 and "reward/entity_pos" in json.loads(lines[-1])


def test_pose_mode_wrist_holds_still(suite_dataset):
    """Zero pose-mode action keeps the wrist where it is (impedance evaluated per substep is stable)."""
    ds = DemoDataset(suite_dataset)
    env = TrackingEnv(load_episodes(ds, tasks=["cut_bread"]), EnvConfig(num_envs=1, wrist_action="pose"))
    env.reset()
    start = env.live_state().wrist_pos.copy()
    for _ in range(20):
        env.step(np.zeros((1, ACTION_DIM)))
    ang = np.linalg.norm(env.live_state().wrist_ang_vel, axis=-1)
    assert np.all(ang < 2.0), ang
    assert np.abs(env.live_state().wrist_pos - start).max() < 0.05
    with pytest.raises(ValueError, match="wrist_action"):
        TrackingEnv(load_episodes(ds, tasks=["cut_bread"]), EnvConfig(num_envs=1, wrist_action="joint"))
