"""Checks and helpers that the dataset reader and writer share: file names, JSON I/O, checksums, and
validation of info.json, stats.json, episode meta and field arrays against schema v1.

Every failure is a one-line :class:`~dexfuture.data.errors.DatasetError` that starts with the
offending file or field.
"""

from __future__ import annotations

import hashlib
import json
import os
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from dexfuture.atomic import write_text_atomic
from dexfuture.data.errors import DatasetError
from dexfuture.data.schema import FORMAT_NAME, SCHEMA_VERSION, SPLITS, FieldSpec, resolve_shape, schema_fields

INFO_FILE = "info.json"
STATS_FILE = "stats.json"
DATA_DIR = "data.zarr"
EPISODE_GROUP = "episode"
RESERVED_META = ("index", "start", "length", "sha256")  # episode-table keys the writer sets
REQUIRED_META = ("task", "split", "seed", "entities")


def _layout_json(obj: Any, level: int = 0) -> str:
    """Indented JSON in which lists without objects (arrays, shapes) stay on one line."""
    pad = " " * (level + 1)
    if isinstance(obj, dict) and obj:
        items = [f"{pad}{json.dumps(k)}: {_layout_json(v, level + 1)}" for k, v in obj.items()]
    elif isinstance(obj, list) and any(isinstance(v, dict) and v for v in obj):
        items = [pad + _layout_json(v, level + 1) for v in obj]
    else:
        return json.dumps(obj, allow_nan=False)
    brackets = "{}" if isinstance(obj, dict) else "[]"
    return brackets[0] + "\n" + ",\n".join(items) + "\n" + " " * level + brackets[1]


def format_json(obj: Any) -> str:
    """``obj`` as the dataset's JSON text (with a final newline). NaN/inf are rejected (they are not
    JSON); numpy scalars/arrays are converted to plain numbers/lists."""
    return _layout_json(json.loads(json.dumps(obj, allow_nan=False, default=json_default))) + "\n"


def write_json_atomic(path: str | os.PathLike, obj: Any) -> None:
    """Write ``obj`` as JSON so that readers see either the old or the new file, never half."""
    write_text_atomic(path, format_json(obj))


def one_line(exc: BaseException) -> str:
    text = " ".join(str(exc).split())
    return f"{type(exc).__name__}: {text}" if text else type(exc).__name__


def sha256_hex(a: np.ndarray) -> str:
    """sha256 of the little-endian C-order bytes of ``a`` (shape is not hashed)."""
    a = np.ascontiguousarray(a, dtype=a.dtype.newbyteorder("<"))
    return hashlib.sha256(a.reshape(-1).view(np.uint8)).hexdigest()


def json_default(o: Any) -> Any:
    if isinstance(o, np.generic):
        return o.item()
    if isinstance(o, np.ndarray):
        return o.tolist()
    raise TypeError(f"{type(o).__name__} is not JSON-serializable")


def read_json(path: Path) -> Any:
    try:
        text = path.read_text()
    except FileNotFoundError:
        raise DatasetError(f"{path}: file not found") from None
    except OSError as e:
        raise DatasetError(f"{path}: cannot read ({one_line(e)})") from e
    try:
        return json.loads(text)
    except json.JSONDecodeError as e:
        raise DatasetError(f"{path}: invalid JSON ({e.msg} at line {e.lineno} column {e.colno})") from e


def is_dataset_dir(path: Path) -> bool:
    try:
        return json.loads((path / INFO_FILE).read_text()).get("format") == FORMAT_NAME
    except (OSError, ValueError, AttributeError):
        return False


def check_destination(out: Path, overwrite: bool) -> None:
    """Refuse to clobber anything but an (empty dir or) dexfuture dataset, and that only on request."""
    if not (out.exists() or out.is_symlink()):
        return
    if not out.is_dir() or out.is_symlink():
        raise DatasetError(f"{out}: exists and is not a directory; refusing to replace it")
    if not any(out.iterdir()):
        return
    if not overwrite:
        raise DatasetError(f"{out}: a dataset already exists here (pass overwrite=True to replace it)")
    if not is_dataset_dir(out):
        raise DatasetError(
            f"{out}: exists but is not a {FORMAT_NAME} (no {INFO_FILE} with that format); "
            "refusing to replace it even with overwrite=True"
        )


def require_key(info: Mapping, key: str, types: tuple[type, ...], where: Path) -> Any:
    """info[key], which must be one of ``types`` (bool never counts as a number)."""
    if key not in info:
        raise DatasetError(f"{where}: missing key {key!r}")
    val = info[key]
    if not isinstance(val, types) or (isinstance(val, bool) and bool not in types):
        names = "/".join(t.__name__ for t in types)
        raise DatasetError(f"{where}: key {key!r} must be {names}, found {type(val).__name__}")
    return val


