"""MuJoCo Warp against MuJoCo C on the same episodes (prints tables; not a test).

    python benchmarks/backends.py trajectories [--steps 200] [--device cpu]
    python benchmarks/backends.py success --data VAL_DEMOS [--per-task 6] [--device cpu]

- ``trajectories``: per task, the two demos of seeds 1-2 as one batch of 2 envs tracking their demo targets
  with zero residual, once per backend: the largest link and entity position difference over the first 40
  steps and over ``--steps``, whether the episode ends agree, and ms per control step of each backend
  (what tests/sim/test_mjwarp.py asserts over 40 steps).
- ``success``: the zero-residual tracker and the shipped ``linktf_demo`` on ``--per-task`` demos of every
  task of ``--data`` (seeds no policy trained on), on both backends in one run: SR with Wilson intervals,
  the paired exact McNemar test, successes per task.
"""

from __future__ import annotations

import argparse
import os
import time
from dataclasses import replace

os.environ.setdefault("MUJOCO_GL", "egl")

import numpy as np  # noqa: E402
import torch  # noqa: E402

from dexfuture.control.target_sources import make_target_source  # noqa: E402
from dexfuture.data.demos.generate import iter_demos  # noqa: E402
from dexfuture.data.tasks import registered_tasks  # noqa: E402
from dexfuture.sim.entities import EntitySpec  # noqa: E402
from dexfuture.sim.env import EnvConfig, EpisodeData, TrackingEnv  # noqa: E402
from dexfuture.spec.layout import ACTION_DIM  # noqa: E402


def trajectories(steps: int, device: str) -> None:
    print(f"| task | link, 40 steps (mm) | entity, 40 steps (mm) | link, {steps} steps (mm) | entity, {steps} steps "
          f"(mm) | same episode ends ({steps}) | C ms/step | Warp ({device}) ms/step |")  # fmt: skip
    print("|---|---:|---:|---:|---:|---|---:|---:|")
    zero = np.zeros((2, ACTION_DIM))
    for task in registered_tasks():
        episodes = [EpisodeData(k, m["task"], f, [EntitySpec.from_json(e) for e in m["entities"]], m)
                    for k, (f, _, m, _) in enumerate(iter_demos([task], 2, seed=1, render=False))]  # fmt: skip
        out = {}
        for backend in ("c", "mjwarp"):
            cfg = EnvConfig(num_envs=2, num_threads=1, thresholds="test", backend=backend, warp_device=device,
                            one_structure_per_task=True)  # fmt: skip
            env = TrackingEnv(episodes, cfg, make_target_source("demo"))
            env.reset(np.arange(2))
            env.step(zero)  # warm-up (Warp compiles a new structure's kernels on its first step)
            link, entity, ends = [], [], []
            t0 = time.perf_counter()
            for _ in range(steps):
                _, _, terminated, truncated, _ = env.step(zero)
                live = env.live_state()
                link.append(live.link_pos.copy())
                entity.append(live.entity_pos[:, :2].copy())
                ends.append(terminated | truncated)
            out[backend] = (np.array(link), np.array(entity), np.array(ends), (time.perf_counter() - t0) / steps)
            env.close()
        (lc, ec, dc, tc), (lw, ew, dw, tw) = out["c"], out["mjwarp"]
        dl = np.linalg.norm(lw - lc, axis=-1).reshape(steps, -1).max(1) * 1e3
        de = np.linalg.norm(ew - ec, axis=-1).reshape(steps, -1).max(1) * 1e3
        print(f"| {task} | {dl[:40].max():.3f} | {de[:40].max():.3f} | {dl.max():.2f} | {de.max():.2f} | "
              f"{bool((dw == dc).all())} | {tc * 1e3:.1f} | {tw * 1e3:.1f} |", flush=True)  # fmt: skip


class _ZeroResidual:
    """The tracker that always acts 0: the env's action base alone (the demo target's next pose and joints)."""

    def act(self, obs, deterministic: bool = True) -> torch.Tensor:
        return torch.zeros(obs["proprio"].shape[0], ACTION_DIM)


def success(data: str, per_task: int, device: str) -> None:
    from dexfuture.assets import bundled_policy
    from dexfuture.data.io import DemoDataset
    from dexfuture.eval.rollout import EvalConfig, evaluate_policy
    from dexfuture.eval.stats import mcnemar_exact, wilson_interval
    from dexfuture.models.checkpoint import load_checkpoint
    from dexfuture.sim.env import load_episodes

    episodes = load_episodes(DemoDataset(data))
    ckpt = load_checkpoint(bundled_policy("linktf_demo"))
    print("| tracker | backend | SR (%) [95 %] | successes | time (s) |")
    print("|---|---|---:|---:|---:|")
    verdicts: dict[tuple[str, str], dict] = {}
    for name, policy, base in (("zero residual", _ZeroResidual(), EnvConfig()),
                               ("linktf_demo (shipped)", ckpt.policy, ckpt.env_config)):  # fmt: skip
        for backend in ("c", "mjwarp"):
            t0 = time.perf_counter()
            rows = evaluate_policy(policy, episodes, EvalConfig(episodes_per_task=per_task, num_envs=16),
                                   env_config=replace(base, backend=backend, warp_device=device))  # fmt: skip
            won = {(r["task"], r["episode"]): bool(r["success"]) for r in rows}
            verdicts[(name, backend)] = won
            k, n = sum(won.values()), len(won)
            lo, hi = wilson_interval(k, n)
            print(f"| {name} | {backend} | {100 * k / n:.1f} [{100 * lo:.1f}, {100 * hi:.1f}] | {k}/{n} | "
                  f"{time.perf_counter() - t0:.0f} |", flush=True)  # fmt: skip
    for name in ("zero residual", "linktf_demo (shipped)"):
        c, w = verdicts[(name, "c")], verdicts[(name, "mjwarp")]
        only_c = sum(c[e] and not w[e] for e in c)
        only_w = sum(w[e] and not c[e] for e in c)
        per_task = {}
        for (task, _), v in c.items():
            per_task.setdefault(task, [0, 0])[0] += v
        for (task, _), v in w.items():
            per_task[task][1] += v
        print(f"{name}: only C {only_c}, only Warp {only_w}, exact McNemar p = {mcnemar_exact(only_c, only_w):.3f}; "
              f"successes per task (C, Warp): {per_task}")  # fmt: skip


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    sub = ap.add_subparsers(dest="what", required=True)
    t = sub.add_parser("trajectories")
    t.add_argument("--steps", type=int, default=200)
    t.add_argument("--device", default="cpu", help="Warp device")
    s = sub.add_parser("success")
    s.add_argument("--data", required=True, help="demos no policy trained on (validation or test seeds)")
    s.add_argument("--per-task", type=int, default=6)
    s.add_argument("--device", default="cpu", help="Warp device")
    args = ap.parse_args()
    if args.what == "trajectories":
        trajectories(args.steps, args.device)
    else:
        success(args.data, args.per_task, args.device)


if __name__ == "__main__":
    main()
