"""Generate procedural demos of registered tasks and write them as one dataset."""

from __future__ import annotations

import logging
import multiprocessing
from collections.abc import Iterator, Sequence
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np
from tqdm import tqdm

from dexfuture.data.demos.base import PlausibilityReport, record_demo
from dexfuture.data.demos.tasks import get_generator
from dexfuture.data.io import DatasetWriter
from dexfuture.data.tasks import demo_split, get_task_info, registered_tasks
from dexfuture.sim.entities import NUM_ANCHORS
from dexfuture.sim.scene import DEFAULT_CAMERA, Scene, SceneConfig

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class GenerateConfig:
    tasks: tuple[str, ...] = ()  # empty = every registered task
    per_task: int = 4
    seed: int = 0  # demo i of a task uses seed + i
    render: bool = True
    image_size: int = 224
    overwrite: bool = False
    workers: int = 1


def resolve_tasks(names: Sequence[str] | str | None) -> list[str]:
    """'all' / None / [] → every registered task; otherwise validate the names."""
    if names is None or names == "all" or list(names) in ([], ["all"]):
        return registered_tasks()
    names = [n for n in (names.split(",") if isinstance(names, str) else names) if n]
    for n in names:
        get_task_info(n)  # raises KeyError naming the registered tasks
    return names


def scene_config(image_size: int) -> SceneConfig:
    return SceneConfig(camera=replace(DEFAULT_CAMERA, width=image_size, height=image_size))


def make_demo(task_name: str, seed: int, config: SceneConfig):
    """(scene, demo) for one seed of one task; all randomness comes from the seed."""
    generator = get_generator(task_name)  # KeyError for a task without one (a recorded task)
    rng = np.random.default_rng(_task_seed(task_name, seed))
    entities = generator.make_entities(rng)
    scene = Scene(entities, config)
    demo = generator.generate(scene, entities, rng, seed=seed)
    return scene, demo


def _task_seed(task_name: str, seed: int) -> np.random.SeedSequence:
    # stable across processes (no Python hash randomisation)
    return np.random.SeedSequence([seed, *task_name.encode()])


def _one_demo(job: tuple[str, int, int, bool, int]) -> tuple[dict, dict, dict, PlausibilityReport]:
    """Generate and record one demo (module-level so worker processes can run it)."""
    from dexfuture.sim.render import EgoRenderer

    name, task_index, seed, render, image_size = job
    task = get_task_info(name)
    scene, demo = make_demo(name, seed, scene_config(image_size))
    renderer = EgoRenderer(scene.model, height=image_size, width=image_size) if render else None
    try:
        frames, episode, report = record_demo(scene, demo, task_index=task_index, renderer=renderer)
    finally:
        if renderer is not None:
            renderer.close()
    meta = {
        "task": name,
        "split": demo_split(seed),
        "seed": seed,
        "entities": [e.to_json() for e in scene.entities],
        "task_split": task.split,
        "paper_id": task.paper_id,
        "verb": task.verb,
        "params": demo.params,
        "phase": demo.phase.tolist(),
        "plausibility": report.as_dict(),
    }
    return frames, episode, meta, report


def iter_demos(
    tasks: Sequence[str],
    per_task: int,
    *,
    seed: int = 0,
    render: bool = True,
    image_size: int = 224,
    workers: int = 1,
) -> Iterator[tuple[dict, dict, dict, PlausibilityReport]]:
    """Yield (frames, episode_fields, meta, report) for every (task, seed), in order.

    ``workers > 1`` generates in that many processes (each with its own GL context)."""
    jobs = [(name, ti, seed + i, render, image_size) for ti, name in enumerate(tasks) for i in range(per_task)]
    if workers <= 1:
        yield from map(_one_demo, jobs)
        return
    ctx = multiprocessing.get_context("spawn")  # a fresh interpreter per worker: no inherited GL state
    with ctx.Pool(workers) as pool:
        yield from pool.imap(_one_demo, jobs)


def generate_dataset(out: str | Path, config: GenerateConfig, *, progress: bool = True) -> Path:
    """Generate ``config.per_task`` demos of each task into the dataset directory ``out``."""
    tasks = resolve_tasks(list(config.tasks))
    for name in tasks:
        get_generator(name)  # fail before writing anything if a task has no demo generator
    total = len(tasks) * config.per_task
    image = (config.image_size, config.image_size) if config.render else None
    with DatasetWriter(
        out,
        fps=60,
        hand="mano",
        entity_slots=SceneConfig().entity_slots,
        num_anchors=NUM_ANCHORS,
        image_size=image,
        task_names=tasks,
        overwrite=config.overwrite,
    ) as writer:
        bar = tqdm(total=total, desc="demos", unit="demo", disable=not progress)
        for frames, episode, meta, report in iter_demos(
            tasks,
            config.per_task,
            seed=config.seed,
            render=config.render,
            image_size=config.image_size,
            workers=config.workers,
        ):
            writer.add_episode(frames, episode, meta)
            bar.set_postfix(task=meta["task"], pen_mm=f"{1000 * report.max_penetration_m:.1f}")
            bar.update()
        bar.close()
    return Path(out)
