"""Unit tests of the future-state predictor's modules: tokenizer, horizon transformer, heads, loss, checkpoint."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
import torch

from dexfuture.geometry.rotations_torch import quat_normalize
from dexfuture.models.predictor.checkpoint import PredictorCheckpointError, load_predictor, save_predictor
from dexfuture.models.predictor.config import NUM_TOKENS, PredictorConfig
from dexfuture.models.predictor.heads import SCALE_NAMES
from dexfuture.models.predictor.loss import predictor_loss, quat_difference
from dexfuture.models.predictor.model import FuturePredictor
from dexfuture.models.predictor.tokenizer import masked_type_pool, window_indices
from dexfuture.models.predictor.transformer import HorizonBlock
from dexfuture.targets import Reference


def small_config(**kw) -> PredictorConfig:
    base = dict(feature_dim=8, feature_grid=(6, 6), image_size=(48, 48), token_dim=32, tokenizer_heads=4,
                hidden_dim=32, num_heads=4, num_layers=2, history=2, horizons=(0, 2, 4), entity_slots=3,
                num_anchors=4, fourier_bands=3)  # fmt: skip
    return PredictorConfig(**{**base, **kw})


def random_inputs(c: PredictorConfig, b: int = 3, seed: int = 0) -> dict[str, torch.Tensor]:
    g = torch.Generator().manual_seed(seed)
    t, e, a = c.num_frames, c.entity_slots, c.num_anchors
    h, w = c.image_size

    def r(*shape, scale=1.0):
        return torch.randn(*shape, generator=g) * scale

    def uv(*shape):
        return torch.rand(*shape, 2, generator=g) * torch.tensor([w, h])

    return {
        "features": r(b, t, c.feature_dim, *c.feature_grid),
        "link_pos": r(b, t, 2, 28, 3, scale=0.1) + torch.tensor(c.pos_center),
        "link_vel": r(b, t, 2, 28, 3, scale=0.1),
        "link_uv": uv(b, t, 2, 28),
        "wrist_quat": quat_normalize(r(b, t, 2, 4)),
        "wrist_ang_vel": r(b, t, 2, 3),
        "joint_pos": r(b, t, 2, 22),
        "tip_entity_dist": r(b, t, 2, 5, scale=0.01).abs(),
        "entity_pos": r(b, t, e, 3, scale=0.1),
        "entity_quat": quat_normalize(r(b, t, e, 4)),
        "entity_lin_vel": r(b, t, e, 3),
        "entity_ang_vel": r(b, t, e, 3),
        "entity_uv": uv(b, t, e),
        "anchor_pos": r(b, t, e, a, 3, scale=0.1),
        "anchor_uv": uv(b, t, e, a),
        "entity_valid": torch.tensor([[True, True, False]] * b),
        "entity_type": torch.tensor([[0, 1, 0]] * b),
        "entity_bps": torch.rand(b, e, 128, generator=g),
        "frame_valid": torch.ones(b, t, dtype=torch.bool),
    }


def targets_from(pred: dict[str, torch.Tensor], noise: float = 0.0, seed: int = 1) -> dict[str, torch.Tensor]:
    g = torch.Generator().manual_seed(seed)
    tg = {k: v.detach() + noise * torch.randn(v.shape, generator=g) for k, v in pred.items()}
    tg["wrist_quat"], tg["entity_quat"] = quat_normalize(tg["wrist_quat"]), quat_normalize(tg["entity_quat"])
    tg["wrist_pos"], tg["wrist_lin_vel"] = tg["link_pos"][..., 0, :], tg["link_vel"][..., 0, :]
    tg["future_mask"] = torch.ones(pred["link_pos"].shape[:2], dtype=torch.bool)
    return tg


# ----------------------------------------------------------------------------------------- shapes


@pytest.mark.parametrize("use_vision", [True, False])
def test_forward_shapes(use_vision):
    c = small_config(use_vision=use_vision)
    model = FuturePredictor(c)
    b, m = 3, len(c.horizons)
    out = model(random_inputs(c, b))
    assert out["tokens"].shape == (b, c.num_frames, NUM_TOKENS, c.token_dim)
    assert out["z_hat"].shape == (b, m, NUM_TOKENS, c.token_dim)
    want = {"link_pos": (2, 28, 3), "link_uv": (2, 28, 2), "link_vel": (2, 28, 3), "wrist_quat": (2, 4),
            "wrist_ang_vel": (2, 3), "joint_pos": (2, 22), "tip_entity_dist": (2, 5), "entity_pos": (2, 3),
            "entity_uv": (2, 2), "entity_lin_vel": (2, 3), "entity_quat": (2, 4), "entity_ang_vel": (2, 3)}  # fmt: skip
    assert {k: tuple(v.shape) for k, v in out["pred"].items()} == {k: (b, m, *s) for k, s in want.items()}
    ref = model.reference(out["pred"])
    assert isinstance(ref, Reference) and ref.batch_shape == (b, m)
    assert np.allclose(ref.wrist_pos, ref.link_pos[..., 0, :])


def test_default_config_is_the_papers():
    c = PredictorConfig()
    assert (c.token_dim, c.hidden_dim, c.history, c.window) == (256, 384, 8, 5)
    assert c.horizons == tuple(range(0, 17, 2)) and NUM_TOKENS == 58


def test_untrained_heads_predict_no_change():
    """Zero-initialised heads: every horizon's prediction is the current state."""
    c = small_config()
    model = FuturePredictor(c)
    inp = random_inputs(c)
    pred = model(inp)["pred"]
    now = model.current_state(inp)
    for k, v in pred.items():
        want = now[k][:, None].expand_as(v)
        if k.endswith("quat"):
            want = quat_normalize(want)
        assert torch.allclose(v, want, atol=1e-6), k


