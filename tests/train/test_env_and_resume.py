"""Env contract over every registered task, and exact resume of PPO training."""

import json

import numpy as np
import pytest

from dexfuture.control.target_sources import make_target_source
from dexfuture.data.demos.generate import iter_demos
from dexfuture.data.io import DatasetWriter, DemoDataset
from dexfuture.data.tasks import registered_tasks
from dexfuture.models.checkpoint import load_policy
from dexfuture.sim.entities import NUM_ANCHORS
from dexfuture.sim.env import EnvConfig, TrackingEnv, load_episodes
from dexfuture.spec.layout import ACTION_DIM, OBS_DIMS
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


@pytest.mark.slow
def test_env_contract_every_task(suite_dataset):
    ds = DemoDataset(suite_dataset)
    for k, task in enumerate(ds.task_names):
        wrist = ("pose", "force")[k % 2]  # both wrist drives, every code path of the action
        cfg = EnvConfig(num_envs=2, random_start=True, seed=1, wrist_action=wrist)
        env = TrackingEnv(load_episodes(ds, tasks=[task]), cfg, make_target_source("demo"))
        obs = env.reset()
        assert {k: v.shape for k, v in obs.items()} == {k: (2, d) for k, d in OBS_DIMS.items()}
        rng = np.random.default_rng(0)
        ends, rows = 0, []
        for _ in range(1000):  # 1000 random-action control steps per task (2 envs)
            obs, rew, term, trunc, info = env.step(rng.uniform(-1, 1, size=(2, ACTION_DIM)))
            assert rew.shape == (2,) and np.all(np.isfinite(rew)), task
            assert all(np.all(np.isfinite(v)) for v in obs.values()), task
            assert not np.any(term & trunc)
            assert set(info["reward_terms"]) >= {"wrist_pos", "entity_pos", "tip_thumb", "finger_power"}
            ends += int((term | trunc).sum())
            rows += info["episodes"]
        assert ends > 0 and len(rows) == ends
        env.close()


def _train(data, out, iterations, resume=True, max_log_std=-2.05, arch="mlp", precision="fp32", **more):
    # failure-weighted task sampling and frame-0 starts: their state (per-task success) must resume too;
    # the log-std ceiling (below the initial -2) is applied at start, after each update and on resume
    cfg = TrainConfig(data=str(data), out=str(out), arch=arch, num_envs=4, horizon=8, iterations=iterations,
                      checkpoint_every=2, split="all", seed=3,
                      ppo=PPOHyperParams(minibatch=16, epochs=2, max_log_std=max_log_std, precision=precision),
                      env={"task_sampling": "failure", "first_frame_start": 0.3, **more.pop("env", {})},
                      **more)  # fmt: skip
    return PPORunner(cfg, resume=resume).train(progress=False)


@pytest.mark.parametrize("arch, precision", [("mlp", "fp32"), ("linktf", "bf16")])
def test_resume_continues_identically(suite_dataset, tmp_path, arch, precision):
    """Exact resume, also for a bf16 run (bf16 rollouts and updates are deterministic too)."""
    straight = _train(suite_dataset, tmp_path / "a", 4, arch=arch, precision=precision)
    _train(suite_dataset, tmp_path / "b", 2, arch=arch, precision=precision)
    resumed = _train(suite_dataset, tmp_path / "b", 4, arch=arch, precision=precision)  # picks up at iteration 2
    assert [r["iteration"] for r in resumed] == [3, 4]
    for a, b in zip(straight[2:], resumed):
        for key in ("reward/total", "policy_loss", "value_loss", "approx_kl", "lr"):
            assert a[key] == b[key], key
        assert {k: v for k, v in a.items() if k.startswith("task_prob/")} == {
            k: v for k, v in b.items() if k.startswith("task_prob/")}
    assert any(k.startswith("task_prob/") for k in resumed[-1])
    lines = (tmp_path / "b" / "metrics.jsonl").read_text().splitlines()
    assert len(lines) == 4 and "reward/entity_pos" in json.loads(lines[-1])


