"""The dataset writer: streams episodes into a temporary directory and commits it atomically on close."""

from __future__ import annotations

import itertools
import math
import os
import secrets
import shutil
import weakref
from collections.abc import Iterable, Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import zarr
from zarr.codecs import ZstdCodec

from dexfuture.data.errors import DatasetError
from dexfuture.data.io.validation import (
    DATA_DIR,
    EPISODE_GROUP,
    INFO_FILE,
    STATS_FILE,
    check_destination,
    coerce_array,
    sha256_hex,
    validate_meta,
    write_json_atomic,
)
from dexfuture.data.schema import (
    DERIVED_FRAME_FIELDS,
    FORMAT_NAME,
    SCHEMA_VERSION,
    FieldSpec,
    resolve_shape,
    schema_fields,
)

IMAGE_CHUNK_FRAMES = 64
EPISODE_CHUNK = 256
_CHUNK_TARGET_BYTES = 512 * 1024


def _default_chunk_frames(spec: FieldSpec, shape: tuple[int, ...]) -> int:
    """Frames per chunk: 64 for images, else ~512 KiB per chunk clamped to [256, 8192]."""
    if spec.kind == "image":
        return IMAGE_CHUNK_FRAMES
    frame_bytes = max(1, math.prod(shape) * np.dtype(spec.dtype).itemsize)
    frames = 2 ** int(math.log2(max(1, _CHUNK_TARGET_BYTES // frame_bytes)))
    return int(min(max(frames, 256), 8192))


class _RunningStats:
    """Streaming mean/std/min/max over axis 0 (Chan et al. pairwise update, float64)."""

    def __init__(self) -> None:
        self.n = 0
        self.mean: np.ndarray | None = None
        self.m2: np.ndarray | None = None
        self.min: np.ndarray | None = None
        self.max: np.ndarray | None = None

    def update(self, x: np.ndarray) -> None:
        x = x.astype(np.float64)
        nb = x.shape[0]
        if nb == 0:
            return
        mb = x.mean(axis=0)
        m2b = ((x - mb) ** 2).sum(axis=0)
        if self.n == 0:
            self.mean, self.m2, self.min, self.max = mb, m2b, x.min(axis=0), x.max(axis=0)
        else:
            tot = self.n + nb
            delta = mb - self.mean
            self.mean = self.mean + delta * (nb / tot)
            self.m2 = self.m2 + m2b + delta**2 * (self.n * nb / tot)
            self.min = np.minimum(self.min, x.min(axis=0))
            self.max = np.maximum(self.max, x.max(axis=0))
        self.n += nb

    def to_json(self, per: str) -> dict:
        if self.n == 0:
            return {"mean": None, "std": None, "min": None, "max": None, "count": 0, "per": per}
        std = np.sqrt(self.m2 / self.n)
        return {
            "mean": self.mean.tolist(),
            "std": std.tolist(),
            "min": self.min.tolist(),
            "max": self.max.tolist(),
            "count": self.n,
            "per": per,
        }


class DatasetWriter:
    """Stream episodes into a new dataset directory, committed atomically on close.

    Data goes to ``<out>.tmp-<random>`` next to ``out_dir``; :meth:`close` writes
    ``stats.json`` and ``info.json`` and renames the temp dir onto ``out_dir``. Only one
    episode is held in memory at a time. Used as a context manager, an exception inside
    the ``with`` removes the temp dir and leaves ``out_dir`` untouched.

    ``task_index``, ``frame_index`` and ``timestamp`` may be omitted from ``frames``;
    they are then derived from ``meta["task"]``, ``arange(T)`` and ``arange(T) / fps``.
    ``chunk_frames`` overrides frames per chunk (one int for all frame fields, or per
    field). ``extra_fields`` declares fields beyond schema v1 (never required).
    """

    def __init__(
        self,
        out_dir: str | os.PathLike,
        *,
        fps: float = 60,
        hand: str = "mano",
        entity_slots: int,
        num_anchors: int,
        image_size: tuple[int, int] | None = None,
        task_names: Sequence[str],
        overwrite: bool = False,
        extra_fields: Iterable[FieldSpec] = (),
        chunk_frames: int | Mapping[str, int] | None = None,
        check_finite: bool = True,
    ) -> None:
        self.out_dir = Path(out_dir).absolute()
        where = str(self.out_dir)
        if not (isinstance(fps, int | float) and not isinstance(fps, bool) and fps > 0):
            raise DatasetError(f"{where}: fps must be a positive number, got {fps!r}")
        for key, val in (("entity_slots", entity_slots), ("num_anchors", num_anchors)):
            if not isinstance(val, int) or isinstance(val, bool) or val < 1:
                raise DatasetError(f"{where}: {key} must be a positive int, got {val!r}")
        if image_size is not None:
            image_size = tuple(image_size)
            if len(image_size) != 2 or not all(isinstance(s, int) and s > 0 for s in image_size):
                raise DatasetError(f"{where}: image_size must be (H, W) positive ints, not {image_size}")
        if not isinstance(hand, str) or not hand:
            raise DatasetError(f"{where}: hand must be a non-empty string, got {hand!r}")
        task_names = list(task_names)
        if not task_names or not all(isinstance(t, str) and t for t in task_names):
            raise DatasetError(f"{where}: task_names must be a non-empty list of non-empty strings")
        if len(set(task_names)) != len(task_names):
            raise DatasetError(f"{where}: task_names contains duplicates: {task_names}")
        check_destination(self.out_dir, overwrite)

        self.fps = fps
        self.hand = hand
        self.entity_slots = entity_slots
        self.num_anchors = num_anchors
        self.image_size = image_size
        self.task_names = task_names
        self.overwrite = overwrite
        self.check_finite = check_finite
        self._dims = {
            "E": entity_slots,
            "A": num_anchors,
            "H": image_size[0] if image_size else None,
            "W": image_size[1] if image_size else None,
        }
        try:
            self._specs = schema_fields(has_images=image_size is not None, extra=extra_fields)
            self._shapes = {n: resolve_shape(s, self._dims) for n, s in self._specs.items()}
        except ValueError as e:
            raise DatasetError(f"{where}: {e}") from e
        self._episodes: list[dict] = []
        self._num_frames = 0
        self._stats = {n: _RunningStats() for n, s in self._specs.items() if s.is_float}
        self._state = "open"  # -> "committed" | "aborted"; "broken" after a failed write

        self.tmp_dir = self.out_dir.parent / f"{self.out_dir.name}.tmp-{secrets.token_hex(4)}"
        self.out_dir.parent.mkdir(parents=True, exist_ok=True)
        self.tmp_dir.mkdir()
        # Uncommitted data is garbage: remove it if the writer is dropped without close().
        self._cleanup = weakref.finalize(self, shutil.rmtree, str(self.tmp_dir), True)
        try:
            self._arrays = self._create_arrays(chunk_frames)
        except BaseException:
            shutil.rmtree(self.tmp_dir, ignore_errors=True)
            raise

    # -- setup

    def _create_arrays(self, chunk_frames: int | Mapping[str, int] | None) -> dict[str, zarr.Array]:
        root = zarr.open_group(self.tmp_dir / DATA_DIR, mode="w")
        episode_group = root.create_group(EPISODE_GROUP)
        arrays = {}
        for name, spec in self._specs.items():
            shape = self._shapes[name]
            if spec.per == "episode":
                group, first = episode_group, EPISODE_CHUNK
            else:
                group, first = root, _default_chunk_frames(spec, shape)
                if isinstance(chunk_frames, int):
                    first = chunk_frames
                elif chunk_frames is not None and name in chunk_frames:
                    first = int(chunk_frames[name])
            arrays[name] = group.create_array(
                name,
                shape=(0, *shape),
                dtype=spec.dtype,
                chunks=(first, *(max(1, d) for d in shape)),
                compressors=[ZstdCodec(level=3, checksum=True)],
                fill_value=0,
                config={"write_empty_chunks": True},
            )
        return arrays

    # -- context manager

    def __enter__(self) -> DatasetWriter:
        return self

    def __exit__(self, exc_type, exc, tb) -> bool:
        if exc_type is not None:
            self.abort()
        else:
            self.close()
        return False

    @property
    def num_episodes(self) -> int:
        return len(self._episodes)

    @property
    def num_frames(self) -> int:
        return self._num_frames

    # -- validation

    def _where(self) -> str:
        return f"{self.out_dir}: episode {len(self._episodes)}"

    def _coerce(self, label: str, value: Any, spec: FieldSpec, shape: tuple[int, ...]) -> np.ndarray:
        return coerce_array(f"{self._where()}: {label}", value, spec, shape, check_finite=self.check_finite)

    def _validate_meta(self, meta: Mapping) -> dict:
        where = f"{self._where()}: meta"
        return validate_meta(where, meta, task_names=self.task_names, entity_slots=self.entity_slots)

    def _validate_frames(self, frames: Mapping[str, Any], task_id: int) -> dict[str, np.ndarray]:
        where = self._where()
        if not isinstance(frames, Mapping):
            raise DatasetError(f"{where}: frames must be a dict of arrays")
        specs = {n: s for n, s in self._specs.items() if s.per == "frame"}
        unknown = sorted(set(frames) - set(specs))
        if unknown:
            hint = " (image_size is None)" if "rgb" in unknown and self.image_size is None else ""
            raise DatasetError(f"{where}: unknown frame field(s) {unknown}{hint}")
        derivable = set(DERIVED_FRAME_FIELDS)
        missing = [n for n, s in specs.items() if s.required and n not in frames and n not in derivable]
        if missing:
            raise DatasetError(f"{where}: missing frame field(s) {missing}")
        ref = next(n for n in specs if n in frames)
        ref_arr = np.asarray(frames[ref])
        if ref_arr.ndim == 0 or ref_arr.shape[0] < 1:
            raise DatasetError(f"{where}: frames[{ref!r}] has shape {ref_arr.shape}, expected (T>=1, ...)")
        T = int(ref_arr.shape[0])
        derived = {
            "task_index": np.full(T, task_id, dtype=np.int32),
            "frame_index": np.arange(T, dtype=np.int32),
            "timestamp": (np.arange(T) / self.fps).astype(np.float32),
        }
        out = {}
        for name, spec in specs.items():
            if name in frames:
                out[name] = self._coerce(f"frames[{name!r}]", frames[name], spec, (T, *self._shapes[name]))
                if name in ("task_index", "frame_index") and not np.array_equal(out[name], derived[name]):
                    raise DatasetError(f"{where}: frames[{name!r}] differs from the value derived from meta")
            elif name in derived:
                out[name] = derived[name]
        return out

    def _validate_episode_fields(self, fields: Mapping[str, Any]) -> dict[str, np.ndarray]:
        where = self._where()
        if not isinstance(fields, Mapping):
            raise DatasetError(f"{where}: episode_fields must be a dict of arrays")
        specs = {n: s for n, s in self._specs.items() if s.per == "episode"}
        unknown = sorted(set(fields) - set(specs))
        if unknown:
            raise DatasetError(f"{where}: unknown episode field(s) {unknown}")
        missing = [n for n, s in specs.items() if s.required and n not in fields]
        if missing:
            raise DatasetError(f"{where}: missing episode field(s) {missing}")
        out = {}
        for name, spec in specs.items():
            if name in fields:
                out[name] = self._coerce(f"episode_fields[{name!r}]", fields[name], spec, self._shapes[name])
            else:  # optional extra field left out: store zeros so arrays stay aligned
                out[name] = np.zeros(self._shapes[name], dtype=spec.dtype)
        return out

    # -- writing

    def _check_usable(self) -> None:
        if self._state == "broken":
            raise DatasetError(f"{self.out_dir}: an earlier write failed; the writer cannot continue")
        if self._state != "open":
            raise DatasetError(f"{self.out_dir}: writer is already {self._state}")

    def add_episode(
        self,
        frames: Mapping[str, np.ndarray],
        episode_fields: Mapping[str, np.ndarray],
        meta: Mapping[str, Any],
    ) -> int:
        """Validate one episode and append it; returns its episode index.

        ``frames[name]`` has shape (T, *field shape); ``episode_fields[name]`` has the
        field shape; ``meta`` needs task/split/seed/entities and may hold any other
        JSON-serializable keys. Nothing is written unless every field validates.
        """
        self._check_usable()
        meta = self._validate_meta(meta)
        frame_data = self._validate_frames(frames, self.task_names.index(meta["task"]))
        episode_data = self._validate_episode_fields(episode_fields)
        T = len(frame_data["frame_index"])
        try:
            sha = {}
            for name, data in itertools.chain(frame_data.items(), episode_data.items()):
                per_episode = name in episode_data
                self._arrays[name].append(data[None] if per_episode else data, axis=0)
                sha[name] = sha256_hex(data)
                if name in self._stats:
                    self._stats[name].update(data[None] if per_episode else data)
        except BaseException:
            self._state = "broken"
            raise
        index = len(self._episodes)
        self._episodes.append({"index": index, "start": self._num_frames, "length": T, **meta, "sha256": sha})
        self._num_frames += T
        return index

    def _info(self) -> dict:
        from dexfuture import __version__

        return {
            "schema_version": SCHEMA_VERSION,
            "format": FORMAT_NAME,
            "fps": self.fps,
            "hand": self.hand,
            "num_episodes": len(self._episodes),
            "num_frames": self._num_frames,
            "image_size": list(self.image_size) if self.image_size else None,
            "entity_slots": self.entity_slots,
            "num_anchors": self.num_anchors,
            "task_names": self.task_names,
            "checksum": "sha256",
            "writer": f"dexfuture {__version__}",
            "fields": {n: s.to_json(self._dims) for n, s in self._specs.items()},
            "episodes": self._episodes,
        }

    def close(self) -> Path:
        """Write stats.json and info.json, then atomically move the dataset to ``out_dir``."""
        if self._state == "committed":
            return self.out_dir
        if self._state == "broken":
            self.abort()
            raise DatasetError(f"{self.out_dir}: an earlier write failed; temporary data removed")
        self._check_usable()
        try:
            stats = {n: acc.to_json(self._specs[n].per) for n, acc in self._stats.items()}
            write_json_atomic(self.tmp_dir / STATS_FILE, stats)
            write_json_atomic(self.tmp_dir / INFO_FILE, self._info())
            self._commit()
        except BaseException:
            self.abort()
            raise
        self._cleanup.detach()
        self._state = "committed"
        return self.out_dir

    def _commit(self) -> None:
        out = self.out_dir
        if not (out.exists() or out.is_symlink()):
            os.rename(self.tmp_dir, out)
            return
        check_destination(out, self.overwrite)
        old = out.parent / f"{out.name}.old-{secrets.token_hex(4)}"
        os.rename(out, old)
        try:
            os.rename(self.tmp_dir, out)
        except BaseException:
            os.rename(old, out)
            raise
        shutil.rmtree(old, ignore_errors=True)

    def abort(self) -> None:
        """Discard everything written so far (the destination is left as it was)."""
        if self._state == "committed":
            return
        self._cleanup()
        self._state = "aborted"
