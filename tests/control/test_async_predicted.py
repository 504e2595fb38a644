"""The asynchronous mode of the ``predicted`` source: the predictor runs in a worker thread and the control
step never waits for it.

What must hold: while a refresh is in flight every step returns at once (the envs without a forecast hold
their current state, the others keep their previous forecast); a finished refresh is put in place counted
from the frame its window was taken at, so with the worker done by each next step the source gives
exactly what the synchronous source gives one refresh later; every frame is still encoded once; a
refresh made for an episode that has since ended is dropped; an env runs it end to end.
"""

from __future__ import annotations

import dataclasses
import threading
import time

import numpy as np
import pytest

from dexfuture.control.predicted import PredictedTargets
from dexfuture.data.io import DemoDataset
from dexfuture.eval.predictor.learned import LearnedForecaster
from dexfuture.eval.predictor.runner import iter_window_batches
from dexfuture.models.encoders import ensure_features, make_encoder
from dexfuture.sim.env import EnvConfig, TrackingEnv
from dexfuture.spec.layout import ACTION_DIM
from dexfuture.target_source import SCENE_ENTITY_FIELDS, SCENE_FRAME_FIELDS
from tests.control.test_predicted_source import CountingEncoder, episodes, tiny_predictor, view_of_episode  # noqa: F401
from tests.train.predictor_fixtures import write_tiny_dataset

FIELDS = list(SCENE_FRAME_FIELDS) + list(SCENE_ENTITY_FIELDS) + ["rgb", "wrist_pos", "wrist_lin_vel"]


@pytest.fixture(scope="module")
def tiny_ds(tmp_path_factory) -> DemoDataset:
    return DemoDataset(write_tiny_dataset(tmp_path_factory.mktemp("async") / "ds"))


class Gate:
    """Makes a model's forward wait until ``open()`` (the slow predictor of a real deployment)."""

    def __init__(self, model):
        self.event, self.calls, inner = threading.Event(), 0, model.forward

        def forward(inputs):
            self.calls += 1
            assert self.event.wait(timeout=30), "the test never opened the gate"
            return inner(inputs)

        model.forward = forward

    def open(self):
        self.event.set()


def _wait_done(src: PredictedTargets) -> None:
    if src._job is not None:
        src._job.future.result(timeout=30)


def _gated_source(tiny_ds):
    """An asynchronous source whose predictor waits at a gate, the episode it replays, its history length."""
    model = tiny_predictor()
    gate = Gate(model)
    src = PredictedTargets(model, refresh_stride=2, encoder=make_encoder("tiny_test"), precision="fp32",
                           asynchronous=True)  # fmt: skip
    return src, gate, tiny_ds.episode(0, fields=FIELDS), model.config.history


def test_the_control_step_never_waits_for_the_predictor(tiny_ds):
    src, gate, ep, k = _gated_source(tiny_ds)
    for t in range(6):  # the predictor is stuck the whole time
        view = view_of_episode(ep, t, k, 1, "cut_bread")
        if t == 0:
            src.reset(np.array([0]), view)
        t0 = time.perf_counter()
        ref = src.reference(view)
        assert time.perf_counter() - t0 < 5.0  # returns while the worker is blocked (would wait 30 s otherwise)
        np.testing.assert_allclose(ref.link_pos, view.live.link_pos)  # no forecast yet: hold the present
        np.testing.assert_allclose(ref.link_vel, 0)
        np.testing.assert_allclose(ref.joint_pos, ep["joint_pos"][t][None])
    deadline = time.perf_counter() + 10
    while gate.calls == 0 and time.perf_counter() < deadline:  # the worker encodes the window's frames first
        time.sleep(0.01)
    assert gate.calls == 1 and src.refreshes == 0  # one refresh in flight (stuck), none in place
    gate.open()
    _wait_done(src)
    view = view_of_episode(ep, 6, k, 1, "cut_bread")
    ref = src.reference(view)
    assert src.refreshes == 1 and src.staleness == {"refreshes": 1, "steps_sum": 6, "steps_max": 6}
    assert np.abs(ref.link_pos - view.live.link_pos).max() > 1e-4  # now following the forecast made at frame 0
    sync = PredictedTargets(tiny_predictor(), refresh_stride=100, encoder=make_encoder("tiny_test"), precision="fp32")
    v0 = view_of_episode(ep, 0, k, 1, "cut_bread")
    sync.reset(np.array([0]), v0)
    sync.reference(v0)
    later = dataclasses.replace(view_of_episode(ep, 6, k, 1, "cut_bread"), episode_start=np.array([False]))
    expected = sync.reference(later)
    np.testing.assert_allclose(ref.link_pos, expected.link_pos, atol=1e-6)  # counted from frame 0: offset 7
    src.close()


