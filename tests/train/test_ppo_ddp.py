"""PPO under torchrun (gloo, 2 ranks): one update on each rank's half equals one process on the combined batch;
a 2-rank training run resumes exactly; a checkpoint of another rank count is refused."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest
import torch

from dexfuture.cli import main
from dexfuture.models.policy import PolicyConfig, make_policy
from dexfuture.spec.layout import ACTION_DIM, OBS_DIMS
from dexfuture.train.ppo.algorithm import PPO, PPOHyperParams
from dexfuture.train.ppo.runner import PPORunner, TrainConfig

ROOT = str(Path(__file__).resolve().parents[2])
HP = dict(minibatch=32, epochs=3, lr=1e-3)  # one minibatch per epoch: 32 samples, 16 on each of 2 ranks


def _batch(n: int = 32) -> dict:
    g = torch.Generator().manual_seed(7)
    obs = {k: torch.randn(n, d, generator=g) * 2 + 0.5 for k, d in OBS_DIMS.items()}
    return {"obs": obs, "actions": torch.randn(n, ACTION_DIM, generator=g) * 0.1,
            "log_probs": torch.zeros(n), "advantages": torch.randn(n, generator=g),
            "returns": torch.randn(n, generator=g) * 3, "values": torch.zeros(n)}  # fmt: skip


def _updated_policy(batch: dict):
    torch.manual_seed(0)
    policy = make_policy(PolicyConfig(arch="mlp"))
    policy.update_normalizers(_batch()["obs"])  # the same normalisers everywhere
    ppo = PPO(policy, PPOHyperParams(**HP))
    with torch.no_grad():  # the rollout policy's own log-probabilities (the first ratios are 1)
        dist, _ = policy.distribution(batch["obs"])
        batch = {**batch, "log_probs": dist.log_prob(batch["actions"]).sum(-1)}
    stats = ppo.update(batch, torch.Generator().manual_seed(1))
    return policy, ppo, stats


UPDATE_WORKER = """
import sys, torch
sys.path.insert(0, {root!r})
from dexfuture.train.distributed import init_distributed
from tests.train.test_ppo_ddp import _batch, _updated_policy
rank, world = init_distributed()
full = _batch()
half = {{k: ({{o: t[rank * 16:(rank + 1) * 16] for o, t in v.items()}} if k == "obs" else v[rank * 16:(rank + 1) * 16])
        for k, v in full.items()}}
policy, ppo, stats = _updated_policy(half)
if rank == 0:
    torch.save({{"params": dict(policy.state_dict()), "lr": ppo.lr, "value_norm": ppo.value_norm.state_dict()}},
               {dest!r})
"""


def _torchrun(script: Path, *args: str) -> None:
    cmd = [sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc_per_node", "2", str(script), *args]
    proc = subprocess.run(cmd, capture_output=True, text=True, env={**os.environ, "OMP_NUM_THREADS": "1"},
                          timeout=600)  # fmt: skip
    assert proc.returncode == 0, proc.stderr[-3000:]


def test_one_update_on_two_ranks_equals_one_process_on_the_combined_batch(tmp_path):
    script = tmp_path / "update.py"
    script.write_text(UPDATE_WORKER.format(root=ROOT, dest=str(tmp_path / "ddp.pt")))
    _torchrun(script)
    ddp = torch.load(tmp_path / "ddp.pt")
    policy, ppo, _ = _updated_policy(_batch())
    assert ddp["lr"] == pytest.approx(ppo.lr)  # the KL-adaptive lr moved alike (the ranks' mean KL)
    torch.testing.assert_close(ddp["value_norm"]["mean"], ppo.value_norm.state_dict()["mean"])
    for k, v in policy.state_dict().items():
        torch.testing.assert_close(ddp["params"][k], v, atol=1e-5, rtol=1e-4, msg=k)  # float summation order
    start = make_policy(PolicyConfig(arch="mlp"))
    assert any(not torch.equal(start.state_dict()[k], v) for k, v in policy.state_dict().items() if "norm" not in k)


@pytest.fixture(scope="module")
def demos(tmp_path_factory):
    out = tmp_path_factory.mktemp("ppo_ddp") / "demos"
    assert main(["demos", "generate", "--tasks", "cut_bread", "--per-task", "2", "--no-rgb", "--out", str(out)]) == 0
    return out


RUN_WORKER = """
import json, sys, torch
sys.path.insert(0, {root!r})
from dexfuture.train.distributed import init_distributed
from dexfuture.train.ppo.algorithm import PPOHyperParams
from dexfuture.train.ppo.runner import PPORunner, TrainConfig
rank, world = init_distributed()
out, iterations = sys.argv[1], int(sys.argv[2])
cfg = TrainConfig(data={data!r}, out=out, arch="mlp", num_envs=2, horizon=6, iterations=iterations, checkpoint_every=1,
                  split="all", seed=3, ppo=PPOHyperParams(minibatch=8, epochs=2))
rows = PPORunner(cfg).train(progress=False)
json.dump([r["policy_loss"] for r in rows], open(out + f"/losses_{{rank}}.json", "w"))
"""


@pytest.mark.slow
def test_a_two_rank_run_resumes_exactly(demos, tmp_path):
    script = tmp_path / "run.py"
    script.write_text(RUN_WORKER.format(root=ROOT, data=str(demos)))
    straight, resumed = tmp_path / "a", tmp_path / "b"
    _torchrun(script, str(straight), "3")
    _torchrun(script, str(resumed), "2")
    _torchrun(script, str(resumed), "3")  # picks up at iteration 2
    a = json.loads((straight / "losses_0.json").read_text())
    b = json.loads((resumed / "losses_0.json").read_text())
    assert b == a[2:]
    pa = torch.load(straight / "checkpoints" / "iter_000003" / "training_state.pt", weights_only=False)
    pb = torch.load(resumed / "checkpoints" / "iter_000003" / "training_state.pt", weights_only=False)
    assert len(pa["rank_states"]) == 2 and pa["env_steps"] == 3 * 6 * 2 * 2
    for x, y in zip(pa["rank_states"], pb["rank_states"]):
        assert torch.equal(x["generator"], y["generator"])
    assert not torch.equal(pa["rank_states"][0]["generator"], pa["rank_states"][1]["generator"])  # per-rank seeds
    lines = (straight / "metrics.jsonl").read_text().splitlines()
    assert len(lines) == 3  # rank 0 alone logs
    cfg = TrainConfig(data=str(demos), out=str(straight), arch="mlp", num_envs=2, horizon=6, iterations=4,
                      split="all", seed=3)  # fmt: skip
    with pytest.raises(ValueError, match="saved by 2 torchrun rank"):
        PPORunner(cfg)  # one process cannot continue a 2-rank run
