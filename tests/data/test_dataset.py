"""Tests of the dexfuture dataset format: writer, reader, validation and windowed sampling."""

from __future__ import annotations

import gc
import json
import pickle
import shutil
from pathlib import Path

import numpy as np
import pytest
import torch
import zarr

from dexfuture.data.io import DatasetError, DatasetWriter, DemoDataset, WindowDataset, write_json_atomic
from dexfuture.data.schema import EPISODE_FIELDS, FRAME_FIELDS, SCHEMA_VERSION, FieldSpec, resolve_shape

E, A = 2, 4
TASKS = ["cut_bread", "pour_water"]
LENGTHS = (20, 33, 27)
CHUNK = 16  # frames per chunk, so episodes straddle chunk boundaries


def make_episode(rng: np.random.Generator, T: int, image_size: tuple[int, int] | None):
    dims = {"E": E, "A": A, "H": image_size and image_size[0], "W": image_size and image_size[1]}
    frames = {}
    for name, spec in FRAME_FIELDS.items():
        if name in ("task_index", "frame_index", "timestamp") or (name == "rgb" and image_size is None):
            continue
        shape = (T, *resolve_shape(spec, dims))
        if spec.dtype == "uint8":
            frames[name] = rng.integers(0, 256, size=shape, dtype=np.uint8)
        else:  # float64 on purpose: the writer casts within the float kind
            frames[name] = rng.normal(size=shape)
    episode_fields = {
        "entity_valid": np.array([True, False]),
        "entity_type": np.array([0, 1]),
        "entity_bps": rng.random((E, 128)).astype(np.float32),
        "entity_anchors_local": rng.normal(size=(E, A, 3)).astype(np.float32),
        "entity_mass": rng.random(E).astype(np.float32),
    }
    meta = {"task": TASKS[T % 2], "split": "train" if T != 33 else "heldout", "seed": int(T)}
    meta["entities"] = [{"name": "knife", "scale": 1.0}]
    meta["note"] = f"episode of {T} frames"
    return frames, episode_fields, meta


def write_dataset(path: Path, image_size=None, lengths=LENGTHS, **kwargs):
    rng = np.random.default_rng(0)
    episodes = [make_episode(rng, T, image_size) for T in lengths]
    opts = dict(entity_slots=E, num_anchors=A, image_size=image_size, task_names=TASKS, chunk_frames=CHUNK)
    with DatasetWriter(path, **{**opts, **kwargs}) as w:
        for ep in episodes:
            w.add_episode(*ep)
    return episodes


@pytest.fixture
def ds_path(tmp_path):
    path = tmp_path / "ds"
    write_dataset(path, image_size=(8, 8))
    return path


def expect_error(fn, *needles):
    """Call fn, expect a one-line DatasetError containing every needle."""
    with pytest.raises(DatasetError) as info:
        fn()
    msg = str(info.value)
    assert "\n" not in msg, msg
    for needle in needles:
        assert str(needle) in msg, msg
    return msg


def chunk_file(path: Path, field: str, k: int) -> Path:
    arr = zarr.open_array(path / "data.zarr" / field, mode="r")
    return path / "data.zarr" / field / arr.metadata.encode_chunk_key((k,) + (0,) * (arr.ndim - 1))


# ----------------------------------------------------------------------------- round trip