def test_wrong_history_length_is_one_line():
    c = small_config()
    inp = random_inputs(c)
    inp["link_pos"] = inp["link_pos"][:, 1:]
    with pytest.raises(ValueError, match="expected 3 frames"):
        FuturePredictor(c)(inp)


# ------------------------------------------------------------------------------------ tokenizer


def test_window_gathering_inside_and_at_borders():
    grid, image = (6, 8), (48, 64)  # 8 px cells
    # centre of cell (row 3, col 4): the window is rows 1..5, cols 2..6, offsets 0 at the centre cell
    flat, off = window_indices(torch.tensor([[36.0, 28.0]]), grid=grid, image_size=image, window=5)
    rows, cols = flat[0] // 8, flat[0] % 8
    assert sorted(set(rows.tolist())) == [1, 2, 3, 4, 5] and sorted(set(cols.tolist())) == [2, 3, 4, 5, 6]
    centre = (rows == 3) & (cols == 4)
    assert torch.allclose(off[0][centre], torch.zeros(1, 2), atol=1e-6)
    # top-left corner and beyond the image: the window slides inwards and stays 5×5 inside the grid
    for uv in ([0.0, 0.0], [-20.0, -5.0], [63.9, 47.9], [200.0, 100.0]):
        flat, off = window_indices(torch.tensor([uv]), grid=grid, image_size=image, window=5)
        rows, cols = flat[0] // 8, flat[0] % 8
        assert flat.shape == (1, 25) and len(set(flat[0].tolist())) == 25
        assert rows.min() >= 0 and rows.max() <= 5 and cols.min() >= 0 and cols.max() <= 7
        # the offsets are the true (patch centre − uv) in cells
        want_u = cols.float() + 0.5 - uv[0] / 8
        assert torch.allclose(off[0][:, 0], want_u, atol=1e-5)
    # a grid smaller than the window: the window is the whole grid
    flat, _ = window_indices(torch.tensor([[5.0, 5.0]]), grid=(3, 2), image_size=(24, 16), window=5)
    assert sorted(flat[0].tolist()) == list(range(6))


@pytest.mark.parametrize("num_valid", [0, 1, 3])
def test_type_masked_pooling(num_valid):
    b, t, e, d = 2, 1, 3, 4
    tokens = torch.arange(b * t * e * d, dtype=torch.float32).reshape(b, t, e, d)
    valid = torch.zeros(b, e, dtype=torch.bool)
    valid[:, :num_valid] = True
    types = torch.zeros(b, e, dtype=torch.long)  # every slot a tool
    pooled = masked_type_pool(tokens, valid, types, 0)
    if num_valid == 0:
        assert torch.equal(pooled, torch.zeros(b, t, d))
    else:
        assert torch.allclose(pooled, tokens[:, :, :num_valid].mean(dim=2))
    # no object among them: the object token is zeros
    assert torch.equal(masked_type_pool(tokens, valid, types, 1), torch.zeros(b, t, d))


