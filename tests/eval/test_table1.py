"""Table 1: its rows, the routing of fold predictors, and one small end-to-end run of ``eval table1``."""

from __future__ import annotations

import csv

import numpy as np
import pytest
import torch

from dexfuture.cli import main
from dexfuture.control.predicted import route_predictors
from dexfuture.eval.table1 import FOLLOW, FollowTarget, Table1Row, default_rows
from dexfuture.models.encoders import make_encoder
from dexfuture.models.predictor.checkpoint import save_predictor
from dexfuture.spec.layout import ACTION_DIM
from tests.control.test_predicted_source import tiny_predictor


def test_rows_in_the_papers_order_for_the_policies_there_are():
    rows = default_rows(["mlp_demo", "linktf_demo", "linktf_none"], ["unseen"])
    assert [r.name for r in rows] == [
        "PD drives, demo target", "MLP, demo target", "per-link transformer, demo target",
        "per-link transformer, no target", "PD drives, predicted target (unseen-task predictor)",
        "demo-target transformer, predicted target (unseen-task predictor)",
    ]  # fmt: skip
    both = default_rows(["linktf_demo", "dexfuture"])
    assert [r.name for r in both if r.policy == "dexfuture"] == ["DexFuture (unseen-task predictor)",
                                                                  "DexFuture (same-task predictor)"]  # fmt: skip
    assert all(r.policy in {FOLLOW, "linktf_demo", "dexfuture"} for r in both)
    with_async = default_rows(["linktf_demo", "dexfuture"], ["seen"], asynchronous=True, forecast_delay=6)
    assert [(r.name, r.asynchronous, r.forecast_delay) for r in with_async if r.policy == "dexfuture"] == [
        ("DexFuture (same-task predictor)", False, 0),
        ("DexFuture (same-task predictor, asynchronous predictor)", True, 0),
        ("DexFuture (same-task predictor, forecasts 6 steps late)", False, 6)]  # fmt: skip
    with pytest.raises(ValueError, match="only a predicted target has an asynchronous mode"):
        Table1Row("x", "linktf_demo", "demo", asynchronous=True)
    with pytest.raises(ValueError, match="predicted target needs"):
        Table1Row("x", "linktf_demo", "predicted")
    obs = {"proprio": torch.zeros(3, 166)}
    assert torch.equal(FollowTarget().act(obs), torch.zeros(3, ACTION_DIM))


def test_each_task_is_routed_to_a_fold_that_never_saw_it_or_that_did():
    a, b = object(), object()
    folds = [(a, {"tasks": ["cut_bread", "pour_mug"]}), (b, {"tasks": ["stir_bowl"]})]
    tasks = ["cut_bread", "pour_mug", "stir_bowl"]
    assert route_predictors(folds, tasks, "unseen") == {"cut_bread": b, "pour_mug": b, "stir_bowl": a}
    assert route_predictors(folds, tasks, "seen") == {"cut_bread": a, "pour_mug": a, "stir_bowl": b}
    with pytest.raises(ValueError, match="no predictor has 'cut_bread' unseen"):
        route_predictors(folds[:1], tasks, "unseen")


@pytest.fixture(scope="module")
def hierarchy_inputs(tmp_path_factory):
    """Two tasks, one fresh demo each; two tiny fold predictors, each trained on one of the tasks."""
    root = tmp_path_factory.mktemp("t1")
    data = root / "demos"
    assert main(["demos", "generate", "--tasks", "cut_bread,stir_bowl", "--per-task", "1", "--seed", "5000",
                 "--no-rgb", "--out", str(data)]) == 0  # fmt: skip
    sha = make_encoder("tiny_test").weights_sha256
    folds = []
    for k, task in enumerate(["cut_bread", "stir_bowl"]):
        model = tiny_predictor(seed=k, entity_slots=4, num_anchors=16)
        meta = {"tasks": [task], "train_seeds": {task: [0, 1]}, "encoder": "tiny_test", "encoder_weights_sha256": sha}
        folds.append(str(save_predictor(model, root / f"fold{k}", meta=meta)))
    return data, folds


