"""CLI: flags generated from the command configs, one-line errors before any work, and end-to-end: generate a
tiny dataset, read it back, render sheet + video, run the floor, train, evaluate, compare."""

import argparse
import dataclasses
import json
import shutil
import time

import numpy as np
import pytest
import torch

from dexfuture.assets import bundled_policies, bundled_policy, bundled_predictors
from dexfuture.cli import commands, main
from dexfuture.data.demos.base import record_demo
from dexfuture.data.demos.generate import make_demo, scene_config
from dexfuture.data.io import DemoDataset
from dexfuture.eval.tables import comparison_markdown
from dexfuture.models.checkpoint import load_policy
from dexfuture.spec.layout import ACTION_DIM, OBS_DIMS
from dexfuture.targets import TARGET_DIM, Reference, TargetBuilder


@pytest.fixture(scope="module")
def tiny_dataset(tmp_path_factory):
    out = tmp_path_factory.mktemp("ds") / "demos"
    assert main(["demos", "generate", "--tasks", "cut_bread", "--per-task", "2", "--image-size", "64",
                 "--out", str(out)]) == 0  # fmt: skip
    return out


def test_generated_dataset_round_trip(tiny_dataset):
    ds = DemoDataset(tiny_dataset)
    ds.verify()
    assert ds.num_episodes == 2 and ds.has_images
    ep = ds.episode(1)
    scene, demo = make_demo("cut_bread", 1, scene_config(64))
    frames, _, _ = record_demo(scene, demo)
    for key in ("wrist_pos", "link_pos", "link_uv", "entity_quat", "tip_entity_dist"):
        np.testing.assert_array_equal(ep[key], frames[key])
    assert ep["rgb"].shape == (demo.num_frames, 64, 64, 3)
    # the dataset frames compose a 900-D target against themselves: all deltas vanish
    ref = Reference.from_frames({k: ep[k][:10] for k in ep})
    target = TargetBuilder(*scene.hands).build(ref, ref, ep["entity_bps"][[0, 1]])
    assert target.shape == (10, TARGET_DIM) and np.all(np.isfinite(target))


def test_sheet_video_floor(tiny_dataset, tmp_path, capsys):
    assert main(["demos", "sheet", "--data", str(tiny_dataset), "--out", str(tmp_path / "s.png")]) == 0
    assert (tmp_path / "s.png").stat().st_size > 1000
    assert main(["demos", "video", "--data", str(tiny_dataset), "--out", str(tmp_path / "v.mp4")]) == 0
    assert (tmp_path / "v.mp4").stat().st_size > 1000
    assert main(["floor", "--data", str(tiny_dataset), "--split", "all", "--csv", str(tmp_path / "f.csv")]) == 0
    out = capsys.readouterr().out
    assert "| cut_bread | 2 |" in out and (tmp_path / "f.csv").exists()
    # the floor with its flexion targets closed by 0.05 rad: labelled, and a different replay
    squeezed = ["floor", "--data", str(tiny_dataset), "--split", "all", "--grasp-squeeze", "0.05"]
    assert main([*squeezed, "--csv", str(tmp_path / "g.csv")]) == 0
    assert "PD floor, grasp squeeze 0.05 rad" in capsys.readouterr().out
    plain, tight = ((tmp_path / f).read_text().splitlines() for f in ("f.csv", "g.csv"))
    assert plain[0] == tight[0] and plain[1:] != tight[1:]


def test_train_and_eval_on_the_warp_backend(tiny_dataset, tmp_path, capsys):
    """`--backend mjwarp` trains and evaluates through the same commands (Warp's CPU device here); the policy
    folder names no engine (backend c: the evaluator picks its own)."""
    pytest.importorskip("mujoco_warp")
    run = tmp_path / "run"
    argv = ["train", "policy", "--data", str(tiny_dataset), "--arch", "mlp", "--out", str(run), "--iterations", "1",
            "--num-envs", "2", "--horizon", "4", "--minibatch", "8", "--backend", "mjwarp"]  # fmt: skip
    assert main(argv) == 0
    policy_dir = run / (run / "latest").read_text().strip() / "policy"
    assert json.loads((policy_dir / "tracking.json").read_text())["env"]["backend"] == "c"
    assert json.loads((run / "config.json").read_text())["env"]["backend"] == "mjwarp"
    assert main(["eval", "policy", "--ckpt", str(run), "--data", str(tiny_dataset), "--split", "all", "--episodes",
                 "1", "--allow-train-seeds", "--backend", "mjwarp"]) == 0  # fmt: skip
    assert "| cut_bread | 1 |" in capsys.readouterr().out


