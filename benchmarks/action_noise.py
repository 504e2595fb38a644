"""How much exploration noise the suite's episodes survive (prints a table; not a test).

    python benchmarks/action_noise.py --data DEMOS [--tasks cut_bread,shear_paper] [--per-task 24]
                                      [--sigmas 0,0.02,0.05,0.135] [--contact-margins 0.01,0.03]
                                      [--noise-on all,wrist,fingers] [--finger-sigmas 0.01,0.02]
                                      [--grasp-squeezes 0,0.02]

The zero-residual tracker (the demo target with action 0: the PD floor in the policy's action space) with
i.i.d. Gaussian noise of std ``sigma`` added to its (56,) action each control step, clipped to [-1, 1], as a
PPO policy with ``log_std = log(sigma)`` samples its actions in training. Training thresholds (the env's
``thresholds="train"``), the missing-contact rule's margin set per column (0.01 m is the suite's). Every
demo of a task starts at frame 0. ``--noise-on`` picks the action entries the noise is added to (``wrist``:
each hand's 6 wrist-pose entries; ``fingers``: its 22 joint entries). ``--finger-sigmas`` instead gives the
finger entries their own stds (each against every ``--sigmas`` value, which then holds for the wrist), as a
policy trained with ``--init-log-std-fingers`` samples. ``--grasp-squeezes`` (rad) runs each configuration with
``EnvConfig.grasp_squeeze`` added to every flexion target (0 = the suite's). Per (task, noise, sigma, margin, squeeze):
survival and success (survival and completion) with Wilson 95 % intervals, the mean steps, and what failed
the episodes. The shipped recipe trains with std 0.135 (``init_log_std -2``) at the suite's 0.01 m margin.
"""

from __future__ import annotations

import argparse
import collections
import os

os.environ.setdefault("MUJOCO_GL", "egl")

import numpy as np  # noqa: E402

from dexfuture.control.target_sources import make_target_source  # noqa: E402
from dexfuture.data.completion import TaskCompletion  # noqa: E402
from dexfuture.data.io import DemoDataset  # noqa: E402
from dexfuture.eval.stats import wilson_interval  # noqa: E402
from dexfuture.sim.env import EnvConfig, TrackingEnv, load_episodes  # noqa: E402
from dexfuture.spec.layout import ACTION, ACTION_DIM, HAND_ACTION_DIM  # noqa: E402


def noise_mask(on: str) -> np.ndarray:
    """``(56,)`` 1 where ``on`` (all / wrist / fingers) adds noise, after :data:`dexfuture.spec.layout.ACTION`."""
    per_hand = np.zeros(HAND_ACTION_DIM)
    wrist = ACTION.index("wrist_pos").start, ACTION.index("wrist_rot").stop
    if on in ("all", "wrist"):
        per_hand[wrist[0] : wrist[1]] = 1.0
    if on in ("all", "fingers"):
        per_hand[wrist[1] :] = 1.0
    if on not in ("all", "wrist", "fingers"):
        raise SystemExit(f"--noise-on: expected all, wrist or fingers, got {on!r}")
    return np.tile(per_hand, 2)


def noise_std(on: str, sigma: float, finger_sigma: float | None = None) -> np.ndarray:
    """``(56,)`` per-entry noise std: ``sigma`` where ``on`` adds noise, or ``sigma`` on the wrists and
    ``finger_sigma`` on the fingers when that is given."""
    if finger_sigma is None:
        return sigma * noise_mask(on)
    return sigma * noise_mask("wrist") + finger_sigma * noise_mask("fingers")


def run(episodes, std: np.ndarray, margin: float, seed: int = 0, squeeze: float = 0.0) -> list[dict]:
    n = len(episodes)
    cfg = EnvConfig(num_envs=n, thresholds="train", train_contact_margin_m=margin, seed=seed, grasp_squeeze=squeeze)
    env = TrackingEnv(episodes, cfg, make_target_source("demo"), completion=TaskCompletion())
    env.reset(np.arange(n))
    rng = np.random.default_rng(seed)
    rows: dict[int, dict] = {}
    try:
        for _ in range(int(env.config.step_limit(int(env.episode_lengths().max()))) + 1):
            _, _, _, _, info = env.step(np.clip(std * rng.standard_normal((n, ACTION_DIM)), -1.0, 1.0))
            for row in info["episodes"]:
                rows.setdefault(row["env"], row)  # the first episode of each env (its reset starts another)
            if len(rows) == n:
                break
    finally:
        env.close()
    return [rows[i] for i in range(n)]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--data", required=True)
    ap.add_argument("--tasks", default="all")
    ap.add_argument("--per-task", type=int, default=24)
    ap.add_argument("--sigmas", default="0,0.02,0.05,0.135")
    ap.add_argument("--contact-margins", default="0.01,0.03")
    ap.add_argument("--noise-on", default="all", help="comma-separated: all, wrist, fingers")
    ap.add_argument("--finger-sigmas", default="", help="comma-separated finger stds (then --sigmas is the wrist's)")
    ap.add_argument("--grasp-squeezes", default="0", help="comma-separated rad added to every flexion target")
    args = ap.parse_args()
    episodes = load_episodes(DemoDataset(args.data))
    tasks = sorted({e.task for e in episodes}) if args.tasks == "all" else args.tasks.split(",")
    print("| task | noise on | action noise std | contact margin (m) | grasp squeeze (rad) | episodes | survived (%) "
          "| success (%) | mean steps | failed by |")  # fmt: skip
    print("|---|---|---:|---:|---:|---:|---:|---:|---:|---|")
    for task in tasks:
        eps = [e for e in episodes if e.task == task][: args.per_task]
        if not eps:
            raise SystemExit(f"--tasks: no demo of task {task!r} in {args.data}")
        fingers = [float(f) for f in args.finger_sigmas.split(",")] if args.finger_sigmas else [None]
        groups = ["split"] if args.finger_sigmas else args.noise_on.split(",")
        margins, squeezes = args.contact_margins.split(","), args.grasp_squeezes.split(",")
        configs = [(on, float(m), float(s), f, float(q)) for on in groups for m in margins for q in squeezes
                   for s in args.sigmas.split(",") for f in fingers]  # fmt: skip
        for on, margin, sigma, finger, squeeze in configs:
            rows = run(eps, noise_std(on, sigma, finger), margin, squeeze=squeeze)
            k = len(rows)
            surv, succ = sum(r["survived"] for r in rows), sum(r["success"] for r in rows)
            (s_lo, s_hi), (c_lo, c_hi) = wilson_interval(surv, k), wilson_interval(succ, k)
            why = collections.Counter(r["failed_by"] for r in rows if r["failed_by"])
            label = f"{sigma:g}" if finger is None else f"{sigma:g} wrist, {finger:g} fingers"
            print(f"| {task} | {on} | {label} | {margin:g} | {squeeze:g} | {k} | "
                  f"{100 * surv / k:.0f} [{100 * s_lo:.0f}, {100 * s_hi:.0f}] | "
                  f"{100 * succ / k:.0f} [{100 * c_lo:.0f}, {100 * c_hi:.0f}] | "
                  f"{np.mean([r['steps'] for r in rows]):.0f} | {dict(why) or '–'} |", flush=True)  # fmt: skip


if __name__ == "__main__":
    main()
