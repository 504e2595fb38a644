"""Score future-state forecasters on dataset windows: the loop behind the paper's Table 2 / Table 3.

:func:`evaluate_forecasters` walks the windows t = 0, stride, 2·stride, ... of the given episodes,
collates them into numpy batches, hands every forecaster the *same* batch with the future stripped,
and feeds :class:`~dexfuture.eval.predictor.metrics.MetricAccumulator` with the truth
(``future/link_pos``, ``future/link_uv``, ``future/entity_*``). Each forecaster gets only the history
fields it declares (plus masks, ``episode``, ``t``, ``horizons``) as fresh copies, so what it may use
does not depend on which other forecasters run beside it, and nothing it does to its batch reaches the
truth or the next forecaster.

Horizons are frame offsets: the datasets are recorded at the 60 Hz control rate, so h frames ahead is h
control steps ahead.
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Iterator, Mapping, Sequence
from dataclasses import dataclass, field
from typing import Protocol, runtime_checkable

import numpy as np
from tqdm import tqdm

from dexfuture.data.io import DemoDataset
from dexfuture.eval.predictor.metrics import (
    CONFIDENCE,
    N_BOOTSTRAP,
    MetricAccumulator,
    window_metrics,
)

DEFAULT_HISTORY = 8  # K: the predictor sees frames t-8..t (K+1 = 9)
DEFAULT_HORIZONS: tuple[int, ...] = tuple(range(0, 17, 2))  # h in control steps (60 Hz)
DEFAULT_STRIDE = 4
TRUTH_FIELDS = ("link_pos", "link_uv", "entity_pos", "entity_uv")  # what the metrics compare
CONTEXT_KEYS = ("hist_mask", "future_mask", "episode", "t", "horizons")  # every forecaster gets these


@runtime_checkable
class Forecaster(Protocol):
    """A future-state forecaster: history in, future link (and optionally entity) positions out.

    ``fields`` names the frame / episode fields it needs (frame fields arrive as ``hist/<f>``
    (N, K+1, ...), episode fields under their own name (N, ...)). ``predict`` gets a numpy batch with
    those, ``hist_mask`` (N, K+1), ``future_mask`` (N, M), ``episode`` (N,), ``t`` (N,) and ``horizons``
    (M,) int64 control steps, never ``future/*``; it returns at least ``link_pos`` (N, M, 2, 28, 3) m world
    and ``link_uv`` (N, M, 2, 28, 2) px, optionally ``entity_pos`` (N, M, E, 3) and ``entity_uv`` (N, M, E, 2).
    """

    name: str
    fields: tuple[str, ...]

    def predict(self, batch: dict[str, np.ndarray]) -> dict[str, np.ndarray]: ...


# ---- windows ------------------------------------------------------------------------------------


def window_starts(length: int, stride: int) -> range:
    """Frames t of an episode of ``length`` frames that start a window: 0, stride, 2·stride, ... < length."""
    return range(0, int(length), int(stride))


def count_windows(dataset: DemoDataset, episodes: Iterable[int], stride: int) -> int:
    return sum(math.ceil(dataset.episodes[int(e)]["length"] / stride) for e in episodes)


def iter_window_batches(
    dataset: DemoDataset,
    episodes: Iterable[int],
    *,
    history: int = DEFAULT_HISTORY,
    horizons: Sequence[int] = DEFAULT_HORIZONS,
    stride: int = DEFAULT_STRIDE,
    fields: Iterable[str],
    batch_size: int = 64,
) -> Iterator[dict[str, np.ndarray]]:
    """Collated windows of ``episodes`` (in the given order, t ascending), ``batch_size`` at a time.

    Each batch has the keys of :meth:`DemoDataset.window` for ``fields`` with a leading N axis, plus
    ``episode`` (N,), ``t`` (N,) int64 and ``horizons`` (M,) int64. Future fields are included: strip them
    (:func:`strip_future`) before anything that must not see them."""
    if stride < 1:
        raise ValueError(f"stride must be >= 1, got {stride}")
    if batch_size < 1:
        raise ValueError(f"batch_size must be >= 1, got {batch_size}")
    fields = list(dict.fromkeys(fields))
    horizons_arr = np.asarray(horizons, dtype=np.int64).reshape(-1)
    items: list[dict[str, np.ndarray]] = []
    for episode in episodes:
        episode = int(episode)
        for t in window_starts(dataset.episodes[episode]["length"], stride):
            item = dataset.window(episode, t, history=history, horizons=horizons_arr, fields=fields)
            item["episode"], item["t"] = np.int64(episode), np.int64(t)
            items.append(item)
            if len(items) == batch_size:
                yield _collate(items, horizons_arr)
                items = []
    if items:
        yield _collate(items, horizons_arr)


def _collate(items: Sequence[Mapping[str, np.ndarray]], horizons: np.ndarray) -> dict[str, np.ndarray]:
    batch = {key: np.stack([np.asarray(it[key]) for it in items]) for key in items[0]}
    batch["horizons"] = horizons.copy()
    return batch


def strip_future(batch: Mapping[str, np.ndarray]) -> dict[str, np.ndarray]:
    """``batch`` without its ``future/*`` keys (``future_mask`` stays: it only says which t + h exist)."""
    return {k: v for k, v in batch.items() if not k.startswith("future/")}


def forecaster_view(batch: Mapping[str, np.ndarray], fields: Iterable[str]) -> dict[str, np.ndarray]:
    """Copies of what a forecaster declaring ``fields`` may see: ``hist/<f>`` or the episode field ``f``,
    and the context keys (masks, episode, t, horizons). Never ``future/*``."""
    view = {}
    for f in fields:
        for key in (f"hist/{f}", f):
            if key in batch and not key.startswith("future/"):
                view[key] = np.array(batch[key], copy=True)
    for key in CONTEXT_KEYS:
        view[key] = np.array(batch[key], copy=True)
    return view


# ---- report -------------------------------------------------------------------------------------


@dataclass
class PredictorReport:
    """The result of :func:`evaluate_forecasters`: the accumulated per-episode statistics and how they
    were gathered. :meth:`to_rows` gives one dict per (forecaster, task, horizon) with means and 95 %
    episode-bootstrap intervals (see :meth:`MetricAccumulator.records`); ``horizon == "all"`` rows
    average over the evaluated horizons and ``task == "mean over tasks"`` rows over tasks."""

    accumulator: MetricAccumulator
    forecasters: tuple[str, ...]
    horizons: tuple[int, ...]
    history: int
    stride: int
    episodes: tuple[int, ...]
    meta: dict = field(default_factory=dict)
    _rows: list[dict] | None = field(default=None, repr=False)

    @property
    def tasks(self) -> list[str]:
        return self.accumulator.tasks

    def to_rows(self) -> list[dict]:
        """Records over all evaluated horizons (computed once, then cached; copies are returned)."""
        if self._rows is None:
            self._rows = self.accumulator.records()
        return [dict(r) for r in self._rows]

    def rows_over(self, horizons: Sequence[int]) -> list[dict]:
        """Records whose ``"all"`` rows average over ``horizons`` only (e.g. the horizons several Table 3
        schedules share); per-horizon rows are those of ``horizons``."""
        return self.accumulator.records(horizons=horizons)

    def subset(self, tasks: Iterable[str]) -> PredictorReport:
        """The report restricted to ``tasks`` (its "mean over tasks" then averages over those only)."""
        tasks = set(tasks)
        unknown = sorted(tasks - set(self.tasks))
        if unknown:
            raise ValueError(f"task(s) {unknown} not in the report (have {self.tasks})")
        return PredictorReport(self.accumulator.subset(tasks), self.forecasters, self.horizons, self.history,
                               self.stride, self.episodes, dict(self.meta))  # fmt: skip

    def split_by_label(self, task_labels: Mapping[str, str]) -> dict[str, PredictorReport]:
        """One report per label of ``task_labels`` (task → e.g. "seen" / "unseen"), in first-seen label
        order; tasks of the report without a label are left out."""
        labels = list(dict.fromkeys(task_labels[t] for t in self.tasks if t in task_labels))
        return {lab: self.subset(t for t in self.tasks if task_labels.get(t) == lab) for lab in labels}


def _check_prediction(name: str, pred: Mapping[str, np.ndarray], n: int, m: int, num_entities: int) -> None:
    expected = {"link_pos": (n, m, 2, 28, 3), "link_uv": (n, m, 2, 28, 2)}
    optional = {"entity_pos": (n, m, num_entities, 3), "entity_uv": (n, m, num_entities, 2)}
    for key in expected:
        if key not in pred:
            raise ValueError(f"forecaster {name!r} returned no {key!r} (got {sorted(pred)})")
    for key, shape in {**expected, **optional}.items():
        if key in pred and tuple(np.shape(pred[key])) != shape:
            raise ValueError(f"forecaster {name!r}: {key} has shape {tuple(np.shape(pred[key]))}, expected {shape}")
    if ("entity_pos" in pred) != ("entity_uv" in pred):
        raise ValueError(f"forecaster {name!r}: returns one of entity_pos / entity_uv but not both")


def _as_mapping(forecasters: Mapping[str, Forecaster] | Sequence[Forecaster]) -> dict[str, Forecaster]:
    if isinstance(forecasters, Mapping):
        out = dict(forecasters)
    else:
        out = {}
        for f in forecasters:
            if f.name in out:
                raise ValueError(f"two forecasters are named {f.name!r}; pass a mapping to name them apart")
            out[f.name] = f
    if not out:
        raise ValueError("no forecaster to evaluate")
    for name, f in out.items():
        if not callable(getattr(f, "predict", None)):
            raise TypeError(f"forecaster {name!r} has no predict(batch) method")
        if not isinstance(getattr(f, "fields", None), tuple | list):
            raise TypeError(f"forecaster {name!r} declares no fields (a tuple of the dataset fields it reads)")
    return out


def evaluate_forecasters(
    dataset: DemoDataset,
    forecasters: Mapping[str, Forecaster] | Sequence[Forecaster],
    *,
    episodes: Iterable[int],
    history: int = DEFAULT_HISTORY,
    horizons: Sequence[int] = DEFAULT_HORIZONS,
    stride: int = DEFAULT_STRIDE,
    batch_size: int = 64,
    progress: bool = True,
    n_boot: int = N_BOOTSTRAP,
    confidence: float = CONFIDENCE,
    seed: int = 0,
) -> PredictorReport:
    """Score every forecaster on the windows t = 0, stride, ... of ``episodes`` (history ``history`` frames,
    future at ``horizons`` control steps) → :class:`PredictorReport`.

    A mapping names the forecasters (its keys appear in the tables); a sequence uses their ``name``.
    Reads only the fields the forecasters declare plus the truth fields (no images unless one asks for
    ``rgb``). Intervals: episode bootstrap with ``n_boot`` resamples, seeded by ``seed``."""
    named = _as_mapping(forecasters)
    episodes = tuple(int(e) for e in episodes)
    horizons = tuple(int(h) for h in horizons)
    if not episodes:
        raise ValueError("no episode to evaluate")
    if len(set(episodes)) != len(episodes):
        raise ValueError("an episode is listed twice (its windows would count twice)")
    available = set(dataset.fields)
    for name, f in named.items():
        unknown = sorted(set(f.fields) - available)
        if unknown:
            raise ValueError(f"forecaster {name!r} needs field(s) {unknown} the dataset lacks")
    truth_fields = [f for f in TRUTH_FIELDS if f in available]
    extra = ["entity_valid"] if "entity_valid" in available else []
    wanted = list(dict.fromkeys([*truth_fields, *extra, *(x for f in named.values() for x in f.fields)]))
    num_entities = int(dataset.info["entity_slots"])
    tasks_of = {e: dataset.episodes[e]["task"] for e in episodes}
    acc = MetricAccumulator(n_boot=n_boot, confidence=confidence, seed=seed)
    batches = iter_window_batches(dataset, episodes, history=history, horizons=horizons, stride=stride,
                                  fields=wanted, batch_size=batch_size)  # fmt: skip
    total = math.ceil(count_windows(dataset, episodes, stride) / batch_size)
    for batch in tqdm(batches, total=total, desc="predictor eval", disable=not progress, leave=False):
        truth = {f: batch[f"future/{f}"] for f in truth_fields}
        visible = strip_future(batch)
        n, m = batch["future_mask"].shape
        episode_ids = batch["episode"]
        tasks = [tasks_of[int(e)] for e in episode_ids]
        for name, forecaster in named.items():
            pred = forecaster.predict(forecaster_view(visible, forecaster.fields))
            _check_prediction(name, pred, n, m, num_entities)
            metrics = window_metrics(pred, truth, batch["future_mask"], entity_valid=batch.get("entity_valid"))
            acc.add(name, tasks, horizons, metrics, episode_ids)
    meta = {"dataset": str(dataset.path), "n_boot": n_boot, "confidence": confidence, "seed": seed}
    return PredictorReport(acc, tuple(named), horizons, int(history), int(stride), episodes, meta)
