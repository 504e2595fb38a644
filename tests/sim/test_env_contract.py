"""Pins of the tracking env's step contract (DESIGN §6, ``spec/vec_env.py``), through public names only.

Episode ends: success is truncation exactly ``SUCCESS_MARGIN_STEPS`` before the end of the reference
(and agrees with :class:`EpisodeMetrics`), failure is termination only, an unstable state is terminated
with zero reward and reset, ``final_obs`` is the observation that ended the episode. The reward is the
sum of the logged terms.
"""

from __future__ import annotations

import mujoco
import numpy as np
import pytest

from dexfuture.control.target_sources import make_target_source
from dexfuture.metrics import ERROR_SHAPES, GRACE_STEPS, SUCCESS_MARGIN_STEPS, EpisodeMetrics, FailureThresholds
from dexfuture.sim.env import EnvConfig, EpisodeData, TrackingEnv
from dexfuture.spec.layout import ACTION_DIM, PRIVILEGED, PROPRIO
from dexfuture.targets import split_target

TASK = "cut_bread"
MAX_REWARD = 25.2  # 2 hands · Σ w of DESIGN §6


@pytest.fixture(scope="module")
def episodes(cut_bread_episode) -> list[EpisodeData]:
    return cut_bread_episode


def make_env(episodes, num_envs: int = 1, source: str = "demo", **overrides) -> TrackingEnv:
    cfg = EnvConfig(num_envs=num_envs, num_threads=1, thresholds="test", **overrides)
    return TrackingEnv(episodes, cfg, make_target_source(source))


def ended_rows(env: TrackingEnv, info: dict) -> list[dict]:
    """Metrics rows of the episodes that ended at this step: ``info["episodes"]`` (VecEnv contract)
    where the env provides it, else drained from ``env.completed``."""
    rows = info.get("episodes")
    if rows is not None:
        return list(rows)
    rows = list(env.completed)
    env.completed.clear()
    return rows


def progress(obs: dict, hand: int = 0) -> np.ndarray:
    return obs["privileged"][:, PRIVILEGED.slice("progress", hand)][:, 0]


def prev_action(obs: dict) -> np.ndarray:
    return np.concatenate([obs["proprio"][:, PROPRIO.slice("prev_action", h)] for h in (0, 1)], axis=-1)


def finite(obs: dict) -> bool:
    return all(np.all(np.isfinite(v)) for v in obs.values())


# small residual action: tracking stays good, and it shows up in the observation's prev_action
TINY = 1e-3 * np.sin(np.arange(ACTION_DIM))[None]


@pytest.mark.parametrize("random_start", [False, True], ids=["frame0", "random_start"])
def test_tracked_episode_succeeds_truncated_exactly_at_the_margin(episodes, random_start):
    """A tracked episode ends at step ``length − 1 − SUCCESS_MARGIN_STEPS − start``: truncated (not
    terminated), ``succeeded``; its row says success like :meth:`EpisodeMetrics.finish`; ``final_obs``
    is the observation at the final frame, the returned one the next episode's first."""
    env = make_env(episodes, random_start=random_start, seed=4, start_margin=60)
    obs = env.reset()
    length = episodes[0].length
    start = int(env.frame[0])
    assert (start > 0) == random_start
    assert progress(obs)[0] == pytest.approx(start / (length - 1))
    expect_steps = length - 1 - SUCCESS_MARGIN_STEPS - start
    for step in range(1, expect_steps + 1):
        obs, rew, term, trunc, info = env.step(TINY)
        rows = ended_rows(env, info)
        assert not term[0], f"failed at step {step}"
        if step < expect_steps:
            assert not trunc[0] and not rows, f"ended early at step {step} of {expect_steps}"
            assert int(env.frame[0]) == start + step
            assert 0.0 < rew[0] <= MAX_REWARD
    assert trunc[0] and info["succeeded"][0]
    assert not info["failed"][0] and not info["timed_out"][0] and not info["unstable"][0]
    assert len(rows) == 1 and rows[0]["success"] is True and rows[0]["task"] == TASK
    assert rows[0]["steps"] == expect_steps and rows[0]["failed_at"] is None
    # the env's success flag is the metrics' own rule, not a private copy of it
    m = EpisodeMetrics(1, FailureThresholds.test())
    for _ in range(rows[0]["steps"]):
        m.update({k: np.zeros((1,) + s) for k, s in ERROR_SHAPES.items()})
    finish = m.finish(reached_step=expect_steps, ref_length=length - start)
    assert rows[0]["success"] == bool(finish["success"][0])
    one_short = EpisodeMetrics(1).finish(reached_step=expect_steps - 1, ref_length=length - start)
    assert not one_short["success"][0]  # ending one step earlier would not have been a success

    # final_obs: the observation at the last frame (progress, last action, the reference one frame on)
    final = info["final_obs"]
    end_frame = length - 1 - SUCCESS_MARGIN_STEPS
    assert finite(final)
    for h in (0, 1):
        assert progress(final, h)[0] == pytest.approx(end_frame / (length - 1))
    np.testing.assert_allclose(prev_action(final)[0], TINY[0], atol=1e-7)
    blocks = split_target(final["target"][0])
    look = min(end_frame + env.config.lookahead, length - 1)
    np.testing.assert_allclose(blocks["wrist_lin_vel"], episodes[0].frames["wrist_lin_vel"][look], atol=1e-6)
    np.testing.assert_allclose(blocks["tip_entity_dist"], episodes[0].frames["tip_entity_dist"][look], atol=1e-6)
    # ... and the returned observation is the fresh episode's
    new_start = int(env.frame[0])
    assert new_start < end_frame
    assert progress(obs)[0] == pytest.approx(new_start / (length - 1))
    np.testing.assert_array_equal(prev_action(obs)[0], 0.0)
    fresh_look = split_target(obs["target"][0])["wrist_lin_vel"]
    np.testing.assert_allclose(fresh_look, episodes[0].frames["wrist_lin_vel"][new_start + 1], atol=1e-6)
    env.close()


