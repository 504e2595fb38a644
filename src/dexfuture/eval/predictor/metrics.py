"""Future-state prediction metrics (the paper's Table 2 / Table 3) and their episode-bootstrap summary.

Per window and horizon (:func:`window_metrics`), over the 56 hand links (2 hands × 28):

- ``err_3d_cm``: mean Euclidean distance between predicted and true link positions, cm (world frame);
- ``err_uv_px``: mean pixel distance between predicted and true link projections, px at the stored
  image size;
- ``pck5`` / ``pck10``: % of links whose pixel error is below 5 / 10 px.

The same four numbers over the valid entity slots (tool, object) form the ``scene`` group, computed
only when a forecaster predicts entities; it is kept apart from the ``hand`` group because 56 links
would swamp two entities in a pooled mean. A window whose future frame t + h lies past the episode end
(``future_mask`` False; the reader clamps it to the last frame) says nothing about that horizon and is
left out of it (its metrics are NaN).

:class:`MetricAccumulator` collects those per-window numbers as per-episode sums and counts, so the
windows of one episode — strongly correlated, they overlap in time — are resampled together: the 95 %
intervals are percentile intervals of a bootstrap over *episodes* (a seeded numpy Generator), not over
windows, which would be far too narrow. Every mean is a mean over windows (each window weighs the
same); the bootstrap statistic is that same ratio (sum over drawn episodes / window count).
"""

from __future__ import annotations

import math
import warnings
import zlib
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass, field

import numpy as np

from dexfuture.data.schema import NUM_HANDS, NUM_LINKS

HAND_LINKS = NUM_HANDS * NUM_LINKS  # 56 links the hand metrics average over
PCK_THRESHOLDS_PX: dict[str, float] = {"pck5": 5.0, "pck10": 10.0}
METRICS: tuple[str, ...] = ("err_3d_cm", "err_uv_px", *PCK_THRESHOLDS_PX)
GROUPS: tuple[str, ...] = ("hand", "scene")  # hand links; entities (tool, object)
#: Column keys of the per-window metrics and the summary records: ``hand_err_3d_cm``, ..., ``scene_pck10``.
METRIC_KEYS: tuple[str, ...] = tuple(f"{g}_{m}" for g in GROUPS for m in METRICS)
MEAN_OVER_TASKS = "mean over tasks"  # the task scope of a record averaged over tasks
ALL_HORIZONS = "all"  # the horizon scope of a record averaged over horizons
CONFIDENCE = 0.95
N_BOOTSTRAP = 1000


# ---- per window ---------------------------------------------------------------------------------


def _point_metrics(
    pos_pred_m: np.ndarray,
    pos_true_m: np.ndarray,
    uv_pred_px: np.ndarray,
    uv_true_px: np.ndarray,
    point_valid: np.ndarray,
) -> dict[str, np.ndarray]:
    """The four metrics over points P for arrays (N, M, P, 3) / (N, M, P, 2); ``point_valid`` (N, M, P).

    Returns (N, M) float64 arrays, NaN where a (window, horizon) has no valid point."""
    err_3d_m = np.linalg.norm(np.asarray(pos_pred_m, np.float64) - np.asarray(pos_true_m, np.float64), axis=-1)
    err_uv_px = np.linalg.norm(np.asarray(uv_pred_px, np.float64) - np.asarray(uv_true_px, np.float64), axis=-1)
    n_valid = point_valid.sum(axis=-1)
    with np.errstate(invalid="ignore", divide="ignore"):
        out = {
            "err_3d_cm": 100.0 * np.where(point_valid, err_3d_m, 0.0).sum(axis=-1) / n_valid,
            "err_uv_px": np.where(point_valid, err_uv_px, 0.0).sum(axis=-1) / n_valid,
        }
        for key, threshold_px in PCK_THRESHOLDS_PX.items():
            out[key] = 100.0 * ((err_uv_px < threshold_px) & point_valid).sum(axis=-1) / n_valid
    empty = n_valid == 0
    return {k: np.where(empty, np.nan, v) for k, v in out.items()}


