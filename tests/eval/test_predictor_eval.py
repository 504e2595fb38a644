"""Future-state predictor evaluation (Table 2 / Table 3): hand-computed metric cases, the episode bootstrap,
the baselines' exact cases, the runner on tiny synthetic datasets whose answers are known, that forecasters
never see the future, the table writers' columns and the figure's size and colours."""

from __future__ import annotations

import csv
import math

import numpy as np
import pytest
from PIL import Image

from dexfuture.data.io import DatasetWriter, DemoDataset
from dexfuture.eval.predictor import (
    ALL_HORIZONS,
    MEAN_OVER_TASKS,
    ConstantVelocity,
    MetricAccumulator,
    NearestNeighbour,
    Stationary,
    evaluate_forecasters,
    window_metrics,
)
from dexfuture.eval.predictor.baselines import history_velocity, last_step_velocity
from dexfuture.eval.predictor.figure import TRUE_RGB, contact_sheet, default_tip_links, draw_forecast, save_png
from dexfuture.eval.predictor.tables import (
    horizon_rows,
    table2_markdown,
    table2_rows,
    table3_markdown,
    table3_rows,
    write_predictor_tables,
)
from dexfuture.sim.camera import Camera, project_points

TASKS = ["cut", "pour"]
E = 2
HORIZONS = (0, 2, 4, 6, 8)
HISTORY = 3
STRIDE = 3
CAMERA = Camera(pos=(0.0, -0.7, 0.6), look_at=(0.0, 0.0, 0.1))
K_CAM, EXT_CAM = CAMERA.intrinsics, CAMERA.extrinsics


# ---- synthetic datasets -------------------------------------------------------------------------


def _episode(rng: np.random.Generator, T: int, motion: str, velocity: np.ndarray):
    """Frames of one episode: links and entities on straight lines at ``velocity`` (m/step, the same for
    every point: values on a 1/4096 m grid, so float32 storage is exact) or on per-point sines."""
    t = np.arange(T, dtype=np.float64)
    link0 = (rng.integers(-300, 300, (2, 28, 3)) + np.array([0, 0, 600])) / 4096  # ~15 cm above the table
    ent0 = (rng.integers(-300, 300, (E, 3)) + np.array([0, 0, 500])) / 4096
    if motion == "linear":
        link_pos = link0 + t[:, None, None, None] * velocity
        entity_pos = ent0 + t[:, None, None] * velocity
    else:
        freq, phase = rng.uniform(0.05, 0.2, (2, 28, 3)), rng.uniform(0, 2 * np.pi, (2, 28, 3))
        link_pos = link0 + 0.02 * np.sin(freq * t[:, None, None, None] + phase)
        f_e, p_e = rng.uniform(0.05, 0.2, (E, 3)), rng.uniform(0, 2 * np.pi, (E, 3))
        entity_pos = ent0 + 0.02 * np.sin(f_e * t[:, None, None] + p_e)
    link_pos, entity_pos = link_pos.astype(np.float32), entity_pos.astype(np.float32)
    quat = np.zeros((T, 2, 4), np.float32)
    quat[..., 3] = 1.0
    equat = np.zeros((T, E, 4), np.float32)
    equat[..., 3] = 1.0
    return {
        "wrist_pos": link_pos[:, :, 0],
        "wrist_quat": quat,
        "wrist_lin_vel": np.zeros((T, 2, 3)),
        "wrist_ang_vel": np.zeros((T, 2, 3)),
        "joint_pos": np.zeros((T, 2, 22)),
        "joint_vel": np.zeros((T, 2, 22)),
        "link_pos": link_pos,
        "link_vel": np.zeros((T, 2, 28, 3)),
        "link_uv": project_points(link_pos, K_CAM, EXT_CAM),
        "entity_pos": entity_pos,
        "entity_quat": equat,
        "entity_lin_vel": np.zeros((T, E, 3)),
        "entity_ang_vel": np.zeros((T, E, 3)),
        "entity_uv": project_points(entity_pos, K_CAM, EXT_CAM),
        "anchor_pos": np.zeros((T, E, 1, 3)),
        "anchor_uv": np.zeros((T, E, 1, 2)),
        "tip_entity_dist": np.zeros((T, 2, 5)),
        "cam_intrinsics": np.broadcast_to(K_CAM, (T, 3, 3)),
        "cam_extrinsics": np.broadcast_to(EXT_CAM, (T, 4, 4)),
    }