def test_saturated_action_fails_terminated_not_truncated(episodes):
    """Full-scale action throws the hands off the reference: terminated only, after the grace steps."""
    env = make_env(episodes)
    env.reset()
    step = 0
    while step < 60:
        obs, rew, term, trunc, info = env.step(np.ones((1, ACTION_DIM)))
        step += 1
        rows = ended_rows(env, info)
        assert np.all(np.isfinite(rew)) and finite(obs)
        if term[0] or trunc[0]:
            break
    else:
        pytest.fail("a saturated action did not end the episode in 60 steps")
    assert term[0] and not trunc[0], (term, trunc)
    assert info["failed"][0] and not info["succeeded"][0] and not info["timed_out"][0]
    assert not info["unstable"][0]
    assert step >= GRACE_STEPS + 1  # step indices 0..7 cannot fail
    assert len(rows) == 1 and rows[0]["success"] is False and rows[0]["failed_at"] == step - 1
    assert progress(obs)[0] == 0.0 and int(env.frame[0]) == 0  # reset to a fresh episode
    env.close()


def _entity_qpos_adr(data: mujoco.MjData, position: np.ndarray) -> int:
    """qpos address of the free joint whose body sits nearest ``position`` (the entity's reference)."""
    m = data.model
    free = [j for j in range(m.njnt) if m.jnt_type[j] == mujoco.mjtJoint.mjJNT_FREE]
    adr = [int(m.jnt_qposadr[j]) for j in free]
    dist = [np.linalg.norm(data.qpos[a : a + 3] - position) for a in adr]
    assert min(dist) < 0.02, dist
    return adr[int(np.argmin(dist))]


@pytest.mark.parametrize("slot", [0, 1], ids=["tool", "object"])
def test_entity_moved_off_its_reference_fails(episodes, slot):
    """Teleport an entity 30 cm up after the grace period: the next step fails (terminated, not
    truncated) — the entity criterion of each hand is checked."""
    env = make_env(episodes, num_envs=2)
    env.reset()
    for _ in range(GRACE_STEPS):
        _, _, term, trunc, info = env.step(np.zeros((2, ACTION_DIM)))
        assert not np.any(term | trunc)
    data = env.sim.datas[0]
    ref_pos = episodes[0].frames["entity_pos"][int(env.frame[0]), slot]
    a = _entity_qpos_adr(data, ref_pos)
    data.qpos[a + 2] += 0.3
    mujoco.mj_forward(data.model, data)
    _, rew, term, trunc, info = env.step(np.zeros((2, ACTION_DIM)))
    rows = ended_rows(env, info)
    np.testing.assert_array_equal(term, [True, False])
    np.testing.assert_array_equal(trunc, [False, False])
    assert info["failed"][0] and not info["unstable"][0]
    assert len(rows) == 1 and rows[0]["success"] is False and rows[0]["failed_at"] == GRACE_STEPS
    assert np.all(np.isfinite(rew))
    env.close()


