"""Frozen image encoders: the shared preprocessing, precision handling and the name → builder registry.

The future-state predictor never trains its visual trunk: every encoder here is a pretrained backbone
run in eval mode with gradients off, whose patch features can therefore be computed once per dataset
frame and cached (:mod:`dexfuture.models.encoders.cache`). An encoder maps a batch of uint8 RGB frames
of any size to a float feature grid at a fixed stride of a fixed square input::

    rgb (B, H, W, 3) uint8 --resize to input_size², ImageNet-normalise--> (B, 3, S, S)
        --frozen trunk--> features (B, C, S // stride, S // stride) float32

``weights_sha256`` identifies the weights a feature grid came from, so caches of two checkpoints of
the same architecture never mix.
"""

from __future__ import annotations

import abc
import hashlib
import os
from collections.abc import Callable, Mapping
from pathlib import Path

import torch
import torch.nn.functional as F
from torch import nn

from dexfuture.atomic import file_sha256  # noqa: F401  (re-exported for the encoders)
from dexfuture.models.precision import resolve_precision

#: compute precision of an encoder's forward pass
PRECISIONS: dict[str, torch.dtype] = {"fp32": torch.float32, "bf16": torch.bfloat16}
#: the per-channel statistics both shipped backbones were trained with (RGB, on [0, 1] pixels)
IMAGENET_MEAN = (0.485, 0.456, 0.406)
IMAGENET_STD = (0.229, 0.224, 0.225)

WeightsArg = str | os.PathLike | None


class EncoderWeightsError(ValueError):
    """Weights of an encoder are missing or do not fit it; the message is one line naming the file."""


class FrozenEncoder(nn.Module, abc.ABC):
    """A pretrained image trunk that is never trained: eval mode, no gradients, fixed input size.

    Subclasses set the class attributes, build their layers, implement :meth:`features` and end their
    ``__init__`` with :meth:`_freeze`.

    Attributes:
        name: registry name (also the cache entry prefix).
        feature_dim: C, channels of a feature cell.
        input_size: S, the square side in px every image is resized to.
        stride: px of the resized input per feature cell, so the grid is ``S // stride`` per side.
        weights_sha256: sha256 hex of the weights file loaded (of the state dict for random builds).
        precision: "fp32" or "bf16" (weights and activations; the output is always float32); built with
            "auto" (the default), bf16 where this CPU runs it natively (:mod:`dexfuture.models.precision`).
    """

    name: str
    feature_dim: int
    input_size: int
    stride: int
    #: CNNs run faster on NHWC in reduced precision; transformers do not care
    channels_last_bf16: bool = False

    def __init__(self, *, precision: str = "auto") -> None:
        super().__init__()
        self.precision = resolve_precision(precision)
        self.weights_sha256 = ""
        self.register_buffer("mean", torch.tensor(IMAGENET_MEAN).view(1, 3, 1, 1), persistent=False)
        self.register_buffer("std", torch.tensor(IMAGENET_STD).view(1, 3, 1, 1), persistent=False)

    # -- to implement ----------------------------------------------------------------------------
    @abc.abstractmethod
    def features(self, x: torch.Tensor) -> torch.Tensor:
        """Normalised images (B, 3, S, S) in the compute dtype → features (B, C, h, w) in the compute dtype."""

    # -- shared ------------------------------------------------------------------------------------
    @property
    def grid(self) -> tuple[int, int]:
        """(h, w) of the feature grid: the resized input's side over the stride."""
        side = self.input_size // self.stride
        return side, side

    @property
    def compute_dtype(self) -> torch.dtype:
        return PRECISIONS[self.precision]

    @property
    def _memory_format(self) -> torch.memory_format:
        bf16 = self.precision == "bf16" and self.channels_last_bf16
        return torch.channels_last if bf16 else torch.contiguous_format

    def _freeze(self, weights_sha256: str | None = None) -> None:
        """Last step of a subclass ``__init__``: record the weights' hash, cast to the precision, freeze.

        ``weights_sha256`` None (a random-weight build) hashes the state dict instead, so two random
        builds with different seeds still get different cache entries.
        """
        self.weights_sha256 = weights_sha256 or state_dict_sha256(self)
        for p in self.parameters():
            p.requires_grad_(False)
        self.to(dtype=self.compute_dtype, memory_format=self._memory_format)
        self.mean, self.std = self.mean.float(), self.std.float()  # preprocessing stays fp32
        super().train(False)

    def train(self, mode: bool = True) -> FrozenEncoder:
        """Always eval: a parent module's ``.train()`` must not switch batch norm to batch statistics."""
        return super().train(False)

    def preprocess(self, rgb: torch.Tensor) -> torch.Tensor:
        """uint8 RGB (B, H, W, 3) → normalised (B, 3, S, S) in the compute dtype, on the encoder's device.

        Resizing is bilinear with antialiasing in float32 (downscaling a 480 px frame to 224 px without
        it aliases fine texture into the features); frames already S×S are not resampled.
        """
        if rgb.dtype != torch.uint8 or rgb.ndim != 4 or rgb.shape[-1] != 3:
            raise ValueError(f"{self.name}: expected uint8 RGB (B, H, W, 3), got {rgb.dtype} {tuple(rgb.shape)}")
        x = rgb.to(self.mean.device).permute(0, 3, 1, 2).float().div_(255.0)
        size = (self.input_size, self.input_size)
        if tuple(x.shape[-2:]) != size:
            x = F.interpolate(x, size=size, mode="bilinear", antialias=True, align_corners=False)
        x = (x - self.mean) / self.std
        return x.to(dtype=self.compute_dtype, memory_format=self._memory_format)

    def forward(self, rgb: torch.Tensor) -> torch.Tensor:
        """uint8 RGB (B, H, W, 3) → float32 features (B, feature_dim, S // stride, S // stride)."""
        with torch.no_grad():
            return self.features(self.preprocess(rgb)).float().contiguous()

    def extra_repr(self) -> str:
        return f"name={self.name!r}, precision={self.precision}, weights_sha256={self.weights_sha256[:12]}"


