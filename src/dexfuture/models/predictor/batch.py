"""What the predictor reads from a dataset window and what it is supervised with.

A window of :meth:`dexfuture.data.io.DemoDataset.window` (``hist/<f>`` (K+1, ...), ``future/<f>`` (M, ...),
episode fields) becomes the model's ``inputs`` (the frame fields by their dataset name with a (B, T) prefix,
plus ``features (B, T, C, h, w)`` from the feature cache and ``frame_valid (B, T)``) and its ``targets``
(B, M, ...) with the entity fields gathered per hand (right → the tool's slot, left → the object's).
"""

from __future__ import annotations

import torch

#: dataset frame fields of the history the model reads
HISTORY_FIELDS = (
    "link_pos", "link_vel", "link_uv", "wrist_quat", "wrist_ang_vel", "joint_pos", "tip_entity_dist",
    "entity_pos", "entity_quat", "entity_lin_vel", "entity_ang_vel", "entity_uv", "anchor_pos", "anchor_uv",
)  # fmt: skip
#: episode fields
EPISODE_FIELDS = ("entity_valid", "entity_type", "entity_bps")
#: dataset frame fields of the future it is supervised with
FUTURE_FIELDS = (
    "link_pos", "link_vel", "link_uv", "wrist_pos", "wrist_quat", "wrist_lin_vel", "wrist_ang_vel", "joint_pos",
    "tip_entity_dist", "entity_pos", "entity_quat", "entity_lin_vel", "entity_ang_vel", "entity_uv",
)  # fmt: skip
ENTITY_FRAME_FIELDS = ("entity_pos", "entity_quat", "entity_lin_vel", "entity_ang_vel", "entity_uv")
#: every dataset field a training window needs
WINDOW_FIELDS = tuple(dict.fromkeys(HISTORY_FIELDS + FUTURE_FIELDS + EPISODE_FIELDS))


def gather_hand_entities(x: torch.Tensor, entity_of_hand: tuple[int, int], slot_axis: int) -> torch.Tensor:
    """(..., E, d) entity-slot field → (..., 2, d) per hand (right → slot entity_of_hand[0], left → [1])."""
    idx = torch.tensor(entity_of_hand, device=x.device)
    return x.index_select(slot_axis, idx)


def model_inputs(batch: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
    """Collated window batch (``hist/<f>``, episode fields, ``features``, ``hist_mask``) → model inputs."""
    inputs = {f: batch[f"hist/{f}"].float() for f in HISTORY_FIELDS}
    for f in EPISODE_FIELDS:
        inputs[f] = batch[f]
    inputs["entity_bps"] = inputs["entity_bps"].float()
    if "features" in batch:
        inputs["features"] = batch["features"]
    if "hist_mask" in batch:
        inputs["frame_valid"] = batch["hist_mask"].bool()
    if "t" in batch:  # the window's current frame = control steps since the task began
        inputs["task_step"] = torch.as_tensor(batch["t"]).float()
    return inputs


def model_targets(batch: dict[str, torch.Tensor], entity_of_hand: tuple[int, int]) -> dict[str, torch.Tensor]:
    """Future fields (B, M, ...) with entity fields per hand (B, M, 2, ...); ``future_mask`` (B, M)."""
    targets = {}
    for f in FUTURE_FIELDS:
        x = batch[f"future/{f}"].float()
        targets[f] = gather_hand_entities(x, entity_of_hand, 2) if f in ENTITY_FRAME_FIELDS else x
    targets["future_mask"] = batch["future_mask"].bool()
    return targets
