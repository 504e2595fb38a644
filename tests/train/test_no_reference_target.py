"""The "no target" observation a checkpoint was trained on (``tracking.json``'s ``no_reference_target``).

Today a source without a reference gives the policy the current-state target (reference entries 0);
policies saved before that was recorded saw an all-zero target and must act exactly as they did.
"""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch
from safetensors.torch import load_file

from dexfuture.assets import bundled_policy
from dexfuture.cli import main
from dexfuture.models.checkpoint import load_checkpoint, save_policy
from dexfuture.models.policy.base import PolicyConfig, make_policy
from dexfuture.sim.env import EnvConfig
from dexfuture.spec.layout import OBS_DIMS
from dexfuture.spec.target_layout import CURRENT_STATE_BLOCKS, NO_REFERENCE_TARGET, REFERENCE_BLOCKS, target_slice


def _entries(blocks) -> np.ndarray:
    return np.concatenate(
        [np.arange(target_slice(b, h).start, target_slice(b, h).stop) for b in blocks for h in (0, 1)]
    )


CURRENT = _entries(CURRENT_STATE_BLOCKS)
REFERENCE = _entries(REFERENCE_BLOCKS)


def _obs(batch: int, seed: int, target: str) -> dict[str, torch.Tensor]:
    """Random proprio / privileged; target ``zeros``, ``current`` (current-state entries only) or ``full``."""
    g = torch.Generator().manual_seed(seed)
    obs = {k: torch.randn(batch, d, generator=g) for k, d in OBS_DIMS.items()}
    full = obs["target"]
    obs["target"] = torch.zeros_like(full)
    if target == "current":
        obs["target"][:, CURRENT] = full[:, CURRENT].abs()
    elif target == "full":
        obs["target"] = full
    return obs


def _outputs(policy, obs, precision="fp32"):
    with torch.no_grad():
        mean, log_std, value = policy(obs, precision=precision)
    return mean, value


def _saved_blind_policy(tmp_path, target: str):
    """A small policy saved the way the code before ``no_reference_target`` saved it: its target normaliser
    only ever saw zeros (a ``none`` run), and the file has no ``no_reference_target``."""
    torch.manual_seed(0)
    policy = make_policy(PolicyConfig(arch="mlp", mlp_hidden=(32, 16), value_hidden=(16,)))
    obs = _obs(64, seed=1, target="zeros")
    policy.update_normalizers(obs)
    path = save_policy(tmp_path / target, policy, env_config=EnvConfig(num_envs=2), target=target)
    tracking = json.loads((path / "tracking.json").read_text())
    assert tracking.pop("no_reference_target") == NO_REFERENCE_TARGET == "current_state"
    (path / "tracking.json").write_text(json.dumps(tracking))
    return policy, path


def test_the_split_covers_every_entry_once():
    assert sorted(np.concatenate([CURRENT, REFERENCE]).tolist()) == list(range(900))


def test_bundled_none_policy_trained_on_the_current_state_target():
    """The shipped linktf_none (issue 12) records the current-state target, its target normaliser saw
    non-zero current-state entries and exactly zero reference entries, and it loads unchanged."""
    folder = bundled_policy("linktf_none")
    assert json.loads((folder / "tracking.json").read_text())["no_reference_target"] == NO_REFERENCE_TARGET
    ckpt = load_checkpoint(folder)
    assert ckpt.target == "none"
    raw = load_file(str(folder / "model.safetensors"))
    mean = raw["norms.target.mean"]
    assert torch.all(mean[torch.as_tensor(REFERENCE)] == 0) and torch.any(mean[torch.as_tensor(CURRENT)] != 0)
    assert torch.equal(ckpt.policy.norms["target"].var, raw["norms.target.var"])


def test_bundled_demo_policies_are_left_as_they_are():
    for name in ("linktf_demo", "mlp_demo"):
        folder = bundled_policy(name)
        raw = load_file(str(folder / "model.safetensors"))
        policy = load_checkpoint(folder).policy
        assert torch.equal(policy.norms["target"].var, raw["norms.target.var"]), name


