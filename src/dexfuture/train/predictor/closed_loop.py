"""Closed-loop windows for the predictor (DAgger: Ross, Gordon & Bagnell 2011): the histories the hierarchy
itself produces, labelled with the demo's future.

Demo windows only hold histories that the demo's own motion made. In closed loop the tracker lags the
forecast, the hands reach states no demo shows, and from there a predictor trained on demos alone forecasts
ever less motion until the hands stop (docs/hierarchy.md, session 15's trace). A round of
:func:`collect_closed_loop_windows` rolls the hierarchy — a low level (the PD drives, or a policy) following
the current predictor's targets, judged time-aligned — on training demos and records the predictor's input
window at every refresh, exactly as the predictor saw it. :class:`ClosedLoopWindows` labels each with the
demo's frames at the aligned pointer's frame + h (the frame of the demo that the live state is at, by the
env's progress pointer; ``EnvConfig.judge_timing = "aligned"``), so the predictor learns to lead the hands
back onto the demo's motion and pace from where the closed loop put them. :class:`MixedWindows` draws a
share of every batch from them and the rest from the demo windows.

A round's windows are one ``.npz`` (the window fields with a leading window axis, plus ``episode``,
``judged_frame``, ``t``), written atomically, beside a ``.json`` that says which predictor, low level and
demos made them.
"""

from __future__ import annotations

import json
import logging
import zipfile
from collections.abc import Mapping, Sequence
from dataclasses import replace
from pathlib import Path

import numpy as np
import torch

from dexfuture.atomic import write_text_atomic
from dexfuture.control.predicted import PredictedTargets
from dexfuture.data.io import DemoDataset
from dexfuture.models.predictor.batch import EPISODE_FIELDS, FUTURE_FIELDS, HISTORY_FIELDS
from dexfuture.sim.env import EnvConfig, EpisodeData, TrackingEnv
from dexfuture.spec.layout import ACTION_DIM
from dexfuture.train.predictor.data import PredictorWindows

log = logging.getLogger(__name__)

#: keys of a recorded window (the predictor's input window, dataset key names) besides ``features``
RECORD_KEYS = tuple(f"hist/{f}" for f in HISTORY_FIELDS) + EPISODE_FIELDS + ("hist_mask", "t")
#: what each window is labelled from
LABEL_KEYS = ("episode", "judged_frame")


def collect_closed_loop_windows(
    dataset: DemoDataset,
    episodes: Sequence[int],
    source: PredictedTargets,
    env_config: EnvConfig,
    *,
    policy=None,
    max_steps: int | None = None,
) -> dict[str, np.ndarray]:
    """Roll the hierarchy once over each of ``episodes`` (dataset indices, one env each, from frame 0) and
    return the predictor's input window at every refresh of every running episode, with the dataset
    ``episode`` and the aligned pointer's ``judged_frame`` it is labelled from.

    ``source``: the predicted-target source (its predictors are the ones being improved); ``policy``: the
    low level (anything with ``act(obs, deterministic=True)``), None = the PD drives following the target
    (action 0). The env is ``env_config`` with one env per episode, no random start and time-aligned
    judging. ``max_steps``: stop the loop there (default: until every episode has ended)."""
    episodes = [int(e) for e in episodes]
    if not episodes:
        raise ValueError(f"{dataset.path}: no episodes to roll out for closed-loop windows")
    n = len(episodes)
    env = TrackingEnv([EpisodeData.from_dataset(dataset, e) for e in episodes],
                      replace(env_config, num_envs=n, random_start=False, judge_timing="aligned"), source)  # fmt: skip
    active = np.ones(n, bool)
    in_loop = False
    parts: list[dict[str, np.ndarray]] = []

    def record(ids: np.ndarray, window: Mapping[str, torch.Tensor]) -> None:
        # a window of an episode that ended this step and restarted (steps 0 inside the loop) is not one
        keep = active[ids] & ~(in_loop & (env.steps[ids] == 0))
        if not keep.any():
            return
        part = {k: np.asarray(v)[keep] for k, v in window.items()}
        part["episode"] = np.asarray([episodes[i] for i in ids[keep]], dtype=np.int64)
        part["judged_frame"] = env.judged_frame[ids[keep]].astype(np.int64)
        parts.append(part)

    saved, source.on_window = source.on_window, record
    try:
        obs = env.reset(episodes=np.arange(n))
        in_loop = True
        steps = 0
        while active.any() and (max_steps is None or steps < max_steps):
            if policy is None:
                action = np.zeros((n, ACTION_DIM))
            else:
                action = policy.act({k: torch.from_numpy(v) for k, v in obs.items()}, deterministic=True).numpy()
            obs, _, terminated, truncated, _ = env.step(action)
            active &= ~(terminated | truncated)
            steps += 1
            if steps % 50 == 0:
                log.info("closed-loop windows: step %d, %d of %d episodes running, %d windows", steps,
                         int(active.sum()), n, sum(len(p["t"]) for p in parts))  # fmt: skip
    finally:
        source.on_window = saved
        env.close()
    return {k: np.concatenate([p[k] for p in parts]) for k in parts[0]}


