"""The step loop the supervised trainers share (predictor, world model): train steps, JSONL/TensorBoard rows
every ``log_every`` steps with the samples/s since the last row, validation every ``val_every``, checkpoints
every ``checkpoint_every`` and at the end; under torchrun rank 0 alone logs, validates and saves."""

from __future__ import annotations

import time
from typing import Protocol

from tqdm import tqdm

from dexfuture.train.logging import RunLogger


class _Trainer(Protocol):
    config: object  # steps, batch_size, log_every, val_every, checkpoint_every
    step: int
    rank: int
    run: object

    def train_step(self) -> dict[str, float]: ...
    def validate(self) -> dict[str, float]: ...
    def save(self) -> object: ...


def run_steps(trainer: _Trainer, *, desc: str, loss_key: str, progress: bool = True) -> list[dict]:
    """Train ``trainer`` up to ``trainer.config.steps`` → the logged rows (``loss_key``: the loss the bar shows)."""
    c = trainer.config
    rows: list[dict] = []
    logger = RunLogger(trainer.run, step_key="step") if trainer.rank == 0 else None
    bar = tqdm(total=c.steps, initial=trainer.step, desc=desc, unit="step", disable=not progress or trainer.rank != 0)
    t0, n0 = time.perf_counter(), trainer.step
    try:
        while trainer.step < c.steps:
            logs = trainer.train_step()
            bar.update(1)
            step = trainer.step
            if step % c.log_every == 0 or step == c.steps:
                dt = time.perf_counter() - t0
                row = {"step": step, **logs, "samples_per_s": (step - n0) * c.batch_size / max(dt, 1e-9)}
                if trainer.rank == 0 and (step % c.val_every == 0 or step == c.steps):
                    row.update(trainer.validate())
                t0, n0 = time.perf_counter(), step
                bar.set_postfix(loss=f"{logs[loss_key]:.4f}", sps=f"{row['samples_per_s']:.1f}")
                rows.append(row)
                if logger is not None:
                    logger.log(step, row)
            if trainer.rank == 0 and (step % c.checkpoint_every == 0 or step == c.steps):
                trainer.save()
    finally:
        bar.close()
        if logger is not None:
            logger.close()
    return rows
