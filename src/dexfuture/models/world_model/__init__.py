"""DexWM-style action-conditioned world model over the structured state (the planning baseline)."""

from dexfuture.models.world_model.checkpoint import (
    WorldModelCheckpointError,
    load_world_model,
    resolve_world_model_dir,
    save_world_model,
)
from dexfuture.models.world_model.model import ACTION_DIM, WorldModel, WorldModelConfig
from dexfuture.models.world_model.state import STATE_DIM, STATE_FIELDS, flatten_state, unflatten_state

__all__ = ["ACTION_DIM", "STATE_DIM", "STATE_FIELDS", "WorldModel", "WorldModelCheckpointError", "WorldModelConfig",
           "flatten_state", "load_world_model", "resolve_world_model_dir", "save_world_model", "unflatten_state"]
