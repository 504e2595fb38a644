"""The trained predictor as a :class:`~dexfuture.eval.predictor.runner.Forecaster`.

It reads the same history fields a training window holds, the cached frozen-encoder features of the
window's frames (the cache of the dataset being evaluated, made with the encoder weights the predictor
trained on; anything else is refused), and returns its decoded link and entity positions / projections.
"""

from __future__ import annotations

import numpy as np
import torch

from dexfuture.data.io import DemoDataset
from dexfuture.models.encoders.cache import FeatureStore
from dexfuture.models.precision import resolve_precision
from dexfuture.models.predictor.batch import EPISODE_FIELDS, HISTORY_FIELDS, model_inputs
from dexfuture.models.predictor.model import FuturePredictor


class LearnedForecaster:
    def __init__(
        self,
        name: str,
        model: FuturePredictor,
        dataset: DemoDataset,
        features: FeatureStore | None,
        *,
        precision: str = "auto",
    ) -> None:
        if model.config.use_vision and features is None:
            raise ValueError(f"{name}: this predictor reads visual features; give it the dataset's feature cache")
        self.name = name
        self.model = model.eval()
        self.dataset = dataset
        self.store = features if model.config.use_vision else None
        self.precision = resolve_precision(precision)
        self.fields = tuple(HISTORY_FIELDS) + tuple(EPISODE_FIELDS)
        self.horizons = tuple(model.config.horizons)

    @torch.no_grad()
    def predict(self, batch: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
        c = self.model.config
        if tuple(int(h) for h in batch["horizons"]) != self.horizons:
            raise ValueError(f"{self.name}: predicts horizons {self.horizons}, asked for {tuple(batch['horizons'])}")
        num_frames = batch["hist/link_pos"].shape[1]
        if num_frames != c.num_frames:
            raise ValueError(f"{self.name}: sees {c.num_frames} frames, the windows have {num_frames}")
        tensors = {k: torch.from_numpy(np.ascontiguousarray(v)) for k, v in batch.items() if k != "horizons"}
        if self.store is not None:
            rows = self.dataset.history_rows(batch["episode"], batch["t"], num_frames)
            feats = self.store.read(rows.reshape(-1))
            tensors["features"] = torch.from_numpy(feats).reshape(len(rows), num_frames, *feats.shape[1:])
        with torch.autocast("cpu", dtype=torch.bfloat16, enabled=self.precision == "bf16"):
            pred = self.model(model_inputs(tensors))["pred"]
        out = {"link_pos": pred["link_pos"].numpy(), "link_uv": pred["link_uv"].numpy()}
        # entity slots: the hands' entities where the model predicts them, the current state elsewhere
        m = len(self.horizons)
        for key, field in (("entity_pos", "hist/entity_pos"), ("entity_uv", "hist/entity_uv")):
            now = batch[field][:, -1]  # (N, E, d)
            slots = np.repeat(now[:, None], m, axis=1).astype(np.float32)
            for hand, slot in enumerate(c.entity_of_hand):
                slots[:, :, slot] = pred[key][:, :, hand].numpy()
            out[key] = slots
        return out


class TaskRouter:
    """One forecaster made of several, each answering for the windows of its own tasks.

    The paper's protocol reports every task by a predictor that never saw it: with two folds of tasks,
    ``TaskRouter("dexfuture", {task: fold_b_predictor for task in fold_a} | {task: fold_a_predictor for
    task in fold_b}, dataset)`` is that column. Windows are grouped by the forecaster of their task."""

    def __init__(self, name: str, by_task: dict[str, object], dataset: DemoDataset) -> None:
        self.name = name
        self.by_task = dict(by_task)
        self.dataset = dataset
        members = list({id(f): f for f in self.by_task.values()}.values())
        self.members = members
        self.fields = tuple(dict.fromkeys(x for f in members for x in f.fields))

    def predict(self, batch: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
        tasks = np.asarray([self.dataset.episodes[int(e)]["task"] for e in batch["episode"]])
        missing = sorted(set(tasks) - set(self.by_task))
        if missing:
            raise ValueError(f"{self.name}: no forecaster for task(s) {missing}")
        out: dict[str, np.ndarray] = {}
        n = len(tasks)
        for member in self.members:
            mine = np.flatnonzero([self.by_task[t] is member for t in tasks])
            if not len(mine):
                continue
            # every per-window array sliced to the member's windows; ``horizons`` (M,) is shared
            sub = {k: v if k == "horizons" else v[mine] for k, v in batch.items()}
            pred = member.predict(sub)
            for k, v in pred.items():
                if k not in out:
                    out[k] = np.zeros((n, *v.shape[1:]), dtype=v.dtype)
                out[k][mine] = v
        return out
