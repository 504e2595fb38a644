"""The batched target-tracking env: N MuJoCo scenes replaying reference episodes, one target source.

It implements :class:`dexfuture.spec.vec_env.VecEnv` (read its contract there) and composes small parts:
:class:`~.episodes.EpisodeSampler` (which episode, which start frame), :class:`~.episodes.ReferenceBank`
(the demos' references for the whole batch), :class:`~dexfuture.sim.physics.BatchedSim` (threaded
physics), :class:`~dexfuture.sim.state.StateBuffers` (batched state reads),
:class:`~.actions.ActionDecoder` and :class:`~.observations.ObservationBuilder`. Per control step the
target source gets a :class:`~dexfuture.target_source.TargetView`, never the env.

- Observations: ``proprio (N, 2·83)``, ``target (N, 900)``, ``privileged (N, 2·20)`` (named fields in
  :mod:`dexfuture.spec.layout`).
- Reward: the named terms of :mod:`dexfuture.sim.reward` against the *demo's* reference frame reached,
  whatever the target source; every term's mean is in ``info["reward_terms"]``. Its ``task_event`` term
  asks the completion judge for its per-step criterion (:class:`~dexfuture.completion.StepCompletion`).
- Judged frame (``EnvConfig.judge_timing``): ``clock`` — the state after t steps is judged (errors,
  failure rule, reward, completion) against reference frame start + t; ``aligned`` — against the frame a
  progress pointer reached (:meth:`TrackingEnv._align`: the nearest in hand links and entity positions
  within the next ``align_max_advance`` frames), with the clock's judge kept beside it: an episode
  survives if either judge survives it to the end of the reference and fails when both failed it; its
  row says which (``judged``). The clock (``frame``) is what the target sources read, in both modes.
- ``terminated`` = failure (:mod:`dexfuture.metrics` rule, the missing-contact rule included) or
  instability; ``truncated`` = survival (the end of the reference minus ``SUCCESS_MARGIN_STEPS``) or
  time-out. No NaN leaves the env: an unstable episode (NaN, exploding velocities) is ended with zero
  reward and reset.
- Finished episodes (``info["episodes"]``) carry ``survived``, ``completed`` and ``success`` = both: the
  env records the simulated tool and object poses of every step and hands them, with the reference
  frames they stand for, to the injected :class:`~dexfuture.completion.CompletionJudge` (without one,
  ``completed`` is None and success = survival).
"""

from __future__ import annotations

from collections import OrderedDict
from collections.abc import Callable, Mapping, Sequence
from dataclasses import replace

import mujoco
import numpy as np

from dexfuture.completion import CompletionJudge, StepCompletion
from dexfuture.metrics import SUCCESS_MARGIN_STEPS, EpisodeMetrics, FailureThresholds, tracking_errors
from dexfuture.sim.env.actions import ActionDecoder
from dexfuture.sim.env.config import EnvConfig
from dexfuture.sim.env.episodes import EpisodeData, EpisodeSampler, ReferenceBank
from dexfuture.sim.env.observations import ObservationBuilder
from dexfuture.sim.physics import BatchedSim, settle_reference_frame, sync_kinematics
from dexfuture.sim.reward import reward_terms
from dexfuture.sim.scene import Scene
from dexfuture.sim.state import StateBuffers
from dexfuture.sim.structure import Pads, pad_plan
from dexfuture.spec.layout import ACTION_DIM, OBS_DIMS
from dexfuture.target_source import TargetSource, TargetView
from dexfuture.targets import LiveState, Reference, TargetBuilder


