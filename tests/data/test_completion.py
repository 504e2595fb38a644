"""Task-completion criteria (issue 12): a kinematic replay of every task's demo meets its criterion;
replays that drop the tool, miss the object or never bring the sheet into the blades fail it."""

from types import SimpleNamespace

import numpy as np
import pytest

from dexfuture.completion import CompletionJudge, StepCompletion
from dexfuture.data.completion import CompletionRule, TaskCompletion, registered_verbs
from dexfuture.data.demos.base import PHASES, record_demo
from dexfuture.data.demos.generate import make_demo, scene_config
from dexfuture.data.tasks import get_task_info, registered_tasks
from dexfuture.geometry.rotations import quat_rotate


@pytest.fixture(scope="module")
def demos():
    out = {}
    for name in registered_tasks():
        scene, demo = make_demo(name, 11, scene_config(64))
        frames, _, _ = record_demo(scene, demo)
        out[name] = (SimpleNamespace(task=name, entities=scene.entities, frames=frames), demo.phase)
    return out


def _judge(judge, episode, pos, quat, start=1):
    return judge.judge(episode, np.arange(start, start + len(pos)), pos, quat)


def test_every_registered_verb_has_a_condition():
    assert {get_task_info(t).verb for t in registered_tasks()} <= set(registered_verbs())
    assert isinstance(TaskCompletion(), CompletionJudge)


@pytest.mark.parametrize("name", registered_tasks())
def test_kinematic_replay_completes(demos, name):
    episode, phase = demos[name]
    judge = TaskCompletion()
    task = judge.demo_task_frames(episode)
    use = phase == PHASES.index("use")
    assert task.sum() >= 40, "the demo must do its task for a while"
    assert (task & use).sum() >= 0.6 * task.sum(), "the task frames are mostly in the use phase"
    assert not task[phase == PHASES.index("grasp")].any(), "nothing is done while grasping"
    f = episode.frames
    verdict = _judge(judge, episode, f["entity_pos"][1:, :2], f["entity_quat"][1:, :2])
    assert verdict.completed and verdict.share == 1.0 and verdict.criterion == get_task_info(name).verb


def _offset_tool(f, delta_world):
    pos = f["entity_pos"][1:, :2].copy()
    pos[:, 0] += delta_world
    return pos, f["entity_quat"][1:, :2]


@pytest.mark.parametrize("name", registered_tasks())
def test_dropped_tool_fails(demos, name):
    """The tool falls from the hand at the start and lies still, 10 cm lower."""
    episode, _ = demos[name]
    f = episode.frames
    pos, quat = f["entity_pos"][1:, :2].copy(), f["entity_quat"][1:, :2].copy()
    pos[:, 0] = pos[0, 0] - [0.0, 0.0, 0.10]
    quat[:, 0] = quat[0, 0]
    assert not _judge(TaskCompletion(), episode, pos, quat).completed


@pytest.mark.parametrize("name", [t for t in registered_tasks() if get_task_info(t).verb in ("cut", "wipe")])
def test_tool_that_misses_the_object_fails(demos, name):
    """The knife or brush follows the demo 2 cm away from the object's surface (above it / off the board)."""
    episode, _ = demos[name]
    f = episode.frames
    if get_task_info(name).verb == "cut":
        delta = np.array([0.0, 0.0, 0.02])
    else:  # off the board along its normal, whatever its tilt
        normal = quat_rotate(f["entity_quat"][1:, 1], np.array([0.0, 0.0, 1.0]))
        delta = 0.02 * normal
    assert not _judge(TaskCompletion(), episode, *_offset_tool(f, delta)).completed


@pytest.mark.parametrize("name", [t for t in registered_tasks() if get_task_info(t).verb == "shear"])
def test_scissors_that_never_take_the_sheet_fail(demos, name):
    """The scissors follow the demo 4 cm back along their own axis: the sheet never enters the blades."""
    episode, _ = demos[name]
    f = episode.frames
    back = quat_rotate(f["entity_quat"][1:, 0], np.array([-0.04, 0.0, 0.0]))
    assert not _judge(TaskCompletion(), episode, *_offset_tool(f, back)).completed