def test_max_log_std_lowers_the_noise_of_a_resumed_run(suite_dataset, tmp_path):
    first = _train(suite_dataset, tmp_path / "r", 2, max_log_std=None)
    assert all(r["action_std"] > np.exp(-2.05) for r in first)  # init -2, no ceiling
    resumed = _train(suite_dataset, tmp_path / "r", 4, max_log_std=-3.0)
    assert [r["iteration"] for r in resumed] == [3, 4]
    assert all(r["action_std"] <= np.exp(-3.0) + 1e-6 for r in resumed)  # the rollouts already ran below it
    policy = load_policy(tmp_path / "r" / "checkpoints" / "iter_000004" / "policy")
    assert float(policy.log_std.detach().max()) <= -3.0


def test_anneal_lowers_the_log_std_ceiling_and_tightens_the_contact_margin_and_resumes_exactly(
    suite_dataset, tmp_path
):
    """Iterations 1 → 3: log-std ceiling -2 (the largest initial) → -3, training margin 3 cm → 1 cm; the
    fingers start at their own, lower std; a resume at iteration 2 continues the same schedule."""
    from dexfuture.spec.layout import ACTION, HAND_ACTION_DIM
    from dexfuture.train.ppo.schedule import Anneal

    kw = {"max_log_std": None, "anneal": Anneal(1, 3, final_max_log_std=-3.0, final_contact_margin_m=0.01),
          "policy": {"init_log_std_fingers": -3.5}, "env": {"train_contact_margin_m": 0.03}}  # fmt: skip
    straight = _train(suite_dataset, tmp_path / "a", 4, **kw)
    np.testing.assert_allclose([r["anneal/max_log_std"] for r in straight], [-2.0, -2.0, -2.5, -3.0])
    np.testing.assert_allclose([r["anneal/contact_margin_m"] for r in straight], [0.03, 0.03, 0.02, 0.01])
    policy = load_policy(tmp_path / "a" / "checkpoints" / "iter_000004" / "policy")
    log_std = policy.log_std.detach().numpy().reshape(2, HAND_ACTION_DIM)
    assert log_std.max() <= -3.0 + 1e-6
    joints = ACTION.index("joints")
    assert np.all(log_std[:, joints] < -3.2)  # the fingers kept their lower start (PPO moves it a little)
    _train(suite_dataset, tmp_path / "b", 2, **kw)
    resumed = _train(suite_dataset, tmp_path / "b", 4, **kw)
    assert [r["iteration"] for r in resumed] == [3, 4]
    for a, b in zip(straight[2:], resumed):
        for key in ("reward/total", "policy_loss", "approx_kl", "anneal/max_log_std", "anneal/contact_margin_m"):
            assert a[key] == b[key], key


def test_anneal_refuses_a_window_without_final_values_and_the_reverse():
    from dexfuture.train.ppo.schedule import Anneal

    with pytest.raises(ValueError, match="iteration window"):
        Anneal(final_max_log_std=-3.0)
    with pytest.raises(ValueError, match="start < end"):
        Anneal(5, 3, final_max_log_std=-3.0)
    a = Anneal(10, 20, final_contact_margin_m=0.01)
    assert a.value(0.03, 0.01, 5) == 0.03 and a.value(0.03, 0.01, 15) == pytest.approx(0.02)
    assert a.value(0.03, 0.01, 99) == 0.01 and a.value(-2.0, None, 15) == -2.0


def test_failure_weighted_task_sampling_and_frame0_starts(suite_dataset):
    ds = DemoDataset(suite_dataset)
    episodes = load_episodes(ds)
    cfg = EnvConfig(num_envs=1, random_start=True, task_sampling="failure", first_frame_start=0.25, seed=5)
    env = TrackingEnv(episodes, cfg, make_target_source("demo"))
    env.task_success[:] = 1.0
    env.task_success[env.tasks.index("stir_bowl")] = 0.0  # the one failing task gets (1 + floor) / (n·floor + 1)
    probs = env.task_sampling_probs()
    floor = cfg.failure_floor
    assert probs["stir_bowl"] == pytest.approx((1 + floor) / (len(env.tasks) * floor + 1))
    assert sum(probs.values()) == pytest.approx(1.0)
    drawn = [episodes[env.sampler.episode()].task for _ in range(4000)]
    assert drawn.count("stir_bowl") / len(drawn) == pytest.approx(probs["stir_bowl"], abs=0.03)
    starts = []
    for _ in range(200):
        env._reset_envs(np.array([0]))
        starts.append(int(env.start_frame[0]))
    frac0 = np.mean(np.array(starts) == 0)
    assert 0.15 < frac0 < 0.35, frac0  # 0.25 asked; uniform starts alone land on frame 0 < 1 % of the time
    # finished episodes move their task's running success rate toward 0 / 1
    env.task_success[:] = 0.5
    before = env.task_success.copy()
    done_tasks = set()
    for _ in range(40):
        info = env.step(np.ones((1, ACTION_DIM)))[4]  # a saturated action fails fast
        done_tasks |= {row["task"] for row in info["episodes"]}
    assert done_tasks and any(env.task_success[env.tasks.index(t)] < before[env.tasks.index(t)] for t in done_tasks)
    with pytest.raises(ValueError, match="task_sampling"):
        EnvConfig(task_sampling="hard")
    with pytest.raises(ValueError, match="first_frame_start"):
        EnvConfig(first_frame_start=1.5)
    env.close()


