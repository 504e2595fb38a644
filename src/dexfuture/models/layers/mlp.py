"""Plain ELU multi-layer perceptron."""

from __future__ import annotations

from torch import nn


def elu_mlp(sizes: list[int], out: int | None = None) -> nn.Sequential:
    """Linear + ELU for each consecutive pair of ``sizes``; a final bare Linear to ``out`` if given."""
    layers: list[nn.Module] = []
    for a, b in zip(sizes[:-1], sizes[1:]):
        layers += [nn.Linear(a, b), nn.ELU()]
    if out is not None:
        layers.append(nn.Linear(sizes[-1], out))
    return nn.Sequential(*layers)