def test_invalid_entity_slots_do_not_change_the_tokens():
    c = small_config()
    model = FuturePredictor(c).eval()
    inp = random_inputs(c)
    z = model.tokenizer(inp)
    inp2 = dict(inp)
    inp2["entity_pos"] = inp["entity_pos"].clone()
    inp2["entity_pos"][:, :, 2] += 5.0  # slot 2 is invalid
    inp2["entity_bps"] = inp["entity_bps"].clone()
    inp2["entity_bps"][:, 2] = 9.0
    assert torch.allclose(model.tokenizer(inp2), z)


def test_link_tokens_see_only_their_window():
    """Changing features far from every projected link leaves the link tokens unchanged."""
    c = small_config(feature_grid=(12, 12), image_size=(96, 96))
    model = FuturePredictor(c).eval()
    inp = random_inputs(c)
    inp["link_uv"] = torch.full_like(inp["link_uv"], 10.0)  # every link in the top-left corner
    z = model.tokenizer(inp)[:, :, :56]
    inp["features"] = inp["features"].clone()
    inp["features"][..., 8:, 8:] += 3.0  # bottom-right cells, outside every 5×5 window
    assert torch.allclose(model.tokenizer(inp)[:, :, :56], z, atol=1e-6)


# ---------------------------------------------------------------------------------- transformer


def test_blocks_with_zero_gates_are_the_identity():
    block = HorizonBlock(16, 4, 2.0)
    y, memory, cond = torch.randn(2, 3, 5, 16), torch.randn(2, 7, 16), torch.randn(3, 16)
    assert torch.equal(block(y, memory, cond), y)
    torch.nn.init.normal_(block.modulation[-1].weight)
    assert not torch.allclose(block(y, memory, cond), y)


def test_invalid_memory_frames_are_ignored():
    c = small_config()
    model = FuturePredictor(c).eval()
    for block in model.transformer.blocks:  # open the gates so the memory matters
        torch.nn.init.normal_(block.modulation[-1].weight, std=0.5)
    tokens = torch.randn(2, c.num_frames, NUM_TOKENS, c.token_dim)
    valid = torch.tensor([[False, True, True], [True, True, True]])
    z = model.transformer(tokens, valid)
    tokens2 = tokens.clone()
    tokens2[0, 0] += 10.0
    z2 = model.transformer(tokens2, valid)
    assert torch.allclose(z2[0], z[0], atol=1e-5) and torch.allclose(z2[1], z[1])
    tokens2[1, 0] += 10.0
    assert not torch.allclose(model.transformer(tokens2, valid)[1], z[1])


def test_horizon_changes_the_prediction():
    c = small_config()
    model = FuturePredictor(c).eval()
    for block in model.transformer.blocks:
        torch.nn.init.normal_(block.modulation[-1].weight, std=0.5)
    z = model.transformer(torch.randn(1, c.num_frames, NUM_TOKENS, c.token_dim).expand(1, -1, -1, -1))
    # the three horizons start from the same tokens and differ only by frame embedding and condition
    assert not torch.allclose(z[0, 0], z[0, 1]) and not torch.allclose(z[0, 1], z[0, 2])


# ----------------------------------------------------------------------------------------- loss


def test_quaternion_loss_is_sign_invariant():
    q = quat_normalize(torch.randn(4, 3, 2, 4))
    p = quat_normalize(q + 0.05 * torch.randn_like(q))
    assert torch.allclose(quat_difference(p, q), quat_difference(p, -q))
    assert torch.allclose(quat_difference(p, 3.0 * q), quat_difference(p, q), atol=1e-6)  # normalised
    assert torch.allclose(quat_difference(q, -q), torch.zeros_like(q), atol=1e-6)


def test_loss_is_zero_at_the_truth_and_grows_with_error():
    c = small_config()
    model = FuturePredictor(c)
    out = model(random_inputs(c))
    exact, logs = predictor_loss(out, targets_from(out["pred"]), model.heads, c)
    assert logs["loss/state"] == pytest.approx(0.0, abs=1e-7) and logs["loss/target"] == pytest.approx(0.0, abs=1e-6)
    wrong, _ = predictor_loss(out, targets_from(out["pred"], noise=0.01), model.heads, c)
    assert float(wrong.detach()) > float(exact.detach())
    # flipping the sign of every target quaternion changes nothing
    tg = targets_from(out["pred"], noise=0.01)
    tg_flipped = {**tg, "wrist_quat": -tg["wrist_quat"], "entity_quat": -tg["entity_quat"]}
    assert float(predictor_loss(out, tg_flipped, model.heads, c)[0].detach()) == pytest.approx(
        float(wrong.detach()), rel=1e-6
    )


