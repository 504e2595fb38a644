"""Small data for the world-model / planner tests: demos without RGB and rollouts recorded from them."""

from __future__ import annotations

from pathlib import Path

from dexfuture.cli import main
from dexfuture.train.world_model.record import RecordConfig, record_transitions


def tiny_demos(out: Path, tasks: str = "cut_bread", per_task: int = 2, seed: int = 0) -> Path:
    assert main(["demos", "generate", "--tasks", tasks, "--per-task", str(per_task), "--seed", str(seed),
                 "--no-rgb", "--out", str(out)]) == 0  # fmt: skip
    return out


def tiny_rollouts(demos: Path, out: Path, **kwargs) -> Path:
    config = RecordConfig(data=str(demos), out=str(out), split=None, **{"rollouts_per_demo": 2, **kwargs})
    return record_transitions(config, progress=False)
