"""The ``predicted`` target source: the predictor run online as the paper's receding-horizon target.

What must hold: fed a recorded episode step by step it predicts exactly what the offline evaluator
predicts on that episode's windows (ring alignment, masks, features, field names); every frame is
encoded once; refreshes come every S steps; between refreshes the reference moves along the predicted
horizons; in the env, the live scene frame means what a recorded frame means.
"""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
import torch

from dexfuture.control.predicted import DemoObservations, PredictedTargets
from dexfuture.control.target_sources import make_target_source
from dexfuture.data.demos.base import record_demo
from dexfuture.data.demos.generate import iter_demos, make_demo, scene_config
from dexfuture.data.io import DemoDataset
from dexfuture.eval.predictor.learned import LearnedForecaster
from dexfuture.eval.predictor.runner import iter_window_batches
from dexfuture.geometry.rotations import quat_slerp
from dexfuture.models.encoders import ensure_features, make_encoder
from dexfuture.models.predictor.batch import EPISODE_FIELDS, HISTORY_FIELDS
from dexfuture.models.predictor.config import HORIZON_SCHEDULES, PredictorConfig
from dexfuture.models.predictor.model import FuturePredictor
from dexfuture.sim.entities import EntitySpec
from dexfuture.sim.env import EnvConfig, EpisodeData, TrackingEnv
from dexfuture.sim.env.tracking import _push_fields
from dexfuture.spec.layout import ACTION_DIM
from dexfuture.spec.target_layout import REFERENCE_BLOCKS, split_target
from dexfuture.target_source import SCENE_ENTITY_FIELDS, SCENE_FRAME_FIELDS, TargetSource, TargetView
from dexfuture.targets import LiveState
from tests.train.predictor_fixtures import TINY_MODEL, write_tiny_dataset


def tiny_predictor(seed: int = 0, **kw) -> FuturePredictor:
    """A random predictor whose every layer is live (the zero-initialised ones perturbed), reading the
    tiny encoder's 8 × 4 × 4 grid of 32 px frames."""
    base = dict(encoder="tiny_test", feature_dim=8, feature_grid=(4, 4), image_size=(32, 32), entity_slots=2,
                num_anchors=4, history=2, horizons=HORIZON_SCHEDULES["h8"], **TINY_MODEL)  # fmt: skip
    torch.manual_seed(seed)
    model = FuturePredictor(PredictorConfig(**{**base, **kw}))
    g = torch.Generator().manual_seed(seed + 1)
    with torch.no_grad():
        for p in model.parameters():
            if not torch.any(p != 0):
                p.copy_(torch.randn(p.shape, generator=g) * 0.05)
        for name, buf in model.heads.named_buffers():  # per-horizon change scales (set from data in training)
            if name.startswith("scale_"):
                buf.copy_(torch.linspace(0.01, 0.05, buf.shape[0]).reshape(-1, *([1] * (buf.ndim - 1))).expand_as(buf))
    return model.eval()


class CountingEncoder(torch.nn.Module):
    """The tiny encoder, counting the frames it is asked to encode."""

    def __init__(self):
        super().__init__()
        self.inner = make_encoder("tiny_test")
        self.name, self.feature_dim, self.grid = self.inner.name, self.inner.feature_dim, self.inner.grid
        self.frames = 0

    def forward(self, rgb):
        self.frames += len(rgb)
        return self.inner(rgb)


def view_of_episode(ep: dict, t: int, k: int, target_offset: int, task: str, episode: int = 0) -> TargetView:
    """The view an env replaying ``ep`` exactly would give at frame ``t`` (one env)."""
    idx = np.clip(np.arange(t - k, t + 1), 0, None)  # oldest first; the first frame repeated at the start
    live = LiveState(
        wrist_pos=ep["wrist_pos"][t], wrist_quat=ep["wrist_quat"][t], wrist_lin_vel=ep["wrist_lin_vel"][t],
        wrist_ang_vel=ep["wrist_ang_vel"][t], link_pos=ep["link_pos"][t], link_vel=ep["link_vel"][t],
        entity_pos=ep["entity_pos"][t, :2], entity_quat=ep["entity_quat"][t, :2],
        entity_lin_vel=ep["entity_lin_vel"][t, :2], entity_ang_vel=ep["entity_ang_vel"][t, :2],
    )  # fmt: skip
    live = LiveState(**{f: v[None] for f, v in live.to_dict().items()})
    return TargetView(
        frame=np.array([t]), target_frame=np.array([t + target_offset]), episode_length=np.array([len(ep["rgb"])]),
        live=live, entity_bps=ep["entity_bps"][None, :2], task=(task,), episode_start=np.array([t == 0]),
        scene_frames={f: ep[f][idx][None] for f in SCENE_FRAME_FIELDS},
        scene_entities={f: ep[f][None] for f in SCENE_ENTITY_FIELDS}, rgb=ep["rgb"][idx][None],
        demo_episode=np.array([episode]),
    )  # fmt: skip


