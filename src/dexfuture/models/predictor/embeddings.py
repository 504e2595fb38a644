"""Fourier feature embeddings of coordinates and horizons."""

from __future__ import annotations

import math

import torch
from torch import nn


def fourier_features(x: torch.Tensor, num_bands: int) -> torch.Tensor:
    """(..., D) → (..., D · 2 · num_bands): sin/cos of π·2^k·x for k < num_bands (x roughly in [−1, 1])."""
    freqs = math.pi * (2.0 ** torch.arange(num_bands, device=x.device, dtype=x.dtype))
    angles = x[..., None] * freqs  # (..., D, bands)
    return torch.cat([angles.sin(), angles.cos()], dim=-1).flatten(-2)


class HorizonEmbedding(nn.Module):
    """c_h = MLP(γ(h)): the numeric future offset (control steps), independent of its output slot."""

    def __init__(self, dim: int, num_bands: int = 8, max_steps: float = 32.0):
        super().__init__()
        self.num_bands = num_bands
        self.max_steps = float(max_steps)
        self.mlp = nn.Sequential(nn.Linear(2 * num_bands, dim), nn.SiLU(), nn.Linear(dim, dim))

    def forward(self, horizons: torch.Tensor) -> torch.Tensor:
        """horizons (M,) steps → (M, dim)."""
        h = horizons.float()[:, None] / self.max_steps
        # lower frequencies than the coordinate features: h / max_steps is in [0, 1]
        freqs = math.pi * (2.0 ** torch.arange(self.num_bands, device=h.device)) / 2.0
        ang = h * freqs
        return self.mlp(torch.cat([ang.sin(), ang.cos()], dim=-1))
