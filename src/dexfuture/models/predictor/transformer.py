"""Horizon-conditioned target transformer (paper appendix; DESIGN §8).

Future queries ``Y⁰_{j,i} = X_{t,i} + E_slot(i) + E_frame(j)`` (the latest frame's tokens, one copy per
output horizon slot j) are updated by blocks of AdaLN self-attention (among the 58 tokens of one horizon),
AdaLN cross-attention to the memory (all K + 1 observed frames × 58 tokens) and an AdaLN feed-forward
network. The numeric horizon ``c_h = MLP(γ(h))`` sets each sub-layer's scale, shift and gate; the gates
start at zero (AdaLN-Zero), so an untrained block is the identity. No diffusion: one forward pass
regresses every horizon.

Beside the paper: the memory tokens get a learned embedding of their frame age and slot, without which
flattening over time would lose which frame a token came from.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn

from dexfuture.models.predictor.config import NUM_TOKENS, PredictorConfig
from dexfuture.models.predictor.embeddings import HorizonEmbedding


def _attention(q: torch.Tensor, k: torch.Tensor, v: torch.Tensor, heads: int, mask: torch.Tensor | None):
    """q (B, Nq, D), k/v (B, Nk, D), optional boolean key mask (B, Nk) (True = attend) → (B, Nq, D).

    The kernel depends on the compute dtype. fp32: ``F.scaled_dot_product_attention``, which never holds
    the (B, H, Nq, Nk) scores for the backward pass — on the 2-core AVX2 CPU (fp32 only) one fwd+bwd of
    the cross-attention (B 32, 522 × 522 tokens, d 128, 8 heads) took 440 ms against 1,424 for the
    matmuls, the self-attention (288 × 58 tokens) 125 against 217. bf16 (autocast on AMX CPUs): two
    batched matmuls around a softmax, because SDPA's bf16 flash kernel there was ~6× slower in the
    backward pass at these sizes (the same finding as ``dexfuture.models.layers.blocks``)."""
    b, nq, d = q.shape
    nk = k.shape[1]
    dh = d // heads
    qh = q.reshape(b, nq, heads, dh).transpose(1, 2)  # (B, H, Nq, dh)
    vh = v.reshape(b, nk, heads, dh).transpose(1, 2)  # (B, H, Nk, dh)
    if q.dtype == torch.float32:
        kh = k.reshape(b, nk, heads, dh).transpose(1, 2)
        out = F.scaled_dot_product_attention(qh, kh, vh, attn_mask=None if mask is None else mask[:, None, None, :])
        return out.transpose(1, 2).reshape(b, nq, d)
    kh = k.reshape(b, nk, heads, dh).permute(0, 2, 3, 1)  # (B, H, dh, Nk)
    scores = torch.matmul(qh, kh) * (dh**-0.5)
    if mask is not None:
        scores = scores.masked_fill(~mask[:, None, None, :], float("-inf"))
    out = torch.matmul(scores.softmax(dim=-1), vh)
    return out.transpose(1, 2).reshape(b, nq, d)


class HorizonBlock(nn.Module):
    """One AdaLN-Zero block: gated self-attention, cross-attention to memory, FFN."""

    def __init__(self, dim: int, heads: int, ff_ratio: float):
        super().__init__()
        self.heads = heads
        self.norm_sa = nn.LayerNorm(dim, elementwise_affine=False)
        self.norm_ca = nn.LayerNorm(dim, elementwise_affine=False)
        self.norm_ff = nn.LayerNorm(dim, elementwise_affine=False)
        self.norm_memory = nn.LayerNorm(dim)
        self.qkv = nn.Linear(dim, 3 * dim)
        self.sa_out = nn.Linear(dim, dim)
        self.ca_q = nn.Linear(dim, dim)
        self.ca_kv = nn.Linear(dim, 2 * dim)
        self.ca_out = nn.Linear(dim, dim)
        hidden = int(dim * ff_ratio)
        self.ff = nn.Sequential(nn.Linear(dim, hidden), nn.GELU(), nn.Linear(hidden, dim))
        # horizon condition → (shift, scale, gate) × (sa, ca, ff); zero-initialised: gates start at 0
        self.modulation = nn.Sequential(nn.SiLU(), nn.Linear(dim, 9 * dim))
        nn.init.zeros_(self.modulation[-1].weight)
        nn.init.zeros_(self.modulation[-1].bias)

    def forward(
        self, y: torch.Tensor, memory: torch.Tensor, cond: torch.Tensor, memory_mask: torch.Tensor | None = None
    ) -> torch.Tensor:
        """y (B, M, N, D) future tokens, memory (B, L, D), cond (M, D) or (B, M, D) → (B, M, N, D)."""
        b, m, n, d = y.shape
        mod = self.modulation(cond)
        if mod.dim() == 2:
            mod = mod[None].expand(b, m, 9 * d)
        mod = mod[:, :, None, :]  # broadcast over the tokens of a horizon
        sh_sa, sc_sa, g_sa, sh_ca, sc_ca, g_ca, sh_ff, sc_ff, g_ff = mod.chunk(9, dim=-1)

        h = self.norm_sa(y) * (1 + sc_sa) + sh_sa
        q, k, v = self.qkv(h.reshape(b * m, n, d)).chunk(3, dim=-1)
        y = y + g_sa * self.sa_out(_attention(q, k, v, self.heads, None)).reshape(b, m, n, d)

        h = self.norm_ca(y) * (1 + sc_ca) + sh_ca
        mem = self.norm_memory(memory)
        k, v = self.ca_kv(mem).chunk(2, dim=-1)
        out = _attention(self.ca_q(h.reshape(b, m * n, d)), k, v, self.heads, memory_mask)
        y = y + g_ca * self.ca_out(out).reshape(b, m, n, d)

        h = self.norm_ff(y) * (1 + sc_ff) + sh_ff
        return y + g_ff * self.ff(h)


class HorizonTransformer(nn.Module):
    def __init__(self, config: PredictorConfig):
        super().__init__()
        c = config
        self.config = c
        dim = c.hidden_dim
        self.input = nn.Linear(c.token_dim, dim)  # W_in
        self.slot = nn.Parameter(torch.zeros(NUM_TOKENS, dim))  # E_slot
        self.frame = nn.Parameter(torch.zeros(len(c.horizons), dim))  # E_frame (output slot j)
        self.memory_age = nn.Parameter(torch.zeros(c.num_frames, dim))  # frame age of memory tokens
        for p in (self.slot, self.frame, self.memory_age):
            nn.init.normal_(p, std=0.02)
        self.horizon = HorizonEmbedding(dim, max_steps=max(32.0, float(max(c.horizons))))
        self.clock_steps = int(c.clock_steps)
        self.clock = None
        if self.clock_steps:  # added to every query; zero-initialised, so an untrained clock changes nothing
            self.clock = HorizonEmbedding(dim, max_steps=float(self.clock_steps))
            nn.init.zeros_(self.clock.mlp[-1].weight)
            nn.init.zeros_(self.clock.mlp[-1].bias)
        self.blocks = nn.ModuleList([HorizonBlock(dim, c.num_heads, c.ff_ratio) for _ in range(c.num_layers)])
        self.output = nn.Linear(dim, c.token_dim)  # W_out
        self.register_buffer("horizon_steps", torch.tensor(c.horizons, dtype=torch.float32), persistent=False)

    def forward(
        self,
        tokens: torch.Tensor,
        frame_valid: torch.Tensor | None = None,
        task_step: torch.Tensor | None = None,
        horizon_ids: torch.Tensor | None = None,
    ) -> torch.Tensor:
        """tokens Z (B, T, 58, d) oldest first, the last frame = now; frame_valid (B, T) bool (False = a
        frame before the episode start, left out of the memory); task_step (B,) control steps since the task
        began (read with ``clock_steps > 0`` only); horizon_ids (M',) indices into the schedule (default:
        every horizon) → Ẑ (B, M', 58, d), one per horizon asked for. The horizons' queries never see each
        other (self-attention runs within one horizon's 58 tokens), so a subset's outputs equal those
        horizons' outputs of the full pass."""
        b, t, n, _ = tokens.shape
        x = self.input(tokens)  # (B, T, N, D)
        memory = (x + self.slot + self.memory_age[-t:, None, :]).reshape(b, t * n, -1)
        mask = None
        if frame_valid is not None:
            valid = frame_valid.bool().clone()
            valid[:, -1] = True  # the current frame always exists
            mask = valid[:, :, None].expand(b, t, n).reshape(b, t * n)
        frame, steps = self.frame, self.horizon_steps
        if horizon_ids is not None:
            frame, steps = frame[horizon_ids], steps[horizon_ids]
        y = x[:, -1][:, None] + self.slot + frame[:, None, :]  # (B, M, N, D)
        if self.clock is not None:
            if task_step is None:
                raise ValueError("predictor: this model reads the task clock (clock_steps "
                                 f"{self.clock_steps}); the inputs lack task_step")  # fmt: skip
            step = task_step.float().clamp(0.0, float(self.clock_steps))
            y = y + self.clock(step)[:, None, None, :]
        cond = self.horizon(steps)
        for block in self.blocks:
            y = block(y, memory, cond, mask)
        return self.output(y)
