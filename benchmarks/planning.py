"""Planning vs amortised prediction on this machine: ms per control step of one env, and the ratio.

    python benchmarks/planning.py --world-model RUN_OR_FOLDER [--steps 6] [--task cut_bread]

Rows (every one the whole control step of one env: decision + physics, on one fresh demo of ``--task``,
seed 3000, which no shipped model saw; ``--steps`` steps after a warm-up, all in this process):

- world-model CEM with the paper's budget (horizon 16, 128 samples, 16 elites, 4 iterations) at goal
  horizons 16 (a 16-step rollout per candidate) and 1 (one step: the rollout stops at the goal);
- the same CEM with MuJoCo as the model (goal horizon 1, and 16 unless ``--no-sim16``);
- DexWM's original budget (horizon 3, 1024 samples, 10 elites, 10 iterations) with the world model;
- DexFuture: the bundled ``linktf_demo`` on the targets of the bundled fold predictor that never saw the
  task, refreshed every 4 steps (render + encode + amortised prediction + policy + physics);
- the same policy on the privileged demo target (no pixels, no predictor).

It prints a table and one JSON line. Run nothing else beside it; spreads of ~25 % between quiet runs were
seen for the closed loop (``benchmarks/control.py``).
"""

from __future__ import annotations

import argparse
import json
import os
from dataclasses import replace

os.environ.setdefault("MUJOCO_GL", "egl")

import torch  # noqa: E402

from dexfuture.assets import bundled_policy, bundled_predictor  # noqa: E402
from dexfuture.control.planned import CEMConfig, planner_env_config  # noqa: E402
from dexfuture.control.predicted import PredictedTargets, route_predictors  # noqa: E402
from dexfuture.control.target_sources import make_target_source  # noqa: E402
from dexfuture.data.demos.generate import iter_demos  # noqa: E402
from dexfuture.eval.table4 import PlannerRow, controller_speed, make_controller, policy_speed  # noqa: E402
from dexfuture.models.checkpoint import load_checkpoint  # noqa: E402
from dexfuture.models.encoders import make_encoder  # noqa: E402
from dexfuture.models.predictor.checkpoint import load_predictor  # noqa: E402
from dexfuture.models.world_model import load_world_model, resolve_world_model_dir  # noqa: E402
from dexfuture.sim.entities import EntitySpec  # noqa: E402
from dexfuture.sim.env import EnvConfig, EpisodeData  # noqa: E402


def _episode(task: str) -> EpisodeData:
    frames, _, meta, _ = next(iter_demos([task], per_task=1, seed=3000, render=False, image_size=224))
    return EpisodeData(0, task, frames, [EntitySpec.from_json(e) for e in meta["entities"]], meta)


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--world-model", required=True, help="a world-model run, checkpoint or folder")
    p.add_argument("--task", default="cut_bread")
    p.add_argument("--steps", type=int, default=6)
    p.add_argument("--no-sim16", action="store_true", help="skip the slow simulator CEM at goal horizon 16")
    args = p.parse_args()
    torch.set_grad_enabled(False)
    episode = _episode(args.task)
    model, _ = load_world_model(resolve_world_model_dir(args.world_model))
    env_config = planner_env_config(EnvConfig())
    rows: dict[str, dict] = {}
    plans = [("world-model CEM, paper budget, goal 16", PlannerRow("", "base", 16), CEMConfig.paper()),
             ("world-model CEM, paper budget, goal 1", PlannerRow("", "base", 1), CEMConfig.paper()),
             ("world-model CEM, DexWM budget, goal 3", PlannerRow("", "base", 3), CEMConfig.dexwm_original()),
             ("simulator CEM, paper budget, goal 1", PlannerRow("", "simulator", 1), CEMConfig.paper())]
    if not args.no_sim16:
        plans.append(("simulator CEM, paper budget, goal 16", PlannerRow("", "simulator", 16), CEMConfig.paper()))
    for name, row, cem in plans:
        controller, close = make_controller(row, {"base": model}, cem, env_config)
        steps = args.steps if row.goal_horizon == 1 else max(2, args.steps // 3)
        rows[name] = controller_speed(controller, episode, env_config, steps=steps)
        close()
    ckpt = load_checkpoint(bundled_policy("linktf_demo"))
    folds = [load_predictor(bundled_predictor(name)) for name in ("foldA", "foldB")]
    by_task = route_predictors(folds, [args.task], "unseen")
    encoder = make_encoder(next(m for m, _ in folds if m.config.use_vision).config.encoder)
    rows["DexFuture (predicted target, S = 4)"] = policy_speed(
        ckpt.policy, lambda: PredictedTargets(by_task, refresh_stride=4, encoder=encoder), episode,
        replace(ckpt.env_config), steps=max(16, args.steps))  # fmt: skip
    rows["tracking policy, demo target"] = policy_speed(ckpt.policy, lambda: make_target_source("demo"), episode,
                                                        ckpt.env_config, steps=max(32, args.steps))  # fmt: skip
    ref = rows["DexFuture (predicted target, S = 4)"]["hz"]
    print("| row | ms / control step | Hz | DexFuture ÷ row |\n|---|---:|---:|---:|")
    for name, r in rows.items():
        print(f"| {name} | {r['ms_per_step']:.1f} | {r['hz']:.3g} | {ref / r['hz']:.3g} |")
    print(json.dumps({"task": args.task, "rows": rows}))


if __name__ == "__main__":
    main()
