"""Time-aligned judging (``EnvConfig.judge_timing="aligned"``): a state is judged against the reference
frame its motion reached, not the frame of the same clock time.

An executor that does the demo's motion at another pace fails the clock rule and survives the aligned
one; one on the demo's clock gets exactly the clock's verdict (the clock's judge runs beside the
aligned one); one that never moves stays judged at the start and runs out of time; the judged frame
advances 0 … ``align_max_advance`` frames a step; clock judging is unchanged (the contract tests)."""

from __future__ import annotations

import numpy as np
import pytest

from dexfuture.metrics import SUCCESS_MARGIN_STEPS
from dexfuture.sim.env import EnvConfig, EpisodeData, TrackingEnv
from dexfuture.spec.layout import ACTION_DIM
from dexfuture.target_source import SourceNeeds


@pytest.fixture(scope="module")
def episodes(cut_bread_episode) -> list[EpisodeData]:
    return cut_bread_episode


class TimeScaledDemo:
    """The demo's target at ``scale`` × the clock (< 1: the same motion, slower); ``scale=0`` holds frame 0."""

    name = "demo"
    needs = SourceNeeds(demo_reference=True)

    def __init__(self, scale: float):
        self.scale = scale

    def reset(self, env_ids, view) -> None:
        pass

    def reference(self, view):
        frames = np.round(view.target_frame * self.scale).astype(np.int64)
        return view.demo_reference(np.clip(frames, 0, view.episode_length - 1))


def run_episode(episodes, scale: float, timing: str) -> tuple[dict, np.ndarray, np.ndarray, int]:
    """One episode from frame 0 with the PD drives on the time-scaled demo → (row, clock frames, judged
    frames, reference length)."""
    env = TrackingEnv(episodes, EnvConfig(num_envs=1, num_threads=1, thresholds="test", judge_timing=timing),
                      TimeScaledDemo(scale))  # fmt: skip
    env.reset()
    clock, judged = [], []
    try:
        while True:
            _, _, term, trunc, info = env.step(np.zeros((1, ACTION_DIM)))
            if term[0] or trunc[0]:
                return info["episodes"][0], np.array(clock), np.array(judged), episodes[0].length
            clock.append(int(env.frame[0]))
            judged.append(int(env.judged_frame[0]))
    finally:
        env.close()


def test_a_slower_executor_fails_on_the_clock_and_survives_aligned(episodes):
    row_clock, *_ = run_episode(episodes, 0.85, "clock")
    assert not row_clock["survived"]
    row, clock, judged, length = run_episode(episodes, 0.85, "aligned")
    assert row["survived"] and row["judged"] == "aligned", row
    # it took longer than the demo, within the slack, and the judged frame reached the end
    assert length - 1 - SUCCESS_MARGIN_STEPS < row["steps"] <= np.ceil((length - 1) * 1.5)
    steps = np.diff(np.concatenate([[0], judged]))
    assert steps.min() >= 0 and steps.max() <= EnvConfig().align_max_advance
    # the pointer follows the executed motion: 0.85 × the clock, give or take a few frames
    mid = len(judged) // 2
    assert abs(judged[mid] - 0.85 * clock[mid]) < 8


def test_the_demo_pace_is_judged_near_the_clock(episodes):
    row, clock, judged, _ = run_episode(episodes, 1.0, "aligned")
    assert row["survived"] and row["judged"] == "clock"  # the clock's judge passed it: the clock's verdict
    row_clock, *_ = run_episode(episodes, 1.0, "clock")
    for key in ("steps", "E_t", "E_j", "E_ft", "completed"):
        assert row[key] == row_clock[key], key
    assert np.abs(judged - clock).max() <= 6


def test_an_executor_that_never_moves_runs_out_of_time(episodes):
    row, clock, judged, length = run_episode(episodes, 0.0, "aligned")
    assert not row["survived"] and not row["success"]
    assert row["failed_by"] is None  # it never left the start: not a failure, a time-out
    assert row["steps"] == np.ceil((length - 1) * 1.5)
    assert judged.max() < 0.2 * length


