"""Record transitions with actions for the world model: rollouts in physics, written in the dataset format.

Each recorded episode is one rollout from frame 0 of a demo, driven by

- ``"floor"``: the PD floor's command (the demo's next wrist pose and joint angles squeezed into the grasp)
  in the planner's action space (:func:`~dexfuture.control.planned.planner_env_config`), plus temporally
  correlated Gaussian noise (AR(1), ``noise_rho``) with one standard deviation per rollout drawn from
  ``noise_levels`` — the noise gives the model the counterfactual actions a planner will try; or
- a policy checkpoint folder (``driver=<path>``): the policy acts in its own action space (sampling its
  Gaussian: the spread of PPO's exploration) and the command it sent (finger targets = ``ctrl``, wrist goal
  = the impedance drive's mocap pose) is converted to the planner's action space after each step.

Frames are the simulated states (the dataset's fields: poses, velocities, projections, tip distances,
camera); the extra frame field ``action (56,)`` is the planner-space action taken *at* that frame
(``action_valid`` False on the last frame, which has none). Episodes end where the env ends them
(``thresholds``: the training failure rule by default, so noisy rollouts still run some way) or at the end
of the demo. Episode meta: the source demo's task, seed and split, the driver and the noise level.
"""

from __future__ import annotations

import logging
from collections.abc import Sequence
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np
import torch
from tqdm import tqdm

from dexfuture.control.planned import floor_action, planner_env_config
from dexfuture.control.target_sources import make_target_source
from dexfuture.data.io import DatasetWriter, DemoDataset
from dexfuture.data.schema import EPISODE_FIELDS, FieldSpec
from dexfuture.geometry.rotations import wxyz_to_xyzw
from dexfuture.models.checkpoint import load_checkpoint
from dexfuture.sim.entities import NUM_ANCHORS
from dexfuture.sim.env import EnvConfig, EpisodeData, TrackingEnv
from dexfuture.sim.env.actions import command_to_action
from dexfuture.sim.env.episodes import load_episodes
from dexfuture.spec.layout import ACTION_DIM

log = logging.getLogger(__name__)

ACTION_FIELDS = (
    FieldSpec("action", (ACTION_DIM,), "float32", "1",
              "planner-space action taken at this frame (wrist goal offset / scale, absolute finger targets "
              "mapped to [-1, 1]; dexfuture.control.planned)"),
    FieldSpec("action_valid", (), "bool", "", "the frame has an action (False on an episode's last frame)"),
)  # fmt: skip


#: the source demo's meta a rollout keeps (not its per-frame annotations, hashes or row offsets)
_KEPT_META = ("task", "seed", "split", "entities", "task_split", "paper_id", "verb", "params")


@dataclass(frozen=True)
class RecordConfig:
    data: str = ""  # demos to roll out
    out: str = ""
    tasks: tuple[str, ...] = ()  # empty = every task of the dataset
    split: str | None = "train"  # the demos' split (None = all)
    driver: str = "floor"  # "floor" or a policy checkpoint folder
    noise_levels: tuple[float, ...] = (0.0, 0.05, 0.15, 0.3)  # action-units std, one per rollout, cycled
    noise_rho: float = 0.9  # AR(1) correlation of the noise between control steps
    rollouts_per_demo: int = 2
    thresholds: str = "train"
    # m: the missing-contact rule's margin while recording (1 m: off — a noisy grasp may slip and still teach
    # the model what follows; the other failure rules still end a rollout that lost its tool)
    contact_margin_m: float | None = 1.0
    num_envs: int = 8
    seed: int = 0
    overwrite: bool = False


def _driver_policy(driver: str):
    if driver == "floor":
        return None
    return load_checkpoint(driver)


def record_transitions(config: RecordConfig, *, progress: bool = True) -> Path:
    """Roll out ``config.rollouts_per_demo`` rollouts of every selected demo → a dataset at ``config.out``."""
    c = config
    if c.noise_rho < 0 or c.noise_rho >= 1 or any(s < 0 for s in c.noise_levels) or not c.noise_levels:
        raise ValueError(f"record: noise_rho must be in [0, 1) and noise_levels ≥ 0, got {c.noise_rho}, "
                         f"{c.noise_levels}")  # fmt: skip
    dataset = DemoDataset(c.data)
    demos = load_episodes(dataset, split=c.split, tasks=list(c.tasks) or None)
    ckpt = _driver_policy(c.driver)
    if ckpt is None:
        env_cfg = planner_env_config(EnvConfig(thresholds=c.thresholds, seed=c.seed,
                                               train_contact_margin_m=c.contact_margin_m))
        source, policy = make_target_source("demo"), None
    else:
        env_cfg = replace(ckpt.env_config, thresholds=c.thresholds, seed=c.seed, random_start=False,
                          train_contact_margin_m=c.contact_margin_m)
        source, policy = make_target_source(ckpt.target), ckpt.policy
    plan_cfg = planner_env_config(env_cfg)
    jobs = [(d, r) for r in range(c.rollouts_per_demo) for d in range(len(demos))]
    rng = np.random.default_rng(c.seed)
    with DatasetWriter(c.out, fps=dataset.fps, hand=dataset.info.get("hand", "mano"),
                       entity_slots=int(dataset.info["entity_slots"]),
                       num_anchors=int(dataset.info.get("num_anchors", NUM_ANCHORS)), task_names=dataset.task_names,
                       overwrite=c.overwrite, extra_fields=ACTION_FIELDS) as writer:  # fmt: skip
        bar = tqdm(total=len(jobs), desc="rollouts", unit="rollout", disable=not progress)
        for start in range(0, len(jobs), c.num_envs):
            group = jobs[start : start + c.num_envs]
            sigmas = np.array([c.noise_levels[(start + k) % len(c.noise_levels)] for k in range(len(group))])
            for frames, meta in _rollout_group([demos[d] for d, _ in group], sigmas, c.noise_rho, env_cfg, plan_cfg,
                                               source, policy, rng):  # fmt: skip
                episode_fields = dataset.episode(meta["source_episode"], fields=list(EPISODE_FIELDS))
                writer.add_episode(frames, episode_fields, {**meta, "driver": c.driver})
                bar.update()
        bar.close()
    return Path(c.out)


