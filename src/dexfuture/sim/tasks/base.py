"""Task registry: each task names its tool and object, builds randomised entities and scripts a demo.

A task is a *counterpart* of one OakInk2 bimanual tool-use primitive (paper Table 1). Its demo
generator returns a :class:`~dexfuture.data.demos.base.KinematicDemo` — wrist poses, finger joint
angles and entity poses at 60 Hz — from a seed; everything random is drawn from the ``rng`` it gets.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from dexfuture.sim.entities import EntitySpec

TASK_SPLITS = ("train", "heldout")


@dataclass(frozen=True)
class TaskSpec:
    name: str  # registry id, e.g. "cut_bread"
    paper_id: str  # the OakInk2 task it stands for, e.g. "083f7@0"
    verb: str  # cut | pour | wipe | shear | stir
    tool: str
    object: str
    split: str  # task-level split (predictor generalisation): "train" or "heldout"
    make_entities: Callable[[np.random.Generator], list[EntitySpec]]
    generate: Callable  # (scene, entities, rng) -> KinematicDemo
    description: str = ""

    def __post_init__(self) -> None:
        if self.split not in TASK_SPLITS:
            raise ValueError(f"task {self.name}: split must be one of {TASK_SPLITS}")


_TASKS: dict[str, TaskSpec] = {}


def register_task(spec: TaskSpec) -> TaskSpec:
    if spec.name in _TASKS:
        raise ValueError(f"task {spec.name!r} registered twice")
    _TASKS[spec.name] = spec
    return spec


def get_task(name: str) -> TaskSpec:
    if name not in _TASKS:
        raise KeyError(f"unknown task {name!r}; registered: {', '.join(sorted(_TASKS))}")
    return _TASKS[name]


def registered_tasks(split: str | None = None) -> list[str]:
    return [n for n, t in _TASKS.items() if split is None or t.split == split]


def demo_split(seed: int) -> str:
    """Demo-level split: every 5th seed is a held-out demo (20 %), the rest are training demos."""
    return "heldout" if seed % 5 == 4 else "train"