@pytest.fixture(scope="module")
def tiny_ds(tmp_path_factory) -> DemoDataset:
    return DemoDataset(write_tiny_dataset(tmp_path_factory.mktemp("src") / "ds"))


def test_the_scene_fields_are_the_predictors_history_fields():
    assert set(HISTORY_FIELDS) <= set(SCENE_FRAME_FIELDS)
    assert set(EPISODE_FIELDS) == set(SCENE_ENTITY_FIELDS)


@pytest.mark.parametrize("stride, inputs", [(1, "live"), (3, "live"), (3, "demo")])
def test_online_predictions_equal_the_offline_forecaster_and_each_frame_is_encoded_once(tiny_ds, stride, inputs):
    """``live``: from the view's scene frames and RGB (encoded once each); ``demo``: from the recorded demo
    and its feature cache (stage 1). The predictor reads the task clock, so the online clock must be the
    recorded frame index the offline windows give it."""
    model = tiny_predictor(clock_steps=6)
    k, horizons = model.config.history, model.config.horizons
    store = ensure_features(tiny_ds, make_encoder("tiny_test"), progress=False)
    offline = LearnedForecaster("offline", model, tiny_ds, store, precision="fp32")
    episode = 0
    fields = list(offline.fields) + ["rgb", "wrist_pos", "wrist_lin_vel"]
    ep = tiny_ds.episode(episode, fields=fields)
    task = tiny_ds.episodes[episode]["task"]
    length = tiny_ds.episodes[episode]["length"]
    (batch,) = iter_window_batches(tiny_ds, [episode], history=k, horizons=horizons, stride=1,
                                   fields=offline.fields, batch_size=length)  # fmt: skip
    expected = offline.predict({kk: v for kk, v in batch.items() if not kk.startswith("future/")})
    encoder = CountingEncoder()
    if inputs == "live":
        src = PredictedTargets(model, refresh_stride=stride, encoder=encoder, precision="fp32")
        assert src.needs.scene_history == k and src.needs.rgb_history == k and not src.needs.demo_episode
    else:
        obs = DemoObservations(tiny_ds, store)
        src = PredictedTargets(model, refresh_stride=stride, observations=obs, precision="fp32")
        assert src.needs.demo_episode and src.needs.scene_history is None and not src.needs.rgb
    assert isinstance(src, TargetSource)
    offset = 1  # the env's lookahead
    for t in range(length - 1):
        view = view_of_episode(ep, t, k, offset, task)
        if inputs == "demo":  # the recorded demo only: nothing of the live scene
            view = dataclasses.replace(view, scene_frames=None, scene_entities=None, rgb=None)
        if t == 0:
            src.reset(np.array([0]), view)
        ref = src.reference(view)
        r = t - t % stride  # the frame of the last refresh
        h = t - r + offset  # steps after it the target is for
        np.testing.assert_allclose(ref.link_pos[0], expected["link_pos"][r, h], atol=2e-5)
        np.testing.assert_allclose(ref.entity_pos[0, 0], expected["entity_pos"][r, h, 0], atol=2e-5)
    last_refresh = (length - 2) - (length - 2) % stride
    assert src.refreshes == last_refresh // stride + 1
    assert encoder.frames == (last_refresh + 1 if inputs == "live" else 0)  # frames 0 .. last refresh, each once