def test_masked_horizons_do_not_count():
    c = small_config()
    model = FuturePredictor(c)
    out = model(random_inputs(c))
    tg = targets_from(out["pred"])
    tg["link_pos"] = tg["link_pos"].clone()
    tg["link_pos"][:, 2] += 1.0  # a far-off truth at the last horizon ...
    tg["future_mask"][:, 2] = False  # ... which lies past the demo's end
    _, logs = predictor_loss(out, tg, model.heads, c)
    assert logs["state/link_x"] == pytest.approx(0.0, abs=1e-7)


def test_loss_backpropagates_to_every_parameter():
    c = small_config()
    model = FuturePredictor(c)
    for block in model.transformer.blocks:
        torch.nn.init.normal_(block.modulation[-1].weight, std=0.1)
    for head in (model.heads.link, model.heads.wrist, model.heads.hand, model.heads.scene, model.tokenizer.film):
        torch.nn.init.normal_(head[-1].weight, std=0.1)  # zero-initialised layers pass no gradient back
    for layer in (model.tokenizer.link_attn_out, model.tokenizer.anchor_visual):
        torch.nn.init.normal_(layer.weight, std=0.1)
    out = model(random_inputs(c))
    loss, _ = predictor_loss(out, targets_from(out["pred"], noise=0.05), model.heads, c)
    loss.backward()
    dead = [n for n, p in model.named_parameters() if p.grad is None or not torch.any(p.grad != 0)]
    assert not dead, dead


# ------------------------------------------------------------------------------------ checkpoint


def test_save_load_gives_identical_outputs(tmp_path):
    c = small_config()
    model = FuturePredictor(c)
    for block in model.transformer.blocks:
        torch.nn.init.normal_(block.modulation[-1].weight, std=0.1)
    torch.nn.init.normal_(model.heads.link[-1].weight, std=0.1)
    model.heads.set_scales({name: torch.full((3,), 0.02 * (i + 1)) for i, name in enumerate(
        ["link_pos", "link_uv", "link_vel", "wrist_rot", "wrist_ang_vel", "joint_pos", "tip_entity_dist",
         "entity_pos", "entity_uv", "entity_lin_vel", "entity_rot", "entity_ang_vel"])})  # fmt: skip
    model.eval()
    inp = random_inputs(c)
    save_predictor(model, tmp_path / "p", meta={"step": 7})
    loaded, meta = load_predictor(tmp_path / "p")
    assert meta["step"] == 7 and loaded.config == c
    a, b = model(inp), loaded(inp)
    for k in a["pred"]:
        assert torch.equal(a["pred"][k], b["pred"][k]), k
    assert torch.equal(a["z_hat"], b["z_hat"])


def test_broken_checkpoints_give_one_line(tmp_path):
    c = small_config()
    save_predictor(FuturePredictor(c), tmp_path / "p")
    (tmp_path / "p" / "model.safetensors").write_bytes(b"garbage")
    with pytest.raises(PredictorCheckpointError) as info:
        load_predictor(tmp_path / "p")
    assert "model.safetensors" in str(info.value) and "\n" not in str(info.value)
    with pytest.raises(PredictorCheckpointError, match="missing"):
        load_predictor(tmp_path / "nothing")


