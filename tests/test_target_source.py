"""Target sources see a narrow per-step view, never the env; one can be written without importing the sim."""

import subprocess
import sys
import textwrap

import numpy as np
import pytest

from dexfuture.control.target_sources import make_target_source
from dexfuture.data.demos.generate import iter_demos
from dexfuture.sim.entities import EntitySpec
from dexfuture.sim.env import EnvConfig, EpisodeData, TrackingEnv
from dexfuture.spec.layout import ACTION_DIM
from dexfuture.spec.target_layout import CURRENT_STATE_BLOCKS, REFERENCE_BLOCKS, split_target
from dexfuture.target_source import SourceNeeds, TargetSource, TargetView


def test_a_source_is_written_and_run_without_importing_the_sim_or_mujoco():
    code = textwrap.dedent("""
        import sys
        import numpy as np
        from dexfuture.target_source import SourceNeeds, TargetSource, TargetView
        from dexfuture.targets import LiveState, Reference, STATE_FIELD_SHAPES

        class Hold:
            name = "hold"
            needs = SourceNeeds(state_history=2)
            def reset(self, env_ids, view): self.started = list(env_ids)
            def reference(self, view):
                live = view.live.to_dict()
                extra = {"tip_entity_dist": np.zeros((view.num_envs, 2, 5)),
                         "joint_pos": np.zeros((view.num_envs, 2, 22))}
                return Reference(**live, **extra)

        n = 3
        live = LiveState(**{k: np.zeros((n, *STATE_FIELD_SHAPES[k])) for k in LiveState.fields()})
        view = TargetView(frame=np.zeros(n, int), target_frame=np.ones(n, int), episode_length=np.full(n, 50),
                          live=live, entity_bps=np.zeros((n, 2, 128)), task=("a",) * n, episode_start=np.ones(n, bool))
        src = Hold()
        assert isinstance(src, TargetSource)
        src.reset(np.arange(n), view)
        assert src.reference(view).batch_shape == (n,)
        bad = [m for m in sys.modules if m.startswith("dexfuture.sim") or m == "mujoco" or m == "torch"]
        assert not bad, bad
        print("ok")
    """)
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
    assert out.returncode == 0 and out.stdout.strip() == "ok", out.stderr


class _Recorder:
    """Asks for everything a predictor would: state history and two past RGB frames (tiny)."""

    name = "recorder"
    needs = SourceNeeds(demo_reference=True, state_history=2, rgb=True, rgb_history=1, rgb_size=32)

    def __init__(self):
        self.views: list[TargetView] = []
        self.resets: list[np.ndarray] = []

    def reset(self, env_ids, view):
        self.resets.append(np.array(env_ids))

    def reference(self, view):
        self.views.append(view)
        return view.demo_reference(view.target_frame)


@pytest.fixture(scope="module")
def episodes():
    demos = iter_demos(["cut_bread", "stir_bowl"], 1, render=False)
    return [EpisodeData(k, meta["task"], frames, [EntitySpec.from_json(e) for e in meta["entities"]], meta)
            for k, (frames, _, meta, _) in enumerate(demos)]  # fmt: skip


def test_the_view_holds_what_the_source_asked_for(episodes):
    src = _Recorder()
    env = TrackingEnv(episodes, EnvConfig(num_envs=2, seed=0), src)
    env.reset()
    v0 = src.views[-1]
    assert v0.episode_start.all() and sorted(src.resets[0].tolist()) == [0, 1]
    assert v0.state_history.batch_shape == (2, 3) and v0.rgb.shape == (2, 2, 32, 32, 3)
    assert v0.intrinsics.shape == (2, 3, 3) and v0.extrinsics.shape == (2, 4, 4)
    # the intrinsics are those of the frames the source gets (32 px), not of the scene's 224 px camera
    np.testing.assert_allclose(v0.intrinsics[:, :2, 2], 16.0)
    scene_k = env.sim.scenes[0].intrinsics
    np.testing.assert_allclose(v0.intrinsics[0, 0, 0], scene_k[0, 0] * 32 / scene_k[1, 2] / 2)
    np.testing.assert_array_equal(v0.state_history.wrist_pos[:, 0], v0.live.wrist_pos)  # start: repeated
    np.testing.assert_array_equal(v0.target_frame, v0.frame + env.config.lookahead)
    for _ in range(3):
        env.step(np.zeros((2, ACTION_DIM)))
    v = src.views[-1]
    assert not v.episode_start.any()
    np.testing.assert_array_equal(v.state_history.wrist_pos[:, -1], v.live.wrist_pos)
    np.testing.assert_array_equal(v.state_history.wrist_pos[:, -2], src.views[-2].live.wrist_pos)
    np.testing.assert_array_equal(v.rgb[:, 0], src.views[-2].rgb[:, 1])  # oldest first, shifted by one
    assert v.rgb[:, -1].std() > 0  # a rendered image, not zeros
    env.close()


