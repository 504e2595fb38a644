"""Pins of the PPO learner against hand computations: the runner's hand-off to GAE (bootstrap from
``final_obs`` on truncation, none on termination) with a scripted VecEnv, and the clipped policy loss."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from dexfuture.models.policy import PolicyConfig, make_policy
from dexfuture.spec.layout import ACTION_DIM, OBS_DIMS
from dexfuture.spec.vec_env import VecEnv
from dexfuture.train.ppo.algorithm import PPO, PPOHyperParams
from dexfuture.train.ppo.runner import PPORunner, TrainConfig

# ---------------------------------------------------------------------------------------------------
# A scripted VecEnv (spec/vec_env.py): N = 3 envs, T = 4 steps
#   V(s_t) is what the critic is made to read from the observation: privileged[:, 0]
# ---------------------------------------------------------------------------------------------------

GAMMA, LAM = 0.9, 0.8
T_LEN, N_ENVS = 4, 3
VALUES = np.array(
    [  # V(s_t), t = 0..T (row T = the observation after the last step → last_value)
        [1.0, 2.0, 0.5],
        [1.5, 2.5, 1.0],
        [-1.0, 3.0, 1.5],
        [0.5, -3.0, 2.0],  # env 1: first observation of its next episode (reset value −3)
        [2.0, 1.0, 4.0],
    ]
)
REWARDS = np.array(
    [
        [1.0, 0.5, 0.2],
        [2.0, 0.5, 0.4],
        [0.3, 1.0, 0.6],
        [0.7, 0.2, 0.8],
    ],
    dtype=np.float32,
)
TERMINATED = np.array(
    [
        [False, False, False],
        [True, False, False],  # env 0 fails at t = 1
        [False, False, False],
        [False, False, False],
    ]
)
TRUNCATED = np.array(
    [
        [False, False, False],
        [False, False, False],
        [False, True, False],  # env 1 reaches the end of its reference at t = 2
        [True, False, False],  # env 0 times out at t = 3
    ]
)
FINAL_VALUES = np.zeros((T_LEN, N_ENVS))  # V(final_obs) where truncated
FINAL_VALUES[2, 1] = 10.0
FINAL_VALUES[3, 0] = -4.0


def _row(success: bool, steps: int) -> dict:
    """A metrics row as :meth:`dexfuture.metrics.EpisodeMetrics.rows` writes it."""
    return {"success": success, "E_t": 1.0, "E_r": 2.0, "E_j": 3.0, "E_ft": 4.0, "steps": steps,
            "failed_at": None if success else steps - 1, "task": "scripted"}  # fmt: skip


class ScriptedVecEnv:
    """Rewards, episode ends and observations (hence values) follow the tables above."""

    num_envs = N_ENVS
    obs_dims = dict(OBS_DIMS)
    action_dim = ACTION_DIM

    def __init__(self) -> None:
        self.t = 0
        self.actions: list[np.ndarray] = []

    @staticmethod
    def _obs(values: np.ndarray) -> dict[str, np.ndarray]:
        obs = {k: np.zeros((N_ENVS, d), np.float32) for k, d in OBS_DIMS.items()}
        obs["privileged"][:, 0] = values
        return obs

    def reset(self) -> dict[str, np.ndarray]:
        self.t = 0
        return self._obs(VALUES[0])

    def step(self, action):
        t = self.t
        self.actions.append(np.asarray(action).copy())
        self.t += 1
        info = {"reward_terms": {"scripted": float(REWARDS[t].mean())}, "episodes": [], "log": {}}
        if TRUNCATED[t].any():
            info["final_obs"] = self._obs(FINAL_VALUES[t])
        done = TERMINATED[t] | TRUNCATED[t]
        info["episodes"] = [_row(bool(TRUNCATED[t, i]), t + 1) for i in np.flatnonzero(done)]
        return self._obs(VALUES[t + 1]), REWARDS[t].copy(), TERMINATED[t].copy(), TRUNCATED[t].copy(), info

    def get_state(self) -> dict:
        return {"t": self.t}

    def set_state(self, state: dict) -> None:
        self.t = int(state["t"])

    def close(self) -> None:
        pass


def hand_gae(values, rewards, terminated, truncated, final_values, gamma, lam):
    """GAE written out per env: no bootstrap after a termination, V(final_obs) after a truncation, and
    the advantage does not flow back across either."""
    t_len, n = rewards.shape
    adv = np.zeros((t_len, n))
    for i in range(n):
        running = 0.0
        for t in reversed(range(t_len)):
            if terminated[t, i]:
                boot, carry = 0.0, 0.0
            elif truncated[t, i]:
                boot, carry = final_values[t, i], 0.0
            else:
                boot, carry = values[t + 1, i], running
            running = rewards[t, i] + gamma * boot - values[t, i] + gamma * lam * carry
            adv[t, i] = running
    return adv, adv + values[:-1]


def test_hand_gae_by_hand():
    """The reference implementation above on the scripted table, a few entries worked out in full."""
    adv, _ = hand_gae(VALUES, REWARDS, TERMINATED, TRUNCATED, FINAL_VALUES, GAMMA, LAM)
    assert adv[1, 0] == pytest.approx(2.0 - 1.5)  # terminated: r − V, nothing after
    assert adv[3, 0] == pytest.approx(0.7 + 0.9 * -4.0 - 0.5)  # truncated: bootstrap V(final) = −4
    assert adv[2, 1] == pytest.approx(1.0 + 0.9 * 10.0 - 3.0)  # not V(next obs) = −3, and no carry
    d3 = 0.8 + 0.9 * 4.0 - 2.0
    assert adv[3, 2] == pytest.approx(d3)  # last step: bootstrap last_value
    assert adv[2, 2] == pytest.approx(0.6 + 0.9 * 2.0 - 1.5 + 0.9 * 0.8 * d3)


class _Captured(Exception):
    pass


def _scripted_runner(tmp_path, stub) -> PPORunner:
    cfg = TrainConfig(data="", out=str(tmp_path / "run"), arch="mlp", num_envs=N_ENVS, horizon=T_LEN,
                      iterations=1, checkpoint_every=1000, seed=0,
                      ppo=PPOHyperParams(gamma=GAMMA, lam=LAM, epochs=1, minibatch=T_LEN * N_ENVS))  # fmt: skip
    return PPORunner(cfg, env=stub, resume=False)


def _critic_reads_privileged0(runner: PPORunner) -> None:
    """Make the critic's output V(obs) = privileged[:, 0] (zero mean action, the policy's log std)."""
    policy = runner.policy

    def forward(obs):
        b = obs["privileged"].shape[0]
        return torch.zeros(b, ACTION_DIM), policy.log_std, obs["privileged"][:, 0].float()

    policy.forward = forward


def test_runner_hands_gae_the_right_bootstrap(tmp_path, monkeypatch):
    """The advantages and returns the runner gives PPO equal the hand computation: V(final_obs) after
    a truncation (not the reset observation's value), nothing after a termination."""
    stub = ScriptedVecEnv()
    assert isinstance(stub, VecEnv)
    runner = _scripted_runner(tmp_path, stub)
    _critic_reads_privileged0(runner)
    seen = {}

    def capture(self, batch, generator):
        seen.update(batch)
        raise _Captured

    monkeypatch.setattr(PPO, "update", capture)
    with pytest.raises(_Captured):
        runner.train(1, progress=False)
    assert stub.t == T_LEN and len(stub.actions) == T_LEN
    assert all(a.shape == (N_ENVS, ACTION_DIM) for a in stub.actions)
    adv_expect, ret_expect = hand_gae(VALUES, REWARDS, TERMINATED, TRUNCATED, FINAL_VALUES, GAMMA, LAM)
    adv = seen["advantages"].reshape(T_LEN, N_ENVS).double().numpy()
    ret = seen["returns"].reshape(T_LEN, N_ENVS).double().numpy()
    np.testing.assert_allclose(seen["values"].reshape(T_LEN, N_ENVS).numpy(), VALUES[:-1], rtol=1e-6)
    np.testing.assert_allclose(adv, adv_expect, rtol=1e-5, atol=1e-5)
    np.testing.assert_allclose(ret, ret_expect, rtol=1e-5, atol=1e-5)
    # the rollout's observations are s_0..s_{T−1} (the pre-step ones), in time-major order
    obs_v = seen["obs"]["privileged"][:, 0].reshape(T_LEN, N_ENVS).numpy()
    np.testing.assert_allclose(obs_v, VALUES[:-1])


def test_runner_trains_on_an_injected_env(tmp_path):
    """``PPORunner(config, env=...)`` runs on any VecEnv (no dataset): rollouts, update, logs, checkpoint."""
    stub = ScriptedVecEnv()
    cfg = TrainConfig(data="", out=str(tmp_path / "run"), arch="mlp", num_envs=N_ENVS, horizon=T_LEN,
                      iterations=1, checkpoint_every=1, seed=0,
                      ppo=PPOHyperParams(epochs=1, minibatch=T_LEN * N_ENVS))  # fmt: skip
    runner = PPORunner(cfg, env=stub, resume=False)
    rows = runner.train(progress=False)
    assert stub.t == T_LEN
    assert len(rows) == 1 and rows[0]["reward/total"] == pytest.approx(float(REWARDS.mean()))
    assert rows[0]["reward/scripted"] == pytest.approx(float(REWARDS.mean()))
    assert math.isfinite(rows[0]["policy_loss"])
    # the episodes the env reported in info["episodes"] are summarised: 3 ended, 2 of them truncated
    assert rows[0]["episode/episodes"] == 3
    assert rows[0]["episode/SR"] == pytest.approx(100 * 2 / 3)
    assert (tmp_path / "run" / "latest").is_file()


# ---------------------------------------------------------------------------------------------------
# Clipped policy loss
# ---------------------------------------------------------------------------------------------------


def test_clipped_policy_loss_hand_computed():
    """One epoch, one minibatch (no step before the loss is measured): the reported policy loss is
    −mean(clipped surrogate) over normalised advantages, the clip fraction |r − 1| > ε; ratios on both
    sides of the clip range with positive and negative advantages."""
    torch.manual_seed(0)
    policy = make_policy(PolicyConfig(arch="mlp"))
    g = torch.Generator().manual_seed(3)
    b = 8
    obs = {k: torch.randn(b, d, generator=g) for k, d in OBS_DIMS.items()}
    with torch.no_grad():
        dist, value = policy.distribution(obs)
        actions = dist.sample()
        logp_now = dist.log_prob(actions).sum(-1)
    ratio = torch.tensor([1.5, 0.5, 1.1, 0.95, 0.5, 1.5, 0.9, 1.3], dtype=logp_now.dtype)
    adv_raw = torch.tensor([2.0, 1.5, 1.0, 0.5, -2.0, -1.0, -0.5, 0.3])
    batch = {"obs": obs, "actions": actions, "log_probs": logp_now - torch.log(ratio), "advantages": adv_raw,
             "returns": torch.randn(b, generator=g), "values": value}  # fmt: skip
    eps = 0.2
    ppo = PPO(policy, PPOHyperParams(epochs=1, minibatch=b, clip=eps, lr=1e-4))
    out = ppo.update(batch, torch.Generator().manual_seed(0))

    a = adv_raw.double().numpy()
    a = (a - a.mean()) / (a.std(ddof=1) + 1e-8)  # advantage normalisation over the batch
    r = ratio.double().numpy()
    surrogate = []
    for ri, ai in zip(r, a):
        if ai >= 0:  # a gain: the ratio's credit is capped at 1 + ε, a drop below 1 − ε is not forgiven
            surrogate.append(min(ri, 1 + eps) * ai)
        else:  # a loss: the ratio's relief is capped at 1 − ε, a rise above 1 + ε counts in full
            surrogate.append(max(ri, 1 - eps) * ai)
    expect = -float(np.mean(surrogate))
    assert a[0] > 0 and a[4] < 0 and a[5] < 0  # both signs present after normalisation
    assert out["policy_loss"] == pytest.approx(expect, rel=1e-4, abs=1e-6)
    assert out["clip_frac"] == pytest.approx(np.mean(np.abs(r - 1) > eps))
    # the same batch unclipped (ε large) gives the plain surrogate −mean(r · A)
    ppo = PPO(policy, PPOHyperParams(epochs=1, minibatch=b, clip=10.0, lr=1e-4))
    with torch.no_grad():
        dist, _ = policy.distribution(obs)
        batch["log_probs"] = dist.log_prob(actions).sum(-1) - torch.log(ratio)
    out = ppo.update(batch, torch.Generator().manual_seed(0))
    assert out["policy_loss"] == pytest.approx(-float(np.mean(r * a)), rel=1e-4, abs=1e-6)
    assert out["clip_frac"] == 0.0
