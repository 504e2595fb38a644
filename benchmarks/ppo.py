"""PPO speed figures, fp32 and bf16 side by side in one run (prints them; not a test).

    dexfuture demos generate --tasks all --per-task 2 --no-rgb --out /tmp/ppo_demos
    python benchmarks/ppo.py --data /tmp/ppo_demos [--envs 32] [--horizon 32] [--epochs 5] [--minibatch 1024]
        [--iterations 3] [--archs linktf,mlp] [--no-cpu-recipe] [--allocator default|retain|both]

``--archs`` entries are ``ARCH`` or ``ARCH:CRITIC`` (``PolicyConfig.critic``, e.g. ``linktf:token`` for the
per-link transformer with its value head on the trunk; default: PolicyConfig's).

Per policy arch and per compute precision (``PPOHyperParams.precision``):

- policy forward latency (inference, no grad) at batch 1, the env count, and 1024; fwd+bwd at the
  minibatch sizes; plus the fp32 code under ``torch.autocast(bf16)`` for reference (not a training option);
- PPO training through ``PPORunner(...).train()``: overall env steps/s (rollout + update), rollout env
  steps/s, and the split of an iteration into rollout / update / the rest (logging, GAE), for the given
  recipe (default DESIGN §7's: 5 epochs, minibatch 1024) and for the recipe the CPU project trains with
  (2 epochs, minibatch 512);
- the runner rolls out in the update's precision (a bf16 run's rollout forwards are bf16 too; the bf16
  forward does not depend on the batch it runs in, so the update's first ratios are exactly 1, as in fp32).

``--allocator retain`` tells glibc malloc to keep freed memory (no mmap for large blocks, no trimming):
on this VM a fresh page costs a fault plus zeroing, and torch allocates every activation afresh, so
large tensors pay it on every forward and backward. ``both`` runs everything with the default allocator
first, then again with ``retain`` (its effect cannot be undone inside a process).

The first iteration of each PPO run is a warm-up and is left out of the means. The cores are often
shared: compare rows of one run, and repeat a run whose numbers look off.
"""

from __future__ import annotations

import argparse
import functools
import os
import shutil
import tempfile
import time
from dataclasses import dataclass

import numpy as np
import torch

from dexfuture.models.policy import PolicyConfig, make_policy
from dexfuture.spec.layout import OBS_DIMS
from dexfuture.train.memory import retain_freed_memory
from dexfuture.train.ppo.algorithm import PPOHyperParams
from dexfuture.train.ppo.runner import PPORunner, TrainConfig


def _best_ms(fn, repeats: int) -> float:
    fn()
    best = float("inf")
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        best = min(best, time.perf_counter() - t0)
    return 1000 * best


LATENCY_ROWS = ("fp32", "autocast", "bf16")  # autocast: the fp32 code under torch.autocast(bf16), for reference


def _policy_call(policy, obs: dict, row: str):
    if row == "autocast":
        with torch.autocast("cpu", dtype=torch.bfloat16):
            mean, log_std, value = policy(obs)
        return mean.float(), log_std, value.float()
    return policy(obs, precision=row)


@torch.no_grad()
def _forward(policy, obs: dict, row: str) -> None:
    _policy_call(policy, obs, row)


def _forward_backward(policy, obs: dict, row: str) -> None:
    mean, log_std, value = _policy_call(policy, obs, row)
    (mean.square().mean() + value.square().mean() + log_std.sum()).backward()


def _policy_config(spec: str) -> PolicyConfig:
    """``"ARCH"`` or ``"ARCH:CRITIC"`` → its PolicyConfig."""
    arch, _, critic = spec.partition(":")
    return PolicyConfig(arch=arch, **({"critic": critic} if critic else {}))


def latency_table(archs: list[str], batches: list[int], train_batches: list[int]) -> None:
    """Forward (no grad) and fwd+bwd milliseconds, best of a few, precisions interleaved."""
    cols = [f"fwd@{b}" for b in batches] + [f"fwd+bwd@{b}" for b in train_batches]
    print(f"{'arch':12s} {'precision':9s}" + "".join(f"{c:>14s}" for c in cols))
    for arch in archs:
        torch.manual_seed(0)
        policy = make_policy(_policy_config(arch))
        obs = {b: {k: torch.randn(b, d) for k, d in OBS_DIMS.items()} for b in {*batches, *train_batches}}
        res: dict[str, dict[str, float]] = {p: {} for p in LATENCY_ROWS}
        for _ in range(2):  # interleaved passes; the best of each kept
            for prec in LATENCY_ROWS:
                for b in batches:
                    ms = _best_ms(functools.partial(_forward, policy, obs[b], prec), 3 if b >= 512 else 15)
                    res[prec][f"fwd@{b}"] = min(ms, res[prec].get(f"fwd@{b}", ms))
                for b in train_batches:
                    ms = _best_ms(functools.partial(_forward_backward, policy, obs[b], prec), 2)
                    res[prec][f"fwd+bwd@{b}"] = min(ms, res[prec].get(f"fwd+bwd@{b}", ms))
        for prec in LATENCY_ROWS:
            cells = "".join(f"{res[prec][c]:14.1f}" for c in cols)
            ratio = "" if prec == "fp32" else "  ×" + " ×".join(f"{res['fp32'][c] / res[prec][c]:.2f}" for c in cols)
            print(f"{arch:12s} {prec:9s}{cells}{ratio}")


