"""World-model data and training: recorded actions replay the recorded states, training resumes exactly,
the open-loop errors are reported beside copying the last state, fine-tuning keeps the normalisation."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from dexfuture.control.planned import planner_env_config
from dexfuture.control.target_sources import make_target_source
from dexfuture.data.io import DemoDataset
from dexfuture.sim.env import EnvConfig, TrackingEnv
from dexfuture.sim.env.episodes import load_episodes
from dexfuture.train.world_model.data import TransitionWindows, episode_states, split_by_source_seed
from dexfuture.train.world_model.evaluate import format_rollout_errors, rollout_errors
from dexfuture.train.world_model.trainer import WorldModelTrainConfig, WorldModelTrainer
from tests.world_model_fixtures import tiny_demos, tiny_rollouts


@pytest.fixture(scope="module")
def recorded(tmp_path_factory):
    root = tmp_path_factory.mktemp("wm")
    demos = tiny_demos(root / "demos", per_task=2)
    return demos, tiny_rollouts(demos, root / "rollouts", noise_levels=(0.0, 0.1))


def test_recorded_actions_replay_the_recorded_states(recorded):
    demos, rollouts = recorded
    ds = DemoDataset(rollouts)
    assert ds.num_episodes == 4 and {"action", "action_valid"} <= set(ds.frame_fields)
    noisy = next(i for i, e in enumerate(ds.episodes) if e["noise_std"] > 0)
    ep = ds.episode(noisy)
    assert ep["action_valid"][:-1].all() and not ep["action_valid"][-1]
    assert np.abs(ep["action"]).max() <= 1.0
    meta = ds.episodes[noisy]
    source = load_episodes(DemoDataset(demos))[meta["source_episode"]]
    assert source.meta["seed"] == meta["seed"] and meta["driver"] == "floor"
    # the recording's failure rule (a failed episode would reset the env mid-replay)
    cfg = planner_env_config(EnvConfig(num_envs=1, thresholds="train", train_contact_margin_m=1.0))
    env = TrackingEnv([source], cfg, make_target_source("demo"))
    env.reset(episodes=[0])
    np.testing.assert_allclose(env.live_state().link_pos[0], ep["link_pos"][0], atol=1e-6)
    steps = min(30, len(ep["action"]) - 1)
    for t in range(steps):
        env.step(ep["action"][t][None].astype(np.float64))
    np.testing.assert_allclose(env.live_state().link_pos[0], ep["link_pos"][steps], atol=2e-4)  # float32 actions
    env.close()


def test_windows_and_quaternion_continuity(recorded):
    ds = DemoDataset(recorded[1])
    frames = ds.episode(0)
    frames["wrist_quat"][5:] *= -1  # the same rotations, written with the other sign from frame 5 on
    states = episode_states(frames)
    assert np.all(np.isfinite(states))
    from dexfuture.models.world_model.state import QUAT_INDEX

    q = states[:, QUAT_INDEX]
    assert np.all((q[1:] * q[:-1]).sum(-1) > 0)
    train, val = split_by_source_seed(ds, list(range(ds.num_episodes)), 0.5)
    seeds = lambda eps: {ds.episodes[e]["seed"] for e in eps}  # noqa: E731
    assert train and val and not seeds(train) & seeds(val)
    windows = TransitionWindows([(ds, train)], unroll=3)
    batch = windows.batch(np.arange(4))
    assert batch["state"].shape == (4, 476) and batch["actions"].shape == (4, 3, 56)
    assert batch["next_states"].shape == (4, 3, 476)
    torch.testing.assert_close(batch["next_states"][0, 0], batch["state"][1])  # consecutive windows


def _config(rollouts, out, **kw) -> WorldModelTrainConfig:
    kw = {"val_fraction": 0.5, "val_every": 4, "checkpoint_every": 3, **kw}
    return WorldModelTrainConfig(data=(str(rollouts),), out=str(out), batch_size=16, unroll=2, hidden_dim=16,
                                 num_layers=1, warmup_steps=2, log_every=2, **kw)


def test_training_resumes_exactly_and_reports_errors(recorded, tmp_path):
    rollouts = recorded[1]
    straight = WorldModelTrainer(_config(rollouts, tmp_path / "a", steps=6))
    straight.train(progress=False)
    first = WorldModelTrainer(_config(rollouts, tmp_path / "b", steps=3))
    first.train(progress=False)
    resumed = WorldModelTrainer(_config(rollouts, tmp_path / "b", steps=6))
    assert resumed.step == 3
    resumed.train(progress=False)
    for (name, a), b in zip(straight.model.state_dict().items(), resumed.model.state_dict().values()):
        torch.testing.assert_close(a, b, atol=0, rtol=0, msg=name)
    rows = rollout_errors(resumed.model, resumed.val_windows, horizons=(1, 16), num_windows=32)
    assert [(r["model"], r["horizon"]) for r in rows] == [
        (m, h) for h in (1, 16) for m in ("world_model", "copy_last", "constant_velocity")]
    assert all(np.isfinite(r["link_cm"]) and r["link_cm"] >= 0 for r in rows)
    by = {(r["model"], r["horizon"]): r for r in rows}
    assert by["copy_last", 16]["link_cm"] > by["copy_last", 1]["link_cm"]  # things move over 16 steps
    assert "| copy_last | 16 |" in format_rollout_errors(rows)


def test_a_model_beats_copying_the_last_state_on_what_it_trained_on(recorded, tmp_path):
    rollouts = recorded[1]
    trainer = WorldModelTrainer(_config(rollouts, tmp_path / "fit", steps=150, lr=3e-3, val_fraction=0.0))
    trainer.train(progress=False)
    rows = {(r["model"], r["horizon"]): r for r in rollout_errors(trainer.model, TransitionWindows(
        [(DemoDataset(rollouts), range(4))], 16), horizons=(1,), num_windows=128)}  # fmt: skip
    assert rows["world_model", 1]["link_cm"] < 0.8 * rows["copy_last", 1]["link_cm"]
    tuned = WorldModelTrainer(_config(rollouts, tmp_path / "tuned", steps=2, init=str(tmp_path / "fit")))
    torch.testing.assert_close(tuned.model.delta_std, trainer.model.delta_std)  # the base model's normalisation
    with pytest.raises(ValueError, match="no 'action' field"):
        TransitionWindows([(DemoDataset(recorded[0]), [0])], 2)


WORKER = """
import json, sys, torch
sys.path.insert(0, {root!r})
from dexfuture.train.distributed import init_distributed
from dexfuture.train.world_model.trainer import WorldModelTrainConfig, WorldModelTrainer
rank, world = init_distributed()
cfg = json.loads({cfg!r})
trainer = WorldModelTrainer(WorldModelTrainConfig(**{{**cfg, "data": tuple(cfg["data"])}}), resume=False)
trainer.train(progress=False)
if rank == 0:
    torch.save({{k: v.detach().clone() for k, v in trainer.model.state_dict().items()}}, {dest!r})
"""


def test_torchrun_two_ranks_equal_one_process(recorded, tmp_path):
    import json
    import os
    import subprocess
    import sys
    from dataclasses import asdict
    from pathlib import Path

    rollouts = recorded[1]
    cfg = _config(rollouts, tmp_path / "ddp", steps=3, checkpoint_every=100, val_every=100)
    script = tmp_path / "worker.py"
    script.write_text(WORKER.format(root=str(Path(__file__).resolve().parents[2]), cfg=json.dumps(asdict(cfg)),
                                    dest=str(tmp_path / "ddp.pt")))  # fmt: skip
    cmd = [sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc_per_node", "2", str(script)]
    proc = subprocess.run(cmd, capture_output=True, text=True, env={**os.environ, "OMP_NUM_THREADS": "1"},
                          timeout=300)  # fmt: skip
    assert proc.returncode == 0, proc.stderr[-3000:]
    ddp = torch.load(tmp_path / "ddp.pt")
    single = WorldModelTrainer(_config(rollouts, tmp_path / "single", steps=3, checkpoint_every=100, val_every=100))
    single.train(progress=False)
    for k, v in single.model.state_dict().items():
        assert torch.allclose(v, ddp[k], atol=1e-5, rtol=1e-4), k