def test_judge_timing_is_checked():
    with pytest.raises(ValueError, match="judge_timing"):
        EnvConfig(judge_timing="warped")
    with pytest.raises(ValueError, match="align_max_advance"):
        EnvConfig(judge_timing="aligned", align_max_advance=0)


class Recording:
    """Wraps a source; keeps each step's (clock frame, judged frame the view carried, reference link_pos)."""

    def __init__(self, inner):
        self.inner, self.name, self.needs, self.seen = inner, inner.name, inner.needs, []

    def reset(self, env_ids, view) -> None:
        self.inner.reset(env_ids, view)

    def reference(self, view):
        ref = self.inner.reference(view)
        self.seen.append((int(view.frame[0]), int(view.judged_frame[0]), ref.link_pos[0].copy()))
        return ref


@pytest.mark.parametrize("timing", ["clock", "aligned"])
def test_the_reanchored_demo_is_the_demo_from_the_judged_frame_every_s_steps(episodes, timing):
    from dexfuture.control.target_sources import make_target_source

    stride = 4
    src = Recording(make_target_source("demo_reanchored", refresh_stride=stride))
    env = TrackingEnv(episodes, EnvConfig(num_envs=1, num_threads=1, thresholds="test", judge_timing=timing), src)
    env.reset()
    for _ in range(24):
        _, _, term, trunc, _ = env.step(np.zeros((1, ACTION_DIM)))
        assert not (term[0] or trunc[0])
    env.close()
    demo = episodes[0].frames["link_pos"]
    for k, (frame, judged, link_pos) in enumerate(src.seen):
        anchor_step = k - k % stride  # refreshed at the episode start and every 4 steps after
        anchor_frame, anchor_judged = src.seen[anchor_step][0], src.seen[anchor_step][1]
        want = anchor_judged + (frame + 1 - anchor_frame)  # lookahead 1
        assert np.allclose(link_pos, demo[want].reshape(link_pos.shape)), (k, want)
        if timing == "clock":
            assert judged == frame  # on the clock: the demo target itself
    if timing == "aligned":  # the PD drives lag, so the pointer falls behind and the anchors with it
        assert any(j < f for f, j, _ in src.seen)
    with pytest.raises(ValueError, match="refresh_stride"):
        make_target_source("demo_reanchored", refresh_stride=0)


def test_a_ppo_run_can_train_on_the_reanchored_demo():
    from dexfuture.control.target_sources import ReanchoredDemoTargets
    from dexfuture.train.ppo.targets import make_training_source

    src = make_training_source("demo_reanchored", {"refresh_stride": 2}, None, ["cut_bread"])
    assert isinstance(src, ReanchoredDemoTargets) and src.refresh_stride == 2 and src.needs.demo_reference
    with pytest.raises(ValueError, match="takes refresh_stride only"):
        make_training_source("demo_reanchored", {"predictors": ["x"]}, None, ["cut_bread"])


def test_the_pace_term_pays_for_the_judged_frames_advance(episodes):
    from dataclasses import replace

    from dexfuture.sim.reward import RewardConfig

    def run(pace: float, scale: float):
        cfg = EnvConfig(num_envs=1, num_threads=1, thresholds="test", judge_timing="aligned",
                        reward=replace(RewardConfig(), pace=pace))  # fmt: skip
        env = TrackingEnv(episodes, cfg, TimeScaledDemo(scale))
        env.reset()
        terms, advances = [], []
        try:
            for _ in range(30):
                before = int(env.judged_frame[0])
                _, _, term, trunc, info = env.step(np.zeros((1, ACTION_DIM)))
                assert not (term[0] or trunc[0])
                terms.append(info["reward_terms"].get("pace"))
                advances.append(int(env.judged_frame[0]) - before)
        finally:
            env.close()
        return terms, np.array(advances)

    off, _ = run(0.0, 1.0)
    assert all(t is None for t in off)  # weight 0: no term (every shipped policy's reward unchanged)
    on, adv = run(2.0, 1.0)
    assert np.allclose(on, 2.0 * np.clip(adv, 0, 1))
    held, adv_held = run(2.0, 0.0)  # the demo's frame 0 held: the pointer barely moves, the term pays little
    assert np.mean(held) < np.mean(on) and np.mean(adv_held) < np.mean(adv)
