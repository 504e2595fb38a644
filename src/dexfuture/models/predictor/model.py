"""The Future-State Visuomotor Target Predictor F_θ = heads ∘ horizon transformer ∘ structured tokenizer.

It reads cached frozen-encoder features (the encoder itself runs outside, once per frame) and the
structured state of the last K + 1 frames, and returns, for every horizon h of its schedule, the
predicted future tokens Ẑ_{t+h} and their decoded physical states and reference quantities (see
:mod:`~dexfuture.models.predictor.heads`). :meth:`FuturePredictor.reference` turns the latter into the
:class:`~dexfuture.targets.Reference` every target source hands to the shared ``TargetBuilder``.
"""

from __future__ import annotations

import numpy as np
import torch
from torch import nn

from dexfuture.models.predictor.batch import gather_hand_entities
from dexfuture.models.predictor.config import PredictorConfig
from dexfuture.models.predictor.heads import PredictionHeads
from dexfuture.models.predictor.tokenizer import StructuredTokenizer
from dexfuture.models.predictor.transformer import HorizonTransformer
from dexfuture.targets import Reference

HAND_NOW_FIELDS = ("link_pos", "link_uv", "link_vel", "wrist_quat", "wrist_ang_vel", "joint_pos", "tip_entity_dist")
ENTITY_NOW_FIELDS = ("entity_pos", "entity_uv", "entity_lin_vel", "entity_quat", "entity_ang_vel")


class FuturePredictor(nn.Module):
    def __init__(self, config: PredictorConfig):
        super().__init__()
        self.config = config
        self.tokenizer = StructuredTokenizer(config)
        self.transformer = HorizonTransformer(config)
        self.heads = PredictionHeads(config)

    def current_state(self, inputs: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
        """The latest frame's state (B, ...), entity fields per hand (B, 2, ...)."""
        now = {f: inputs[f][:, -1].float() for f in HAND_NOW_FIELDS}
        for f in ENTITY_NOW_FIELDS:
            now[f] = gather_hand_entities(inputs[f][:, -1].float(), self.config.entity_of_hand, 1)
        return now

    def forward(self, inputs: dict[str, torch.Tensor]) -> dict[str, torch.Tensor | dict[str, torch.Tensor]]:
        """inputs: see :meth:`StructuredTokenizer.forward` plus ``wrist_quat``, ``wrist_ang_vel (B, T, 2, ·)``,
        ``joint_pos (B, T, 2, 22)``, ``tip_entity_dist (B, T, 2, 5)``, optional ``frame_valid (B, T)`` and
        ``task_step (B,)`` (control steps since the task began, the current frame's index; a model with a
        clock needs it) and ``horizon_ids (M',)`` (indices into the horizon schedule: only those horizons
        are computed — training draws a few per step; default every horizon).

        Returns ``tokens`` Z (B, T, 58, d), ``z_hat`` Ẑ (B, M, 58, d), ``pred``: {name: (B, M, ...)}
        float32 (:mod:`~dexfuture.models.predictor.heads`) and ``horizon_ids`` (M,) (the schedule's
        indices of the M horizons returned)."""
        t = self.config.num_frames
        if inputs["link_pos"].shape[1] != t:
            raise ValueError(f"inputs: expected {t} frames (history {self.config.history}), "
                             f"got {inputs['link_pos'].shape[1]}")  # fmt: skip
        ids = inputs.get("horizon_ids")
        if ids is None:
            ids = torch.arange(len(self.config.horizons))
        tokens = self.tokenizer(inputs)
        z_hat = self.transformer(tokens, inputs.get("frame_valid"), inputs.get("task_step"), ids)
        pred = self.heads(z_hat, self.current_state(inputs), ids)
        return {"tokens": tokens, "z_hat": z_hat, "pred": pred, "horizon_ids": ids}

    @staticmethod
    def reference(pred: dict[str, torch.Tensor]) -> Reference:
        """Decoded predictions (B, M, ...) → :class:`Reference` with batch (B, M), float64 numpy."""
        p = {k: v.detach().double().cpu().numpy() for k, v in pred.items()}
        return Reference(
            wrist_pos=p["link_pos"][..., 0, :],
            wrist_quat=p["wrist_quat"],
            wrist_lin_vel=p["link_vel"][..., 0, :],
            wrist_ang_vel=p["wrist_ang_vel"],
            link_pos=p["link_pos"],
            link_vel=p["link_vel"],
            entity_pos=p["entity_pos"],
            entity_quat=p["entity_quat"],
            entity_lin_vel=p["entity_lin_vel"],
            entity_ang_vel=p["entity_ang_vel"],
            tip_entity_dist=np.maximum(p["tip_entity_dist"], 0.0),
            joint_pos=p["joint_pos"],
        )
