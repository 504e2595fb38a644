"""A tiny dataset with smooth synthetic trajectories and RGB frames, and a tiny frozen encoder, for the
predictor's training tests (also imported by the torchrun worker script those tests launch)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F

from dexfuture.data.io import DatasetWriter
from dexfuture.data.schema import FRAME_FIELDS, resolve_shape
from dexfuture.models.encoders import ENCODERS, FrozenEncoder, register_encoder

E, A, IMAGE = 2, 4, (32, 32)
TASKS = ["cut_bread", "pour_mug"]
TINY_MODEL = {"token_dim": 32, "tokenizer_heads": 4, "hidden_dim": 32, "num_heads": 4, "num_layers": 2,
              "fourier_bands": 3}  # fmt: skip


class TinyEncoder(FrozenEncoder):
    """A fixed random 8×8-stride conv: 8 channels, a 4×4 grid at 32 px."""

    name, feature_dim, input_size, stride = "tiny_test", 8, 32, 8

    def __init__(self, *, weights=None, precision: str = "fp32"):
        super().__init__(precision=precision)
        g = torch.Generator().manual_seed(0)
        self.weight = torch.nn.Parameter(torch.randn(8, 3, 8, 8, generator=g) * 0.05)
        self._freeze()

    def features(self, x: torch.Tensor) -> torch.Tensor:
        return F.conv2d(x, self.weight, stride=8)


if "tiny_test" not in ENCODERS:
    register_encoder("tiny_test")(lambda *, weights=None, precision="fp32": TinyEncoder(precision="fp32"))


def _episode(rng: np.random.Generator, length: int, task: str, split: str, seed: int):
    t = np.arange(length)[:, None] / 60.0
    dims = {"E": E, "A": A, "H": IMAGE[0], "W": IMAGE[1]}
    frames = {}
    phase = rng.uniform(0, 2 * np.pi)
    for name, spec in FRAME_FIELDS.items():
        if name in ("task_index", "frame_index", "timestamp"):
            continue
        shape = resolve_shape(spec, dims)
        if name == "rgb":
            frames[name] = rng.integers(0, 256, size=(length, *shape), dtype=np.uint8)
            continue
        base = rng.normal(scale=0.05, size=shape)
        wave = np.sin(2 * np.pi * 0.7 * t + phase).reshape(length, *([1] * len(shape)))
        value = base[None] + 0.1 * wave * rng.normal(size=shape)[None]
        if name.endswith("_quat"):
            value = value + np.array([0, 0, 0, 1.0])
            value /= np.linalg.norm(value, axis=-1, keepdims=True)
        if name.endswith("_uv"):
            value = 16 + 200 * value
        if name.endswith("_pos") and shape[-1] == 3:
            value = value + np.array([0.0, -0.07, 0.8])
        if name == "cam_intrinsics":
            value = np.broadcast_to(np.array([[30.0, 0, 16], [0, 30.0, 16], [0, 0, 1]]), (length, 3, 3))
        if name == "cam_extrinsics":
            value = np.broadcast_to(np.eye(4), (length, 4, 4))
        frames[name] = value
    # velocities are the positions' time derivatives (a predictor can extrapolate them), and, as in every
    # dexfuture dataset, the wrist is link 0
    frames["link_vel"] = np.gradient(frames["link_pos"], 1 / 60.0, axis=0)
    frames["entity_lin_vel"] = np.gradient(frames["entity_pos"], 1 / 60.0, axis=0)
    frames["wrist_pos"], frames["wrist_lin_vel"] = frames["link_pos"][:, :, 0], frames["link_vel"][:, :, 0]
    episode_fields = {
        "entity_valid": np.array([True, True]),
        "entity_type": np.array([0, 1]),
        "entity_bps": rng.random((E, 128)).astype(np.float32),
        "entity_anchors_local": rng.normal(size=(E, A, 3)).astype(np.float32),
        "entity_mass": rng.random(E).astype(np.float32),
    }
    entities = [{"name": "knife", "scale": 1.0}, {"name": "bread", "scale": 1.0}]
    return frames, episode_fields, {"task": task, "split": split, "seed": seed, "entities": entities}


def write_tiny_dataset(path: Path, *, lengths=(40, 36, 44, 30, 38), first_seed: int = 0) -> Path:
    rng = np.random.default_rng(first_seed)
    opts = dict(entity_slots=E, num_anchors=A, image_size=IMAGE, task_names=TASKS, chunk_frames=16)
    with DatasetWriter(path, **opts) as w:
        for i, length in enumerate(lengths):
            split = "heldout" if i == 2 else "train"
            w.add_episode(*_episode(rng, length, TASKS[i % 2], split, seed=first_seed + i))
    return path