def test_pour_needs_the_tilt_and_the_lip_over_the_receiver(demos):
    episode, _ = demos["pour_mug"]
    f = episode.frames
    quat = f["entity_quat"][1:, :2].copy()
    quat[:, 0] = f["entity_quat"][1, 0]  # the source never tilts
    assert not _judge(TaskCompletion(), episode, f["entity_pos"][1:, :2], quat).completed
    assert not _judge(TaskCompletion(), episode, *_offset_tool(f, np.array([0.0, 0.12, 0.0]))).completed


def test_stir_needs_the_sweep_not_a_resting_spoon(demos):
    episode, _ = demos["stir_bowl"]
    f = episode.frames
    task = np.flatnonzero(TaskCompletion().demo_task_frames(episode))
    pos, quat = f["entity_pos"][1:, :2].copy(), f["entity_quat"][1:, :2].copy()
    pos[:, 0], quat[:, 0] = pos[task[0] - 1, 0], quat[task[0] - 1, 0]  # the spoon stays where the stirring begins
    verdict = _judge(TaskCompletion(), episode, pos, quat)
    assert not verdict.completed and verdict.share < 0.5


def test_window_and_tolerance(demos):
    """Early failure misses the unreached task frames; a lag within the tolerance still counts."""
    episode, _ = demos["cut_bread"]
    f = episode.frames
    judge = TaskCompletion()
    task = np.flatnonzero(judge.demo_task_frames(episode))
    half = task[len(task) // 2]  # the episode ends half-way through the cutting
    assert not _judge(judge, episode, f["entity_pos"][1:half, :2], f["entity_quat"][1:half, :2]).completed
    lag = 3  # the simulation is 3 frames late
    late = _judge(judge, episode, f["entity_pos"][1 : -lag, :2], f["entity_quat"][1 : -lag, :2], start=1 + lag)
    assert late.completed and late.share > 0.95
    strict = TaskCompletion(CompletionRule(tolerance_frames=0))
    late0 = _judge(strict, episode, f["entity_pos"][1 : -lag, :2], f["entity_quat"][1 : -lag, :2], start=1 + lag)
    assert late0.share < late.share
    # a window after the last task frame has nothing to judge: completed, share NaN
    tail = _judge(judge, episode, f["entity_pos"][task[-1] + 5 :, :2], f["entity_quat"][task[-1] + 5 :, :2],
                  start=task[-1] + 5)  # fmt: skip
    assert tail.completed and np.isnan(tail.share) and tail.task_frames == 0


def test_bad_input_is_rejected(demos):
    episode, _ = demos["cut_bread"]
    with pytest.raises(ValueError, match="one row each"):
        TaskCompletion().judge(episode, np.arange(5), np.zeros((4, 2, 3)), np.zeros((4, 2, 4)))
    with pytest.raises(ValueError, match="min_share"):
        CompletionRule(min_share=0.0)


@pytest.mark.parametrize("name", registered_tasks())
def test_the_per_step_criterion_is_the_judges(demos, name):
    """``task_event_now`` (the reward's per-step form): true on the replayed demo at exactly the frames near
    a task frame, false everywhere once the tool is lifted 20 cm (above a pour's 12 cm band); batched over
    envs of different demos."""
    episode, _ = demos[name]
    judge = TaskCompletion()
    assert isinstance(judge, StepCompletion)
    f = episode.frames
    t = np.arange(len(f["entity_pos"]))
    pos, quat = f["entity_pos"][:, :2], f["entity_quat"][:, :2]
    now = judge.task_event_now([episode] * len(t), t, pos, quat)
    near = judge.near_task_frames(episode)
    task = judge.demo_task_frames(episode)
    assert now[task].all() and not now[~near].any()
    assert near.sum() > task.sum() and (near | ~task).all()  # the tolerance widens the task frames
    lifted = pos.copy()
    lifted[:, 0] += [0.0, 0.0, 0.20]
    assert not judge.task_event_now([episode] * len(t), t, lifted, quat).any()
    other, _ = demos[next(n for n in registered_tasks() if n != name)]
    k = int(np.flatnonzero(task)[len(np.flatnonzero(task)) // 2])
    mixed = judge.task_event_now([episode, other], np.array([k, 0]), pos[[k, 0]], quat[[k, 0]])
    assert mixed.tolist() == [True, False]  # frame 0 of any demo (the grasp) is not a task frame
