"""Evaluation of future-state forecasters (the paper's Table 2 / Table 3): metrics, baselines, tables, figures.

A forecaster (:class:`Forecaster`: ``name``, ``fields``, ``predict(batch)``) sees the last K+1 frames of a
window and predicts the hand links (and optionally the entities) at horizons h control steps ahead.
:func:`evaluate_forecasters` scores any number of them on the same windows and returns a
:class:`PredictorReport`; :mod:`.tables` turns reports into markdown / CSV tables and :mod:`.figure`
draws forecasts on a frame. :mod:`.baselines` holds the non-learned forecasters (stationary, constant
velocity, nearest neighbour) the learned predictor is compared with.
"""

from dexfuture.eval.predictor.baselines import ConstantVelocity, NearestNeighbour, Stationary
from dexfuture.eval.predictor.metrics import (
    ALL_HORIZONS,
    MEAN_OVER_TASKS,
    METRIC_KEYS,
    METRICS,
    MetricAccumulator,
    window_metrics,
)
from dexfuture.eval.predictor.runner import (
    DEFAULT_HISTORY,
    DEFAULT_HORIZONS,
    DEFAULT_STRIDE,
    Forecaster,
    PredictorReport,
    evaluate_forecasters,
    iter_window_batches,
)

__all__ = [
    "ALL_HORIZONS",
    "DEFAULT_HISTORY",
    "DEFAULT_HORIZONS",
    "DEFAULT_STRIDE",
    "MEAN_OVER_TASKS",
    "METRICS",
    "METRIC_KEYS",
    "ConstantVelocity",
    "Forecaster",
    "MetricAccumulator",
    "NearestNeighbour",
    "PredictorReport",
    "Stationary",
    "evaluate_forecasters",
    "iter_window_batches",
    "window_metrics",
]