#: (task, length, velocity per step in 1/4096 m) of the linear dataset's episodes
LINEAR_EPISODES = [("cut", 20, (4, 0, 0)), ("cut", 17, (0, 3, 4)), ("pour", 23, (2, -2, 1)), ("pour", 14, (0, 0, -8))]


def _write(path, episodes, motion: str, seed: int = 0):
    rng = np.random.default_rng(seed)
    with DatasetWriter(path, entity_slots=E, num_anchors=1, task_names=TASKS) as w:
        for i, (task, T, vel) in enumerate(episodes):
            fields = {
                "entity_valid": np.array([True, i % 2 == 0]),  # odd episodes: the object slot is empty
                "entity_type": np.array([0, 1]),
                "entity_bps": np.zeros((E, 128)),
                "entity_anchors_local": np.zeros((E, 1, 3)),
                "entity_mass": np.ones(E),
            }
            meta = {"task": task, "split": "train", "seed": i, "entities": [{"name": "tool"}, {"name": "object"}]}
            w.add_episode(_episode(rng, T, motion, np.asarray(vel) / 4096), fields, meta)
    return DemoDataset(path)


@pytest.fixture(scope="module")
def linear_ds(tmp_path_factory):
    return _write(tmp_path_factory.mktemp("lin") / "ds", LINEAR_EPISODES, "linear")


@pytest.fixture(scope="module")
def sine_ds(tmp_path_factory):
    episodes = [(TASKS[i % 2], 26 + 3 * i, (0, 0, 0)) for i in range(6)]
    return _write(tmp_path_factory.mktemp("sine") / "ds", episodes, "sine", seed=1)


# ---- window metrics -----------------------------------------------------------------------------


def _truth(n=3, m=4, seed=0):
    rng = np.random.default_rng(seed)
    return {
        "link_pos": rng.normal(size=(n, m, 2, 28, 3)),
        "link_uv": rng.integers(0, 224, size=(n, m, 2, 28, 2)).astype(float),  # whole px: offsets stay exact
        "entity_pos": rng.normal(size=(n, m, E, 3)),
        "entity_uv": rng.uniform(0, 224, size=(n, m, E, 2)),
    }


def test_truth_has_zero_error_and_full_pck():
    truth = _truth()
    got = window_metrics(truth, truth, np.ones((3, 4), bool))
    for group in ("hand", "scene"):
        np.testing.assert_array_equal(got[f"{group}_err_3d_cm"], 0.0)
        np.testing.assert_array_equal(got[f"{group}_err_uv_px"], 0.0)
        np.testing.assert_array_equal(got[f"{group}_pck5"], 100.0)
        np.testing.assert_array_equal(got[f"{group}_pck10"], 100.0)


@pytest.mark.parametrize(("offset_px", "uv", "pck5", "pck10"),
                         [((3, 0), 3.0, 100.0, 100.0), ((0, -6), 6.0, 0.0, 100.0), ((3, 4), 5.0, 0.0, 100.0),
                          ((8, 6), 10.0, 0.0, 0.0)])  # fmt: skip
def test_constant_uv_offset(offset_px, uv, pck5, pck10):
    """Every link off by the same pixel offset: UV error = its length; PCK@x counts errors strictly below x."""
    truth = _truth()
    pred = {**truth, "link_uv": truth["link_uv"] + np.asarray(offset_px, float)}
    got = window_metrics(pred, truth, np.ones((3, 4), bool))
    np.testing.assert_allclose(got["hand_err_uv_px"], uv, atol=1e-9)
    np.testing.assert_array_equal(got["hand_pck5"], pck5)
    np.testing.assert_array_equal(got["hand_pck10"], pck10)
    np.testing.assert_array_equal(got["hand_err_3d_cm"], 0.0)


def test_3d_error_is_mean_link_distance_in_cm():
    truth = _truth(n=1, m=1)
    pred = {**truth, "link_pos": truth["link_pos"].copy()}
    pred["link_pos"][0, 0, 0, :, 0] += 0.02  # right hand's 28 links 2 cm off, left hand exact
    got = window_metrics(pred, truth, np.ones((1, 1), bool))
    assert got["hand_err_3d_cm"][0, 0] == pytest.approx(1.0)  # (28 · 2 cm + 28 · 0) / 56


