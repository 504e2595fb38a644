"""The torch adapter: (episode, t) windows of a :class:`~dexfuture.data.io.reader.DemoDataset` as tensors."""

from __future__ import annotations

import math
import os
from collections.abc import Iterable, Sequence

import numpy as np
import torch

from dexfuture.data.io.reader import DEFAULT_HORIZONS, DemoDataset


class WindowDataset(torch.utils.data.Dataset):
    """(episode, t) windows of a :class:`DemoDataset` as dicts of torch tensors.

    Enumerates t = 0, stride, 2*stride, ... < T of every selected episode. Items have the
    keys of :meth:`DemoDataset.window` (``hist/<f>`` (K+1, ...), ``future/<f>`` (M, ...),
    masks, episode fields) plus ``episode`` and ``t`` (int64 scalars); batched by a
    DataLoader they gain a leading B axis. dtypes are kept (rgb stays uint8).
    """

    def __init__(
        self,
        dataset: DemoDataset | str | os.PathLike,
        *,
        history: int = 0,
        horizons: Sequence[int] = DEFAULT_HORIZONS,
        fields: str | Iterable[str] | None = None,
        split: str | None = None,
        tasks: str | Iterable[str] | None = None,
        stride: int = 1,
    ) -> None:
        self.dataset = dataset if isinstance(dataset, DemoDataset) else DemoDataset(dataset)
        if stride < 1:
            raise ValueError(f"stride must be >= 1, got {stride}")
        if history < 0:
            raise ValueError(f"history must be >= 0, got {history}")
        self.history = int(history)
        self.horizons = tuple(int(h) for h in horizons)
        self.fields = self.dataset._select(fields)
        self.stride = int(stride)
        self.episode_ids = np.asarray(self.dataset.episode_indices(split, tasks), dtype=np.int64)
        lengths = [self.dataset.episodes[i]["length"] for i in self.episode_ids]
        counts = np.asarray([math.ceil(T / self.stride) for T in lengths], dtype=np.int64)
        self._offsets = np.concatenate([[0], np.cumsum(counts)])

    def __len__(self) -> int:
        return int(self._offsets[-1])

    def locate(self, k: int) -> tuple[int, int]:
        """Item index -> (episode index, frame t)."""
        if not 0 <= k < len(self):
            raise IndexError(f"window index {k} out of range ({len(self)} windows)")
        j = int(np.searchsorted(self._offsets, k, side="right")) - 1
        return int(self.episode_ids[j]), int(k - self._offsets[j]) * self.stride

    def __getitem__(self, k: int) -> dict[str, torch.Tensor]:
        episode, t = self.locate(int(k))
        window = self.dataset.window(episode, t, history=self.history, horizons=self.horizons, fields=self.fields)
        item = {key: torch.from_numpy(np.ascontiguousarray(v)) for key, v in window.items()}
        item["episode"] = torch.tensor(episode, dtype=torch.int64)
        item["t"] = torch.tensor(t, dtype=torch.int64)
        return item
