"""End-to-end: CLI generates a tiny dataset, reads it back, renders sheet + video, runs the floor."""

import numpy as np
import pytest

from dexfuture.cli import main
from dexfuture.data.dataset import DemoDataset
from dexfuture.data.demos.base import record_demo
from dexfuture.data.demos.generate import make_demo, scene_config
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
    ],
)
def test_bad_input_is_one_clear_line(argv, needle, capsys):
    assert main(argv) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("dexfuture: error:") and needle in err and "\n" not in err


def test_train_then_eval_policy_cli(tiny_dataset, tmp_path, capsys):
    run = tmp_path / "run"
    argv = ["train", "policy", "--data", str(tiny_dataset), "--arch", "mlp", "--target", "demo", "--out", str(run)]
    argv += ["--iterations", "1", "--num-envs", "2", "--horizon", "8", "--minibatch", "8", "--wrist-action", "pose"]
    assert main(argv) == 0
    assert (run / "latest").is_file() and (run / "metrics.jsonl").is_file()
    out = tmp_path / "eval"
    assert main(["eval", "policy", "--ckpt", str(run), "--data", str(tiny_dataset), "--split", "all",
                 "--episodes", "1", "--out", str(out)]) == 0  # fmt: skip
    text = capsys.readouterr().out
    assert "target=demo" in text and "| cut_bread | 1 |" in text
    assert (out / "eval.csv").is_file() and (out / "videos" / "cut_bread.mp4").stat().st_size > 1000
    assert main(["eval", "policy", "--ckpt", str(tmp_path / "nothing"), "--data", str(tiny_dataset)]) == 2
