"""Reader, writer and windowed sampler for the dexfuture dataset format (schema v1).

Layout of a dataset directory (see :mod:`dexfuture.data.schema` for the fields)::

    <ds>/info.json         metadata, declared fields, episode table (+ per-episode sha256)
    <ds>/stats.json        per float field: mean/std/min/max (per-frame shape) and count
    <ds>/data.zarr/<f>     per-frame field f, shape (num_frames, *shape), episodes concatenated
    <ds>/data.zarr/episode/<f>  per-episode field f, shape (num_episodes, *shape)

Every array is chunked along its first axis only and compressed with zstd with the
frame checksum enabled, so a corrupted chunk fails loudly on decode. Chunks are always
written (also all-zero ones), so a missing chunk file is detected instead of silently
read back as zeros. ``info.json`` additionally stores the sha256 of every episode's
slice of every field, which :meth:`DemoDataset.verify` checks.
"""

from __future__ import annotations

import contextlib
import hashlib
import itertools
import json
import math
import os
import secrets
import shutil
import tempfile
import weakref
from collections import OrderedDict
from collections.abc import Iterable, Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import torch
import zarr
from zarr.codecs import ZstdCodec

from .errors import DatasetError
from .schema import (
    DERIVED_FRAME_FIELDS,
    FORMAT_NAME,
    SCHEMA_VERSION,
    SPLITS,
    FieldSpec,
    resolve_shape,
    schema_fields,
)

__all__ = [
    "DEFAULT_HORIZONS",
    "DatasetError",
    "DatasetWriter",
    "DemoDataset",
    "WindowDataset",
    "write_json_atomic",
]

INFO_FILE = "info.json"
STATS_FILE = "stats.json"
DATA_DIR = "data.zarr"
EPISODE_GROUP = "episode"
DEFAULT_HORIZONS: tuple[int, ...] = tuple(range(0, 17, 2))
IMAGE_CHUNK_FRAMES = 64
EPISODE_CHUNK = 256
_CHUNK_TARGET_BYTES = 512 * 1024
_CACHE_MAX_FRAME_BYTES = 64 * 1024
_RESERVED_META = ("index", "start", "length", "sha256")
_REQUIRED_META = ("task", "split", "seed", "entities")


# ----------------------------------------------------------------------------- helpers


def _format_json(obj: Any, level: int = 0) -> str:
    """Indented JSON in which lists without objects (arrays, shapes) stay on one line."""
    pad = " " * (level + 1)
    if isinstance(obj, dict) and obj:
        items = [f"{pad}{json.dumps(k)}: {_format_json(v, level + 1)}" for k, v in obj.items()]
    elif isinstance(obj, list) and any(isinstance(v, dict) and v for v in obj):
        items = [pad + _format_json(v, level + 1) for v in obj]
    else:
        return json.dumps(obj, allow_nan=False)
    brackets = "{}" if isinstance(obj, dict) else "[]"
    return brackets[0] + "\n" + ",\n".join(items) + "\n" + " " * level + brackets[1]


def write_json_atomic(path: str | os.PathLike, obj: Any) -> None:
    """Write ``obj`` as JSON so that readers see either the old or the new file, never half.

    The temp file lives in the same directory (same filesystem) and is fsynced before
    ``os.replace``. NaN/inf are rejected (they are not JSON); numpy scalars/arrays are
    converted to plain numbers/lists.
    """
    path = Path(path)
    text = _format_json(json.loads(json.dumps(obj, allow_nan=False, default=_json_default)))
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    try:
        os.chmod(tmp, 0o644)  # mkstemp creates 0600; datasets are shared
        with os.fdopen(fd, "w") as f:
            f.write(text)
            f.write("\n")
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        with contextlib.suppress(FileNotFoundError):
            os.unlink(tmp)
        raise


def _one_line(exc: BaseException) -> str:
    text = " ".join(str(exc).split())
    return f"{type(exc).__name__}: {text}" if text else type(exc).__name__


