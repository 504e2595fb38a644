"""Converting the OakInk2 fixture: round trip through the dataset reader, the retargeted hands against the
angles the fixture was made with, the camera, nothing half-written, the CLI, and the floor and a shipped
policy running on the converted episode."""

from __future__ import annotations

import numpy as np
import pytest
from oakink2_fixture import EGO_SERIAL, N_MOCAP, TOKEN

from dexfuture.cli import main
from dexfuture.data.io import DemoDataset
from dexfuture.data.oakink2.convert import ConvertConfig, convert
from dexfuture.data.oakink2.layout import OakInk2Error
from dexfuture.data.oakink2.retarget import kabsch
from dexfuture.data.tasks import get_task_info, register_recorded_tasks, registered_tasks

TIP_RESIDUAL_MM = 0.1  # inside the 2 mm: the fixture's motion is exactly representable (measured < 0.001)
ANGLE_ERROR_RAD = 0.01  # measured 0.0002 rad
SPAN = (24, 96)  # the interval of primitive 083f7@0 (fixture PROGRAM, first key)


def test_round_trip(converted):
    out, seconds = converted
    ds = DemoDataset(out)
    ds.verify()
    assert ds.fps == 60 and ds.num_episodes == 1 and ds.task_names == ["oakink2_083f7_0"]
    meta = ds.episodes[0]
    frames = (SPAN[1] - SPAN[0] + 1) // 2  # every 2nd 120 Hz mocap frame of [24, 96)
    ep = ds.episode(0)
    assert ep["wrist_pos"].shape == (frames, 2, 3) and ep["link_pos"].shape == (frames, 2, 28, 3)
    assert ep["joint_pos"].shape == (frames, 2, 22) and ep["rgb"].shape == (frames, 64, 64, 3)
    assert ep["entity_valid"].tolist() == [True, True, False, False] and ep["entity_type"][:2].tolist() == [0, 1]
    assert meta["source"]["token"] == TOKEN and meta["source"]["mocap_frames"] == [24, 94]
    assert meta["source"]["camera"] == EGO_SERIAL and meta["paper_id"] == "083f7@0"
    info = get_task_info("oakink2_083f7_0")  # registered by opening the dataset
    assert info.paper_id == "083f7@0" and info.tool == "chop knife" and info.object == "bowl"
    assert info.split == "train"  # the embedded suite's 083f7@0 (cut_bread) is a training task
    # a recorded task has no demo generator: "all tasks" of generating commands stays the embedded suite
    assert "oakink2_083f7_0" not in registered_tasks() and "oakink2_083f7_0" in registered_tasks(recorded=True)
    assert info.completion_condition == "follow_relative_pose"
    register_recorded_tasks([info.to_json()])  # the same identity again: kept
    with pytest.raises(ValueError, match="differs from the registered"):
        register_recorded_tasks([{**info.to_json(), "tool": "spoon"}])
    assert [e["meta"]["decomposed"] for e in meta["entities"]] == [False, True]
    assert 0 < seconds < 120


def test_retargeted_hands_match_the_fixture_angles(converted, oak_fixture):
    out, _ = converted
    _, truth = oak_fixture
    ds = DemoDataset(out)
    ep, meta = ds.episode(0), ds.episodes[0]
    rows = np.arange(*SPAN)[::2]
    assert rows[-1] < N_MOCAP
    for h, side in enumerate(("right", "left")):
        res = meta["retarget_residual"][side]
        assert res["tip_max_mm"] < TIP_RESIDUAL_MM and max(res["max_mm"].values()) < TIP_RESIDUAL_MM
        assert np.abs(ep["joint_pos"][:, h] - truth.joint_pos[rows, h]).max() < ANGLE_ERROR_RAD
    # the links are the fixture's, up to the rigid move of the OakInk2 world onto our table
    got = ep["link_pos"].reshape(-1, 3).astype(np.float64)
    want = truth.link_pos[rows].reshape(-1, 3)
    r, t = kabsch(want, got)
    assert np.abs(want @ r.T + t - got).max() < 1e-3
    assert np.allclose(np.linalg.det(r), 1.0)


def test_camera_velocities_and_table(converted):
    out, _ = converted
    ep = DemoDataset(out).episode(0)
    k, e = ep["cam_intrinsics"][0], ep["cam_extrinsics"][0]
    # 848×480 → centre 480×480 crop → 64 px: focal 600 · 64/480
    assert k[0, 0] == pytest.approx(600 * 64 / 480, rel=1e-5) and k[0, 2] == pytest.approx(32 - 0.5 + 0.5 * 64 / 480)
    p = ep["link_pos"][5].reshape(-1, 3).astype(np.float64)
    cam = p @ e[:3, :3].T + e[:3, 3]
    uv = (cam / cam[:, 2:]) @ k.T
    np.testing.assert_allclose(ep["link_uv"][5].reshape(-1, 2), uv[:, :2], atol=1e-3)
    assert np.all(cam[:, 2] > 0)  # the hands are in front of the egocentric camera
    # velocities are derivatives of the stored positions (smoothed): compare with central differences
    fd = np.gradient(ep["wrist_pos"].astype(np.float64), 1 / 60, axis=0)
    assert np.abs(ep["wrist_lin_vel"][2:-2] - fd[2:-2]).max() < 0.02
    assert np.abs(ep["joint_vel"]).max() < 20
    # the scene stands on our table: the lowest object point is on the table top
    anchors_z = ep["anchor_pos"][:, :2, :, 2]
    assert anchors_z.min() >= 0.70 - 0.01


