"""Batched target-tracking env over recorded demos (one MuJoCo scene per env, threaded physics).

Contract (rsl_rl / Playground style):

- ``reset() -> obs``; ``step(action (N, 56)) -> (obs, reward (N,), terminated (N,), truncated (N,), info)``.
  Envs that finish are reset automatically; ``info["final_obs"]`` holds the observation that ended a
  *truncated* episode so the learner can bootstrap its value. ``terminated`` = failure or instability
  (no bootstrap); ``truncated`` = success (end of the reference reached) or time-out.
- Observations are named groups: ``proprio (N, 2·83)``, ``target (N, 900)``, ``privileged (N, 2·20)``.
- Action per hand (28, in [−1, 1], EMA-smoothed; full action = [right, left]): wrist (6) then 22 finger
  joint commands. ``action_base="target"`` (default) makes the action a *residual on the target*:
  a = 0 sends the wrist drive to the target's next wrist pose and the fingers to its joint angles plus
  ``grasp_squeeze`` on the flexion joints (a recorded contact grasp presses with zero force); the
  action offsets them by ≤ ``wrist_pos_scale`` m / ``wrist_rot_scale`` rad / ``joint_residual_scale``
  rad. Without a target (source ``none``), or with ``action_base="current"``, the same action is
  relative to the current state: wrist offset from the current pose, finger *deltas* on the previous
  targets (a = 0 holds still), or ``joint_action="absolute"`` (targets mapped onto the joint ranges,
  ManipTrans' parametrisation). ``wrist_action="pose"`` (default) commands the impedance wrist drive of
  :mod:`dexfuture.sim.physics`; ``"force"`` commands a wrench (N, N·m; DESIGN §7), never residual.
- Reward: the named terms of :mod:`dexfuture.sim.reward` against the reference frame reached; every
  term's mean is in ``info["reward_terms"]``.
- No NaN leaves the env: an unstable episode (NaN, exploding velocities) is ended, reported in
  ``info["unstable"]`` with zero reward, and reset.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field, replace

import mujoco
import numpy as np

from dexfuture.control.target_sources import DemoTargets, TargetSource
from dexfuture.geometry.rotations import axis_angle_to_quat, quat_mul, wxyz_to_xyzw
from dexfuture.metrics import EpisodeMetrics, FailureThresholds, tracking_errors
from dexfuture.sim.entities import EntitySpec
from dexfuture.sim.physics import (
    GRASP_SQUEEZE,
    BatchedSim,
    drive_wrench,
    is_unstable,
    settle_grasp,
    sync_kinematics,
)  # fmt: skip
from dexfuture.sim.reward import RewardConfig, reward_terms
from dexfuture.sim.scene import HAND_ENTITY_SLOT, TABLE_TOP_Z, Scene, SceneConfig
from dexfuture.spec.layout import ACTION_DIM, HAND_ACTION_DIM, OBS_DIMS, PRIVILEGED_DIM, PROPRIO_DIM  # noqa: F401
from dexfuture.targets import TARGET_DIM, LiveState, Reference, TargetBuilder


@dataclass(frozen=True)
class EnvConfig:
    num_envs: int = 8
    random_start: bool = False  # training option: start at a random reference state
    start_margin: int = 40  # a random start leaves at least this many frames of reference
    first_frame_start: float = 0.0  # with random_start: probability that a reset starts at frame 0 anyway
    #                                 (evaluation starts there; uniform starts hit it 1 / (T - margin) of the time)
    task_sampling: str = "uniform"  # new episode: "uniform" over episodes, or "failure": task ∝ its recent
    #                                 failure rate + failure_floor, then uniform within the task
    failure_floor: float = 0.25
    failure_ema: float = 0.02  # weight of each finished episode in its task's running success rate
    lookahead: int = 1  # target = reference frame t + lookahead
    ema: float = 0.6  # weight of the new action in the exponential moving average
    # what an action of 0 means: "target" = go to the target's next wrist pose and joint angles (the action
    # is a residual on the target; with no target it falls back to "current"); "current" = hold still
    action_base: str = "target"
    wrist_action: str = "pose"  # "pose": a ↦ goal pose of the impedance wrist drive; "force": a ↦ wrench
    joint_action: str = "delta"  # base "current": "delta" = targets move by a·joint_delta_scale per step,
    #                               "absolute" = a ↦ joint range (ManipTrans' parametrisation)
    joint_delta_scale: float = 0.08  # rad per control step at |a| = 1 (delta mode)
    joint_residual_scale: float = 0.3  # rad of offset from the target's joint angles at |a| = 1 (base "target")
    grasp_squeeze: float = GRASP_SQUEEZE  # rad added to the target's flexion angles (a grasp at contact holds nothing)
    wrist_force_scale: float = 15.0  # N at |a| = 1 (force mode)
    wrist_torque_scale: float = 0.6  # N·m at |a| = 1 (force mode)
    wrist_pos_scale: float = 0.03  # m of offset from the base wrist position at |a| = 1 (pose mode)
    wrist_rot_scale: float = 0.2  # rad of offset from the base wrist orientation at |a| = 1 (pose mode)
    thresholds: str = "train"  # failure thresholds: "train" (looser) or "test"
    num_threads: int = 0  # 0 = all cores
    seed: int = 0
    reward: RewardConfig = field(default_factory=RewardConfig)
    scene: SceneConfig = field(default_factory=SceneConfig)

    def __post_init__(self) -> None:
        choices = {"action_base": ("target", "current"), "wrist_action": ("pose", "force"),
                   "task_sampling": ("uniform", "failure"),
                   "joint_action": ("delta", "absolute")}  # fmt: skip
        for name, allowed in choices.items():
            if getattr(self, name) not in allowed:
                raise ValueError(f"EnvConfig.{name} must be one of {allowed}, got {getattr(self, name)!r}")
        if not 0.0 <= self.first_frame_start <= 1.0:
            raise ValueError(f"EnvConfig.first_frame_start must be in [0, 1], got {self.first_frame_start}")
        if self.failure_floor <= 0.0 or not 0.0 < self.failure_ema <= 1.0:
            raise ValueError(f"EnvConfig.failure_floor must be > 0 and failure_ema in (0, 1], "
                             f"got {self.failure_floor}, {self.failure_ema}")  # fmt: skip

    @property
    def scene_config(self) -> SceneConfig:
        """The scene config of every env: the wrist drive follows the wrist action."""
        return replace(self.scene, wrist_drive="impedance" if self.wrist_action == "pose" else "wrench")


@dataclass
class EpisodeData:
    """One reference episode: frames (no RGB), entity specs and the derived reference."""

    index: int
    task: str
    frames: dict[str, np.ndarray]
    entities: list[EntitySpec]
    meta: dict

    @property
    def length(self) -> int:
        return len(self.frames["wrist_pos"])

    @staticmethod
    def from_dataset(dataset, index: int) -> EpisodeData:
        fields = [f for f in dataset.frame_fields if f != "rgb"]
        meta = dataset.episodes[index]
        frames = dataset.episode(index, fields=fields)
        return EpisodeData(index, meta["task"], frames, [EntitySpec.from_json(e) for e in meta["entities"]], meta)


def load_episodes(dataset, *, split: str | None = None, tasks: Sequence[str] | None = None) -> list[EpisodeData]:
    idx = dataset.episode_indices(split=split, tasks=list(tasks) if tasks else None)
    if not idx:
        raise ValueError(f"{dataset.path}: no episodes for split={split!r}, tasks={tasks}")
    return [EpisodeData.from_dataset(dataset, i) for i in idx]


class TrackingEnv:
    def __init__(
        self,
        episodes: Sequence[EpisodeData],
        config: EnvConfig = EnvConfig(),
        target_source: TargetSource | None = None,
    ):
        if not episodes:
            raise ValueError("TrackingEnv needs at least one episode")
        self.config = config
        self.episodes = list(episodes)
        self.target_source = target_source or DemoTargets()
        self.num_envs = config.num_envs
        self.rng = np.random.default_rng(config.seed)
        self._scene_cache: dict[int, Scene] = {}
        self._references: dict[int, dict[str, np.ndarray]] = {}
        n = self.num_envs
        self.episode_of_env = self.rng.integers(0, len(self.episodes), size=n)
        first = [self._scene(int(e)) for e in self.episode_of_env]
        self.sim = BatchedSim(first, num_threads=config.num_threads or None)
        self.hands = first[0].hands
        self.builder = TargetBuilder(*self.hands)
        self.thresholds = FailureThresholds.test() if config.thresholds == "test" else FailureThresholds.train()
        self.metrics = EpisodeMetrics(n, self.thresholds)
        self.frame = np.zeros(n, np.int64)  # reference frame the sim state corresponds to
        self.start_frame = np.zeros(n, np.int64)
        self.steps = np.zeros(n, np.int64)
        self.smoothed = np.zeros((n, ACTION_DIM))
        self.prev_action = np.zeros((n, ACTION_DIM))
        self.joint_targets = np.zeros((n, 2, 22))  # current finger position targets (rad)
        self._lo = np.stack([h.dof_lower for h in self.hands])  # (2, 22)
        self._hi = np.stack([h.dof_upper for h in self.hands])
        self._squeeze = config.grasp_squeeze * np.stack([h.flexion_mask for h in self.hands])  # (2, 22) rad
        self._target_ref: Reference | None = None  # the target source's reference at frame + lookahead
        self.completed: list[dict] = []  # metrics rows of finished episodes (drained by the caller)
        self.tasks = sorted({ep.task for ep in self.episodes})
        self._task_of_episode = np.array([self.tasks.index(ep.task) for ep in self.episodes])
        self.task_success = np.full(len(self.tasks), 0.5)  # running success rate per task (failure sampling)

    # ---- episodes and scenes ------------------------------------------------------------------
    def _scene(self, episode: int) -> Scene:
        if episode not in self._scene_cache:
            self._scene_cache[episode] = Scene(self.episodes[episode].entities, self.config.scene_config)
        return self._scene_cache[episode]

    def _reference(self, episode: int) -> dict[str, np.ndarray]:
        """Reference fields of an episode, ``{name: (T, 2, ...)}`` (entity gathered per hand)."""
        if episode not in self._references:
            self._references[episode] = Reference.from_frames(self.episodes[episode].frames).to_dict()
        return self._references[episode]

    def demo_reference(self, frame: np.ndarray) -> Reference:
        """The demos' reference of every env at per-env frame indices (clamped to each episode)."""
        per_env = [self._reference(int(e)) for e in self.episode_of_env]
        t = np.minimum(frame, self._episode_lengths() - 1)
        return Reference(**{k: np.stack([r[k][ti] for r, ti in zip(per_env, t)]) for k in Reference.fields()})

    def _episode_lengths(self) -> np.ndarray:
        return np.array([self.episodes[int(e)].length for e in self.episode_of_env])

    # ---- reset --------------------------------------------------------------------------------
    def reset(self) -> dict[str, np.ndarray]:
        self._reset_envs(np.arange(self.num_envs), new_episode=False)
        return self._observe()

    def _reset_envs(self, ids: np.ndarray, new_episode: bool = True) -> None:
        for i in ids:
            if new_episode:
                self.episode_of_env[i] = self._sample_episode()
            ep = self.episodes[int(self.episode_of_env[i])]
            scene = self._scene(int(self.episode_of_env[i]))
            data = self.sim.replace(int(i), scene)
            start = 0
            if self.config.random_start and ep.length > self.config.start_margin + 1:
                start = int(self.rng.integers(0, ep.length - self.config.start_margin))
                if self.config.first_frame_start > 0 and self.rng.random() < self.config.first_frame_start:
                    start = 0
            self.joint_targets[i] = np.clip(ep.frames["joint_pos"][start] + self._squeeze, self._lo, self._hi)
            self._set_reference_state(scene, data, ep.frames, start, self.joint_targets[i])
            self.frame[i] = start
            self.start_frame[i] = start
            self.steps[i] = 0
            a = np.zeros((2, HAND_ACTION_DIM))
            if self.config.joint_action == "absolute":
                a[:, 6:] = 2 * (ep.frames["joint_pos"][start] - self._lo) / (self._hi - self._lo) - 1
            self.smoothed[i] = a.reshape(-1)
            self.prev_action[i] = self.smoothed[i]
        self.metrics.reset(np.isin(np.arange(self.num_envs), ids))
        self.target_source.reset(self, np.asarray(ids))

    def _task_probs(self) -> np.ndarray:
        """(num_tasks,) probability that a new episode is of each task."""
        if self.config.task_sampling == "uniform":
            return np.bincount(self._task_of_episode, minlength=len(self.tasks)) / len(self.episodes)
        weight = 1.0 - self.task_success + self.config.failure_floor
        return weight / weight.sum()

    def task_sampling_probs(self) -> dict[str, float]:
        """Probability that a new episode is of each task (for logs)."""
        return dict(zip(self.tasks, self._task_probs().tolist()))

    def _sample_episode(self) -> int:
        if self.config.task_sampling == "uniform":
            return int(self.rng.integers(0, len(self.episodes)))
        task = self.rng.choice(len(self.tasks), p=self._task_probs())
        members = np.flatnonzero(self._task_of_episode == task)
        return int(members[self.rng.integers(0, len(members))])

    @staticmethod
    def _set_reference_state(
        scene: Scene, data: mujoco.MjData, frames: Mapping, t: int, finger_targets: np.ndarray
    ) -> None:
        """Reference frame ``t`` as the sim state: pose, grasps settled onto ``finger_targets`` (2, 22)
        rad (:func:`settle_grasp`), then the reference velocities."""
        n = scene.num_entities
        scene.set_configuration(
            data, wrist_pos=frames["wrist_pos"][t], wrist_quat=frames["wrist_quat"][t],
            joint_pos=frames["joint_pos"][t], entity_pos=frames["entity_pos"][t, :n],
            entity_quat=frames["entity_quat"][t, :n], forward=False,
        )  # fmt: skip
        settle_grasp(scene, data, finger_targets, scene.config.grasp_settle_steps)
        # start with the reference velocities (zero at frame 0 of a demo)
        for h in range(2):
            a = scene.wrist_dof_adr[h]
            data.qvel[a : a + 3] = frames["wrist_lin_vel"][t, h]
            rot = data.xmat[scene.wrist_body_ids[h]].reshape(3, 3)
            data.qvel[a + 3 : a + 6] = rot.T @ frames["wrist_ang_vel"][t, h]
            data.qvel[scene.joint_dof_adr[h]] = frames["joint_vel"][t, h]
        for e in range(n):
            a = scene.entity_dof_adr[e]
            data.qvel[a : a + 3] = frames["entity_lin_vel"][t, e]
            rot = data.xmat[scene.entity_body_ids[e]].reshape(3, 3)
            data.qvel[a + 3 : a + 6] = rot.T @ frames["entity_ang_vel"][t, e]
        data.ctrl[scene.actuator_ids.reshape(-1)] = np.asarray(finger_targets).reshape(-1)
        mujoco.mj_forward(scene.model, data)

    # ---- state --------------------------------------------------------------------------------
    def live_state(self) -> LiveState:
        reads = [
            {**s.read_pose(d, anchors=False), **s.read_velocities(d)} for s, d in zip(self.sim.scenes, self.sim.datas)
        ]
        return LiveState.from_frames({k: np.stack([r[k] for r in reads]) for k in LiveState.fields()})

    def _observe(self, live: LiveState | None = None) -> dict[str, np.ndarray]:
        live = live if live is not None else self.live_state()
        n = self.num_envs
        ref = self.target_source.reference(self, self.frame + self.config.lookahead)
        self._target_ref = ref
        bps = np.stack([s.hand_bps for s in self.sim.scenes])
        target = np.zeros((n, TARGET_DIM), np.float32) if ref is None else self.builder.build(ref, live, bps)
        proprio = np.zeros((n, 2, PROPRIO_DIM // 2))
        priv = np.zeros((n, 2, PRIVILEGED_DIM // 2))
        lengths = self._episode_lengths()
        for i, (s, d) in enumerate(zip(self.sim.scenes, self.sim.datas)):
            jp = d.qpos[s.joint_qpos_adr]
            jv = d.qvel[s.joint_dof_adr]
            tips = s.tip_entity_distances(d, max_dist=0.2)
            progress = self.frame[i] / max(lengths[i] - 1, 1)
            for h in range(2):
                slot = HAND_ENTITY_SLOT[h]
                proprio[i, h] = np.concatenate([
                    2 * (jp[h] - self._lo[h]) / (self._hi[h] - self._lo[h]) - 1, 0.1 * jv[h],
                    live.wrist_quat[i, h], live.wrist_lin_vel[i, h], 0.2 * live.wrist_ang_vel[i, h],
                    [live.wrist_pos[i, h, 2] - TABLE_TOP_Z],
                    self.prev_action[i].reshape(2, -1)[h],
                ])  # fmt: skip
                priv[i, h] = np.concatenate([
                    live.entity_pos[i, h] - live.wrist_pos[i, h], live.entity_quat[i, h],
                    live.entity_lin_vel[i, h], 0.2 * live.entity_ang_vel[i, h],
                    [s.entity_mass[slot] if slot < s.num_entities else 0.0], tips[h], [progress],
                ])  # fmt: skip
        obs = {"proprio": proprio.reshape(n, -1), "target": target, "privileged": priv.reshape(n, -1)}
        return {k: np.nan_to_num(v.astype(np.float32), nan=0.0, posinf=0.0, neginf=0.0) for k, v in obs.items()}

    # ---- step ---------------------------------------------------------------------------------
    def _controls(self, action: np.ndarray):
        """Smoothed action → finger position targets (N, 2, 22) and the wrist command: a wrench
        (N, 2, 6) in force mode or the impedance goal (pos (N, 2, 3), quat (N, 2, 4)) in pose mode."""
        cfg = self.config
        a = np.clip(np.nan_to_num(action, nan=0.0), -1.0, 1.0)
        self.smoothed = cfg.ema * a + (1 - cfg.ema) * self.smoothed
        self.prev_action = a
        per_hand = self.smoothed.reshape(self.num_envs, 2, HAND_ACTION_DIM)
        ref = self._target_ref if cfg.action_base == "target" else None
        if ref is not None:  # residual on the target's next joint angles, squeezed into the grasp
            self.joint_targets = np.clip(
                ref.joint_pos + self._squeeze + per_hand[..., 6:] * cfg.joint_residual_scale, self._lo, self._hi
            )
        elif cfg.joint_action == "absolute":
            self.joint_targets = self._lo + (per_hand[..., 6:] + 1) / 2 * (self._hi - self._lo)
        else:
            self.joint_targets = np.clip(
                self.joint_targets + per_hand[..., 6:] * cfg.joint_delta_scale, self._lo, self._hi
            )
        if cfg.wrist_action == "force":
            wrench = np.concatenate(
                [per_hand[..., :3] * cfg.wrist_force_scale, per_hand[..., 3:6] * cfg.wrist_torque_scale], -1
            )
            return self.joint_targets, wrench
        if ref is not None:
            base_pos, base_quat = ref.wrist_pos, ref.wrist_quat
        else:
            q = np.stack([np.stack([d.qpos[a : a + 7] for a in s.wrist_qpos_adr]) for s, d in self._envs()])
            base_pos, base_quat = q[..., :3], wxyz_to_xyzw(q[..., 3:])
        goal_pos = base_pos + per_hand[..., :3] * cfg.wrist_pos_scale
        goal_quat = quat_mul(axis_angle_to_quat(per_hand[..., 3:6] * cfg.wrist_rot_scale), base_quat)
        return self.joint_targets, (goal_pos, goal_quat)

    def _envs(self):
        return zip(self.sim.scenes, self.sim.datas)

    def step(self, action: np.ndarray):
        action = np.asarray(action, dtype=np.float64).reshape(self.num_envs, ACTION_DIM)
        fingers, wrist = self._controls(action)
        if self.config.wrist_action == "force":
            self.sim.step(fingers, wrist_wrench=wrist)
        else:
            self.sim.step(fingers, wrist_goal=wrist)
        self.frame += 1
        self.steps += 1
        n = self.num_envs
        unstable = np.array([is_unstable(d) for d in self.sim.datas])
        for i in np.flatnonzero(unstable):  # keep the numbers finite for the metrics below
            d = self.sim.datas[i]
            d.qpos[:] = np.nan_to_num(d.qpos)
            d.qvel[:] = 0.0
            sync_kinematics(self.sim.scenes[i].model, d)
        live = self.live_state()
        ref = self.demo_reference(self.frame)  # reward/metrics always against the demo
        errors = tracking_errors(ref, live, self.hands)
        finger_power = np.zeros((n, 2))
        wrist_power = np.zeros((n, 2))
        force_mode = self.config.wrist_action == "force"
        for i, (s, d) in enumerate(self._envs()):
            tau = d.actuator_force[s.actuator_ids]
            finger_power[i] = np.abs(tau * d.qvel[s.joint_dof_adr]).sum(-1)
            wrench = wrist[i] if force_mode else drive_wrench(s, d)
            wrist_power[i] = np.abs(wrench[:, :3] * live.wrist_lin_vel[i]).sum(-1) + np.abs(
                wrench[:, 3:] * live.wrist_ang_vel[i]
            ).sum(-1)
        terms = reward_terms(self.config.reward, ref, live, errors, finger_power, wrist_power)
        reward = sum(terms.values())
        failed = self.metrics.update(errors) | unstable
        lengths = self._episode_lengths()
        succeeded = ~failed & (self.frame >= lengths - 1 - 4)
        timed_out = ~failed & ~succeeded & (self.frame >= lengths - 1)
        reward = np.where(unstable, 0.0, reward)
        terminated = failed
        truncated = succeeded | timed_out
        done = terminated | truncated
        info = {
            "reward_terms": {k: float(v.mean()) for k, v in terms.items()},
            "failed": failed, "succeeded": succeeded, "timed_out": timed_out, "unstable": unstable,
        }  # fmt: skip
        obs = self._observe(live)
        if np.any(done):
            ids = np.flatnonzero(done)
            info["final_obs"] = {k: v.copy() for k, v in obs.items()}
            rows = self.metrics.rows(reached_step=self.frame - self.start_frame, ref_length=lengths - self.start_frame)
            for i in ids:
                ep = self.episodes[int(self.episode_of_env[i])]
                row = dict(rows[i], task=ep.task, episode=ep.index, env=int(i), unstable=bool(unstable[i]))
                row["success"] = bool(succeeded[i])
                self.completed.append(row)
                k = self._task_of_episode[int(self.episode_of_env[i])]
                self.task_success[k] += self.config.failure_ema * (float(succeeded[i]) - self.task_success[k])
            self._reset_envs(ids)
            fresh = self._observe()
            obs = {k: np.where(done[:, None], fresh[k], v) for k, v in obs.items()}
        return obs, reward.astype(np.float32), terminated, truncated, info

    # ---- exact save / restore (for resumable training) -----------------------------------------
    _STATE_SPEC = mujoco.mjtState.mjSTATE_INTEGRATION

    def get_state(self) -> dict:
        """Everything needed to continue bit-identically: RNG, episode bookkeeping, physics states."""
        physics = []
        for s, d in zip(self.sim.scenes, self.sim.datas):
            buf = np.empty(mujoco.mj_stateSize(s.model, self._STATE_SPEC))
            mujoco.mj_getState(s.model, d, buf, self._STATE_SPEC)
            physics.append(buf)
        m = self.metrics
        return {
            "rng": self.rng.bit_generator.state,
            "episode_of_env": self.episode_of_env.copy(), "frame": self.frame.copy(),
            "start_frame": self.start_frame.copy(), "steps": self.steps.copy(),
            "smoothed": self.smoothed.copy(), "prev_action": self.prev_action.copy(),
            "joint_targets": self.joint_targets.copy(), "task_success": self.task_success.copy(),
            "metrics": {"steps": m.steps.copy(), "failed_at": m.failed_at.copy(),
                        "sums": {k: v.copy() for k, v in m._sums.items()}},
            "physics": physics,
        }  # fmt: skip

    def set_state(self, state: dict) -> None:
        if len(state["physics"]) != self.num_envs:
            raise ValueError(f"env state holds {len(state['physics'])} envs, this env has {self.num_envs}")
        self.rng.bit_generator.state = state["rng"]
        for name in ("episode_of_env", "frame", "start_frame", "steps", "smoothed", "prev_action", "joint_targets"):
            setattr(self, name, np.array(state[name], copy=True))
        if "task_success" in state:  # absent from checkpoints written before failure-weighted sampling
            self.task_success = np.array(state["task_success"], copy=True)
        self.metrics.steps = np.array(state["metrics"]["steps"], copy=True)
        self.metrics.failed_at = np.array(state["metrics"]["failed_at"], copy=True)
        self.metrics._sums = {k: np.array(v, copy=True) for k, v in state["metrics"]["sums"].items()}
        for i, buf in enumerate(state["physics"]):
            scene = self._scene(int(self.episode_of_env[i]))
            data = self.sim.replace(i, scene)
            mujoco.mj_setState(scene.model, data, np.asarray(buf), self._STATE_SPEC)
            mujoco.mj_forward(scene.model, data)
        self._target_ref = self.target_source.reference(self, self.frame + self.config.lookahead)

    def close(self) -> None:
        self.sim.close()