TRAIN_X = ["train", "policy", "--data", "/tmp/x", "--out", "/tmp/x/r"]


@pytest.mark.parametrize(
    "argv, needle",
    [
        (["demos", "generate", "--tasks", "nope", "--out", "/tmp/x"], "unknown task 'nope'"),
        (["demos", "generate", "--per-task", "0", "--out", "/tmp/x"], "--per-task"),
        (["floor", "--data", "/definitely/missing"], "dataset directory not found"),
        (["demos", "video", "--data", "/definitely/missing", "--out", "/tmp/v.mp4"], "not found"),
        (["eval", "policy", "--ckpt", "bundled:nope", "--data", "/tmp/x"], "bundled:nope: no such bundled policy"),
        ([*TRAIN_X, "--final-max-log-std", "-3"], "need --anneal START,END"),
        ([*TRAIN_X, "--anneal", "5", "--final-max-log-std", "-3"], "expected START,END"),
        ([*TRAIN_X, "--anneal", "9,3", "--final-max-log-std", "-3"], "start < end"),
        ([*TRAIN_X, "--anneal", "1,3"], "give --final-max-log-std"),
    ],
)
def test_bad_input_is_one_clear_line(argv, needle, capsys):
    assert main(argv) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("dexfuture: error:") and needle in err and "\n" not in err


@pytest.mark.slow
def test_train_then_eval_policy_cli(tiny_dataset, tmp_path, capsys):
    run = tmp_path / "run"
    argv = ["train", "policy", "--data", str(tiny_dataset), "--arch", "mlp", "--target", "demo", "--out", str(run)]
    argv += ["--iterations", "1", "--num-envs", "2", "--horizon", "8", "--minibatch", "8", "--wrist-action", "pose",
             "--init-log-std", "-2", "--contact-reward", "3", "--task-reward", "2", "--init-log-std-fingers", "-4",
             "--action-l2", "0.5", "--grasp-squeeze", "0.01",
             "--train-contact-margin", "0.03", "--anneal", "0,1", "--final-max-log-std", "-2.5",
             "--final-train-contact-margin", "0.01"]  # fmt: skip
    assert main(argv) == 0
    assert (run / "latest").is_file() and (run / "metrics.jsonl").is_file()
    reward = json.loads((run / "config.json").read_text())["env"]["reward"]
    assert reward == {"contact_kept": [3.0, 150.0], "task_event": 2.0, "action_l2": 0.5}
    assert {"reward/contact_kept", "reward/task_event"} <= set(json.loads((run / "metrics.jsonl").read_text()))
    policy_cfg = json.loads((run / (run / "latest").read_text().strip() / "policy" / "config.json").read_text())
    assert policy_cfg["init_log_std"] == -2.0 and policy_cfg["init_log_std_fingers"] == -4.0
    tracking = json.loads((run / (run / "latest").read_text().strip() / "policy" / "tracking.json").read_text())
    assert tracking["env"]["grasp_squeeze"] == 0.01  # evaluation drives with the squeeze it trained with
    anneal = json.loads((run / "config.json").read_text())["anneal"]
    assert anneal == {"start": 0, "end": 1, "final_max_log_std": -2.5, "final_contact_margin_m": 0.01}
    first = json.loads((run / "metrics.jsonl").read_text().splitlines()[0])
    assert first["anneal/max_log_std"] == -2.0 and first["anneal/contact_margin_m"] == 0.03
    out = tmp_path / "eval"
    evaluate = ["eval", "policy", "--ckpt", str(run), "--data", str(tiny_dataset), "--split", "all", "--episodes", "1"]
    # the run trained on both demos (seeds 0 and 1 are training demos) and its checkpoint says so
    assert main(evaluate) == 2
    err = capsys.readouterr().err
    assert f"policy {run} trained on 1 of the evaluated demos (cut_bread seed 0)" in err
    assert main([*evaluate, "--out", str(out), "--allow-train-seeds"]) == 0
    text = capsys.readouterr().out
    assert "target=demo" in text and "| cut_bread | 1 |" in text and "WARNING: --allow-train-seeds" in text
    assert (out / "eval.csv").is_file() and (out / "videos" / "cut_bread.mp4").stat().st_size > 1000
    assert main(["eval", "policy", "--ckpt", str(tmp_path / "nothing"), "--data", str(tiny_dataset)]) == 2
    # the policy folder alone carries what eval needs (target + env settings it was trained with)
    policy_dir = run / (run / "latest").read_text().strip() / "policy"
    tracking = json.loads((policy_dir / "tracking.json").read_text())
    assert tracking["target"] == "demo" and tracking["env"]["wrist_action"] == "pose" and tracking["iteration"] == 1
    moved = tmp_path / "moved_policy"
    shutil.copytree(policy_dir, moved)
    assert main(["eval", "policy", "--ckpt", str(moved), "--data", str(tiny_dataset), "--split", "all",
                 "--episodes", "1", "--allow-train-seeds"]) == 0  # fmt: skip
    assert "target=demo" in capsys.readouterr().out
    table = tmp_path / "compare.md"
    cmp = tmp_path / "compare"
    assert main(["eval", "compare", "--data", str(tiny_dataset), "--policies", str(moved), "--split", "all",
                 "--episodes", "1", "--markdown", str(table), "--out", str(cmp), "--no-video",
                 "--allow-train-seeds"]) == 0  # fmt: skip
    lines = [line for line in table.read_text().splitlines() if line.startswith("| ")]
    assert lines[1].startswith("| PD floor | 1 |") and lines[2].startswith("| moved_policy | 1 |")
    assert (cmp / "summary.csv").is_file()
    assert (cmp / "moved_policy" / "eval.csv").is_file() and not (cmp / "moved_policy" / "videos").exists()


