"""End-to-end tests of predictor training: it learns, checkpoints resume exactly, torchrun ranks agree."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

from dexfuture.models.predictor.checkpoint import load_predictor
from dexfuture.train.predictor.trainer import PredictorTrainConfig, PredictorTrainer
from tests.train.predictor_fixtures import TINY_MODEL, write_tiny_dataset


@pytest.fixture(scope="module")
def tiny_data(tmp_path_factory) -> Path:
    return write_tiny_dataset(tmp_path_factory.mktemp("pred") / "ds")


def config(data: Path, out: Path, **kw) -> PredictorTrainConfig:
    base = dict(data=str(data), out=str(out), encoder="tiny_test", history=2, horizons="h8", model=dict(TINY_MODEL),
                steps=6, batch_size=8, lr=1e-3, warmup_steps=2, precision="fp32", checkpoint_every=3, log_every=1,
                val_every=3, val_batches=1, seed=3)  # fmt: skip
    return PredictorTrainConfig(**{**base, **kw})


def params(model) -> dict[str, torch.Tensor]:
    return {k: v.detach().clone() for k, v in model.state_dict().items()}


def test_resume_is_exact(tiny_data, tmp_path):
    straight = PredictorTrainer(config(tiny_data, tmp_path / "a"))
    rows = straight.train(progress=False)
    assert [r["step"] for r in rows] == [1, 2, 3, 4, 5, 6]
    assert "val/loss/total" in rows[2] and rows[0]["samples_per_s"] > 0

    first = PredictorTrainer(config(tiny_data, tmp_path / "b", steps=3))
    first.train(progress=False)
    resumed = PredictorTrainer(config(tiny_data, tmp_path / "b", steps=6))
    assert resumed.step == 3
    resumed.train(progress=False)
    a, b = params(straight.model), params(resumed.model)
    for k in a:
        assert torch.equal(a[k], b[k]), k
    # the checkpoint folder loads alone and records what it trained on
    latest = (tmp_path / "b" / "latest").read_text().strip()
    model, meta = load_predictor(tmp_path / "b" / latest / "predictor")
    assert meta["step"] == 6 and meta["encoder"] == "tiny_test" and meta["tasks"] == ["cut_bread", "pour_mug"]
    assert 2 not in meta["train_seeds"]["cut_bread"]  # episode 2 is the held-out split
    assert len((tmp_path / "b" / "resumes.jsonl").read_text().splitlines()) == 1
    # the feature cache was filled once, in the dataset folder
    assert len(list((tiny_data / "features").iterdir())) == 1


def test_training_reduces_the_loss(tiny_data, tmp_path):
    trainer = PredictorTrainer(config(tiny_data, tmp_path / "r", steps=40, checkpoint_every=40, val_every=40,
                                      log_every=5, lr=3e-3, min_lr_ratio=1.0))  # fmt: skip
    fixed = trainer.windows.batch(trainer.windows.sample(32, seed=99, step=0))  # training windows

    def fit() -> float:
        with torch.no_grad():
            return float(trainer._loss(fixed)[0])

    before = fit()
    trainer.train(progress=False)
    assert fit() < 0.9 * before, (before, fit())


def test_no_vision_ablation_trains_without_features(tiny_data, tmp_path):
    trainer = PredictorTrainer(config(tiny_data, tmp_path / "nv", use_vision=False, steps=2))
    trainer.train(progress=False)
    assert not any("patch" in k for k in trainer.model.state_dict())


def test_bad_options_are_one_line(tiny_data, tmp_path):
    with pytest.raises(ValueError, match="--horizons"):
        PredictorTrainer(config(tiny_data, tmp_path / "x", horizons="h99"))
    with pytest.raises(ValueError, match="not in the dataset"):
        PredictorTrainer(config(tiny_data, tmp_path / "x", tasks=("stir_bowl",)))
    with pytest.raises(ValueError, match="--train-horizons"):
        PredictorTrainer(config(tiny_data, tmp_path / "x", train_horizons=10))  # h8 has 9


def test_horizon_subsets_are_drawn_per_step_and_resume_exactly(tiny_data, tmp_path):
    straight = PredictorTrainer(config(tiny_data, tmp_path / "a", train_horizons=3, steps=4, checkpoint_every=2))
    draws = [straight.horizon_ids(s) for s in range(4)]
    assert all(len(d) == 3 and torch.equal(d, d.sort().values) and d.max() < 9 for d in draws)
    assert len({tuple(d.tolist()) for d in draws}) > 1  # a new subset each step
    rows = straight.train(progress=False)
    assert all("loss/latent" in r for r, d in zip(rows, draws) if 0 in d.tolist())
    first = PredictorTrainer(config(tiny_data, tmp_path / "b", train_horizons=3, steps=2, checkpoint_every=2))
    first.train(progress=False)
    resumed = PredictorTrainer(config(tiny_data, tmp_path / "b", train_horizons=3, steps=4, checkpoint_every=2))
    assert [resumed.horizon_ids(s).tolist() for s in range(4)] == [d.tolist() for d in draws]
    resumed.train(progress=False)
    a, b = params(straight.model), params(resumed.model)
    for k in a:
        assert torch.equal(a[k], b[k]), k
    assert PredictorTrainer(config(tiny_data, tmp_path / "c")).horizon_ids(0) is None  # default: all


WORKER = """
import json, sys, torch
sys.path.insert(0, {root!r})
from tests.train.predictor_fixtures import TINY_MODEL
from dexfuture.train.distributed import init_distributed
from dexfuture.train.predictor.trainer import PredictorTrainConfig, PredictorTrainer
rank, world = init_distributed()
cfg = PredictorTrainConfig(**json.loads({cfg!r}))
trainer = PredictorTrainer(cfg, resume=False)
trainer.train(progress=False)
if rank == 0:
    torch.save({{k: v.detach().clone() for k, v in trainer.model.state_dict().items()}}, {dest!r})
