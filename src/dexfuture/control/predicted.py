"""DexFuture's target source: the future-state predictor, refreshed every S control steps (paper §3.4,
Algorithm 3; DESIGN §9).

Each control step the env's view brings the newest egocentric frame and structured scene frame of every
env (histories of K + 1, oldest first). The source keeps a ring of frozen-encoder features aligned with
the env's frame ring, encoding each frame once and only when a prediction needs it. Every ``S`` steps
(and at an episode start) it runs the predictor on the envs that are due, batched, and stores the
decoded future references at the predictor's horizons h ∈ H, counted from that refresh. In between, the
reference for the view's target frame is interpolated between the two neighbouring horizons (linear for
vectors, slerp for quaternions; clamped to [h_0, h_max]); the env builds the 900-D target from it against
the live state, as for every source.

One predictor for every task, or a mapping task → predictor (the paper's protocol: each task answered
by a predictor that never saw it). All predictors must read the same history length, horizons, frame
size and encoder.

What the predictor looks at is its ``observations``: :class:`LiveObservations` (default) — the env's live
scene frames and the frames it renders from the rollout (stage 2 of the paper's policy training, and
deployment) — or :class:`DemoObservations` — the recorded demo's own frames and cached features at the
env's frame (stage 1: "offline demo RGB"; nothing rendered or encoded).
"""

from __future__ import annotations

import time
from collections.abc import Callable, Mapping, Sequence
from concurrent.futures import Future, ThreadPoolExecutor
from dataclasses import asdict, dataclass

import numpy as np
import torch

from dexfuture.data.io import DemoDataset
from dexfuture.geometry.rotations import quat_slerp
from dexfuture.models.encoders import FeatureStore, FrozenEncoder, make_encoder
from dexfuture.models.precision import resolve_precision
from dexfuture.models.predictor.batch import EPISODE_FIELDS, HISTORY_FIELDS, model_inputs
from dexfuture.models.predictor.config import PredictorConfig
from dexfuture.models.predictor.model import FuturePredictor
from dexfuture.target_source import SourceNeeds, TargetView
from dexfuture.targets import Reference

QUAT_FIELDS = ("wrist_quat", "entity_quat")
#: which fold predictor answers a task: one that never trained on it, or one that trained on other demos of it
PREDICTOR_ROLES = ("unseen", "seen")


def route_predictors(
    folds: Sequence[tuple[FuturePredictor, Mapping]], tasks: Sequence[str], role: str
) -> dict[str, FuturePredictor]:
    """{task: the first fold predictor that did not (``unseen``) / did (``seen``) train on it}; a task no fold
    answers is an error."""
    out = {}
    for task in tasks:
        for model, meta in folds:
            if (task in meta.get("tasks", [])) == (role == "seen"):
                out[task] = model
                break
        else:
            raise ValueError(f"no predictor has {task!r} {role}: the folds trained on "
                             + "; ".join(", ".join(m.get("tasks", [])) for _, m in folds))  # fmt: skip
    return out


@dataclass
class _PendingFeatures:
    """A window's visual features before encoding (:meth:`LiveObservations.gather`): the ring's features of
    envs ``ids`` (B, K + 1, C, h, w), and the ring slots ``(rows, slots)`` still to encode with their RGB, the
    frame index each holds and its env's episode count (to put each back where it belongs, or drop it)."""

    ids: np.ndarray
    rows: np.ndarray
    slots: np.ndarray
    frames: np.ndarray
    episodes: np.ndarray
    rgb: np.ndarray | None
    feats: np.ndarray
    first: np.ndarray
    encoded: np.ndarray | None = None


@dataclass
class _Forecast:
    """A forecast not yet in place: for envs ``ids``, made from their windows at ``frames`` in their episodes
    ``episodes``; either in the worker (``future``, asynchronous mode, with the window's ``pending`` features)
    or computed and waiting (``ref``, ``forecast_delay``)."""

    ids: np.ndarray
    frames: np.ndarray
    episodes: np.ndarray
    ref: dict[str, np.ndarray] | None = None
    future: Future | None = None
    pending: _PendingFeatures | None = None