def test_bundled_policies_load_and_act():
    """Every policy shipped in the package loads from its folder alone and gives finite actions."""
    names = bundled_policies()
    assert {"linktf_demo", "linktf_none", "mlp_demo"} <= set(names)
    for name in names:
        folder = bundled_policy(name)
        policy = load_policy(folder)
        tracking = json.loads((folder / "tracking.json").read_text())
        assert tracking["target"] in ("demo", "none") and tracking["env_steps"] > 0
        assert (folder / "model.safetensors").stat().st_size < 10 * 2**20  # < 10 MB each
        obs = {k: torch.zeros(3, d) for k, d in OBS_DIMS.items()}
        action = policy.act(obs, deterministic=True)
        assert action.shape == (3, ACTION_DIM) and torch.isfinite(action).all()


def test_comparison_table_has_a_row_per_method_and_a_column_per_task():
    rows = {
        "a": [dict(task="t1", episode=0, success=True, E_t=1.0, E_r=2.0, E_j=0.5, E_ft=1.0, steps=10),
              dict(task="t2", episode=1, success=False, E_t=3.0, E_r=4.0, E_j=0.5, E_ft=1.0, steps=5)],
        "b": [dict(task="t1", episode=0, success=False, E_t=1.0, E_r=2.0, E_j=0.5, E_ft=1.0, steps=10)],
    }  # fmt: skip
    table = [line for line in comparison_markdown(rows).splitlines() if line.startswith("|")]
    assert table[0].endswith("| t1 | t2 |") and len(table) == 4
    assert table[2].startswith("| a | 2 | 50.0 [9.5, 90.5] | 2.00 [") and table[2].endswith("| 100 | 0 |")
    assert table[3].startswith("| b | 1 | 0.0 [0.0, 79.3] | 1.00 |") and table[3].endswith("| 0 | – |")


