"""Run logging shared by the trainers: one JSONL row per logged step (+ TensorBoard scalars) and the git
commit every run folder records."""

from __future__ import annotations

import json
import subprocess
from pathlib import Path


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
