"""DINOv2 ViT-S/B/L with 14 px patches, frozen: patch tokens of the last layer as a 16×16 grid at 224 px.

Built with ``transformers`` (``Dinov2Model``) from weights the user has on disk; nothing is ever
downloaded. A weights folder in transformers format (``config.json`` + ``model.safetensors``) loads
through ``from_pretrained(..., local_files_only=True)``; a single ``.safetensors`` state dict of a
``Dinov2Model`` is given the config of the name it is loaded as. Either way the architecture the
weights describe is checked against the name first, so ViT-B weights loaded as ``dinov2_vits14`` fail
with one line naming the field instead of a wall of shape errors.

The feature of a patch is the final layer-normed token (what ``Dinov2Model.last_hidden_state`` holds),
without the CLS and any register tokens. The position embeddings of the released checkpoints cover a
518 px (37×37) grid; transformers interpolates them to the 16×16 grid of a 224 px input.
"""

from __future__ import annotations

import json
import os
import re
import tempfile
from collections.abc import Mapping
from functools import partial
from pathlib import Path
from typing import TYPE_CHECKING, Any

import torch

from dexfuture.models.encoders.base import (
    EncoderWeightsError,
    FrozenEncoder,
    WeightsArg,
    existing_path,
    file_sha256,
    register_encoder,
)

if TYPE_CHECKING:
    from transformers import Dinov2Config, Dinov2Model

PATCH = 14
INPUT_SIZE = 224
#: what tells the three sizes apart
ARCHS: dict[str, dict[str, int]] = {
    "dinov2_vits14": {"hidden_size": 384, "num_hidden_layers": 12, "num_attention_heads": 6},
    "dinov2_vitb14": {"hidden_size": 768, "num_hidden_layers": 12, "num_attention_heads": 12},
    "dinov2_vitl14": {"hidden_size": 1024, "num_hidden_layers": 24, "num_attention_heads": 16},
}
#: shared by the released ViT-S/B/L checkpoints
COMMON: dict[str, Any] = {
    "patch_size": PATCH, "mlp_ratio": 4, "image_size": 518, "layerscale_value": 1.0, "layer_norm_eps": 1e-6,
    "hidden_act": "gelu", "qkv_bias": True, "use_swiglu_ffn": False,
}  # fmt: skip
#: config fields that must match the name for the weights to be that model
CHECKED = ("hidden_size", "num_hidden_layers", "num_attention_heads", "patch_size", "mlp_ratio", "use_swiglu_ffn")
WEIGHTS_HINT = "a transformers Dinov2Model folder or .safetensors"


def dinov2_config(name: str) -> Dinov2Config:
    """The ``Dinov2Config`` of the released checkpoint ``name`` (dinov2_vits14 | dinov2_vitb14 | dinov2_vitl14)."""
    from transformers import Dinov2Config

    if name not in ARCHS:
        raise ValueError(f"unknown DINOv2 model {name!r} (known: {', '.join(ARCHS)})")
    return Dinov2Config(**COMMON, **ARCHS[name])


def check_config(config: Mapping[str, Any], name: str, source: str | os.PathLike) -> None:
    """One-line :class:`EncoderWeightsError` naming the first field where ``config`` is not ``name``'s."""
    want = {**COMMON, **ARCHS[name]}
    model_type = config.get("model_type", "dinov2")
    if model_type != "dinov2":
        raise EncoderWeightsError(f"{source}: {name} needs a Dinov2Model, the config says model_type={model_type!r}")
    for field in CHECKED:
        found = config.get(field, want[field] if field == "use_swiglu_ffn" else None)
        if found != want[field]:
            raise EncoderWeightsError(
                f"{source}: {name} expects {field}={want[field]}, the weights have {field}={found} "
                "(weights of another DINOv2 size?)"
            )


class DinoV2Patches(FrozenEncoder):
    """Frozen DINOv2 patch features: uint8 (B, H, W, 3) → (B, hidden_size, 16, 16), stride 14 at 224 px."""

    input_size = INPUT_SIZE
    stride = PATCH

    def __init__(
        self, name: str, model: Dinov2Model, *, precision: str = "auto", weights_sha256: str | None = None
    ) -> None:
        super().__init__(precision=precision)
        self.name = name
        self.feature_dim = int(model.config.hidden_size)
        self.skip_tokens = 1 + int(getattr(model.config, "num_register_tokens", 0) or 0)  # CLS (+ registers)
        self.model = model
        self._freeze(weights_sha256)

    def features(self, x: torch.Tensor) -> torch.Tensor:
        """(B, 3, 224, 224) normalised → (B, C, 16, 16): last layer-normed patch tokens, row-major grid."""
        tokens = self.model(pixel_values=x).last_hidden_state[:, self.skip_tokens :]
        h, w = x.shape[-2] // PATCH, x.shape[-1] // PATCH
        return tokens.reshape(x.shape[0], h, w, -1).permute(0, 3, 1, 2)