def test_compare_labels_checkpoint_folders_by_run_and_keeps_them_unique():
    from dexfuture.cli import _policy_label

    a = "/r/linktf_demo/checkpoints/iter_000350/policy"
    assert _policy_label(a, {}) == "linktf_demo@iter_000350"
    assert _policy_label("/r/linktf_none/checkpoints/iter_000060/policy", {"linktf_demo@iter_000350": []}) == (
        "linktf_none@iter_000060"
    )
    assert _policy_label(a, {"linktf_demo@iter_000350": []}) == "linktf_demo@iter_000350 (2)"
    assert _policy_label("bundled:mlp_demo", {}) == "mlp_demo"


# every subcommand's flags as users had them before the CLI was generated from configs (in --help order);
# renaming one breaks scripts and docs, so a change here must be deliberate
FLAGS = {
    ("tasks",): ["--data"],  # issue 16: list a converted dataset's tasks
    ("data", "convert-oakink2"): ["--root", "--mano", "--tasks", "--out", "--camera", "--split", "--no-rgb",
                                  "--image-size", "--overwrite", "--mano-origin"],  # issue 16
    ("demos", "generate"): ["--tasks", "--per-task", "--seed", "--out", "--no-rgb", "--image-size", "--overwrite",
                            "--workers"],
    ("demos", "video"): ["--data", "--episode", "--out"],
    ("demos", "sheet"): ["--data", "--out"],
    ("demos", "check"): ["--tasks", "--seeds"],
    ("floor",): ["--data", "--split", "--max-episodes-per-task", "--csv", "--markdown",
                 "--min-episodes-per-task",  # added with the evaluation protocol (issue 12)
                 "--grasp-squeeze"],  # session 21
    ("train", "policy"): ["--data", "--target", "--arch", "--tasks", "--out", "--iterations", "--num-envs",
                          "--horizon", "--minibatch", "--seed", "--checkpoint-every", "--no-resume", "--wrist-action",
                          "--action-base", "--thresholds", "--first-frame-start", "--task-sampling",
                          "--judge-timing",  # added with time-aligned judging (issue 14)
                          "--pace-reward",  # session 16
                          "--contact-reward", "--contact-rate", "--task-reward",  # session 20 (issue 12)
                          "--grasp-squeeze", "--action-l2",  # session 21
                          "--train-contact-margin",  # session 17
                          "--epochs",
                          "--lr", "--kl-target", "--max-log-std", "--anchor", "--init-log-std",
                          "--anneal", "--final-max-log-std", "--final-train-contact-margin",
                          "--init-log-std-fingers",  # session 21 (issue 12)
                          "--critic", "--torch-threads",
                          "--precision", "--retain-memory",  # the last two added with bf16 training
                          "--predictors", "--predictor-role", "--predictor-inputs", "--refresh-stride",
                          "--init-policy",  # these with the hierarchy (issue 14)
                          "--backend"],  # the MuJoCo Warp backend (issue 17)
    ("train", "average"): ["--run", "--first", "--last", "--out"],
    ("train", "predictor"): ["--data", "--out", "--tasks", "--split", "--encoder", "--encoder-weights", "--no-vision",
                             "--vision-dropout", "--horizons", "--history", "--start-frames", "--start-share",
                             "--clock-steps",
                             "--train-horizons", "--closed-loop", "--closed-loop-share",  # session 16 (issue 14)
                             "--steps", "--batch-size", "--lr",
                             "--warmup-steps", "--seed", "--checkpoint-every", "--precision", "--hidden-dim",
                             "--num-layers", "--torch-threads", "--no-resume"],
    ("train", "export-predictor"): ["--predictor", "--out"],
    ("train", "dagger"): ["--run", "--rounds", "--steps-per-round", "--share", "--driver", "--env-from", "--thresholds",
                          "--refresh-stride", "--max-steps", "--lr"],  # closed-loop predictor training (issue 14)
    ("eval", "predictor"): ["--data", "--predictors", "--ablations", "--train-data", "--tasks", "--stride", "--out",
                            "--allow-train-seeds"],
    ("eval", "predictor-horizons"): ["--data", "--predictors", "--stride", "--out", "--allow-train-seeds"],
    ("eval", "policy"): ["--ckpt", "--data", "--target", "--tasks", "--split", "--episodes", "--out", "--no-video",
                         "--min-episodes-per-task", "--allow-train-seeds",  # these two: evaluation protocol
                         "--backend"],  # issue 17
    ("eval", "compare"): ["--data", "--policies", "--split", "--episodes", "--out", "--markdown", "--no-video",
                          "--min-episodes-per-task", "--allow-train-seeds",  # these two: evaluation protocol
                          "--floor-grasp-squeeze"],  # session 21
    ("eval", "table1"): ["--data", "--predictors", "--mlp", "--linktf", "--linktf-none", "--dexfuture", "--roles",
                         "--split", "--episodes", "--refresh-stride", "--predictor-inputs", "--out", "--video",
                         "--timing", "--async-predictor", "--forecast-delay", "--min-episodes-per-task",
                         "--allow-train-seeds"],
    ("eval", "refresh-strides"): ["--data", "--predictors", "--policy", "--role", "--strides", "--split",
                                  "--episodes", "--out", "--min-episodes-per-task", "--allow-train-seeds"],
    ("run",): ["--out", "--per-task", "--image-size", "--eval-per-task"],
    ("data", "record-transitions"): ["--data", "--out", "--tasks", "--split", "--driver", "--noise-levels",
                                     "--noise-rho", "--rollouts-per-demo", "--num-envs", "--seed", "--overwrite"],
    ("train", "world-model"): ["--data", "--out", "--tasks", "--init", "--steps", "--batch-size", "--unroll", "--lr",
                               "--warmup-steps", "--val-fraction", "--checkpoint-every", "--seed", "--hidden-dim",
                               "--num-layers", "--num-heads", "--torch-threads", "--no-resume"],
    ("eval", "table4"): ["--data", "--tasks", "--world-model", "--world-model-finetuned", "--goal-horizons",
                         "--simulator-horizons", "--budget", "--cem-samples", "--cem-iterations", "--goal-prior-std",
                         "--policy",
                         "--predictors", "--refresh-stride", "--split", "--episodes", "--speed-steps", "--num-envs",
                         "--seed", "--out", "--min-episodes-per-task", "--allow-train-seeds"],
}  # fmt: skip
REQUIRED = {"--out": {("demos", "generate"), ("demos", "video"), ("demos", "sheet"), ("train", "policy"),
                    ("data", "convert-oakink2"),
                    ("train", "average"), ("train", "predictor"), ("train", "export-predictor"),
                    ("eval", "predictor"), ("eval", "predictor-horizons"), ("eval", "table1"),
                    ("eval", "refresh-strides"), ("data", "record-transitions"), ("train", "world-model"),
                    ("eval", "table4")},
            "--world-model": {("eval", "table4")},
            "--predictors": {("eval", "predictor"), ("eval", "predictor-horizons"), ("eval", "table1"),
                             ("eval", "refresh-strides")},
            "--predictor": {("train", "export-predictor")},
            "--data": {k for k in FLAGS if "--data" in FLAGS[k]} - {("tasks",)}, "--ckpt": {("eval", "policy")},
            "--root": {("data", "convert-oakink2")}, "--mano": {("data", "convert-oakink2")},
            "--tasks": {("data", "convert-oakink2")},
            "--policies": {("eval", "compare")}, "--run": {("train", "average"), ("train", "dagger")},
            "--first": {("train", "average")},
            "--last": {("train", "average")}}  # fmt: skip