def test_masked_horizons_are_nan_and_empty_entity_slots_ignored():
    truth = _truth(n=2, m=3)
    pred = {k: v.copy() for k, v in truth.items()}
    pred["link_pos"][0, 2] += 10.0  # a huge error where the future was clamped
    pred["entity_pos"][:, :, 1] += 10.0  # and in the empty entity slot
    mask = np.ones((2, 3), bool)
    mask[0, 2] = False
    got = window_metrics(pred, truth, mask, entity_valid=np.array([[True, False], [True, False]]))
    assert math.isnan(got["hand_err_3d_cm"][0, 2]) and math.isnan(got["hand_pck5"][0, 2])
    np.testing.assert_array_equal(np.nan_to_num(got["hand_err_3d_cm"]), 0.0)
    np.testing.assert_array_equal(got["scene_err_3d_cm"][~np.isnan(got["scene_err_3d_cm"])], 0.0)
    only_links = window_metrics({k: pred[k] for k in ("link_pos", "link_uv")}, truth, mask)
    assert not any(k.startswith("scene") for k in only_links)  # no entity forecast, no scene metrics


# ---- accumulator ------------------------------------------------------------------------------------


def _record(records, forecaster, task, horizon):
    (rec,) = [r for r in records if (r["forecaster"], r["task"], r["horizon"]) == (forecaster, task, horizon)]
    return rec


def _metrics(values):
    values = np.asarray(values, float)
    return {"hand_err_3d_cm": values, "hand_err_uv_px": values, "hand_pck5": values, "hand_pck10": values}


def test_accumulator_means_exclude_masked_and_average_tasks_equally():
    acc = MetricAccumulator(n_boot=200)
    # task a: 3 windows in 2 episodes; horizon 2 of the last window is masked (NaN)
    acc.add("f", "a", [0, 2], _metrics([[1.0, 2.0], [3.0, 4.0], [5.0, np.nan]]), [0, 0, 1])
    acc.add("f", ["b"], [0, 2], _metrics([[10.0, 20.0]]), [7])  # task b: 1 window, 1 episode
    recs = acc.records()
    assert _record(recs, "f", "a", 0)["hand_err_3d_cm"] == pytest.approx(3.0)  # mean over windows
    a2 = _record(recs, "f", "a", 2)
    assert a2["hand_err_3d_cm"] == pytest.approx(3.0) and a2["windows"] == 2  # (2 + 4) / 2, masked left out
    assert _record(recs, "f", "a", ALL_HORIZONS)["hand_err_3d_cm"] == pytest.approx(3.0)
    assert _record(recs, "f", "b", ALL_HORIZONS)["hand_err_3d_cm"] == pytest.approx(15.0)
    mean = _record(recs, "f", MEAN_OVER_TASKS, 0)
    assert mean["hand_err_3d_cm"] == pytest.approx((3.0 + 10.0) / 2)  # mean of per-task means, not of windows
    assert mean["episodes"] == 3
    b = _record(recs, "f", "b", 0)
    assert math.isnan(b["hand_err_3d_cm_low"]), "one episode gives no interval"
    assert math.isnan(mean["hand_err_3d_cm_low"]), "nor does an average that includes such a task"
    assert math.isnan(_record(recs, "f", "a", 0)["scene_err_3d_cm"]), "no entity metric was given"


def _interval(n_episodes, seed=0):
    rng = np.random.default_rng(seed)
    acc = MetricAccumulator(n_boot=1000, seed=3)
    for ep in range(n_episodes):
        level = rng.normal(5.0, 1.0)  # episodes differ; their windows are alike (correlated)
        acc.add("f", "a", [0], _metrics(level + 0.1 * rng.normal(size=(4, 1))), [ep] * 4)
    rec = _record(acc.records(), "f", "a", 0)
    return rec["hand_err_3d_cm"], rec["hand_err_3d_cm_low"], rec["hand_err_3d_cm_high"]


def test_bootstrap_interval_contains_mean_shrinks_with_episodes_and_is_seeded():
    mean8, lo8, hi8 = _interval(8)
    mean80, lo80, hi80 = _interval(80)
    assert lo8 <= mean8 <= hi8 and lo80 <= mean80 <= hi80
    assert hi80 - lo80 < 0.6 * (hi8 - lo8)  # ~1/sqrt(10) in theory
    assert _interval(8) == (mean8, lo8, hi8), "same data and seed, same digits"
    # windows of one episode are resampled together: the width reflects the between-episode spread (1.0),
    # far more than 32 independent windows with spread 0.1 would suggest
    assert hi8 - lo8 > 0.5


