"""Pre-norm transformer block built from scaled-dot-product attention.

Written out instead of ``nn.TransformerEncoderLayer`` because the latter's inference fast path was
~100× slower than the plain ops on this CPU build for small sequences (61 tokens, d = 64).

Two ways through the same weights:

- ``forward``: the reference (fp32) computation with ``F.scaled_dot_product_attention``; what the
  shipped policies were trained and are evaluated with, kept bit for bit.
- ``forward_fast``: the same function laid out for low-precision (bf16) compute on CPU: attention as two
  batched matmuls with a per-key additive bias (so the caller can pad the sequence to a multiple of 16 and
  mask the pads), and optionally only the first ``num_queries`` tokens as queries (a last layer whose
  output is read at one token need not compute the others). One attention core at batch 512, 8 heads of
  dimension 8, bf16 on the 2-core AMX CPU: SDPA's flash kernel 31 ms fwd / 425 ms fwd+bwd, this 18 / 43;
  a bf16 softmax over 61-wide rows was 3× slower than over 64-wide ones.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn


class SelfAttention(nn.Module):
    def __init__(self, dim: int, num_heads: int):
        super().__init__()
        if dim % num_heads:
            raise ValueError(f"dim {dim} not divisible by num_heads {num_heads}")
        self.num_heads = num_heads
        self.qkv = nn.Linear(dim, 3 * dim)
        self.proj = nn.Linear(dim, dim)

    def forward(self, x: torch.Tensor, bias: torch.Tensor | None = None) -> torch.Tensor:
        """x (B, N, D); optional additive attention bias (B or 1, heads or 1, N, N)."""
        b, n, d = x.shape
        q, k, v = self.qkv(x).reshape(b, n, 3, self.num_heads, d // self.num_heads).permute(2, 0, 3, 1, 4)
        out = F.scaled_dot_product_attention(q, k, v, attn_mask=bias)
        return self.proj(out.transpose(1, 2).reshape(b, n, d))

    def forward_fast(self, x: torch.Tensor, key_bias: torch.Tensor, num_queries: int | None = None) -> torch.Tensor:
        """x (B, N, D), key_bias (N,) added to every score of that key (``-inf`` masks it) → (B, Q, D)
        for the first Q = ``num_queries`` (default N) tokens."""
        b, n, d = x.shape
        nh, hd = self.num_heads, d // self.num_heads
        nq = n if num_queries is None else num_queries
        q, k, v = self.qkv(x).view(b, n, 3, nh, hd).unbind(2)  # unbind: one stack in backward, not 3 scatters
        q = q[:, :nq].transpose(1, 2).reshape(b * nh, nq, hd)
        k_t = k.permute(0, 2, 3, 1).reshape(b * nh, hd, n)
        v = v.transpose(1, 2).reshape(b * nh, n, hd)
        scores = torch.baddbmm(key_bias.to(x.dtype).expand(1, 1, n), q, k_t, alpha=hd**-0.5)  # (B·H, Q, N)
        out = torch.bmm(scores.softmax(-1), v)  # (B·H, Q, hd)
        return self.proj(out.view(b, nh, nq, hd).transpose(1, 2).reshape(b, nq, d))


class PreNormBlock(nn.Module):
    """x + Attn(LN(x)); x + FF(LN(x)) with GELU."""

    def __init__(self, dim: int, num_heads: int, ff_dim: int):
        super().__init__()
        self.norm1 = nn.LayerNorm(dim)
        self.attn = SelfAttention(dim, num_heads)
        self.norm2 = nn.LayerNorm(dim)
        self.ff = nn.Sequential(nn.Linear(dim, ff_dim), nn.GELU(), nn.Linear(ff_dim, dim))

    def forward(self, x: torch.Tensor, bias: torch.Tensor | None = None) -> torch.Tensor:
        x = x + self.attn(self.norm1(x), bias)
        return x + self.ff(self.norm2(x))

    def forward_fast(self, x: torch.Tensor, key_bias: torch.Tensor, num_queries: int | None = None) -> torch.Tensor:
        """:meth:`SelfAttention.forward_fast`'s layout: x (B, N, D), key_bias (N,) → (B, Q, D)."""
        x = x[:, :num_queries] + self.attn.forward_fast(self.norm1(x), key_bias, num_queries)
        return x + self.ff(self.norm2(x))