CHOICES = {"--split": ["train", "heldout", "all"],
           (("data", "convert-oakink2"), "--split"): ["train", "heldout"], "--mano-origin": ["wrist", "model"],
           "--target": ["demo", "none"], "--arch": ["linktf", "mlp"],
           "--wrist-action": ["pose", "force"], "--action-base": ["target", "current"],
           "--thresholds": ["train", "test"], "--task-sampling": ["uniform", "failure"],
           "--precision": ["fp32", "bf16"], (("train", "predictor"), "--precision"): ["auto", "fp32", "bf16"],
           "--critic": ["mlp", "token"],
           "--horizons": ["h8", "h16", "h24"], "--predictor-role": ["seen", "unseen"],
           "--predictor-inputs": ["demo", "live"], (("eval", "table1"), "--predictor-inputs"): ["live", "demo"],
           (("train", "policy"), "--target"): ["demo", "none", "predicted", "demo_reanchored"],
           "--role": ["unseen", "seen"],
           "--timing": ["clock", "aligned"], "--judge-timing": ["clock", "aligned"],
           "--budget": ["paper", "dexwm"], "--backend": ["c", "mjwarp"]}  # fmt: skip


def _leaf_parsers(parser, path=()):
    subs = [a for a in parser._actions if isinstance(a, argparse._SubParsersAction)]
    if not subs:
        yield path, parser
        return
    for name, sub in subs[0].choices.items():
        yield from _leaf_parsers(sub, (*path, name))