def window_metrics(
    pred: Mapping[str, np.ndarray],
    truth: Mapping[str, np.ndarray],
    future_mask: np.ndarray,
    *,
    entity_valid: np.ndarray | None = None,
) -> dict[str, np.ndarray]:
    """Metrics of each window and horizon → ``{"hand_err_3d_cm": (N, M), ...}`` float64, NaN = excluded.

    ``pred`` / ``truth`` hold ``link_pos`` (N, M, 2, 28, 3) m world and ``link_uv`` (N, M, 2, 28, 2) px;
    when both hold ``entity_pos`` (N, M, E, 3) and ``entity_uv`` (N, M, E, 2), the ``scene_*`` keys are
    added, averaged over the slots where ``entity_valid`` (N, E) is True (all slots if None).
    ``future_mask`` (N, M) bool: False where t + h was clamped to the episode end; those entries are NaN.
    """
    future_mask = np.asarray(future_mask, dtype=bool)
    n, m = future_mask.shape
    link_pos_pred, link_pos_true = (np.asarray(d["link_pos"]).reshape(n, m, -1, 3) for d in (pred, truth))
    link_uv_pred, link_uv_true = (np.asarray(d["link_uv"]).reshape(n, m, -1, 2) for d in (pred, truth))
    if link_pos_pred.shape[2] != HAND_LINKS or link_uv_pred.shape[2] != HAND_LINKS:
        raise ValueError(f"expected {HAND_LINKS} hand links, got {link_pos_pred.shape[2]} / {link_uv_pred.shape[2]}")
    links_valid = np.broadcast_to(future_mask[:, :, None], (n, m, HAND_LINKS))
    out = {f"hand_{k}": v for k, v in _point_metrics(link_pos_pred, link_pos_true, link_uv_pred, link_uv_true,
                                                       links_valid).items()}  # fmt: skip
    keys = ("entity_pos", "entity_uv")
    if all(k in pred for k in keys) and all(k in truth for k in keys):
        e = np.asarray(truth["entity_pos"]).shape[2]
        slots = np.ones((n, e), bool) if entity_valid is None else np.asarray(entity_valid, bool).reshape(n, e)
        valid = future_mask[:, :, None] & slots[:, None, :]
        scene = _point_metrics(pred["entity_pos"], truth["entity_pos"], pred["entity_uv"], truth["entity_uv"], valid)
        out.update({f"scene_{k}": v for k, v in scene.items()})
    return out


# ---- accumulation and bootstrap -----------------------------------------------------------------


@dataclass
class _Cell:
    """Per-episode sums and counts of one (forecaster, task): episode → (sum, count), each (H, K)."""

    sums: dict[int, np.ndarray] = field(default_factory=dict)
    counts: dict[int, np.ndarray] = field(default_factory=dict)


def _percentile_interval(draws: np.ndarray, confidence: float) -> tuple[np.ndarray, np.ndarray]:
    """NaN-aware percentile interval over axis 0 of bootstrap draws (B, ...)."""
    alpha = 100.0 * (1.0 - confidence) / 2.0
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)  # all-NaN slices give NaN, as intended
        return np.nanpercentile(draws, alpha, axis=0), np.nanpercentile(draws, 100.0 - alpha, axis=0)


def _nanmean(x: np.ndarray, axis: int) -> np.ndarray:
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        return np.nanmean(x, axis=axis)


