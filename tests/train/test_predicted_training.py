"""PPO against predicted targets (the hierarchy's low-level training): stage 1 reads the recorded demos and
their feature cache, a run starts from a trained policy, and it resumes exactly (the source's memory
travels with the env's state)."""

from __future__ import annotations

import json

import pytest
import torch

from dexfuture.control.predicted import DemoObservations, LiveObservations, PredictedTargets
from dexfuture.data.demos.generate import iter_demos
from dexfuture.data.io import DatasetWriter, DemoDataset
from dexfuture.models.checkpoint import load_policy, resolve_policy_dir
from dexfuture.models.encoders import make_encoder
from dexfuture.models.predictor.checkpoint import save_predictor
from dexfuture.sim.entities import NUM_ANCHORS
from dexfuture.train.ppo.algorithm import PPOHyperParams
from dexfuture.train.ppo.runner import PPORunner, TrainConfig
from dexfuture.train.ppo.targets import make_training_source
from tests.control.test_predicted_source import tiny_predictor

TASKS = ["cut_bread", "stir_bowl"]


@pytest.fixture(scope="module")
def rgb_data(tmp_path_factory):
    """One demo of two tasks with 32 px frames, and a tiny vision predictor that trained on both."""
    root = tmp_path_factory.mktemp("stage1")
    data = root / "demos"
    with DatasetWriter(data, entity_slots=4, num_anchors=NUM_ANCHORS, task_names=TASKS, image_size=(32, 32)) as w:
        for frames, episode, meta, _ in iter_demos(TASKS, 1, seed=7, render=True, image_size=32):
            w.add_episode(frames, episode, meta)
    model = tiny_predictor(entity_slots=4, num_anchors=16)
    meta = {"tasks": TASKS, "train_seeds": {t: [0] for t in TASKS}, "encoder": "tiny_test",
            "encoder_weights_sha256": make_encoder("tiny_test").weights_sha256}  # fmt: skip
    return data, save_predictor(model, root / "pred", meta=meta)


def _config(data, pred, out, iterations, **options) -> TrainConfig:
    return TrainConfig(data=str(data), out=str(out), target="predicted", split="all", num_envs=2, horizon=8,
                       iterations=iterations, checkpoint_every=1, seed=3, init_policy="bundled:linktf_demo",
                       target_options={"predictors": [str(pred)], "observations": "demo", "refresh_stride": 3,
                                       **options},
                       ppo=PPOHyperParams(minibatch=16, epochs=1))  # fmt: skip


def test_the_training_source_is_built_from_the_options(rgb_data):
    data, pred = rgb_data
    ds = DemoDataset(data)
    src = make_training_source("predicted", {"predictors": [str(pred)]}, ds, TASKS)
    assert isinstance(src, PredictedTargets) and isinstance(src.observations, DemoObservations)
    assert src.needs.demo_episode and not src.needs.rgb and (data / "features").is_dir()  # encoded once, cached
    live = make_training_source("predicted", {"predictors": [str(pred)], "observations": "live"}, ds, TASKS)
    assert isinstance(live.observations, LiveObservations) and live.needs.rgb
    with pytest.raises(ValueError, match="no predictor has 'cut_bread' unseen"):
        make_training_source("predicted", {"predictors": [str(pred)], "role": "unseen"}, ds, TASKS)
    with pytest.raises(ValueError, match="takes none"):
        make_training_source("demo", {"predictors": [str(pred)]}, ds, TASKS)
    with pytest.raises(ValueError, match="predictors required"):
        make_training_source("predicted", {"refresh_stride": 2}, ds, TASKS)


def test_stage1_fine_tunes_a_policy_and_resumes_exactly(rgb_data, tmp_path):
    data, pred = rgb_data
    straight = PPORunner(_config(data, pred, tmp_path / "a", 3), resume=False).train(progress=False)
    PPORunner(_config(data, pred, tmp_path / "b", 1), resume=False).train(progress=False)
    resumed = PPORunner(_config(data, pred, tmp_path / "b", 3)).train(progress=False)
    assert [r["iteration"] for r in resumed] == [2, 3]
    for a, b in zip(straight[1:], resumed):
        for key in ("reward/total", "policy_loss", "value_loss", "approx_kl", "action_std"):
            assert a[key] == b[key], key
    start = PPORunner(_config(data, pred, tmp_path / "c", 1), resume=False).policy.state_dict()
    bundled = load_policy(resolve_policy_dir("bundled:linktf_demo")).state_dict()
    assert all(torch.equal(start[k], bundled[k]) for k in bundled)  # the run starts from the given policy
    tracking = json.loads((tmp_path / "a" / "checkpoints" / "iter_000003" / "policy" / "tracking.json").read_text())
    assert tracking["target"] == "predicted" and tracking["init_policy"] == "bundled:linktf_demo"
    assert tracking["target_options"]["observations"] == "demo"