"""


def test_torchrun_two_ranks_equal_one_process(tiny_data, tmp_path):
    """2 gloo processes with half the batch each = 1 process on the combined batch."""
    root = str(Path(__file__).resolve().parents[2])
    cfg = config(tiny_data, tmp_path / "ddp", steps=3, checkpoint_every=100, val_every=100)
    cfg_json = json.dumps({**cfg.__dict__, "tasks": list(cfg.tasks)})
    script = tmp_path / "worker.py"
    script.write_text(WORKER.format(root=root, cfg=cfg_json, dest=str(tmp_path / "ddp.pt")))
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    cmd = [sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc_per_node", "2", str(script)]
    proc = subprocess.run(cmd, capture_output=True, text=True, env=env, timeout=300)
    assert proc.returncode == 0, proc.stderr[-3000:]
    ddp = torch.load(tmp_path / "ddp.pt")
    single = PredictorTrainer(config(tiny_data, tmp_path / "single", steps=3, checkpoint_every=100, val_every=100))
    single.train(progress=False)
    for k, v in params(single.model).items():
        assert torch.allclose(v, ddp[k], atol=1e-5, rtol=1e-4), k


def test_start_windows_take_their_share_of_every_batch_and_the_draw_is_reproducible(tiny_data):
    from dexfuture.data.io import DemoDataset
    from dexfuture.train.predictor.data import PredictorWindows

    ds = DemoDataset(tiny_data)
    windows = PredictorWindows(ds, None, episodes=range(len(ds.episodes)), history=2, horizons=(0, 4))
    frames = lambda ids: windows.index[ids, 1]  # noqa: E731
    uniform = windows.sample(64, seed=1, step=5)
    assert (frames(uniform) < 3).mean() < 0.5  # the tiny episodes are longer than 3 frames
    ids = windows.sample(64, seed=1, step=5, start_frames=3, start_share=0.5)
    assert len(ids) == 64 and (frames(ids[:32]) < 3).all()
    np.testing.assert_array_equal(ids, windows.sample(64, seed=1, step=5, start_frames=3, start_share=0.5))
    assert not np.array_equal(ids, windows.sample(64, seed=1, step=6, start_frames=3, start_share=0.5))
    with pytest.raises(ValueError, match="--start-share"):
        PredictorTrainer(config(tiny_data, tiny_data.parent / "bad", start_frames=3, start_share=1.5))
