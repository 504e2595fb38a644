"""The whole DexFuture closed loop on this machine: per-component latency and the control rate.

    python benchmarks/control.py [--envs 1] [--steps 64] [--strides 1,4,16] [--async-strides 4,16]
                                 [--tasks cut_apple,stir_bowl]

One control step of the hierarchy = render the egocentric frame + encode the frames a refresh reads
(each once) + the predictor's refresh (every S steps, amortised) + the tracking policy's forward +
physics and the env's bookkeeping (observations, target, reward, metrics). Each row runs the bundled
``linktf_demo`` policy on fresh demos of ``--tasks`` (seeds 3000+, which no shipped model saw) with
``--envs`` envs in one batch; the ``predicted`` rows use the bundled fold predictor that never saw the
task. The ``demo`` row (privileged demo target: no pixels, no predictor) is the same loop without the
high level, measured in the same run, so the ratio says what the hierarchy costs. Times are ms per
control step of one env (the batch's time over ``--envs``); the control rate is the steps/s every env of
the batch makes (with ``--envs 1``: the real-time rate of one robot), env steps/s the batch's. The
``asynchronous`` rows run the predictor (encode + predict) in its own thread: the control step waits for
neither, so their total is the control thread's wall time, the encode / predict columns are the worker's
time per step (not on the control path) and "forecast delay" the control steps a forecast arrived after its
window. A *paced* row runs the asynchronous loop on a fixed control clock (``--paced-hz``, 60 by default),
as a robot would: its total is the work per step, its rate the clock's, and it counts the steps that ended
after their tick (missed deadlines); the idle time left in each tick goes to the predictor's thread. Run
nothing else beside it.
"""

from __future__ import annotations

import argparse
import json
import os
import time
from dataclasses import replace

os.environ.setdefault("MUJOCO_GL", "egl")

import numpy as np  # noqa: E402
import torch  # noqa: E402

from dexfuture.assets import bundled_policy, bundled_predictor, bundled_predictors  # noqa: E402
from dexfuture.control.predicted import PredictedTargets  # noqa: E402
from dexfuture.control.target_sources import make_target_source  # noqa: E402
from dexfuture.data.demos.generate import iter_demos  # noqa: E402
from dexfuture.models.checkpoint import load_checkpoint  # noqa: E402
from dexfuture.models.encoders import make_encoder  # noqa: E402
from dexfuture.models.predictor.checkpoint import load_predictor  # noqa: E402
from dexfuture.sim.entities import EntitySpec  # noqa: E402
from dexfuture.sim.env import EpisodeData, TrackingEnv  # noqa: E402


def unseen_predictors(tasks: list[str]) -> dict:
    """{task: the bundled predictor that did not train on it}."""
    out = {}
    for name in bundled_predictors():
        model, meta = load_predictor(bundled_predictor(name))
        for task in tasks:
            if task not in meta["tasks"] and task not in out:
                out[task] = model
    missing = sorted(set(tasks) - set(out))
    if missing:
        raise SystemExit(f"no bundled predictor left {missing} unseen")
    return out


