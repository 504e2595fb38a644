"""Table 4 end to end on one small test demo: every row on the same demo, speeds, the table and its files."""

from __future__ import annotations

import csv

import pytest
import torch

from dexfuture.cli import main
from dexfuture.eval.table4 import planner_rows
from dexfuture.models.world_model import WorldModel, WorldModelConfig, save_world_model
from tests.world_model_fixtures import tiny_demos


def test_rows_follow_the_paper():
    names = [r.name for r in planner_rows((1, 16), (1,))]
    assert names[:4] == ["DexWM (GT target, Finetune + Horizon 1)", "DexWM (GT target, No-finetune + Horizon 1)",
                         "DexWM (GT target, Finetune + Horizon 16)", "DexWM (GT target, No-finetune + Horizon 16)"]
    assert names[4:] == ["Simulator CEM (GT target, Horizon 1)", "PD floor, planner's action space (GT target)"]
    assert all("Finetune +" not in n for n in [r.name for r in planner_rows((1,), (), finetuned=False)])
    prior = [r for r in planner_rows((1, 16), (1,), goal_prior=0.1) if r.prior == "goal"]
    assert [(r.name, r.goal_horizon, r.init_std) for r in prior] == [
        ("DexWM (GT target, Finetune + Horizon 1, goal-command prior)", 1, 0.1),
        ("Simulator CEM (GT target, Horizon 1, goal-command prior)", 1, 0.1)]


@pytest.mark.slow
def test_eval_table4_end_to_end(tmp_path, capsys):
    demos = tiny_demos(tmp_path / "test", per_task=1, seed=1000)
    torch.manual_seed(0)
    wm = save_world_model(WorldModel(WorldModelConfig(hidden_dim=16, num_layers=1)), tmp_path / "wm",
                          meta={"train_seeds": {"pour_mug": [0]}})  # fmt: skip
    out = tmp_path / "t4"
    assert main(["eval", "table4", "--data", str(demos), "--tasks", "cut_bread", "--world-model", str(wm),
                 "--world-model-finetuned", str(wm), "--goal-horizons", "1", "--simulator-horizons", "1",
                 "--cem-samples", "6", "--cem-iterations", "1", "--episodes", "1", "--speed-steps", "2",
                 "--min-episodes-per-task", "1", "--out", str(out)]) == 0  # fmt: skip
    table = (out / "table4.md").read_text()
    for row in ("DexWM (GT target, Finetune + Horizon 1)", "DexWM (GT target, No-finetune + Horizon 1)",
                "Simulator CEM (GT target, Horizon 1)", "PD floor, planner's action space (GT target)",
                "DexFuture (Pred target, Horizon 16)", "per-link transformer (demo target)"):
        assert f"| {row} |" in table
    assert "speed ÷ reference" in table and "6 samples" in table
    with open(out / "summary.csv") as f:
        records = [r for r in csv.DictReader(f) if r["task"] == "all"]
    assert len(records) == 6 and all(float(r["hz"]) > 0 and int(r["episodes"]) == 1 for r in records)
    floor = next(r for r in records if r["method"].startswith("PD floor"))
    assert float(floor["steps"]) > 50  # the floor's command through the planner's space tracks the demo
