"""On-disk cache of frozen-encoder patch features, one grid per dataset frame, each frame encoded once.

Training the future-state predictor reads the same frames for many epochs through an encoder that never
changes, so the features are computed once and memory-mapped afterwards::

    <dataset>/features/                      (or the cache_dir given)
      <encoder name>-<weights sha256[:12]>/  one entry per encoder *and* weights
        features.npy   float16 (num_frames, C, h, w), row i = global frame i of the dataset
        meta.json      what the entry was computed from (encoder, weights, grid, dataset checksum, ...)

An entry is written into a temporary folder beside it and renamed into place only when every frame is
in, so a crash or a kill leaves a ``.<name>.*.tmp`` folder, never a half-filled entry. The dataset
checksum is a sha256 over the episode table's per-episode rgb sha256 (``info.json``), so an entry goes
stale exactly when the images do. float16 halves the disk and page-cache footprint; normalised patch
features lie well within its range and its 3 significant digits are below what the predictor resolves.
"""

from __future__ import annotations

import hashlib
import json
import os
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch
from tqdm import tqdm

from dexfuture.atomic import atomic_dir
from dexfuture.data.io.reader import DemoDataset
from dexfuture.models.encoders.base import FrozenEncoder

FORMAT_VERSION = 1
FEATURES_FILE = "features.npy"
META_FILE = "meta.json"
DTYPE = "float16"
#: meta keys that must equal what the current encoder and dataset would write for an entry to be reused
#: (precision too: bf16 features of EfficientNet-Lite0 differ from fp32 ones by 3-9 % of their norm, so a
#: predictor trained on one must not silently be fed the other)
MATCHED_KEYS = ("format_version", "encoder", "weights_sha256", "feature_dim", "grid", "stride", "input_size",
                "precision", "image_size", "dataset_checksum", "num_frames", "dtype")  # fmt: skip


class FeatureCacheError(ValueError):
    """A feature cache entry cannot be used or made; the message is one line naming the folder."""


def entry_name(encoder: FrozenEncoder) -> str:
    """``<encoder.name>-<first 12 hex of its weights sha256>``: one entry per architecture *and* weights."""
    return f"{encoder.name}-{encoder.weights_sha256[:12]}"


def dataset_checksum(dataset: DemoDataset) -> str:
    """sha256 over the episode table's (start, length, rgb sha256): changes exactly when the images do."""
    rows = []
    for ep in dataset.episodes:
        rgb = ep.get("sha256", {}).get("rgb") or json.dumps(ep, sort_keys=True, default=str)
        rows.append([ep["start"], ep["length"], rgb])
    blob = json.dumps({"image_size": dataset.image_size, "episodes": rows}, sort_keys=True).encode()
    return hashlib.sha256(blob).hexdigest()


def expected_meta(dataset: DemoDataset, encoder: FrozenEncoder) -> dict[str, Any]:
    """The meta.json an entry of ``encoder`` over ``dataset`` has."""
    return {
        "format_version": FORMAT_VERSION,
        "encoder": encoder.name,
        "weights_sha256": encoder.weights_sha256,
        "feature_dim": int(encoder.feature_dim),
        "grid": list(encoder.grid),
        "stride": int(encoder.stride),
        "input_size": int(encoder.input_size),
        "image_size": list(dataset.image_size) if dataset.image_size else None,
        "dataset_checksum": dataset_checksum(dataset),
        "num_frames": int(dataset.num_frames),
        "dtype": DTYPE,
        "precision": encoder.precision,
        "dataset": str(dataset.path),  # informative only: a moved dataset keeps its cache
    }


# ------------------------------------------------------------------------------------------- reading


@dataclass
class FeatureStore:
    """A complete cache entry, memory-mapped read-only.

    ``features`` is the (num_frames, C, h, w) float16 memmap; :meth:`read` copies rows out of it.
    """

    path: Path
    meta: dict[str, Any] = field(repr=False)
    features: np.ndarray = field(repr=False)

    @property
    def num_frames(self) -> int:
        return int(self.features.shape[0])

    @property
    def feature_dim(self) -> int:
        return int(self.meta["feature_dim"])

    @property
    def grid(self) -> tuple[int, int]:
        """(h, w) feature cells per frame."""
        h, w = self.meta["grid"]
        return int(h), int(w)

    @property
    def precision(self) -> str:
        """Compute precision of the encoder that wrote the entry ("fp32" | "bf16")."""
        return str(self.meta["precision"])

    @property
    def stride(self) -> int:
        """px of the encoder's resized input per cell."""
        return int(self.meta["stride"])

    @property
    def image_size(self) -> tuple[int, int] | None:
        """(H, W) of the dataset frames the features were computed from."""
        size = self.meta["image_size"]
        return (int(size[0]), int(size[1])) if size else None

    def __len__(self) -> int:
        return self.num_frames

    def read(self, rows: np.ndarray | list[int]) -> np.ndarray:
        """Features of global frames ``rows`` (n,) → float16 (n, C, h, w), a fresh array (not a view)."""
        rows = np.asarray(rows, dtype=np.int64).reshape(-1)
        if rows.size and (rows.min() < 0 or rows.max() >= self.num_frames):
            bad = int(rows.min() if rows.min() < 0 else rows.max())
            raise IndexError(f"{self.path}: frame {bad} out of range ({self.num_frames} frames)")
        return np.array(self.features[rows])


def _read_meta(path: Path) -> dict[str, Any]:
    try:
        meta = json.loads((path / META_FILE).read_text())
    except (OSError, ValueError) as e:
        raise FeatureCacheError(
            f"{path}: unreadable {META_FILE} ({type(e).__name__}); delete the folder to re-encode"
        ) from e
    if not isinstance(meta, dict) or any(k not in meta for k in MATCHED_KEYS):
        raise FeatureCacheError(f"{path}: {META_FILE} is not a feature cache meta file; delete the folder to re-encode")
    return meta