def test_pose_mode_wrist_holds_still(suite_dataset):
    """Base "current": zero action keeps the wrist where it is (the impedance drive is stable)."""
    ds = DemoDataset(suite_dataset)
    env = TrackingEnv(load_episodes(ds, tasks=["cut_bread"]), EnvConfig(num_envs=1, action_base="current"),
                      make_target_source("demo"))
    env.reset()
    start = env.live_state().wrist_pos.copy()
    for _ in range(20):
        env.step(np.zeros((1, ACTION_DIM)))
    ang = np.linalg.norm(env.live_state().wrist_ang_vel, axis=-1)
    assert np.all(ang < 2.0), ang
    assert np.abs(env.live_state().wrist_pos - start).max() < 0.01
    with pytest.raises(ValueError, match="wrist_action"):
        TrackingEnv(load_episodes(ds, tasks=["cut_bread"]), EnvConfig(num_envs=1, wrist_action="joint"),
                    make_target_source("demo"))
    with pytest.raises(ValueError, match="action_base"):
        EnvConfig(action_base="demo")


def test_target_base_zero_action_commands_the_next_reference(suite_dataset):
    """Base "target": a = 0 sends the wrist goal to the target's next wrist pose and the fingers to its
    joint angles plus the grasp squeeze; a residual moves them by the configured scales; with no target
    the same action falls back to holding (delta) — the no-target policy gets no free tracking."""
    ds = DemoDataset(suite_dataset)
    episodes = load_episodes(ds, tasks=["stir_bowl"])
    env = TrackingEnv(episodes, EnvConfig(num_envs=2, seed=3), make_target_source("demo"))
    env.reset()
    a = np.zeros((2, ACTION_DIM))
    a[:, 0] = 1.0  # right wrist +x
    env.step(a)
    ref = env.demo_reference(np.ones(2, np.int64))
    squeeze = env.config.grasp_squeeze * np.stack([h.flexion_mask for h in env.hands])
    lo, hi = env.actions.lo, env.actions.hi
    np.testing.assert_allclose(env.actions.joint_targets, np.clip(ref.joint_pos + squeeze, lo, hi))
    s, d = env.sim.scenes[0], env.sim.datas[0]
    goal = d.mocap_pos[s.wrist_goal_mocap_ids]
    shift = env.config.ema * env.config.wrist_pos_scale
    np.testing.assert_allclose(goal[0], ref.wrist_pos[0, 0] + [shift, 0, 0], atol=1e-12)
    np.testing.assert_allclose(goal[1], ref.wrist_pos[0, 1], atol=1e-12)
    assert np.abs(env.live_state().wrist_pos[:, 1] - ref.wrist_pos[:, 1]).max() < 0.01  # it got there

    blind = TrackingEnv(episodes, EnvConfig(num_envs=2, seed=3), make_target_source("none"))
    blind.reset()
    before = blind.actions.joint_targets.copy()
    blind.step(np.zeros((2, ACTION_DIM)))
    np.testing.assert_array_equal(blind.actions.joint_targets, before)


def test_reward_overrides_reach_the_env(suite_dataset, tmp_path):
    from dexfuture.train.ppo.runner import make_env

    env = make_env(TrainConfig(data=str(suite_dataset), out=str(tmp_path / "r"), num_envs=2,
                               env={"judge_timing": "aligned", "reward": {"pace": 1.5}}))  # fmt: skip
    try:
        assert env.config.reward.pace == 1.5 and env.config.judge_timing == "aligned"
        assert env.config.reward.entity_pos == EnvConfig().reward.entity_pos  # the rest stays default
    finally:
        env.close()
