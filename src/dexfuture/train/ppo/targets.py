"""The target source a PPO run trains against, from its config (``TrainConfig.target`` + ``target_options``).

``demo`` and ``none`` take no options; ``demo_reanchored`` (privileged: the demo re-anchored at the
judged frame every S steps, a perfect receding-horizon predictor) takes ``refresh_stride``.
``predicted`` is the hierarchy's low-level training (the paper's two stages with a frozen predictor):

- ``predictors``: fold predictor folders (``bundled:NAME``, predictor / checkpoint / run folders);
- ``role``: ``seen`` (default: each training task answered by a fold that trained on other demos of it) or
  ``unseen`` (one that never saw it);
- ``observations``: ``demo`` (stage 1: the predictor reads the recorded demo and its feature cache, encoded
  once per dataset; nothing rendered) or ``live`` (stage 2: the frames rendered from the rollout);
- ``refresh_stride``: S control steps between refreshes (default 4).
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence

from dexfuture.control.predicted import DemoObservations, LiveObservations, PredictedTargets, route_predictors
from dexfuture.control.target_sources import make_target_source
from dexfuture.data.io import DemoDataset
from dexfuture.models.encoders import ensure_features, make_encoder
from dexfuture.models.predictor.checkpoint import check_encoder_weights, load_predictor, resolve_predictor_dir
from dexfuture.target_source import TargetSource

PREDICTED_OPTIONS = {"predictors", "role", "observations", "refresh_stride"}


def make_training_source(
    target: str, options: Mapping, dataset: DemoDataset, tasks: Sequence[str]
) -> TargetSource:
    """The source of ``target`` for a run on ``dataset``'s episodes of ``tasks``; one-line errors."""
    options = dict(options)
    if target == "demo_reanchored":  # privileged diagnostic: a perfect receding-horizon predictor
        unknown = sorted(set(options) - {"refresh_stride"})
        if unknown:
            raise ValueError(f"target_options: target 'demo_reanchored' takes refresh_stride only, got {unknown}")
        return make_target_source(target, refresh_stride=int(options.get("refresh_stride", 4)))
    if target != "predicted":
        if options:
            raise ValueError(f"target_options: target {target!r} takes none, got {sorted(options)}")
        return make_target_source(target)
    unknown = sorted(set(options) - PREDICTED_OPTIONS)
    if unknown or not options.get("predictors"):
        raise ValueError(f"target_options: target 'predicted' takes {sorted(PREDICTED_OPTIONS)} (predictors "
                         f"required), got {sorted(options)}")  # fmt: skip
    folds = [load_predictor(resolve_predictor_dir(p)) for p in options["predictors"]]
    by_task = route_predictors(folds, sorted(set(tasks)), options.get("role", "seen"))
    config = next(iter(by_task.values())).config
    kind = options.get("observations", "demo")
    encoder = make_encoder(config.encoder) if config.use_vision else None
    for path, (model, meta) in zip(options["predictors"], folds):
        if model.config.use_vision:
            check_encoder_weights(str(path), meta, encoder.weights_sha256, encoder.name)
    if kind == "demo":
        store = ensure_features(dataset, encoder) if encoder is not None else None
        observations = DemoObservations(dataset, store)
    elif kind == "live":
        observations = LiveObservations(encoder)
    else:
        raise ValueError(f"target_options.observations: expected 'demo' (stage 1) or 'live' (stage 2), got {kind!r}")
    return PredictedTargets(by_task, refresh_stride=int(options.get("refresh_stride", 4)), observations=observations)