@pytest.mark.parametrize("image_size", [None, (8, 8)])
def test_round_trip_bit_equal(tmp_path, image_size):
    path = tmp_path / "ds"
    episodes = write_dataset(path, image_size=image_size)
    ds = DemoDataset(path)
    assert ds.num_episodes == 3 and ds.num_frames == sum(LENGTHS)
    assert ds.has_images == (image_size is not None)
    assert ds.info["image_size"] == (list(image_size) if image_size else None)
    assert ds.task_names == TASKS and ds.fps == 60
    assert ds.info["schema_version"] == SCHEMA_VERSION
    start = 0
    for i, (frames, ep_fields, meta) in enumerate(episodes):
        T = LENGTHS[i]
        got = ds.episode(i)
        for name, value in frames.items():
            want = np.asarray(value).astype(FRAME_FIELDS[name].dtype)
            assert got[name].dtype == want.dtype and np.array_equal(got[name], want), name
        for name, value in ep_fields.items():
            want = np.asarray(value).astype(EPISODE_FIELDS[name].dtype)
            assert got[name].dtype == want.dtype and np.array_equal(got[name], want), name
        assert np.array_equal(got["frame_index"], np.arange(T))
        assert np.array_equal(got["task_index"], np.full(T, TASKS.index(meta["task"])))
        assert np.allclose(got["timestamp"], np.arange(T) / 60)
        info = ds.episodes[i]
        assert (info["start"], info["length"], info["index"]) == (start, T, i)
        assert {k: info[k] for k in meta} == meta
        start += T
    ds.verify()


def test_field_subset_and_extra_field(tmp_path):
    extra = FieldSpec("contact_force", (2, 5), "float32", "N", "fingertip contact force")
    rng = np.random.default_rng(1)
    frames, ep_fields, meta = make_episode(rng, 12, None)
    frames["contact_force"] = rng.random((12, 2, 5)).astype(np.float32)
    with DatasetWriter(tmp_path / "ds", entity_slots=E, num_anchors=A, task_names=TASKS, extra_fields=[extra]) as w:
        w.add_episode(frames, ep_fields, meta)
    ds = DemoDataset(tmp_path / "ds")
    got = ds.episode(0, fields=["contact_force", "entity_mass"])
    assert set(got) == {"contact_force", "entity_mass"}
    assert np.array_equal(got["contact_force"], frames["contact_force"])
    assert ds.fields["contact_force"].unit == "N"
    assert "contact_force" in ds.stats


def test_stats_match_numpy(tmp_path):
    episodes = write_dataset(tmp_path / "ds", image_size=(8, 8))
    ds = DemoDataset(tmp_path / "ds")
    for name in ("link_pos", "wrist_quat", "anchor_uv"):
        allf = np.concatenate([ep[0][name].astype(np.float32) for ep in episodes]).astype(np.float64)
        s = ds.stats[name]
        assert s["count"] == sum(LENGTHS) and s["mean"].shape == allf.shape[1:]
        np.testing.assert_allclose(s["mean"], allf.mean(0), rtol=1e-5, atol=1e-6)
        np.testing.assert_allclose(s["std"], allf.std(0), rtol=1e-5, atol=1e-6)
        np.testing.assert_array_equal(s["min"], allf.min(0).astype(np.float32))
        np.testing.assert_array_equal(s["max"], allf.max(0).astype(np.float32))
    masses = np.stack([ep[1]["entity_mass"] for ep in episodes])
    assert ds.stats["entity_mass"]["count"] == 3
    np.testing.assert_allclose(ds.stats["entity_mass"]["mean"], masses.mean(0), rtol=1e-6)
    assert "rgb" not in ds.stats and "frame_index" not in ds.stats


# ----------------------------------------------------------------------------- windows


