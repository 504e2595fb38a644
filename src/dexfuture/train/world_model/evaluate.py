"""How far the world model's open-loop rollouts drift from recorded ones, beside copying the last state."""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
import torch

from dexfuture.geometry.rotations import quat_angle_between
from dexfuture.models.world_model import WorldModel, unflatten_state
from dexfuture.models.world_model.state import FIELD_INDEX
from dexfuture.train.world_model.data import TransitionWindows


def _errors(pred: np.ndarray, true: np.ndarray) -> dict[str, float]:
    """Mean errors between states ``(B, 476)``: links / wrists / entities in cm, entity rotation and joints
    in degrees."""
    p, t = unflatten_state(pred), unflatten_state(true)
    return {
        "link_cm": float(100 * np.linalg.norm(p["link_pos"] - t["link_pos"], axis=-1).mean()),
        "wrist_cm": float(100 * np.linalg.norm(p["wrist_pos"] - t["wrist_pos"], axis=-1).mean()),
        "entity_cm": float(100 * np.linalg.norm(p["entity_pos"] - t["entity_pos"], axis=-1).mean()),
        "entity_deg": float(np.rad2deg(quat_angle_between(p["entity_quat"], t["entity_quat"])).mean()),
        "joint_deg": float(np.rad2deg(np.abs(p["joint_pos"] - t["joint_pos"])).mean()),
    }


def constant_velocity(state: np.ndarray, seconds: float) -> np.ndarray:
    """``state (B, 476)`` with every position (wrists, links, entities) and joint angle moved on by its velocity
    for ``seconds`` (orientations and velocities held)."""
    out = np.array(state, copy=True)
    for pos, vel in (("wrist_pos", "wrist_lin_vel"), ("link_pos", "link_vel"), ("entity_pos", "entity_lin_vel"),
                     ("joint_pos", "joint_vel")):  # fmt: skip
        out[..., FIELD_INDEX[pos]] += seconds * state[..., FIELD_INDEX[vel]]
    return out


@torch.no_grad()
def rollout_errors(model: WorldModel, windows: TransitionWindows, *, horizons: Sequence[int] = (1, 16),
                   num_windows: int = 512, seed: int = 0, dt: float = 1 / 60) -> list[dict]:  # fmt: skip
    """Open-loop rollouts of the recorded actions from ``num_windows`` random windows (a fixed draw per
    ``seed``) → rows ``{model: "world_model" | "copy_last" | "constant_velocity", horizon, windows, link_cm,
    ...}``: the model's predicted state ``h`` steps ahead against the recorded one, the start state held
    still, and the start state's velocities held for ``h`` steps of ``dt`` s."""
    if max(horizons) > windows.unroll:
        raise ValueError(f"rollout_errors: horizon {max(horizons)} > the windows' {windows.unroll} steps")
    ids = windows.sample(num_windows, np.random.default_rng(seed))
    batch = windows.batch(ids)
    was_training = model.training
    model.eval()
    pred = model.rollout(batch["state"], batch["actions"][:, : max(horizons)]).numpy()
    model.train(was_training)
    start, true = batch["state"].numpy(), batch["next_states"].numpy()
    rows = []
    for h in horizons:
        guesses = (("world_model", pred[:, h - 1]), ("copy_last", start),
                   ("constant_velocity", constant_velocity(start, h * dt)))  # fmt: skip
        for name, guess in guesses:
            rows.append({"model": name, "horizon": int(h), "windows": int(num_windows),
                         **_errors(guess, true[:, h - 1])})
    return rows


def format_rollout_errors(rows: Sequence[dict]) -> str:
    """Markdown table of :func:`rollout_errors`' rows."""
    cols = ("link_cm", "wrist_cm", "entity_cm", "entity_deg", "joint_deg")
    lines = ["| model | horizon | " + " | ".join(cols) + " |", "|---|---:|" + "---:|" * len(cols)]
    for r in rows:
        lines.append(f"| {r['model']} | {r['horizon']} | " + " | ".join(f"{r[c]:.3f}" for c in cols) + " |")
    return "\n".join(lines)