def open_feature_store(path: str | os.PathLike) -> FeatureStore:
    """Open the complete entry at ``path`` memory-mapped; its array must match its meta.json."""
    path = Path(path)
    if not path.is_dir():
        raise FeatureCacheError(f"{path}: feature cache entry not found")
    meta = _read_meta(path)
    if meta["format_version"] != FORMAT_VERSION:
        raise FeatureCacheError(
            f"{path}: cache format version {meta['format_version']}, this code reads {FORMAT_VERSION}; "
            "delete the folder to re-encode"
        )
    try:
        features = np.load(path / FEATURES_FILE, mmap_mode="r")
    except (OSError, ValueError) as e:
        raise FeatureCacheError(f"{path}: cannot map {FEATURES_FILE} ({type(e).__name__}); delete the folder") from e
    want = (meta["num_frames"], meta["feature_dim"], *meta["grid"])
    if features.shape != tuple(want) or features.dtype != np.dtype(meta["dtype"]):
        raise FeatureCacheError(
            f"{path}: {FEATURES_FILE} is {features.dtype} {list(features.shape)}, meta.json says "
            f"{meta['dtype']} {list(want)}; delete the folder to re-encode"
        )
    return FeatureStore(path=path, meta=meta, features=features)


# ------------------------------------------------------------------------------------------- writing


def _frame_batches(dataset: DemoDataset, batch_size: int) -> Iterator[tuple[int, np.ndarray]]:
    """(first global row, rgb (n, H, W, 3) uint8) in frame order, n ≤ ``batch_size``: episodes are read
    whole (the reader's public unit) and batches run across their boundaries."""
    h, w = dataset.image_size
    pending, row = np.empty((0, h, w, 3), np.uint8), 0  # frames not yet yielded; global row of pending[0]
    for i, ep in enumerate(dataset.episodes):
        if ep["start"] != row + len(pending):
            raise FeatureCacheError(f"{dataset.path}: episode {i} starts at frame {ep['start']}, "
                                    f"expected {row + len(pending)} (episodes must tile the frames)")  # fmt: skip
        pending = np.concatenate([pending, dataset.episode(i, fields="rgb")["rgb"]])
        while len(pending) >= batch_size:
            yield row, pending[:batch_size]
            pending, row = pending[batch_size:], row + batch_size
    if len(pending):
        yield row, pending


def _encode_into(path: Path, dataset: DemoDataset, encoder: FrozenEncoder, meta: dict, batch_size: int,
                 progress: bool) -> None:  # fmt: skip
    c, (h, w) = encoder.feature_dim, encoder.grid
    out = np.lib.format.open_memmap(path / FEATURES_FILE, mode="w+", dtype=DTYPE, shape=(dataset.num_frames, c, h, w))
    filled = 0
    with tqdm(total=dataset.num_frames, unit="frame", desc=entry_name(encoder), disable=not progress) as bar:
        for start, rgb in _frame_batches(dataset, batch_size):
            feats = encoder(torch.from_numpy(rgb))
            if tuple(feats.shape) != (len(rgb), c, h, w):
                raise FeatureCacheError(
                    f"{encoder.name}: forward gave {list(feats.shape)}, expected {[len(rgb), c, h, w]}"
                )
            out[start : start + len(rgb)] = feats.to(torch.float16).cpu().numpy()
            filled += len(rgb)
            bar.update(len(rgb))
    if filled != dataset.num_frames:
        raise FeatureCacheError(f"{dataset.path}: episodes cover {filled} frames, info.json says {dataset.num_frames}")
    out.flush()
    del out
    (path / META_FILE).write_text(json.dumps(meta, indent=2) + "\n")


def ensure_features(
    dataset: DemoDataset,
    encoder: FrozenEncoder,
    *,
    cache_dir: str | os.PathLike | None = None,
    batch_size: int = 16,
    progress: bool = True,
    overwrite: bool = False,
) -> FeatureStore:
    """The cached features of every frame of ``dataset`` under ``encoder``, encoding them if not cached.

    The entry is ``(cache_dir or <dataset>/features)/<encoder.name>-<weights_sha256[:12]>``. An existing
    entry whose meta.json matches is opened without encoding anything; one that does not match (the
    dataset's images or frame count changed, or the encoder runs at another precision) is an error
    unless ``overwrite`` re-encodes it. Under torchrun, let one rank encode before the others call this.
    """
    if not dataset.has_images:
        raise FeatureCacheError(f"{dataset.path}: dataset has no rgb frames to encode (written without images)")
    if batch_size < 1:
        raise ValueError(f"batch_size must be >= 1, got {batch_size}")
    root = Path(cache_dir) if cache_dir is not None else dataset.path / "features"
    path = root / entry_name(encoder)
    meta = expected_meta(dataset, encoder)
    if path.exists() and not overwrite:
        found = _read_meta(path)
        diff = [f"{k}: cached {_short(found.get(k))}, now {_short(meta[k])}"
                for k in MATCHED_KEYS if found.get(k) != meta[k]]  # fmt: skip
        if diff:
            raise FeatureCacheError(
                f"{path}: cached features do not match this dataset/encoder ({'; '.join(diff)}); "
                "delete the folder or pass overwrite=True to re-encode"
            )
        return open_feature_store(path)
    with atomic_dir(path) as tmp:
        _encode_into(tmp, dataset, encoder, meta, batch_size, progress)
    return open_feature_store(path)


def _short(value: Any) -> str:
    """A meta value for a one-line message: hashes cut to 12 hex digits."""
    s = str(value)
    return s[:12] + "..." if isinstance(value, str) and len(s) == 64 else s
