"""Table 4 of the paper (appendix): DexWM-style CEM planning against DexFuture, speed and success, one run.

Rows, every one on the same test demos (frame 0, test thresholds, the demo's clock):

- **DexWM (GT target, {Finetune, No-finetune} + Horizon {1, 16})**: CEM over the learned world model
  (:class:`~dexfuture.control.planned.WorldModelPlanner`), the goal the demo's state 1 or 16 steps ahead;
  "No-finetune" = a world model trained on the other tasks only, "Finetune" = that model fine-tuned on
  rollouts of the evaluated tasks (other demos of them than the test ones).
- **Simulator CEM (GT target, Horizon g)**: the same CEM with MuJoCo as the model — what planning reaches
  with a perfect model (beyond the paper).
- **PD floor, planner's action space**: the floor's command sent through the planner's action space — the
  check that this action space can do the tasks at all.
- **DexFuture** (predicted target; the hierarchy of Table 1) and the **demo-target transformer** (the oracle).

Speed (Hz) is the whole control loop of one env (planning or predicting, the policy, physics) measured on
the first test demo for ``speed_steps`` steps after a warm-up, every row in the same process.
"""

from __future__ import annotations

import time
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, replace

import numpy as np
import torch

from dexfuture.control.planned import (
    CEMConfig,
    SimulatorPlanner,
    WorldModelPlanner,
    floor_action,
    planner_env_config,
    world_state,
)  # fmt: skip
from dexfuture.control.target_sources import make_target_source
from dexfuture.data.completion import TaskCompletion
from dexfuture.eval.rollout import _order, choose_episodes
from dexfuture.eval.tables import ALL, summary_records
from dexfuture.models.world_model import WorldModel
from dexfuture.sim.env import EnvConfig, EpisodeData, TrackingEnv
from dexfuture.sim.hands import get_hand


@dataclass(frozen=True)
class PlannerRow:
    name: str
    model: str  # "finetuned" | "base" (world models) | "simulator" | "floor"
    goal_horizon: int = 1
    # "hold": the CEM starts from holding still (the last plan, shifted), as DexWM's; "goal": from the command
    # towards the goal (wrists to its pose, fingers to its joint angles squeezed; beyond the paper)
    prior: str = "hold"
    init_std: float | None = None  # the CEM's initial std for this row (None: the budget's)


def planner_rows(goal_horizons: Sequence[int] = (1, 16), simulator_horizons: Sequence[int] = (1,),
                 finetuned: bool = True, goal_prior: float | None = None) -> list[PlannerRow]:  # fmt: skip
    """The paper's four DexWM rows (finetune / no finetune × goal horizons), the simulator-model CEM rows and
    the floor in the planner's action space; with ``goal_prior`` (the CEM's initial std for them) also the
    first DexWM goal horizon (finetuned model, or the base one) and each simulator row with the CEM started
    from the command towards the goal."""
    rows = []
    for g in goal_horizons:
        if finetuned:
            rows.append(PlannerRow(f"DexWM (GT target, Finetune + Horizon {g})", "finetuned", g))
        rows.append(PlannerRow(f"DexWM (GT target, No-finetune + Horizon {g})", "base", g))
    rows += [PlannerRow(f"Simulator CEM (GT target, Horizon {g})", "simulator", g) for g in simulator_horizons]
    if goal_prior is not None:
        label = "Finetune" if finetuned else "No-finetune"
        rows += [PlannerRow(f"DexWM (GT target, {label} + Horizon {g}, goal-command prior)",
                            "finetuned" if finetuned else "base", g, "goal", goal_prior) for g in goal_horizons[:1]]
        rows += [PlannerRow(f"Simulator CEM (GT target, Horizon {g}, goal-command prior)", "simulator", g, "goal",
                            goal_prior) for g in simulator_horizons]  # fmt: skip
    rows.append(PlannerRow("PD floor, planner's action space (GT target)", "floor"))
    return rows


#: ``controller(env) → (N, 56)`` actions for the env's present state
Controller = Callable[[TrackingEnv], np.ndarray]


