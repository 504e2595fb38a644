"""The dataset reader: a validated, read-only view of a dataset directory with episode and window reads."""

from __future__ import annotations

import itertools
import math
import os
from collections import OrderedDict
from collections.abc import Iterable, Sequence
from pathlib import Path

import numpy as np
import zarr

from dexfuture.data.errors import DatasetError
from dexfuture.data.io.validation import (
    DATA_DIR,
    EPISODE_GROUP,
    INFO_FILE,
    STATS_FILE,
    load_stats,
    one_line,
    read_json,
    sha256_hex,
    validate_info,
)
from dexfuture.data.schema import SPLITS, FieldSpec

DEFAULT_HORIZONS: tuple[int, ...] = tuple(range(0, 17, 2))  # future frames of a window (t + h)
_CACHE_MAX_FRAME_BYTES = 64 * 1024


class DemoDataset:
    """Read-only view of a dataset directory, validated on open.

    Opening checks info.json, stats.json and every array's metadata (shape, dtype,
    frame count) but reads no chunks; chunk problems surface as :class:`DatasetError`
    naming the field when data is read, or all at once via :meth:`verify`.

    Small per-frame fields of recently used episodes are cached (LRU, ``cache_bytes``)
    for :meth:`window`; image fields are always read from zarr on demand.
    """

    def __init__(self, path: str | os.PathLike, *, cache_bytes: int = 512 * 1024 * 1024) -> None:
        self.path = Path(path).absolute()
        self.cache_bytes = int(cache_bytes)
        if not self.path.is_dir():
            raise DatasetError(f"{self.path}: dataset directory not found")
        self._info = read_json(self.path / INFO_FILE)
        self._fields = validate_info(self.path / INFO_FILE, self._info)
        self._stats = load_stats(self.path / STATS_FILE, self._fields)
        self._open_arrays()
        self._register_recorded_tasks()

    def _register_recorded_tasks(self) -> None:
        """Converted recordings carry their task identity in each episode's ``task_info``: register it."""
        from dexfuture.data.tasks import register_recorded_tasks

        infos = [ep["task_info"] for ep in self.episodes if "task_info" in ep]
        try:
            register_recorded_tasks(infos)
        except (TypeError, ValueError) as e:
            raise DatasetError(f"{self.path / INFO_FILE}: episode task_info: {one_line(e)}") from e

    # -- arrays

    def _zpath(self, name: str) -> Path:
        sub = (EPISODE_GROUP, name) if self._fields[name].per == "episode" else (name,)
        return self.path.joinpath(DATA_DIR, *sub)

    def _open_arrays(self) -> None:
        zdir = self.path / DATA_DIR
        if not zdir.is_dir():
            raise DatasetError(f"{zdir}: not found")
        try:
            root = zarr.open_group(zdir, mode="r")
        except Exception as e:
            raise DatasetError(f"{zdir}: cannot open zarr group ({one_line(e)})") from e
        self._arrays: dict[str, zarr.Array] = {}
        for name, spec in self._fields.items():
            where = self._zpath(name)
            try:
                arr = root[f"{EPISODE_GROUP}/{name}" if spec.per == "episode" else name]
            except KeyError:
                raise DatasetError(f"{where}: field listed in info.json is missing from data.zarr") from None
            except Exception as e:
                raise DatasetError(f"{where}: cannot open zarr array ({one_line(e)})") from e
            if not isinstance(arr, zarr.Array):
                raise DatasetError(f"{where}: expected a zarr array, found a group")
            n, what = (self.num_frames, "frames") if spec.per == "frame" else (self.num_episodes, "episodes")
            if arr.ndim != len(spec.shape) + 1:
                raise DatasetError(f"{where}: {arr.ndim}-d array but info.json says (N, *{list(spec.shape)})")
            if arr.shape[0] != n:
                raise DatasetError(f"{where}: {arr.shape[0]} {what} but info.json says {n} (truncated file?)")
            if tuple(arr.shape[1:]) != spec.shape:
                raise DatasetError(
                    f"{where}: per-{spec.per} shape {list(arr.shape[1:])} but info.json says {list(spec.shape)}"
                )
            if np.dtype(arr.dtype) != np.dtype(spec.dtype):
                found = np.dtype(arr.dtype).name
                raise DatasetError(f"{where}: dtype {found} but info.json says {spec.dtype}")
            self._arrays[name] = arr
        self._checked_chunks: dict[str, set[int]] = {n: set() for n in self._fields}
        self._episode_arrays: dict[str, np.ndarray] = {}
        self._cache: OrderedDict[tuple[int, str], np.ndarray] = OrderedDict()
        self._cache_used = 0

    def __getstate__(self) -> dict:
        # zarr handles and caches are per process: DataLoader workers reopen them.
        state = {k: v for k, v in self.__dict__.items() if k not in ("_arrays", "_cache", "_episode_arrays")}
        return state

    def __setstate__(self, state: dict) -> None:
        self.__dict__.update(state)
        self._open_arrays()

    def __repr__(self) -> str:
        return (
            f"DemoDataset({str(self.path)!r}, episodes={self.num_episodes}, frames={self.num_frames}, "
            f"images={self.has_images})"
        )

    # -- properties

    @property
    def info(self) -> dict:
        return self._info

    @property
    def stats(self) -> dict[str, dict]:
        """name -> {mean, std, min, max: float32 arrays of the field shape (None if empty), count}."""
        return self._stats

    @property
    def num_episodes(self) -> int:
        return self._info["num_episodes"]

    @property
    def num_frames(self) -> int:
        return self._info["num_frames"]

    @property
    def fps(self) -> float:
        return self._info["fps"]

    @property
    def episodes(self) -> list[dict]:
        """Episode table from info.json (index, start, length, task, split, seed, entities, ...)."""
        return self._info["episodes"]

    @property
    def task_names(self) -> list[str]:
        return self._info["task_names"]

    @property
    def fields(self) -> dict[str, FieldSpec]:
        """All declared fields (schema v1 and extra), shapes resolved to ints."""
        return self._fields

    @property
    def frame_fields(self) -> list[str]:
        return [n for n, s in self._fields.items() if s.per == "frame"]

    @property
    def episode_field_names(self) -> list[str]:
        return [n for n, s in self._fields.items() if s.per == "episode"]

    @property
    def has_images(self) -> bool:
        return "rgb" in self._fields

    @property
    def image_size(self) -> tuple[int, int] | None:
        size = self._info["image_size"]
        return tuple(size) if size else None

    # -- low-level reads (every zarr access goes through here so errors name the field)

    def _check_chunks(self, name: str, lo: int, hi: int) -> None:
        """Raise if a chunk file covering rows [lo, hi) is missing (zarr would return zeros)."""
        if hi <= lo:
            return
        arr = self._arrays[name]
        grid = arr.shards or arr.chunks
        checked = self._checked_chunks[name]
        other = [range(math.ceil(s / c)) for s, c in zip(arr.shape[1:], grid[1:], strict=True)]
        for k in range(lo // grid[0], (hi - 1) // grid[0] + 1):
            if k in checked:
                continue
            for rest in itertools.product(*other):
                key = arr.metadata.encode_chunk_key((k, *rest))
                if not (self._zpath(name) / key).is_file():
                    raise DatasetError(
                        f"{self._zpath(name)}: chunk file {key} is missing "
                        f"(rows {k * grid[0]}:{min((k + 1) * grid[0], arr.shape[0])})"
                    )
            checked.add(k)

    def _read_rows(self, name: str, rows: slice | np.ndarray) -> np.ndarray:
        """Rows (frames or episodes) of one array; ``rows`` is a slice or sorted int array."""
        arr = self._arrays[name]
        if isinstance(rows, slice):
            lo, hi, _ = rows.indices(arr.shape[0])
            self._check_chunks(name, lo, hi)
        else:
            c = (arr.shards or arr.chunks)[0]
            for k in np.unique(rows // c):
                self._check_chunks(name, int(k) * c, int(k) * c + 1)
        try:
            if isinstance(rows, slice):
                return arr[rows]
            return arr.get_orthogonal_selection((rows,))
        except Exception as e:
            span = f"{lo}:{hi}" if isinstance(rows, slice) else f"{rows.min()}:{rows.max() + 1}"
            raise DatasetError(
                f"{self._zpath(name)}: cannot read rows {span} ({one_line(e)}); a chunk file is truncated or corrupted"
            ) from e

    def _episode_field(self, name: str) -> np.ndarray:
        """Whole per-episode array (num_episodes, ...), loaded once (it is small)."""
        if name not in self._episode_arrays:
            self._episode_arrays[name] = self._read_rows(name, slice(None))
        return self._episode_arrays[name]

    def _cached_frames(self, i: int, name: str) -> np.ndarray:
        key = (i, name)
        if key in self._cache:
            self._cache.move_to_end(key)
            return self._cache[key]
        ep = self.episodes[i]
        data = self._read_rows(name, slice(ep["start"], ep["start"] + ep["length"]))
        self._cache[key] = data
        self._cache_used += data.nbytes
        while self._cache_used > self.cache_bytes and len(self._cache) > 1:
            _, old = self._cache.popitem(last=False)
            self._cache_used -= old.nbytes
        return data

    def _cacheable(self, name: str) -> bool:
        """Small non-image frame fields are cached per episode; the rest is read on demand."""
        spec = self._fields[name]
        frame_bytes = math.prod(spec.shape) * np.dtype(spec.dtype).itemsize
        return spec.kind != "image" and frame_bytes <= _CACHE_MAX_FRAME_BYTES

    def _select(self, fields: str | Iterable[str] | None) -> list[str]:
        if fields is None:
            return list(self._fields)
        names = [fields] if isinstance(fields, str) else list(fields)
        unknown = [n for n in names if n not in self._fields]
        if unknown:
            raise KeyError(f"{self.path}: unknown field(s) {unknown} (declared: {list(self._fields)})")
        return names

    def _episode_index(self, i: int) -> int:
        n = self.num_episodes
        if not -n <= int(i) < n:
            raise IndexError(f"{self.path}: episode {i} out of range ({n} episodes)")
        return int(i) % n

    # -- public reads

    def episode(self, i: int, fields: str | Iterable[str] | None = None) -> dict[str, np.ndarray]:
        """All frames of episode ``i``: frame fields (T, ...) and episode fields (...).

        ``fields`` defaults to every declared field. Arrays are fresh copies.
        """
        i = self._episode_index(i)
        ep = self.episodes[i]
        rows = slice(ep["start"], ep["start"] + ep["length"])
        out = {}
        for name in self._select(fields):
            if self._fields[name].per == "frame":
                out[name] = self._read_rows(name, rows)
            else:
                out[name] = self._episode_field(name)[i].copy()
        return out

    def episode_indices(self, split: str | None = None, tasks: str | Iterable[str] | None = None) -> list[int]:
        """Indices of episodes in ``split`` (None = all) whose task is in ``tasks`` (None = all)."""
        if split is not None:
            known = set(SPLITS) | {ep["split"] for ep in self.episodes}
            if split not in known:
                raise ValueError(f"unknown split {split!r} (known: {sorted(known)})")
        if tasks is not None:
            tasks = {tasks} if isinstance(tasks, str) else set(tasks)
            unknown = sorted(tasks - set(self.task_names))
            if unknown:
                raise ValueError(f"unknown task(s) {unknown} (known: {self.task_names})")
        return [
            ep["index"]
            for ep in self.episodes
            if (split is None or ep["split"] == split) and (tasks is None or ep["task"] in tasks)
        ]

    def history_rows(self, episodes: Sequence[int], t: Sequence[int], num_frames: int) -> np.ndarray:
        """Global frame rows (N, num_frames) of frames t−num_frames+1..t of each (episode, t), oldest first,
        clamped to the episode (as :meth:`window` clamps); for reading per-frame caches such as features."""
        offsets = np.arange(-num_frames + 1, 1)
        rows = []
        for e, tt in zip(episodes, t):
            ep = self.episodes[self._episode_index(int(e))]
            rows.append(ep["start"] + np.clip(int(tt) + offsets, 0, ep["length"] - 1))
        return np.asarray(rows, dtype=np.int64).reshape(len(rows), num_frames)

    def window(
        self,
        episode: int,
        t: int,
        *,
        history: int = 0,
        horizons: Sequence[int] = DEFAULT_HORIZONS,
        fields: str | Iterable[str] | None = None,
    ) -> dict[str, np.ndarray]:
        """History and future samples of episode ``episode`` around frame ``t``.

        Returns for each frame field ``hist/<f>`` (K+1, ...) for frames t-K..t and
        ``future/<f>`` (M, ...) for frames t+h, h in ``horizons``; indices outside the
        episode are clamped to its first/last frame and flagged False in ``hist_mask``
        (K+1,) / ``future_mask`` (M,). Episode fields come back under their own name.
        """
        i = self._episode_index(episode)
        ep = self.episodes[i]
        T = ep["length"]
        if not 0 <= t < T:
            raise IndexError(f"{self.path}: t={t} outside episode {i} of length {T}")
        if history < 0:
            raise ValueError(f"history must be >= 0, got {history}")
        hist_raw = np.arange(t - history, t + 1)
        fut_raw = t + np.asarray(horizons, dtype=np.int64).reshape(-1)
        hist_idx, fut_idx = np.clip(hist_raw, 0, T - 1), np.clip(fut_raw, 0, T - 1)
        out: dict[str, np.ndarray] = {}
        for name in self._select(fields):
            if self._fields[name].per == "episode":
                out[name] = self._episode_field(name)[i].copy()
                continue
            if self._cacheable(name):
                data = self._cached_frames(i, name)
                out[f"hist/{name}"], out[f"future/{name}"] = data[hist_idx], data[fut_idx]
            else:
                wanted, inverse = np.unique(np.concatenate([hist_idx, fut_idx]), return_inverse=True)
                rows = self._read_rows(name, ep["start"] + wanted)[inverse]
                out[f"hist/{name}"], out[f"future/{name}"] = rows[: len(hist_idx)], rows[len(hist_idx) :]
        out["hist_mask"] = hist_raw == hist_idx
        out["future_mask"] = fut_raw == fut_idx
        return out

    def verify(self) -> dict[str, int]:
        """Read every chunk of every field and compare per-episode sha256 with info.json.

        Raises DatasetError naming the first bad field (missing/truncated/corrupted chunk
        or checksum mismatch). Returns counts of fields, episodes and bytes checked.
        """
        nbytes = 0
        for name, spec in self._fields.items():
            if spec.per == "episode":
                data = self._read_rows(name, slice(None))
                chunks = ((ep, data[ep["index"]]) for ep in self.episodes)
            else:
                chunks = (
                    (ep, self._read_rows(name, slice(ep["start"], ep["start"] + ep["length"]))) for ep in self.episodes
                )
            for ep, block in chunks:
                expected = ep.get("sha256", {}).get(name)
                if expected is not None and sha256_hex(block) != expected:
                    raise DatasetError(
                        f"{self._zpath(name)}: episode {ep['index']} data does not match its sha256 "
                        f"in info.json (expected {expected[:12]}..., found {sha256_hex(block)[:12]}...)"
                    )
                nbytes += block.nbytes
        return {"fields": len(self._fields), "episodes": self.num_episodes, "bytes": nbytes}