def _sha256(a: np.ndarray) -> str:
    """sha256 of the little-endian C-order bytes of ``a`` (shape is not hashed)."""
    a = np.ascontiguousarray(a, dtype=a.dtype.newbyteorder("<"))
    return hashlib.sha256(a.reshape(-1).view(np.uint8)).hexdigest()


def _json_default(o: Any) -> Any:
    if isinstance(o, np.generic):
        return o.item()
    if isinstance(o, np.ndarray):
        return o.tolist()
    raise TypeError(f"{type(o).__name__} is not JSON-serializable")


def _read_json(path: Path) -> Any:
    try:
        text = path.read_text()
    except FileNotFoundError:
        raise DatasetError(f"{path}: file not found") from None
    except OSError as e:
        raise DatasetError(f"{path}: cannot read ({_one_line(e)})") from e
    try:
        return json.loads(text)
    except json.JSONDecodeError as e:
        raise DatasetError(f"{path}: invalid JSON ({e.msg} at line {e.lineno} column {e.colno})") from e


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


def _is_dataset_dir(path: Path) -> bool:
    try:
        return json.loads((path / INFO_FILE).read_text()).get("format") == FORMAT_NAME
    except (OSError, ValueError, AttributeError):
        return False


def _check_destination(out: Path, overwrite: bool) -> None:
    """Refuse to clobber anything but an (empty dir or) dexfuture dataset, and that only on request."""
    if not (out.exists() or out.is_symlink()):
        return
    if not out.is_dir() or out.is_symlink():
        raise DatasetError(f"{out}: exists and is not a directory; refusing to replace it")
    if not any(out.iterdir()):
        return
    if not overwrite:
        raise DatasetError(f"{out}: a dataset already exists here (pass overwrite=True to replace it)")
    if not _is_dataset_dir(out):
        raise DatasetError(
            f"{out}: exists but is not a {FORMAT_NAME} (no {INFO_FILE} with that format); "
            "refusing to replace it even with overwrite=True"
        )


# ----------------------------------------------------------------------------- writer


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
        _check_destination(self.out_dir, overwrite)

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
        """Check shape exactly; cast dtype only within its kind and without changing values."""
        where = f"{self._where()}: {label}"
        try:
            a = np.asarray(value)
        except (TypeError, ValueError) as e:
            raise DatasetError(f"{where}: not convertible to an array ({_one_line(e)})") from e
        if a.shape != shape:
            raise DatasetError(f"{where}: shape {tuple(a.shape)} but expected {shape}")
        target = np.dtype(spec.dtype)
        if a.dtype != target:
            castable = (a.dtype == np.bool_) == (target == np.bool_) and np.can_cast(a.dtype, target, "same_kind")
            if not castable:
                raise DatasetError(f"{where}: dtype {a.dtype} but expected {target}")
            with np.errstate(over="ignore", invalid="ignore"):
                b = a.astype(target)
            if np.issubdtype(target, np.integer) and not np.array_equal(b, a):
                raise DatasetError(f"{where}: values do not fit dtype {target}")
            a = b
        if self.check_finite and spec.is_float and not np.isfinite(a).all():
            raise DatasetError(f"{where}: contains NaN or inf (or overflowed {target})")
        return np.ascontiguousarray(a)

    def _validate_meta(self, meta: Mapping) -> dict:
        where = f"{self._where()}: meta"
        if not isinstance(meta, Mapping):
            raise DatasetError(f"{where}: must be a dict, got {type(meta).__name__}")
        for key in _REQUIRED_META:
            if key not in meta:
                raise DatasetError(f"{where}: missing key {key!r} (required: {list(_REQUIRED_META)})")
        for key in _RESERVED_META:
            if key in meta:
                raise DatasetError(f"{where}: key {key!r} is reserved (set by the writer)")
        if meta["task"] not in self.task_names:
            raise DatasetError(f"{where}: task {meta['task']!r} is not in task_names {self.task_names}")
        if meta["split"] not in SPLITS:
            raise DatasetError(f"{where}: split {meta['split']!r} is not one of {list(SPLITS)}")
        seed = meta["seed"]
        if isinstance(seed, bool) or not isinstance(seed, int | np.integer):
            raise DatasetError(f"{where}: seed must be an int, got {type(seed).__name__}")
        ents = meta["entities"]
        if not isinstance(ents, list | tuple) or not all(isinstance(e, Mapping) for e in ents):
            raise DatasetError(f"{where}: entities must be a list of dicts")
        if len(ents) > self.entity_slots:
            raise DatasetError(f"{where}: {len(ents)} entities but only {self.entity_slots} entity_slots")
        try:
            return json.loads(json.dumps(dict(meta), default=_json_default, allow_nan=False))
        except (TypeError, ValueError) as e:
            raise DatasetError(f"{where}: not JSON-serializable ({_one_line(e)})") from e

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
                sha[name] = _sha256(data)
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
        _check_destination(out, self.overwrite)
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


