"""The structured hand–tool–object state the world model reads and predicts, as one flat feature vector.

Per sample, in this order (hand axis (right, left); entity axis = each hand's entity: tool, object):

- 2 hand tokens, 57 features each: wrist position (3, m, world), wrist quaternion (4, xyzw), wrist linear
  (3, m/s) and angular (3, rad/s) velocity, 22 joint angles (rad), 22 joint velocities (rad/s);
- 56 link tokens, 6 features each: link position (3, m, world) and linear velocity (3, m/s);
- 2 entity tokens, 13 features each: position (3), quaternion (4, xyzw), linear and angular velocity (3 + 3).

476 features. The model reads them as 14 tokens (:data:`TOKEN_GROUPS`): per hand one hand token (the wrist's
and joints' features with the palm link's), one token per finger (index, middle, pinky, ring: 5 links × 6)
and one for the thumb (7 links × 6); one token per entity. The planner's action is not part of the state:
with the planner's action space
(:func:`dexfuture.control.planned.planner_env_config`: wrist goal relative to the current pose, absolute
finger targets, no smoothing) the state and the action determine the next state up to contacts.
"""

from __future__ import annotations

from collections.abc import Mapping

import numpy as np
import torch

NUM_HANDS, NUM_LINKS, NUM_JOINTS = 2, 28, 22
HAND_FEATURES = (("wrist_pos", 3), ("wrist_quat", 4), ("wrist_lin_vel", 3), ("wrist_ang_vel", 3),
                 ("joint_pos", NUM_JOINTS), ("joint_vel", NUM_JOINTS))  # fmt: skip
LINK_FEATURES = (("link_pos", 3), ("link_vel", 3))
ENTITY_FEATURES = (("entity_pos", 3), ("entity_quat", 4), ("entity_lin_vel", 3), ("entity_ang_vel", 3))
HAND_DIM = sum(d for _, d in HAND_FEATURES)  # 57
LINK_DIM = sum(d for _, d in LINK_FEATURES)  # 6
ENTITY_DIM = sum(d for _, d in ENTITY_FEATURES)  # 13
HANDS_END = NUM_HANDS * HAND_DIM
LINKS_END = HANDS_END + NUM_HANDS * NUM_LINKS * LINK_DIM
STATE_DIM = LINKS_END + NUM_HANDS * ENTITY_DIM  # 476
#: fields the flat state is made of (the dataset's / :class:`~dexfuture.targets.LiveState`'s names, entity
#: fields per hand)
STATE_FIELDS = tuple(n for n, _ in HAND_FEATURES + LINK_FEATURES + ENTITY_FEATURES)


def _offsets() -> dict[str, np.ndarray]:
    """Indices into the flat state of every field, shaped like the field: ``{"link_pos": (2, 28, 3), ...}``."""
    out: dict[str, np.ndarray] = {}
    for base, count, features, width in ((0, NUM_HANDS, HAND_FEATURES, HAND_DIM),
                                         (HANDS_END, NUM_HANDS * NUM_LINKS, LINK_FEATURES, LINK_DIM),
                                         (LINKS_END, NUM_HANDS, ENTITY_FEATURES, ENTITY_DIM)):  # fmt: skip
        start = 0
        for name, d in features:
            idx = base + np.arange(count)[:, None] * width + start + np.arange(d)[None]
            out[name] = idx.reshape(NUM_HANDS, NUM_LINKS, d) if count == NUM_HANDS * NUM_LINKS else idx
            start += d
    return out


FIELD_INDEX = _offsets()
#: flat indices of the four quaternions (2 wrists, 2 entities), ``(4, 4)``
QUAT_INDEX = np.concatenate([FIELD_INDEX["wrist_quat"], FIELD_INDEX["entity_quat"]])
#: flat indices of the positions (wrists, links, entities): what a scene offset shifts
POSITION_INDEX = np.concatenate([FIELD_INDEX["wrist_pos"].reshape(-1), FIELD_INDEX["link_pos"].reshape(-1),
                                 FIELD_INDEX["entity_pos"].reshape(-1)])  # fmt: skip


