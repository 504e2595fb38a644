"""``scripts/retrain_all.sh``, the README's command that retrains every shipped model: each command it runs
is a valid ``dexfuture`` command line (parsed and validated, nothing run), the data it trains on and the data
it tests on never share seeds, and the picks it evaluates are outputs of its own training steps."""

from __future__ import annotations

import os
import shlex
import subprocess
from pathlib import Path

from dexfuture.cli import COMMANDS
from dexfuture.cli.parser import parse_command

SCRIPT = Path(__file__).resolve().parents[1] / "scripts" / "retrain_all.sh"


def _commands(out: str) -> list[list[str]]:
    text = subprocess.run(["bash", str(SCRIPT), out], env={**os.environ, "DRY_RUN": "1"}, capture_output=True,
                          text=True, check=True).stdout  # fmt: skip
    lines = [ln[2:] for ln in text.splitlines() if ln.startswith("+ ")]
    assert lines and len(lines) == len(text.splitlines())
    return [shlex.split(ln) for ln in lines]


def test_every_command_of_the_retrain_script_parses():
    argvs = _commands("/tmp/retrain_dry")
    configs = [parse_command(argv[1:], COMMANDS)[0] for argv in argvs]
    assert all(argv[0] == "dexfuture" for argv in argvs)
    kinds = [tuple(a for a in argv[1:3] if not a.startswith("-")) for argv in argvs]
    for kind in [("train", "policy"), ("train", "predictor"), ("eval", "table1"), ("eval", "predictor")]:
        assert kind in kinds, kind
    # seeds: training demos from 0, validation from 500, test from 1000 (fewer than 500 per task each)
    demos = {str(c.out): (c.seed, c.per_task) for c, k in zip(configs, kinds) if k == ("demos", "generate")}
    for path, (seed, n) in demos.items():
        assert n < 500 and seed in (0, 500, 1000), path
    trained_on = {str(c.data) for c, k in zip(configs, kinds) if k[0] == "train" and hasattr(c, "data")}
    tested_on = {str(c.data) for c, k in zip(configs, kinds) if k[0] == "eval" and "/test" in str(c.out)}
    assert tested_on and all(demos[p][0] == 1000 for p in tested_on) and all(demos[p][0] == 0 for p in trained_on)
    # every model Table 1 evaluates comes out of an earlier step of the script
    table1 = configs[kinds.index(("eval", "table1"))]
    made = {str(c.out) for c in configs[: kinds.index(("eval", "table1"))]}
    for spec in (table1.mlp, table1.linktf, table1.linktf_none, table1.dexfuture, *table1.predictors):
        assert any(spec == m or spec.startswith(m + "/") for m in made), spec