def test_between_refreshes_the_reference_follows_the_horizons(tiny_ds):
    src = PredictedTargets(tiny_predictor(horizons=(0, 4, 8)), refresh_stride=8, encoder=make_encoder("tiny_test"))
    ep = tiny_ds.episode(0, fields=list(SCENE_FRAME_FIELDS) + list(SCENE_ENTITY_FIELDS) + [
        "rgb", "wrist_pos", "wrist_lin_vel"])  # fmt: skip
    view = view_of_episode(ep, 0, 2, 0, "cut_bread")
    src.reset(np.array([0]), view)
    at = {0: src.reference(view)}
    later = dataclasses.replace(view, episode_start=np.array([False]))  # the same step, viewed again
    at |= {h: src.reference(dataclasses.replace(later, target_frame=np.array([h]))) for h in (2, 4, 8, 12)}
    assert src.refreshes == 1
    np.testing.assert_allclose(at[2].link_pos, (at[0].link_pos + at[4].link_pos) / 2, atol=1e-9)
    np.testing.assert_allclose(at[2].wrist_quat, quat_slerp(at[0].wrist_quat, at[4].wrist_quat, 0.5), atol=1e-9)
    np.testing.assert_allclose(at[12].link_pos, at[8].link_pos)  # clamped to the last horizon
    assert np.abs(at[8].link_pos - at[0].link_pos).max() > 1e-4  # the horizons differ


def test_predictors_by_task_answer_only_their_tasks(tiny_ds):
    a, b = tiny_predictor(seed=0), tiny_predictor(seed=5)
    enc = make_encoder("tiny_test")
    ep = tiny_ds.episode(0, fields=list(SCENE_FRAME_FIELDS) + list(SCENE_ENTITY_FIELDS) + [
        "rgb", "wrist_pos", "wrist_lin_vel"])  # fmt: skip
    refs = {}
    for name, source in {"a": PredictedTargets(a, encoder=enc), "b": PredictedTargets(b, encoder=enc),
                         "routed": PredictedTargets({"cut_bread": b, "pour_mug": a}, encoder=enc)}.items():  # fmt: skip
        view = view_of_episode(ep, 0, 2, 1, "cut_bread")
        source.reset(np.array([0]), view)
        refs[name] = source.reference(view).link_pos
    np.testing.assert_allclose(refs["routed"], refs["b"])
    assert np.abs(refs["a"] - refs["b"]).max() > 1e-4
    with pytest.raises(ValueError, match="no predictor for task"):
        routed = PredictedTargets({"pour_mug": a}, encoder=enc)
        routed.reference(view_of_episode(ep, 0, 2, 1, "cut_bread"))
    with pytest.raises(ValueError, match="differ in history"):
        PredictedTargets({"cut_bread": a, "pour_mug": tiny_predictor(history=3)}, encoder=enc)


def test_history_push_adds_one_entry_per_step():
    cur = {"x": np.array([[1.0], [2.0]])}
    h = _push_fields(None, cur, 2, np.array([True, True]), advance=True)
    assert h["x"].shape == (2, 3, 1) and np.all(h["x"][:, :, 0] == [[1, 1, 1], [2, 2, 2]])
    h = _push_fields(h, {"x": np.array([[3.0], [4.0]])}, 2, np.array([False, False]), advance=True)
    assert np.all(h["x"][:, :, 0] == [[1, 1, 3], [2, 2, 4]])
    # a second view within the step (env 1 was reset): replaces the newest entry, adds none
    h = _push_fields(h, {"x": np.array([[3.0], [9.0]])}, 2, np.array([False, True]), advance=False)
    assert np.all(h["x"][:, :, 0] == [[1, 1, 3], [9, 9, 9]])


