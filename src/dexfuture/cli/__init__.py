"""``dexfuture`` command line: demos, tracking floor, policies and the embedded main job.

Every subcommand is one typed config (``configs.py``) and one function taking it (``commands.py``); the
parser is generated from the configs (``parser.py``). Bad flags or bad files end with one line on stderr
(``dexfuture: error: ...``) and exit status 2, never a traceback (set DEXFUTURE_DEBUG=1 to see one).
"""

from __future__ import annotations

import argparse
import logging
import os
import sys
from collections.abc import Sequence

from dexfuture.cli.commands import (
    COMMANDS,
    _policy_label,
    check,
    eval_compare,
    eval_policy,
    eval_predictor,
    floor,
    generate,
    list_tasks,
    resolve_policy_dir,
    run_main_job,
    sheet,
    train_average,
    train_policy,
    train_predictor,
    video,
)
from dexfuture.cli.configs import (
    CheckCommand,
    Command,
    EvalCompareCommand,
    EvalPolicyCommand,
    EvalPredictorCommand,
    FloorCommand,
    GenerateCommand,
    RunCommand,
    SheetCommand,
    TasksCommand,
    TrainAverageCommand,
    TrainPolicyCommand,
    TrainPredictorCommand,
    VideoCommand,
)
from dexfuture.cli.parser import UsageError, parse_command
from dexfuture.cli.parser import build_parser as _build_parser

__all__ = [
    "COMMANDS", "CheckCommand", "Command", "EvalCompareCommand", "EvalPolicyCommand", "FloorCommand",
    "EvalPredictorCommand", "GenerateCommand", "RunCommand", "SheetCommand", "TasksCommand", "TrainAverageCommand",
    "TrainPolicyCommand", "TrainPredictorCommand",
    "UsageError",
    "VideoCommand", "_policy_label", "build_parser", "check", "eval_compare", "eval_policy", "floor", "generate",
    "eval_predictor", "list_tasks", "main", "resolve_policy_dir", "run_main_job", "sheet", "train_average",
    "train_policy", "train_predictor", "video",
]  # fmt: skip

log = logging.getLogger("dexfuture")

# what a command may raise for bad input; anything else is a bug and keeps its traceback
BAD_INPUT = (ValueError, KeyError, FileNotFoundError, FileExistsError, RuntimeError)


def build_parser() -> argparse.ArgumentParser:
    """The ``dexfuture`` parser, one subcommand per config in :data:`COMMANDS`."""
    return _build_parser(COMMANDS)


def main(argv: Sequence[str] | None = None) -> int:
    """Parse ``argv``, validate its config, run the command → exit status (0, or 2 for bad input)."""
    logging.basicConfig(level=logging.WARNING, format="%(levelname)s %(name)s: %(message)s")
    log.setLevel(logging.INFO)
    try:
        config, command = parse_command(argv, COMMANDS)
        command(config)
    except BAD_INPUT as e:
        if os.environ.get("DEXFUTURE_DEBUG"):
            raise
        msg = e.args[0] if isinstance(e, KeyError) and e.args else str(e)
        print(f"dexfuture: error: {' '.join(str(msg).split())}", file=sys.stderr)
        return 2
    return 0