class LiveObservations:
    """The predictor's inputs from the env's view: the structured scene frames and the rendered RGB of the
    last K + 1 control steps. Keeps a ring of encoder features aligned with the env's frame ring; a frame
    is encoded once, when the first refresh that reads it comes."""

    def __init__(self, encoder: FrozenEncoder | None = None, encoder_weights: str | None = None) -> None:
        self.encoder = encoder
        self.encoder_weights = encoder_weights
        self.timings = {"encode_s": 0.0}

    def bind(self, config: PredictorConfig, precision: str) -> SourceNeeds:
        self.config, k = config, config.history
        if config.use_vision:
            if self.encoder is None:
                self.encoder = make_encoder(config.encoder, weights=self.encoder_weights, precision=precision)
            got = (self.encoder.feature_dim, tuple(self.encoder.grid))
            if got != (config.feature_dim, tuple(config.feature_grid)):
                raise ValueError(f"encoder {self.encoder.name}: gives {got[0]} × {got[1]}, the predictor reads "
                                 f"{config.feature_dim} × {config.feature_grid}")  # fmt: skip
        self._n = 0
        return SourceNeeds(scene_history=k, rgb=config.use_vision, rgb_history=k if config.use_vision else 0,
                           rgb_size=config.image_size[0])  # fmt: skip

    def _allocate(self, n: int) -> None:
        c, k1 = self.config, self.config.history + 1
        self._n = n
        self._last_frame = np.full(n, -(10**9), np.int64)  # frame of each env's newest ring entry
        self._age = np.zeros(n, np.int64)  # frames seen since the episode started (0 at the start)
        self.episode = np.zeros(n, np.int64)  # episodes each env started (with its frame index, a frame's key)
        self._encoded = np.zeros((n, k1), bool)
        self._feats = np.zeros((n, k1, c.feature_dim, *c.feature_grid), np.float16) if c.use_vision else None

    _STATE = ("_last_frame", "_age", "episode", "_encoded", "_feats")

    def get_state(self) -> dict:
        return {k: np.copy(getattr(self, k)) for k in self._STATE if getattr(self, k, None) is not None}

    def set_state(self, state: dict) -> None:
        self._allocate(len(state["_last_frame"]))
        for k, v in state.items():  # (a state saved before ``episode`` existed keeps zeros: every env in episode 0)
            setattr(self, k, np.array(v, copy=True))

    def advance(self, view: TargetView) -> np.ndarray:
        """Align the ring with the env's frame ring (one slot per control step) → (N,) bool: envs whose
        history restarted (a new episode)."""
        if view.scene_frames is None or (self.config.use_vision and view.rgb is None):
            raise ValueError("predicted: the view lacks the scene frames / RGB this source's needs ask for")
        if self._n != view.num_envs:
            self._allocate(view.num_envs)
        fresh = view.episode_start | (view.frame < self._last_frame)
        moved = np.where(fresh, 0, np.clip(view.frame - self._last_frame, 0, self.config.history + 1))
        for d in np.unique(moved[moved > 0]):
            ids = np.flatnonzero(moved == d)
            self._encoded[ids] = np.roll(self._encoded[ids], -d, axis=1)
            self._encoded[ids, -d:] = False
            if self._feats is not None:
                self._feats[ids] = np.roll(self._feats[ids], -d, axis=1)
        self._age = np.where(fresh, 0, self._age + moved)
        self.episode += fresh
        self._encoded[fresh] = False
        self._last_frame = view.frame.copy()
        return fresh

    def _valid_slots(self, ids: np.ndarray) -> np.ndarray:
        """(B, K + 1) bool: ring slots that hold frames of the running episode (the rest repeat its first)."""
        k1 = self.config.history + 1
        return np.arange(k1)[None] >= (k1 - 1 - np.minimum(self._age[ids], k1 - 1))[:, None]

    def _gather(self, view: TargetView, ids: np.ndarray, valid: np.ndarray) -> _PendingFeatures:
        """What the features of the envs ``ids`` need (main thread: reads the view and the ring): the ring's
        encoded features and the RGB of the frames not encoded yet."""
        k1 = self.config.history + 1
        rows, slots = np.nonzero(valid & ~self._encoded[ids])
        frames = self._last_frame[ids[rows]] - (k1 - 1 - slots)  # the frame each missing slot holds
        rgb = np.ascontiguousarray(view.rgb[ids[rows], slots]) if len(rows) else None
        return _PendingFeatures(ids=ids, rows=rows, slots=slots, frames=frames, episodes=self.episode[ids[rows]],
                                rgb=rgb, feats=self._feats[ids].copy(), first=k1 - valid.sum(1))  # fmt: skip

    def encode(self, pending: _PendingFeatures) -> torch.Tensor:
        """(B, K + 1, C, h, w) features of a gathered window, encoding its missing frames (any thread; touches
        nothing but ``pending``)."""
        out = pending.feats
        if len(pending.rows):
            t0 = time.perf_counter()
            feats = self.encoder(torch.from_numpy(pending.rgb))
            pending.encoded = feats.to(torch.float16).numpy()  # float16, as the training cache stores them
            out[pending.rows, pending.slots] = pending.encoded
            self.timings["encode_s"] += time.perf_counter() - t0
        out = out.copy()
        for b, f in enumerate(pending.first):  # slots before the episode hold its first frame, as the env's ring does
            out[b, :f] = out[b, f]
        return torch.from_numpy(out)

    def store(self, pending: _PendingFeatures) -> None:
        """Keep the frames ``encode`` encoded in the ring (main thread), each where its frame sits now — the
        ring may have moved on since ``_gather`` — unless its episode has ended."""
        if pending.encoded is None:
            return
        k1 = self.config.history + 1
        env = pending.ids[pending.rows]
        slot = k1 - 1 - (self._last_frame[env] - pending.frames)
        keep = (slot >= 0) & (slot < k1) & (self.episode[env] == pending.episodes)
        self._feats[env[keep], slot[keep]] = pending.encoded[keep]
        self._encoded[env[keep], slot[keep]] = True

    def window(self, view: TargetView, ids: np.ndarray) -> dict[str, torch.Tensor]:
        """The collated window batch (dataset key names) of the envs ``ids`` at their current frame, its
        frames encoded (once each)."""
        batch, pending = self.gather(view, ids)
        if pending is not None:
            batch["features"] = self.encode(pending)
            self.store(pending)
        return batch

    def gather(self, view: TargetView, ids: np.ndarray) -> tuple[dict[str, torch.Tensor], _PendingFeatures | None]:
        """The window batch of the envs ``ids`` without its ``features``, and what they need (None without
        vision): ``encode`` then gives them, in whichever thread runs the predictor."""
        valid = self._valid_slots(ids)
        batch = {f"hist/{f}": torch.from_numpy(np.ascontiguousarray(view.scene_frames[f][ids])) for f in HISTORY_FIELDS}
        for f in EPISODE_FIELDS:
            batch[f] = torch.from_numpy(np.ascontiguousarray(view.scene_entities[f][ids]))
        batch["hist_mask"] = torch.from_numpy(valid)
        batch["t"] = torch.from_numpy(view.frame[ids].astype(np.int64))  # the task clock (frame of the state)
        return batch, (self._gather(view, ids, valid) if self.config.use_vision else None)