def test_window_indices_and_masks_at_both_edges(ds_path):
    ds = DemoDataset(ds_path)
    ep = ds.episode(0)  # T = 20
    w = ds.window(0, 1, history=3, horizons=(0, 2, 5), fields=["link_pos", "rgb", "entity_mass"])
    # frames t-3..t = -2,-1,0,1 -> clamped to 0,0,0,1; futures 1,3,6 are all inside.
    assert w["hist_mask"].tolist() == [False, False, True, True]
    assert w["future_mask"].tolist() == [True, True, True]
    for f in ("link_pos", "rgb"):
        assert np.array_equal(w[f"hist/{f}"], ep[f][[0, 0, 0, 1]])
        assert np.array_equal(w[f"future/{f}"], ep[f][[1, 3, 6]])
    assert np.array_equal(w["entity_mass"], ep["entity_mass"])

    w = ds.window(0, 18, history=2, horizons=(0, 2, 5))
    # frames 16,17,18 inside; futures 18, 20, 23 -> 18, 19, 19.
    assert w["hist_mask"].tolist() == [True, True, True]
    assert w["future_mask"].tolist() == [True, False, False]
    for f in ("joint_pos", "rgb", "frame_index"):
        assert np.array_equal(w[f"hist/{f}"], ep[f][[16, 17, 18]])
        assert np.array_equal(w[f"future/{f}"], ep[f][[18, 19, 19]])

    ep2 = ds.episode(2)  # last episode: clamping must not leak into neighbours
    w = ds.window(2, 0, history=1, horizons=(0, 30), fields=["wrist_pos"])
    assert np.array_equal(w["hist/wrist_pos"], ep2["wrist_pos"][[0, 0]])
    assert np.array_equal(w["future/wrist_pos"], ep2["wrist_pos"][[0, 26]])
    with pytest.raises(IndexError):
        ds.window(0, 20)


