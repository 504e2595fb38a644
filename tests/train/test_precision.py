"""Compute precision of the policy forward and the PPO update.

- The default (fp32) forward is bit-identical to the reference implementation below: a copy of the
  per-link transformer and MLP forward as the bundled policies were trained and evaluated with, written
  with plain ``torch.nn.functional`` ops on the modules' parameters, so a change anywhere in the model
  code that alters a single bit of the output fails here. Checked on random and on the bundled weights.
- The opt-in bf16 path (``precision="bf16"``) agrees with fp32 within stated tolerances: PPO losses
  to 2e-2 relative, the flattened gradient to cosine similarity > 0.99, actions to 2e-2 relative.
"""

from __future__ import annotations

import copy
import hashlib
from pathlib import Path

import pytest
import torch
import torch.nn.functional as F
from safetensors.torch import load_file

from dexfuture.models.checkpoint import load_checkpoint
from dexfuture.models.policy import PolicyConfig, make_policy
from dexfuture.spec.layout import OBS_DIMS, PRIVILEGED
from dexfuture.train.ppo.algorithm import PPO, PPOHyperParams

BUNDLED = Path(__file__).resolve().parents[2] / "src" / "dexfuture" / "assets" / "policies"
LOSS_RTOL = 2e-2  # bf16 vs fp32, relative, on the policy and value losses of one PPO minibatch
GRAD_COSINE = 0.99  # bf16 vs fp32, cosine similarity of the flattened gradient of all parameters
ACTION_RTOL = 2e-2  # bf16 vs fp32, ‖Δ mean action‖ / ‖mean action‖


# ---------------------------------------------------------------------------------------------------
# Reference fp32 forward (today's implementation, op for op)
# ---------------------------------------------------------------------------------------------------

# the token layout the bundled linktf policies read (sha256 of the index buffers' int64 bytes, first 16
# hex digits) and where the entity mass sits in each hand's privileged block
INDEX_SHA = {"cur_idx": "8a1046feaf094994", "link_idx": "3c14cd1640306609", "bps_idx": "6dbddbe0a98a111d"}
MASS = slice(13, 14)


def _linear(m, x):
    return F.linear(x, m.weight, m.bias)


def _layer_norm(m, x):
    return F.layer_norm(x, m.normalized_shape, m.weight, m.bias, m.eps)


def _ref_normalize(policy, obs):
    out = {}
    for k, norm in policy.norms.items():
        x = obs[k].float()
        std = torch.sqrt(norm.var + 1e-8).to(x.dtype)
        out[k] = torch.clamp((x - norm.mean.to(x.dtype)) / std, -norm.clip, norm.clip)
    return out