# ----------------------------------------------------------------------------- reader


def _require(info: Mapping, key: str, types: tuple[type, ...], where: Path) -> Any:
    """info[key], which must be one of ``types`` (bool never counts as a number)."""
    if key not in info:
        raise DatasetError(f"{where}: missing key {key!r}")
    val = info[key]
    if not isinstance(val, types) or (isinstance(val, bool) and bool not in types):
        names = "/".join(t.__name__ for t in types)
        raise DatasetError(f"{where}: key {key!r} must be {names}, found {type(val).__name__}")
    return val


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
        self._info = _read_json(self.path / INFO_FILE)
        self._fields = self._validate_info(self.path / INFO_FILE, self._info)
        self._stats = self._load_stats(self.path / STATS_FILE)
        self._open_arrays()

    # -- validation on open

    def _validate_info(self, where: Path, info: Any) -> dict[str, FieldSpec]:
        if not isinstance(info, dict):
            raise DatasetError(f"{where}: top level must be a JSON object, found {type(info).__name__}")
        fmt = info.get("format")
        if fmt != FORMAT_NAME:
            raise DatasetError(f"{where}: format {fmt!r} is not supported (expected {FORMAT_NAME!r})")
        version = info.get("schema_version")
        if version != SCHEMA_VERSION or isinstance(version, bool):
            raise DatasetError(f"{where}: schema_version {version} is not supported (expected {SCHEMA_VERSION})")
        _require(info, "fps", (int, float), where)
        _require(info, "hand", (str,), where)
        num_episodes = _require(info, "num_episodes", (int,), where)
        num_frames = _require(info, "num_frames", (int,), where)
        entity_slots = _require(info, "entity_slots", (int,), where)
        num_anchors = _require(info, "num_anchors", (int,), where)
        task_names = _require(info, "task_names", (list,), where)
        raw_fields = _require(info, "fields", (dict,), where)
        episodes = _require(info, "episodes", (list,), where)
        if "image_size" not in info:
            raise DatasetError(f"{where}: missing key 'image_size'")
        image_size = info["image_size"]
        if image_size is not None and not (
            isinstance(image_size, list)
            and len(image_size) == 2
            and all(isinstance(s, int) and s > 0 for s in image_size)
        ):
            raise DatasetError(f"{where}: image_size must be [H, W] or null, found {image_size!r}")
        dims = {
            "E": entity_slots,
            "A": num_anchors,
            "H": image_size[0] if image_size else None,
            "W": image_size[1] if image_size else None,
        }
        fields = {}
        for name, entry in raw_fields.items():
            try:
                fields[name] = FieldSpec.from_json(name, entry)
            except (KeyError, TypeError, ValueError) as e:
                raise DatasetError(f"{where}: fields.{name}: malformed entry ({_one_line(e)})") from e
        if "rgb" in fields and image_size is None:
            raise DatasetError(f"{where}: fields.rgb is declared but image_size is null")
        for name, spec in schema_fields(has_images=image_size is not None).items():
            if name not in fields:
                if spec.required:
                    raise DatasetError(f"{where}: required field {name!r} is not declared in 'fields'")
                continue
            got, want = fields[name], resolve_shape(spec, dims)
            if got.shape != want or got.dtype != spec.dtype or got.per != spec.per:
                raise DatasetError(
                    f"{where}: fields.{name} is {got.per} {got.dtype}{list(got.shape)} "
                    f"but schema v{SCHEMA_VERSION} expects {spec.per} {spec.dtype}{list(want)}"
                )
        if len(episodes) != num_episodes:
            raise DatasetError(f"{where}: episodes has {len(episodes)} entries but num_episodes is {num_episodes}")
        offset = 0
        for i, ep in enumerate(episodes):
            w = f"{where}: episodes[{i}]"
            if not isinstance(ep, dict):
                raise DatasetError(f"{w} must be an object")
            for key in ("index", "start", "length"):
                if not isinstance(ep.get(key), int) or isinstance(ep.get(key), bool):
                    raise DatasetError(f"{w}.{key} must be an int, found {ep.get(key)!r}")
            if ep["index"] != i:
                raise DatasetError(f"{w}.index is {ep['index']} (expected {i})")
            if ep["start"] != offset:
                raise DatasetError(
                    f"{w}.start is {ep['start']} but previous episodes end at frame {offset} "
                    "(offsets must be contiguous)"
                )
            if ep["length"] < 1:
                raise DatasetError(f"{w}.length is {ep['length']} (expected >= 1)")
            if ep.get("task") not in task_names:
                raise DatasetError(f"{w}.task {ep.get('task')!r} is not in task_names")
            if not isinstance(ep.get("split"), str):
                raise DatasetError(f"{w}.split must be a string, found {ep.get('split')!r}")
            offset += ep["length"]
        if offset != num_frames:
            raise DatasetError(f"{where}: episodes cover {offset} frames but num_frames is {num_frames}")
        return fields

    def _load_stats(self, where: Path) -> dict[str, dict]:
        raw = _read_json(where)
        if not isinstance(raw, dict):
            raise DatasetError(f"{where}: top level must be a JSON object")
        stats = {}
        for name, spec in self._fields.items():
            if not spec.is_float:
                continue
            entry = raw.get(name)
            if not isinstance(entry, dict) or not {"mean", "std", "min", "max", "count"} <= set(entry):
                raise DatasetError(f"{where}: missing or incomplete stats for field {name!r}")
            out = {"count": int(entry["count"])}
            for key in ("mean", "std", "min", "max"):
                if entry[key] is None:
                    out[key] = None
                    continue
                arr = np.asarray(entry[key], dtype=np.float32)
                if arr.shape != spec.shape:
                    raise DatasetError(
                        f"{where}: {name}.{key} has shape {arr.shape} but the field shape is {spec.shape}"
                    )
                out[key] = arr
            stats[name] = out
        return stats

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
            raise DatasetError(f"{zdir}: cannot open zarr group ({_one_line(e)})") from e
        self._arrays: dict[str, zarr.Array] = {}
        for name, spec in self._fields.items():
            where = self._zpath(name)
            try:
                arr = root[f"{EPISODE_GROUP}/{name}" if spec.per == "episode" else name]
            except KeyError:
                raise DatasetError(f"{where}: field listed in info.json is missing from data.zarr") from None
            except Exception as e:
                raise DatasetError(f"{where}: cannot open zarr array ({_one_line(e)})") from e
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
                f"{self._zpath(name)}: cannot read rows {span} ({_one_line(e)}); a chunk file is truncated or corrupted"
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
                if expected is not None and _sha256(block) != expected:
                    raise DatasetError(
                        f"{self._zpath(name)}: episode {ep['index']} data does not match its sha256 "
                        f"in info.json (expected {expected[:12]}..., found {_sha256(block)[:12]}...)"
                    )
                nbytes += block.nbytes
        return {"fields": len(self._fields), "episodes": self.num_episodes, "bytes": nbytes}


# ----------------------------------------------------------------------------- torch adapter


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
