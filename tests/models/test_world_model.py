"""The world model: token layout, the untrained model is copy-last-state, zero gates are the identity,
save → load gives identical outputs, and bad checkpoint folders give one line."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch

from dexfuture.models.world_model import (
    STATE_DIM,
    WorldModel,
    WorldModelCheckpointError,
    WorldModelConfig,
    flatten_state,
    load_world_model,
    save_world_model,
    unflatten_state,
)  # fmt: skip
from dexfuture.models.world_model.model import ActionBlock
from dexfuture.models.world_model.state import FIELD_INDEX, NUM_TOKENS, TOKEN_GROUPS
from dexfuture.targets import STATE_FIELD_SHAPES


def random_state(b: int, seed: int = 0) -> torch.Tensor:
    rng = np.random.default_rng(seed)
    shapes = {**{k: STATE_FIELD_SHAPES[k] for k in FIELD_INDEX if k in STATE_FIELD_SHAPES}, "joint_vel": (2, 22)}
    fields = {k: rng.normal(size=(b, *shapes[k])) for k in FIELD_INDEX}
    for q in ("wrist_quat", "entity_quat"):
        fields[q] /= np.linalg.norm(fields[q], axis=-1, keepdims=True)
    return torch.from_numpy(flatten_state(fields))


def trained_like(seed: int = 0) -> WorldModel:
    """A model with every weight random (so outputs depend on all of them, gates included)."""
    torch.manual_seed(seed)
    model = WorldModel(WorldModelConfig(hidden_dim=32, num_layers=2, num_heads=4))
    with torch.no_grad():
        for p in model.parameters():
            p.normal_(0, 0.1)
    model.set_normalisation(torch.zeros(STATE_DIM), torch.ones(STATE_DIM), torch.full((STATE_DIM,), 0.01))
    return model.eval()


def test_layout_covers_the_flat_state_and_round_trips():
    assert NUM_TOKENS == 14 and sum(g.size for g in TOKEN_GROUPS.values()) == STATE_DIM == 476
    assert {k: v.shape for k, v in TOKEN_GROUPS.items()} == {"hand": (2, 63), "finger": (8, 30), "thumb": (2, 42),
                                                             "entity": (2, 13)}  # fmt: skip
    state = random_state(3)
    fields = unflatten_state(state.numpy())
    assert fields["link_pos"].shape == (3, 2, 28, 3) and fields["joint_vel"].shape == (3, 2, 22)
    np.testing.assert_array_equal(flatten_state(fields), state.numpy())
    with pytest.raises(KeyError, match="missing fields"):
        flatten_state({"wrist_pos": np.zeros((2, 3))})


def test_an_untrained_model_predicts_that_nothing_moves():
    model = WorldModel(WorldModelConfig(hidden_dim=32, num_layers=2))
    state = random_state(4)
    out = model(state, torch.rand(4, 56) * 2 - 1)
    torch.testing.assert_close(out, state, atol=1e-6, rtol=0)
    assert model.rollout(state, torch.zeros(4, 5, 56)).shape == (4, 5, STATE_DIM)


def test_zero_gates_make_a_block_the_identity():
    block = ActionBlock(32, 4, 4.0)
    with torch.no_grad():
        for name, p in block.named_parameters():
            if not name.startswith("modulation"):
                p.normal_()
    x = torch.randn(3, 14, 32)
    torch.testing.assert_close(block(x, torch.randn(3, 32)), x)


def test_the_action_changes_the_prediction():
    model = trained_like()
    state = random_state(2)
    a, b = model(state, torch.zeros(2, 56)), model(state, torch.ones(2, 56))
    assert (a - b).abs().max() > 1e-4
    q = unflatten_state(a)["wrist_quat"]
    torch.testing.assert_close(q.norm(dim=-1), torch.ones(2, 2))


def test_save_load_identical_and_one_line_errors(tmp_path):
    model = trained_like(1)
    state, action = random_state(3, seed=5), torch.rand(3, 56)
    path = save_world_model(model, tmp_path / "wm", meta={"note": "test"})
    loaded, meta = load_world_model(path)
    assert meta["note"] == "test" and loaded.config == model.config
    torch.testing.assert_close(loaded(state, action), model(state, action), atol=0, rtol=0)

    (tmp_path / "empty").mkdir()
    with pytest.raises(WorldModelCheckpointError, match="config.json: missing"):
        load_world_model(tmp_path / "empty")
    cfg = json.loads((path / "config.json").read_text())
    (path / "config.json").write_text(json.dumps({**cfg, "format": "something-else"}))
    with pytest.raises(WorldModelCheckpointError, match="format 'something-else'"):
        load_world_model(path)
    (path / "config.json").write_text(json.dumps({**cfg, "config": {**cfg["config"], "hidden_dim": 64}}))
    with pytest.raises(WorldModelCheckpointError) as err:  # weights of another width
        load_world_model(path)
    assert "\n" not in str(err.value) and "model.safetensors" in str(err.value)
    (path / "config.json").write_text(json.dumps(cfg))
    (path / "model.safetensors").write_bytes(b"broken")
    with pytest.raises(WorldModelCheckpointError, match="sha256 differs"):
        load_world_model(path)