def test_flags_choices_and_required_match_the_recorded_cli():
    from dexfuture.cli import build_parser

    leaves = dict(_leaf_parsers(build_parser()))
    assert set(leaves) == set(FLAGS) == set(commands.COMMANDS)
    for path, parser in leaves.items():
        actions = [a for a in parser._actions if not isinstance(a, argparse._HelpAction)]
        assert [a.option_strings[0] for a in actions] == FLAGS[path], path
        for a in actions:
            flag = a.option_strings[0]
            assert a.required == (path in REQUIRED.get(flag, ())), (path, flag)
            assert a.choices == CHOICES.get((path, flag), CHOICES.get(flag)), (path, flag)


@pytest.mark.parametrize("path", list(FLAGS), ids=" ".join)
def test_every_subcommand_has_help(path, capsys):
    with pytest.raises(SystemExit) as exit_:
        main([*path, "--help"])
    assert exit_.value.code == 0
    text = capsys.readouterr().out
    assert text.startswith(f"usage: dexfuture {' '.join(path)}") and all(flag in text for flag in FLAGS[path])


def test_cli_defaults_agree_with_the_library_configs():
    """The CLI configs build the library's configs; their shared defaults must not drift apart."""
    from dexfuture.cli import EvalPolicyCommand, GenerateCommand, TrainPolicyCommand
    from dexfuture.data.demos.generate import GenerateConfig
    from dexfuture.eval.rollout import EvalConfig
    from dexfuture.sim.env import EnvConfig
    from dexfuture.train.ppo.algorithm import PPOHyperParams
    from dexfuture.train.ppo.runner import TrainConfig

    def defaults(cls):
        return {f.name: f.default for f in dataclasses.fields(cls) if f.default is not dataclasses.MISSING}

    gen, train = defaults(GenerateCommand), defaults(TrainPolicyCommand)
    for lib in (GenerateConfig, TrainConfig, PPOHyperParams, EnvConfig):
        lib_defaults = defaults(lib)
        cli = gen if lib is GenerateConfig else train
        shared = set(cli) & set(lib_defaults) - {"tasks", "num_envs" if lib is EnvConfig else ""}
        assert shared and {k: cli[k] for k in shared} == {k: lib_defaults[k] for k in shared}, lib.__name__
    assert GenerateConfig().render is not GenerateCommand.__dataclass_fields__["no_rgb"].default
    assert EvalPolicyCommand.__dataclass_fields__["episodes"].default == EvalConfig().episodes_per_task


