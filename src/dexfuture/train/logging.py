"""The run folder every trainer writes: one JSONL row per logged step (+ TensorBoard scalars), the git commit
it records, and checkpoints ``checkpoints/<name>/`` with a ``latest`` pointer that always names a complete one."""

from __future__ import annotations

import json
import subprocess
from collections.abc import Callable
from pathlib import Path

from dexfuture.atomic import atomic_dir, write_text_atomic


def git_commit() -> str:
    try:
        return subprocess.check_output(["git", "rev-parse", "HEAD"], stderr=subprocess.DEVNULL, text=True).strip()
    except (OSError, subprocess.CalledProcessError):
        return "unknown"


class RunLogger:
    """Appends rows to ``<run>/metrics.jsonl`` and their numeric values to TensorBoard (``<run>/tb``)."""

    def __init__(self, run: Path, *, step_key: str = "iteration"):
        self.step_key = step_key
        self.jsonl = open(run / "metrics.jsonl", "a")
        try:
            from torch.utils.tensorboard import SummaryWriter

            self.tb = SummaryWriter(str(run / "tb"))
        except ImportError:  # tensorboard is optional
            self.tb = None

    def log(self, step: int, row: dict) -> None:
        self.jsonl.write(json.dumps(row) + "\n")
        self.jsonl.flush()
        if self.tb is not None:
            for k, v in row.items():
                if isinstance(v, (int, float)) and k != self.step_key:
                    self.tb.add_scalar(k, v, step)

    def close(self) -> None:
        self.jsonl.close()
        if self.tb is not None:
            self.tb.close()


def commit_checkpoint(run: Path, name: str, fill: Callable[[Path], None]) -> Path:
    """Write ``run/checkpoints/<name>`` as one atomic folder (``fill(tmp)`` writes its files), then point
    ``run/latest`` at it atomically: a kill at any moment leaves ``latest`` naming a complete checkpoint."""
    ckpt = run / "checkpoints" / name
    with atomic_dir(ckpt) as tmp:
        fill(tmp)
    write_text_atomic(run / "latest", str(ckpt.relative_to(run)))
    return ckpt


def training_state_path(ckpt: Path) -> Path:
    """``ckpt/training_state.pt``, or a one-line FileNotFoundError when the checkpoint lacks it."""
    path = ckpt / "training_state.pt"
    if not path.is_file():
        raise FileNotFoundError(f"{path}: missing (checkpoint incomplete?)")
    return path