class DemoObservations:
    """The predictor's inputs from the recorded demo each env replays (``dataset``, the one the env's episodes
    came from): its frames K..0 before the env's frame and their cached ``features`` (the dataset's feature
    cache of the predictor's encoder; not needed by a no-vision predictor). Nothing is rendered or encoded:
    the paper's first policy-training stage ("offline demo RGB")."""

    def __init__(self, dataset: DemoDataset, features: FeatureStore | None = None) -> None:
        self.dataset = dataset
        self.store = features
        self.timings: dict[str, float] = {}

    def bind(self, config: PredictorConfig, precision: str) -> SourceNeeds:
        if config.use_vision and self.store is None:
            raise ValueError(f"predicted: the predictor reads visual features; give the feature cache of "
                             f"{self.dataset.path}")  # fmt: skip
        want = (config.feature_dim, tuple(config.feature_grid))
        if self.store is not None and (self.store.feature_dim, tuple(self.store.grid)) != want:
            raise ValueError(f"{self.dataset.path}: cached features are {self.store.feature_dim} × "
                             f"{self.store.grid}, the predictor reads {want[0]} × {want[1]}")  # fmt: skip
        self.config = config
        return SourceNeeds(demo_episode=True)

    def get_state(self) -> dict:
        return {}

    def set_state(self, state: dict) -> None:
        pass

    def advance(self, view: TargetView) -> np.ndarray:
        if view.demo_episode is None:
            raise ValueError("predicted: the view lacks the demo episode this source's needs ask for")
        return view.episode_start.copy()

    def window(self, view: TargetView, ids: np.ndarray) -> dict[str, torch.Tensor]:
        k = self.config.history
        episodes, frames = view.demo_episode[ids], view.frame[ids]
        items = [self.dataset.window(int(e), int(t), history=k, horizons=(0,), fields=HISTORY_FIELDS + EPISODE_FIELDS)
                 for e, t in zip(episodes, frames)]  # fmt: skip
        batch = {key: torch.from_numpy(np.stack([it[key] for it in items]))
                 for key in items[0] if not key.startswith("future")}  # fmt: skip
        batch["t"] = torch.from_numpy(frames.astype(np.int64))
        if self.config.use_vision:
            rows = self.dataset.history_rows(episodes, frames, k + 1)
            feats = self.store.read(rows.reshape(-1))
            batch["features"] = torch.from_numpy(feats).reshape(len(ids), k + 1, *feats.shape[1:])
        return batch


