"""The MuJoCo Warp backend (dexfuture.sim.mjwarp) against MuJoCo C, on Warp's CPU device, every task.

Each task's two demos run as one batch of 2 envs, tracking their demo targets (zero residual) for
:data:`STEPS` control steps, once with ``backend="c"`` and once with ``backend="mjwarp"``; both on the
task's one structure. Warp computes in float32, C in float64, so the trajectories agree to a tolerance:
every hand link and entity within :data:`TOL_M` at every step, the same episode ends, no NaN, and the
contacts that hold the tools: where a hand touches its own entity in C, it does in Warp too.
"""

from __future__ import annotations

import numpy as np
import pytest

pytest.importorskip("mujoco_warp")

from dexfuture.control.target_sources import make_target_source  # noqa: E402
from dexfuture.data.tasks import registered_tasks  # noqa: E402
from dexfuture.sim.env import EnvConfig, TrackingEnv  # noqa: E402
from dexfuture.sim.scene import HAND_ENTITY_SLOT  # noqa: E402

STEPS = 40  # control steps (0.67 s at 60 Hz, 160 physics steps)
TOL_M = 0.002  # m: link and entity positions, Warp vs C, at every step
HELD_SHARE = 0.9  # of the (step, env, hand) where C has the hand on its entity, Warp has it too


def _own_entity_touch(scene, geom1: np.ndarray, geom2: np.ndarray) -> np.ndarray:
    """``(2,)`` bool: hand h is in contact with its own entity (right ↔ tool, left ↔ object)."""
    body = scene.model.geom_bodyid
    out = np.zeros(2, bool)
    for h, slot in enumerate(HAND_ENTITY_SLOT):
        if slot >= scene.num_entities:
            continue
        hand, ent = set(scene.hand_body_ids[h].tolist()), set(scene.entity_geoms(slot).tolist())
        for a, b in zip(geom1.tolist(), geom2.tolist()):
            if (body[a] in hand and b in ent) or (body[b] in hand and a in ent):
                out[h] = True
                break
    return out


def _rollout(episodes, backend: str) -> dict[str, np.ndarray]:
    cfg = EnvConfig(num_envs=2, num_threads=1, thresholds="test", backend=backend, warp_device="cpu",
                    one_structure_per_task=True)  # fmt: skip
    env = TrackingEnv(episodes, cfg, make_target_source("demo"))
    env.reset(np.arange(2))
    out: dict[str, list] = {"link": [], "entity": [], "done": [], "touch": [], "reward": []}
    for _ in range(STEPS):
        _, reward, terminated, truncated, _ = env.step(np.zeros((2, env.action_dim)))
        live = env.live_state()
        out["link"].append(live.link_pos.copy())
        out["entity"].append(live.entity_pos[:, :2].copy())
        out["done"].append(terminated | truncated)
        out["reward"].append(reward)
        touch = []
        for i in range(2):
            if backend == "mjwarp":
                g1, g2, _ = env.sim.contacts(i)
            else:
                d = env.sim.datas[i]
                g1, g2 = d.contact.geom1[: d.ncon], d.contact.geom2[: d.ncon]
            touch.append(_own_entity_touch(env.sim.scenes[i], g1, g2))
        out["touch"].append(np.stack(touch))
    if backend == "mjwarp":
        out["structures"] = [env.sim.num_structures]
    env.close()
    return {k: np.asarray(v) for k, v in out.items()}


@pytest.mark.parametrize("task", registered_tasks())
def test_warp_rollout_matches_c(two_per_task_episodes, task):
    episodes = [ep for ep in two_per_task_episodes if ep.task == task]
    c, w = _rollout(episodes, "c"), _rollout(episodes, "mjwarp")
    assert int(w["structures"][0]) == 1  # the task's two demos are worlds of one batched model
    for k in ("link", "entity", "reward"):
        assert np.isfinite(w[k]).all(), k
    link_err = np.linalg.norm(w["link"] - c["link"], axis=-1).max()
    entity_err = np.linalg.norm(w["entity"] - c["entity"], axis=-1).max()
    assert link_err < TOL_M and entity_err < TOL_M, (link_err, entity_err)
    np.testing.assert_array_equal(w["done"], c["done"])
    held_c = c["touch"]
    assert held_c.sum() > 0  # the demos hold their tools in these first steps
    assert (w["touch"] & held_c).sum() >= HELD_SHARE * held_c.sum(), (w["touch"].sum(), held_c.sum())


def test_warp_env_resumes_exactly(two_per_task_episodes):
    """get_state → set_state on a fresh mjwarp env continues bit for bit (the device state is what the host
    mirrors hold: every integration field comes back after each step and is uploaded on restore)."""
    episodes = [ep for ep in two_per_task_episodes if ep.task == "pour_mug"]
    cfg = EnvConfig(num_envs=2, num_threads=1, thresholds="test", backend="mjwarp", warp_device="cpu")
    zero = np.zeros((2, 56))

    def run(env, steps):
        return [np.concatenate([o["proprio"], o["privileged"]], 1) for o, *_ in (env.step(zero) for _ in range(steps))]

    a = TrackingEnv(episodes, cfg, make_target_source("demo"))
    a.reset(np.arange(2))
    run(a, 8)
    state = a.get_state()
    straight = run(a, 8)
    b = TrackingEnv(episodes, cfg, make_target_source("demo"))
    b.reset(np.arange(2))
    b.set_state(state)
    resumed = run(b, 8)
    np.testing.assert_array_equal(np.stack(resumed), np.stack(straight))
    a.close()
    b.close()


def test_step_observers_refuse_the_device_backend(two_per_task_episodes):
    """An observer reads contacts from MjData; the mjwarp backend's mirrors do not hold them: refused in one line."""
    from dexfuture.eval.rollout import EvalConfig, evaluate_policy

    with pytest.raises(ValueError, match="observe with backend 'c'"):
        evaluate_policy(None, two_per_task_episodes, EvalConfig(episodes_per_task=1),
                        env_config=EnvConfig(backend="mjwarp"), observe=lambda *a: None)  # fmt: skip