class TrackingEnv:
    """``TrackingEnv(episodes, config, target_source, completion)``; see the module docstring for the contract."""

    obs_dims: Mapping[str, int] = OBS_DIMS
    action_dim: int = ACTION_DIM

    def __init__(
        self,
        episodes: Sequence[EpisodeData],
        config: EnvConfig,
        target_source: TargetSource,
        completion: CompletionJudge | None = None,
    ):
        if not episodes:
            raise ValueError("TrackingEnv needs at least one episode")
        if not isinstance(target_source, TargetSource):
            raise TypeError(f"target_source must implement dexfuture.target_source.TargetSource, got {target_source!r}")
        if completion is not None and not isinstance(completion, CompletionJudge):
            raise TypeError(f"completion must implement dexfuture.completion.CompletionJudge, got {completion!r}")
        self.config = config
        self.completion = completion
        self.episodes = list(episodes)
        self.target_source = target_source
        self.needs = target_source.needs
        self.num_envs = n = config.num_envs
        self.rng = np.random.default_rng(config.seed)
        self.sampler = EpisodeSampler(self.episodes, config, self.rng)
        self.bank = ReferenceBank(self.episodes)
        self._scene_cache: dict[int, Scene] = {}
        self._pads = task_pads(self.episodes, config) if config.uses_task_structure else {}
        self.episode_of_env = self.rng.integers(0, len(self.episodes), size=n)
        first = [self._scene(int(e)) for e in self.episode_of_env]
        self.sim = make_sim(first, config)
        self.state = StateBuffers(first)
        self.hands = first[0].hands
        self.builder = TargetBuilder(*self.hands)
        self.actions = ActionDecoder(n, config, self.hands)
        self.observations = ObservationBuilder(self.builder, self.actions.lo, self.actions.hi)
        self.thresholds = FailureThresholds.test() if config.thresholds == "test" else FailureThresholds.train()
        if config.thresholds == "train" and config.train_contact_margin_m is not None:
            self.thresholds = replace(self.thresholds, contact_lost_m=config.train_contact_margin_m)
        self.metrics = EpisodeMetrics(n, self.thresholds)
        # aligned judging keeps the clock's judge beside the aligned one: either may pass an episode, so an
        # executor on the demo's clock is judged exactly as with clock judging, and a paced one by its motion
        self._clock_metrics = EpisodeMetrics(n, self.thresholds) if config.judge_timing == "aligned" else None
        self.frame = np.zeros(n, np.int64)  # the clock: start frame + steps taken (what the target sources read)
        self.judged_frame = np.zeros(n, np.int64)  # reference frame the state is judged against (config.judge_timing)
        self.start_frame = np.zeros(n, np.int64)
        self.steps = np.zeros(n, np.int64)
        self._bps = np.stack([s.hand_bps for s in first])  # (N, 2, 128) BPS of each hand's entity
        self._episode_start = np.ones(n, bool)  # the env began an episode since the last view
        self._target_ref: Reference | None = None  # the source's reference the last observation holds
        self._history: LiveState | None = None  # (N, K + 1) live states, oldest first (when the source asks)
        self._rgb: np.ndarray | None = None  # (N, K + 1, H, W, 3) egocentric frames (when the source asks)
        self._scene_frames: dict[str, np.ndarray] | None = None  # {field: (N, K + 1, ...)} (when the source asks)
        self._step_count = 0  # control steps taken; the histories get one entry per step
        self._viewed_step = -1
        self._renderers: OrderedDict[int, object] = OrderedDict()
        # called with the env right after each step's physics (``frame`` already advanced), before rewards,
        # metrics and resets: a reader of ``sim.datas`` there sees the last step of an ending episode too
        self.after_physics: Callable[[TrackingEnv], None] | None = None
        self.tasks = self.sampler.tasks
        t_max = int(config.step_limit(int(self.bank.lengths.max())))  # per step of the running episodes: the
        self._entity_pos_track = np.zeros((n, t_max, 2, 3))  # simulated tool/object poses and the frame judged
        self._entity_quat_track = np.zeros((n, t_max, 2, 4))
        self._judged_track = np.zeros((n, t_max), np.int64)

    # ---- episodes and scenes ------------------------------------------------------------------
    def _scene(self, episode: int) -> Scene:
        if episode not in self._scene_cache:
            self._scene_cache[episode] = Scene(self.episodes[episode].entities, self.config.scene_config,
                                               self._pads.get(episode))  # fmt: skip
        return self._scene_cache[episode]

    def set_train_contact_margin(self, margin_m: float) -> None:
        """Move the missing-contact rule's margin (m) of a training env, from the next step on (a curriculum;
        :mod:`dexfuture.train.ppo.schedule`). Test thresholds are the suite's and refuse to move."""
        if self.config.thresholds != "train":
            raise ValueError("set_train_contact_margin: this env judges with the test thresholds, which are fixed")
        if not margin_m >= 0.0:
            raise ValueError(f"set_train_contact_margin: margin must be ≥ 0 m, got {margin_m}")
        self.thresholds = replace(self.thresholds, contact_lost_m=float(margin_m))
        for judge in (self.metrics, self._clock_metrics):
            if judge is not None:
                judge.thresholds = self.thresholds

    def episode_lengths(self) -> np.ndarray:
        """``(N,)`` frames of each env's reference episode."""
        return self.bank.lengths[self.episode_of_env]

    def demo_reference(self, frame: np.ndarray) -> Reference:
        """The demos' reference of every env at per-env frame indices ``(N,)`` (clamped to each episode)."""
        return self.bank.gather(self.episode_of_env, frame)

    def task_sampling_probs(self) -> dict[str, float]:
        """Probability that a new episode is of each task (for logs)."""
        return dict(zip(self.tasks, self.sampler.task_probs().tolist()))

    def _log(self) -> dict[str, float]:
        """Figures for the learner's logs: the task probabilities when sampling is not uniform."""
        if self.config.task_sampling == "uniform":
            return {}
        return {f"task_prob/{k}": v for k, v in self.task_sampling_probs().items()}

    def live_state(self) -> LiveState:
        """The live state of every env (batch ``(N,)``)."""
        return self.state.live_state()

    @property
    def task_success(self) -> np.ndarray:
        return self.sampler.task_success

    # ---- reset --------------------------------------------------------------------------------
    def reset(self, episodes: Sequence[int] | None = None) -> dict[str, np.ndarray]:
        """Start every env; ``episodes (N,)`` picks each env's episode (default: those drawn at construction)."""
        if episodes is not None:
            episodes = np.asarray(episodes, dtype=np.int64)
            if episodes.shape != (self.num_envs,) or episodes.min() < 0 or episodes.max() >= len(self.episodes):
                raise ValueError(f"reset: episodes must be {self.num_envs} indices into {len(self.episodes)} episodes")
            self.episode_of_env = episodes.copy()
        self._reset_envs(np.arange(self.num_envs), new_episode=False)
        return self._observe(self.state.live_state())

    def _reset_envs(self, ids: np.ndarray, new_episode: bool = True) -> None:
        starts = {}
        for i in ids:  # the draws, in env order (one RNG), and the bookkeeping
            if new_episode:
                self.episode_of_env[i] = self.sampler.episode()
            e = int(self.episode_of_env[i])
            scene = self._scene(e)
            self.sim.replace(int(i), scene)
            self.state.set_scene(int(i), scene)
            self._bps[i] = scene.hand_bps
            starts[int(i)] = start = self.sampler.start_frame(e)
            self.actions.reset(int(i), self.episodes[e].frames["joint_pos"][start])
            self.frame[i] = start
            self.judged_frame[i] = start
            self.start_frame[i] = start
            self.steps[i] = 0

        def settle(i: int) -> None:  # the physics of a reset, one env each, on the physics threads
            ep, data = self.episodes[int(self.episode_of_env[i])], self.sim.datas[i]
            self._set_reference_state(self.sim.scenes[i], data, ep.frames, starts[i], self.actions.joint_targets[i])
            self.state.capture(i, data)

        self.sim.map(settle, ids)
        self.sim.push(ids)
        restarted = np.isin(np.arange(self.num_envs), ids)
        self.metrics.reset(restarted)
        if self._clock_metrics is not None:
            self._clock_metrics.reset(restarted)
        self._episode_start[ids] = True

    @staticmethod
    def _set_reference_state(
        scene: Scene, data: mujoco.MjData, frames: Mapping, t: int, finger_targets: np.ndarray
    ) -> None:
        """Reference frame ``t`` as the sim state: pose, grasps settled onto ``finger_targets`` (2, 22)
        rad (:func:`settle_reference_frame`), then the reference velocities."""
        n = scene.num_entities
        settle_reference_frame(scene, data, frames, t, finger_targets)
        for h in range(2):  # start with the reference velocities (zero at frame 0 of a demo)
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

    # ---- the target source's view -------------------------------------------------------------
    def _view(self, live: LiveState) -> TargetView:
        needs, fresh = self.needs, self._episode_start.copy()
        # one history entry per control step: a second view within a step (after resets) replaces the newest
        advance = self._viewed_step != self._step_count
        self._viewed_step = self._step_count
        target_frame = self.frame + self.config.lookahead
        view = dict(
            frame=self.frame.copy(), target_frame=target_frame, episode_length=self.episode_lengths(), live=live,
            entity_bps=self._bps.copy(), task=tuple(self.episodes[int(e)].task for e in self.episode_of_env),
            episode_start=fresh,
        )  # fmt: skip
        if needs.demo_reference:
            episode_of_env = self.episode_of_env.copy()
            view["demo_reference"] = lambda frames: self.bank.gather(episode_of_env, frames)
            view["judged_frame"] = self.judged_frame.copy()
        if needs.demo_episode:
            view["demo_episode"] = np.array([self.episodes[int(e)].index for e in self.episode_of_env], np.int64)
        if needs.state_history:
            hist = _push_fields(None if self._history is None else self._history.to_dict(), live.to_dict(),
                                needs.state_history, fresh, advance)  # fmt: skip
            view["state_history"] = self._history = LiveState(**hist)
        scenes, datas = self.sim.scenes, self.sim.datas
        if needs.rgb:  # the intrinsics of the frames rendered, not of the scene's camera
            size = needs.rgb_size
            view["extrinsics"] = np.stack([s.extrinsics for s in scenes])
            cams = [replace(s.config.camera, width=size, height=size) for s in scenes]
            view["intrinsics"] = np.stack([c.intrinsics for c in cams])
        if needs.scene_history is not None:  # uv in px of the frames the view carries
            ks = view.get("intrinsics", [None] * self.num_envs)
            frames = [scenes[i].scene_frame(datas[i], ks[i]) for i in range(self.num_envs)]
            now = {k: np.stack([f[k] for f in frames]) for k in frames[0]}
            view["scene_frames"] = self._scene_frames = _push_fields(self._scene_frames, now, needs.scene_history,
                                                                     fresh, advance)  # fmt: skip
            ents = [s.scene_entities() for s in scenes]
            view["scene_entities"] = {k: np.stack([e[k] for e in ents]) for k in ents[0]}
        if needs.rgb:
            frames = np.stack([self._render(i) for i in range(self.num_envs)])
            view["rgb"] = self._rgb = _push_fields(None if self._rgb is None else {"rgb": self._rgb}, {"rgb": frames},
                                                   needs.rgb_history, fresh, advance)["rgb"]  # fmt: skip
        self._episode_start[:] = False
        return TargetView(**view)

    def _render(self, i: int) -> np.ndarray:
        from dexfuture.sim.render import EgoRenderer  # OpenGL only when a source asks for pixels

        model = self.sim.scenes[i].model
        key = id(model)
        if key not in self._renderers:
            size = self.needs.rgb_size
            self._renderers[key] = EgoRenderer(model, height=size, width=size)
            while len(self._renderers) > 2 * self.num_envs:  # keep the GL contexts of recent scenes only
                self._renderers.popitem(last=False)[1].close()
        self._renderers.move_to_end(key)
        return self._renderers[key].render(self.sim.datas[i])

    def _observe(self, live: LiveState, tip_dist: np.ndarray | None = None) -> dict[str, np.ndarray]:
        view = self._view(live)
        if view.episode_start.any():
            self.target_source.reset(np.flatnonzero(view.episode_start), view)
        ref = self.target_source.reference(view)
        self._target_ref = ref
        progress = np.minimum(self.frame / np.maximum(view.episode_length - 1, 1), 1.0)  # (the clock may run past)
        return self.observations.build(
            live=live, joint_pos=self.state.joint_pos(), joint_vel=self.state.joint_vel(),
            prev_action=self.actions.prev_action, entity_mass=self.state.entity_mass(),
            tip_entity_dist=self.state.tip_entity_distances() if tip_dist is None else tip_dist, progress=progress,
            reference=ref, entity_bps=self._bps,
        )  # fmt: skip

    # ---- step ---------------------------------------------------------------------------------
    def step(self, action: np.ndarray):
        n = self.num_envs
        action = np.asarray(action, dtype=np.float64).reshape(n, ACTION_DIM)
        fingers, wrist = self.actions.decode(action, self._target_ref, self.state.wrist_qpos())
        force_mode = self.config.wrist_action == "force"
        if force_mode:
            self.sim.step(fingers, wrist_wrench=wrist, after=self.state.capture)
        else:
            self.sim.step(fingers, wrist_goal=wrist, after=self.state.capture)
        self.frame += 1
        self.steps += 1
        self._step_count += 1
        unstable = self.state.unstable()
        for i in np.flatnonzero(unstable):  # keep the numbers finite for the metrics below
            d = self.sim.datas[i]
            d.qpos[:] = np.nan_to_num(d.qpos)
            d.qvel[:] = 0.0
            sync_kinematics(self.sim.scenes[i].model, d)
            self.state.capture(int(i), d)
        self.sim.push(np.flatnonzero(unstable))
        if self.after_physics is not None:  # before any episode ends: its last state is still in the physics
            self.after_physics(self)
        live = self.state.live_state()
        lengths = self.episode_lengths()
        judged_before = self.judged_frame
        self.judged_frame = self._align(live, lengths) if self.config.judge_timing == "aligned" else self.frame.copy()
        rows_n = np.arange(n)
        self._entity_pos_track[rows_n, self.steps - 1] = live.entity_pos
        self._entity_quat_track[rows_n, self.steps - 1] = live.entity_quat
        self._judged_track[rows_n, self.steps - 1] = self.judged_frame
        ref = self.demo_reference(self.judged_frame)  # reward and metrics always against the demo
        errors = tracking_errors(ref, live, self.hands)
        tip_dist = self.state.tip_entity_distances()
        wrench = wrist if force_mode else self.state.drive_wrench()
        wrist_power = np.abs(wrench[..., :3] * live.wrist_lin_vel).sum(-1) + np.abs(
            wrench[..., 3:] * live.wrist_ang_vel
        ).sum(-1)
        terms = reward_terms(self.config.reward, ref, live, errors, self.state.finger_power(), wrist_power,
                             self.actions.prev_action, judged_advance=self.judged_frame - judged_before,
                             tip_entity_dist=(ref.tip_entity_dist, tip_dist),
                             task_event=self._task_event(live))  # fmt: skip
        reward = sum(terms.values())
        failed = self.metrics.update(errors, tip_dist=(ref.tip_entity_dist, tip_dist)) | unstable
        # the success rule of the metrics: the end of the reference minus the margin reached without failing
        reached = self.judged_frame - self.start_frame
        to_reach = lengths - self.start_frame - 1 - SUCCESS_MARGIN_STEPS
        succeeded = ~failed & (reached >= to_reach)
        by_clock = np.zeros(n, bool)  # aligned judging: the episode passed by the clock's judge
        if self._clock_metrics is not None:
            clock_ref = self.demo_reference(self.frame)
            self._clock_metrics.update(tracking_errors(clock_ref, live, self.hands),
                                       tip_dist=(clock_ref.tip_entity_dist, tip_dist))  # fmt: skip
            by_clock = ~unstable & ~self._clock_metrics.done & (self.frame - self.start_frame >= to_reach)
            failed = unstable | (self.metrics.done & self._clock_metrics.done)  # both judges failed it
            succeeded = ~failed & (by_clock | (~self.metrics.done & (reached >= to_reach)))
        timed_out = ~failed & ~succeeded & (self.steps >= self.config.step_limit(lengths - 1 - self.start_frame))
        reward = np.where(unstable, 0.0, reward)
        terminated = failed
        truncated = succeeded | timed_out
        done = terminated | truncated
        info = {
            "reward_terms": dict(zip(terms, np.stack(list(terms.values())).mean(1).tolist())),
            "failed": failed, "succeeded": succeeded, "timed_out": timed_out, "unstable": unstable,
            "episodes": [],
        }  # fmt: skip
        obs = self._observe(live, tip_dist)
        if np.any(done):
            ids = np.flatnonzero(done)
            info["final_obs"] = {k: v.copy() for k, v in obs.items()}
            verdicts = ({int(i): self._judge(int(i), by_clock[i]) for i in ids} if self.completion is not None
                        else {})  # fmt: skip
            completed = np.array([verdicts[i].completed if i in verdicts else True for i in range(n)])
            rows = self.metrics.rows(
                reached_step=reached, ref_length=lengths - self.start_frame, completed=completed
            )
            if self._clock_metrics is not None:
                clock_rows = self._clock_metrics.rows(reached_step=self.frame - self.start_frame,
                                                      ref_length=lengths - self.start_frame, completed=completed)
                rows = [dict(c if by_clock[i] else r, judged="clock" if by_clock[i] else "aligned")
                        for i, (r, c) in enumerate(zip(rows, clock_rows))]  # fmt: skip
            for i in ids:
                e = int(self.episode_of_env[i])
                ep = self.episodes[e]
                row = dict(rows[i], task=ep.task, episode=ep.index, env=int(i), unstable=bool(unstable[i]))
                row["survived"] = bool(row["survived"] and not unstable[i])
                if verdicts:
                    row["completion_share"] = verdicts[int(i)].share
                else:
                    row["completed"] = None
                row["success"] = bool(row["survived"] and row["completed"] is not False)
                info["episodes"].append(row)
                self.sampler.record(e, row["success"])
            self._reset_envs(ids)
            fresh = self._observe(self.state.live_state())
            obs = {k: np.where(done[:, None], fresh[k], v) for k, v in obs.items()}
        info["log"] = self._log()  # after the finished episodes moved the running success rates
        return obs, reward.astype(np.float32), terminated, truncated, info

    def _task_event(self, live: LiveState) -> np.ndarray | None:
        """``(N,)`` bool for the ``task_event`` reward term (None when it is off): the judge's per-step
        criterion at the judged demo frame."""
        if not self.config.reward.task_event:
            return None
        if not isinstance(self.completion, StepCompletion):
            raise ValueError("RewardConfig.task_event needs a completion judge with a per-step criterion "
                             "(dexfuture.completion.StepCompletion, e.g. dexfuture.data.completion.TaskCompletion)")
        episodes = [self.episodes[int(e)] for e in self.episode_of_env]
        return self.completion.task_event_now(episodes, self.judged_frame, live.entity_pos, live.entity_quat)

    def _judge(self, i: int, by_clock: bool = False):
        """The completion verdict on env ``i``'s episode, from the poses of its tracked steps and the reference
        frames they were judged against (the clock's with ``by_clock``)."""
        k = int(self.steps[i])
        ep = self.episodes[int(self.episode_of_env[i])]
        frames = self.start_frame[i] + 1 + np.arange(k) if by_clock else self._judged_track[i, :k]
        return self.completion.judge(ep, frames, self._entity_pos_track[i, :k], self._entity_quat_track[i, :k])

    def _align(self, live: LiveState, lengths: np.ndarray) -> np.ndarray:
        """``judge_timing="aligned"``: advance each env's judged frame by 0 … ``align_max_advance`` to the
        reference frame whose hand links and entities are nearest the live state (mean position errors, m,
        plus ``align_jump_m`` per frame the advance differs from 1: the reference's own pace wins ties, in
        still stretches too). A window, not one step: an executor whose strokes fall short of the demo's
        turns back before the reference does, and the frames that match it then lie a stroke's half ahead."""
        c, n = self.config, self.num_envs
        advance = np.arange(c.align_max_advance + 1)
        frames = np.minimum(self.judged_frame[:, None] + advance, lengths[:, None] - 1)  # (N, W)
        rows = self.bank.offsets[self.episode_of_env][:, None] + frames
        link = np.linalg.norm(self.bank.fields["link_pos"][rows] - live.link_pos[:, None], axis=-1).mean((-2, -1))
        entity = np.linalg.norm(self.bank.fields["entity_pos"][rows] - live.entity_pos[:, None], axis=-1).mean(-1)
        cost = link + entity + c.align_jump_m * np.abs(advance - 1)
        return frames[np.arange(n), np.argmin(cost, axis=1)]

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
        state = {
            "rng": self.rng.bit_generator.state,
            "episode_of_env": self.episode_of_env.copy(), "frame": self.frame.copy(),
            "judged_frame": self.judged_frame.copy(),
            "start_frame": self.start_frame.copy(), "steps": self.steps.copy(),
            **self.actions.get_state(), "task_success": self.sampler.task_success.copy(),
            "metrics": m.get_state(), "physics": physics,
            **({"clock_metrics": self._clock_metrics.get_state()} if self._clock_metrics is not None else {}),
            "entity_track": [(self._entity_pos_track[i, :k].copy(), self._entity_quat_track[i, :k].copy())
                             for i, k in enumerate(self.steps.tolist())],
            "judged_track": [self._judged_track[i, :k].copy() for i, k in enumerate(self.steps.tolist())],
        }  # fmt: skip
        if self._history is not None:
            state["state_history"] = self._history.to_dict()
        if self._rgb is not None:
            state["rgb_history"] = self._rgb.copy()
        if self._scene_frames is not None:
            state["scene_history"] = {k: v.copy() for k, v in self._scene_frames.items()}
        if hasattr(self.target_source, "get_state"):  # a source with a memory (e.g. stored predictions)
            state["target_source"] = self.target_source.get_state()
        return state

    def set_state(self, state: dict) -> None:
        if len(state["physics"]) != self.num_envs:
            raise ValueError(f"env state holds {len(state['physics'])} envs, this env has {self.num_envs}")
        self.rng.bit_generator.state = state["rng"]
        for name in ("episode_of_env", "frame", "start_frame", "steps"):
            setattr(self, name, np.array(state[name], copy=True))
        self.judged_frame = np.array(state.get("judged_frame", self.frame), copy=True)  # (absent: clock judging)
        self.actions.set_state(state)
        if "task_success" in state:  # absent from checkpoints written before failure-weighted sampling
            self.sampler.task_success[:] = state["task_success"]
        self.metrics.set_state(state["metrics"])
        if self._clock_metrics is not None:
            self._clock_metrics.set_state(state.get("clock_metrics", state["metrics"]))
        self._entity_pos_track[:] = 0.0
        self._entity_quat_track[:] = 0.0
        for i, (pos, quat) in enumerate(state.get("entity_track", ())):  # absent before completion criteria
            self._entity_pos_track[i, : len(pos)] = pos
            self._entity_quat_track[i, : len(quat)] = quat
        self._judged_track[:] = 0
        for i, k in enumerate(self.steps.tolist()):
            self._judged_track[i, :k] = (state["judged_track"][i] if "judged_track" in state
                                         else self.start_frame[i] + 1 + np.arange(k))  # fmt: skip
        for i, buf in enumerate(state["physics"]):
            scene = self._scene(int(self.episode_of_env[i]))
            data = self.sim.replace(i, scene)
            mujoco.mj_setState(scene.model, data, np.asarray(buf), self._STATE_SPEC)
            mujoco.mj_forward(scene.model, data)
            self.state.set_scene(i, scene)
            self._bps[i] = scene.hand_bps
            self.state.capture(i, data)
        self.sim.push()
        self._history = LiveState.from_dict(state["state_history"]) if "state_history" in state else None
        self._rgb = np.array(state["rgb_history"]) if "rgb_history" in state else None
        self._scene_frames = ({k: np.array(v) for k, v in state["scene_history"].items()}
                              if "scene_history" in state else None)  # fmt: skip
        self._episode_start[:] = False
        self._viewed_step = self._step_count  # the view below re-reads the restored step; it adds no entry
        if "target_source" in state:
            self.target_source.set_state(state["target_source"])
        # the reference the restored observation was built with (the source's own state is its business)
        self._target_ref = self.target_source.reference(self._view(self.state.live_state()))

    def close(self) -> None:
        for r in self._renderers.values():
            r.close()
        self._renderers.clear()
        self.sim.close()