def validate_info(where: Path, info: Any) -> dict[str, FieldSpec]:
    """Check a parsed info.json against schema v1; returns its declared fields, shapes resolved."""
    if not isinstance(info, dict):
        raise DatasetError(f"{where}: top level must be a JSON object, found {type(info).__name__}")
    fmt = info.get("format")
    if fmt != FORMAT_NAME:
        raise DatasetError(f"{where}: format {fmt!r} is not supported (expected {FORMAT_NAME!r})")
    version = info.get("schema_version")
    if version != SCHEMA_VERSION or isinstance(version, bool):
        raise DatasetError(f"{where}: schema_version {version} is not supported (expected {SCHEMA_VERSION})")
    require_key(info, "fps", (int, float), where)
    require_key(info, "hand", (str,), where)
    num_episodes = require_key(info, "num_episodes", (int,), where)
    num_frames = require_key(info, "num_frames", (int,), where)
    entity_slots = require_key(info, "entity_slots", (int,), where)
    num_anchors = require_key(info, "num_anchors", (int,), where)
    task_names = require_key(info, "task_names", (list,), where)
    raw_fields = require_key(info, "fields", (dict,), where)
    episodes = require_key(info, "episodes", (list,), where)
    if "image_size" not in info:
        raise DatasetError(f"{where}: missing key 'image_size'")
    image_size = info["image_size"]
    if image_size is not None and not (
        isinstance(image_size, list) and len(image_size) == 2 and all(isinstance(s, int) and s > 0 for s in image_size)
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
            raise DatasetError(f"{where}: fields.{name}: malformed entry ({one_line(e)})") from e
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
                f"{w}.start is {ep['start']} but previous episodes end at frame {offset} (offsets must be contiguous)"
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


def load_stats(where: Path, fields: Mapping[str, FieldSpec]) -> dict[str, dict]:
    """Read stats.json: for every float field, float32 mean/std/min/max of the field shape and a count."""
    raw = read_json(where)
    if not isinstance(raw, dict):
        raise DatasetError(f"{where}: top level must be a JSON object")
    stats = {}
    for name, spec in fields.items():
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
                raise DatasetError(f"{where}: {name}.{key} has shape {arr.shape} but the field shape is {spec.shape}")
            out[key] = arr
        stats[name] = out
    return stats


def coerce_array(
    where: str, value: Any, spec: FieldSpec, shape: tuple[int, ...], *, check_finite: bool = True
) -> np.ndarray:
    """``value`` as a C-contiguous array of the field's dtype. The shape must match exactly; the dtype is
    cast only within its kind and without changing values. ``where`` starts every error message."""
    try:
        a = np.asarray(value)
    except (TypeError, ValueError) as e:
        raise DatasetError(f"{where}: not convertible to an array ({one_line(e)})") from e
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
    if check_finite and spec.is_float and not np.isfinite(a).all():
        raise DatasetError(f"{where}: contains NaN or inf (or overflowed {target})")
    return np.ascontiguousarray(a)


def validate_meta(where: str, meta: Mapping, *, task_names: Sequence[str], entity_slots: int) -> dict:
    """An episode's meta as plain JSON data, after checking its required and reserved keys."""
    if not isinstance(meta, Mapping):
        raise DatasetError(f"{where}: must be a dict, got {type(meta).__name__}")
    for key in REQUIRED_META:
        if key not in meta:
            raise DatasetError(f"{where}: missing key {key!r} (required: {list(REQUIRED_META)})")
    for key in RESERVED_META:
        if key in meta:
            raise DatasetError(f"{where}: key {key!r} is reserved (set by the writer)")
    if meta["task"] not in task_names:
        raise DatasetError(f"{where}: task {meta['task']!r} is not in task_names {task_names}")
    if meta["split"] not in SPLITS:
        raise DatasetError(f"{where}: split {meta['split']!r} is not one of {list(SPLITS)}")
    seed = meta["seed"]
    if isinstance(seed, bool) or not isinstance(seed, int | np.integer):
        raise DatasetError(f"{where}: seed must be an int, got {type(seed).__name__}")
    ents = meta["entities"]
    if not isinstance(ents, list | tuple) or not all(isinstance(e, Mapping) for e in ents):
        raise DatasetError(f"{where}: entities must be a list of dicts")
    if len(ents) > entity_slots:
        raise DatasetError(f"{where}: {len(ents)} entities but only {entity_slots} entity_slots")
    try:
        return json.loads(json.dumps(dict(meta), default=json_default, allow_nan=False))
    except (TypeError, ValueError) as e:
        raise DatasetError(f"{where}: not JSON-serializable ({one_line(e)})") from e