class PredictedTargets:
    """``PredictedTargets(predictor, refresh_stride=S, observations=LiveObservations())``: see the module
    docstring.

    ``predictor``: a :class:`FuturePredictor`, or {task: FuturePredictor} (every task the env runs must be
    a key). ``encoder`` / ``encoder_weights``: shorthands for ``LiveObservations(encoder, encoder_weights)``
    (the encoder is built from the predictors' config when None; a no-vision predictor needs none).
    ``timings`` holds the seconds spent encoding and predicting, and ``refreshes`` the number of env
    refreshes, since construction. ``on_window``, when set, is called with (env ids, collated input window)
    at every refresh — what the predictor saw (closed-loop training windows record it; without the visual
    ``features`` in the asynchronous mode, where they are encoded in the worker).

    ``asynchronous=True`` (live observations only; going beyond the paper): a refresh never makes the
    control step wait. The due envs' window is taken from the view and handed to a worker thread that
    encodes its new frames and runs the predictor; meanwhile every env keeps following its previous
    prediction (clamped at the last horizon), and an env with none yet (an episode's first steps) holds its
    current state. A finished prediction is put in place at the next step, counted from the frame its
    window was taken at, so the target carries on along the forecast from where it was made. One refresh
    is in flight at a time; envs that fall due meanwhile go in the next. ``staleness`` counts the refreshes
    put in place and the control steps they arrived after their window (sum, max). ``worker_threads`` > 0 sets
    the worker thread's own torch intra-op threads (the control thread keeps its own). Call :meth:`close` when
    done (it also happens at interpreter exit); saving the source's state waits for the refresh in flight.

    ``forecast_delay=D`` (live observations, synchronous): the deterministic twin of the asynchronous mode
    for evaluation — each forecast is computed at once but put in place D control steps after its window
    (an env keeps its previous forecast, or holds, meanwhile; none of its refreshes is due while one
    waits). In a batched evaluation the thread's delay depends on the batch, not on the robot; D set to the
    delay ``benchmarks/control.py`` measures for one env gives the SR a real-time deployment would see.
    """

    name = "predicted"

    def __init__(
        self,
        predictor: FuturePredictor | Mapping[str, FuturePredictor],
        *,
        refresh_stride: int = 4,
        observations: LiveObservations | DemoObservations | None = None,
        encoder: FrozenEncoder | None = None,
        encoder_weights: str | None = None,
        precision: str = "auto",
        asynchronous: bool = False,
        worker_threads: int = 0,
        forecast_delay: int = 0,
    ) -> None:
        if refresh_stride < 1:
            raise ValueError(f"refresh_stride: expected ≥ 1 control steps, got {refresh_stride}")
        self.by_task = dict(predictor) if isinstance(predictor, Mapping) else None
        models = list({id(m): m for m in (self.by_task or {"*": predictor}).values()}.values())
        if not models:
            raise ValueError("predictor: an empty mapping of tasks to predictors")
        c = models[0].config
        for m in models[1:]:
            for key in ("history", "horizons", "image_size", "encoder", "feature_dim", "feature_grid", "use_vision"):
                if getattr(m.config, key) != getattr(c, key):
                    raise ValueError(f"predictor: the predictors differ in {key} ({getattr(m.config, key)} vs "
                                     f"{getattr(c, key)}); one source needs one frame layout")  # fmt: skip
        if c.image_size[0] != c.image_size[1]:
            raise ValueError(f"predictor: trained on {c.image_size} frames; the env renders square frames only")
        self.models = [m.eval() for m in models]
        self.config = c
        self.refresh_stride = int(refresh_stride)
        self.precision = precision = resolve_precision(precision)
        self.horizons = np.asarray(c.horizons, dtype=np.float64)
        self.observations = observations or LiveObservations(encoder, encoder_weights)
        if (asynchronous or forecast_delay) and not isinstance(self.observations, LiveObservations):
            raise ValueError("predicted: the asynchronous mode and forecast delays run on live observations (a "
                             "recorded demo's frames cost nothing to wait for)")  # fmt: skip
        if forecast_delay < 0 or (forecast_delay and asynchronous):
            raise ValueError(f"forecast_delay: expected ≥ 0 control steps, and 0 with asynchronous=True (the "
                             f"thread's own delay), got {forecast_delay}")  # fmt: skip
        self.forecast_delay = int(forecast_delay)
        if worker_threads < 0:
            raise ValueError(f"worker_threads: expected ≥ 0 (0 = torch's default), got {worker_threads}")
        self.worker_threads = int(worker_threads)
        self.needs = self.observations.bind(c, precision)
        self.asynchronous = bool(asynchronous)
        self.predict_s = 0.0
        self.refreshes = 0
        self.staleness = {"refreshes": 0, "steps_sum": 0, "steps_max": 0}
        self.on_window: Callable[[np.ndarray, dict[str, torch.Tensor]], None] | None = None
        self._worker: ThreadPoolExecutor | None = None
        self._job: _Forecast | None = None
        self._n = 0

    @property
    def timings(self) -> dict[str, float]:
        return {"encode_s": self.observations.timings.get("encode_s", 0.0), "predict_s": self.predict_s}

    def _allocate(self, n: int) -> None:
        self._drop_job()
        self._n = n
        self._refresh_frame = np.zeros(n, np.int64)  # frame the stored prediction was made at
        self._has_pred = np.zeros(n, bool)
        self._pred: dict[str, np.ndarray] | None = None  # Reference fields (N, M, ...)
        self._delayed: list[_Forecast] = []  # forecast_delay: computed forecasts waiting to be put in place

    def reset(self, env_ids: np.ndarray, view: TargetView) -> None:
        if self._n != view.num_envs:
            self._allocate(view.num_envs)
        self._has_pred[np.asarray(env_ids, dtype=np.int64)] = False

    def forecast(self, env: int) -> np.ndarray | None:
        """World positions (M, 2, 28, 3) of the hand links at the horizons of env ``env``'s latest refresh (for
        drawing the predicted future); None before its first."""
        if self._n == 0 or not self._has_pred[env] or self._pred is None:
            return None
        return self._pred["link_pos"][env].copy()

    def get_state(self) -> dict:
        """Everything the next references depend on (for an env's exact save / restore): the stored
        predictions, their refresh frames, the observation ring (a refresh in flight is waited for and put in
        place first)."""
        self._collect(wait=True)
        pred = None if self._pred is None else {k: v.copy() for k, v in self._pred.items()}
        return {"refresh_frame": self._refresh_frame.copy(), "has_pred": self._has_pred.copy(), "pred": pred,
                "observations": self.observations.get_state(), "refreshes": self.refreshes,
                "delayed": [asdict(f) for f in self._delayed]}  # fmt: skip

    def set_state(self, state: dict) -> None:
        self._allocate(len(state["refresh_frame"]))
        self._refresh_frame = np.array(state["refresh_frame"], copy=True)
        self._has_pred = np.array(state["has_pred"], copy=True)
        self._pred = None if state["pred"] is None else {k: np.array(v, copy=True) for k, v in state["pred"].items()}
        self.observations.set_state(state["observations"])
        self.refreshes = int(state["refreshes"])
        self._delayed = [_Forecast(**asdict(_Forecast(**f))) for f in state.get("delayed", [])]  # deep copies

    def reference(self, view: TargetView) -> Reference:
        if self._n != view.num_envs:
            self._allocate(view.num_envs)
        self._has_pred[self.observations.advance(view)] = False
        if self.asynchronous:
            self._collect(wait=False, frame=view.frame)
        waiting = self._release_delayed(view.frame) if self.forecast_delay else np.zeros(self._n, bool)
        ids = np.flatnonzero((~self._has_pred | (view.frame - self._refresh_frame >= self.refresh_stride)) & ~waiting)
        if len(ids) and self.asynchronous:
            if self._job is None:  # envs due while a refresh is in flight go in the next one
                self._submit(view, ids)
        elif len(ids):
            window = self.observations.window(view, ids)
            if self.on_window is not None:
                self.on_window(ids, window)
            ref = self._predict(window, None, self._groups(view, ids))
            if self.forecast_delay:
                self._delayed.append(_Forecast(ids, view.frame[ids].copy(), self.observations.episode[ids].copy(), ref))
            else:
                self._install(ids, view.frame[ids], ref)
        if self._pred is None:
            return self._hold(view)
        ref = self._interpolate(view.target_frame - self._refresh_frame)
        if self._has_pred.all():
            return ref
        hold, has = self._hold(view).to_dict(), self._has_pred
        return Reference(**{k: np.where(has.reshape(-1, *([1] * (v.ndim - 1))), v, hold[k])
                            for k, v in ref.to_dict().items()})  # fmt: skip

    # -- refreshes --------------------------------------------------------------------------------------

    @torch.no_grad()
    def _predict(self, window: dict[str, torch.Tensor], pending: _PendingFeatures | None,
                 groups: list[tuple[FuturePredictor, np.ndarray]]) -> dict[str, np.ndarray]:  # fmt: skip
        """Decoded references (B, M, ...) of a window batch (any thread: touches neither the view nor the
        source's stored predictions)."""
        if pending is not None:
            window["features"] = self.observations.encode(pending)
        inputs = model_inputs(window)
        t0 = time.perf_counter()
        out: dict[str, np.ndarray] = {}
        for model, members in groups:
            sub = {k: v[members] for k, v in inputs.items()}
            with torch.autocast("cpu", dtype=torch.bfloat16, enabled=self.precision == "bf16"):
                pred = model(sub)["pred"]
            for k, v in FuturePredictor.reference(pred).to_dict().items():
                out.setdefault(k, np.zeros((len(window["t"]), *v.shape[1:])))[members] = v
        self.predict_s += time.perf_counter() - t0
        return out

    def _install(self, ids: np.ndarray, frames: np.ndarray, ref: dict[str, np.ndarray]) -> None:
        if self._pred is None:
            self._pred = {k: np.zeros((self._n, *v.shape[1:])) for k, v in ref.items()}
        for k, v in ref.items():
            self._pred[k][ids] = v
        self._refresh_frame[ids] = frames
        self._has_pred[ids] = True
        self.refreshes += len(ids)

    def _submit(self, view: TargetView, ids: np.ndarray) -> None:
        """Hand the window of envs ``ids`` to the worker (asynchronous mode)."""
        window, pending = self.observations.gather(view, ids)
        if self.on_window is not None:
            self.on_window(ids, window)
        if self._worker is None:
            init = (lambda: torch.set_num_threads(self.worker_threads)) if self.worker_threads else None
            self._worker = ThreadPoolExecutor(max_workers=1, thread_name_prefix="dexfuture-predictor", initializer=init)
        future = self._worker.submit(self._predict, window, pending, self._groups(view, ids))
        self._job = _Forecast(ids, view.frame[ids].copy(), self.observations.episode[ids].copy(), future=future,
                              pending=pending)  # fmt: skip

    def _collect(self, *, wait: bool, frame: np.ndarray | None = None) -> None:
        """Put the refresh in flight in place if it is done (or ``wait``)."""
        job = self._job
        if job is None or not (wait or job.future.done()):
            return
        self._job = None
        job.ref = job.future.result()
        if job.pending is not None:
            self.observations.store(job.pending)
        self._put_in_place(job, frame)

    def _release_delayed(self, frame: np.ndarray) -> np.ndarray:
        """``forecast_delay``: put in place the waiting forecasts made ``forecast_delay`` steps ago → (N,) bool:
        envs whose forecast still waits."""
        waiting = np.zeros(self._n, bool)
        still = []
        for f in self._delayed:
            same = self.observations.episode[f.ids] == f.episodes  # the rest ended their episode: dropped
            if not same.any():
                continue
            if np.min((frame[f.ids] - f.frames)[same]) >= self.forecast_delay:
                self._put_in_place(f, frame)
            else:
                still.append(f)
                waiting[f.ids[same]] = True
        self._delayed = still
        return waiting

    def _put_in_place(self, f: _Forecast, frame: np.ndarray | None) -> None:
        """A forecast's references, for the envs still in the episode it was made for, counted from the frame
        its window was taken at; ``staleness`` counts how many steps after it (``frame``: now)."""
        keep = self.observations.episode[f.ids] == f.episodes
        if not keep.any():
            return
        self._install(f.ids[keep], f.frames[keep], {k: v[keep] for k, v in f.ref.items()})
        if frame is not None:
            late = frame[f.ids[keep]] - f.frames[keep]
            s = self.staleness
            s["refreshes"] += int(keep.sum())
            s["steps_sum"] += int(late.sum())
            s["steps_max"] = max(s["steps_max"], int(late.max()))

    def _drop_job(self) -> None:
        if getattr(self, "_job", None) is not None:
            self._job.future.cancel()
            try:
                self._job.future.result()
            except Exception:  # noqa: BLE001  (a dropped refresh's failure is of no consequence)
                pass
            self._job = None

    def close(self) -> None:
        """Wait for the refresh in flight, stop the worker thread."""
        self._drop_job()
        if self._worker is not None:
            self._worker.shutdown(wait=True)
            self._worker = None

    def _hold(self, view: TargetView) -> Reference:
        """Every env's current state, at rest: the target of an env the asynchronous mode has no forecast for."""
        live = view.live.to_dict()
        for k in ("wrist_lin_vel", "wrist_ang_vel", "link_vel", "entity_lin_vel", "entity_ang_vel"):
            live[k] = np.zeros_like(live[k])
        now = {k: view.scene_frames[k][:, -1] for k in ("tip_entity_dist", "joint_pos")}
        return Reference(**live, **now)

    def _groups(self, view: TargetView, ids: np.ndarray) -> list[tuple[FuturePredictor, np.ndarray]]:
        """(predictor, positions in ``ids``) of the envs each predictor answers."""
        if self.by_task is None:
            return [(self.models[0], np.arange(len(ids)))]
        tasks = [view.task[i] for i in ids]
        missing = sorted(set(tasks) - set(self.by_task))
        if missing:
            raise ValueError(f"predicted: no predictor for task(s) {missing} (have {sorted(self.by_task)})")
        return [(m, np.flatnonzero([self.by_task[t] is m for t in tasks])) for m in self.models
                if any(self.by_task[t] is m for t in tasks)]  # fmt: skip

    def _interpolate(self, offset: np.ndarray) -> Reference:
        """Reference at ``offset (N,)`` control steps after each env's refresh, between neighbouring horizons."""
        h = self.horizons
        x = np.clip(offset.astype(np.float64), h[0], h[-1])
        if len(h) == 1:
            j, w = np.zeros(len(x), np.int64), np.zeros(len(x))
        else:
            j = np.clip(np.searchsorted(h, x, side="right") - 1, 0, len(h) - 2)
            w = (x - h[j]) / (h[j + 1] - h[j])
        rows = np.arange(len(x))
        j1 = np.minimum(j + 1, len(h) - 1)
        out = {}
        for k, v in self._pred.items():
            a, b = v[rows, j], v[rows, j1]
            t = w.reshape(-1, *([1] * (a.ndim - 1)))
            out[k] = quat_slerp(a, b, t[..., 0]) if k in QUAT_FIELDS else a + t * (b - a)
        return Reference(**out)