def test_accumulator_rejects_changed_horizons_and_unknown_keys():
    acc = MetricAccumulator()
    acc.add("f", "a", [0, 2], _metrics([[1.0, 2.0]]), [0])
    with pytest.raises(ValueError, match="horizons"):
        acc.add("f", "a", [0, 4], _metrics([[1.0, 2.0]]), [0])
    with pytest.raises(KeyError, match="unknown metric"):
        acc.add("f", "a", [0, 2], {"err": np.zeros((1, 2))}, [0])


# ---- baselines ------------------------------------------------------------------------------------


def _windows(ds, episode, ts, fields):
    items = [ds.window(episode, t, history=HISTORY, horizons=HORIZONS, fields=fields) for t in ts]
    batch = {k: np.stack([it[k] for it in items]) for k in items[0]}
    batch.update(episode=np.full(len(ts), episode), t=np.asarray(ts), horizons=np.asarray(HORIZONS))
    return batch


def test_constant_velocity_is_exact_on_straight_lines(linear_ds):
    fields = ["link_pos", "link_uv", "entity_pos", "entity_uv", "cam_intrinsics", "cam_extrinsics"]
    batch = _windows(linear_ds, 1, [1, 2, 5, 12], fields)  # 17 frames: t = 12 reaches past the end
    pred = ConstantVelocity().predict({k: v for k, v in batch.items() if not k.startswith("future/")})
    got = window_metrics(pred, {k[7:]: v for k, v in batch.items() if k.startswith("future/")}, batch["future_mask"])
    valid = batch["future_mask"]
    assert not valid.all(), "the last windows reach past the episode end"
    np.testing.assert_allclose(got["hand_err_3d_cm"][valid], 0.0, atol=1e-9)
    np.testing.assert_allclose(got["scene_err_3d_cm"][valid], 0.0, atol=1e-9)
    np.testing.assert_allclose(got["hand_err_uv_px"][valid], 0.0, atol=1e-3)  # stored uv is float32


def test_velocities_are_zero_without_a_previous_frame():
    hist = np.cumsum(np.ones((2, 4, 3)), axis=1)  # x = 1, 2, 3, 4 along the history
    mask = np.array([[False, False, False, True], [False, False, True, True]])
    np.testing.assert_array_equal(last_step_velocity(hist, mask), [[0, 0, 0], [1, 1, 1]])
    np.testing.assert_array_equal(history_velocity(hist, mask), [[0, 0, 0], [1, 1, 1]])
    np.testing.assert_array_equal(history_velocity(hist, np.ones((2, 4), bool)), np.ones((2, 3)))


def test_stationary_repeats_frame_t(linear_ds):
    batch = _windows(linear_ds, 0, [0, 4], ["link_pos", "link_uv", "entity_pos", "entity_uv"])
    pred = Stationary().predict(batch)
    assert pred["link_uv"].shape == (2, len(HORIZONS), 2, 28, 2)
    for key in ("link_pos", "link_uv", "entity_pos", "entity_uv"):
        np.testing.assert_array_equal(pred[key], np.repeat(batch[f"hist/{key}"][:, -1:], len(HORIZONS), axis=1))


def test_nearest_neighbour_reproduces_its_training_windows(sine_ds):
    episodes = list(range(sine_ds.num_episodes))
    nn = NearestNeighbour().fit(sine_ds, episodes, history=HISTORY, horizons=HORIZONS, stride=STRIDE)
    assert nn.bank_size == sum(math.ceil(ep["length"] / STRIDE) for ep in sine_ds.episodes)
    report = evaluate_forecasters(sine_ds, [nn, Stationary()], episodes=episodes, history=HISTORY, horizons=HORIZONS,
                                  stride=STRIDE, progress=False, n_boot=50)  # fmt: skip
    for rec in report.to_rows():
        if rec["forecaster"] == nn.name:
            assert rec["hand_err_3d_cm"] == 0.0 and rec["scene_err_3d_cm"] == 0.0
            assert rec["hand_err_uv_px"] < 1e-3 and rec["hand_pck5"] == 100.0
    stationary = _record(report.to_rows(), "stationary", MEAN_OVER_TASKS, ALL_HORIZONS)
    assert stationary["hand_err_3d_cm"] > 0.1, "the motion is not trivial"


