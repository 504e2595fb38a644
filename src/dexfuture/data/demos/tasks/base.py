"""Demo generator registry: how a registered task's entities are built and its demo is scripted.

A generator belongs to a task of :mod:`dexfuture.data.tasks` (same name); its ``generate`` returns a
:class:`~dexfuture.data.demos.base.KinematicDemo` — wrist poses, finger joint angles and entity poses at
60 Hz — from a seed; everything random is drawn from the ``rng`` it gets. Tasks that come from real
recordings have no generator.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from dexfuture.data.tasks import get_task_info
from dexfuture.sim.entities import EntitySpec


@dataclass(frozen=True)
class TaskGenerator:
    name: str  # the task's registry id, e.g. "cut_bread"
    make_entities: Callable[[np.random.Generator], list[EntitySpec]]
    generate: Callable  # (scene, entities, rng, seed=0) -> KinematicDemo


_GENERATORS: dict[str, TaskGenerator] = {}


def register_generator(generator: TaskGenerator) -> TaskGenerator:
    get_task_info(generator.name)  # a generator is for a registered task (KeyError naming them otherwise)
    if generator.name in _GENERATORS:
        raise ValueError(f"demo generator for task {generator.name!r} registered twice")
    _GENERATORS[generator.name] = generator
    return generator


def get_generator(name: str) -> TaskGenerator:
    if name not in _GENERATORS:
        get_task_info(name)  # unknown task: KeyError naming the registered tasks
        raise KeyError(
            f"task {name!r} has no demo generator (a recorded task); tasks with one: {', '.join(sorted(_GENERATORS))}"
        )
    return _GENERATORS[name]


def registered_generators() -> list[str]:
    """Names of the tasks that have a demo generator, in registration order."""
    return list(_GENERATORS)