def test_window_dataset_length_and_shapes(ds_path):
    ds = DemoDataset(ds_path)
    wd = WindowDataset(ds, history=2, horizons=(0, 4, 8), fields=["link_pos", "rgb", "entity_bps"], stride=3)
    assert len(wd) == sum(-(-T // 3) for T in LENGTHS)
    assert wd.locate(len(wd) - 1) == (2, 24)
    item = wd[0]
    assert item["hist/link_pos"].shape == (3, 2, 28, 3) and item["hist/link_pos"].dtype == torch.float32
    assert item["future/rgb"].shape == (3, 8, 8, 3) and item["future/rgb"].dtype == torch.uint8
    assert item["entity_bps"].shape == (E, 128)
    assert item["hist_mask"].dtype == torch.bool and item["hist_mask"].tolist() == [False, False, True]
    heldout = WindowDataset(ds_path, fields=["wrist_pos"], split="heldout")
    assert len(heldout) == 33 and heldout.locate(0) == (1, 0)
    assert len(WindowDataset(ds, fields=["wrist_pos"], tasks="cut_bread")) == 20
    batch = next(iter(torch.utils.data.DataLoader(wd, batch_size=4)))
    assert batch["future/link_pos"].shape == (4, 3, 2, 28, 3)
    clone = pickle.loads(pickle.dumps(wd))  # what spawn-based DataLoader workers do
    assert torch.equal(clone[5]["hist/rgb"], wd[5]["hist/rgb"])


# ----------------------------------------------------------------------------- writer safety


def test_failure_inside_with_leaves_nothing(tmp_path):
    rng = np.random.default_rng(2)
    with pytest.raises(RuntimeError, match="boom"):
        with DatasetWriter(tmp_path / "ds", entity_slots=E, num_anchors=A, task_names=TASKS) as w:
            w.add_episode(*make_episode(rng, 10, None))
            raise RuntimeError("boom")
    assert list(tmp_path.iterdir()) == []


def test_abort_and_dropped_writer_leave_nothing(tmp_path):
    rng = np.random.default_rng(4)
    w = DatasetWriter(tmp_path / "ds", entity_slots=E, num_anchors=A, task_names=TASKS)
    w.add_episode(*make_episode(rng, 10, None))
    w.abort()
    expect_error(w.close, "aborted")
    w = DatasetWriter(tmp_path / "ds", entity_slots=E, num_anchors=A, task_names=TASKS)
    assert w.tmp_dir.is_dir()
    del w
    gc.collect()
    assert list(tmp_path.iterdir()) == []


def test_overwrite_refused_then_allowed(ds_path):
    before = json.loads((ds_path / "info.json").read_text())
    opts = dict(entity_slots=E, num_anchors=A, task_names=TASKS)
    expect_error(lambda: DatasetWriter(ds_path, **opts), ds_path, "overwrite")
    write_dataset(ds_path, image_size=None, lengths=(12,), overwrite=True)
    ds = DemoDataset(ds_path)
    assert ds.num_frames == 12 and not ds.has_images and before["num_frames"] == sum(LENGTHS)
    assert sorted(p.name for p in ds_path.parent.iterdir()) == ["ds"]


def test_overwrite_refuses_foreign_directory(tmp_path):
    (tmp_path / "notes").mkdir()
    (tmp_path / "notes" / "todo.txt").write_text("keep me")
    opts = dict(entity_slots=E, num_anchors=A, task_names=TASKS, overwrite=True)
    expect_error(
        lambda: DatasetWriter(tmp_path / "notes", **opts),
        "notes",
        "not a dexfuture-dataset",
    )
    assert (tmp_path / "notes" / "todo.txt").read_text() == "keep me"


def test_add_episode_rejects_bad_fields(tmp_path):
    rng = np.random.default_rng(3)
    with DatasetWriter(tmp_path / "ds", entity_slots=E, num_anchors=A, task_names=TASKS) as w:
        frames, ep_fields, meta = make_episode(rng, 10, None)
        bad = {**frames, "link_pos": np.zeros((10, 2, 27, 3))}
        msg = expect_error(lambda: w.add_episode(bad, ep_fields, meta), "frames['link_pos']")
        assert "shape (10, 2, 27, 3) but expected (10, 2, 28, 3)" in msg
        bad = {**frames, "joint_pos": np.zeros((9, 2, 22))}
        expect_error(lambda: w.add_episode(bad, ep_fields, meta), "joint_pos", "(9, 2, 22)")
        bad = {k: v for k, v in frames.items() if k != "wrist_quat"}
        expect_error(lambda: w.add_episode(bad, ep_fields, meta), "wrist_quat", "missing")
        with_rgb = {**frames, "rgb": np.zeros((10, 8, 8, 3), np.uint8)}
        expect_error(lambda: w.add_episode(with_rgb, ep_fields, meta), "rgb", "image_size is None")
        bad_ep = {**ep_fields, "entity_type": np.array([0.5, 1.0])}
        expect_error(lambda: w.add_episode(frames, bad_ep, meta), "entity_type", "dtype")
        nan = {**frames, "wrist_pos": np.full((10, 2, 3), np.nan)}
        expect_error(lambda: w.add_episode(nan, ep_fields, meta), "wrist_pos", "NaN")
        expect_error(lambda: w.add_episode(frames, ep_fields, {**meta, "task": "juggle"}), "juggle")
        assert w.num_episodes == 0  # nothing half-written
        w.add_episode(frames, ep_fields, meta)
    assert DemoDataset(tmp_path / "ds").num_frames == 10


def test_write_json_atomic(tmp_path):
    write_json_atomic(tmp_path / "a.json", {"x": [1, 2]})
    write_json_atomic(tmp_path / "a.json", {"x": 3})
    assert json.loads((tmp_path / "a.json").read_text()) == {"x": 3}
    assert [p.name for p in tmp_path.iterdir()] == ["a.json"]


# ----------------------------------------------------------------------------- reader errors


def edit_info(path: Path, fn) -> None:
    info = json.loads((path / "info.json").read_text())
    fn(info)
    (path / "info.json").write_text(json.dumps(info))


def test_missing_dir_and_info(tmp_path, ds_path):
    expect_error(lambda: DemoDataset(tmp_path / "nope"), "nope", "not found")
    (ds_path / "info.json").unlink()
    expect_error(lambda: DemoDataset(ds_path), "info.json", "not found")


def test_bad_json(ds_path):
    (ds_path / "info.json").write_text('{"schema_version": 1,\n "format": ')
    expect_error(lambda: DemoDataset(ds_path), "info.json", "invalid JSON", "line 2")


def test_wrong_schema_version_and_format(ds_path):
    edit_info(ds_path, lambda i: i.update(schema_version=3))
    msg = expect_error(lambda: DemoDataset(ds_path), "info.json")
    assert msg.endswith("info.json: schema_version 3 is not supported (expected 1)")
    edit_info(ds_path, lambda i: i.update(schema_version=1, format="lerobot"))
    expect_error(lambda: DemoDataset(ds_path), "info.json", "'lerobot'")


def test_missing_stats(ds_path):
    (ds_path / "stats.json").unlink()
    expect_error(lambda: DemoDataset(ds_path), "stats.json", "not found")


def test_field_missing_from_zarr(ds_path):
    shutil.rmtree(ds_path / "data.zarr" / "joint_vel")
    expect_error(lambda: DemoDataset(ds_path), "data.zarr/joint_vel", "missing")


def test_frame_count_mismatch(ds_path):
    n = sum(LENGTHS)
    zarr.open_array(ds_path / "data.zarr" / "link_pos", mode="r+").resize((n - 8, 2, 28, 3))
    msg = expect_error(lambda: DemoDataset(ds_path), "data.zarr/link_pos")
    assert msg.endswith(f"data.zarr/link_pos: {n - 8} frames but info.json says {n} (truncated file?)")


def test_inconsistent_episode_offsets(ds_path):
    edit_info(ds_path, lambda i: i["episodes"][1].update(start=21))
    expect_error(lambda: DemoDataset(ds_path), "info.json", "episodes[1].start", "contiguous")


def test_declared_shape_mismatch(ds_path):
    edit_info(ds_path, lambda i: i["fields"]["joint_pos"].update(shape=[2, 21]))
    expect_error(lambda: DemoDataset(ds_path), "info.json", "fields.joint_pos", "[2, 22]")


def test_truncated_chunk(ds_path):
    f = chunk_file(ds_path, "link_pos", 1)  # frames 16..31: episodes 0 and 1
    f.write_bytes(f.read_bytes()[: f.stat().st_size // 2])
    ds = DemoDataset(ds_path)  # opening reads metadata only
    assert ds.episode(2, fields=["link_pos"])["link_pos"].shape == (27, 2, 28, 3)
    expect_error(lambda: ds.episode(0), "data.zarr/link_pos", "truncated or corrupted")
    expect_error(lambda: WindowDataset(ds, fields=["link_pos"])[30], "data.zarr/link_pos")
    expect_error(ds.verify, "data.zarr/link_pos")


def test_deleted_chunk(ds_path):
    chunk_file(ds_path, "rgb", 2).unlink()  # frames 32..47
    ds = DemoDataset(ds_path)
    expect_error(lambda: ds.episode(1, fields=["rgb"]), "data.zarr/rgb", "missing")
    expect_error(lambda: ds.window(1, 15, fields=["rgb"]), "data.zarr/rgb", "missing")
    assert ds.window(1, 0, horizons=(0,), fields=["rgb"])["hist/rgb"].shape == (1, 8, 8, 3)
    expect_error(ds.verify, "data.zarr/rgb", "missing")


def test_verify_detects_silent_corruption(ds_path):
    # A chunk swapped for another valid chunk decodes fine; only the checksum catches it.
    shutil.copyfile(chunk_file(ds_path, "joint_pos", 0), chunk_file(ds_path, "joint_pos", 3))
    ds = DemoDataset(ds_path)
    ds.episode(1)
    expect_error(ds.verify, "data.zarr/joint_pos", "sha256", "episode 1")


def test_history_rows_are_global_and_clamped_like_windows(ds_path):
    ds = DemoDataset(ds_path)
    rows = ds.history_rows([0, 1, 2], [1, 32, 5], 4)
    assert rows.tolist() == [[0, 0, 0, 1], [20 + 29, 20 + 30, 20 + 31, 20 + 32], [53 + 2, 53 + 3, 53 + 4, 53 + 5]]
    # the same frames window() returns as its history
    w = ds.window(1, 32, history=3, fields=["frame_index"])
    assert ds.episodes[1]["start"] + w["hist/frame_index"].tolist()[0] == rows[1][0]