def make_controller(row: PlannerRow, world_models: Mapping[str, WorldModel], cem: CEMConfig, env_config: EnvConfig,
                    seed: int = 0) -> tuple[Controller, Callable[[], None]]:  # fmt: skip
    """The row's controller and its ``close``."""
    if row.model == "floor":
        def floor(env: TrackingEnv) -> np.ndarray:
            live = env.live_state()
            return floor_action(env.demo_reference(env.frame + 1), live.wrist_pos, live.wrist_quat,
                                config=env.config, hands=env.hands)  # fmt: skip

        return floor, lambda: None
    cfg = replace(cem, goal_horizon=row.goal_horizon, horizon=max(cem.horizon, row.goal_horizon),
                  init_std=cem.init_std if row.init_std is None else row.init_std)
    if row.model == "simulator":
        planner = SimulatorPlanner(env_config, cfg, _hands(env_config), seed=seed)

        def simulate(env: TrackingEnv) -> np.ndarray:
            _forget_new_episodes(planner, env)
            goal = env.demo_reference(env.frame + row.goal_horizon)
            return planner.act(env.sim.scenes, env.sim.datas, goal, env.actions.joint_targets, _prior(row, env, goal))

        return simulate, planner.close
    if row.model not in world_models:
        raise KeyError(f"{row.name}: no world model {row.model!r} given")
    wm_planner = WorldModelPlanner(world_models[row.model], cfg, _hands(env_config), seed=seed)

    def imagine(env: TrackingEnv) -> np.ndarray:
        _forget_new_episodes(wm_planner, env)
        state = world_state(env.live_state(), env.state.joint_pos(), env.state.joint_vel())
        goal = env.demo_reference(env.frame + row.goal_horizon)
        return wm_planner.act(state, goal, env.actions.joint_targets, _prior(row, env, goal))

    return imagine, lambda: None


def _hands(env_config: EnvConfig):
    return tuple(get_hand(env_config.scene.hand, side) for side in ("right", "left"))


def _prior(row: PlannerRow, env: TrackingEnv, goal) -> np.ndarray | None:
    """With ``row.prior == "goal"``: the command towards the goal from the present wrists (the PD floor's)."""
    if row.prior == "hold":
        return None
    live = env.live_state()
    return floor_action(goal, live.wrist_pos, live.wrist_quat, config=env.config, hands=env.hands)


def _forget_new_episodes(planner, env: TrackingEnv) -> None:
    fresh = np.flatnonzero(env.steps == 0)
    if len(fresh):
        planner.reset(fresh)


def evaluate_controller(controller: Controller, episodes: Sequence[EpisodeData], env_config: EnvConfig, *,
                        episodes_per_task: int, num_envs: int = 8) -> list[dict]:  # fmt: skip
    """:func:`dexfuture.eval.rollout.evaluate_policy` for a controller that reads the env itself (a planner):
    one env per chosen demo, frame 0, test thresholds, each env's first episode → metrics rows."""
    chosen = choose_episodes(episodes, episodes_per_task)
    rows = []
    for start in range(0, len(chosen), num_envs):
        group = chosen[start : start + num_envs]
        cfg = replace(env_config, num_envs=len(group), random_start=False, thresholds="test")
        env = TrackingEnv(group, cfg, make_target_source("demo"), completion=TaskCompletion())
        env.reset(episodes=np.arange(len(group)))
        done, active = [], np.ones(len(group), bool)
        while active.any():
            _, _, term, trunc, info = env.step(controller(env))
            done += info["episodes"]
            active &= ~(term | trunc)
        for row, ep in zip(_order(done, group), group):
            rows.append(dict(row, task=ep.task, seed=int(ep.meta.get("seed", -1)), episode=ep.index))
        env.close()
    return rows


def _loop_speed(decide: Callable[[TrackingEnv, dict], np.ndarray], episode: EpisodeData, env_config: EnvConfig,
                source, *, steps: int, warmup: int) -> dict[str, float]:  # fmt: skip
    """Control rate of one env on ``episode``: mean wall time of ``steps`` control steps (``decide(env, obs)``
    + physics) after ``warmup`` steps → {"hz", "ms_per_step", "steps"}; ``source`` is closed afterwards."""
    env = TrackingEnv([episode], replace(env_config, num_envs=1, random_start=False, thresholds="test"), source)
    obs = env.reset(episodes=np.zeros(1, np.int64))
    times = []
    try:
        for k in range(warmup + steps):
            t0 = time.perf_counter()
            obs, *_ = env.step(decide(env, obs))
            if k >= warmup:
                times.append(time.perf_counter() - t0)
    finally:
        env.close()
        if hasattr(source, "close"):
            source.close()
    ms = 1e3 * float(np.mean(times))
    return {"hz": 1e3 / ms, "ms_per_step": ms, "steps": steps}


