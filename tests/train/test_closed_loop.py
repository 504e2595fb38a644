"""Closed-loop (DAgger) windows for the predictor: what the rollouts record, how they are labelled, how they
mix into the batches, and the rounds on a run (resumable)."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch

from dexfuture.control.predicted import PredictedTargets
from dexfuture.data.demos.generate import iter_demos
from dexfuture.data.io import DatasetWriter, DemoDataset
from dexfuture.models.predictor.batch import FUTURE_FIELDS
from dexfuture.sim.entities import NUM_ANCHORS
from dexfuture.sim.env import EnvConfig
from dexfuture.train.predictor.closed_loop import (
    ClosedLoopWindows,
    MixedWindows,
    collect_closed_loop_windows,
    save_closed_loop_windows,
)
from dexfuture.train.predictor.dagger import run_dagger
from dexfuture.train.predictor.data import PredictorWindows
from dexfuture.train.predictor.trainer import PredictorTrainConfig, PredictorTrainer
from tests.control.test_predicted_source import tiny_predictor
from tests.train.predictor_fixtures import TINY_MODEL

TASKS = ["cut_bread", "stir_bowl"]
HORIZONS = (0, 1, 2, 3, 4, 5, 6, 7, 8)


@pytest.fixture(scope="module")
def demos(tmp_path_factory) -> DemoDataset:
    """One simulated demo of each of two tasks, no RGB."""
    data = tmp_path_factory.mktemp("closed_loop") / "demos"
    with DatasetWriter(data, entity_slots=4, num_anchors=NUM_ANCHORS, task_names=TASKS) as w:
        for frames, episode, meta, _ in iter_demos(TASKS, 1, seed=5, render=False):
            w.add_episode(frames, episode, meta)
    return DemoDataset(data)


def no_vision_predictor():
    return tiny_predictor(entity_slots=4, num_anchors=NUM_ANCHORS, use_vision=False)


@pytest.fixture(scope="module")
def rollout(demos):
    """Windows of a random tiny predictor followed by the PD drives under the test thresholds: the episodes
    fail early, so the env restarts them inside the loop."""
    model = no_vision_predictor()
    with torch.no_grad():  # forecasts that wander off: the PD drives follow them into a failure
        for _, buf in model.heads.named_buffers():
            buf.mul_(20.0)
    source = PredictedTargets(model, refresh_stride=3, precision="fp32")
    seen = []
    source.on_window = lambda ids, w: seen.append(len(ids))  # a caller's hook is restored afterwards
    hook = source.on_window
    windows = collect_closed_loop_windows(demos, [0, 1], source, EnvConfig(thresholds="test"), max_steps=60)
    assert source.on_window is hook and not seen
    return windows


def test_rollouts_record_each_refresh_of_each_running_episode_once(rollout, demos):
    w = rollout
    k1 = 3  # the tiny predictor reads history 2
    assert w["hist/link_pos"].shape[1:] == (k1, 2, 28, 3) and w["hist_mask"].shape[1:] == (k1,)
    for e in (0, 1):
        t = w["t"][w["episode"] == e]
        # one window at the start, then one per refresh stride, in order; none from a restarted episode
        assert t[0] == 0 and np.all(np.diff(t) == 3) and np.sum(t == 0) == 1, t
    assert len(w["t"]) < 2 * (60 // 3 + 1)  # an episode ended early (so the restart rule was exercised)
    # the history mask: only the current frame at the start, the whole history from frame K on
    assert np.array_equal(w["hist_mask"][w["t"] == 0], np.tile([False, False, True], (2, 1)))
    assert w["hist_mask"][w["t"] >= 2].all()
    lengths = np.asarray([demos.episodes[int(e)]["length"] for e in w["episode"]])
    assert np.all((w["judged_frame"] >= 0) & (w["judged_frame"] < lengths))
    # a closed loop on a random predictor drifts off the demo: its live history is not the demo's
    late = np.flatnonzero(w["t"] >= 6)[0]
    demo_now = demos.window(int(w["episode"][late]), int(w["t"][late]), history=0, horizons=(0,),
                            fields=("link_pos",))["future/link_pos"][0]  # fmt: skip
    assert np.abs(w["hist/link_pos"][late, -1] - demo_now).max() > 1e-3


def test_windows_are_labelled_with_the_demo_at_the_aligned_frame(rollout, demos, tmp_path):
    path = save_closed_loop_windows(tmp_path / "round_00.npz", rollout, {"round": 0})
    assert json.loads(path.with_suffix(".json").read_text())["windows"] == len(rollout["t"])
    assert not list(tmp_path.glob(".*tmp*"))
    cl = ClosedLoopWindows(demos, [path], history=2, horizons=HORIZONS)
    ids = np.arange(len(cl))
    b = cl.batch(ids)
    for i in (0, len(cl) - 1):
        e, f = int(rollout["episode"][i]), int(rollout["judged_frame"][i])
        want = demos.window(e, f, history=0, horizons=HORIZONS, fields=FUTURE_FIELDS)
        for k in ("future/link_pos", "future/entity_pos", "future_mask"):
            assert np.array_equal(b[k][i].numpy(), want[k]), k
        assert np.array_equal(b["hist/link_pos"][i].numpy(), rollout["hist/link_pos"][i])  # as recorded
    assert b["t"].tolist() == rollout["t"].tolist()


def test_bad_window_files_are_one_line(rollout, demos, tmp_path):
    good = save_closed_loop_windows(tmp_path / "good.npz", rollout, {})
    with pytest.raises(ValueError, match="history 8|reads 8"):
        ClosedLoopWindows(demos, [good], history=8, horizons=HORIZONS)
    with pytest.raises(ValueError, match="lack \\['features'\\].*vision"):
        ClosedLoopWindows(demos, [good], history=2, horizons=HORIZONS, with_features=True)
    lacking = save_closed_loop_windows(tmp_path / "lacking.npz", {k: v for k, v in rollout.items() if k != "t"}, {})
    with pytest.raises(ValueError, match=r"lacking.npz: closed-loop windows lack \['t'\]"):
        ClosedLoopWindows(demos, [lacking], history=2, horizons=HORIZONS)
    other = save_closed_loop_windows(tmp_path / "other.npz", {**rollout, "episode": rollout["episode"] + 5}, {})
    with pytest.raises(ValueError, match="another dataset"):
        ClosedLoopWindows(demos, [other], history=2, horizons=HORIZONS)
    (tmp_path / "junk.npz").write_text("not numpy")
    with pytest.raises(ValueError, match="junk.npz: not a closed-loop windows"):
        ClosedLoopWindows(demos, [tmp_path / "junk.npz"], history=2, horizons=HORIZONS)


def test_mixed_batches_take_their_share_and_are_reproducible(rollout, demos, tmp_path):
    path = save_closed_loop_windows(tmp_path / "r.npz", rollout, {})
    demo = PredictorWindows(demos, None, episodes=[0, 1], history=2, horizons=HORIZONS)
    mixed = MixedWindows(demo, ClosedLoopWindows(demos, [path], history=2, horizons=HORIZONS), 0.25)
    ids = mixed.sample(16, seed=1, step=7)
    assert np.sum(ids >= len(demo)) == 4 and np.array_equal(ids, mixed.sample(16, seed=1, step=7))
    assert not np.array_equal(ids, mixed.sample(16, seed=1, step=8))
    b = mixed.batch(ids)
    assert b["hist/link_pos"].shape[0] == 16 and b["future/link_pos"].shape[:2] == (16, len(HORIZONS))
    closed = b["t"][12:].numpy()
    assert set(closed.tolist()) <= set(rollout["t"].tolist())
    with pytest.raises(ValueError, match="--closed-loop-share"):
        MixedWindows(demo, mixed.closed_loop, 1.0)


def test_dagger_rounds_extend_the_run_and_resume(demos, tmp_path):
    run = tmp_path / "run"
    cfg = PredictorTrainConfig(data=str(demos.path), out=str(run), split="all", use_vision=False, history=2,
                               horizons="h8", model=dict(TINY_MODEL), steps=2, batch_size=8, lr=1e-3,
                               warmup_steps=1, precision="fp32", checkpoint_every=2, log_every=1, seed=0,
                               train_horizons=3)  # fmt: skip
    PredictorTrainer(cfg, resume=False).train(progress=False)
    env = EnvConfig(thresholds="train")
    rows = run_dagger(run, rounds=1, steps_per_round=2, env_config=env, max_steps=10, share=0.5)
    assert [(r["round"], r["step"]) for r in rows] == [(0, 4)] and rows[0]["windows"] > 0
    meta = json.loads((run / "closed_loop" / "round_00.json").read_text())
    assert meta["predictor_step"] == 2 and meta["driver"] == "pd" and meta["episodes"] == [0, 1]
    # each round's learning rate: its own warm-up from the round's first step, then the cosine to the floor
    lrs = [json.loads(line)["lr"] for line in (run / "metrics.jsonl").read_text().splitlines()]
    assert lrs[2] == pytest.approx(1e-3 * 1 / 10) and lrs[3] == pytest.approx(1e-3 * 2 / 10)  # warm-up of 10
    first = (run / "closed_loop" / "round_00.npz").stat().st_mtime_ns
    # a second call brings the run to two rounds: round 0 is not rolled out again; round 1 uses step 4
    rows = run_dagger(run, rounds=2, steps_per_round=2, env_config=env, max_steps=10, share=0.5)
    assert [(r["round"], r["step"]) for r in rows] == [(1, 6)]
    assert (run / "closed_loop" / "round_00.npz").stat().st_mtime_ns == first
    assert json.loads((run / "closed_loop" / "round_01.json").read_text())["predictor_step"] == 4
    assert run_dagger(run, rounds=2, steps_per_round=2, env_config=env, max_steps=10) == []  # nothing left
    trainer = PredictorTrainer(PredictorTrainConfig(**{**cfg.__dict__, "steps": 6}), resume=True)
    assert trainer.step == 6 and torch.isfinite(trainer._loss(trainer.windows.batch(np.arange(4)))[0])