def _ref_block(blk, x):
    b, n, d = x.shape
    heads = blk.attn.num_heads
    qkv = _linear(blk.attn.qkv, _layer_norm(blk.norm1, x))
    q, k, v = qkv.reshape(b, n, 3, heads, d // heads).permute(2, 0, 3, 1, 4)
    attn = F.scaled_dot_product_attention(q, k, v, attn_mask=None)
    x = x + _linear(blk.attn.proj, attn.transpose(1, 2).reshape(b, n, d))
    ff0, ff2 = blk.ff[0], blk.ff[2]
    return x + _linear(ff2, F.gelu(_linear(ff0, _layer_norm(blk.norm2, x))))


def _ref_elu_mlp(seq, x):
    for m in seq:
        x = _linear(m, x) if isinstance(m, torch.nn.Linear) else F.elu(x)
    return x


def _ref_linktf(policy, obs):
    obs = _ref_normalize(policy, obs)
    target, proprio, priv = obs["target"], obs["proprio"], obs["privileged"]
    b = target.shape[0]
    proprio, priv = proprio.reshape(b, 2, -1), priv.reshape(b, 2, -1)
    seq = [policy.policy_token.expand(b, -1, -1)]
    for h in range(2):
        seq.append(_linear(policy.hand_proj, torch.cat([proprio[:, h], priv[:, h]], -1))[:, None])
        seq.append(_linear(policy.cur_proj, target[:, policy.cur_idx[h]])[:, None])
        seq.append(_linear(policy.link_proj, target[:, policy.link_idx[h]]))
    for h in range(2):
        ent = torch.cat([target[:, policy.bps_idx[h]], priv[:, h, MASS]], -1)
        seq.append(_linear(policy.entity_proj, ent)[:, None])
    x = torch.cat(seq, 1) + policy.token_embed
    for blk in policy.blocks:
        x = _ref_block(blk, x)
    h = _layer_norm(policy.out_norm, x)[:, 0]
    mean = _linear(policy.mean_head, h)
    if policy.config.critic == "token":
        value = _ref_elu_mlp(policy.value_head, torch.cat([h, obs["privileged"], obs["proprio"]], -1)).squeeze(-1)
    else:
        value = _ref_elu_mlp(policy.critic, torch.cat([obs["proprio"], obs["target"], obs["privileged"]], -1))
        value = value.squeeze(-1)
    return mean, policy.log_std, value


def _ref_mlp(policy, obs):
    obs = _ref_normalize(policy, obs)
    fused = torch.cat(
        [_ref_elu_mlp(policy.proprio_enc, obs["proprio"]), _ref_elu_mlp(policy.target_enc, obs["target"])], -1
    )
    mean = _linear(policy.mean_head, _ref_elu_mlp(policy.actor, fused))
    value = _ref_elu_mlp(policy.critic, torch.cat([obs["proprio"], obs["target"], obs["privileged"]], -1)).squeeze(-1)
    return mean, policy.log_std, value


REFERENCE = {"linktf": _ref_linktf, "mlp": _ref_mlp}


def _obs(batch: int, seed: int) -> dict[str, torch.Tensor]:
    g = torch.Generator().manual_seed(seed)
    return {k: torch.randn(batch, d, generator=g) * 2 + 0.5 for k, d in OBS_DIMS.items()}


def _random_policy(arch: str, critic: str = "mlp"):
    torch.manual_seed(0)
    policy = make_policy(PolicyConfig(arch=arch, critic=critic))
    policy.update_normalizers(_obs(64, seed=7))  # non-trivial normaliser stats
    with torch.no_grad():  # heads away from their near-zero init, so errors in them would show
        policy.mean_head.weight.normal_(0, 0.1)
        policy.mean_head.bias.normal_(0, 0.1)
    return policy


def _bundled_policy(name: str):
    path = BUNDLED / name / "model.safetensors"
    policy = make_policy(load_checkpoint(BUNDLED / name).policy.config)
    policy.load_state_dict(load_file(str(path)), strict=True)  # keys and shapes unchanged
    return policy


# (arch, bundled policy name or None for a random one; "linktf-token": the per-link transformer with its value
# head on the trunk, PolicyConfig.critic = "token")
POLICIES = [("linktf", None), ("linktf-token", None), ("mlp", None), ("linktf", "linktf_demo"),
            ("linktf", "linktf_none"), ("mlp", "mlp_demo")]  # fmt: skip


def _make(arch, bundled):
    if bundled is not None:
        return _bundled_policy(bundled)
    return _random_policy("linktf", critic="token") if arch == "linktf-token" else _random_policy(arch)


def test_reference_layout_pins():
    policy = make_policy(PolicyConfig(arch="linktf"))
    for name, sha in INDEX_SHA.items():
        assert hashlib.sha256(getattr(policy, name).numpy().tobytes()).hexdigest()[:16] == sha, name
    assert PRIVILEGED.index("entity_mass") == MASS
    assert policy.num_tokens == 61


@pytest.mark.parametrize("arch,bundled", POLICIES)
def test_fp32_forward_bit_identical_to_reference(arch, bundled):
    policy = _make(arch, bundled)
    for batch in (1, 16, 1024):
        obs = _obs(batch, seed=batch)
        with torch.no_grad():
            got = policy(obs)
            want = REFERENCE[policy.config.arch](policy, obs)
            acted = policy.act(obs, deterministic=True)
            dist, value = policy.distribution(obs)
        for g, w in zip(got, want):
            assert g.dtype == torch.float32
            assert torch.equal(g, w), f"{arch}/{bundled} batch {batch}: max |Δ| {(g - w).abs().max():.3e}"
        assert torch.equal(acted, want[0]) and torch.equal(dist.mean, want[0]) and torch.equal(value, want[2])


@pytest.mark.parametrize("name", ["linktf_demo", "linktf_none", "mlp_demo"])
def test_bundled_state_dict_unchanged(name):
    state = load_file(str(BUNDLED / name / "model.safetensors"))
    policy = make_policy(load_checkpoint(BUNDLED / name).policy.config)
    own = policy.state_dict()
    assert sorted(own) == sorted(state)
    assert all(own[k].shape == state[k].shape and own[k].dtype == state[k].dtype for k in state)


# ---------------------------------------------------------------------------------------------------
# bf16 vs fp32
# ---------------------------------------------------------------------------------------------------


def _rel(a: torch.Tensor, b: torch.Tensor) -> float:
    return float((a - b).norm() / b.norm())


@pytest.mark.parametrize("arch,bundled", POLICIES)
def test_bf16_forward_close_and_fp32_out(arch, bundled):
    policy = _make(arch, bundled)
    obs = _obs(64, seed=3)
    before = {k: v.clone() for k, v in policy.state_dict().items()}
    with torch.no_grad():
        mean32, _, value32 = policy(obs)
        mean16, log_std, value16 = policy(obs, precision="bf16")
        act16 = policy.act(obs, deterministic=True, precision="bf16")
    assert mean16.dtype == value16.dtype == log_std.dtype == torch.float32
    assert mean16.shape == mean32.shape and value16.shape == value32.shape
    assert _rel(mean16, mean32) < ACTION_RTOL and _rel(value16, value32) < ACTION_RTOL
    assert torch.equal(act16, mean16)
    after = policy.state_dict()
    assert all(torch.equal(before[k], after[k]) and before[k].dtype == after[k].dtype for k in before)


def _ppo_batch(policy, n: int, seed: int, precision: str) -> dict:
    """A minibatch as a rollout in ``precision`` would record it (log-probs and values from that
    precision's forward, as the update in the same precision recomputes them), with ratios spread over
    [0.75, 1.25] and correlated with the advantages so that the clipped surrogate is O(0.1) (a loss near
    zero would make a relative tolerance meaningless). Actions, advantages and returns do not depend on
    ``precision``."""
    g = torch.Generator().manual_seed(seed)
    obs = _obs(n, seed=seed)
    with torch.no_grad():
        dist32, value32 = policy.distribution(obs)
        actions = dist32.mean + dist32.stddev * torch.randn(dist32.mean.shape, generator=g)
        dist, value = policy.distribution(obs, precision=precision)
        logp = dist.log_prob(actions).sum(-1)
    adv = torch.randn(n, generator=g)
    ratio = (1 + 0.1 * adv + 0.05 * torch.randn(n, generator=g)).clamp(0.75, 1.25)
    returns = value32 + torch.randn(n, generator=g)
    return {"obs": obs, "actions": actions, "log_probs": logp - ratio.log(), "advantages": adv,
            "returns": returns, "values": value}  # fmt: skip


def _one_step(policy, batch: dict, precision: str) -> tuple[dict, torch.Tensor]:
    """One PPO update of one minibatch with lr 0: its losses are those of the given parameters, and the
    gradient it leaves on them is that minibatch's (clipped by a scalar, which a cosine ignores)."""
    policy = copy.deepcopy(policy)
    n = batch["advantages"].shape[0]
    ppo = PPO(policy, PPOHyperParams(epochs=1, minibatch=n, lr=0.0, precision=precision))
    stats = ppo.update(batch, torch.Generator().manual_seed(0))
    grads = [p.grad for p in policy.parameters()]
    assert all(gr is not None and gr.dtype == torch.float32 for gr in grads)
    assert all(p.dtype == torch.float32 for p in policy.parameters())
    return stats, torch.cat([gr.flatten() for gr in grads])


@pytest.mark.parametrize("arch,bundled", [p for p in POLICIES if p[1] != "linktf_none"])
def test_bf16_ppo_update_matches_fp32(arch, bundled):
    policy = _make(arch, bundled)
    s32, g32 = _one_step(policy, _ppo_batch(policy, 128, seed=11, precision="fp32"), "fp32")
    s16, g16 = _one_step(policy, _ppo_batch(policy, 128, seed=11, precision="bf16"), "bf16")
    for k in ("policy_loss", "value_loss"):
        assert abs(s16[k] - s32[k]) <= LOSS_RTOL * abs(s32[k]), (k, s16[k], s32[k])
    assert abs(s16["explained_variance"] - s32["explained_variance"]) < 0.05
    cosine = float(F.cosine_similarity(g16, g32, dim=0))
    assert cosine > GRAD_COSINE, cosine


@pytest.mark.parametrize("name", ["linktf_demo", "mlp_demo"])
def test_bf16_update_after_fp32_rollout_ratio_noise(name):
    """A bf16 update of an fp32 rollout sees its ratios off 1 by the bf16 error of log π (the trained
    policies' std is small: 0.08 for linktf_demo): bounded here. A rollout in bf16 removes it, since the bf16
    forward hardly depends on the batch it runs in (batch 32 vs 256, checked here: ≤ 2e-4 relative on log π;
    the session-8 MLP showed 1e-4 on 2 of 256 samples, the GEMM blocking differs with the batch)."""
    policy = _bundled_policy(name)
    obs = _obs(256, seed=5)
    with torch.no_grad():
        dist32, _ = policy.distribution(obs)
        actions = dist32.sample()
        logp32 = dist32.log_prob(actions).sum(-1)
        logp16 = policy.distribution(obs, precision="bf16")[0].log_prob(actions).sum(-1)
        logp16_small = torch.cat([policy.distribution({k: v[i : i + 32] for k, v in obs.items()}, precision="bf16")[0]
                                  .log_prob(actions[i : i + 32]).sum(-1) for i in range(0, 256, 32)])  # fmt: skip
    ratio = (logp16 - logp32).exp()
    assert float((ratio - 1).abs().mean()) < 0.05
    assert float(((ratio - 1) - (logp16 - logp32)).mean()) < 1e-3  # approx KL ≪ the 0.008 target
    torch.testing.assert_close(logp16_small, logp16, rtol=2e-4, atol=1e-4)


def test_bf16_update_is_deterministic():
    """Same parameters, batch and generator → the same bits (what exact resume needs)."""
    policy = _random_policy("linktf")
    batch = _ppo_batch(policy, 64, seed=2, precision="bf16")
    runs = []
    for _ in range(2):
        p = copy.deepcopy(policy)
        ppo = PPO(p, PPOHyperParams(epochs=2, minibatch=32, precision="bf16"))
        stats = ppo.update(batch, torch.Generator().manual_seed(0))
        runs.append((stats, torch.cat([q.detach().flatten() for q in p.parameters()])))
    assert runs[0][0] == runs[1][0] and torch.equal(runs[0][1], runs[1][1])


def test_precision_is_validated():
    policy = make_policy(PolicyConfig(arch="mlp"))
    with pytest.raises(ValueError, match="fp16"):
        PPO(policy, PPOHyperParams(precision="fp16"))
    with pytest.raises(ValueError, match="fp64"):
        policy(_obs(2, seed=0), precision="fp64")
