"""One model structure per task (dexfuture.sim.structure): the pad plan, and that pads change no physics."""

from __future__ import annotations

import numpy as np
import pytest

from dexfuture.control.target_sources import make_target_source
from dexfuture.sim.entities import EntitySpec, Primitive
from dexfuture.sim.env import EnvConfig, TrackingEnv
from dexfuture.sim.env.tracking import task_pads
from dexfuture.sim.scene import Scene
from dexfuture.sim.structure import PAD_SIZE_M, pad_plan, runs

PADDED_TASKS = ("pour_mug", "stir_bowl")  # the tasks that draw a count of parts (wall panels)


def _structure(model) -> tuple:
    return (model.nq, model.nv, model.nbody, model.ngeom, tuple(model.geom_type), tuple(model.geom_bodyid),
            tuple(model.geom_contype), tuple(model.geom_conaffinity), tuple(model.body_parentid))  # fmt: skip


def _entity(name: str, kind_counts: list[tuple[str, str, int]], type_: str = "tool") -> EntitySpec:
    size = {"box": (0.01, 0.01, 0.01), "capsule": (0.005, 0.02), "cylinder": (0.03, 0.004)}
    prims = [Primitive(k, size[k], pos=(0.0, 0.0, 0.01 * i), role=r) for k, r, n in kind_counts for i in range(n)]
    return EntitySpec(name, type_, tuple(prims), mass=0.2)


def test_pad_plan_fills_each_run_to_its_longest():
    a = [_entity("mug", [("cylinder", "bottom", 1), ("box", "wall", 8), ("capsule", "handle", 3)]),
         _entity("bowl", [("box", "wall", 2)], "object")]  # fmt: skip
    b = [_entity("mug", [("cylinder", "bottom", 1), ("box", "wall", 12), ("capsule", "handle", 3)]),
         _entity("bowl", [("box", "wall", 3)], "object")]  # fmt: skip
    pa, pb = pad_plan([a, b], entity_slots=4)
    assert pa[0] == (0,) + (0,) * 7 + (4,) + (0, 0, 0) and pa[1] == (0, 1)
    assert pb[0] == (0,) * 16 and pb[1] == (0, 0, 0)
    ma, mb = Scene(a, pads=pa).model, Scene(b, pads=pb).model
    assert _structure(ma) == _structure(mb)
    assert [r[:2] for r in runs(a[0])] == [("cylinder", "bottom"), ("box", "wall"), ("capsule", "handle")]
    # the pads: massless, 0.1 mm, the entity's mass and inertia unchanged
    plain = Scene(a).model
    body = plain.nbody - 2
    assert ma.body_mass[body] == pytest.approx(plain.body_mass[body], abs=1e-12)
    np.testing.assert_allclose(ma.body_inertia[body], plain.body_inertia[body], atol=1e-15)
    pad_geoms = [g for g in range(ma.ngeom) if "_pad" in (ma.geom(g).name or "")]
    assert len(pad_geoms) == 5 and np.allclose(ma.geom_size[pad_geoms, 0], PAD_SIZE_M)


def test_pad_plan_refuses_other_layouts():
    a = [_entity("mug", [("cylinder", "bottom", 1), ("box", "wall", 8)]), _entity("o", [("box", "x", 1)], "object")]
    b = [_entity("mug", [("box", "wall", 8), ("cylinder", "bottom", 1)]), _entity("o", [("box", "x", 1)], "object")]
    with pytest.raises(ValueError, match="entity slot 0: episodes differ in primitive layout"):
        pad_plan([a, b], entity_slots=4)
    with pytest.raises(ValueError, match="same number of entities"):
        pad_plan([a, a[:1]], entity_slots=4)


def test_every_task_has_one_structure(two_per_task_episodes):
    eps = two_per_task_episodes
    pads = task_pads(eps, EnvConfig())
    by_task: dict[str, list] = {}
    for k, ep in enumerate(eps):
        by_task.setdefault(ep.task, []).append(Scene(ep.entities, pads=pads[k]).model)
    for task, models in by_task.items():
        assert len({_structure(m) for m in models}) == 1, task
    for task in PADDED_TASKS:  # the pair draws different counts: the pads are exercised
        ks = [k for k, ep in enumerate(eps) if ep.task == task]
        assert any(sum(map(sum, pads[k])) > 0 for k in ks), task
        assert len({Scene(eps[k].entities).model.ngeom for k in ks}) == 2, task


@pytest.mark.parametrize("task", PADDED_TASKS)
def test_padded_scenes_step_as_their_own(two_per_task_episodes, task):
    """The C backend on the task's one structure gives the same episode as on the episodes' own models."""
    eps = [ep for ep in two_per_task_episodes if ep.task == task]
    out = []
    for padded in (False, True):
        cfg = EnvConfig(num_envs=2, num_threads=1, thresholds="test", one_structure_per_task=padded)
        env = TrackingEnv(eps, cfg, make_target_source("demo"))
        env.reset(np.arange(2))
        traj = []
        for _ in range(40):
            obs, reward, *_ = env.step(np.zeros((2, env.action_dim)))
            traj.append(np.concatenate([obs["proprio"], obs["privileged"], reward[:, None]], axis=1))
        out.append(np.stack(traj))
        env.close()
    np.testing.assert_allclose(out[1], out[0], atol=1e-9)
