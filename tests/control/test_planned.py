"""CEM and the planner's action space: a known optimum, the action limits, the inverse of the env's decoding,
the floor sent through the planner's space, and the simulator model equal to the env's own step."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from dexfuture.control.planned import (
    CEMConfig,
    SimulatorPlanner,
    cem_minimize,
    floor_action,
    hold_action,
    planner_env_config,
)  # fmt: skip
from dexfuture.control.target_sources import make_target_source
from dexfuture.data.io import DemoDataset
from dexfuture.sim.env import EnvConfig, TrackingEnv
from dexfuture.sim.env.actions import ActionDecoder, command_to_action, decode_planner_action
from dexfuture.sim.env.episodes import load_episodes
from dexfuture.sim.hands import get_hand
from tests.world_model_fixtures import tiny_demos

HANDS = (get_hand("mano", "right"), get_hand("mano", "left"))
LO, HI = np.stack([h.dof_lower for h in HANDS]), np.stack([h.dof_upper for h in HANDS])


@pytest.fixture(scope="module")
def demos(tmp_path_factory):
    return load_episodes(DemoDataset(tiny_demos(tmp_path_factory.mktemp("demos") / "d", per_task=1)))


def test_cem_finds_the_optimum_of_a_quadratic():
    rng = np.random.default_rng(0)
    optimum = rng.uniform(-0.5, 0.5, size=(2, 3, 4))  # two problems, T = 3, A = 4
    weights = rng.uniform(0.5, 2.0, size=(2, 1, 3, 4))

    def cost(samples):  # (N, S, T, A) → (N, S)
        return (weights * (samples - optimum[:, None]) ** 2).sum((-2, -1))

    config = CEMConfig(horizon=3, samples=256, elites=16, iterations=20, goal_horizon=3, init_std=0.5, min_std=1e-4)
    mean, best = cem_minimize(cost, np.zeros((2, 3, 4)), config, rng)
    assert np.abs(mean - optimum).max() < 0.02
    assert best.shape == (2,) and np.all(best < 1e-3)


def test_cem_respects_the_action_limits():
    seen = []

    def cost(samples):
        seen.append((samples.min(), samples.max()))
        return ((samples - 3.0) ** 2).sum((-2, -1))  # optimum far outside [-1, 1]

    config = CEMConfig(horizon=2, samples=64, elites=8, iterations=10, goal_horizon=1, init_std=1.0)
    mean, _ = cem_minimize(cost, np.zeros((1, 2, 3)), config, np.random.default_rng(1))
    assert min(lo for lo, _ in seen) >= -1.0 and max(hi for _, hi in seen) <= 1.0
    assert mean.max() <= 1.0 and mean.min() > 0.95  # pressed against the limit


def test_cem_config_budgets_and_checks():
    paper, dexwm = CEMConfig.paper(), CEMConfig.dexwm_original()
    assert (paper.horizon, paper.samples, paper.elites, paper.iterations) == (16, 128, 16, 4)
    assert (dexwm.horizon, dexwm.samples, dexwm.elites, dexwm.iterations) == (3, 1024, 10, 10)
    assert CEMConfig.paper(goal_horizon=1).rollout_steps == 1
    assert replace(CEMConfig.paper(goal_horizon=1), rollout_to_goal=False).rollout_steps == 16
    with pytest.raises(ValueError, match="elites"):
        CEMConfig(samples=4, elites=8)
    with pytest.raises(ValueError, match="goal_horizon"):
        CEMConfig(horizon=4, goal_horizon=8)


def test_planner_decoding_is_the_envs_and_command_to_action_inverts_it():
    config = planner_env_config(EnvConfig())
    rng = np.random.default_rng(2)
    action = rng.uniform(-0.9, 0.9, size=(5, 56))
    wrist_pos = rng.normal(size=(5, 2, 3)) * 0.1
    q = rng.normal(size=(5, 2, 4))
    wrist_quat = q / np.linalg.norm(q, axis=-1, keepdims=True)
    fingers, goal_pos, goal_quat = decode_planner_action(action, wrist_pos, wrist_quat, config=config, lo=LO, hi=HI)
    decoder = ActionDecoder(5, config, HANDS)
    wxyz = np.concatenate([wrist_quat[..., 3:], wrist_quat[..., :3]], -1)
    env_fingers, (env_pos, env_quat) = decoder.decode(action, None, np.concatenate([wrist_pos, wxyz], -1))
    np.testing.assert_allclose(fingers, env_fingers, atol=1e-12)
    np.testing.assert_allclose(goal_pos, env_pos, atol=1e-12)
    np.testing.assert_allclose(goal_quat, env_quat, atol=1e-12)
    back = command_to_action(fingers, goal_pos, goal_quat, wrist_pos, wrist_quat, config=config, lo=LO, hi=HI)
    np.testing.assert_allclose(back, action, atol=1e-9)
    with pytest.raises(ValueError, match="planner's action space"):
        command_to_action(fingers, goal_pos, goal_quat, wrist_pos, wrist_quat, config=EnvConfig(), lo=LO, hi=HI)
    hold = hold_action(fingers, LO, HI)
    np.testing.assert_allclose(hold.reshape(5, 2, 28)[..., 6:], action.reshape(5, 2, 28)[..., 6:], atol=1e-9)
    assert np.all(hold.reshape(5, 2, 28)[..., :6] == 0)


def test_the_floor_through_the_planners_action_space_is_the_floor(demos):
    """The zero-action controller on the demo target (the env's default residual space) and the floor's command
    sent through the planner's space drive the same physics."""
    residual = TrackingEnv(demos, EnvConfig(num_envs=1, thresholds="test"), make_target_source("demo"))
    planner_cfg = planner_env_config(EnvConfig(num_envs=1, thresholds="test"))
    planned = TrackingEnv(demos, planner_cfg, make_target_source("demo"))
    residual.reset(episodes=[0])
    planned.reset(episodes=[0])
    for _ in range(40):
        live = planned.live_state()
        a = floor_action(planned.demo_reference(planned.frame + 1), live.wrist_pos, live.wrist_quat,
                         config=planner_cfg, hands=planned.hands)  # fmt: skip
        planned.step(a)
        residual.step(np.zeros((1, 56)))
    np.testing.assert_allclose(planned.live_state().link_pos, residual.live_state().link_pos, atol=1e-6)
    residual.close()
    planned.close()


def test_the_simulator_model_predicts_the_envs_own_step(demos):
    cfg = planner_env_config(EnvConfig(num_envs=1, thresholds="test"))
    env = TrackingEnv(demos, cfg, make_target_source("demo"))
    env.reset(episodes=[0])
    for _ in range(5):
        env.step(hold_action(env.actions.joint_targets, LO, HI))
    planner = SimulatorPlanner(cfg, CEMConfig(horizon=3, samples=4, elites=2, iterations=1, goal_horizon=3),
                               env.hands, num_threads=2)  # fmt: skip
    state = np.empty(__import__("mujoco").mj_stateSize(env.sim.scenes[0].model, planner._SPEC))
    __import__("mujoco").mj_getState(env.sim.scenes[0].model, env.sim.datas[0], state, planner._SPEC)
    rng = np.random.default_rng(3)
    actions = np.clip(hold_action(env.actions.joint_targets, LO, HI)[0] + rng.normal(0, 0.2, size=(4, 3, 56)), -1, 1)
    predicted = planner._simulate(env.sim.scenes[0], state, actions)
    for t in range(3):  # the env executing candidate 2
        env.step(actions[2, t][None])
    live = env.live_state()
    np.testing.assert_allclose(predicted["link_pos"][2], live.link_pos[0], atol=1e-9)
    np.testing.assert_allclose(predicted["entity_pos"][2], live.entity_pos[0], atol=1e-9)
    assert np.abs(predicted["link_pos"][1] - live.link_pos[0]).max() > 1e-4  # another candidate went elsewhere
    planner.close()
    env.close()


def test_plans_warm_start_and_reset_per_env():
    from dexfuture.control.planned import CostWeights, _Planner

    planner = _Planner(CEMConfig(horizon=3, samples=4, elites=2, iterations=1, goal_horizon=1), CostWeights(), HANDS, 0)
    targets = np.zeros((2, 2, 22))
    hold = planner._start(targets)
    assert hold.shape == (2, 3, 56) and np.all(hold == hold[:, :1])
    plan = np.arange(2 * 3 * 56, dtype=float).reshape(2, 3, 56) / 1000
    planner._finish(plan)
    shifted = planner._start(targets)
    np.testing.assert_array_equal(shifted[:, :2], plan[:, 1:])  # shifted one step, the last repeated
    np.testing.assert_array_equal(shifted[:, 2], plan[:, 2])
    planner.reset(np.array([1]))
    again = planner._start(targets)
    np.testing.assert_array_equal(again[0, :2], plan[0, 1:])
    np.testing.assert_array_equal(again[1], hold[1])  # env 1 started a new episode: hold still
    planner.reset(np.array([5]))  # an env beyond the last batch: a new batch, every plan afresh
    np.testing.assert_array_equal(planner._start(np.zeros((6, 2, 22))), np.repeat(hold[:1], 6, axis=0))


@pytest.mark.parametrize("precision", ["fp32", "bf16"])
def test_world_model_planner_acts_within_the_limits(precision):
    from types import SimpleNamespace

    import torch

    from dexfuture.control.planned import WorldModelPlanner
    from dexfuture.models.world_model import WorldModel, WorldModelConfig, unflatten_state
    from tests.models.test_world_model import random_state

    torch.manual_seed(0)
    state = random_state(3).numpy()
    goal = SimpleNamespace(**{k: v for k, v in unflatten_state(state).items()})  # the goal: stay where it is
    planner = WorldModelPlanner(WorldModel(WorldModelConfig(hidden_dim=16, num_layers=1)),
                                CEMConfig(horizon=4, samples=8, elites=2, iterations=2, goal_horizon=2), HANDS,
                                precision=precision)  # fmt: skip
    action = planner.act(state, goal, np.zeros((3, 2, 22)))
    assert action.shape == (3, 56) and np.all(np.isfinite(action)) and np.abs(action).max() <= 1.0
    assert planner.bf16 == (precision == "bf16")