def test_the_live_scene_frame_means_what_a_recorded_frame_means():
    scene, demo = make_demo("stir_bowl", 3, scene_config(224))
    frames, episode, _ = record_demo(scene, demo)
    import mujoco

    data = mujoco.MjData(scene.model)
    for t in (0, demo.num_frames // 2):
        scene.set_configuration(data, wrist_pos=demo.wrist_pos[t], wrist_quat=demo.wrist_quat[t],
                                joint_pos=demo.joint_pos[t], entity_pos=demo.entity_pos[t],
                                entity_quat=demo.entity_quat[t], forward=True)  # fmt: skip
        live = scene.scene_frame(data)
        assert set(live) == set(SCENE_FRAME_FIELDS)
        for f in ("link_pos", "link_uv", "wrist_quat", "joint_pos", "tip_entity_dist", "entity_pos", "entity_quat",
                  "entity_uv", "anchor_pos", "anchor_uv"):  # fmt: skip
            np.testing.assert_allclose(live[f], frames[f][t], atol=1e-4, err_msg=f)
    ents = scene.scene_entities()
    for f in SCENE_ENTITY_FIELDS:
        np.testing.assert_array_equal(ents[f], episode[f])


@pytest.fixture(scope="module")
def episodes():
    demos = iter_demos(["cut_bread", "stir_bowl"], 1, render=False)
    return [EpisodeData(k, meta["task"], frames, [EntitySpec.from_json(e) for e in meta["entities"]], meta)
            for k, (frames, _, meta, _) in enumerate(demos)]  # fmt: skip


def test_the_env_runs_the_predicted_source(episodes):
    scene_slots = 4
    model = tiny_predictor(entity_slots=scene_slots, num_anchors=16)
    encoder = CountingEncoder()
    src = make_target_source("predicted", predictor=model, refresh_stride=4, encoder=encoder)
    env = TrackingEnv(episodes, EnvConfig(num_envs=2, seed=0), src)
    obs = env.reset()
    views = []
    inner = src.reference

    def spy(view):
        views.append(view)
        return inner(view)

    src.reference = spy
    for _ in range(9):
        obs, *_ = env.step(np.zeros((2, ACTION_DIM)))
    v = views[-1]
    assert v.rgb.shape == (2, 3, 32, 32, 3)
    for f, (shape, _) in SCENE_FRAME_FIELDS.items():
        want = tuple({"E": scene_slots, "A": 16}.get(d, d) for d in shape)
        assert v.scene_frames[f].shape == (2, 3, *want), f
    # the view's uv are pixels of its 32 px frames
    uv_224 = env.sim.scenes[0].project(v.live.link_pos[0])
    np.testing.assert_allclose(v.scene_frames["link_uv"][0, -1], uv_224 * 32 / 224, rtol=1e-4, atol=1e-3)
    assert src.refreshes == 2 * 3  # steps 0, 4 and 8 for both envs
    assert encoder.frames == 2 * 7  # the frames the refreshes read (0; 2, 3, 4; 6, 7, 8), once each
    blocks = split_target(obs["target"])
    ref = np.concatenate([blocks[b].reshape(2, -1) for b in REFERENCE_BLOCKS], axis=1)
    assert np.all(np.isfinite(obs["target"])) and np.abs(ref).max() > 0
    # the predicted future drawn as a ghost over an evaluation frame
    from dexfuture.eval.rollout import _with_forecast
    from dexfuture.sim.render import EgoRenderer

    renderer = EgoRenderer(env.sim.scenes[0].model, height=96, width=96)
    frame = renderer.render(env.sim.datas[0])
    renderer.close()
    ghost = _with_forecast(frame, src, 0, env)
    links = src.forecast(0)
    assert links.shape == (len(model.config.horizons), 2, 28, 3) and ghost.shape == frame.shape
    changed = np.abs(ghost.astype(int) - frame.astype(int)).sum(-1) > 30
    assert 0 < changed.mean() < 0.5
    state = env.get_state()
    before = {f: x.copy() for f, x in env._scene_frames.items()}
    env.set_state(state)
    for f, x in before.items():  # restoring adds no history entry
        np.testing.assert_array_equal(env._scene_frames[f], x)
    env.close()


def test_a_restored_env_continues_bit_identically_with_the_predicted_source(episodes):
    """The source's stored predictions, refresh frames and feature ring travel with the env's state: a fresh
    env + source restored from it (mid-way between refreshes) gives the same observations as the original."""
    model = tiny_predictor(entity_slots=4, num_anchors=16)

    def make():
        src = PredictedTargets(model, refresh_stride=3, encoder=make_encoder("tiny_test"), precision="fp32")
        return TrackingEnv(episodes, EnvConfig(num_envs=2, seed=0), src)

    env = make()
    env.reset()
    rng = np.random.default_rng(1)
    for _ in range(4):
        env.step(rng.uniform(-0.3, 0.3, size=(2, ACTION_DIM)))
    state = env.get_state()
    actions = rng.uniform(-0.3, 0.3, size=(6, 2, ACTION_DIM))
    first = [env.step(a)[0] for a in actions]
    other = make()
    other.reset()
    other.set_state(state)
    again = [other.step(a)[0] for a in actions]
    assert other.target_source.refreshes == env.target_source.refreshes
    for o1, o2 in zip(first, again):
        for k in o1:
            np.testing.assert_array_equal(o1[k], o2[k], err_msg=k)
    env.close()
    other.close()
