"""World-model checkpoints: a folder that rebuilds the model alone or fails with one clear line
(:mod:`dexfuture.models.model_folder`: config.json, model.safetensors with the normalisation buffers,
meta.json with the training data, tasks, seeds and step)."""

from __future__ import annotations

from pathlib import Path
from typing import Any

from dexfuture.models.model_folder import load_model_folder, save_model_folder
from dexfuture.models.world_model.model import WorldModel, WorldModelConfig

WORLD_MODEL_FORMAT, WORLD_MODEL_SCHEMA_VERSION = "dexfuture-world-model", 1


class WorldModelCheckpointError(ValueError):
    """A world-model folder that cannot be loaded; the message is one line naming the file."""


def save_world_model(model: WorldModel, path: str | Path, *, meta: dict[str, Any] | None = None) -> Path:
    """Write ``model`` (weights, normalisation, config) and ``meta`` into the folder ``path`` atomically."""
    return save_model_folder(path, format=WORLD_MODEL_FORMAT, schema_version=WORLD_MODEL_SCHEMA_VERSION,
                             config=model.config.to_dict(), state=model.state_dict(), meta=meta)  # fmt: skip


def load_world_model(path: str | Path) -> tuple[WorldModel, dict[str, Any]]:
    """Rebuild the model saved in ``path`` (eval mode, fp32) and return it with its meta."""
    return load_model_folder(path, format=WORLD_MODEL_FORMAT, schema_version=WORLD_MODEL_SCHEMA_VERSION,
                             kind="world-model", error=WorldModelCheckpointError,
                             build=lambda c: WorldModel(WorldModelConfig.from_dict(c)))  # fmt: skip


def resolve_world_model_dir(path: str | Path) -> Path:
    """A world-model folder, a training checkpoint holding one (``world_model/``), or a run folder (its
    ``latest`` checkpoint's)."""
    p = Path(path)
    if (p / "latest").is_file():
        p = p / (p / "latest").read_text().strip()
    return p / "world_model" if (p / "world_model").is_dir() else p