def test_window_attention_equals_the_direct_form():
    """The dense-matmul window attention = gathering each window's keys/values W_kv(V_i + ρ(offset))."""
    c = small_config(feature_grid=(7, 9), image_size=(56, 72))
    tok = FuturePredictor(c).tokenizer.eval()
    g = torch.Generator().manual_seed(5)
    b, t, links, d = 2, 3, 56, c.token_dim
    q = torch.randn(b, t, links, d, generator=g)
    patches = torch.randn(b, t, 63, d, generator=g)
    uv = torch.rand(b, t, links, 2, generator=g) * torch.tensor([80.0, 64.0]) - 4.0  # some beyond the border
    flat, offset = window_indices(uv, grid=c.feature_grid, image_size=c.image_size, window=c.window)
    fast = tok.window_attention(q, patches, flat, offset)
    # direct form
    from dexfuture.models.predictor.embeddings import fourier_features

    kv = tok.link_attn_kv(patches)
    kv = torch.stack([kv[i, j][flat[i, j]] for i in range(b) for j in range(t)]).reshape(b, t, links, 25, 2 * d)
    kv = kv + tok.offset_proj(fourier_features(offset / c.window, c.fourier_bands))
    k, v = kv.chunk(2, dim=-1)
    h, dh = c.tokenizer_heads, d // c.tokenizer_heads
    qh = q.reshape(b, t, links, 1, h, dh)
    w = ((qh * k.reshape(b, t, links, 25, h, dh)).sum(-1) * dh**-0.5).softmax(dim=3)[..., None]
    direct = (w * v.reshape(b, t, links, 25, h, dh)).sum(3).reshape(b, t, links, d)
    assert torch.allclose(fast, direct, atol=1e-5), (fast - direct).abs().max()


@pytest.mark.parametrize("name", ["foldA", "foldB"])
def test_bundled_predictors_load_and_predict(name):
    """The shipped predictors (bf16 weights) rebuild alone, record what they trained on, and predict finite
    futures for inputs of the real shapes (EfficientNet-Lite0 grid, 4 entity slots of 16 anchors)."""
    from dexfuture.assets import bundled_predictor, bundled_predictors

    assert name in bundled_predictors()
    model, meta = load_predictor(bundled_predictor(name))
    c = model.config
    assert (c.encoder, c.feature_dim, c.feature_grid, c.horizons) == ("efficientnet_lite0", 112, (14, 14),
                                                                     tuple(range(0, 17, 2)))  # fmt: skip
    assert len(meta["tasks"]) == 4 and all(s % 5 != 4 for seeds in meta["train_seeds"].values() for s in seeds)
    inp = random_inputs(c, b=2)
    inp["entity_valid"] = torch.tensor([[True, True, False, False]] * 2)
    inp["entity_type"] = torch.tensor([[0, 1, 0, 0]] * 2)
    with torch.no_grad():
        pred = model(inp)["pred"]
    assert all(torch.isfinite(v).all() for v in pred.values())


def test_untrained_vision_model_equals_its_no_vision_ablation():
    """Vision enters the tokens through zero-initialised projections: before training the visual
    features change nothing, and the state pathway is the no-vision model's (same seed, same weights)."""
    c = small_config()
    torch.manual_seed(0)
    vision = FuturePredictor(c)
    torch.manual_seed(0)
    blind = FuturePredictor(dataclasses.replace(c, use_vision=False))
    shared = blind.state_dict()
    missing = vision.load_state_dict(shared, strict=False).missing_keys
    assert missing and all(k.startswith("tokenizer.") for k in missing)
    inputs = random_inputs(c)
    a = vision(inputs)["pred"]["link_pos"]
    inputs["features"] = inputs["features"] * 10.0 + 3.0
    b = vision(inputs)["pred"]["link_pos"]
    torch.testing.assert_close(a, b)
    torch.testing.assert_close(a, blind(inputs)["pred"]["link_pos"])


def test_vision_dropout_drops_whole_windows_in_training_only():
    c = small_config(vision_dropout=0.5)
    model = FuturePredictor(c)
    for layer in (model.tokenizer.link_attn_out, model.tokenizer.anchor_visual):
        torch.nn.init.normal_(layer.weight, std=0.1)
    blind = FuturePredictor(dataclasses.replace(c, use_vision=False))
    blind.load_state_dict(model.state_dict(), strict=False)
    inputs = random_inputs(c, b=16)
    model.train()
    torch.manual_seed(0)
    tokens = model.tokenizer(inputs)
    without = blind.tokenizer(inputs)
    same = torch.isclose(tokens, without, atol=1e-6).flatten(1).all(1)  # windows seen without vision
    assert 0 < int(same.sum()) < 16
    model.eval()
    assert not torch.isclose(model.tokenizer(inputs), without, atol=1e-6).flatten(1).all(1).any()
    with pytest.raises(ValueError, match="vision_dropout"):
        small_config(vision_dropout=1.0)