@pytest.mark.parametrize(
    "argv, needle",
    [
        (["demos", "generate", "--per-task", "-1"], "--per-task must be ≥ 1, got -1"),
        (["demos", "generate", "--image-size", "16"], "--image-size must be in [32, 1024], got 16"),
        (["demos", "generate", "--workers", "0"], "--workers must be ≥ 1"),
        (["demos", "generate", "--seed", "-3"], "--seed must be ≥ 0"),
        (["demos", "video", "--data", "D", "--out", "V", "--episode", "-1"], "--episode must be ≥ 0"),
        (["demos", "check", "--seeds", "0"], "--seeds must be ≥ 1"),
        (["floor", "--data", "D", "--max-episodes-per-task", "-1"], "--max-episodes-per-task must be ≥ 0"),
        *[(["train", "policy", "--data", "D", f"--{flag}", "0"], f"--{flag} must be ≥ 1, got 0")
          for flag in ("iterations", "num-envs", "horizon", "minibatch", "epochs", "checkpoint-every")],
        (["train", "policy", "--data", "D", "--num-envs", "-4"], "--num-envs must be ≥ 1, got -4"),
        (["train", "policy", "--data", "D", "--first-frame-start", "1.5"], "--first-frame-start must be in"),
        (["train", "policy", "--data", "D", "--lr", "0"], "--lr must be > 0"),
        (["eval", "policy", "--ckpt", "C", "--data", "D", "--episodes", "-1"], "--episodes must be ≥ 1, got -1"),
        (["eval", "policy", "--ckpt", "C", "--data", "D", "--episodes", "0"], "--episodes must be ≥ 1, got 0"),
        (["eval", "compare", "--data", "D", "--policies", "bundled:mlp_demo", "--episodes", "0"], "--episodes"),
        (["eval", "compare", "--data", "D", "--policies", ","], "--policies: give at least one policy"),
        (["run", "--per-task", "0"], "--per-task must be ≥ 1"),
        (["run", "--image-size", "2000"], "--image-size must be in"),
        (["run", "--eval-per-task", "-1"], "--eval-per-task must be ≥ 0"),
        (["floor", "--data", "D", "--split", "test"], "argument --split: invalid choice: 'test'"),
        (["demos", "check", "--seeds", "x"], "argument --seeds: invalid int value: 'x'"),
        (["demos", "check", "--episodes", "3"], "unrecognized arguments: --episodes 3"),
        (["floor"], "the following arguments are required: --data"),
    ],
)  # fmt: skip
def test_bad_values_fail_in_one_line_before_any_work(argv, needle, tmp_path, monkeypatch, capsys):
    def no_work(cfg):
        raise AssertionError(f"ran {type(cfg).__name__} despite a bad flag")

    for path, (config_cls, _) in commands.COMMANDS.items():
        monkeypatch.setitem(commands.COMMANDS, path, (config_cls, no_work))
    if argv[:2] in (["demos", "generate"], ["train", "policy"], ["run"]):
        argv = [*argv, "--out", str(tmp_path / "out")]
    assert main(argv) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("dexfuture: error:") and needle in err and "\n" not in err
    assert not (tmp_path / "out").exists()


def test_configs_check_their_bounds_when_built_in_code_too(tmp_path):
    from dexfuture.cli import EvalCompareCommand, GenerateCommand

    with pytest.raises(ValueError, match="--per-task must be ≥ 1, got 0"):
        GenerateCommand(out=tmp_path, per_task=0)
    with pytest.raises(ValueError, match="--policies"):
        EvalCompareCommand(data=tmp_path, policies=())
    with pytest.raises(dataclasses.FrozenInstanceError):
        GenerateCommand(out=tmp_path).per_task = 3