@dataclass
class Recipe:
    epochs: int
    minibatch: int
    label: str


def ppo_run(args, arch: str, precision: str, recipe: Recipe) -> dict:
    config = _policy_config(arch)
    out = tempfile.mkdtemp(prefix=f"bench_ppo_{config.arch}_")
    try:
        hp = PPOHyperParams(minibatch=recipe.minibatch, epochs=recipe.epochs, precision=precision)
        cfg = TrainConfig(data=args.data, out=out, arch=config.arch, num_envs=args.envs, horizon=args.horizon,
                          iterations=args.iterations, checkpoint_every=10**6, split="all", ppo=hp,
                          policy={"critic": config.critic})  # fmt: skip
        runner = PPORunner(cfg, resume=False)
        update_s: list[float] = []
        update = runner.ppo.update

        def timed_update(batch, generator):
            t0 = time.perf_counter()
            stats = update(batch, generator)
            update_s.append(time.perf_counter() - t0)
            return stats

        runner.ppo.update = timed_update
        rows = runner.train(progress=False)
    finally:
        shutil.rmtree(out, ignore_errors=True)
    keep = slice(1, None) if len(rows) > 1 else slice(None)
    steps = args.horizon * args.envs
    iter_s = np.mean([steps / r["steps_per_s"] for r in rows[keep]])
    roll_s = np.mean([steps / r["rollout_steps_per_s"] for r in rows[keep]])
    upd_s = float(np.mean(update_s[keep]))
    return {"steps_per_s": steps / iter_s, "rollout_steps_per_s": steps / roll_s, "iter_s": iter_s,
            "rollout_s": roll_s, "update_s": upd_s, "other_s": iter_s - roll_s - upd_s}  # fmt: skip


def ppo_table(args, archs: list[str], recipes: list[Recipe]) -> None:
    for recipe in recipes:
        print(f"\n{recipe.label}: {args.envs} envs × horizon {args.horizon}, {recipe.epochs} epochs, "
              f"minibatch {recipe.minibatch}; {args.iterations} iterations (first left out)")  # fmt: skip
        head = f"{'arch':12s} {'precision':21s} {'env steps/s':>12s} {'×fp32':>6s} {'rollout steps/s':>16s}"
        print(head + f" {'s/iter':>7s} {'rollout s':>10s} {'update s':>9s} {'other s':>8s}")
        for arch in archs:
            base = None
            for precision in ("fp32", "bf16"):
                r = ppo_run(args, arch, precision, recipe)
                base = base or r["steps_per_s"]
                name = precision
                print(f"{arch:12s} {name:21s} {r['steps_per_s']:12,.0f} {r['steps_per_s'] / base:6.2f} "
                      f"{r['rollout_steps_per_s']:16,.0f} {r['iter_s']:7.2f} {r['rollout_s']:10.2f} "
                      f"{r['update_s']:9.2f} {r['other_s']:8.2f}", flush=True)  # fmt: skip


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--data", required=True, help="demo dataset (dexfuture demos generate ...)")
    ap.add_argument("--envs", type=int, default=32)
    ap.add_argument("--horizon", type=int, default=32)
    ap.add_argument("--epochs", type=int, default=5)
    ap.add_argument("--minibatch", type=int, default=1024)
    ap.add_argument("--iterations", type=int, default=3)
    ap.add_argument("--archs", default="linktf,mlp")
    ap.add_argument("--no-cpu-recipe", action="store_true", help="skip the 2-epoch, minibatch-512 recipe")
    ap.add_argument("--allocator", choices=("default", "retain", "both"), default="default")
    args = ap.parse_args()
    archs = args.archs.split(",")
    recipes = [Recipe(args.epochs, args.minibatch, "recipe")]
    if not args.no_cpu_recipe and (args.epochs, args.minibatch) != (2, 512):
        recipes.append(Recipe(2, 512, "CPU project recipe"))
    amx = "amx_bf16" in open("/proc/cpuinfo").read() if os.path.exists("/proc/cpuinfo") else False
    print(f"torch {torch.__version__}, cores {os.cpu_count()}, torch threads {torch.get_num_threads()}, "
          f"AMX-BF16 {'yes' if amx else 'no'}")  # fmt: skip
    for alloc in ("default", "retain") if args.allocator == "both" else (args.allocator,):
        if alloc == "retain" and not retain_freed_memory():
            print("allocator: could not set glibc mallopt; skipped")
            continue
        print(f"\n=== allocator: {alloc} ===\npolicy latency, ms (best of a few; × = fp32 ÷ this row)")
        latency_table(archs, [1, args.envs, 1024], sorted({args.minibatch, *(r.minibatch for r in recipes[1:])}))
        ppo_table(args, archs, recipes)


if __name__ == "__main__":
    main()
