"""`dexfuture eval predictor` end to end on tiny data: two fold predictors, the no-vision ablation and the
baselines on test demos, unseen and seen tasks apart, tables and figures written."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from dexfuture.cli import EvalPredictorCommand, eval_predictor
from dexfuture.data.io import DemoDataset
from dexfuture.eval.predictor.learned import LearnedForecaster, TaskRouter
from dexfuture.models.encoders import ensure_features, make_encoder
from dexfuture.models.predictor.checkpoint import load_predictor
from dexfuture.train.predictor.trainer import PredictorTrainConfig, PredictorTrainer
from tests.train.predictor_fixtures import TINY_MODEL, write_tiny_dataset


@pytest.fixture(scope="module")
def trained(tmp_path_factory):
    root = tmp_path_factory.mktemp("predcli")
    train = write_tiny_dataset(root / "train")
    test = write_tiny_dataset(root / "test", lengths=(34, 30, 32, 36), first_seed=100)
    runs = {}
    for name, tasks, vision, horizons in (
        ("a", ("cut_bread",), True, "h8"), ("b", ("pour_mug",), True, "h8"), ("a_nv", ("cut_bread",), False, "h8"),
        ("b_nv", ("pour_mug",), False, "h8"), ("a_h16", ("cut_bread",), True, "h16"),
    ):  # fmt: skip
        cfg = PredictorTrainConfig(data=str(train), out=str(root / name), tasks=tasks, encoder="tiny_test",
                                   use_vision=vision, history=2, horizons=horizons, model=dict(TINY_MODEL), steps=2,
                                   batch_size=4, precision="fp32", checkpoint_every=2, val_every=2,
                                   val_batches=1)  # fmt: skip
        PredictorTrainer(cfg).train(progress=False)
        runs[name] = root / name
    return root, train, test, runs


def test_eval_predictor_writes_both_tables_and_figures(trained):
    root, _, test, runs = trained
    out = root / "eval"
    cmd = EvalPredictorCommand(data=test, predictors=(str(runs["a"]), str(runs["b"])),
                               ablations=(str(runs["a_nv"]), str(runs["b_nv"])), out=out)  # fmt: skip
    reports = eval_predictor(cmd)
    assert set(reports) == {"unseen tasks", "seen tasks, held-out demos"}
    for report in reports.values():
        assert set(report.forecasters) == {"DexFuture", "no visual features", "nearest neighbour",
                                           "constant velocity", "stationary"}  # fmt: skip
        assert sorted(report.tasks) == ["cut_bread", "pour_mug"]
    table = (out / "predictor_table2.md").read_text()
    assert "unseen tasks" in table and "PCK@10" in table
    assert (out / "forecast_cut_bread.png").is_file() and (out / "forecast_sheet.png").is_file()


def test_eval_refuses_training_demos(trained):
    root, train, _, runs = trained
    with pytest.raises(ValueError, match="trained on"):
        eval_predictor(EvalPredictorCommand(data=train, predictors=(str(runs["a"]),), out=root / "x"))


def test_router_sends_each_task_to_its_forecaster(trained):
    """The unseen column of task X comes from the fold that did not train on X."""
    _, _, test, runs = trained
    ds = DemoDataset(test)
    store = ensure_features(ds, make_encoder("tiny_test"))
    fa = LearnedForecaster("a", load_predictor(runs["a"] / (runs["a"] / "latest").read_text().strip()
                                               / "predictor")[0], ds, store)  # fmt: skip
    fb = LearnedForecaster("b", load_predictor(runs["b"] / (runs["b"] / "latest").read_text().strip()
                                               / "predictor")[0], ds, store)  # fmt: skip
    router = TaskRouter("r", {"cut_bread": fb, "pour_mug": fa}, ds)
    items = [ds.window(e, 5, history=2, horizons=tuple(range(9)), fields=router.fields) for e in range(4)]
    batch = {k: np.stack([it[k] for it in items]) for k in items[0] if not k.startswith("future/")}
    batch.update(episode=np.arange(4), t=np.full(4, 5), horizons=np.arange(9))
    routed = router.predict(batch)
    for e in range(4):
        member = fb if ds.episodes[e]["task"] == "cut_bread" else fa
        alone = member.predict({k: v if k == "horizons" else v[e : e + 1] for k, v in batch.items()})
        assert np.allclose(routed["link_pos"][e], alone["link_pos"][0], atol=1e-5)


def test_export_halves_the_weights_and_keeps_the_predictions(trained, tmp_path):
    from dexfuture.cli.commands import ExportPredictorCommand, export_predictor

    root, _, test, runs = trained
    src = runs["a"] / (runs["a"] / "latest").read_text().strip() / "predictor"
    out = export_predictor(ExportPredictorCommand(predictor=runs["a"], out=tmp_path / "small"))
    assert (out / "model.safetensors").stat().st_size < 0.6 * (src / "model.safetensors").stat().st_size
    full, _ = load_predictor(src)
    small, meta = load_predictor(out)
    assert meta["exported_from"] == str(src)
    for (k, a), b in zip(full.state_dict().items(), small.state_dict().values()):
        assert torch.allclose(a.float(), b.float(), rtol=1e-2, atol=1e-2), k


def test_eval_horizons_writes_table3(trained):
    from dexfuture.cli.commands import EvalHorizonsCommand, eval_horizons

    root, _, test, runs = trained
    out = root / "t3"
    schedules = eval_horizons(EvalHorizonsCommand(data=test, predictors=(f"h8={runs['a']}", f"h16={runs['a_h16']}"),
                                                  out=out))  # fmt: skip
    assert set(schedules) == {"h8", "h16"} and schedules["h16"].horizons == tuple(range(0, 17, 2))
    assert schedules["h8"].tasks == ["pour_mug"]  # the task the fold never trained on
    text = (out / "horizons_table3.md").read_text()
    assert "h8" in text and "h16" in text and "common horizons" in text
    with pytest.raises(ValueError, match="different tasks"):
        eval_horizons(EvalHorizonsCommand(data=test, predictors=(f"h8={runs['a']}", f"h8b={runs['b']}"), out=out))
