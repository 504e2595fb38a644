"""DAgger rounds on a predictor run: roll the hierarchy with the run's latest predictor, add the closed-loop
windows, train on, repeat (see :mod:`dexfuture.train.predictor.closed_loop`).

    run/closed_loop/round_NN.npz   the windows of round NN (+ .json: predictor step, low level, demos)

Every round rolls out on the run's own training demos (its tasks, its split of its dataset) and continues
the run ``steps_per_round`` steps on all rounds' windows so far (DAgger aggregates them), with its optimiser
state and seeded batch draws, on a schedule of its own: a short warm-up to ``lr`` (default: the run's
peak), then the cosine down to the run's floor at the round's end.
Interrupted, it resumes: a round whose windows exist is not rolled out again, and training continues from
the latest checkpoint.
"""

from __future__ import annotations

import json
import logging
from dataclasses import fields, replace
from pathlib import Path

from dexfuture.control.predicted import PredictedTargets
from dexfuture.data.io import DemoDataset
from dexfuture.models.predictor.checkpoint import load_predictor
from dexfuture.sim.env import EnvConfig
from dexfuture.train.predictor.closed_loop import collect_closed_loop_windows, save_closed_loop_windows
from dexfuture.train.predictor.trainer import PredictorTrainConfig, PredictorTrainer

log = logging.getLogger(__name__)


def run_config(run: Path) -> PredictorTrainConfig:
    """The :class:`PredictorTrainConfig` a run was started with (its ``config.json``)."""
    path = Path(run) / "config.json"
    if not path.exists():
        raise ValueError(f"{path}: not found; --run must be a predictor run folder (dexfuture train predictor)")
    record = json.loads(path.read_text())
    names = {f.name for f in fields(PredictorTrainConfig)}
    kw = {k: v for k, v in record.items() if k in names}
    for k in ("tasks", "closed_loop"):
        kw[k] = tuple(kw.get(k, ()))
    return PredictorTrainConfig(**kw)


def run_dagger(
    run: str | Path,
    *,
    rounds: int,
    steps_per_round: int,
    env_config: EnvConfig,
    policy=None,
    driver: str = "pd",
    share: float = 0.5,
    refresh_stride: int = 4,
    max_steps: int | None = None,
    lr: float | None = None,
    warmup_steps: int = 10,
    progress: bool = False,
) -> list[dict]:
    """Bring ``run`` to ``rounds`` DAgger rounds; returns one row per round run now (windows, steps, loss).
    ``policy``/``driver``: the low level that follows the predicted targets (None/"pd": the PD drives) and
    its name for the record; ``env_config``: the env it runs in (time-aligned judging is forced)."""
    run = Path(run)
    base = run_config(run)
    folder = run / "closed_loop"
    rows = []
    for r in range(rounds):
        path = folder / f"round_{r:02d}.npz"
        start = base.steps + r * steps_per_round
        trainer_cfg = replace(base, closed_loop=tuple(str(folder / f"round_{j:02d}.npz") for j in range(r + 1)),
                              closed_loop_share=share, steps=start + steps_per_round, schedule_from=start,
                              lr=base.lr if lr is None else lr, warmup_steps=warmup_steps)  # fmt: skip
        if not path.exists():
            latest = run / (run / "latest").read_text().strip()
            model, meta = load_predictor(latest / "predictor")
            dataset = DemoDataset(base.data)
            episodes = dataset.episode_indices(None if base.split == "all" else base.split, list(base.tasks) or None)
            source = PredictedTargets(model, refresh_stride=refresh_stride, precision=base.precision)
            windows = collect_closed_loop_windows(dataset, episodes, source, env_config, policy=policy,
                                                  max_steps=max_steps)  # fmt: skip
            save_closed_loop_windows(path, windows, {
                "round": r, "predictor_step": int(meta["step"]), "run": str(run), "data": base.data,
                "driver": driver, "refresh_stride": refresh_stride, "lr": trainer_cfg.lr, "share": share,
                "episodes": [int(e) for e in episodes],
                "env": {"thresholds": env_config.thresholds, "judge_timing": "aligned"},
            })  # fmt: skip
            log.info("round %d: %d closed-loop windows from %d episodes", r, len(windows["episode"]), len(episodes))
        trainer = PredictorTrainer(trainer_cfg, resume=True)
        if trainer.step >= trainer_cfg.steps:
            continue
        done = trainer.train(progress=progress)
        rows.append({"round": r, "windows": len(trainer.windows.closed_loop), "step": trainer.step,
                     "loss": done[-1]["loss/total"] if done else None})  # fmt: skip
    return rows
