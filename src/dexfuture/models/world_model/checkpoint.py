"""World-model checkpoints: a folder that rebuilds the model alone or fails with one clear line.

    world_model/
      config.json         {"format", "schema_version", "config": every WorldModelConfig field}
      model.safetensors   weights and the normalisation buffers
      meta.json           how it was made: data, tasks, seeds, step, and the sha256 of model.safetensors
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

from safetensors import SafetensorError
from safetensors.torch import load_file, save_file

from dexfuture.atomic import atomic_dir, file_sha256
from dexfuture.models.world_model.model import WorldModel, WorldModelConfig

CONFIG_FILE, WEIGHTS_FILE, META_FILE = "config.json", "model.safetensors", "meta.json"
WORLD_MODEL_FORMAT, WORLD_MODEL_SCHEMA_VERSION = "dexfuture-world-model", 1


class WorldModelCheckpointError(ValueError):
    """A world-model folder that cannot be loaded; the message is one line naming the file."""


def save_world_model(model: WorldModel, path: str | Path, *, meta: dict[str, Any] | None = None) -> Path:
    """Write ``model`` (weights, normalisation, config) and ``meta`` into the folder ``path`` atomically."""
    path = Path(path)
    with atomic_dir(path) as tmp:
        config = {"format": WORLD_MODEL_FORMAT, "schema_version": WORLD_MODEL_SCHEMA_VERSION,
                  "config": model.config.to_dict()}  # fmt: skip
        (tmp / CONFIG_FILE).write_text(json.dumps(config, indent=2, sort_keys=True) + "\n")
        save_file({k: v.detach().contiguous().cpu() for k, v in model.state_dict().items()}, str(tmp / WEIGHTS_FILE))
        record = dict(meta or {})
        record["weights_sha256"] = file_sha256(tmp / WEIGHTS_FILE)
        (tmp / META_FILE).write_text(json.dumps(record, indent=2, sort_keys=True, default=str) + "\n")
        for f in tmp.iterdir():
            f.chmod(0o644)
    return path


def load_world_model(path: str | Path) -> tuple[WorldModel, dict[str, Any]]:
    """Rebuild the model saved in ``path`` (eval mode, fp32) and return it with its meta."""
    path = Path(path)
    for name in (CONFIG_FILE, WEIGHTS_FILE, META_FILE):
        if not (path / name).is_file():
            raise WorldModelCheckpointError(f"{path / name}: missing (not a world-model folder?)")
    try:
        config_json = json.loads((path / CONFIG_FILE).read_text())
        meta = json.loads((path / META_FILE).read_text())
    except json.JSONDecodeError as err:
        raise WorldModelCheckpointError(f"{path}: invalid JSON ({err})") from None
    if config_json.get("format") != WORLD_MODEL_FORMAT:
        raise WorldModelCheckpointError(f"{path / CONFIG_FILE}: format {config_json.get('format')!r}, "
                                        f"expected {WORLD_MODEL_FORMAT!r}")  # fmt: skip
    if config_json.get("schema_version") != WORLD_MODEL_SCHEMA_VERSION:
        raise WorldModelCheckpointError(f"{path / CONFIG_FILE}: schema_version {config_json.get('schema_version')}, "
                                        f"this code reads {WORLD_MODEL_SCHEMA_VERSION}")  # fmt: skip
    try:
        config = WorldModelConfig.from_dict(config_json["config"])
    except (TypeError, ValueError, KeyError) as err:
        raise WorldModelCheckpointError(f"{path / CONFIG_FILE}: {err}") from None
    if meta.get("weights_sha256") is not None and file_sha256(path / WEIGHTS_FILE) != meta["weights_sha256"]:
        raise WorldModelCheckpointError(f"{path / WEIGHTS_FILE}: sha256 differs from meta.json's weights_sha256")
    try:
        state = load_file(str(path / WEIGHTS_FILE))
    except SafetensorError as err:
        raise WorldModelCheckpointError(f"{path / WEIGHTS_FILE}: unreadable ({err})") from None
    model = WorldModel(config)
    try:
        result = model.load_state_dict({k: v.float() for k, v in state.items()}, strict=False)
    except RuntimeError as err:  # a tensor of another shape than the config makes
        first = str(err).split("\n\t")[1] if "\n\t" in str(err) else str(err)
        raise WorldModelCheckpointError(f"{path / WEIGHTS_FILE}: {first.strip()}") from None
    if result.missing_keys or result.unexpected_keys:
        bad = (result.missing_keys or result.unexpected_keys)[0]
        what = "missing" if result.missing_keys else "unexpected"
        raise WorldModelCheckpointError(f"{path / WEIGHTS_FILE}: {what} tensor {bad!r} for this config")
    model.eval()
    return model, meta
