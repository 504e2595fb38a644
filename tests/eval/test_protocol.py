"""Evaluation protocol: one episode set for the floor and every policy, a warning below the protocol's episode
count, and no policy scored on a demo seed its checkpoint says it trained on (unless allowed, and then said)."""

import csv
import json
import shutil

import pytest
import torch

from dexfuture.assets import bundled_policy
from dexfuture.cli import EvalCompareCommand, EvalPolicyCommand, FloorCommand, commands, main
from dexfuture.cli import configs as cli_configs
from dexfuture.eval.protocol import (
    PROTOCOL_EPISODES_PER_TASK,
    check_train_seeds,
    count_per_task,
    demo_seeds,
    episode_count_notes,
    select_episodes,
)
from dexfuture.models.checkpoint import load_checkpoint

EPISODES = [
    {"task": "b", "seed": 0}, {"task": "a", "seed": 0}, {"task": "b", "seed": 1}, {"task": "a", "seed": 1},
    {"task": "b", "seed": 2}, {"task": "a"}, {"task": "a", "seed": -1},
]  # fmt: skip


def test_select_takes_the_first_n_of_every_task_in_dataset_order():
    assert select_episodes(EPISODES, range(7), per_task=2) == [0, 1, 2, 3]
    assert select_episodes(EPISODES, [6, 4, 3, 2], per_task=1) == [6, 4]
    assert select_episodes(EPISODES, range(7)) == list(range(7))  # 0 = all
    assert count_per_task(EPISODES, range(5)) == {"a": 2, "b": 3}
    # a demo without a seed (a converted recording) has no procedural twin to clash with
    assert demo_seeds(EPISODES, range(7)) == {"a": {0, 1}, "b": {0, 1, 2}}


def test_fewer_episodes_than_the_protocol_get_a_warning_line():
    assert PROTOCOL_EPISODES_PER_TASK == 24 == cli_configs.PROTOCOL_EPISODES_PER_TASK
    for cls in (EvalCompareCommand, EvalPolicyCommand, FloorCommand):
        assert cls.__dataclass_fields__["min_episodes_per_task"].default == PROTOCOL_EPISODES_PER_TASK
    assert episode_count_notes({"a": 24, "b": 30}) == ["episodes per task: 24-30 over 2 tasks (protocol minimum 24)"]
    short = episode_count_notes({"a": 4, "b": 30})
    assert short[1] == "WARNING: fewer than 24 episodes per task (a): a smoke test, not the protocol result"
    assert "(every task)" in episode_count_notes({"a": 4, "b": 4})[1]
    explicit = episode_count_notes({"a": 4, "b": 4}, minimum=4)
    assert explicit == ["episodes per task: 4 over 2 tasks (minimum 4 set with --min-episodes-per-task; "
                        "the protocol's is 24)"]  # fmt: skip


def test_train_seed_overlap_fails_naming_policy_and_seeds():
    evaluated = {"cut_bread": {4, 9}, "pour_mug": {4}}
    with pytest.raises(ValueError) as err:
        check_train_seeds({"policy A": {"cut_bread": [0, 4, 9]}, "policy B": {"pour_mug": [4, 5]}, "policy C": {}},
                          evaluated, allow=False)  # fmt: skip
    msg = str(err.value)
    assert "\n" not in msg and "policy C" not in msg
    assert msg.startswith("policy A trained on 2 of the evaluated demos (cut_bread seeds 4, 9); "
                          "policy B trained on 1 of the evaluated demos (pour_mug seed 4): ")  # fmt: skip
    assert msg.endswith("or pass --allow-train-seeds")
    notes = check_train_seeds({"policy A": {"cut_bread": [4]}, "policy D": None}, evaluated, allow=True)
    assert notes == [
        "WARNING: --allow-train-seeds: policy A trained on 1 of the evaluated demos (cut_bread seed 4): "
        "not a held-out result",
        "WARNING: policy D records no training seeds (bundled or older checkpoint): not checked against the "
        "evaluated demos",
    ]
    assert check_train_seeds({"policy E": {"cut_bread": [0, 1, 2, 3]}}, evaluated, allow=False) == []
    assert check_train_seeds({"policy E": {"cut_bread": [0]}}, evaluated, allow=True) == [
        "--allow-train-seeds: policy E trained on none of the evaluated demos"
    ]


@pytest.fixture(scope="module")
def seeds_3_4(tmp_path_factory):
    """cut_bread seeds 3 (a training demo) and 4 (held out), no images."""
    out = tmp_path_factory.mktemp("ds") / "demos"
    assert main(["demos", "generate", "--tasks", "cut_bread", "--per-task", "2", "--seed", "3", "--no-rgb",
                 "--out", str(out)]) == 0  # fmt: skip
    return out


def _policy_trained_on(folder, seeds):
    """The bundled MLP policy, its tracking.json saying it trained on cut_bread ``seeds``."""
    shutil.copytree(bundled_policy("mlp_demo"), folder)
    tracking = json.loads((folder / "tracking.json").read_text())
    tracking["train_seeds"] = {"cut_bread": list(seeds)}
    (folder / "tracking.json").write_text(json.dumps(tracking))
    return folder