class MetricAccumulator:
    """Collects per-window metrics and summarises them with episode-bootstrap 95 % intervals.

    Feed it batches with :meth:`add`; :meth:`records` returns one dict per (forecaster, task, horizon)
    plus the horizon average (``horizon == "all"``) and the task average (``task == "mean over tasks"``,
    the mean of per-task means so every task counts the same whatever its window count).

    Bootstrap: for each task, ``n_boot`` resamples of its episodes with replacement from a Generator
    seeded by ``(seed, crc32(task))``. The draws do not depend on which forecaster is summarised, so all
    forecasters share the same resamples (their intervals are comparable), and a task's draws do not
    depend on which other tasks exist. Averages over horizons reuse each draw across horizons; averages
    over tasks combine the b-th draw of every task (a bootstrap stratified by task). An interval needs
    at least 2 episodes (one episode says nothing about the spread between episodes): otherwise NaN, and
    so is the interval of a task average that includes such a task.
    """

    def __init__(self, *, n_boot: int = N_BOOTSTRAP, confidence: float = CONFIDENCE, seed: int = 0) -> None:
        if not 0.0 < confidence < 1.0:
            raise ValueError(f"confidence must be in (0, 1), got {confidence}")
        if n_boot < 1:
            raise ValueError(f"n_boot must be >= 1, got {n_boot}")
        self.n_boot, self.confidence, self.seed = int(n_boot), float(confidence), int(seed)
        self.horizons: tuple[int, ...] | None = None
        self._cells: dict[tuple[str, str], _Cell] = {}
        self._forecasters: list[str] = []

    # -- input

    def add(
        self,
        forecaster: str,
        task: str | Sequence[str] | np.ndarray,
        horizons: Sequence[int] | np.ndarray,
        metrics: Mapping[str, np.ndarray],
        episodes: Sequence[int] | np.ndarray,
    ) -> None:
        """Add a batch: ``metrics`` from :func:`window_metrics` (key → (N, M), NaN = excluded), ``task`` one
        name or (N,) names, ``horizons`` (M,) control steps (the same in every call), ``episodes`` (N,) ids."""
        horizons = tuple(int(h) for h in np.asarray(horizons).reshape(-1))
        if self.horizons is None:
            self.horizons = horizons
        elif horizons != self.horizons:
            raise ValueError(f"horizons {horizons} differ from the accumulator's {self.horizons}")
        episodes = np.asarray(episodes, dtype=np.int64).reshape(-1)
        n, m = len(episodes), len(horizons)
        tasks = np.full(n, task, dtype=object) if isinstance(task, str) else np.asarray(task, dtype=object)
        if tasks.shape != (n,):
            raise ValueError(f"task must be one name or {n} names, got shape {tasks.shape}")
        unknown = sorted(set(metrics) - set(METRIC_KEYS))
        if unknown:
            raise KeyError(f"unknown metric key(s) {unknown} (known: {list(METRIC_KEYS)})")
        values = np.full((n, m, len(METRIC_KEYS)), np.nan)
        for j, key in enumerate(METRIC_KEYS):
            if key in metrics:
                v = np.asarray(metrics[key], dtype=np.float64)
                if v.shape != (n, m):
                    raise ValueError(f"metric {key} has shape {v.shape}, expected {(n, m)}")
                values[:, :, j] = v
        if forecaster not in self._forecasters:
            self._forecasters.append(forecaster)
        present = ~np.isnan(values)
        filled = np.where(present, values, 0.0)
        for i in range(n):
            cell = self._cells.setdefault((forecaster, str(tasks[i])), _Cell())
            ep = int(episodes[i])
            if ep not in cell.sums:
                cell.sums[ep], cell.counts[ep] = np.zeros((m, len(METRIC_KEYS))), np.zeros((m, len(METRIC_KEYS)))
            cell.sums[ep] += filled[i]
            cell.counts[ep] += present[i]

    @property
    def forecasters(self) -> list[str]:
        return list(self._forecasters)

    @property
    def tasks(self) -> list[str]:
        return sorted({task for _, task in self._cells})

    def subset(self, tasks: Iterable[str]) -> MetricAccumulator:
        """A new accumulator with only ``tasks`` (sharing the data; for seen / unseen tables)."""
        wanted = set(tasks)
        out = MetricAccumulator(n_boot=self.n_boot, confidence=self.confidence, seed=self.seed)
        out.horizons = self.horizons
        out._cells = {k: c for k, c in self._cells.items() if k[1] in wanted}
        out._forecasters = [f for f in self._forecasters if any(k[0] == f for k in out._cells)]
        return out

    # -- summary

    def _draw_weights(self, task: str, n_episodes: int) -> np.ndarray:
        """(B, n_episodes) how often each episode is drawn in each resample (seeded per task)."""
        rng = np.random.default_rng([self.seed, zlib.crc32(task.encode("utf-8"))])
        idx = rng.integers(0, n_episodes, size=(self.n_boot, n_episodes))
        weights = np.zeros((self.n_boot, n_episodes))
        np.add.at(weights, (np.arange(self.n_boot)[:, None], idx), 1.0)
        return weights

    def _task_stats(self, forecaster: str, task: str) -> dict[str, np.ndarray]:
        """Point estimates (H, K), bootstrap draws (B, H, K), episode and window counts of one cell."""
        cell = self._cells[(forecaster, task)]
        eps = sorted(cell.sums)
        sums = np.stack([cell.sums[e] for e in eps])  # (n_ep, H, K)
        counts = np.stack([cell.counts[e] for e in eps])
        with np.errstate(invalid="ignore", divide="ignore"):
            point = sums.sum(0) / counts.sum(0)
            if len(eps) >= 2:
                w = self._draw_weights(task, len(eps))
                draws = np.einsum("be,ehk->bhk", w, sums) / np.einsum("be,ehk->bhk", w, counts)
            else:
                draws = np.full((self.n_boot, *point.shape), np.nan)
        return {"point": point, "draws": draws, "episodes": len(eps), "windows": counts.sum(0)}

    def records(self, *, horizons: Sequence[int] | None = None) -> list[dict]:
        """One record per (forecaster, task, horizon): ``forecaster``, ``task``, ``horizon`` (int, or
        ``"all"`` for the mean over ``horizons``, default all the accumulator's), ``episodes``, ``windows``
        (windows scored on the hand metrics at that horizon; for ``"all"`` at the least clamped one, i.e.
        the windows evaluated), and for every metric key its mean and
        ``<key>_low`` / ``<key>_high`` (NaN where a forecaster has no such metric, e.g. no entities).

        Order: per forecaster (first-added first), tasks by name then ``"mean over tasks"``; within each,
        horizons ascending then ``"all"``."""
        if self.horizons is None:
            return []
        chosen = self.horizons if horizons is None else tuple(int(h) for h in horizons)
        missing = sorted(set(chosen) - set(self.horizons))
        if missing:
            raise ValueError(f"horizons {missing} were not evaluated (have {self.horizons})")
        cols = [self.horizons.index(h) for h in chosen]
        hand_window = METRIC_KEYS.index("hand_err_3d_cm")
        out: list[dict] = []
        for forecaster in self._forecasters:
            tasks = sorted(t for f, t in self._cells if f == forecaster)
            per_task = {t: self._task_stats(forecaster, t) for t in tasks}
            scopes: list[tuple[str, np.ndarray, np.ndarray, int, np.ndarray]] = []
            for t, s in per_task.items():
                scopes.append((t, s["point"][cols], s["draws"][:, cols], s["episodes"], s["windows"][cols]))
            if tasks:
                point = _nanmean(np.stack([s[1] for s in scopes]), axis=0)  # mean of per-task means
                draws = _nanmean(np.stack([s[2] for s in scopes]), axis=0)  # b-th draw of every task
                if any(s[3] < 2 for s in scopes):
                    draws = np.full_like(draws, np.nan)
                n_ep = sum(s[3] for s in scopes)
                windows = np.sum(np.stack([s[4] for s in scopes]), axis=0)
                scopes.append((MEAN_OVER_TASKS, point, draws, n_ep, windows))
            for task, point, draws, n_ep, windows in scopes:
                low, high = _percentile_interval(draws, self.confidence)
                avg_point = _nanmean(point, axis=0)
                avg_low, avg_high = _percentile_interval(_nanmean(draws, axis=1), self.confidence)
                rows = [(h, point[j], low[j], high[j], windows[j]) for j, h in enumerate(chosen)]
                rows.append((ALL_HORIZONS, avg_point, avg_low, avg_high, windows.max(0)))
                for h, mean, lo, hi, win in rows:
                    rec: dict = {"forecaster": forecaster, "task": task, "horizon": h, "episodes": int(n_ep),
                                 "windows": int(win[hand_window])}  # fmt: skip
                    for k, key in enumerate(METRIC_KEYS):
                        rec[key], rec[f"{key}_low"], rec[f"{key}_high"] = float(mean[k]), float(lo[k]), float(hi[k])
                    out.append(rec)
        return out


def has_metric(records: Iterable[Mapping], key: str) -> bool:
    """Whether any record has a finite value of ``key`` (e.g. ``scene_err_3d_cm`` when entities were predicted)."""
    return any(key in r and not math.isnan(float(r[key])) for r in records)
