"""Configuration of the tracking env: episodes, action parametrisation, failure rule, reward, scene."""

from __future__ import annotations

from dataclasses import dataclass, field, replace

import numpy as np

from dexfuture.sim.physics import GRASP_SQUEEZE
from dexfuture.sim.reward import RewardConfig
from dexfuture.sim.scene import SceneConfig

#: fields whose default is what the env did before they existed: absent from an older saved config, nothing
#: changes (loading one says nothing about them)
SAME_AS_BEFORE_DEFAULTS = ("judge_timing", "align_max_advance", "align_time_slack", "align_jump_m", "pace",
                           "train_contact_margin_m", "backend", "one_structure_per_task", "warp_device",
                           "contact_kept", "task_event")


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
    # m: the missing-contact rule's margin in training episodes (thresholds "train"; None = the suite's 10 mm):
    # a curriculum for a low level whose targets put fingertips only roughly where the demo has them
    train_contact_margin_m: float | None = None
    # which reference frame the state is judged against (errors, failure rule, reward, completion):
    # "clock" = the frame of the reference's own timing (frame 0 + steps taken; the episode ends with the
    # reference); "aligned" = a progress pointer that advances each step by 0 … align_max_advance frames to
    # the reference frame nearest the live state, so an executor that does the demo's motion at its own pace
    # is judged on the motion, not on the demo's random phase durations (the episode then has up to
    # (1 + align_time_slack) × the reference's frames to reach its end)
    judge_timing: str = "clock"
    align_max_advance: int = 30
    align_time_slack: float = 0.5
    align_jump_m: float = 1e-4  # m of alignment cost per frame an advance differs from 1 (rate 1 wins ties)
    num_threads: int = 0  # 0 = all cores
    # physics engine: "c" = MuJoCo C, one model per episode, stepped by a thread pool; "mjwarp" = MuJoCo Warp,
    # the envs of a task as worlds of one batched model (its per-world fields the episode's sizes, placements,
    # masses and inertias: dexfuture.sim.mjwarp); needs the optional mujoco-warp package
    backend: str = "c"
    # build every episode of a task on the task's one model structure (dexfuture.sim.structure: pad geoms where a
    # task draws a count of parts); the mjwarp backend always does, the C backend can to run the same models
    one_structure_per_task: bool = False
    warp_device: str = ""  # the mjwarp backend's Warp device ("" = "cuda" where present, else "cpu")
    seed: int = 0
    reward: RewardConfig = field(default_factory=RewardConfig)
    scene: SceneConfig = field(default_factory=SceneConfig)

    def __post_init__(self) -> None:
        choices = {"action_base": ("target", "current"), "wrist_action": ("pose", "force"), "backend": ("c", "mjwarp"),
                   "task_sampling": ("uniform", "failure"),
                   "joint_action": ("delta", "absolute"), "judge_timing": ("clock", "aligned")}  # fmt: skip
        for name, allowed in choices.items():
            if getattr(self, name) not in allowed:
                raise ValueError(f"EnvConfig.{name} must be one of {allowed}, got {getattr(self, name)!r}")
        if not 0.0 <= self.first_frame_start <= 1.0:
            raise ValueError(f"EnvConfig.first_frame_start must be in [0, 1], got {self.first_frame_start}")
        if self.failure_floor <= 0.0 or not 0.0 < self.failure_ema <= 1.0:
            raise ValueError(f"EnvConfig.failure_floor must be > 0 and failure_ema in (0, 1], "
                             f"got {self.failure_floor}, {self.failure_ema}")  # fmt: skip

        if self.train_contact_margin_m is not None and self.train_contact_margin_m < 0.0:
            raise ValueError(f"EnvConfig.train_contact_margin_m must be ≥ 0 m, got {self.train_contact_margin_m}")
        if self.align_max_advance < 1 or self.align_time_slack < 0.0 or self.align_jump_m < 0.0:
            raise ValueError(f"EnvConfig: align_max_advance must be ≥ 1, align_time_slack and align_jump_m ≥ 0, "
                             f"got {self.align_max_advance}, {self.align_time_slack}, {self.align_jump_m}")  # fmt: skip

    def step_limit(self, reference_frames):
        """Steps an episode may take to track ``reference_frames`` frames of reference (array or int)."""
        if self.judge_timing == "clock":
            return np.asarray(reference_frames)
        return np.ceil(np.asarray(reference_frames) * (1.0 + self.align_time_slack)).astype(np.int64)

    @property
    def uses_task_structure(self) -> bool:
        """Every episode of a task is built on the task's one structure (pad geoms where it draws a count)."""
        return self.one_structure_per_task or self.backend == "mjwarp"

    @property
    def scene_config(self) -> SceneConfig:
        """The scene config of every env: the wrist drive follows the wrist action."""
        return replace(self.scene, wrist_drive="impedance" if self.wrist_action == "pose" else "wrench")