def test_no_rgb_and_missing_frames(oak_copy, tmp_path):
    root, truth = oak_copy
    for png in (root / "data" / TOKEN / EGO_SERIAL).glob("*.png"):
        png.unlink()
    cfg = ConvertConfig(root=root, mano_dir=truth.mano_dir, tasks=("083f7@0",), image_size=64)
    out = tmp_path / "ds"
    with pytest.raises(OakInk2Error, match="colour frame missing .*--no-rgb") as e:
        convert(out, cfg, progress=False)
    assert "\n" not in str(e.value)
    assert not out.exists() and not list(tmp_path.glob("ds.tmp-*"))  # nothing half-written
    convert(out, ConvertConfig(root=root, mano_dir=truth.mano_dir, tasks=("083f7@0",), rgb=False), progress=False)
    ds = DemoDataset(out)
    assert not ds.has_images and "rgb" not in ds.frame_fields
    # without images the projections use the image size the intrinsics imply (2·principal point)
    assert ds.episode(0)["cam_intrinsics"][0][0, 2] == pytest.approx(112 - 0.5 + 0.5 * 224 / 480)


def test_errors_before_any_work(oak_fixture, tmp_path):
    root, truth = oak_fixture
    out = tmp_path / "ds"
    for tasks, needle in ((("083f7@1",), "needs a tool and an object"),
                          (("083f7@0", "083f7@0"), "given twice"),
                          (("fffff@0",), "no sequence"), ((), "at least one")):  # fmt: skip
        with pytest.raises(OakInk2Error, match=needle):
            convert(out, ConvertConfig(root=root, mano_dir=truth.mano_dir, tasks=tasks), progress=False)
    with pytest.raises(OakInk2Error, match="MANO model file missing"):
        convert(out, ConvertConfig(root=root, mano_dir=tmp_path, tasks=("083f7@0",)), progress=False)
    assert not out.exists()


def test_cli_convert_and_tasks(oak_fixture, tmp_path, capsys):
    root, truth = oak_fixture
    out = tmp_path / "cli_ds"
    argv = ["data", "convert-oakink2", "--root", str(root), "--mano", str(truth.mano_dir), "--tasks", "083f7@0",
            "--out", str(out), "--no-rgb", "--split", "heldout"]  # fmt: skip
    assert main(argv) == 0
    assert "wrote 1 OakInk2 task(s)" in capsys.readouterr().out
    assert DemoDataset(out).episodes[0]["split"] == "heldout"
    assert main(["tasks", "--data", str(out)]) == 0
    text = capsys.readouterr().out
    assert "oakink2_083f7_0" in text and "083f7@0" in text and "chop knife / bowl" in text
    assert main(argv) == 2  # exists without --overwrite: one line, exit 2
    assert "already exists" in capsys.readouterr().err
    bad = ["data", "convert-oakink2", "--root", str(root), "--mano", str(truth.mano_dir), "--tasks", "zzz",
           "--out", str(tmp_path / "x")]  # fmt: skip
    assert main(bad) == 2
    err = capsys.readouterr().err
    assert "task id 'zzz'" in err and len(err.strip().splitlines()) == 1


def test_floor_and_a_shipped_policy_run_on_the_converted_episode(converted):
    from dexfuture.assets import bundled_policy
    from dexfuture.eval.floor import FloorConfig, replay_pd
    from dexfuture.eval.rollout import EvalConfig, evaluate_policy
    from dexfuture.models.checkpoint import load_checkpoint
    from dexfuture.sim.env import EpisodeData

    out, _ = converted
    ds = DemoDataset(out)
    fields = [f for f in ds.frame_fields if f != "rgb"]
    row = replay_pd(ds.episode(0, fields=fields), ds.episodes[0], FloorConfig())
    assert row["task"] == "oakink2_083f7_0" and row["frames"] == len(ds.episode(0)["wrist_pos"])
    assert np.isfinite(row["E_j"]) and not row["unstable"]
    ckpt = load_checkpoint(bundled_policy("linktf_demo"))
    rows = evaluate_policy(ckpt.policy, [EpisodeData.from_dataset(ds, 0)], EvalConfig(episodes_per_task=1,
                           target=ckpt.target), env_config=ckpt.env_config)  # fmt: skip
    assert len(rows) == 1 and rows[0]["task"] == "oakink2_083f7_0" and np.isfinite(rows[0]["E_ft"])


def test_predictor_training_and_table1_run_on_the_converted_episode(converted, tmp_path, capsys):
    """The rest of the pipeline, unchanged: a few predictor steps, then Table 1 with the shipped policies and
    predictors (both folds never saw the converted task: the unseen role)."""
    out, _ = converted
    pred = tmp_path / "pred"
    assert main(["train", "predictor", "--data", str(out), "--tasks", "oakink2_083f7_0", "--out", str(pred),
                 "--steps", "2", "--batch-size", "2", "--torch-threads", "1"]) == 0  # fmt: skip
    assert (pred / "latest").is_file()
    table = tmp_path / "t1"
    assert main(["eval", "table1", "--data", str(out), "--predictors", "bundled:foldA,bundled:foldB", "--episodes",
                 "1", "--roles", "unseen", "--out", str(table), "--min-episodes-per-task", "1"]) == 0  # fmt: skip
    text = (table / "table1.md").read_text()
    assert "oakink2_083f7_0" in text and "PD floor" in text and "unseen-task predictor" in text