@pytest.mark.parametrize("stride", [1, 3])
def test_with_the_worker_done_by_each_next_step_it_is_the_sync_source_one_refresh_late(tiny_ds, stride):
    """Each window is taken at a due step and put in place at the next one; the target at frame t comes
    from the newest window taken before t, at offset t + 1 − r (the env's lookahead is 1); every frame
    encoded once."""
    model = tiny_predictor(clock_steps=6)
    k, horizons = model.config.history, model.config.horizons
    store = ensure_features(tiny_ds, make_encoder("tiny_test"), progress=False)
    offline = LearnedForecaster("offline", model, tiny_ds, store, precision="fp32")
    ep = tiny_ds.episode(0, fields=list(offline.fields) + ["rgb", "wrist_pos", "wrist_lin_vel"])
    length = tiny_ds.episodes[0]["length"]
    (batch,) = iter_window_batches(tiny_ds, [0], history=k, horizons=horizons, stride=1, fields=offline.fields,
                                   batch_size=length)  # fmt: skip
    expected = offline.predict({kk: v for kk, v in batch.items() if not kk.startswith("future/")})
    encoder = CountingEncoder()
    src = PredictedTargets(model, refresh_stride=stride, encoder=encoder, precision="fp32", asynchronous=True)
    windows, last = [], None
    for t in range(length - 1):
        view = view_of_episode(ep, t, k, 1, "cut_bread")
        if t == 0:
            src.reset(np.array([0]), view)
        before = src._job
        ref = src.reference(view)
        if t > 0:
            r = max(w for w in windows if w < t)
            h = min(t + 1 - r, len(horizons) - 1)  # h8's horizons are 0..8, one per step
            assert horizons[h] == min(t + 1 - r, horizons[-1])
            np.testing.assert_allclose(ref.link_pos[0], expected["link_pos"][r, h], atol=2e-5)
            np.testing.assert_allclose(ref.entity_pos[0, 0], expected["entity_pos"][r, h, 0], atol=2e-5)
        if src._job is not None and src._job is not before:  # a window went out at this step
            windows.append(t)
            last = t
        _wait_done(src)
    assert windows[:3] == [0, stride, 2 * stride]  # due as in the synchronous source, in place a step later
    assert encoder.frames == last + 1  # frames 0 .. the last window's, once each
    src.close()


def test_a_refresh_for_an_ended_episode_is_dropped(tiny_ds):
    src, gate, ep, k = _gated_source(tiny_ds)
    view = view_of_episode(ep, 3, k, 1, "cut_bread")
    src.reset(np.array([0]), view)
    src.reference(view)  # window at frame 3 of the first episode, stuck in the worker
    again = view_of_episode(ep, 0, k, 1, "cut_bread")  # the env starts a new episode
    src.reset(np.array([0]), again)
    src.reference(again)
    gate.open()
    _wait_done(src)
    nxt = dataclasses.replace(view_of_episode(ep, 1, k, 1, "cut_bread"), episode_start=np.array([False]))
    ref = src.reference(nxt)
    assert src.refreshes == 0 and src.staleness["refreshes"] == 0  # dropped, not put in place
    np.testing.assert_allclose(ref.link_pos, nxt.live.link_pos)  # still holding; a new window went out
    assert src._job is not None
    src.close()
    assert src._worker is None


def test_the_asynchronous_mode_needs_live_observations(tiny_ds):
    from dexfuture.control.predicted import DemoObservations

    with pytest.raises(ValueError, match="asynchronous mode and forecast delays run on live observations"):
        PredictedTargets(tiny_predictor(use_vision=False), observations=DemoObservations(tiny_ds), asynchronous=True)
    with pytest.raises(ValueError, match="forecast delays run on live observations"):
        PredictedTargets(tiny_predictor(use_vision=False), observations=DemoObservations(tiny_ds), forecast_delay=2)


