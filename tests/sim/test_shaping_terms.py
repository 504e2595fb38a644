"""The env's two optional shaping terms (issue 12): ``contact_kept`` (the missing-contact rule, made dense)
and ``task_event`` (the completion criterion, per step), computed against the judged demo frame."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from dexfuture.completion import Completion
from dexfuture.control.target_sources import make_target_source
from dexfuture.data.completion import TaskCompletion
from dexfuture.sim.env import EnvConfig, EpisodeData, TrackingEnv
from dexfuture.sim.reward import RewardConfig, contact_lost_share
from dexfuture.spec.layout import ACTION_DIM


@pytest.fixture(scope="module")
def episodes(cut_bread_episode) -> list[EpisodeData]:
    return cut_bread_episode


def _config(**reward) -> EnvConfig:
    return EnvConfig(num_envs=2, num_threads=1, thresholds="test", reward=replace(RewardConfig(), **reward))


def test_the_terms_are_what_the_env_state_says(episodes):
    """Over 120 steps of zero-residual cut_bread (2 envs): the contact term is −w · the lost share of the
    step's distances, the task term w at the steps the judge's per-step criterion holds (the knife on
    the loaf through the cut), and the other terms are unchanged by switching them on."""
    judge = TaskCompletion()
    env = TrackingEnv(episodes, _config(contact_kept=(3.0, 150.0), task_event=2.0), make_target_source("demo"),
                      completion=judge)  # fmt: skip
    plain = TrackingEnv(episodes, _config(), make_target_source("demo"), completion=TaskCompletion())
    env.reset()
    plain.reset()
    events, contact = [], []
    try:
        for _ in range(120):
            _, r, term, trunc, info = env.step(np.zeros((2, ACTION_DIM)))
            _, r0, *_ = plain.step(np.zeros((2, ACTION_DIM)))
            if term.any() or trunc.any():
                break
            live = env.state.live_state()
            ref = env.demo_reference(env.judged_frame)
            lost = contact_lost_share(ref.tip_entity_dist, env.state.tip_entity_distances(), 150.0).sum(-1)
            now = judge.task_event_now([env.episodes[int(e)] for e in env.episode_of_env], env.judged_frame,
                                       live.entity_pos, live.entity_quat)  # fmt: skip
            assert info["reward_terms"]["contact_kept"] == pytest.approx(float(np.mean(-3.0 * lost)))
            assert info["reward_terms"]["task_event"] == pytest.approx(float(np.mean(2.0 * now)))
            np.testing.assert_allclose(r - r0, -3.0 * lost + 2.0 * now, atol=1e-4)  # the same physics beside it
            events.append(now)
            contact.append(lost)
    finally:
        env.close()
        plain.close()
    events = np.array(events)
    assert len(events) == 120 and events.any(), "the floor's knife reaches the loaf within 2 s"
    assert np.all(np.array(contact) >= 0.0)


def test_the_task_term_needs_a_per_step_judge(episodes):
    class EpisodeOnly:  # a CompletionJudge without the per-step form
        def judge(self, episode, frames, entity_pos, entity_quat):
            return Completion(True, 1.0, 0, "any")

    env = TrackingEnv(episodes, _config(task_event=1.0), make_target_source("demo"), completion=EpisodeOnly())
    env.reset()
    try:
        with pytest.raises(ValueError, match="task_event needs a completion judge with a per-step criterion"):
            env.step(np.zeros((2, ACTION_DIM)))
    finally:
        env.close()
