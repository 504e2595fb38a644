"""Training windows for the predictor: (episode, t) windows of a dataset with their cached frame features.

Every frame t of every selected episode is a window (history t−K..t, futures t+h; clamped at the episode's
edges and flagged in ``hist_mask`` / ``future_mask``). Batches are drawn by :meth:`PredictorWindows.sample`
from a generator seeded by (seed, step), so a resumed run draws exactly the batches an uninterrupted one
would, and every ``torchrun`` rank draws the same global batch and takes its own slice of it.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
import torch

from dexfuture.data.io import DemoDataset
from dexfuture.geometry.rotations import quat_conj, quat_mul, quat_to_axis_angle
from dexfuture.models.encoders.cache import FeatureStore
from dexfuture.models.predictor.batch import ENTITY_FRAME_FIELDS, WINDOW_FIELDS
from dexfuture.models.predictor.heads import SCALE_NAMES


class PredictorWindows:
    """Windows of ``episodes`` of ``dataset``; ``features`` None for a model without vision."""

    def __init__(
        self,
        dataset: DemoDataset,
        features: FeatureStore | None,
        *,
        episodes: Sequence[int],
        history: int,
        horizons: Sequence[int],
    ) -> None:
        self.dataset = dataset
        self.features = features
        self.history = int(history)
        self.horizons = tuple(int(h) for h in horizons)
        self.episodes = [int(e) for e in episodes]
        if not self.episodes:
            raise ValueError(f"{dataset.path}: no episodes selected for the predictor's windows")
        pairs = [(e, t) for e in self.episodes for t in range(dataset.episodes[e]["length"])]
        self.index = np.asarray(pairs, dtype=np.int64)  # (num_windows, 2): episode, t
        if features is not None and features.features.shape[0] != dataset.num_frames:
            raise ValueError(f"{dataset.path}: feature cache holds {features.features.shape[0]} frames, "
                             f"the dataset {dataset.num_frames}")  # fmt: skip

    def __len__(self) -> int:
        return len(self.index)

    def sample(
        self, batch_size: int, *, seed: int, step: int, start_frames: int = 0, start_share: float = 0.0
    ) -> np.ndarray:
        """Window ids of the global batch of ``step`` (the same on every rank and after a resume).

        With ``start_share > 0``, that share of the batch (rounded) is drawn from the windows whose frame is
        below ``start_frames`` — the start of every episode, where the hands begin to move from rest and
        which uniform sampling sees in well under 10 % of its draws — and the rest uniformly from all."""
        rng = np.random.default_rng([int(seed), int(step)])
        n_start = int(round(batch_size * start_share)) if start_frames > 0 else 0
        ids = rng.integers(0, len(self.index), size=int(batch_size) - n_start)
        if n_start:
            early = self._start_windows(start_frames)
            ids = np.concatenate([early[rng.integers(0, len(early), size=n_start)], ids])
        return ids

    def _start_windows(self, start_frames: int) -> np.ndarray:
        """Window ids whose frame is below ``start_frames`` (computed once per value, not every step)."""
        cache = self.__dict__.setdefault("_starts", {})
        if start_frames not in cache:
            cache[start_frames] = np.flatnonzero(self.index[:, 1] < start_frames)
        return cache[start_frames]

    def batch(self, ids: np.ndarray) -> dict[str, torch.Tensor]:
        """Collated windows ``ids``: ``hist/<f>`` (B, K+1, ...), ``future/<f>`` (B, M, ...), episode fields,
        ``hist_mask``/``future_mask``, ``features`` (B, K+1, C, h, w) float16 (when cached), ``episode``,
        ``t`` (B,)."""
        items = [
            self.dataset.window(int(e), int(t), history=self.history, horizons=self.horizons, fields=WINDOW_FIELDS)
            for e, t in self.index[ids]
        ]
        out = {k: torch.from_numpy(np.stack([it[k] for it in items])) for k in items[0]}
        out["episode"] = torch.from_numpy(self.index[ids, 0].copy())
        out["t"] = torch.from_numpy(self.index[ids, 1].copy())
        if self.features is not None:
            out["features"] = torch.from_numpy(self.features.read(
                self.dataset.history_rows(self.index[ids, 0], self.index[ids, 1], self.history + 1).reshape(-1)))
            out["features"] = out["features"].reshape(len(ids), self.history + 1, *out["features"].shape[1:])
        return out


def change_scales(
    windows: PredictorWindows, *, entity_of_hand: Sequence[int], num_windows: int = 2048, seed: int = 0
) -> dict[str, np.ndarray]:
    """Root-mean-square change between the current frame and each horizon (M,) per predicted quantity,
    from a sample of the training windows (see :mod:`dexfuture.models.predictor.heads`)."""
    rng = np.random.default_rng(seed)
    ids = rng.choice(len(windows), size=min(num_windows, len(windows)), replace=False)
    saved, windows.features = windows.features, None  # the scales need no pixels
    try:
        b = {k: v.numpy() for k, v in windows.batch(ids).items()}
    finally:
        windows.features = saved
    slots = np.asarray(entity_of_hand)

    def now_future(name: str) -> tuple[np.ndarray, np.ndarray]:
        now, fut = b[f"hist/{name}"][:, -1][:, None], b[f"future/{name}"]
        if name in ENTITY_FRAME_FIELDS:
            now, fut = now[:, :, slots], fut[:, :, slots]
        return now.astype(np.float64), fut.astype(np.float64)

    def rms(x: np.ndarray) -> np.ndarray:  # (B, M, ...) → (M,)
        return np.sqrt(np.mean(x.reshape(x.shape[0], x.shape[1], -1) ** 2, axis=(0, 2)))

    out = {}
    for name in SCALE_NAMES:
        if name in ("wrist_rot", "entity_rot"):
            now, fut = now_future("wrist_quat" if name == "wrist_rot" else "entity_quat")
            out[name] = rms(quat_to_axis_angle(quat_mul(fut, quat_conj(now))))
        else:
            now, fut = now_future(name)
            out[name] = rms(fut - now)
    # the change at h = 0 is 0: weigh that horizon's errors like the nearest later horizon's
    zero = [j for j, h in enumerate(windows.horizons) if h == 0]
    if zero and len(windows.horizons) > 1:
        for name in out:
            out[name][zero] = out[name][zero[-1] + 1]
    return out
