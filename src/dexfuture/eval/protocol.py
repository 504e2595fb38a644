"""The evaluation protocol: one episode set for every method, enough episodes, none a policy trained on.

- :func:`select_episodes`: the first N episodes of every task of a split, in dataset order. The PD floor
  and every policy of a comparison are scored on exactly this set, so their outcomes pair episode by
  episode (``(task, episode)``) for the McNemar test of :mod:`dexfuture.eval.tables`.
- :func:`episode_count_notes`: the protocol scores :data:`PROTOCOL_EPISODES_PER_TASK` held-out demos per
  task; fewer is fine for a smoke test but the table says so on a ``WARNING`` line.
- :func:`check_train_seeds`: demos are procedural, so a (task, seed) pair *is* the demo whatever dataset it
  was written to. A policy whose checkpoint records a seed it trained on must not be scored on it
  (``ValueError``), unless the caller allows it, and then the table says so.
"""

from __future__ import annotations

from collections.abc import Iterable, Mapping, Sequence

PROTOCOL_EPISODES_PER_TASK = 24  # held-out demos per task the reported results average over


def select_episodes(episodes: Sequence[Mapping], indices: Iterable[int], per_task: int = 0) -> list[int]:
    """The first ``per_task`` of ``indices`` of every task (0 = all of them), in dataset order.

    ``episodes`` is the dataset's episode table (``DemoDataset.episodes``: dicts with ``task``).
    """
    if per_task < 0:
        raise ValueError(f"per_task must be ≥ 0, got {per_task}")
    taken: dict[str, int] = {}
    chosen = []
    for i in indices:
        task = episodes[i]["task"]
        if per_task == 0 or taken.get(task, 0) < per_task:
            taken[task] = taken.get(task, 0) + 1
            chosen.append(int(i))
    return chosen


def count_per_task(episodes: Sequence[Mapping], indices: Iterable[int]) -> dict[str, int]:
    """``{task: number of the indexed episodes}``, tasks sorted by name."""
    counts: dict[str, int] = {}
    for i in indices:
        counts[episodes[i]["task"]] = counts.get(episodes[i]["task"], 0) + 1
    return dict(sorted(counts.items()))


def demo_seeds(episodes: Sequence[Mapping], indices: Iterable[int]) -> dict[str, set[int]]:
    """``{task: demo seeds}`` of the indexed episodes; episodes without a seed (converted recordings, or
    ``-1``) have no procedural twin and are left out."""
    seeds: dict[str, set[int]] = {}
    for i in indices:
        seed = episodes[i].get("seed")
        if isinstance(seed, int) and not isinstance(seed, bool) and seed >= 0:
            seeds.setdefault(episodes[i]["task"], set()).add(seed)
    return seeds


def seed_overlap(trained: Mapping[str, Iterable[int]], evaluated: Mapping[str, Iterable[int]]) -> dict[str, list[int]]:
    """``{task: sorted seeds in both}`` (tasks with none left out, sorted by name)."""
    both = {task: sorted(set(trained.get(task, ())) & set(seeds)) for task, seeds in evaluated.items()}
    return {task: seeds for task, seeds in sorted(both.items()) if seeds}


def format_seeds(seeds: Mapping[str, Sequence[int]], limit: int = 8) -> str:
    """``"cut_bread seeds 0, 1; pour_mug seed 3"``; more than ``limit`` seeds of a task end in ``, ... (N)``."""
    parts = []
    for task, values in seeds.items():
        shown = ", ".join(str(s) for s in values[:limit]) + (f", ... ({len(values)})" if len(values) > limit else "")
        parts.append(f"{task} seed{'s' if len(values) > 1 else ''} {shown}")
    return "; ".join(parts)


def check_train_seeds(
    trained_by_policy: Mapping[str, Mapping[str, Iterable[int]] | None],
    evaluated: Mapping[str, Iterable[int]],
    *,
    allow: bool,
) -> list[str]:
    """Check every policy's recorded training seeds (``{name: {task: seeds}}``, None = not recorded) against
    the evaluated demo seeds ``{task: seeds}`` → header lines for the table (a ``WARNING`` per policy that
    records none or, with ``allow``, that trained on evaluated demos).

    Raises ValueError, one line naming every policy that trained on evaluated demos and those seeds,
    unless ``allow``.
    """
    notes, clashes = [], []
    for name, trained in trained_by_policy.items():
        if trained is None:
            notes.append(f"WARNING: {name} records no training seeds (bundled or older checkpoint): "
                         "not checked against the evaluated demos")  # fmt: skip
            continue
        overlap = seed_overlap(trained, evaluated)
        if not overlap:
            if allow:
                notes.append(f"--allow-train-seeds: {name} trained on none of the evaluated demos")
            continue
        n = sum(len(s) for s in overlap.values())
        what = f"{name} trained on {n} of the evaluated demos ({format_seeds(overlap)})"
        clashes.append(what)
        notes.append(f"WARNING: --allow-train-seeds: {what}: not a held-out result")
    if clashes and not allow:
        raise ValueError(f"{'; '.join(clashes)}: evaluate on other seeds (e.g. --split heldout) "
                         "or pass --allow-train-seeds")  # fmt: skip
    return notes


def episode_count_notes(counts: Mapping[str, int], *, minimum: int = PROTOCOL_EPISODES_PER_TASK) -> list[str]:
    """Header lines for a table over ``counts`` ``{task: episodes}``: how many per task against the
    minimum, and a ``WARNING`` line when a task has fewer (the table is then not the protocol result)."""
    if not counts:
        return []
    low, high = min(counts.values()), max(counts.values())
    per_task = f"{low}" if low == high else f"{low}-{high}"
    if minimum == PROTOCOL_EPISODES_PER_TASK:
        rule = f"protocol minimum {minimum}"
    else:
        rule = f"minimum {minimum} set with --min-episodes-per-task; the protocol's is {PROTOCOL_EPISODES_PER_TASK}"
    lines = [f"episodes per task: {per_task} over {len(counts)} task{'s' if len(counts) > 1 else ''} ({rule})"]
    short = [task for task, n in counts.items() if n < minimum]
    if short:
        which = "every task" if len(short) == len(counts) else ", ".join(short)
        lines.append(f"WARNING: fewer than {minimum} episodes per task ({which}): "
                     "a smoke test, not the protocol result")  # fmt: skip
    return lines
