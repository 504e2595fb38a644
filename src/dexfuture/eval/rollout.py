"""Policy evaluation: deterministic rollouts from frame 0 of held-out demos, test-mode failure rule.

Each episode is tracked to its end (success), its failure, or the reference's end; metrics are the
episode averages of DESIGN §6. Optionally the first episode of every task is rendered to mp4.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass, replace
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np
import torch

from dexfuture.control.target_sources import make_target_source
from dexfuture.data.completion import TaskCompletion
from dexfuture.eval.video import draw_ghost, write_mp4
from dexfuture.models.policy.base import ActorCritic
from dexfuture.sim.camera import project_points
from dexfuture.sim.env import EnvConfig, EpisodeData, TrackingEnv
from dexfuture.target_source import TargetSource

if TYPE_CHECKING:
    import mujoco

    from dexfuture.sim.scene import Scene

#: ``observe(env_index, episode, frame, scene, data)``: see :func:`evaluate_policy`
StepObserver = Callable[[int, EpisodeData, int, "Scene", "mujoco.MjData"], None]


@dataclass(frozen=True)
class EvalConfig:
    episodes_per_task: int = 5
    target: str = "demo"
    video_dir: str | None = None
    num_envs: int = 16
    timing: str = "clock"  # EnvConfig.judge_timing: judge against the reference's own clock, or time-aligned


def choose_episodes(episodes: Sequence[EpisodeData], per_task: int) -> list[EpisodeData]:
    """The first ``per_task`` episodes of every task, tasks in name order: what an evaluation scores."""
    by_task: dict[str, list[EpisodeData]] = {}
    for ep in episodes:
        by_task.setdefault(ep.task, []).append(ep)
    return [ep for task in sorted(by_task) for ep in by_task[task][:per_task]]


def evaluate_policy(
    policy: ActorCritic,
    episodes: Sequence[EpisodeData],
    config: EvalConfig = EvalConfig(),
    target_source: TargetSource | None = None,
    env_config: EnvConfig | None = None,
    observe: StepObserver | None = None,
) -> list[dict]:
    """→ one metrics row per evaluated episode (task, seed, success, E_t, E_r, E_j, E_ft, steps).

    ``observe(env_index, episode, frame, scene, data)``, if given, runs after every env step for each env
    still in its evaluation episode: ``frame`` is the reference frame the state stands for, ``data`` the
    env's ``MjData`` with the state, contacts and constraint forces of that step (read it, never write it;
    the rows are then the same as without an observer). Benchmarks read grasps there.

    It runs right after each step's physics (:attr:`TrackingEnv.after_physics`), before the env resets a
    finished env, so an episode of ``steps`` steps from frame 0 is observed at frames 1 … ``steps``, its
    failing or last step included (as :func:`dexfuture.eval.floor.replay_pd`'s observer).
    """
    chosen = choose_episodes(episodes, config.episodes_per_task)
    if not chosen:
        raise ValueError("no episodes to evaluate")
    rows: list[dict] = []
    base = env_config or EnvConfig()
    if observe is not None and base.backend != "c":
        raise ValueError(f"evaluate_policy: a step observer reads contacts and constraint forces from MjData, which "
                         f"backend {base.backend!r} keeps on its device; observe with backend 'c'")  # fmt: skip
    source = target_source or make_target_source(config.target)
    videos_done: set[str] = set()
    completion = TaskCompletion()
    for start in range(0, len(chosen), config.num_envs):
        group = chosen[start : start + config.num_envs]
        cfg = replace(base, num_envs=len(group), random_start=False, thresholds="test", judge_timing=config.timing)
        env = TrackingEnv(group, cfg, source, completion=completion)
        obs = env.reset(episodes=np.arange(len(group)))  # one env per chosen episode
        done: list[dict] = []
        render = [config.video_dir is not None and ep.task not in videos_done for ep in group]
        for ep, r in zip(group, render):
            if r:
                videos_done.add(ep.task)
        frames = {i: [] for i in range(len(group)) if render[i]}
        renderers = {}
        if frames:
            from dexfuture.sim.render import EgoRenderer

            renderers = {i: EgoRenderer(env.sim.scenes[i].model) for i in frames}
        active = np.ones(len(group), bool)
        if observe is not None:  # every env still in its evaluation episode, after each step's physics
            def after_physics(e: TrackingEnv, active=active, group=group) -> None:  # (active changes in place)
                for i in np.flatnonzero(active):
                    observe(int(i), group[i], int(e.frame[i]), e.sim.scenes[i], e.sim.datas[i])

            env.after_physics = after_physics
        while active.any():
            with torch.no_grad():
                action = policy.act({k: torch.from_numpy(v) for k, v in obs.items()}, deterministic=True).numpy()
            for i in frames:
                if active[i]:
                    frames[i].append(_with_forecast(renderers[i].render(env.sim.datas[i]), source, i, env))
            obs, _, term, trunc, info = env.step(action)
            done += info["episodes"]
            ended = term | trunc
            for row_i in np.flatnonzero(ended & active):
                active[row_i] = False
        # rows come in completion order; match them back to episodes
        for row, ep in zip(_order(done, group), group):
            rows.append(dict(row, task=ep.task, seed=int(ep.meta.get("seed", -1)), episode=ep.index))
        for i, r in renderers.items():
            r.close()
            write_mp4(np.stack(frames[i]), Path(config.video_dir) / f"{group[i].task}.mp4")
        env.close()
    return rows


def _with_forecast(frame: np.ndarray, source: TargetSource, i: int, env: TrackingEnv) -> np.ndarray:
    """The frame with the source's predicted future of env ``i`` drawn as a ghost (for a source that has a
    ``forecast``: the predicted hand links at its horizons), else as it is."""
    forecast = getattr(source, "forecast", None)
    links = forecast(i) if forecast is not None else None
    if links is None:
        return frame
    scene = env.sim.scenes[i]
    h, w = frame.shape[:2]
    camera = replace(scene.config.camera, width=w, height=h)
    uv = project_points(links.reshape(len(links), -1, 3), camera.intrinsics, scene.extrinsics)
    return draw_ghost(frame, uv)


def _order(done: list[dict], group: Sequence[EpisodeData]) -> list[dict]:
    """Rows come out in completion order; each carries its env index (added by the env)."""
    by_env: dict[int, dict] = {}
    for row in done:  # the first completion of each env is its evaluation episode
        by_env.setdefault(row["env"], row)
    return [by_env[i] for i in range(len(group))]