def test_nearest_neighbour_on_held_out_episodes_and_checks(sine_ds):
    nn = NearestNeighbour(k=3).fit(sine_ds, [0, 1, 2, 3], history=HISTORY, horizons=HORIZONS, stride=2)
    report = evaluate_forecasters(sine_ds, [nn], episodes=[4, 5], history=HISTORY, horizons=HORIZONS, stride=STRIDE,
                                  progress=False, n_boot=50)  # fmt: skip
    rec = _record(report.to_rows(), nn.name, MEAN_OVER_TASKS, HORIZONS[-1])
    assert 0.0 < rec["hand_err_3d_cm"] < 10.0
    with pytest.raises(ValueError, match="history"):
        evaluate_forecasters(sine_ds, [nn], episodes=[4], history=HISTORY + 1, horizons=HORIZONS, progress=False)
    with pytest.raises(ValueError, match="not in the bank"):
        evaluate_forecasters(sine_ds, [nn], episodes=[4], history=HISTORY, horizons=(0, 3), progress=False)


# ---- runner -----------------------------------------------------------------------------------------


def _expected_errors(horizon, *, cv: bool):
    """Per task, the mean over windows of the 3D error at ``horizon`` (cm) on the linear dataset: stationary
    is off by h·|v|; constant velocity only at t = 0, where it has no velocity yet."""
    sums, counts = {}, {}
    for task, T, vel in LINEAR_EPISODES:
        speed_cm = 100 * np.linalg.norm(np.asarray(vel) / 4096)
        for t in range(0, T, STRIDE):
            if t + horizon <= T - 1:
                err = horizon * speed_cm if (not cv or t == 0) else 0.0
                sums[task] = sums.get(task, 0.0) + err
                counts[task] = counts.get(task, 0) + 1
    return {task: sums[task] / counts[task] for task in sums}, counts


def test_runner_scores_known_answers(linear_ds):
    report = evaluate_forecasters(linear_ds, {"still": Stationary(), "cv": ConstantVelocity()},
                                  episodes=range(linear_ds.num_episodes), history=HISTORY, horizons=HORIZONS,
                                  stride=STRIDE, batch_size=5, progress=False, n_boot=100)  # fmt: skip
    rows = report.to_rows()
    assert report.forecasters == ("still", "cv") and report.tasks == TASKS
    for name, cv in (("still", False), ("cv", True)):
        for h in HORIZONS:
            expected, counts = _expected_errors(h, cv=cv)
            for task in TASKS:
                rec = _record(rows, name, task, h)
                assert rec["hand_err_3d_cm"] == pytest.approx(expected[task], rel=1e-5, abs=1e-6)
                assert rec["scene_err_3d_cm"] == pytest.approx(expected[task], rel=1e-5, abs=1e-6)
                assert rec["windows"] == counts[task] and rec["episodes"] == 2
            mean = _record(rows, name, MEAN_OVER_TASKS, h)
            assert mean["hand_err_3d_cm"] == pytest.approx(np.mean(list(expected.values())), rel=1e-5, abs=1e-6)
    n_windows = {task: sum(math.ceil(T / STRIDE) for t_, T, _ in LINEAR_EPISODES if t_ == task) for task in TASKS}
    assert all(_record(rows, "cv", task, ALL_HORIZONS)["windows"] == n_windows[task] for task in TASKS)
    at0 = _record(rows, "still", MEAN_OVER_TASKS, 0)
    assert at0["hand_err_uv_px"] == 0.0 and at0["hand_pck5"] == 100.0
    far = _record(rows, "still", "pour", HORIZONS[-1])
    assert far["hand_err_3d_cm_low"] <= far["hand_err_3d_cm"] <= far["hand_err_3d_cm_high"]


class _Spy:
    """Records what it is given; predicts the current frame."""

    def __init__(self, fields):
        self.name, self.fields, self.seen = "spy", tuple(fields), []

    def predict(self, batch):
        self.seen.append({k: np.array(v) for k, v in batch.items()})
        batch["hist/link_pos"][:] = 1e6  # scribbling on its copy must not reach anyone else
        n, m = batch["future_mask"].shape
        return {"link_pos": np.zeros((n, m, 2, 28, 3)), "link_uv": np.zeros((n, m, 2, 28, 2))}


