"""Non-learned forecasters a learned future-state predictor must beat (rows of Table 2).

- :class:`Stationary`: nothing moves (x_{t+h} = x_t, uv_{t+h} = uv_t). The floor.
- :class:`ConstantVelocity`: every point keeps the finite-difference velocity of the last two history
  frames, x_t + h·(x_t − x_{t−1}) (velocity 0 where frame t − 1 is before the episode start).
- :class:`NearestNeighbour`: the future displacements of the most similar training window, added to the
  current positions (the "closest training window's future").

All three project their 3D forecast into the image with the camera of the *current* frame t: they cannot
know how the egocentric camera will move, so when it does, their uv error includes that motion (the true
``link_uv`` of frame t + h uses the camera at t + h). Positions are in metres, world frame; horizons are
control steps (= frames at 60 Hz).
"""

from __future__ import annotations

from collections.abc import Iterable, Sequence

import numpy as np

from dexfuture.data.io import DemoDataset
from dexfuture.eval.predictor.runner import (
    DEFAULT_HISTORY,
    DEFAULT_HORIZONS,
    DEFAULT_STRIDE,
    iter_window_batches,
)
from dexfuture.sim.camera import project_points

CAMERA_FIELDS = ("cam_intrinsics", "cam_extrinsics")


def project_current_camera(points_world: np.ndarray, batch: dict[str, np.ndarray]) -> np.ndarray:
    """Project per-window world points (N, ..., 3) m with each window's camera at frame t → (N, ..., 2) px.

    Uses ``hist/cam_intrinsics[:, -1]`` (N, 3, 3) and ``hist/cam_extrinsics[:, -1]`` (N, 4, 4) (world →
    camera, OpenCV) through :func:`dexfuture.sim.camera.project_points`, one window at a time."""
    intrinsics, extrinsics = batch["hist/cam_intrinsics"][:, -1], batch["hist/cam_extrinsics"][:, -1]
    points_world = np.asarray(points_world, dtype=np.float64)
    out = np.empty((*points_world.shape[:-1], 2))
    for i in range(points_world.shape[0]):
        out[i] = project_points(points_world[i], intrinsics[i].astype(np.float64), extrinsics[i].astype(np.float64))
    return out


def _per_window(mask: np.ndarray, ndim: int) -> np.ndarray:
    """(N,) → (N, 1, ..., 1) broadcastable against an (N, ...) array of ``ndim`` dims."""
    return np.asarray(mask).reshape(-1, *([1] * (ndim - 1)))


def last_step_velocity(hist_pos: np.ndarray, hist_mask: np.ndarray) -> np.ndarray:
    """Finite-difference velocity per control step x_t − x_{t−1} of history positions (N, K+1, ...) →
    (N, ...) m/step; 0 where frame t − 1 is not in the episode (``hist_mask[:, -2]`` False) or K = 0."""
    hist_pos = np.asarray(hist_pos, dtype=np.float64)
    if hist_pos.shape[1] < 2:
        return np.zeros_like(hist_pos[:, -1])
    valid = _per_window(np.asarray(hist_mask, bool)[:, -2], hist_pos.ndim - 1)
    return np.where(valid, hist_pos[:, -1] - hist_pos[:, -2], 0.0)


def history_velocity(hist_pos: np.ndarray, hist_mask: np.ndarray) -> np.ndarray:
    """Mean velocity per control step over the valid history, (x_t − x_{t−j}) / j with t − j the earliest
    frame inside the episode; (N, K+1, ...) → (N, ...) m/step, 0 where only frame t is valid."""
    hist_pos = np.asarray(hist_pos, dtype=np.float64)
    mask = np.asarray(hist_mask, bool)
    first = np.argmax(mask, axis=1)  # earliest valid history index (the mask is False only at the start)
    lag = _per_window((hist_pos.shape[1] - 1 - first).astype(np.float64), hist_pos.ndim - 1)
    earliest = hist_pos[np.arange(len(first)), first]
    return np.where(lag > 0, (hist_pos[:, -1] - earliest) / np.maximum(lag, 1.0), 0.0)


def _horizon_steps(batch: dict[str, np.ndarray]) -> np.ndarray:
    return np.asarray(batch["horizons"], dtype=np.float64).reshape(-1)