# ------------------------------------------------------------------------------------------- loading


def _from_folder(folder: Path, source: str | os.PathLike) -> Dinov2Model:
    """``Dinov2Model.from_pretrained`` from a local folder, with missing/unexpected weights as errors."""
    from transformers import Dinov2Model

    try:
        model, info = Dinov2Model.from_pretrained(
            folder, local_files_only=True, use_safetensors=True, output_loading_info=True
        )
    except Exception as e:
        msg = " ".join(str(e).split())[:300]
        raise EncoderWeightsError(f"{source}: cannot load as a Dinov2Model ({type(e).__name__}: {msg})") from e
    for kind in ("missing_keys", "mismatched_keys", "unexpected_keys"):
        keys = sorted(str(k) for k in info.get(kind) or ())
        if keys:
            raise EncoderWeightsError(f"{source}: {len(keys)} {kind.replace('_', ' ')} in the weights, first {keys[0]}")
    return model


def _safetensors_config(path: Path, name: str) -> dict[str, Any]:
    """``name``'s config with what the tensors in ``path`` say about the architecture (read lazily)."""
    from safetensors import SafetensorError, safe_open

    try:
        with safe_open(str(path), framework="pt") as f:
            keys = list(f.keys())
            shapes = {k: f.get_slice(k).get_shape() for k in ("embeddings.cls_token", "embeddings.position_embeddings")
                      if k in keys}  # fmt: skip
    except (SafetensorError, OSError) as e:
        raise EncoderWeightsError(f"{path}: cannot read as safetensors ({' '.join(str(e).split())})") from e
    for key in ("embeddings.cls_token", "embeddings.position_embeddings"):
        if key not in shapes:
            raise EncoderWeightsError(f"{path}: missing tensor {key} (expected a Dinov2Model state dict)")
    layers = {int(m.group(1)) for k in keys if (m := re.match(r"encoder\.layer\.(\d+)\.", k))}
    config = {**COMMON, **ARCHS[name]}
    config["hidden_size"] = int(shapes["embeddings.cls_token"][-1])
    config["num_hidden_layers"] = max(layers) + 1 if layers else 0
    side = round((shapes["embeddings.position_embeddings"][1] - 1) ** 0.5)
    config["image_size"] = side * PATCH  # the grid the position embeddings were trained on
    return config


def load_dinov2(name: str, *, weights: WeightsArg = None, precision: str = "auto") -> DinoV2Patches:
    """``name`` with the weights at ``weights``: a transformers folder or a single ``.safetensors`` file."""
    path = existing_path(weights, name, WEIGHTS_HINT)
    if path.is_dir():
        config_file, weights_file = path / "config.json", path / "model.safetensors"
        for f in (config_file, weights_file):
            if not f.is_file():
                raise EncoderWeightsError(f"{path}: {name} weights folder has no {f.name} ({WEIGHTS_HINT})")
        try:
            config = json.loads(config_file.read_text())
        except (OSError, ValueError) as e:
            raise EncoderWeightsError(f"{config_file}: not readable JSON ({' '.join(str(e).split())})") from e
        check_config(config, name, config_file)
        model = _from_folder(path, path)
    elif path.suffix == ".safetensors":
        weights_file = path
        config = _safetensors_config(path, name)
        check_config(config, name, path)
        # the folder layout from_pretrained reads, so transformers maps checkpoint keys as for a folder
        with tempfile.TemporaryDirectory(prefix="dinov2-") as tmp:
            cfg = dinov2_config(name)
            cfg.image_size = config["image_size"]
            cfg.save_pretrained(tmp)
            os.symlink(path.absolute(), Path(tmp) / "model.safetensors")
            model = _from_folder(Path(tmp), path)
    else:
        raise EncoderWeightsError(f"{path}: {name} needs {WEIGHTS_HINT}, not a {path.suffix or 'suffix-less'} file")
    return DinoV2Patches(name, model, precision=precision, weights_sha256=file_sha256(weights_file))


for _name in ARCHS:
    register_encoder(_name)(partial(load_dinov2, _name))
