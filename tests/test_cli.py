"""End-to-end: CLI generates a tiny dataset, reads it back, renders sheet + video, runs the floor."""

import json
import shutil

import numpy as np
import pytest
import torch

from dexfuture.assets import bundled_policies, bundled_policy
from dexfuture.cli import main
from dexfuture.data.dataset import DemoDataset
from dexfuture.data.demos.base import record_demo
from dexfuture.data.demos.generate import make_demo, scene_config
from dexfuture.eval.tables import comparison_markdown
from dexfuture.metrics import summarize
from dexfuture.models.policy import load_policy
from dexfuture.sim.env import ACTION_DIM, OBS_DIMS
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


@pytest.mark.parametrize(
    "argv, needle",
    [
        (["demos", "generate", "--tasks", "nope", "--out", "/tmp/x"], "unknown task 'nope'"),
        (["demos", "generate", "--per-task", "0", "--out", "/tmp/x"], "--per-task"),
        (["floor", "--data", "/definitely/missing"], "dataset directory not found"),
        (["demos", "video", "--data", "/definitely/missing", "--out", "/tmp/v.mp4"], "not found"),
        (["eval", "policy", "--ckpt", "bundled:nope", "--data", "/tmp/x"], "bundled:nope: no such bundled policy"),
    ],
)
def test_bad_input_is_one_clear_line(argv, needle, capsys):
    assert main(argv) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("dexfuture: error:") and needle in err and "\n" not in err


def test_train_then_eval_policy_cli(tiny_dataset, tmp_path, capsys):
    run = tmp_path / "run"
    argv = ["train", "policy", "--data", str(tiny_dataset), "--arch", "mlp", "--target", "demo", "--out", str(run)]
    argv += ["--iterations", "1", "--num-envs", "2", "--horizon", "8", "--minibatch", "8", "--wrist-action", "pose",
             "--init-log-std", "-2"]  # fmt: skip
    assert main(argv) == 0
    assert (run / "latest").is_file() and (run / "metrics.jsonl").is_file()
    policy_cfg = json.loads((run / (run / "latest").read_text().strip() / "policy" / "config.json").read_text())
    assert policy_cfg["init_log_std"] == -2.0
    out = tmp_path / "eval"
    assert main(["eval", "policy", "--ckpt", str(run), "--data", str(tiny_dataset), "--split", "all",
                 "--episodes", "1", "--out", str(out)]) == 0  # fmt: skip
    text = capsys.readouterr().out
    assert "target=demo" in text and "| cut_bread | 1 |" in text
    assert (out / "eval.csv").is_file() and (out / "videos" / "cut_bread.mp4").stat().st_size > 1000
    assert main(["eval", "policy", "--ckpt", str(tmp_path / "nothing"), "--data", str(tiny_dataset)]) == 2
    # the policy folder alone carries what eval needs (target + env settings it was trained with)
    policy_dir = run / (run / "latest").read_text().strip() / "policy"
    tracking = json.loads((policy_dir / "tracking.json").read_text())
    assert tracking["target"] == "demo" and tracking["env"]["wrist_action"] == "pose" and tracking["iteration"] == 1
    moved = tmp_path / "moved_policy"
    shutil.copytree(policy_dir, moved)
    assert main(["eval", "policy", "--ckpt", str(moved), "--data", str(tiny_dataset), "--split", "all",
                 "--episodes", "1"]) == 0  # fmt: skip
    assert "target=demo" in capsys.readouterr().out
    table = tmp_path / "compare.md"
    cmp = tmp_path / "compare"
    assert main(["eval", "compare", "--data", str(tiny_dataset), "--policies", str(moved), "--split", "all",
                 "--episodes", "1", "--markdown", str(table), "--out", str(cmp), "--no-video"]) == 0  # fmt: skip
    lines = table.read_text().splitlines()
    assert lines[2].startswith("| PD floor | 1 |") and lines[3].startswith("| moved_policy | 1 |")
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
        "a": [dict(task="t1", success=True, E_t=1.0, E_r=2.0, E_j=0.5, E_ft=1.0, steps=10),
              dict(task="t2", success=False, E_t=3.0, E_r=4.0, E_j=0.5, E_ft=1.0, steps=5)],
        "b": [dict(task="t1", success=False, E_t=1.0, E_r=2.0, E_j=0.5, E_ft=1.0, steps=10)],
    }  # fmt: skip
    table = comparison_markdown({k: summarize(v) for k, v in rows.items()}, rows).splitlines()
    assert table[0].endswith("| t1 | t2 |") and len(table) == 4
    assert table[2].startswith("| a | 2 | 50.0 | 2.00 |") and table[2].endswith("| 100 | 0 |")
    assert table[3].endswith("| 0 | – |")


def test_compare_labels_checkpoint_folders_by_run_and_keeps_them_unique():
    from dexfuture.cli import _policy_label

    a = "/r/linktf_demo/checkpoints/iter_000350/policy"
    assert _policy_label(a, {}) == "linktf_demo@iter_000350"
    assert _policy_label("/r/linktf_none/checkpoints/iter_000060/policy", {"linktf_demo@iter_000350": []}) == (
        "linktf_none@iter_000060"
    )
    assert _policy_label(a, {"linktf_demo@iter_000350": []}) == "linktf_demo@iter_000350 (2)"
    assert _policy_label("bundled:mlp_demo", {}) == "mlp_demo"