def test_old_none_checkpoint_stays_blind_through_a_save_and_load(tmp_path):
    policy, path = _saved_blind_policy(tmp_path, "none")
    ckpt = load_checkpoint(path)
    want = _outputs(policy, _obs(8, seed=4, target="zeros"))
    for g, w in zip(_outputs(ckpt.policy, _obs(8, seed=4, target="current")), want):
        assert torch.equal(g, w)
    # saved again (a resumed run's next checkpoint): today's record, still blind to the target
    again = save_policy(tmp_path / "again", ckpt.policy, env_config=ckpt.env_config, target="none")
    assert json.loads((again / "tracking.json").read_text())["no_reference_target"] == "current_state"
    for g, w in zip(_outputs(load_checkpoint(again).policy, _obs(8, seed=4, target="full")), want):
        assert torch.equal(g, w)


def test_old_demo_checkpoint_and_new_none_checkpoint_see_their_target(tmp_path):
    policy, path = _saved_blind_policy(tmp_path, "demo")  # a demo policy is not made blind
    assert torch.equal(load_checkpoint(path).policy.norms["target"].var, policy.norms["target"].var)
    torch.manual_seed(0)
    fresh = make_policy(PolicyConfig(arch="mlp", mlp_hidden=(32, 16), value_hidden=(16,)))
    fresh.update_normalizers(_obs(64, seed=1, target="current"))
    new = load_checkpoint(save_policy(tmp_path / "new", fresh, env_config=None, target="none"))
    obs = _obs(8, seed=5, target="current")
    for g, w in zip(_outputs(new.policy, obs), _outputs(fresh, obs)):
        assert torch.equal(g, w)
    assert not torch.equal(_outputs(new.policy, obs)[0], _outputs(fresh, _obs(8, seed=5, target="zeros"))[0])


def test_bad_records_fail_with_one_line(tmp_path):
    _, path = _saved_blind_policy(tmp_path, "none")
    tracking = json.loads((path / "tracking.json").read_text())
    (path / "tracking.json").write_text(json.dumps({**tracking, "no_reference_target": "future"}))
    with pytest.raises(ValueError, match=r"no_reference_target 'future' is not one of"):
        load_checkpoint(path)
    torch.manual_seed(0)
    seen = make_policy(PolicyConfig(arch="mlp", mlp_hidden=(8,), value_hidden=(8,)))
    seen.update_normalizers(_obs(16, seed=2, target="current"))  # not the all-zero target
    odd = save_policy(tmp_path / "odd", seen, env_config=None, target="none")
    tracking = json.loads((odd / "tracking.json").read_text())
    del tracking["no_reference_target"]
    (odd / "tracking.json").write_text(json.dumps(tracking))
    with pytest.raises(ValueError, match=r"target normaliser's mean is not 0"):
        load_checkpoint(odd)


def test_train_cli_none_trains_on_the_current_state_target(tmp_path):
    """``train policy --target none``: the policy's target normaliser saw the current-state entries and
    never a reference entry, and tracking.json records the observation."""
    data = tmp_path / "demos"
    assert main(["demos", "generate", "--tasks", "cut_bread", "--per-task", "1", "--no-rgb", "--out", str(data)]) == 0
    run = tmp_path / "run"
    assert main(["train", "policy", "--data", str(data), "--target", "none", "--arch", "mlp", "--out", str(run),
                 "--iterations", "1", "--num-envs", "2", "--horizon", "4", "--minibatch", "8"]) == 0  # fmt: skip
    folder = run / (run / "latest").read_text().strip() / "policy"
    tracking = json.loads((folder / "tracking.json").read_text())
    assert tracking["target"] == "none" and tracking["no_reference_target"] == "current_state"
    norm = load_checkpoint(folder).policy.norms["target"]
    assert not norm.mean[REFERENCE].any()
    assert (norm.mean[_entries(["entity_link_dist"])] > 0).all() and norm.mean[_entries(["entity_bps"])].any()