def _entity_dof_adr(data: mujoco.MjData, slot: int, episode: EpisodeData, frame: int) -> int:
    m = data.model
    qadr = _entity_qpos_adr(data, episode.frames["entity_pos"][frame, slot])
    (j,) = [j for j in range(m.njnt) if m.jnt_type[j] == mujoco.mjtJoint.mjJNT_FREE and m.jnt_qposadr[j] == qadr]
    return int(m.jnt_dofadr[j])


def _check_unstable_step(env, fresh, episodes, at_step, obs, rew, term, trunc, info):
    """Env 0 was made unstable before this step, env 1 was left alone."""
    rows = ended_rows(env, info)
    np.testing.assert_array_equal(info["unstable"], [True, False])
    np.testing.assert_array_equal(term, [True, False])
    np.testing.assert_array_equal(trunc, [False, False])
    assert info["failed"][0] and not info["succeeded"][0]
    assert rew[0] == 0.0 and 0.0 < rew[1] <= MAX_REWARD
    assert finite(obs)
    assert all(np.all(np.isfinite(v)) for v in info.get("final_obs", {}).values())
    assert all(np.isfinite(v) for v in info["reward_terms"].values())
    assert len(rows) == 1 and rows[0]["success"] is False and rows[0].get("unstable", True)
    # env 0 restarted: its observation is a fresh episode's first; env 1 went on
    assert int(env.frame[0]) == 0 and int(env.frame[1]) == at_step
    for k in obs:
        np.testing.assert_allclose(obs[k][0], fresh[k][0], atol=1e-5, err_msg=k)
    assert progress(obs)[1] == pytest.approx(at_step / (episodes[0].length - 1))
    # and both keep running normally
    obs, rew, term, trunc, info = env.step(np.zeros((2, ACTION_DIM)))
    assert not np.any(info["unstable"]) and np.all(rew > 0) and finite(obs)


@pytest.mark.parametrize("slot", [0, 1], ids=["tool", "object"])
@pytest.mark.parametrize("at_step", [3, GRACE_STEPS + 4], ids=["in_grace", "after_grace"])
def test_exploding_entity_is_unstable_terminated_with_zero_reward_and_reset(episodes, slot, at_step):
    """An entity shot off at 1000 m/s before a step: that env (only) is unstable and terminated — also
    inside the grace period, where no failure can end it — earns 0, every observation is finite, and
    the next observation is a fresh episode's first."""
    env = make_env(episodes, num_envs=2)
    fresh = make_env(episodes, num_envs=2).reset()
    env.reset()
    for _ in range(at_step - 1):
        env.step(np.zeros((2, ACTION_DIM)))
    data = env.sim.datas[0]
    data.qvel[_entity_dof_adr(data, slot, episodes[0], int(env.frame[0])) + 2] = 1e3
    out = env.step(np.zeros((2, ACTION_DIM)))
    _check_unstable_step(env, fresh, episodes, at_step, *out)
    env.close()


@pytest.mark.parametrize("how", ["nan_qpos", "huge_qvel"])
def test_nan_or_huge_velocity_is_unstable_not_silently_reset(episodes, how):
    """NaN in qpos or 1e6 on every velocity: MuJoCo resets the MjData to the model's default pose inside
    mj_step (and only warns); the env must still report that episode unstable (terminated, reward 0),
    not track on from qpos0 with its reward."""
    env = make_env(episodes, num_envs=2)
    fresh = make_env(episodes, num_envs=2).reset()
    env.reset()
    at_step = 3
    for _ in range(at_step - 1):
        env.step(np.zeros((2, ACTION_DIM)))
    data = env.sim.datas[0]
    if how == "nan_qpos":
        data.qpos[3] = np.nan
    else:
        data.qvel[:] = 1e6
    out = env.step(np.zeros((2, ACTION_DIM)))
    _check_unstable_step(env, fresh, episodes, at_step, *out)
    env.close()


@pytest.mark.parametrize("source", ["demo", "none"])
def test_reward_is_the_sum_of_its_terms(episodes, source):
    """One env: the reward returned equals the sum of ``info["reward_terms"]`` every step; with two
    envs the terms are the means over envs, so they sum to the mean reward."""
    env = make_env(episodes, source=source)
    env.reset()
    rng = np.random.default_rng(0)
    for _ in range(25):
        _, rew, term, trunc, info = env.step(rng.uniform(-0.1, 0.1, size=(1, ACTION_DIM)))
        assert rew.shape == (1,)
        assert rew[0] == pytest.approx(sum(info["reward_terms"].values()), rel=1e-5)
        assert 0.0 < rew[0] <= MAX_REWARD
    env.close()
    env = make_env(episodes, num_envs=2, random_start=True, seed=2)
    env.reset()
    for _ in range(10):
        _, rew, term, trunc, info = env.step(rng.uniform(-0.1, 0.1, size=(2, ACTION_DIM)))
        assert float(rew.mean()) == pytest.approx(sum(info["reward_terms"].values()), rel=1e-5)
    env.close()


