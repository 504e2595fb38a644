"""Structured visuomotor tokenization (paper appendix "Structured Visuomotor Tokenization"; DESIGN §8).

Each frame becomes 58 tokens of dimension d: 56 hand-link tokens (right hand's 28 links, then the left
hand's) and one tool and one object token. The predictor never attends over the dense patch grid:

- **Hand links**: the query of link ℓ is ``LN(W_id e_ℓ + W_ξ ξ)`` with ``ξ = [ẋ, γ(x), γ(u)]``, modulated
  by FiLM from ξ, and cross-attends to the ``window × window`` patches around its projection ``u``; each
  key/value is the projected patch feature plus an encoding of (patch centre − u). Near a border the
  window slides inwards so it always covers ``window²`` real patches (the offsets say where they are).
  ρ is linear in Fourier features of the offset, so ``W_kv(V_i + ρ) = W_kv V_i + W_kv ρ`` and the patch
  grid is projected once per frame rather than once per (link, window cell) pair.
- **Entities**: ``LN(E_type + W_r r + W_m m + W_c [x_c, u_c] + mean_k a_k)``, ``a_k = W_a [x_a, u_a] +
  W_vis V(u_a)`` with V bilinearly sampled at each anchor's projection; then a type-masked mean over the
  valid slots gives one tool and one object token (zeros when a type has no valid entity).

Inputs (``B`` windows, ``T`` frames): see :meth:`StructuredTokenizer.forward`. Units: world frame m,
m/s, rad/s, xyzw; ``uv`` in px of the stored image.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn

from dexfuture.models.predictor.config import NUM_LINK_TOKENS, PredictorConfig
from dexfuture.models.predictor.embeddings import fourier_features

ENTITY_TYPE_TOOL, ENTITY_TYPE_OBJECT = 0, 1


def window_indices(uv: torch.Tensor, *, grid: tuple[int, int], image_size: tuple[int, int], window: int):
    """Patch cells of the ``window × window`` neighbourhood of each projected point.

    Args:
        uv: (..., 2) px (u right, v down) in an image of ``image_size = (H, W)``.
        grid: (h, w) cells of the feature grid covering the whole image.
    Returns:
        ``flat (..., n)`` cell indices ``row · w + col`` with ``n = win_h · win_w`` (the window clipped to the
        grid size), and ``offset (..., n, 2)``: (patch centre − uv) in cells (u, v order).
    """
    gh, gw = grid
    img_h, img_w = image_size
    wh, ww = min(window, gh), min(window, gw)
    cell_u = uv[..., 0] * (gw / img_w)  # continuous cell coordinates
    cell_v = uv[..., 1] * (gh / img_h)
    col0 = (torch.floor(cell_u).long() - ww // 2).clamp(0, gw - ww)
    row0 = (torch.floor(cell_v).long() - wh // 2).clamp(0, gh - wh)
    dr = torch.arange(wh, device=uv.device)
    dc = torch.arange(ww, device=uv.device)
    rows = row0[..., None, None] + dr[:, None]  # (..., wh, 1)
    cols = col0[..., None, None] + dc[None, :]  # (..., 1, ww)
    rows, cols = torch.broadcast_tensors(rows, cols)
    flat = (rows * gw + cols).flatten(-2)
    off_u = (cols.to(uv.dtype) + 0.5 - cell_u[..., None, None]).flatten(-2)
    off_v = (rows.to(uv.dtype) + 0.5 - cell_v[..., None, None]).flatten(-2)
    return flat, torch.stack([off_u, off_v], dim=-1)


def masked_type_pool(tokens: torch.Tensor, valid: torch.Tensor, types: torch.Tensor, type_id: int) -> torch.Tensor:
    """Mean of the entity tokens (B, T, E, d) whose slot is valid and of ``type_id``; zeros where none is.
    ``valid``/``types``: (B, E)."""
    w = (valid.bool() & (types == type_id)).to(tokens.dtype)  # (B, E)
    num = torch.einsum("bted,be->btd", tokens, w)
    return num / w.sum(dim=-1).clamp_min(1.0)[:, None, None]


class StructuredTokenizer(nn.Module):
    def __init__(self, config: PredictorConfig):
        super().__init__()
        c = config
        self.config = c
        d, nb = c.token_dim, c.fourier_bands
        self.register_buffer("pos_center", torch.tensor(c.pos_center, dtype=torch.float32), persistent=False)
        # hand-link queries
        xi_dim = 3 + 3 * 2 * nb + 2 * 2 * nb
        self.link_identity = nn.Embedding(NUM_LINK_TOKENS, d)
        self.link_id_proj = nn.Linear(d, d, bias=False)
        self.link_xi_proj = nn.Linear(xi_dim, d)
        self.link_norm = nn.LayerNorm(d)
        self.film = nn.Sequential(nn.Linear(xi_dim, d), nn.SiLU(), nn.Linear(d, 2 * d))
        nn.init.zeros_(self.film[-1].weight)
        nn.init.zeros_(self.film[-1].bias)
        # entities
        self.entity_type = nn.Embedding(2, d)
        self.entity_state = nn.Linear(13, d)  # pos, quat, lin vel, ang vel
        self.entity_geometry = nn.Linear(c.bps_dim, d)
        self.entity_center = nn.Linear(5, d)  # [x_c, u_c]
        self.anchor_geom = nn.Linear(5, d)  # W_a [x_a, u_a]
        self.entity_norm = nn.LayerNorm(d)
        if c.use_vision:  # the "no visual features" ablation has none of these
            # visual projection W_v + patch-position embedding. The frozen features are layer-normalised
            # first: EfficientNet's stride-16 activations have std ≈ 6 and channel means up to ±10, which
            # swamped the unit-scale state inputs (session 12: the vision model fit its own training
            # windows worse than the no-vision one).
            self.patch_norm = nn.LayerNorm(c.feature_dim)
            self.patch_proj = nn.Linear(c.feature_dim, d)
            self.patch_pos = nn.Parameter(torch.zeros(c.feature_grid[0] * c.feature_grid[1], d))
            nn.init.normal_(self.patch_pos, std=0.02)
            # ρ: linear in the Fourier features of the offset, already in key/value space (W_kv ρ)
            self.offset_proj = nn.Linear(2 * 2 * nb, 2 * d, bias=False)
            self.link_attn_q = nn.Linear(d, d)
            self.link_attn_kv = nn.Linear(d, 2 * d)
            self.link_attn_out = nn.Linear(d, d)
            self.anchor_visual = nn.Linear(d, d, bias=False)  # W_vis
            # the two places vision enters a token start at zero, so an untrained model equals the
            # no-vision ablation and visual evidence is added as far as it lowers the loss
            nn.init.zeros_(self.link_attn_out.weight)
            nn.init.zeros_(self.link_attn_out.bias)
            nn.init.zeros_(self.anchor_visual.weight)

    # -- normalised inputs -------------------------------------------------------------------------
    def _pos(self, x: torch.Tensor) -> torch.Tensor:
        return (x - self.pos_center.to(x.dtype)) / self.config.pos_scale

    def _uv(self, uv: torch.Tensor) -> torch.Tensor:
        """px → [−1, 1] (u over the width, v over the height)."""
        h, w = self.config.image_size
        scale = torch.tensor([w, h], dtype=uv.dtype, device=uv.device)
        return uv / scale * 2.0 - 1.0

    def patch_tokens(self, features: torch.Tensor) -> torch.Tensor:
        """features (B, T, C, h, w) → V (B, T, h·w, d)."""
        b, t, ch, gh, gw = features.shape
        if (gh, gw) != self.config.feature_grid or ch != self.config.feature_dim:
            raise ValueError(
                f"features: expected (B, T, {self.config.feature_dim}, {self.config.feature_grid[0]}, "
                f"{self.config.feature_grid[1]}), got {tuple(features.shape)}"
            )
        flat = features.flatten(-2).transpose(-1, -2).to(self.patch_proj.weight.dtype)
        return self.patch_proj(self.patch_norm(flat)) + self.patch_pos

    # -- hand links ---------------------------------------------------------------------------------
    def link_tokens(
        self, inputs: dict[str, torch.Tensor], patches: torch.Tensor | None, keep: torch.Tensor | None = None
    ) -> torch.Tensor:
        c = self.config
        pos = inputs["link_pos"].flatten(2, 3)  # (B, T, 56, 3)
        vel = inputs["link_vel"].flatten(2, 3)
        uv = inputs["link_uv"].flatten(2, 3)
        xi = torch.cat(
            [vel / c.vel_scale, fourier_features(self._pos(pos), c.fourier_bands),
             fourier_features(self._uv(uv), c.fourier_bands)],
            dim=-1,
        )  # fmt: skip
        ident = self.link_id_proj(self.link_identity.weight)  # (56, d)
        q0 = self.link_norm(ident + self.link_xi_proj(xi))
        alpha, beta = self.film(xi).chunk(2, dim=-1)
        q = (1.0 + alpha) * q0 + beta
        if patches is None:
            return q
        flat, offset = window_indices(uv, grid=c.feature_grid, image_size=c.image_size, window=c.window)
        visual = self.link_attn_out(self.window_attention(self.link_attn_q(q), patches, flat, offset))
        return q + (visual if keep is None else visual * keep)

    def window_attention(
        self, q: torch.Tensor, patches: torch.Tensor, flat: torch.Tensor, offset: torch.Tensor
    ) -> torch.Tensor:
        """Multi-head attention of each link query to its window's keys/values ``W_kv (V_i + ρ(offset))``.

        q (B, T, L, d); patches V (B, T, P, d); flat (B, T, L, n) window cells; offset (B, T, L, n, 2).
        Computed without gathering a (B, T, L, n, d) key tensor: with ρ linear in γ(offset),
        ``q·k = q·(W_k V_i) + (W_ρk^T q)·γ`` — the first term is one dense (L × P) score matmul per frame from
        which the window's n cells are read, the second is small — and the output
        ``Σ_i w_i (W_v V_i + W_ρv γ_i)`` is a dense weight matrix (zero outside the window) times W_v V plus
        W_ρv Σ_i w_i γ_i. Same function as the direct form, a fraction of the memory traffic."""
        c = self.config
        b, t, n_links, n_win = flat.shape
        d, heads = q.shape[-1], c.tokenizer_heads
        dh = d // heads
        num_patches = patches.shape[2]
        k_patch, v_patch = self.link_attn_kv(patches).chunk(2, dim=-1)  # (B, T, P, d) each
        k_patch = k_patch.reshape(b, t, num_patches, heads, dh).transpose(2, 3)  # (B, T, H, P, dh)
        v_patch = v_patch.reshape(b, t, num_patches, heads, dh).transpose(2, 3)
        qh = q.reshape(b, t, n_links, heads, dh).transpose(2, 3)  # (B, T, H, L, dh)
        gamma = fourier_features(offset / c.window, c.fourier_bands).to(qh.dtype)  # (B, T, L, n, G)
        w_rho_k, w_rho_v = self.offset_proj.weight.to(qh.dtype).chunk(2, dim=0)  # (d, G) each
        g = gamma.shape[-1]
        scores_all = torch.matmul(qh, k_patch.transpose(-1, -2))  # (B, T, H, L, P)
        idx = flat[:, :, None].expand(b, t, heads, n_links, n_win)
        scores = torch.gather(scores_all, 4, idx)  # (B, T, H, L, n)
        q_rho = torch.einsum("bthld,hdg->bthlg", qh, w_rho_k.reshape(heads, dh, g))
        scores = (scores + torch.einsum("bthlg,btlng->bthln", q_rho, gamma)) * (dh**-0.5)
        weights = scores.softmax(dim=-1)  # (B, T, H, L, n)
        dense = torch.zeros_like(scores_all).scatter(4, idx, weights)  # (B, T, H, L, P)
        out = torch.matmul(dense, v_patch)  # (B, T, H, L, dh)
        gamma_mean = torch.einsum("bthln,btlng->bthlg", weights, gamma)
        out = out + torch.einsum("bthlg,hdg->bthld", gamma_mean, w_rho_v.reshape(heads, dh, g))
        return out.transpose(2, 3).reshape(b, t, n_links, d)


    # -- entities -----------------------------------------------------------------------------------
    def entity_tokens(
        self, inputs: dict[str, torch.Tensor], patches: torch.Tensor | None, keep: torch.Tensor | None = None
    ) -> torch.Tensor:
        """Per-slot entity tokens (B, T, E, d); ``keep (B, 1, 1, 1)`` scales the visual terms (vision dropout)."""
        c = self.config
        state = torch.cat(
            [self._pos(inputs["entity_pos"]), inputs["entity_quat"], inputs["entity_lin_vel"] / c.vel_scale,
             inputs["entity_ang_vel"] / c.ang_vel_scale],
            dim=-1,
        )  # fmt: skip
        centre = torch.cat([self._pos(inputs["entity_pos"]), self._uv(inputs["entity_uv"])], dim=-1)
        anchor_uv = inputs["anchor_uv"]  # (B, T, E, A, 2)
        anchors = self.anchor_geom(torch.cat([self._pos(inputs["anchor_pos"]), self._uv(anchor_uv)], dim=-1))
        if patches is not None:
            b, t, _, d = patches.shape
            gh, gw = c.feature_grid
            grid_img = patches.transpose(-1, -2).reshape(b * t, d, gh, gw)
            e, a = anchor_uv.shape[2:4]
            # grid_sample's normalised coordinates with align_corners=False put cell centres at (j + ½)/w
            sample_at = self._uv(anchor_uv).reshape(b * t, e * a, 1, 2).to(grid_img.dtype)
            sampled = F.grid_sample(grid_img, sample_at, mode="bilinear", padding_mode="border", align_corners=False)
            sampled = sampled[..., 0].transpose(1, 2).reshape(b, t, e, a, d)
            visual = self.anchor_visual(sampled)
            anchors = anchors + (visual if keep is None else visual * keep[..., None])
        types = inputs["entity_type"].long().clamp(0, 1)  # (B, E)
        tok = (
            self.entity_type(types)[:, None]
            + self.entity_state(state)
            + self.entity_geometry(inputs["entity_bps"])[:, None]
            + self.entity_center(centre)
            + anchors.mean(dim=-2)
        )
        return self.entity_norm(tok)

    def forward(self, inputs: dict[str, torch.Tensor]) -> torch.Tensor:
        """Structured tokens Z (B, T, 58, d).

        ``inputs`` (float tensors unless noted):

        - ``features (B, T, C, h, w)``: the frozen encoder's grid of each frame (ignored with ``use_vision``
          False).
        - ``link_pos``, ``link_vel (B, T, 2, 28, 3)``; ``link_uv (B, T, 2, 28, 2)``.
        - ``entity_pos``, ``entity_lin_vel``, ``entity_ang_vel (B, T, E, 3)``, ``entity_quat (B, T, E, 4)``,
          ``entity_uv (B, T, E, 2)``, ``anchor_pos (B, T, E, A, 3)``, ``anchor_uv (B, T, E, A, 2)``.
        - ``entity_valid`` (bool), ``entity_type`` (int, 0 tool / 1 object) ``(B, E)``, ``entity_bps (B, E, 128)``.
        """
        c = self.config
        patches = self.patch_tokens(inputs["features"]) if c.use_vision else None
        keep = None
        if patches is not None and self.training and c.vision_dropout > 0:  # per window: all visual terms or none
            b = patches.shape[0]
            keep = (torch.rand(b, device=patches.device) >= c.vision_dropout).to(patches.dtype).view(b, 1, 1, 1)
        links = self.link_tokens(inputs, patches, keep)
        ents = self.entity_tokens(inputs, patches, keep)
        valid, types = inputs["entity_valid"], inputs["entity_type"]
        tool = masked_type_pool(ents, valid, types, ENTITY_TYPE_TOOL)
        obj = masked_type_pool(ents, valid, types, ENTITY_TYPE_OBJECT)
        return torch.cat([links, tool[:, :, None], obj[:, :, None]], dim=2)