def make_sim(scenes: Sequence[Scene], config: EnvConfig):
    """The physics of the env's batch: :class:`~dexfuture.sim.physics.BatchedSim` (MuJoCo C) or, with
    ``config.backend == "mjwarp"``, :class:`~dexfuture.sim.mjwarp.WarpBatchedSim` (MuJoCo Warp)."""
    if config.backend == "mjwarp":
        from dexfuture.sim.mjwarp import WarpBatchedSim  # the optional package only when asked for

        return WarpBatchedSim(scenes, device=config.warp_device, num_threads=config.num_threads or None)
    return BatchedSim(scenes, num_threads=config.num_threads or None)


def task_pads(episodes: Sequence[EpisodeData], config: EnvConfig) -> dict[int, Pads]:
    """``{episode index in episodes: pads}`` that put every episode of a task on the task's one structure
    (:func:`dexfuture.sim.structure.pad_plan` over the task's episodes given to the env)."""
    by_task: dict[str, list[int]] = {}
    for k, ep in enumerate(episodes):
        by_task.setdefault(ep.task, []).append(k)
    out: dict[int, Pads] = {}
    for task, ks in by_task.items():
        try:
            plans = pad_plan([episodes[k].entities for k in ks], config.scene.entity_slots)
        except ValueError as e:
            raise ValueError(f"task {task}: {e}") from None
        out.update(zip(ks, plans))
    return out


def _push_fields(
    history: dict[str, np.ndarray] | None, now: dict[str, np.ndarray], k: int, fresh: np.ndarray, advance: bool
) -> dict[str, np.ndarray]:
    """Per field: append ``now (N, ...)`` to ``history (N, k + 1, ...)``, oldest dropped (``advance``), or replace
    the newest entry (a second view within one control step); envs in ``fresh`` get ``now`` k + 1 times."""
    out = {}
    for name, cur in now.items():
        cur = np.asarray(cur)
        if history is None:
            out[name] = np.repeat(cur[:, None], k + 1, axis=1)
            continue
        arr = np.concatenate([history[name][:, 1:], cur[:, None]], axis=1) if advance else history[name].copy()
        arr[:, -1] = cur
        arr[fresh] = cur[fresh][:, None]
        out[name] = arr
    return out
