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
    assert not obs["target"].any()
    env.close()


def test_registered_sources_implement_the_protocol():
    for name in ("demo", "none"):
        assert isinstance(make_target_source(name), TargetSource)
    with pytest.raises(TypeError, match="TargetSource"):
        TrackingEnv([object()], EnvConfig(num_envs=1), target_source=object())  # type: ignore[arg-type]
