"""Tracking floor: replay a demo's reference in physics with a plain PD controller.

The sim starts in the demo's frame 0 (tool and object resting in their hands' grasps); at every
control step the finger actuators get the next reference joint angles (flexion joints squeezed by
``grasp_squeeze`` rad, since a grasp recorded at contact presses with zero force) and the wrists track
the next reference wrist pose with the scene's wrist drive (the impedance weld by default, else a PD
wrench). No learning: how far this gets (SR, E_t, E_j, E_ft with the test-mode failure rule) is the
floor a learned policy must beat.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping
from dataclasses import dataclass
from types import SimpleNamespace

import mujoco
import numpy as np

from dexfuture.completion import CompletionJudge
from dexfuture.data.completion import TaskCompletion
from dexfuture.metrics import EpisodeMetrics, FailureThresholds, tracking_errors
from dexfuture.sim.entities import EntitySpec
from dexfuture.sim.physics import (
    GRASP_SQUEEZE,
    WristPDGains,
    apply_controls,
    control_step,
    is_unstable,
    settle_reference_frame,
    squeezed_fingers,
    sync_kinematics,
    wrist_pd_wrench,
)  # fmt: skip
from dexfuture.sim.scene import Scene, SceneConfig
from dexfuture.targets import LiveState, Reference


@dataclass(frozen=True)
class FloorConfig:
    gains: WristPDGains = WristPDGains()  # used with SceneConfig(wrist_drive="wrench")
    grasp_squeeze: float = GRASP_SQUEEZE  # rad added to the reference flexion angles (0 = replay the reference as is)
    thresholds: FailureThresholds = FailureThresholds.test()
    scene: SceneConfig = SceneConfig()


def scene_for_episode(meta: Mapping, config: SceneConfig | None = None) -> Scene:
    """Rebuild the scene of a recorded episode from its entity specs."""
    entities = [EntitySpec.from_json(e) for e in meta["entities"]]
    return Scene(entities, config)


def live_state(scene: Scene, data: mujoco.MjData) -> LiveState:
    """The simulator's current state in the target/metrics structure (hand axis first)."""
    return LiveState.from_frames({**scene.read_pose(data), **scene.read_velocities(data)})


def replay_pd(
    frames: Mapping[str, np.ndarray],
    meta: Mapping,
    config: FloorConfig = FloorConfig(),
    *,
    observe: Callable[[int, Scene, mujoco.MjData], None] | None = None,
    completion: CompletionJudge | None = None,
) -> dict:
    """Replay one episode with the PD floor → metrics row (success, E_t cm, E_r deg, E_j cm, E_ft cm).

    ``observe(t, scene, data)``, if given, runs after every control step ``t`` (≥ 1) that the episode
    reaches, with the state, contacts and constraint forces of that step (benchmarks read grasps there).
    ``completion`` judges whether the task was done (default: the registered tasks' criteria)."""
    scene = scene_for_episode(meta, config.scene)
    m = scene.model
    data = mujoco.MjData(m)
    ref = Reference.from_frames(frames)
    t_len = len(frames["wrist_pos"])
    squeeze = config.grasp_squeeze * np.stack([h.flexion_mask for h in scene.hands])
    start_fingers = squeezed_fingers(scene, frames["joint_pos"][0], config.grasp_squeeze)
    settle_reference_frame(scene, data, frames, 0, start_fingers, forward=True)
    metrics = EpisodeMetrics(1, config.thresholds)
    unstable = False
    reached = 0
    track_pos, track_quat = [], []  # simulated tool and object poses of every tracked step
    impedance = scene.wrist_goal_mocap_ids is not None
    for t in range(1, t_len):
        r = ref.index(t)
        fingers = frames["joint_pos"][t] + squeeze
        if impedance:
            control_step(scene, data, fingers, wrist_goal=(r.wrist_pos, r.wrist_quat))
        else:  # a PD wrench re-evaluated at every physics step (at the control rate it is unstable)
            for _ in range(scene.config.physics_substeps):
                wrench = wrist_pd_wrench(
                    scene, data, r.wrist_pos, r.wrist_quat, r.wrist_lin_vel, r.wrist_ang_vel, config.gains
                )
                apply_controls(scene, data, fingers, wrench)
                mujoco.mj_step(m, data)
            sync_kinematics(m, data)
        if is_unstable(data):
            unstable = True
            break
        if observe is not None:
            observe(t, scene, data)
        live = live_state(scene, data)
        track_pos.append(live.entity_pos)
        track_quat.append(live.entity_quat)
        errors = tracking_errors(r, live, scene.hands)
        failed_now = metrics.update(errors, tip_dist=(r.tip_entity_dist[None], scene.tip_entity_distances(data)[None]))
        reached = t
        if failed_now[0]:
            break
    judge = completion if completion is not None else TaskCompletion()
    episode = SimpleNamespace(task=meta["task"], entities=scene.entities, frames=frames)
    verdict = judge.judge(episode, np.arange(1, 1 + len(track_pos)), np.array(track_pos).reshape(-1, 2, 3),
                          np.array(track_quat).reshape(-1, 2, 4))  # fmt: skip
    row = metrics.rows(reached_step=reached, ref_length=t_len, task=meta["task"], completed=[verdict.completed])[0]
    row.update(unstable=unstable, seed=int(meta.get("seed", -1)), frames=t_len, completion_share=verdict.share)
    if unstable:
        row["survived"] = row["success"] = False
    return row