def test_forecasters_never_see_the_future(linear_ds):
    spy = _Spy(["link_pos", "entity_valid"])
    report = evaluate_forecasters(linear_ds, [spy, Stationary()], episodes=[0, 3], history=HISTORY, horizons=HORIZONS,
                                  stride=STRIDE, batch_size=4, progress=False, n_boot=20)  # fmt: skip
    keys = set().union(*(b.keys() for b in spy.seen))
    assert not any(k.startswith("future/") for k in keys)
    assert keys == {"hist/link_pos", "entity_valid", "hist_mask", "future_mask", "episode", "t", "horizons"}
    batch = spy.seen[0]
    assert batch["hist/link_pos"].shape == (4, HISTORY + 1, 2, 28, 3) and batch["entity_valid"].shape == (4, E)
    assert batch["t"].dtype == np.int64 and list(batch["horizons"]) == list(HORIZONS)
    seen = [(int(e), int(t)) for b in spy.seen for e, t in zip(b["episode"], b["t"])]
    lengths = {i: ep["length"] for i, ep in enumerate(linear_ds.episodes)}
    assert seen == [(e, t) for e in (0, 3) for t in range(0, lengths[e], STRIDE)]
    still = _record(report.to_rows(), "stationary", MEAN_OVER_TASKS, 0)
    assert still["hand_err_3d_cm"] == 0.0, "the spy's scribbles did not reach the next forecaster"


def test_runner_refuses_bad_forecasters(linear_ds):
    class Wrong(_Spy):
        def predict(self, batch):
            return {"link_pos": np.zeros((1, 1, 2, 28, 3)), "link_uv": np.zeros((1, 1, 2, 28, 2))}

    run = dict(episodes=[0], history=HISTORY, horizons=HORIZONS, progress=False)
    with pytest.raises(ValueError, match="shape"):
        evaluate_forecasters(linear_ds, [Wrong(["link_pos"])], **run)
    with pytest.raises(ValueError, match="rgb"):  # the dataset has no images
        evaluate_forecasters(linear_ds, [_Spy(["link_pos", "rgb"])], **run)
    with pytest.raises(ValueError, match="named"):
        evaluate_forecasters(linear_ds, [Stationary(), Stationary()], **run)
    with pytest.raises(ValueError, match="twice"):
        evaluate_forecasters(linear_ds, [Stationary()], **{**run, "episodes": [0, 0]})


# ---- tables -----------------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def reports(linear_ds):
    run = dict(episodes=range(linear_ds.num_episodes), history=HISTORY, stride=STRIDE, progress=False, n_boot=50)
    forecasters = [Stationary(), ConstantVelocity(entities=False)]
    return {
        "h4": evaluate_forecasters(linear_ds, forecasters, horizons=(0, 2, 4), **run),
        "h8": evaluate_forecasters(linear_ds, forecasters, horizons=HORIZONS, **run),
    }


METRIC_COLUMNS = ["err_3d_cm", "err_3d_cm_low", "err_3d_cm_high", "err_uv_px", "err_uv_px_low", "err_uv_px_high",
                  "pck5", "pck5_low", "pck5_high", "pck10", "pck10_low", "pck10_high"]  # fmt: skip


def test_table2_and_horizon_rows(reports):
    rows = table2_rows(reports["h8"])
    assert list(rows[0]) == ["label", "task", "horizon", "forecaster", "group", "episodes", "windows", *METRIC_COLUMNS]
    assert [(r["task"], r["forecaster"]) for r in rows] == [
        (t, f) for t in (*TASKS, MEAN_OVER_TASKS) for f in ("stationary", "constant velocity")
    ]
    assert {r["horizon"] for r in rows} == {ALL_HORIZONS}
    scene = table2_rows(reports["h8"], group="scene")
    assert {r["forecaster"] for r in scene} == {"stationary"}, "only forecasters with entities get scene rows"
    per_h = horizon_rows(reports["h8"])
    assert [r["horizon"] for r in per_h[::2]] == list(HORIZONS) and {r["task"] for r in per_h} == {MEAN_OVER_TASKS}
    md = table2_markdown(reports["h8"])
    assert "| task | episodes | stationary: 3D (cm) | stationary: UV (px) | stationary: PCK@5 (%)" in md
    assert "| **mean over tasks** |" in md and "[" in md