def _rollout_group(demos: Sequence[EpisodeData], sigmas: np.ndarray, rho: float, env_cfg: EnvConfig,
                   plan_cfg: EnvConfig, source, policy, rng: np.random.Generator):  # fmt: skip
    """One env per demo, run to each env's first episode end → (frames, meta) per demo."""
    n = len(demos)
    env = TrackingEnv(list(demos), replace(env_cfg, num_envs=n), source)
    obs = env.reset(episodes=np.arange(n))
    lo, hi = env.actions.lo, env.actions.hi
    frames: list[list[dict]] = [[_frame(env, i)] for i in range(n)]
    actions: list[list[np.ndarray]] = [[] for _ in range(n)]
    active = np.ones(n, bool)
    noise = np.zeros((n, ACTION_DIM))
    pre_wrist: dict[str, np.ndarray] = {}

    def after_physics(e: TrackingEnv) -> None:  # the command just executed and the state it led to
        for i in np.flatnonzero(active):
            scene, d = e.sim.scenes[i], e.sim.datas[i]
            goal_pos = d.mocap_pos[scene.wrist_goal_mocap_ids]
            goal_quat = wxyz_to_xyzw(d.mocap_quat[scene.wrist_goal_mocap_ids])
            fingers = d.ctrl[scene.actuator_ids.reshape(-1)].reshape(2, -1)
            a = command_to_action(fingers, goal_pos, goal_quat, pre_wrist["pos"][i], pre_wrist["quat"][i],
                                  config=plan_cfg, lo=lo, hi=hi)  # fmt: skip
            actions[i].append(a.astype(np.float32))
            frames[i].append(_frame(e, int(i)))

    env.after_physics = after_physics
    while active.any():
        live = env.live_state()
        pre_wrist = {"pos": live.wrist_pos.copy(), "quat": live.wrist_quat.copy()}
        if policy is None:
            noise = env_noise_step(noise, sigmas, rho, rng)
            action = floor_action(env.demo_reference(env.frame + 1), live.wrist_pos, live.wrist_quat,
                                  config=plan_cfg, hands=env.hands) + noise  # fmt: skip
        else:
            with torch.no_grad():
                action = policy.act({k: torch.from_numpy(v) for k, v in obs.items()}, deterministic=False).numpy()
        obs, _, term, trunc, _ = env.step(np.clip(action, -1.0, 1.0))
        active &= ~(term | trunc)
    env.close()
    out = []
    for i, demo in enumerate(demos):
        t = len(frames[i])
        f = {k: np.stack([fr[k] for fr in frames[i]]) for k in frames[i][0]}
        f["action"] = np.concatenate([np.stack(actions[i]), np.zeros((1, ACTION_DIM), np.float32)])
        f["action_valid"] = np.arange(t) < t - 1
        kept = {k: v for k, v in demo.meta.items() if k in _KEPT_META}
        meta = {**kept, "source_episode": int(demo.index), "noise_std": float(sigmas[i])}
        out.append((f, meta))
    return out


def env_noise_step(noise: np.ndarray, sigmas: np.ndarray, rho: float, rng: np.random.Generator) -> np.ndarray:
    """AR(1) noise with stationary std ``sigmas (N,)`` per env: n' = ρ n + √(1 − ρ²) σ ε."""
    return rho * noise + np.sqrt(1 - rho**2) * sigmas[:, None] * rng.standard_normal(noise.shape)


def _frame(env: TrackingEnv, i: int) -> dict[str, np.ndarray]:
    """The dataset frame fields of env ``i``'s present state."""
    scene, d = env.sim.scenes[i], env.sim.datas[i]
    frame = scene.scene_frame(d)  # link 0 is the wrist: its position and velocity are the wrist's
    frame.update(
        wrist_pos=frame["link_pos"][:, 0].copy(), wrist_lin_vel=frame["link_vel"][:, 0].copy(),
        joint_vel=np.asarray(env.state.joint_vel()[i], np.float32),
        cam_intrinsics=np.asarray(scene.intrinsics, np.float32),
        cam_extrinsics=np.asarray(scene.extrinsics, np.float32),
    )  # fmt: skip
    return frame
