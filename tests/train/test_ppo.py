import json

import numpy as np
import pytest
import torch

from dexfuture.models.checkpoint import load_policy, save_policy
from dexfuture.models.policy import PolicyConfig, make_policy
from dexfuture.sim.env import EnvConfig
from dexfuture.spec.layout import OBS_DIMS
from dexfuture.train.ppo.algorithm import PPO, PPOHyperParams
from dexfuture.train.ppo.gae import compute_gae


def test_gae_hand_computed():
    # one env, 3 steps, no episode end; γ = 0.5, λ = 0.5
    r = torch.tensor([[1.0], [2.0], [3.0]])
    v = torch.tensor([[0.5], [1.0], [1.5]])
    f = torch.zeros((3, 1), dtype=torch.bool)
    last = torch.tensor([2.0])
    adv, ret = compute_gae(r, v, f, f, torch.zeros((3, 1)), last, gamma=0.5, lam=0.5)
    d2 = 3 + 0.5 * 2.0 - 1.5  # 2.5
    d1 = 2 + 0.5 * 1.5 - 1.0  # 1.75
    d0 = 1 + 0.5 * 1.0 - 0.5  # 1.0
    a2, a1 = d2, d1 + 0.25 * d2
    a0 = d0 + 0.25 * a1
    torch.testing.assert_close(adv[:, 0], torch.tensor([a0, a1, a2]))
    torch.testing.assert_close(ret, adv + v)


def test_gae_termination_vs_timeout_bootstrap():
    r = torch.tensor([[1.0, 1.0], [1.0, 1.0]])
    v = torch.tensor([[0.0, 0.0], [5.0, 5.0]])
    term = torch.tensor([[True, False], [False, False]])
    trunc = torch.tensor([[False, True], [False, False]])
    final_v = torch.tensor([[0.0, 10.0], [0.0, 0.0]])  # V(final obs) of env 1's truncated episode
    adv, _ = compute_gae(r, v, term, trunc, final_v, torch.tensor([0.0, 0.0]), gamma=0.9, lam=0.95)
    assert adv[0, 0] == pytest.approx(1.0)  # terminal: r − V, nothing bootstrapped, no flow from t=1
    assert adv[0, 1] == pytest.approx(1.0 + 0.9 * 10.0)  # time-out: bootstrap V(final), not V(s_{t+1}) = 5
    assert adv[1, 0] == pytest.approx(1.0 - 5.0)


@pytest.mark.parametrize("arch", ["linktf", "mlp"])
def test_policy_save_load_identical(arch, tmp_path):
    torch.manual_seed(0)
    policy = make_policy(PolicyConfig(arch=arch))
    obs = {k: torch.randn(7, v) * 3 + 1 for k, v in OBS_DIMS.items()}
    policy.update_normalizers(obs)
    if arch == "linktf":
        assert policy.num_tokens == 61
    path = save_policy(tmp_path / "p", policy, env_config=EnvConfig(), target="demo")
    again = load_policy(path)
    for k in policy.norms:
        torch.testing.assert_close(again.norms[k].mean, policy.norms[k].mean, rtol=0, atol=0)
        torch.testing.assert_close(again.norms[k].var, policy.norms[k].var, rtol=0, atol=0)
    a1 = policy.act(obs, deterministic=True)
    a2 = again.act(obs, deterministic=True)
    torch.testing.assert_close(a1, a2, rtol=0, atol=0)
    assert torch.all(policy.log_std == policy.config.init_log_std)
    cfg = json.loads((path / "config.json").read_text())
    cfg["schema_version"] = 99
    (path / "config.json").write_text(json.dumps(cfg))
    with pytest.raises(ValueError, match="schema_version 99"):
        load_policy(path)


def test_finger_entries_start_at_their_own_log_std():
    from dexfuture.spec.layout import ACTION, HAND_ACTION_DIM

    policy = make_policy(PolicyConfig(arch="mlp", init_log_std=-3.0, init_log_std_fingers=-4.5))
    log_std = policy.log_std.detach().numpy().reshape(2, HAND_ACTION_DIM)
    joints, wrist = ACTION.index("joints"), slice(0, ACTION.index("joints").start)
    assert np.all(log_std[:, joints] == -4.5) and np.all(log_std[:, wrist] == -3.0)
    assert joints.stop - joints.start == 22 and wrist.stop == 6