def test_the_task_clock_starts_silent_then_tells_the_start_from_later_and_saturates():
    """With ``clock_steps`` the model reads the control steps since the task began: zero-initialised, so an
    untrained clock equals the clock-free model; once trained, step 0 and step 20 differ, and every step
    past ``clock_steps`` reads as ``clock_steps``. A clocked model without the step is one clear error."""
    c = small_config()
    torch.manual_seed(0)
    plain = FuturePredictor(c)
    torch.manual_seed(0)
    clocked = FuturePredictor(dataclasses.replace(c, clock_steps=32))
    missing = clocked.load_state_dict(plain.state_dict(), strict=False).missing_keys
    assert missing and all(k.startswith("transformer.clock.") for k in missing)
    inputs = random_inputs(c, b=4)
    out = lambda step: clocked({**inputs, "task_step": torch.full((4,), float(step))})["pred"]["link_pos"]  # noqa: E731
    torch.testing.assert_close(out(0), plain(inputs)["pred"]["link_pos"])
    torch.testing.assert_close(out(20), out(0))
    with torch.no_grad():  # "trained": every zero-initialised layer (clock, gates, heads) made live
        for param in clocked.parameters():
            if not torch.any(param != 0):
                param.normal_(std=0.05)
    assert (out(20) - out(0)).abs().max() > 1e-4
    torch.testing.assert_close(out(32), out(500))
    with pytest.raises(ValueError, match="task clock.*lack task_step"):
        clocked(inputs)


# ----------------------------------------------------------------------------------------- horizon subsets


def test_a_horizon_subset_equals_those_horizons_of_the_full_pass():
    c = small_config(horizons=(0, 2, 4, 6))
    model = FuturePredictor(c).eval()
    for block in model.transformer.blocks:  # open the gates so every sub-layer matters
        torch.nn.init.normal_(block.modulation[-1].weight, std=0.5)
    for head in (model.heads.link, model.heads.scene, model.heads.hand, model.heads.wrist):
        torch.nn.init.normal_(head[-1].weight, std=0.1)
    model.heads.set_scales({n: torch.tensor([0.01, 0.02, 0.03, 0.04]) for n in SCALE_NAMES})
    inputs = random_inputs(c)
    with torch.no_grad():
        full = model(inputs)
        tg = targets_from(full["pred"], noise=0.01)
        for ids in (torch.tensor([1, 3]), torch.tensor([0, 2])):
            part = model({**inputs, "horizon_ids": ids})
            assert torch.equal(full["horizon_ids"], torch.arange(4)) and torch.equal(part["horizon_ids"], ids)
            assert torch.allclose(part["z_hat"], full["z_hat"][:, ids], atol=1e-5)
            for k, v in part["pred"].items():
                assert v.shape[1] == 2 and torch.allclose(v, full["pred"][k][:, ids], atol=1e-5), k
            # the subset's loss (targets over the whole schedule) = the loss of a model whose schedule is
            # just those horizons, with those horizons' scales
            sub_c = dataclasses.replace(c, horizons=tuple(c.horizons[int(i)] for i in ids))
            sub_heads = FuturePredictor(sub_c).heads
            sub_heads.set_scales({n: model.heads.scale(n)[ids] for n in SCALE_NAMES})
            _, logs = predictor_loss(part, tg, model.heads, c)
            sub_out = {**part, "horizon_ids": None}
            _, ref = predictor_loss(sub_out, {k: v[:, ids] for k, v in tg.items()}, sub_heads, sub_c)
            assert logs.keys() == ref.keys() and ("loss/latent" in logs) == (0 in ids.tolist())
            for k in ref:
                assert logs[k] == pytest.approx(ref[k], rel=1e-5), k


def test_fp32_attention_kernel_equals_the_matmul_form():
    from dexfuture.models.predictor.transformer import _attention

    g = torch.Generator().manual_seed(0)
    q, k, v = (torch.randn(2, n, 16, generator=g) for n in (7, 11, 11))
    mask = torch.ones(2, 11, dtype=torch.bool)
    mask[0, :4] = False
    fast = _attention(q, k, v, 4, mask)  # fp32: scaled_dot_product_attention
    ref = _attention(q.double(), k.double(), v.double(), 4, mask)  # other dtypes: the explicit matmuls
    assert torch.allclose(fast.double(), ref, atol=1e-5)
    k2 = k.clone()
    k2[0, :4] += 100.0  # masked keys change nothing
    assert torch.allclose(_attention(q, k2, v, 4, mask)[0], fast[0], atol=1e-5)