def run_loop(policy, episodes, env_config, source, steps: int, warmup: int, pace_hz: float = 0.0) -> dict[str, float]:
    """Step the closed loop; → seconds per control step of the batch, by component. ``pace_hz`` > 0: a robot's
    fixed control clock — each step waits for its tick (the wait is idle time the predictor's thread can use)
    and a step that ends after its tick is a missed deadline."""
    env = TrackingEnv(episodes, replace(env_config, num_envs=len(episodes), random_start=False, thresholds="test"),
                      source)  # fmt: skip
    render_s = [0.0]
    inner_render = env._render

    def timed_render(i: int):
        t0 = time.perf_counter()
        frame = inner_render(i)
        render_s[0] += time.perf_counter() - t0
        return frame

    env._render = timed_render
    obs = env.reset(episodes=np.arange(len(episodes)))
    totals = {"policy": 0.0, "env": 0.0}
    marks = {}
    missed, tick0 = 0, time.perf_counter()
    for k in range(warmup + steps):
        if k == warmup:  # start the clocks
            totals = {"policy": 0.0, "env": 0.0}
            render_s[0] = 0.0
            marks = dict(getattr(source, "timings", {}))
            missed, tick0 = 0, time.perf_counter()
            paced_s = 0.0
        t0 = time.perf_counter()
        with torch.no_grad():
            action = policy.act({n: torch.from_numpy(v) for n, v in obs.items()}, deterministic=True).numpy()
        t1 = time.perf_counter()
        obs, *_ = env.step(action)
        t2 = time.perf_counter()
        totals["policy"] += t1 - t0
        totals["env"] += t2 - t1
        if pace_hz > 0 and k >= warmup:
            tick = tick0 + (k - warmup + 1) / pace_hz
            now = time.perf_counter()
            missed += now > tick
            if now < tick:
                time.sleep(tick - now)
            paced_s = time.perf_counter() - tick0
    env.close()
    timings = getattr(source, "timings", {})
    encode = timings.get("encode_s", 0.0) - marks.get("encode_s", 0.0)
    predict = timings.get("predict_s", 0.0) - marks.get("predict_s", 0.0)
    off_thread = getattr(source, "asynchronous", False)
    per_step = {
        "render": render_s[0], "encode": encode, "predict": predict, "policy": totals["policy"],
        "physics + env": totals["env"] - render_s[0] - (0.0 if off_thread else encode + predict),
        "wall": totals["policy"] + totals["env"],
    }  # fmt: skip
    out = {k: v / steps for k, v in per_step.items()}
    if pace_hz > 0:
        out["paced wall"] = paced_s / steps
        out["missed deadlines (%)"] = 100.0 * missed / steps
    stale = getattr(source, "staleness", {})
    if off_thread and stale.get("refreshes"):
        out["forecast delay (steps)"] = stale["steps_sum"] / stale["refreshes"]
    if hasattr(source, "close"):
        source.close()
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--envs", type=int, default=1)
    ap.add_argument("--steps", type=int, default=64)
    ap.add_argument("--warmup", type=int, default=8)
    ap.add_argument("--strides", default="1,4,16")
    ap.add_argument("--async-strides", default="4,16",
                    help="strides also run with the asynchronous predictor ('' for none)")
    ap.add_argument("--paced-hz", type=float, default=60.0,
                    help="also run each asynchronous row on a fixed control clock of this rate (0 = not)")
    ap.add_argument("--worker-threads", default="0",
                    help="comma-separated torch threads of the asynchronous predictor's worker (0 = torch's default)")
    ap.add_argument("--tasks", default="cut_apple,stir_bowl")
    ap.add_argument("--policy", default="linktf_demo")
    ap.add_argument("--json", help="also write the figures here")
    args = ap.parse_args()
    tasks = args.tasks.split(",")
    demos = iter_demos(tasks, max(1, -(-args.envs // len(tasks))), seed=3000, render=False)
    episodes = [EpisodeData(k, meta["task"], frames, [EntitySpec.from_json(e) for e in meta["entities"]], meta)
                for k, (frames, _, meta, _) in enumerate(demos)][: args.envs]  # fmt: skip
    ckpt = load_checkpoint(bundled_policy(args.policy))
    policy = ckpt.policy.eval()
    predictors = unseen_predictors(tasks)
    encoder = make_encoder(next(iter(predictors.values())).config.encoder)
    rows = {"demo target (no high level)": run_loop(policy, episodes, ckpt.env_config, make_target_source("demo"),
                                                    args.steps, args.warmup)}  # fmt: skip
    for s in (int(x) for x in args.strides.split(",")):
        source = PredictedTargets(predictors, refresh_stride=s, encoder=encoder)
        rows[f"predicted, S = {s}"] = run_loop(policy, episodes, ckpt.env_config, source, args.steps, args.warmup)
    for s in (int(x) for x in args.async_strides.split(",") if x):
        source = PredictedTargets(predictors, refresh_stride=s, encoder=encoder, asynchronous=True)
        rows[f"predicted, S = {s}, asynchronous"] = run_loop(policy, episodes, ckpt.env_config, source, args.steps,
                                                             args.warmup)  # fmt: skip
        for threads in (int(x) for x in args.worker_threads.split(",")) if args.paced_hz > 0 else ():
            source = PredictedTargets(predictors, refresh_stride=s, encoder=encoder, asynchronous=True,
                                      worker_threads=threads)  # fmt: skip
            tag = f", worker {threads} thread{'s' * (threads != 1)}" if threads else ""
            rows[f"predicted, S = {s}, asynchronous, paced at {args.paced_hz:g} Hz{tag}"] = run_loop(
                policy, episodes, ckpt.env_config, source, args.steps, args.warmup, pace_hz=args.paced_hz)
    base = rows["demo target (no high level)"]["wall"]
    parts = ["render", "encode", "predict", "policy", "physics + env"]
    print(f"closed loop, {args.envs} env(s), {args.steps} timed steps, tasks {', '.join(tasks)}; "
          f"torch threads {torch.get_num_threads()}; ms per control step of one env")  # fmt: skip
    print("| row | " + " | ".join(parts) + " | total | control rate per env (Hz) | env steps/s | × demo-target step "
          "| forecast delay (steps) | missed deadlines |")  # fmt: skip
    print("|---|" + "---:|" * (len(parts) + 6))
    for name, r in rows.items():
        total = r["wall"]  # a paced row: the work per step; its rate is the clock's unless it misses deadlines
        rate = 1 / max(total, r.get("paced wall", 0.0))
        cells = " | ".join(f"{1e3 * r[p] / args.envs:.2f}" for p in parts)
        delay = f"{r['forecast delay (steps)']:.2f}" if "forecast delay (steps)" in r else "–"
        missed = f"{r['missed deadlines (%)']:.1f} %" if "missed deadlines (%)" in r else "–"
        print(f"| {name} | {cells} | {1e3 * total / args.envs:.2f} | {rate:.1f} | {args.envs * rate:.1f} "
              f"| {total / base:.2f} | {delay} | {missed} |")  # fmt: skip
    if args.json:
        with open(args.json, "w") as f:
            json.dump({"envs": args.envs, "steps": args.steps, "rows": rows}, f, indent=2)


if __name__ == "__main__":
    main()