def test_a_source_without_privileged_needs_gets_no_demo_reference(episodes):
    seen = []

    class Blind:
        name = "blind"
        needs = SourceNeeds()

        def reset(self, env_ids, view):
            pass

        def reference(self, view):
            seen.append(view)
            return None

    env = TrackingEnv(episodes, EnvConfig(num_envs=2, seed=0), Blind())
    obs = env.reset()
    assert seen[-1].demo_reference is None and seen[-1].state_history is None and seen[-1].rgb is None
    np.testing.assert_array_equal(obs["target"], env.builder.build_current(seen[-1].live, seen[-1].entity_bps))
    env.close()


def _target_blocks(obs: dict) -> dict[str, np.ndarray]:
    return split_target(obs["target"])


def _with_another_future(episodes):
    """The same episodes with every frame after the first moved: another future, the same start."""
    out = []
    for ep in episodes:
        frames = {k: np.array(v, copy=True) for k, v in ep.frames.items()}
        for name in ("wrist_pos", "link_pos", "entity_pos"):
            frames[name][1:] += 0.03
        for name in ("wrist_lin_vel", "link_vel", "entity_lin_vel", "wrist_ang_vel", "entity_ang_vel"):
            frames[name][1:] = -frames[name][1:] + 0.1
        frames["tip_entity_dist"][1:] += 0.02
        out.append(EpisodeData(ep.index, ep.task, frames, ep.entities, ep.meta))
    return out


def test_the_no_target_observation_is_the_current_state_without_the_future(episodes):
    """``none``: the target's current-state entries equal the demo oracle's for the same state, every
    reference entry is 0, and another future reference changes no observation at all."""
    cfg = EnvConfig(num_envs=2, seed=0, num_threads=1)
    demo, none = (
        TrackingEnv(episodes, cfg, make_target_source("demo")),
        TrackingEnv(episodes, cfg, make_target_source("none")),
    )
    demo_obs, none_obs = demo.reset(), none.reset()
    np.testing.assert_array_equal(demo.live_state().link_pos, none.live_state().link_pos)  # the same state
    d, b = _target_blocks(demo_obs), _target_blocks(none_obs)
    for name in CURRENT_STATE_BLOCKS:
        np.testing.assert_array_equal(b[name], d[name], err_msg=name)
        assert b[name].any(), name
    for name in REFERENCE_BLOCKS:
        assert not b[name].any(), name
    for group in ("proprio", "privileged"):
        np.testing.assert_array_equal(none_obs[group], demo_obs[group])
    demo.close()

    other = TrackingEnv(_with_another_future(episodes), cfg, make_target_source("none"))
    other_obs = other.reset()
    rng = np.random.default_rng(0)
    for step in range(4):  # within the failure grace period: no env resets
        for k in none_obs:
            np.testing.assert_array_equal(other_obs[k], none_obs[k], err_msg=f"{k}, step {step}")
        action = rng.uniform(-0.2, 0.2, size=(2, ACTION_DIM))
        none_obs, other_obs = none.step(action)[0], other.step(action)[0]
    none.close()
    other.close()
    # the demo oracle does see the other future
    oracle = TrackingEnv(_with_another_future(episodes), cfg, make_target_source("demo"))
    assert not np.array_equal(oracle.reset()["target"], demo_obs["target"])
    oracle.close()


def test_registered_sources_implement_the_protocol():
    for name in ("demo", "none"):
        assert isinstance(make_target_source(name), TargetSource)
    with pytest.raises(TypeError, match="TargetSource"):
        TrackingEnv([object()], EnvConfig(num_envs=1), target_source=object())  # type: ignore[arg-type]