def save_closed_loop_windows(path: str | Path, windows: Mapping[str, np.ndarray], meta: Mapping) -> Path:
    """Write ``windows`` to ``path`` (.npz) and ``meta`` beside it (.json), each via a temp file + rename."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.stem}.tmp.npz")
    np.savez(tmp, **windows)
    tmp.replace(path)
    write_text_atomic(path.with_suffix(".json"), json.dumps({**meta, "windows": int(len(windows["episode"]))},
                                                            indent=1))  # fmt: skip
    return path


class ClosedLoopWindows:
    """The closed-loop windows of one or more ``.npz`` rounds, labelled from ``dataset`` (the demos they were
    rolled out on) at ``horizons``; the same batch dict as :class:`PredictorWindows`."""

    def __init__(self, dataset: DemoDataset, paths: Sequence[str | Path], *, history: int, horizons: Sequence[int],
                 with_features: bool = False) -> None:  # fmt: skip
        if not paths:
            raise ValueError("closed-loop windows: no .npz files given")
        self.dataset = dataset
        self.horizons = tuple(int(h) for h in horizons)
        need = RECORD_KEYS + LABEL_KEYS + (("features",) if with_features else ())
        rounds = []
        for p in paths:
            try:
                with np.load(p) as z:
                    arrays = {k: z[k] for k in z.files if k in need}
            except (OSError, EOFError, ValueError, zipfile.BadZipFile) as e:
                raise ValueError(f"{p}: not a closed-loop windows .npz ({e})") from None
            missing = [k for k in need if k not in arrays]
            if missing:
                raise ValueError(f"{p}: closed-loop windows lack {missing}"
                                 + (" (a vision predictor needs windows rolled out with one)"
                                    if missing == ["features"] else ""))  # fmt: skip
            rounds.append(arrays)
        self.data = {k: np.concatenate([r[k] for r in rounds]) for k in need}
        k1 = self.data["hist_mask"].shape[1]
        if k1 != history + 1:
            raise ValueError(f"{paths[0]}: windows of {k1 - 1} past frames, the predictor reads {history}")
        ep, frame = self.data["episode"], self.data["judged_frame"]
        if ep.min() < 0 or ep.max() >= len(dataset.episodes):
            raise ValueError(f"{paths[0]}: episode index {int(ep.max())} not in {dataset.path} "
                             f"({len(dataset.episodes)} episodes): rolled out on another dataset?")  # fmt: skip
        lengths = np.asarray([dataset.episodes[int(e)]["length"] for e in ep])
        if np.any(frame >= lengths) or frame.min() < 0:
            raise ValueError(f"{paths[0]}: judged_frame past its episode's end: rolled out on another dataset?")

    def __len__(self) -> int:
        return len(self.data["episode"])

    def batch(self, ids: np.ndarray) -> dict[str, torch.Tensor]:
        """``hist/<f>``, episode fields, ``hist_mask``, ``t`` (and ``features``) as recorded; ``future/<f>``
        and ``future_mask`` from the demo at ``judged_frame + h``; ``episode``."""
        ids = np.asarray(ids, dtype=np.int64)
        out = {k: torch.from_numpy(np.ascontiguousarray(v[ids])) for k, v in self.data.items() if k in RECORD_KEYS
               or k == "features"}  # fmt: skip
        labels = [self.dataset.window(int(e), int(f), history=0, horizons=self.horizons, fields=FUTURE_FIELDS)
                  for e, f in zip(self.data["episode"][ids], self.data["judged_frame"][ids])]  # fmt: skip
        for k in [f"future/{f}" for f in FUTURE_FIELDS] + ["future_mask"]:
            out[k] = torch.from_numpy(np.stack([w[k] for w in labels]))
        out["episode"] = torch.from_numpy(self.data["episode"][ids].copy())
        return out


class MixedWindows:
    """Demo windows and closed-loop windows: ``share`` of every batch (rounded) from the latter. Window ids
    below ``len(demo)`` are demo windows, the rest closed-loop ones; draws are seeded by (seed, step) like
    :meth:`PredictorWindows.sample`."""

    def __init__(self, demo: PredictorWindows, closed_loop: ClosedLoopWindows, share: float) -> None:
        if not 0.0 < share < 1.0:
            raise ValueError(f"--closed-loop-share: expected (0, 1), got {share}")
        if closed_loop.horizons != demo.horizons:
            raise ValueError(f"closed-loop windows at horizons {closed_loop.horizons}, the demo's {demo.horizons}")
        self.demo, self.closed_loop, self.share = demo, closed_loop, float(share)

    def __len__(self) -> int:
        return len(self.demo) + len(self.closed_loop)

    def sample(self, batch_size: int, *, seed: int, step: int, start_frames: int = 0,
               start_share: float = 0.0) -> np.ndarray:  # fmt: skip
        n_closed = int(round(batch_size * self.share))
        ids = self.demo.sample(batch_size - n_closed, seed=seed, step=step, start_frames=start_frames,
                               start_share=start_share)  # fmt: skip
        rng = np.random.default_rng([int(seed), int(step), 2])
        return np.concatenate([ids, len(self.demo) + rng.integers(0, len(self.closed_loop), size=n_closed)])

    def batch(self, ids: np.ndarray) -> dict[str, torch.Tensor]:
        ids = np.asarray(ids, dtype=np.int64)
        demo_ids, closed_ids = ids[ids < len(self.demo)], ids[ids >= len(self.demo)] - len(self.demo)
        parts = [w.batch(i) for w, i in ((self.demo, demo_ids), (self.closed_loop, closed_ids)) if len(i)]
        if len(parts) == 1:
            return parts[0]
        keys = [k for k in parts[0] if k in parts[1]]
        return {k: torch.cat([parts[0][k], parts[1][k].to(parts[0][k].dtype)]) for k in keys}