def test_compare_checks_every_policy_and_the_dataset_before_evaluating(tiny_dataset, tmp_path, monkeypatch,
                                                                          capsys):  # fmt: skip
    evaluated = []
    monkeypatch.setattr(commands, "floor", lambda cfg: evaluated.append(cfg) or [])
    monkeypatch.setattr(commands, "eval_policy", lambda cfg: evaluated.append(cfg) or [])
    half = tmp_path / "half_policy"  # a folder with config.json but no weights
    half.mkdir()
    shutil.copy(bundled_policy("mlp_demo") / "config.json", half / "config.json")
    cases = [
        (tiny_dataset, f"bundled:linktf_demo,{tmp_path / 'nothing'},bundled:mlp_demo", "nothing: not a policy"),
        (tiny_dataset, f"bundled:linktf_demo,bundled:mlp_demo,{half}", "(no model.safetensors)"),
        (tiny_dataset, "bundled:linktf_demo,bundled:nope", "bundled:nope: no such bundled policy"),
        (tmp_path / "no_dataset", "bundled:linktf_demo,bundled:mlp_demo", "dataset directory not found"),
    ]
    for data, policies, needle in cases:
        t0 = time.perf_counter()
        assert main(["eval", "compare", "--data", str(data), "--policies", policies, "--split", "all"]) == 2
        assert time.perf_counter() - t0 < 5.0  # nothing was rolled out
        err = capsys.readouterr().err.strip()
        assert err.startswith("dexfuture: error:") and needle in err and "\n" not in err
    assert evaluated == []
    # all good (mlp_demo trained on these seeds: allowed here): the floor first, then each policy, same split and count
    assert main(["eval", "compare", "--data", str(tiny_dataset), "--policies", "bundled:mlp_demo,bundled:mlp_demo",
                 "--split", "all", "--episodes", "1", "--allow-train-seeds"]) == 0  # fmt: skip
    assert [type(c).__name__ for c in evaluated] == ["FloorCommand", "EvalPolicyCommand", "EvalPolicyCommand"]
    floor_cfg, *policy_cfgs = evaluated
    assert (floor_cfg.split, floor_cfg.max_episodes_per_task) == ("all", 1)
    assert [(c.ckpt, c.split, c.episodes) for c in policy_cfgs] == [("bundled:mlp_demo", "all", 1)] * 2
    # the protocol settings reach every step
    evaluated.clear()
    assert main(["eval", "compare", "--data", str(tiny_dataset), "--policies", "bundled:mlp_demo", "--split", "all",
                 "--episodes", "1", "--min-episodes-per-task", "1", "--allow-train-seeds"]) == 0  # fmt: skip
    assert [c.min_episodes_per_task for c in evaluated] == [1, 1] and evaluated[1].allow_train_seeds


def test_run_calls_each_step_with_its_config(tmp_path, monkeypatch):
    """The main job is the other commands run with configs (never parsed argv); all steps stubbed."""
    from dexfuture.cli import RunCommand, run_main_job

    calls = []
    for name in ("generate", "sheet", "video", "floor", "eval_table1"):
        monkeypatch.setattr(commands, name, lambda cfg, name=name: calls.append((name, cfg)))
    assert run_main_job(RunCommand(out=tmp_path, per_task=3, image_size=64, eval_per_task=2)) == tmp_path
    names = [name for name, _ in calls]
    assert names == ["generate", "sheet", "video", "floor", "generate", "eval_table1"]
    demos, _, _, floor_cfg, fresh, table1 = (cfg for _, cfg in calls)
    assert (demos.per_task, demos.image_size, demos.out, demos.no_rgb) == (3, 64, tmp_path / "demos", False)
    assert (floor_cfg.split, floor_cfg.csv) == ("all", tmp_path / "floor.csv")
    # the policies' demos: seeds no shipped policy trained or was picked on (they trained on 0–39), all of them
    assert (fresh.per_task, fresh.seed, fresh.no_rgb, fresh.out) == (2, 2000, True, tmp_path / "eval_demos")
    # Table 1 of the bundled models on them: every task by the fold predictor that never saw it
    assert (table1.mlp, table1.linktf, table1.linktf_none) == ("bundled:mlp_demo", "bundled:linktf_demo",
                                                               "bundled:linktf_none")  # fmt: skip
    assert table1.predictors == tuple(f"bundled:{n}" for n in bundled_predictors()) and table1.roles == "unseen"
    assert table1.episodes == 2 and table1.split == "all" and table1.data == fresh.out
    assert table1.dexfuture == ("bundled:dexfuture" if "dexfuture" in bundled_policies() else None)
    calls.clear()
    run_main_job(RunCommand(out=tmp_path, eval_per_task=0))
    assert [name for name, _ in calls] == ["generate", "sheet", "video", "floor"]


def test_grasp_squeeze_flags_default_to_the_suites():
    from dexfuture.cli import configs
    from dexfuture.sim.physics import GRASP_SQUEEZE

    for cls, name in ((configs.FloorCommand, "grasp_squeeze"), (configs.TrainPolicyCommand, "grasp_squeeze"),
                      (configs.EvalCompareCommand, "floor_grasp_squeeze")):  # fmt: skip
        assert cls.__dataclass_fields__[name].default == GRASP_SQUEEZE
