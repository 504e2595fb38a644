"""PPO speed figures (prints them; not a test).

    python benchmarks/ppo.py --data DATASET [--envs 32] [--iterations 3] [--epochs 5] [--minibatch 512]

- PPO env steps/s while training (rollout + update), per policy arch, on this machine's cores;
- rollout-only env steps/s (env + policy inference);
- policy forward latency at batch 1 and batch N (inference, no grad).
"""

from __future__ import annotations

import argparse
import os
import shutil
import tempfile
import time

import numpy as np
import torch

from dexfuture.models.policy import PolicyConfig, make_policy
from dexfuture.spec.layout import OBS_DIMS
from dexfuture.train.ppo.algorithm import PPOHyperParams
from dexfuture.train.ppo.runner import PPORunner, TrainConfig


def latency_ms(policy, batch: int, repeats: int = 10) -> float:
    obs = {k: torch.randn(batch, v) for k, v in OBS_DIMS.items()}
    with torch.no_grad():
        policy(obs)
        t0 = time.perf_counter()
        for _ in range(repeats):
            policy(obs)
    return 1000 * (time.perf_counter() - t0) / repeats


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--data", required=True)
    ap.add_argument("--envs", type=int, default=32)
    ap.add_argument("--iterations", type=int, default=3)
    ap.add_argument("--minibatch", type=int, default=512)
    ap.add_argument("--epochs", type=int, default=5)
    args = ap.parse_args()
    print(f"cores: {os.cpu_count()}  torch threads: {torch.get_num_threads()}")
    for arch in ("mlp", "linktf"):
        policy = make_policy(PolicyConfig(arch=arch))
        n_params = sum(p.numel() for p in policy.parameters())
        lat = {b: latency_ms(policy, b, 10 if b < 1024 else 3) for b in (1, args.envs, 1024)}
        print(f"[{arch}] {n_params / 1e6:.2f} M params; forward latency: "
              + ", ".join(f"batch {b} {ms:.2f} ms" for b, ms in lat.items()))  # fmt: skip
        out = tempfile.mkdtemp(prefix=f"bench_ppo_{arch}_")
        try:
            cfg = TrainConfig(data=args.data, out=out, arch=arch, num_envs=args.envs, horizon=32,
                              iterations=args.iterations, checkpoint_every=10**6, split="all",
                              ppo=PPOHyperParams(minibatch=args.minibatch, epochs=args.epochs))  # fmt: skip
            rows = PPORunner(cfg, resume=False).train(progress=False)
            sps = np.mean([r["steps_per_s"] for r in rows[1:] or rows])
            roll = np.mean([r["rollout_steps_per_s"] for r in rows[1:] or rows])
            print(f"[{arch}] PPO training: {sps:,.0f} env steps/s overall, {roll:,.0f} env steps/s in rollouts "
                  f"({args.envs} envs, horizon 32, {args.epochs} epochs, minibatch {args.minibatch})")  # fmt: skip
        finally:
            shutil.rmtree(out, ignore_errors=True)


if __name__ == "__main__":
    main()
