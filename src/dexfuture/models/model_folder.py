"""A model folder that rebuilds its model alone or fails with one clear line: the mechanism the predictor and
the world-model checkpoints share.

    <folder>/
      config.json         {"format", "schema_version", "config": the model config's fields}
      model.safetensors   weights and buffers
      meta.json           how it was made, with the sha256 of model.safetensors
"""

from __future__ import annotations

import json
from collections.abc import Callable, Mapping
from pathlib import Path
from typing import Any

import torch
from safetensors import SafetensorError
from safetensors.torch import load_file, save_file

from dexfuture.atomic import atomic_dir, file_sha256

CONFIG_FILE, WEIGHTS_FILE, META_FILE = "config.json", "model.safetensors", "meta.json"


def save_model_folder(path: str | Path, *, format: str, schema_version: int, config: Mapping[str, Any],
                      state: Mapping[str, torch.Tensor], meta: Mapping[str, Any] | None = None) -> Path:  # fmt: skip
    """Write ``config``, the tensors ``state`` and ``meta`` (+ the weights' sha256) into ``path`` atomically."""
    path = Path(path)
    with atomic_dir(path) as tmp:
        record = {"format": format, "schema_version": schema_version, "config": dict(config)}
        (tmp / CONFIG_FILE).write_text(json.dumps(record, indent=2, sort_keys=True) + "\n")
        save_file({k: v.detach().contiguous().cpu() for k, v in state.items()}, str(tmp / WEIGHTS_FILE))
        meta = dict(meta or {})
        meta["weights_sha256"] = file_sha256(tmp / WEIGHTS_FILE)
        (tmp / META_FILE).write_text(json.dumps(meta, indent=2, sort_keys=True, default=str) + "\n")
        for f in tmp.iterdir():
            f.chmod(0o644)  # shared outputs (safetensors' writer leaves 0600)
    return path


def load_model_folder(path: str | Path, *, format: str, schema_version: int, kind: str,
                      error: type[Exception], build: Callable[[dict], torch.nn.Module]):  # fmt: skip
    """Rebuild the model in ``path`` → (model in eval mode, fp32; its meta). ``build(config dict)`` makes an
    untrained model (a TypeError / ValueError / KeyError there is a bad config); every problem — a missing
    or unreadable file, another format or schema version, a weights hash that differs from meta.json's, a
    tensor the config does not make — raises ``error`` with one line naming the file (``kind`` says what
    the folder should have been, e.g. "predictor")."""
    path = Path(path)
    for name in (CONFIG_FILE, WEIGHTS_FILE, META_FILE):
        if not (path / name).is_file():
            raise error(f"{path / name}: missing (not a {kind} folder?)")
    try:
        config_json = json.loads((path / CONFIG_FILE).read_text())
        meta = json.loads((path / META_FILE).read_text())
    except json.JSONDecodeError as err:
        raise error(f"{path}: invalid JSON ({err})") from None
    if config_json.get("format") != format:
        raise error(f"{path / CONFIG_FILE}: format {config_json.get('format')!r}, expected {format!r}")
    if config_json.get("schema_version") != schema_version:
        raise error(f"{path / CONFIG_FILE}: schema_version {config_json.get('schema_version')}, this code reads "
                    f"{schema_version}")  # fmt: skip
    try:
        model = build(config_json["config"])
    except (TypeError, ValueError, KeyError) as err:
        raise error(f"{path / CONFIG_FILE}: {err}") from None
    expected = meta.get("weights_sha256")
    if expected is not None and file_sha256(path / WEIGHTS_FILE) != expected:
        raise error(f"{path / WEIGHTS_FILE}: sha256 differs from meta.json's weights_sha256")
    try:
        state = load_file(str(path / WEIGHTS_FILE))
    except SafetensorError as err:
        raise error(f"{path / WEIGHTS_FILE}: unreadable ({err})") from None
    state = {k: v.float() if v.is_floating_point() else v for k, v in state.items()}
    try:
        result = model.load_state_dict(state, strict=False)
    except RuntimeError as err:  # a tensor of another shape than the config makes
        lines = [ln.strip() for ln in str(err).splitlines() if ln.strip()]
        raise error(f"{path / WEIGHTS_FILE}: {lines[1] if len(lines) > 1 else lines[0]}") from None
    if result.missing_keys or result.unexpected_keys:
        bad = (result.missing_keys or result.unexpected_keys)[0]
        what = "missing" if result.missing_keys else "unexpected"
        raise error(f"{path / WEIGHTS_FILE}: {what} tensor {bad!r} for this config")
    model.eval()
    return model, meta