@pytest.mark.slow
@pytest.mark.parametrize("timing", ["clock", "aligned"])
def test_eval_table1_end_to_end(hierarchy_inputs, tmp_path, timing):
    """Every row runs on the same episodes and the files are written; time-aligned, the PD floor row is the
    PD drives in the env, the perfect-predictor row (the demo re-anchored every S steps) is added, and every
    episode says which judge passed or failed it. (Aligned, a DexFuture policy also runs with the predictor
    synchronous, asynchronous and with forecasts 3 steps late, the delays in the notes.)"""
    data, folds = hierarchy_inputs
    out = tmp_path / "table1"
    extra = ["--dexfuture", "bundled:linktf_demo", "--async-predictor", "--forecast-delay", "3"]
    extra = extra if timing == "aligned" else []
    assert main(["eval", "table1", "--data", str(data), "--predictors", ",".join(folds), "--roles", "unseen",
                 "--episodes", "1", "--min-episodes-per-task", "1", "--timing", timing,
                 "--out", str(out), *extra]) == 0  # fmt: skip
    text = (out / "table1.md").read_text()
    for name in ("PD floor", "PD drives, demo target", "per-link transformer, demo target",
                 "PD drives, predicted target (unseen-task predictor)",
                 "demo-target transformer, predicted target (unseen-task predictor)"):  # fmt: skip
        assert (f"| {name} |" in text) == (name != "PD drives, demo target" or timing == "clock"), name
    with open(out / "episodes.csv") as f:
        episodes = list(csv.DictReader(f))
    by_row = {}
    for r in episodes:
        by_row.setdefault(r["row"], []).append((r["task"], r["seed"]))
    # aligned: the PD floor row is the in-env one, the re-anchored row and the three DexFuture rows are added
    assert len(by_row) == (10 if timing == "aligned" else 7)
    if timing == "aligned":
        assert "| DexFuture (unseen-task predictor, asynchronous predictor) |" in text
        assert "(unseen-task predictor, asynchronous predictor): forecasts arrived" in text
        assert "(unseen-task predictor, forecasts 3 steps late): forecasts arrived 3.00 control steps" in text
    reanchored = "PD drives, demo re-anchored every S (a perfect predictor)"
    assert (reanchored in by_row) == (timing == "aligned") and (f"| {reanchored} |" in text) == (timing == "aligned")
    assert all(sorted(v) == sorted(by_row["PD floor"]) for v in by_row.values())
    assert ("PD drives, demo target" in by_row) == (timing == "clock")
    assert all((r.get("judged") in ("clock", "aligned")) == (timing == "aligned") for r in episodes)
    assert (out / "table1_sr.png").stat().st_size > 0 and (out / "table1_per_task.md").is_file()
    steps = np.array([float(r["steps"]) for r in episodes])
    assert np.all(steps > 0)


@pytest.mark.slow
def test_eval_refresh_strides_end_to_end(hierarchy_inputs, tmp_path, capsys):
    data, folds = hierarchy_inputs
    out = tmp_path / "strides"
    assert main(["eval", "refresh-strides", "--data", str(data), "--predictors", ",".join(folds), "--strides", "1,8",
                 "--episodes", "1", "--min-episodes-per-task", "1", "--out", str(out)]) == 0  # fmt: skip
    lines = [ln for ln in (out / "strides.md").read_text().splitlines() if ln.startswith("| ") and ln[2].isdigit()]
    assert [ln.split("|")[1].strip() for ln in lines] == ["1", "8"]
    predict_ms = [float(ln.split("|")[7]) for ln in lines]
    assert predict_ms[0] > predict_ms[1] > 0  # refreshing every step predicts about 8× as often
