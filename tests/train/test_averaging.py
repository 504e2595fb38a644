"""Tail averaging of a run's checkpoints (``dexfuture.train.averaging``, ``dexfuture train average``)."""

import json

import pytest
import torch

from dexfuture.cli import TrainAverageCommand, train_average
from dexfuture.models.checkpoint import load_checkpoint, save_policy
from dexfuture.models.policy import PolicyConfig, make_policy
from dexfuture.spec.layout import OBS_DIMS
from dexfuture.train.averaging import average_checkpoints, run_checkpoints

SMALL = dict(arch="mlp", mlp_hidden=(8, 4), value_hidden=(4,))


def _policy(seed: int, **config):
    torch.manual_seed(seed)
    policy = make_policy(PolicyConfig(**{**SMALL, **config}))
    policy.update_normalizers({k: torch.randn(5, d) * (seed + 1) + seed for k, d in OBS_DIMS.items()})
    with torch.no_grad():
        policy.log_std.fill_(-2.0 - seed)
    return policy


def _run(tmp_path, iterations, **config):
    """A run folder with checkpoints/iter_N/policy for ``iterations``; returns it and the saved policies."""
    run, saved = tmp_path / "run", []
    for i, it in enumerate(iterations):
        policy = _policy(i, **config)
        save_policy(run / "checkpoints" / f"iter_{it:06d}" / "policy", policy, env_config=None, target="demo",
                    meta={"iteration": it, "seed": 0})  # fmt: skip
        saved.append(policy)
    return run, saved


def test_mean_of_the_weights_normalisers_and_std_from_the_last(tmp_path):
    run, saved = _run(tmp_path, [10, 20, 30])
    paths = run_checkpoints(run, 20, 30)
    assert [p.parent.name for p in paths] == ["iter_000020", "iter_000030"]
    avg = average_checkpoints(paths).policy.state_dict()
    a, b = saved[1].state_dict(), saved[2].state_dict()
    for key, value in avg.items():
        if key.startswith("norms.") or key == "log_std":
            assert torch.equal(value, b[key]), key  # the last checkpoint's running statistics and noise
        elif value.is_floating_point():
            assert torch.allclose(value, (a[key] + b[key]) / 2, atol=1e-7), key
    assert not torch.equal(avg["mean_head.weight"], b["mean_head.weight"])


def test_cli_writes_a_policy_folder_that_loads(tmp_path, capsys):
    run, saved = _run(tmp_path, [25, 50])
    out = train_average(TrainAverageCommand(run=run, first=1, last=50, out=tmp_path / "avg"))
    ckpt = load_checkpoint(out)
    assert ckpt.meta["averaged_iterations"] == [25, 50] and ckpt.meta["iteration"] == 50
    assert json.loads((out / "tracking.json").read_text())["target"] == "demo"
    obs = {k: torch.randn(3, d) for k, d in OBS_DIMS.items()}
    with torch.no_grad():
        want = average_checkpoints(run_checkpoints(run, 1, 50)).policy(obs)
        assert all(torch.equal(x, y) for x, y in zip(ckpt.policy(obs), want))
    assert "mean weights of 2 checkpoints (iter_000025, iter_000050)" in capsys.readouterr().out


def test_bad_input_one_line(tmp_path):
    run, _ = _run(tmp_path, [10])
    with pytest.raises(ValueError, match=r"checkpoints: no checkpoint with iteration in \[20, 30\] \(have: 10\)$"):
        run_checkpoints(run, 20, 30)
    with pytest.raises(FileNotFoundError, match="no such folder"):
        run_checkpoints(tmp_path / "nowhere", 1, 2)
    with pytest.raises(ValueError, match=r"--last \(1\) must be ≥ --first \(5\)"):
        TrainAverageCommand(run=run, first=5, last=1, out=tmp_path / "o")
    # checkpoints of two different policies cannot be averaged
    other = tmp_path / "other"
    save_policy(other, _policy(3, mlp_hidden=(8, 8)), env_config=None, target="demo", meta={"iteration": 1})
    with pytest.raises(ValueError, match="policy config differs"):
        average_checkpoints([other, run / "checkpoints" / "iter_000010" / "policy"])