def test_normalizer_matches_numpy():
    from dexfuture.models.normalizer import RunningNorm

    x = np.random.default_rng(0).normal(3.0, 2.0, size=(500, 4))
    n = RunningNorm(4)
    for chunk in np.array_split(x, 7):
        n.update(torch.from_numpy(chunk))
    np.testing.assert_allclose(n.mean.numpy(), x.mean(0), atol=1e-3)
    np.testing.assert_allclose(n.var.numpy(), x.var(0), rtol=1e-3)


def _fake_batch(policy, n: int = 64):
    g = torch.Generator().manual_seed(1)
    obs = {k: torch.randn(n, v, generator=g) for k, v in OBS_DIMS.items()}
    with torch.no_grad():
        dist, value = policy.distribution(obs)
        actions = dist.sample()
        logp = dist.log_prob(actions).sum(-1)
    returns = torch.randn(n, generator=g)
    return {"obs": obs, "actions": actions, "log_probs": logp, "advantages": torch.randn(n, generator=g),
            "returns": returns, "values": value}  # fmt: skip


def test_kl_adaptive_lr_ignores_the_trivial_first_minibatch_and_backs_off_when_kl_is_high():
    torch.manual_seed(0)
    policy = make_policy(PolicyConfig(arch="mlp"))
    batch = _fake_batch(policy)
    # one epoch, one minibatch: the only KL seen is the rollout policy against itself → lr untouched
    ppo = PPO(policy, PPOHyperParams(epochs=1, minibatch=64, lr=3e-4))
    out = ppo.update(batch, torch.Generator().manual_seed(0))
    assert ppo.lr == 3e-4 and out["approx_kl"] == 0.0
    # a huge step makes the KL of the later minibatches large → the lr goes down, never up
    ppo = PPO(policy, PPOHyperParams(epochs=4, minibatch=64, lr=5e-2, kl_target=0.008))
    out = ppo.update(batch, torch.Generator().manual_seed(0))
    assert out["approx_kl"] > 2 * 0.008 and ppo.lr < 5e-2


def test_anchor_pulls_the_action_mean_to_the_action_0_policy_and_reports_its_kl():
    torch.manual_seed(0)
    policy = make_policy(PolicyConfig(arch="mlp"))
    with torch.no_grad():  # an actor whose mean is far from 0 (a fresh one starts near it)
        for p in policy.parameters():
            p.add_(0.05 * torch.randn_like(p))
    batch = _fake_batch(policy, n=256)
    batch["advantages"] = torch.zeros(256)  # no policy-gradient signal: only the anchor moves the mean

    def mean_sq() -> float:
        with torch.no_grad():
            return float(policy.distribution(batch["obs"])[0].loc.pow(2).sum(-1).mean())

    def kl0() -> float:
        with torch.no_grad():
            dist = policy.distribution(batch["obs"])[0]
            return float((dist.loc.pow(2) / (2 * dist.scale.pow(2))).sum(-1).mean())

    before, kl_before = mean_sq(), kl0()
    assert before > 0.1
    hp = PPOHyperParams(epochs=1, minibatch=256, lr=1e-3, kl_target=1e9, value_coef=0.0)
    out = PPO(policy, hp).update(batch, torch.Generator().manual_seed(0))
    assert out["anchor_kl"] == pytest.approx(kl_before, rel=1e-4)  # reported even when off: the drift from 0
    assert mean_sq() == pytest.approx(before, rel=1e-6)  # off (coef 0) and no signal: the mean stays
    ppo = PPO(policy, PPOHyperParams(epochs=20, minibatch=256, lr=1e-3, kl_target=1e9, value_coef=0.0,
                                     anchor_coef=1.0))  # fmt: skip
    ppo.update(batch, torch.Generator().manual_seed(0))
    assert mean_sq() < 0.5 * before