class Stationary:
    """Zero motion: every link (and entity) stays where it is at frame t, in 3D and in the image."""

    def __init__(self, *, entities: bool = True, name: str = "stationary") -> None:
        self.name = name
        self.entities = entities
        self._keys = ("link_pos", "link_uv", *(("entity_pos", "entity_uv") if entities else ()))
        self.fields: tuple[str, ...] = self._keys

    def predict(self, batch: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
        """``link_pos`` (N, M, 2, 28, 3) m, ``link_uv`` (N, M, 2, 28, 2) px (and ``entity_*``): frame t repeated."""
        m = len(_horizon_steps(batch))
        return {key: np.repeat(np.asarray(batch[f"hist/{key}"][:, -1:], np.float64), m, axis=1) for key in self._keys}


class ConstantVelocity:
    """Constant-velocity extrapolation x_{t+h} = x_t + h·(x_t − x_{t−1}) of links (and entities), projected
    with the current camera. Exact on straight-line constant-speed motion (once t ≥ 1)."""

    def __init__(self, *, entities: bool = True, name: str = "constant velocity") -> None:
        self.name = name
        self.entities = entities
        self.fields: tuple[str, ...] = ("link_pos", *(("entity_pos",) if entities else ()), *CAMERA_FIELDS)

    def predict(self, batch: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
        """``link_pos`` (N, M, 2, 28, 3) m, ``link_uv`` (N, M, 2, 28, 2) px (and ``entity_*`` (N, M, E, ·))."""
        h = _horizon_steps(batch)
        out = {}
        for what in ("link", *(("entity",) if self.entities else ())):
            hist_pos = np.asarray(batch[f"hist/{what}_pos"], dtype=np.float64)
            vel = last_step_velocity(hist_pos, batch["hist_mask"])  # (N, ..., 3) m/step
            steps = h.reshape(1, -1, *([1] * (vel.ndim - 1)))
            pos = hist_pos[:, -1][:, None] + steps * vel[:, None]
            out[f"{what}_pos"], out[f"{what}_uv"] = pos, project_current_camera(pos, batch)
        return out


# ---- nearest neighbour --------------------------------------------------------------------------

KEY_BLOCKS = ("links_rel_wrist", "link_vel_last", "link_vel_history", "wrist_to_entity", "entity_vel_history")


def window_key_blocks(batch: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
    """Frame-invariant description of each window's current state → block name → (N, D_block) float64.

    Translation invariant (nothing depends on where in the world the scene is) but kept in world axes
    (gravity and the table plane matter for what happens next):

    - ``links_rel_wrist``: the 56 link positions at t minus the right wrist (link 0 of hand 0), m;
    - ``link_vel_last``: per-link velocity x_t − x_{t−1}, m/step (0 at an episode start);
    - ``link_vel_history``: per-link mean velocity over the valid history, m/step;
    - ``wrist_to_entity`` (with ``hist/entity_pos``): entity positions at t minus each wrist (2 × E × 3), m;
    - ``entity_vel_history``: per-entity mean velocity over the history, m/step.

    Entity blocks are 0 in slots ``entity_valid`` (N, E) marks empty.
    """
    n = batch["hist/link_pos"].shape[0]
    hist_links = np.asarray(batch["hist/link_pos"], dtype=np.float64).reshape(n, -1, 2, 28, 3)
    mask = batch["hist_mask"]
    now = hist_links[:, -1]
    wrists = now[:, :, 0]  # (N, 2, 3)
    blocks = {
        "links_rel_wrist": (now - wrists[:, :1, None]).reshape(n, -1),
        "link_vel_last": last_step_velocity(hist_links, mask).reshape(n, -1),
        "link_vel_history": history_velocity(hist_links, mask).reshape(n, -1),
    }
    if "hist/entity_pos" in batch:
        hist_ent = np.asarray(batch["hist/entity_pos"], dtype=np.float64)  # (N, K+1, E, 3)
        valid = np.asarray(batch.get("entity_valid", np.ones((n, hist_ent.shape[2]))), bool)
        offsets = hist_ent[:, -1][:, None] - wrists[:, :, None]  # (N, 2, E, 3)
        blocks["wrist_to_entity"] = np.where(valid[:, None, :, None], offsets, 0.0).reshape(n, -1)
        ent_vel = history_velocity(hist_ent, mask)
        blocks["entity_vel_history"] = np.where(valid[:, :, None], ent_vel, 0.0).reshape(n, -1)
    return blocks


class NearestNeighbour:
    """Retrieval baseline: the future displacements of the k nearest training windows, added to the
    current positions; uv by projecting with the current camera.

    Key (:func:`window_key_blocks`): each dimension standardised by the bank's mean and std (dimensions
    with no spread, like the right wrist relative to itself, drop out), then each block scaled by
    1/sqrt(its live dimension count), so every block weighs the same in the Euclidean distance and the 168
    link coordinates do not drown the 12 wrist-to-entity offsets. Search: exact brute force in float64,
    chunked. Value: link_pos_{t+h} − link_pos_t (M, 2, 28, 3) and entity_pos_{t+h} − entity_pos_t (M, E, 3)
    for every fitted horizon, with the training window's future mask; with k > 1 the displacements are
    averaged over the neighbours whose t + h is inside their episode (over all k if none is). Windows
    near a training episode's end stay in the bank, so with k = 1 a window that is in the bank gets its
    own future back exactly (the positions are stored as read and differenced in float64 at query time).

    The bank must come from other episodes than those evaluated, or the baseline reads the answer:
    fit on the train split, evaluate on held-out episodes.
    """

    def __init__(self, *, k: int = 1, entities: bool = True, name: str = "nearest neighbour") -> None:
        if k < 1:
            raise ValueError(f"k must be >= 1, got {k}")
        self.k = int(k)
        self.name = name
        self.entities = entities
        entity_fields = ("entity_pos", "entity_valid") if entities else ()
        self.fields: tuple[str, ...] = ("link_pos", *CAMERA_FIELDS, *entity_fields)
        self.history: int | None = None
        self.horizons: tuple[int, ...] | None = None
        self._keys: np.ndarray | None = None

    @property
    def _parts(self) -> tuple[str, ...]:
        return ("link", "entity") if self.entities else ("link",)

    # -- bank

    def fit(
        self,
        dataset: DemoDataset,
        episodes: Iterable[int],
        *,
        history: int = DEFAULT_HISTORY,
        horizons: Sequence[int] = DEFAULT_HORIZONS,
        stride: int = DEFAULT_STRIDE,
        batch_size: int = 256,
    ) -> NearestNeighbour:
        """Build the bank from the windows t = 0, stride, ... of ``episodes`` (their futures at ``horizons``
        are read here, and only here). Returns self."""
        fields = [f for f in self.fields if f not in CAMERA_FIELDS and f in dataset.fields]
        keys: list[dict[str, np.ndarray]] = []
        now: dict[str, list[np.ndarray]] = {p: [] for p in self._parts}
        future: dict[str, list[np.ndarray]] = {p: [] for p in self._parts}
        masks: list[np.ndarray] = []
        for batch in iter_window_batches(dataset, episodes, history=history, horizons=horizons, stride=stride,
                                         fields=fields, batch_size=batch_size):  # fmt: skip
            keys.append(window_key_blocks(batch))
            for p in self._parts:
                now[p].append(batch[f"hist/{p}_pos"][:, -1])  # as stored (float32)
                future[p].append(batch[f"future/{p}_pos"])
            masks.append(batch["future_mask"])
        if not keys:
            raise ValueError("no training window to build the nearest-neighbour bank from")
        raw = {b: np.concatenate([k[b] for k in keys]) for b in KEY_BLOCKS if b in keys[0]}
        self._fit_scaling(raw)
        self._keys = self._scaled(raw)
        self._key_sq = np.einsum("ij,ij->i", self._keys, self._keys)
        self._now = {p: np.concatenate(v) for p, v in now.items()}
        self._future = {p: np.concatenate(v) for p, v in future.items()}
        self._future_mask = np.concatenate(masks)
        self.history, self.horizons = int(history), tuple(int(h) for h in horizons)
        return self

    @property
    def bank_size(self) -> int:
        return 0 if self._keys is None else len(self._keys)

    def _fit_scaling(self, raw: dict[str, np.ndarray]) -> None:
        self._mean: dict[str, np.ndarray] = {}
        self._scale: dict[str, np.ndarray] = {}
        for name, x in raw.items():
            std = x.std(axis=0)
            alive = std > 1e-9 * max(1.0, float(np.abs(x).max(initial=0.0)))
            weight = 1.0 / np.sqrt(max(1, int(alive.sum())))
            self._mean[name] = x.mean(axis=0)
            self._scale[name] = np.where(alive, weight / np.where(alive, std, 1.0), 0.0)

    def _scaled(self, raw: dict[str, np.ndarray]) -> np.ndarray:
        return np.concatenate([(raw[b] - self._mean[b]) * self._scale[b] for b in self._mean], axis=1)

    # -- query

    def neighbours(self, keys: np.ndarray, chunk_entries: int = 1 << 24) -> np.ndarray:
        """Bank indices (Q, k) of the k nearest bank keys of scaled query keys (Q, D), nearest first (exact)."""
        if self._keys is None:
            raise RuntimeError(f"{self.name}: call fit(...) first")
        k = min(self.k, len(self._keys))
        rows = max(1, chunk_entries // len(self._keys))
        out = np.empty((len(keys), k), dtype=np.int64)
        for lo in range(0, len(keys), rows):
            q = keys[lo : lo + rows]
            d2 = np.einsum("ij,ij->i", q, q)[:, None] + self._key_sq[None, :] - 2.0 * q @ self._keys.T
            if k < d2.shape[1]:
                part = np.argpartition(d2, k - 1, axis=1)[:, :k]
            else:
                part = np.tile(np.arange(k), (len(q), 1))
            order = np.argsort(np.take_along_axis(d2, part, axis=1), axis=1, kind="stable")
            out[lo : lo + rows] = np.take_along_axis(part, order, axis=1)
        return out

    def _retrieve(self, part: str, idx: np.ndarray, cols: list[int]) -> np.ndarray:
        """Mean displacement (Q, M, ...) m of ``part`` ("link" / "entity") over the neighbours ``idx`` (Q, k)
        at the bank's horizon columns ``cols``."""
        now = self._now[part][idx].astype(np.float64)  # (Q, k, ...)
        disp = self._future[part][idx][:, :, cols].astype(np.float64) - now[:, :, None]  # (Q, k, M, ...)
        w = self._future_mask[idx][:, :, cols].astype(np.float64)  # (Q, k, M)
        w = np.where(w.sum(axis=1, keepdims=True) > 0, w, 1.0)  # no neighbour inside its episode: use all
        w = w.reshape(*w.shape, *([1] * (disp.ndim - 3)))
        return (disp * w).sum(axis=1) / w.sum(axis=1)

    def predict(self, batch: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
        """Current positions + retrieved displacements: ``link_pos`` (N, M, 2, 28, 3) m, ``link_uv`` px, and
        ``entity_*`` when built with entities. The batch's horizons must be among the fitted ones and its
        history length must be the fitted one (the velocity keys depend on it)."""
        if self._keys is None:
            raise RuntimeError(f"{self.name}: call fit(...) before predict")
        k1 = batch["hist/link_pos"].shape[1]
        if k1 != self.history + 1:
            raise ValueError(f"{self.name}: fitted with history {self.history}, batch has {k1 - 1}")
        horizons = [int(h) for h in np.asarray(batch["horizons"]).reshape(-1)]
        missing = sorted(set(horizons) - set(self.horizons))
        if missing:
            raise ValueError(f"{self.name}: horizons {missing} not in the bank (fitted {self.horizons})")
        cols = [self.horizons.index(h) for h in horizons]
        blocks = window_key_blocks(batch)
        idx = self.neighbours(self._scaled({b: blocks[b] for b in self._mean}))
        out = {}
        for p in self._parts:
            pos = np.asarray(batch[f"hist/{p}_pos"][:, -1], np.float64)[:, None] + self._retrieve(p, idx, cols)
            out[f"{p}_pos"], out[f"{p}_uv"] = pos, project_current_camera(pos, batch)
        return out