def _policy_without_record(folder):
    """The bundled MLP policy with no training-seed record (as an older checkpoint)."""
    shutil.copytree(bundled_policy("mlp_demo"), folder)
    tracking = json.loads((folder / "tracking.json").read_text())
    tracking.pop("train_seeds", None)
    (folder / "tracking.json").write_text(json.dumps(tracking))
    return folder


def test_eval_refuses_a_policy_on_its_training_seeds_before_any_rollout(seeds_3_4, tmp_path, monkeypatch, capsys):
    import dexfuture.eval.rollout

    def no_work(*args, **kwargs):
        raise AssertionError("evaluated despite the seed clash")

    monkeypatch.setattr(commands, "floor", no_work)
    monkeypatch.setattr(dexfuture.eval.rollout, "evaluate_policy", no_work)
    clash = _policy_trained_on(tmp_path / "clash", [0, 1, 2, 3, 4])
    assert load_checkpoint(clash).train_seeds == {"cut_bread": frozenset({0, 1, 2, 3, 4})}
    data = ["--data", str(seeds_3_4)]
    cases = [  # held out (default split): seed 4 only; all: seeds 3 and 4
        (["eval", "compare", *data, "--policies", f"bundled:mlp_demo,{clash}"], "1 of the evaluated demos "
                                                                                   "(cut_bread seed 4)"),
        (["eval", "policy", *data, "--ckpt", str(clash), "--split", "all"], "2 of the evaluated demos "
                                                                               "(cut_bread seeds 3, 4)"),
    ]  # fmt: skip
    for argv, seeds in cases:
        assert main(argv) == 2
        err = capsys.readouterr().err.strip()
        assert err.startswith(f"dexfuture: error: policy {clash} trained on {seeds}") and "\n" not in err
        assert err.endswith("or pass --allow-train-seeds")


def test_compare_below_the_protocol_warns_but_runs(seeds_3_4, tmp_path, monkeypatch, capsys):
    calls = []
    monkeypatch.setattr(commands, "floor", lambda cfg: calls.append(cfg) or [])
    monkeypatch.setattr(commands, "eval_policy", lambda cfg: calls.append(cfg) or [])
    old = _policy_without_record(tmp_path / "old")
    assert main(["eval", "compare", "--data", str(seeds_3_4), "--policies", str(old), "--split", "all",
                 "--episodes", "4"]) == 0  # fmt: skip
    out = capsys.readouterr().out
    assert "- episodes per task: 2 over 1 task (protocol minimum 24)" in out
    assert "- WARNING: fewer than 24 episodes per task (every task): a smoke test, not the protocol result" in out
    assert out.count(f"WARNING: policy {old} records no training seeds") == 1
    passed = [(c.min_episodes_per_task, getattr(c, "allow_train_seeds", None)) for c in calls]
    assert passed == [(24, None), (24, False)]  # the floor has no policy to check


@pytest.fixture()
def one_torch_thread():
    """Batch-1 policy steps: extra threads only contend with whatever else runs on the machine."""
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(threads)


def test_compare_with_allowed_train_seeds_pairs_every_method_on_the_same_episodes(seeds_3_4, tmp_path, capsys,
                                                                                   one_torch_thread):  # fmt: skip
    trained = _policy_trained_on(tmp_path / "trained", [0, 1, 2, 3, 4])
    old = _policy_without_record(tmp_path / "mlp_demo")
    md, out = tmp_path / "compare.md", tmp_path / "compare"
    assert main(["eval", "compare", "--data", str(seeds_3_4), "--policies", f"{trained},{old}",
                 "--min-episodes-per-task", "1", "--allow-train-seeds", "--markdown", str(md), "--out", str(out),
                 "--no-video"]) == 0  # fmt: skip
    capsys.readouterr()
    text = md.read_text()
    head = text.split("\n\n")[0]
    assert "- heldout demos of" in head and "(minimum 1 set with --min-episodes-per-task; the protocol's is 24)" in head
    assert "fewer than" not in head
    clash = f"- WARNING: --allow-train-seeds: policy {trained} trained on 1 of the evaluated demos (cut_bread seed 4)"
    assert clash in head and f"- WARNING: policy {old} records no training seeds" in head
    rows = [line for line in text.splitlines() if line.startswith("| ") and not line.startswith("| method")]
    assert [r.split(" | ")[0] for r in rows] == ["| PD floor", "| trained", "| mlp_demo"]
    for row in rows[1:]:  # one episode each: at most one discordant pair, p = 1
        cells = row.split(" | ")
        assert cells[1] == "1" and cells[3] in ("1.000 (0:0)", "1.000 (1:0)", "1.000 (0:1)"), row
    summary = list(csv.DictReader((out / "summary.csv").open()))
    assert [(r["method"], r["task"]) for r in summary] == [
        (m, t) for m in ("PD floor", "trained", "mlp_demo") for t in ("all", "cut_bread")
    ]
    assert all(r["vs"] == "PD floor" and r["p_mcnemar"] != "" for r in summary[2:])
    (episode,) = csv.DictReader((out / "trained" / "eval.csv").open())
    assert (episode["task"], episode["seed"], episode["episode"]) == ("cut_bread", "4", "1")