# ------------------------------------------------------------------------------------------- hashing


def state_dict_sha256(module: nn.Module) -> str:
    """sha256 hex over a module's state dict: names, dtypes, shapes and bytes, in key order."""
    h = hashlib.sha256()
    for key, t in module.state_dict().items():
        t = t.detach().cpu().contiguous()
        h.update(f"{key}:{t.dtype}:{tuple(t.shape)};".encode())
        h.update(t.view(torch.uint8).numpy().tobytes() if t.numel() else b"")
    return h.hexdigest()


# ------------------------------------------------------------------------------------------ registry

EncoderBuilder = Callable[..., FrozenEncoder]
#: encoder name → builder ``(weights=..., precision=...) -> FrozenEncoder``
ENCODERS: dict[str, EncoderBuilder] = {}


def register_encoder(name: str) -> Callable[[EncoderBuilder], EncoderBuilder]:
    """Decorator: make ``builder(*, weights, precision)`` available to :func:`make_encoder` as ``name``."""

    def deco(builder: EncoderBuilder) -> EncoderBuilder:
        if name in ENCODERS:
            raise ValueError(f"encoder {name!r} is already registered")
        ENCODERS[name] = builder
        return builder

    return deco


def make_encoder(name: str, *, weights: WeightsArg = None, precision: str = "auto") -> FrozenEncoder:
    """Build the frozen encoder ``name`` with the weights at ``weights`` (None: the encoder's default,
    where it has one). Raises ValueError for an unknown name, :class:`EncoderWeightsError` for weights."""
    if name not in ENCODERS:
        raise ValueError(f"unknown encoder {name!r} (known: {', '.join(sorted(ENCODERS))})")
    return ENCODERS[name](weights=weights, precision=precision)


def check_tensors(
    state: Mapping[str, torch.Tensor], expected: Mapping[str, tuple[int, ...]], source: str | os.PathLike
) -> None:
    """Raise a one-line :class:`EncoderWeightsError` naming ``source`` and the first key of ``expected``
    that ``state`` lacks or holds with another shape."""
    for key, shape in expected.items():
        if key not in state:
            raise EncoderWeightsError(f"{source}: missing tensor {key} (expected shape {list(shape)})")
        found = tuple(state[key].shape)
        if found != tuple(shape):
            raise EncoderWeightsError(f"{source}: tensor {key} has shape {list(found)}, expected {list(shape)}")


def existing_path(path: WeightsArg, name: str, what: str) -> Path:
    """``path`` as a Path, or a one-line :class:`EncoderWeightsError` saying what ``name`` needs."""
    hint = f"{name} needs weights: pass --encoder-weights PATH ({what})"
    if path is None:
        raise EncoderWeightsError(f"{hint}; no path given")
    path = Path(path).expanduser()
    if not path.exists():
        raise EncoderWeightsError(f"{hint}; {path} does not exist")
    return path
