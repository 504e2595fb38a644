"""Predictor checkpoints: a folder that rebuilds the model alone or fails with one clear line.

    predictor/
      config.json         {"schema_version", "config": every PredictorConfig field}
      model.safetensors   weights and the per-horizon change scales (buffers ``heads.scale_*``)
      meta.json           how it was made: encoder name and weights sha256, training data, tasks, seeds,
                          step, git commit, and the sha256 of model.safetensors

The encoder's weights hash is recorded because the model learned on *those* features: evaluating with
another encoder's (or other weights') cache is refused.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import torch

from dexfuture.models.model_folder import CONFIG_FILE, META_FILE, WEIGHTS_FILE, load_model_folder, save_model_folder
from dexfuture.models.predictor.config import PredictorConfig
from dexfuture.models.predictor.model import FuturePredictor

__all__ = ["CONFIG_FILE", "META_FILE", "WEIGHTS_FILE", "PredictorCheckpointError", "check_encoder_weights",
           "export_predictor", "load_predictor", "resolve_predictor_dir", "save_predictor"]
PREDICTOR_SCHEMA_VERSION = 1
PREDICTOR_FORMAT = "dexfuture-predictor"


class PredictorCheckpointError(ValueError):
    """A predictor folder that cannot be loaded; the message is one line naming the file."""


def save_predictor(
    model: FuturePredictor, path: str | Path, *, meta: dict[str, Any] | None = None, weights_dtype: str = "fp32"
) -> Path:
    """Write ``model`` (weights + scale buffers + config) and ``meta`` into the folder ``path`` atomically.

    ``weights_dtype="bf16"`` stores the floating-point tensors in bfloat16 (half the size: the shipped
    predictors; they are read back as float32 and run in bf16 autocast anyway). Training checkpoints stay
    fp32 so a resume is exact."""
    if weights_dtype not in ("fp32", "bf16"):
        raise ValueError(f"weights_dtype: expected fp32 or bf16, got {weights_dtype!r}")
    state = model.state_dict()
    if weights_dtype == "bf16":
        state = {k: v.to(torch.bfloat16) if v.is_floating_point() else v for k, v in state.items()}
    return save_model_folder(path, format=PREDICTOR_FORMAT, schema_version=PREDICTOR_SCHEMA_VERSION,
                             config=model.config.to_dict(), state=state, meta=meta)  # fmt: skip


def load_predictor(path: str | Path) -> tuple[FuturePredictor, dict[str, Any]]:
    """Rebuild the model saved in ``path`` (eval mode, fp32) and return it with its meta."""
    return load_model_folder(path, format=PREDICTOR_FORMAT, schema_version=PREDICTOR_SCHEMA_VERSION,
                             kind="predictor", error=PredictorCheckpointError,
                             build=lambda c: FuturePredictor(PredictorConfig.from_dict(c)))  # fmt: skip


def export_predictor(src: str | Path, dst: str | Path, *, weights_dtype: str = "bf16") -> Path:
    """Copy the predictor folder ``src`` to ``dst`` with its weights stored in ``weights_dtype``."""
    model, meta = load_predictor(src)
    meta = {k: v for k, v in meta.items() if k != "weights_sha256"}
    meta["exported_from"] = str(src)
    return save_predictor(model, dst, meta=meta, weights_dtype=weights_dtype)


def resolve_predictor_dir(path: str | Path) -> Path:
    """``bundled:NAME``, a predictor folder, a checkpoint folder (its ``predictor/``) or a run folder (its latest
    checkpoint)."""
    if str(path).startswith("bundled:"):
        from dexfuture.assets import bundled_predictor

        return bundled_predictor(str(path).split(":", 1)[1])
    p = Path(path)
    if (p / "latest").is_file():
        p = p / (p / "latest").read_text().strip()
    if (p / "predictor").is_dir():
        p = p / "predictor"
    if not (p / "config.json").is_file():
        raise FileNotFoundError(f"{path}: not a predictor, checkpoint or run folder (no config.json)")
    return p


def check_encoder_weights(where: str, meta: dict[str, Any], weights_sha256: str, encoder_name: str) -> None:
    """A predictor (its ``meta``) must read features of the encoder weights it trained on: one-line
    ValueError naming ``where`` otherwise."""
    if meta.get("encoder_weights_sha256") != weights_sha256:
        raise ValueError(f"{where}: trained on features of encoder weights {meta.get('encoder_weights_sha256')}, "
                         f"{encoder_name} here has {weights_sha256}")  # fmt: skip