def flatten_state(fields: Mapping[str, np.ndarray]) -> np.ndarray:
    """``{field: (..., *shape)}`` (hand-indexed entity fields, as :class:`LiveState`) → ``(..., 476)`` float32."""
    missing = [n for n in STATE_FIELDS if n not in fields]
    if missing:
        raise KeyError(f"world-model state: missing fields {missing}")
    batch = np.asarray(fields["wrist_pos"]).shape[:-2]
    out = np.zeros((*batch, STATE_DIM), np.float32)
    for name in STATE_FIELDS:
        out[..., FIELD_INDEX[name]] = np.asarray(fields[name], np.float32)
    return out


def unflatten_state(state: np.ndarray | torch.Tensor) -> dict:
    """``(..., 476)`` → ``{field: (..., *shape)}`` (views or gathered copies; numpy or torch alike)."""
    return {name: state[..., torch.as_tensor(idx) if torch.is_tensor(state) else idx]
            for name, idx in FIELD_INDEX.items()}  # fmt: skip


def normalise_quaternions(state: torch.Tensor) -> torch.Tensor:
    """The state with its four quaternions scaled to unit length (a predicted state drifts off it)."""
    idx = torch.as_tensor(QUAT_INDEX, device=state.device)
    q = state[..., idx]
    q = q / q.norm(dim=-1, keepdim=True).clamp_min(1e-6)
    out = state.clone()
    out[..., idx] = q
    return out


def align_quaternion_signs(state: np.ndarray, reference: np.ndarray) -> np.ndarray:
    """``state (..., 476)`` with each quaternion negated where it points away from ``reference``'s (q and −q are
    one rotation: a delta between them must not be a sign flip)."""
    out = np.array(state, copy=True)
    q, r = out[..., QUAT_INDEX], reference[..., QUAT_INDEX]
    flip = (q * r).sum(-1, keepdims=True) < 0
    out[..., QUAT_INDEX] = np.where(flip, -q, q)
    return out


def _token_groups() -> dict[str, np.ndarray]:
    """Flat-state indices of every token, by token kind: ``{kind: (num_tokens, features)}``."""
    link = FIELD_INDEX["link_pos"], FIELD_INDEX["link_vel"]  # (2, 28, 3) each

    def links(h: int, ids: range) -> np.ndarray:  # per link: position then velocity
        return np.concatenate([np.concatenate([link[0][h, i], link[1][h, i]]) for i in ids])

    hand = np.stack([np.concatenate([np.arange(h * HAND_DIM, (h + 1) * HAND_DIM), links(h, range(1))])
                     for h in range(NUM_HANDS)])  # fmt: skip
    finger = np.stack([links(h, range(1 + 5 * f, 6 + 5 * f)) for h in range(NUM_HANDS) for f in range(4)])
    thumb = np.stack([links(h, range(21, 28)) for h in range(NUM_HANDS)])
    entity = LINKS_END + np.arange(NUM_HANDS * ENTITY_DIM).reshape(NUM_HANDS, ENTITY_DIM)
    return {"hand": hand, "finger": finger, "thumb": thumb, "entity": entity}


#: the 14 tokens: hand (2, 63), finger (8, 30) (hand-major: right index, middle, pinky, ring, then left), thumb
#: (2, 42), entity (2, 13) — together every flat index exactly once
TOKEN_GROUPS = _token_groups()
NUM_TOKENS = sum(len(g) for g in TOKEN_GROUPS.values())
_ORDER = np.concatenate([g.reshape(-1) for g in TOKEN_GROUPS.values()])
if sorted(_ORDER.tolist()) != list(range(STATE_DIM)):
    raise AssertionError("world-model tokens must cover the flat state exactly once")
#: where each flat feature sits in the concatenation of the token groups' features (their inverse order)
TOKEN_INVERSE = np.argsort(_ORDER)