def test_good_tracking_earns_more_than_bad(episodes):
    """Following the demo (a = 0) earns most of the maximum reward; a saturated action much less."""
    env = make_env(episodes, num_envs=2)
    env.reset()
    action = np.zeros((2, ACTION_DIM))
    action[1] = 1.0
    totals = np.zeros(2)
    for _ in range(GRACE_STEPS):
        _, rew, _, _, _ = env.step(action)
        totals += rew
    assert totals[0] / GRACE_STEPS > 0.5 * MAX_REWARD
    assert totals[1] < 0.8 * totals[0]
    env.close()


@pytest.mark.parametrize("timing", ["clock", "aligned"])
def test_get_state_set_state_replays_identically(episodes, timing):
    env = make_env(episodes, num_envs=2, random_start=True, seed=7, judge_timing=timing)
    env.reset()
    rng = np.random.default_rng(1)
    for _ in range(5):
        env.step(rng.uniform(-0.3, 0.3, size=(2, ACTION_DIM)))
    state = env.get_state()
    actions = rng.uniform(-0.3, 0.3, size=(6, 2, ACTION_DIM))
    first = [env.step(a)[:4] for a in actions]
    env.set_state(state)
    again = [env.step(a)[:4] for a in actions]
    for (o1, r1, te1, tr1), (o2, r2, te2, tr2) in zip(first, again):
        np.testing.assert_array_equal(r1, r2)
        np.testing.assert_array_equal(te1, te2)
        np.testing.assert_array_equal(tr1, tr2)
        for k in o1:
            np.testing.assert_array_equal(o1[k], o2[k])
    env.close()


class _RecordingJudge:
    """A completion judge that keeps what the env hands it and answers ``verdict``."""

    def __init__(self, verdict: bool):
        self.verdict = verdict
        self.calls: list[tuple] = []

    def judge(self, episode, frames, entity_pos, entity_quat):
        from dexfuture.completion import Completion

        self.calls.append((episode, np.array(frames), np.array(entity_pos), np.array(entity_quat)))
        return Completion(self.verdict, 1.0 if self.verdict else 0.25, 50, "test")


@pytest.mark.parametrize("verdict", [True, False])
def test_success_is_survival_and_the_injected_completion(episodes, verdict):
    """The env records the simulated tool/object poses of every step and hands them, with the reference
    frames they stand for, to the judge; the row's success = survived and completed."""
    judge = _RecordingJudge(verdict)
    cfg = EnvConfig(num_envs=1, num_threads=1, thresholds="test")
    env = TrackingEnv(episodes, cfg, make_target_source("demo"), completion=judge)
    env.reset()
    poses = []
    expect_steps = episodes[0].length - 1 - SUCCESS_MARGIN_STEPS
    for _ in range(expect_steps):
        live = None
        _, _, _, trunc, info = env.step(TINY)
        if not trunc[0]:
            live = env.live_state()
            poses.append(live.entity_pos[0].copy())
    rows = ended_rows(env, info)
    assert len(rows) == 1 and rows[0]["survived"] is True
    assert rows[0]["completed"] is verdict and rows[0]["success"] is verdict
    assert rows[0]["completion_share"] == (1.0 if verdict else 0.25)
    (episode, frames, pos, quat), = judge.calls
    assert episode is episodes[0]
    np.testing.assert_array_equal(frames, np.arange(1, expect_steps + 1))
    assert pos.shape == (expect_steps, 2, 3) and quat.shape == (expect_steps, 2, 4)
    np.testing.assert_array_equal(pos[: len(poses)], np.array(poses))  # the live poses of each step, in order
    env.close()


def test_without_a_judge_completion_is_not_claimed(episodes):
    env = make_env(episodes)
    env.reset()
    for _ in range(episodes[0].length):
        _, _, term, trunc, info = env.step(TINY)
        if term[0] or trunc[0]:
            break
    (row,) = ended_rows(env, info)
    assert row["completed"] is None and row["success"] == row["survived"]
    env.close()
