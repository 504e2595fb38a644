"""Tail averaging of a PPO run: the mean of the weights its last checkpoints hold (stochastic weight
averaging over iterations).

A PPO policy's deterministic behaviour wanders from one checkpoint to the next: on 192 validation demos
one run's per-link transformer scored 49.0 % at iteration 250 and 60.9 % at 400, with task rows jumping
8 → 83 %. The mean of its checkpoints 300–400 scored 69.8 % (``docs/suite.md``). Averaging keeps the
direction the updates share and cancels the part that is noise.

What is averaged: every weight of the actor and critic. What is not: the observation normalisers, which
are running statistics, and ``log_std``, which only shapes the exploration noise: both come from the
last checkpoint averaged, whose normaliser has seen the most data. Every checkpoint must come from the
same policy configuration, target source and env configuration.
"""

from __future__ import annotations

import dataclasses
import re
from collections.abc import Sequence
from pathlib import Path

import torch

from dexfuture.models.checkpoint import PolicyCheckpoint, load_checkpoint, save_policy

NOT_AVERAGED = ("norms.", "log_std")  # state_dict key prefixes taken from the last checkpoint
_ITER_DIR = re.compile(r"iter_(\d+)$")


def run_checkpoints(run: str | Path, first: int, last: int) -> list[Path]:
    """The policy folders ``run/checkpoints/iter_N/policy`` with ``first ≤ N ≤ last``, by iteration."""
    ckpts = Path(run) / "checkpoints"
    if not ckpts.is_dir():
        raise FileNotFoundError(f"{ckpts}: no such folder (expected a training run with checkpoints/iter_N)")
    found = sorted((int(m.group(1)), p / "policy") for p in ckpts.iterdir() if (m := _ITER_DIR.match(p.name)))
    chosen = [path for it, path in found if first <= it <= last]
    if not chosen:
        have = ", ".join(str(it) for it, _ in found) or "none"
        raise ValueError(f"{ckpts}: no checkpoint with iteration in [{first}, {last}] (have: {have})")
    return chosen


def average_checkpoints(paths: Sequence[str | Path]) -> PolicyCheckpoint:
    """The checkpoint whose weights are the mean of ``paths``' weights (normalisers and ``log_std`` from the
    last one; its env config, target, PPO settings and meta, with ``averaged_iterations`` added)."""
    if not paths:
        raise ValueError("average_checkpoints: no checkpoints given")
    ckpts = [load_checkpoint(p) for p in paths]
    last = ckpts[-1]
    for c in ckpts[:-1]:
        pairs = (("policy config", c.policy.config, last.policy.config), ("target", c.target, last.target),
                 ("env config", c.env_config, last.env_config))  # fmt: skip
        for what, mine, theirs in pairs:
            if mine != theirs:
                raise ValueError(f"{c.path}: its {what} differs from {last.path}'s: only checkpoints of one run "
                                 "can be averaged")  # fmt: skip
    states = [c.policy.state_dict() for c in ckpts]
    mean = {}
    for key, value in states[-1].items():
        if key.startswith(NOT_AVERAGED) or not value.is_floating_point():
            mean[key] = value.clone()
        else:
            mean[key] = (torch.stack([s[key].double() for s in states]).mean(0)).to(value.dtype)
    last.policy.load_state_dict(mean)
    meta = dict(last.meta)
    meta["averaged_iterations"] = [c.meta.get("iteration") for c in ckpts]
    return dataclasses.replace(last, meta=meta)


def save_average(paths: Sequence[str | Path], out: str | Path) -> Path:
    """Average the checkpoints ``paths`` (:func:`average_checkpoints`) into the policy folder ``out``
    (written atomically)."""
    avg = average_checkpoints(paths)
    return save_policy(out, avg.policy, env_config=avg.env_config, target=avg.target, ppo=avg.ppo, meta=avg.meta)
