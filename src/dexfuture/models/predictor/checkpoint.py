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

import json
from pathlib import Path
from typing import Any

import torch
from safetensors import SafetensorError
from safetensors.torch import load_file, save_file

from dexfuture.atomic import atomic_dir, file_sha256
from dexfuture.models.predictor.config import PredictorConfig
from dexfuture.models.predictor.model import FuturePredictor

CONFIG_FILE, WEIGHTS_FILE, META_FILE = "config.json", "model.safetensors", "meta.json"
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
    path = Path(path)
    with atomic_dir(path) as tmp:
        config = {"format": PREDICTOR_FORMAT, "schema_version": PREDICTOR_SCHEMA_VERSION,
                  "config": model.config.to_dict()}  # fmt: skip
        (tmp / CONFIG_FILE).write_text(json.dumps(config, indent=2, sort_keys=True) + "\n")
        state = {k: v.detach().contiguous().cpu() for k, v in model.state_dict().items()}
        if weights_dtype == "bf16":
            state = {k: v.to(torch.bfloat16) if v.is_floating_point() else v for k, v in state.items()}
        save_file(state, str(tmp / WEIGHTS_FILE))
        record = dict(meta or {})
        record["weights_sha256"] = file_sha256(tmp / WEIGHTS_FILE)
        (tmp / META_FILE).write_text(json.dumps(record, indent=2, sort_keys=True, default=str) + "\n")
        for f in tmp.iterdir():
            f.chmod(0o644)  # shared outputs (safetensors' writer leaves 0600)
    return path


def load_predictor(path: str | Path) -> tuple[FuturePredictor, dict[str, Any]]:
    """Rebuild the model saved in ``path`` (eval mode, fp32) and return it with its meta."""
    path = Path(path)
    for name in (CONFIG_FILE, WEIGHTS_FILE, META_FILE):
        if not (path / name).is_file():
            raise PredictorCheckpointError(f"{path / name}: missing (not a predictor folder?)")
    try:
        config_json = json.loads((path / CONFIG_FILE).read_text())
        meta = json.loads((path / META_FILE).read_text())
    except json.JSONDecodeError as err:
        raise PredictorCheckpointError(f"{path}: invalid JSON ({err})") from None
    if config_json.get("format") != PREDICTOR_FORMAT:
        raise PredictorCheckpointError(f"{path / CONFIG_FILE}: format {config_json.get('format')!r}, "
                                       f"expected {PREDICTOR_FORMAT!r}")  # fmt: skip
    version = config_json.get("schema_version")
    if version != PREDICTOR_SCHEMA_VERSION:
        raise PredictorCheckpointError(f"{path / CONFIG_FILE}: schema_version {version}, this code reads "
                                       f"{PREDICTOR_SCHEMA_VERSION}")  # fmt: skip
    try:
        config = PredictorConfig.from_dict(config_json["config"])
    except (TypeError, ValueError, KeyError) as err:
        raise PredictorCheckpointError(f"{path / CONFIG_FILE}: {err}") from None
    expected = meta.get("weights_sha256")
    if expected is not None and file_sha256(path / WEIGHTS_FILE) != expected:
        raise PredictorCheckpointError(f"{path / WEIGHTS_FILE}: sha256 differs from meta.json's weights_sha256")
    try:
        state = load_file(str(path / WEIGHTS_FILE))
    except SafetensorError as err:
        raise PredictorCheckpointError(f"{path / WEIGHTS_FILE}: unreadable ({err})") from None
    model = FuturePredictor(config)
    state = {k: v.float() if v.is_floating_point() else v for k, v in state.items()}
    result = model.load_state_dict(state, strict=False)
    if result.missing_keys or result.unexpected_keys:
        bad = (result.missing_keys or result.unexpected_keys)[0]
        what = "missing" if result.missing_keys else "unexpected"
        raise PredictorCheckpointError(f"{path / WEIGHTS_FILE}: {what} tensor {bad!r} for this config")
    model.eval()
    return model, meta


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