def controller_speed(controller: Controller, episode: EpisodeData, env_config: EnvConfig, *, steps: int,
                     warmup: int = 2) -> dict[str, float]:  # fmt: skip
    """:func:`_loop_speed` of a controller that reads the env itself (a planner)."""
    return _loop_speed(lambda env, _: controller(env), episode, env_config, make_target_source("demo"),
                       steps=steps, warmup=warmup)  # fmt: skip


def policy_speed(policy, source_factory: Callable[[], object], episode: EpisodeData, env_config: EnvConfig, *,
                 steps: int, warmup: int = 4) -> dict[str, float]:  # fmt: skip
    """:func:`_loop_speed` of a policy on a target source (made fresh by ``source_factory``)."""

    @torch.no_grad()
    def act(_, obs: dict) -> np.ndarray:
        return policy.act({k: torch.from_numpy(v) for k, v in obs.items()}, deterministic=True).numpy()

    return _loop_speed(act, episode, env_config, source_factory(), steps=steps, warmup=warmup)


def run_planner_rows(rows: Sequence[PlannerRow], episodes: Sequence[EpisodeData],
                     world_models: Mapping[str, WorldModel], *, cem: CEMConfig, episodes_per_task: int,
                     speed_steps: int, base_env: EnvConfig | None = None,
                     num_envs: int = 8, seed: int = 0, progress: Callable[[str], None] = lambda _: None,
                     ) -> tuple[dict[str, list[dict]], dict[str, dict]]:  # fmt: skip
    """Every planner row: metrics rows on the episodes and the one-env speed → (results, speeds)."""
    env_config = planner_env_config(base_env or EnvConfig())
    results, speeds = {}, {}
    for row in rows:
        progress(row.name)
        controller, close = make_controller(row, world_models, cem, env_config, seed)
        try:
            speeds[row.name] = controller_speed(controller, episodes[0], env_config, steps=speed_steps)
            results[row.name] = evaluate_controller(controller, episodes, env_config,
                                                    episodes_per_task=episodes_per_task, num_envs=num_envs)  # fmt: skip
        finally:
            close()
    return results, speeds


def table4_markdown(results: Mapping[str, Sequence[Mapping]], speeds: Mapping[str, Mapping], *,
                    reference: str | None = None, notes: Sequence[str] = ()) -> str:  # fmt: skip
    """The table: Speed (Hz, one env, whole loop), SR [Wilson 95 %] with survival and completion, E_t, E_j,
    E_ft (cm), episodes; with ``reference`` (a row name) each row's speed ratio to it."""
    records = {r["method"]: r for r in summary_records(results, baseline=None) if r["task"] == ALL}
    ref_hz = speeds[reference]["hz"] if reference in speeds else None
    head = "| method | Speed (Hz) | " + ("speed ÷ reference | " if ref_hz else "")
    lines = [*(f"> {n}" for n in notes), *([""] if notes else []),
             head + "SR (%) | survived (%) | completed (%) | E_t (cm) | E_j (cm) | E_ft (cm) | episodes |",
             "|---|---:|" + ("---:|" if ref_hz else "") + "---:|---:|---:|---:|---:|---:|---:|"]  # fmt: skip
    for name, rec in records.items():
        hz = speeds[name]["hz"]
        ratio = f"{hz / ref_hz:.4g} | " if ref_hz else ""
        lines.append(f"| {name} | {hz:.3g} | {ratio}{rec['SR']:.1f} [{rec['SR_low']:.1f}, {rec['SR_high']:.1f}] | "
                     f"{rec.get('survived', float('nan')):.1f} | {rec.get('completed', float('nan')):.1f} | "
                     f"{rec['E_t']:.2f} | {rec['E_j']:.2f} | {rec['E_ft']:.2f} | {rec['episodes']} |")  # fmt: skip
    return "\n".join(lines)