def test_the_env_runs_the_asynchronous_source(episodes):  # noqa: F811
    model = tiny_predictor(entity_slots=4, num_anchors=16)
    src = PredictedTargets(model, refresh_stride=2, encoder=make_encoder("tiny_test"), precision="fp32",
                           asynchronous=True)  # fmt: skip
    env = TrackingEnv(episodes, EnvConfig(num_envs=2, seed=0), src)
    env.reset()
    for _ in range(12):
        obs, *_ = env.step(np.zeros((2, ACTION_DIM)))
        assert np.all(np.isfinite(obs["target"]))
    state = env.get_state()  # waits for the refresh in flight
    assert src._job is None and src.refreshes >= 2
    env.set_state(state)
    env.close()
    src.close()


@pytest.mark.parametrize("delay", [1, 3])
def test_a_forecast_delay_puts_each_forecast_in_place_d_steps_after_its_window(tiny_ds, delay):
    """The deterministic twin of the thread: a window at a due frame r becomes the target at r + D (counted
    from r), the env holds until its first forecast arrives and no refresh is due while one waits."""
    model = tiny_predictor(clock_steps=6)
    k = model.config.history
    ep = tiny_ds.episode(0, fields=FIELDS)
    stride = 2
    delayed = PredictedTargets(model, refresh_stride=stride, encoder=make_encoder("tiny_test"), precision="fp32",
                               forecast_delay=delay)  # fmt: skip
    at_once = PredictedTargets(model, refresh_stride=1, encoder=make_encoder("tiny_test"), precision="fp32")
    forecasts, last_window = {}, None
    for t in range(12):
        view = view_of_episode(ep, t, k, 1, "cut_bread")
        if t == 0:
            delayed.reset(np.array([0]), view)
            at_once.reset(np.array([0]), view)
        at_once.reference(view)
        forecasts[t] = {f: v.copy() for f, v in at_once._pred.items()}  # the forecast made at frame t
        before = delayed.refreshes
        ref = delayed.reference(view)
        if t < delay:
            np.testing.assert_allclose(ref.link_pos, view.live.link_pos)  # nothing arrived yet: hold
            continue
        if delayed.refreshes > before:
            last_window = int(delayed._refresh_frame[0])
            assert last_window == t - delay  # arrived D steps after its window
        h = min(t + 1 - last_window, model.config.horizons[-1])
        np.testing.assert_allclose(ref.link_pos[0], forecasts[last_window]["link_pos"][0, h], atol=1e-6)
    # windows every max(S, D) steps: none is due while a forecast waits
    assert delayed.staleness["steps_max"] == delay and delayed.staleness["refreshes"] >= 2
    state = delayed.get_state()
    assert all({"ids", "frames", "episodes", "ref"} <= set(d) and d["ref"] and d["future"] is None
               for d in state["delayed"])  # fmt: skip
    restored = PredictedTargets(model, refresh_stride=stride, encoder=make_encoder("tiny_test"), precision="fp32",
                                forecast_delay=delay)  # fmt: skip
    restored.set_state(state)
    for t in range(12, 16):  # a restored source continues exactly, its waiting forecasts included
        view = view_of_episode(ep, t, k, 1, "cut_bread")
        np.testing.assert_array_equal(restored.reference(view).link_pos, delayed.reference(view).link_pos)
    with pytest.raises(ValueError, match="forecast_delay"):
        PredictedTargets(model, forecast_delay=2, asynchronous=True, encoder=make_encoder("tiny_test"))


def test_the_worker_runs_on_its_own_torch_threads(tiny_ds):
    import torch

    model = tiny_predictor()
    seen, inner = [], model.forward

    def forward(inputs):
        seen.append((threading.current_thread().name, torch.get_num_threads()))
        return inner(inputs)

    model.forward = forward
    main_threads = torch.get_num_threads()
    src = PredictedTargets(model, refresh_stride=2, encoder=make_encoder("tiny_test"), precision="fp32",
                           asynchronous=True, worker_threads=1)  # fmt: skip
    ep = tiny_ds.episode(0, fields=FIELDS)
    view = view_of_episode(ep, 0, model.config.history, 1, "cut_bread")
    src.reset(np.array([0]), view)
    src.reference(view)
    _wait_done(src)
    src.close()
    assert seen and seen[0][0].startswith("dexfuture-predictor") and seen[0][1] == 1
    assert torch.get_num_threads() == main_threads
    with pytest.raises(ValueError, match="worker_threads"):
        PredictedTargets(model, asynchronous=True, worker_threads=-1, encoder=make_encoder("tiny_test"))