def test_labelled_reports_give_one_table_per_label(reports):
    split = reports["h8"].split_by_label({"cut": "seen", "pour": "unseen"})
    assert list(split) == ["seen", "unseen"] and split["unseen"].tasks == ["pour"]
    md = table2_markdown(split)
    assert "### Table 2 — seen" in md and "### Table 2 — unseen" in md
    rows = table2_rows(split)
    unseen_mean = [r for r in rows if r["label"] == "unseen" and r["task"] == MEAN_OVER_TASKS]
    pour = [r for r in rows if r["label"] == "unseen" and r["task"] == "pour"]
    assert [r["err_3d_cm"] for r in unseen_mean] == [r["err_3d_cm"] for r in pour], "a one-task mean is that task"


def test_table3_rows_and_markdown(reports):
    rows = table3_rows(reports)
    assert list(rows[0])[:3] == ["schedule", "averaged_over", "task"]
    assert {(r["schedule"], r["averaged_over"]) for r in rows} == {("h4", "0 2 4"), ("h8", "0 2 4 6 8")}
    assert len(rows) == (len(TASKS) + 1) * 2 * 2  # task × schedule × forecaster
    common = table3_rows(reports, common=True)
    assert {r["averaged_over"] for r in common} == {"0 2 4"}
    by_key = {(r["schedule"], r["task"], r["forecaster"]): r["err_3d_cm"] for r in common}
    assert by_key[("h8", "cut", "stationary")] == pytest.approx(by_key[("h4", "cut", "stationary")])
    md = table3_markdown(reports)
    assert "own horizons" in md and "common horizons h = 0, 2, 4" in md and "| task | schedule | episodes |" in md


def test_write_predictor_tables(tmp_path, reports):
    paths = write_predictor_tables(reports["h8"], tmp_path / "out", schedules=reports, notes=["synthetic"])
    names = sorted(p.name for p in paths)
    assert names == sorted(f"predictor_{n}" for n in [
        "table2.md", "table2.csv", "horizons.md", "horizons.csv", "table3.md", "table3.csv",
        "table2_scene.md", "table2_scene.csv", "horizons_scene.md", "horizons_scene.csv", "table3_scene.md",
        "table3_scene.csv", "records.csv"])  # fmt: skip
    with open(tmp_path / "out" / "predictor_table2.csv", newline="") as f:
        table = list(csv.DictReader(f))
    assert len(table) == (len(TASKS) + 1) * 2 and "err_3d_cm_low" in table[0]
    assert "- synthetic" in (tmp_path / "out" / "predictor_table2.md").read_text()


# ---- figure -----------------------------------------------------------------------------------------


def test_draw_forecast_size_and_colours(tmp_path):
    rng = np.random.default_rng(0)
    rgb = np.full((40, 50, 3), 90, np.uint8)
    true_uv = np.tile(rng.uniform(5, 35, (1, 56, 2)), (3, 1, 1)) + np.arange(3)[:, None, None]
    pred_uv = true_uv.copy()
    pred_uv[:, 5] = [[40.0, 10.0], [42.0, 10.0], [44.0, 10.0]]  # right index tip forecast elsewhere
    image = draw_forecast(rgb, true_uv, pred_uv, scale=4, title="cut", horizons=(0, 2, 4))
    assert image.mode == "RGB" and image.width == 50 * 4 and image.height > 40 * 4
    px = np.asarray(image)
    x, y = (true_uv[0, 5] * 4).astype(int)  # true index tip at h = 0: green, nothing red on top of it
    assert tuple(px[y, x]) == TRUE_RGB
    r, g, b = px[40, 42 * 4].astype(int)  # the predicted track
    assert r > 200 and g < 80
    assert 5 in default_tip_links(56) and 33 in default_tip_links(56)
    cropped = draw_forecast(rgb, true_uv, pred_uv, scale=4, crop_margin_px=4)
    assert cropped.width == 200
    sheet = contact_sheet([image, cropped, image], ["a", "b", "c"], cols=2)
    assert sheet.width >= 2 * 200 and sheet.height >= 2 * image.height
    save_png(sheet, tmp_path / "fig" / "sheet.png")
    assert Image.open(tmp_path / "fig" / "sheet.png").size == sheet.size
