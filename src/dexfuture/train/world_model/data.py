"""Recorded transitions as training windows: a start state, the next L actions and the L states they led to."""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
import torch

from dexfuture.data.io import DemoDataset
from dexfuture.models.world_model import STATE_DIM, flatten_state
from dexfuture.models.world_model.state import QUAT_INDEX
from dexfuture.targets import LiveState

_FRAME_FIELDS = (*LiveState.fields(), "joint_pos", "joint_vel", "action", "action_valid")


def episode_states(frames: dict) -> np.ndarray:
    """A recorded episode's frames → world-model states ``(T, 476)``, every quaternion sign-continuous in time
    (q and −q are one rotation: consecutive states must not differ by a sign flip)."""
    live = LiveState.from_frames(frames).to_dict()  # entity fields gathered per hand (tool, object)
    states = flatten_state({**live, "joint_pos": frames["joint_pos"], "joint_vel": frames["joint_vel"]})
    q = states[:, QUAT_INDEX]  # (T, 4, 4)
    flips = np.concatenate([np.zeros((1, q.shape[1]), bool), (q[1:] * q[:-1]).sum(-1) < 0])
    sign = np.where(np.cumsum(flips, axis=0) % 2 == 1, -1.0, 1.0).astype(np.float32)
    states[:, QUAT_INDEX] = q * sign[..., None]
    return states


def split_by_source_seed(dataset: DemoDataset, episodes: Sequence[int], val_fraction: float) -> tuple[list, list]:
    """(train, validation) episode indices: the validation rollouts are those of the highest ``val_fraction``
    of each task's source demo seeds, so no demo has rollouts on both sides."""
    by_task: dict[str, set[int]] = {}
    for e in episodes:
        ep = dataset.episodes[e]
        by_task.setdefault(ep["task"], set()).add(int(ep.get("seed", -1)))
    held = set()
    for task, seeds in by_task.items():
        k = int(round(len(seeds) * val_fraction))
        held |= {(task, s) for s in sorted(seeds)[len(seeds) - k :]}
    train = [e for e in episodes if (dataset.episodes[e]["task"], int(dataset.episodes[e].get("seed", -1))) not in held]
    val = [e for e in episodes if e not in set(train)]
    return train, val


class TransitionWindows:
    """Every window of ``unroll`` consecutive actions in the given episodes of one or more recorded datasets.

    ``batch(ids)`` → ``state (B, 476)``, ``actions (B, L, 56)``, ``next_states (B, L, 476)`` (torch float32)."""

    def __init__(self, sources: Sequence[tuple[DemoDataset, Sequence[int]]], unroll: int):
        if unroll < 1:
            raise ValueError(f"unroll: expected ≥ 1 steps, got {unroll}")
        self.unroll = unroll
        self.states: list[np.ndarray] = []
        self.actions: list[np.ndarray] = []
        self.tasks: list[str] = []
        for dataset, episodes in sources:
            if "action" not in dataset.frame_fields:
                raise ValueError(f"{dataset.path}: no 'action' field (record transitions with "
                                 "`dexfuture data record-transitions`)")  # fmt: skip
            for e in episodes:
                frames = dataset.episode(e, fields=list(_FRAME_FIELDS))
                valid = np.asarray(frames["action_valid"], bool)
                t = int(valid.sum()) + 1  # frames with an action, and the state the last one led to
                if t - 1 < unroll:
                    continue
                self.states.append(episode_states({k: v[:t] for k, v in frames.items()}))
                self.actions.append(np.asarray(frames["action"][: t - 1], np.float32))
                self.tasks.append(dataset.episodes[e]["task"])
        starts = [np.arange(len(a) - unroll + 1) for a in self.actions]
        self.index = np.concatenate([np.stack([np.full(len(s), i), s], 1) for i, s in enumerate(starts)]) if starts \
            else np.zeros((0, 2), np.int64)  # fmt: skip

    def __len__(self) -> int:
        return len(self.index)

    @property
    def num_transitions(self) -> int:
        return int(sum(len(a) for a in self.actions))

    def sample(self, batch_size: int, rng: np.random.Generator) -> np.ndarray:
        if not len(self):
            raise ValueError("no transition windows (episodes shorter than the unroll?)")
        return rng.integers(0, len(self), size=batch_size)

    def batch(self, ids: np.ndarray) -> dict[str, torch.Tensor]:
        rows = self.index[ids]
        l = self.unroll
        state = np.stack([self.states[e][t] for e, t in rows])
        actions = np.stack([self.actions[e][t : t + l] for e, t in rows])
        nxt = np.stack([self.states[e][t + 1 : t + 1 + l] for e, t in rows])
        return {"state": torch.from_numpy(state), "actions": torch.from_numpy(actions),
                "next_states": torch.from_numpy(nxt)}  # fmt: skip

    def normalisation(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(state mean, state std, one-step change std), each ``(476,)``, over every transition."""
        states = np.concatenate(self.states)
        deltas = np.concatenate([s[1:] - s[:-1] for s in self.states])
        std = np.maximum(states.std(0), 1e-3)
        delta_std = np.maximum(deltas.std(0), 1e-5)
        if states.shape[1] != STATE_DIM:
            raise AssertionError(states.shape)
        return states.mean(0), std, delta_std
