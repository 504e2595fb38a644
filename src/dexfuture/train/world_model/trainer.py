"""Train the world model on recorded transitions: multi-step (unrolled) loss, exact resume, fine-tuning.

    <out>/
      latest                    relative path of the newest complete checkpoint
      checkpoints/step_XXXXXX/  world_model/ (the model folder) + training_state.pt (optimizer, RNGs, step)
      metrics.jsonl, tb/        training and validation figures

The loss unrolls the model ``unroll`` steps from a recorded state with the recorded actions (each step fed
its own prediction) and averages the Smooth-L1 error of every predicted state, in units of each feature's
one-step change spread: a one-step loss alone lets errors compound over the planner's 16 steps.
``init`` fine-tunes a trained world model (its normalisation is kept, so it stays comparable). Under
``torchrun`` every rank draws the same batch and trains on its share (DistributedDataParallel averages the
gradients: the same step as one process on the whole batch); rank 0 logs and saves.
"""

from __future__ import annotations

import json
import logging
import math
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F

from dexfuture.atomic import write_text_atomic
from dexfuture.data.io import DemoDataset
from dexfuture.models.world_model import (
    WorldModel,
    WorldModelConfig,
    load_world_model,
    resolve_world_model_dir,
    save_world_model,
)
from dexfuture.train.distributed import dist_info
from dexfuture.train.logging import commit_checkpoint, git_commit, training_state_path
from dexfuture.train.loop import run_steps
from dexfuture.train.world_model.data import TransitionWindows, split_by_source_seed
from dexfuture.train.world_model.evaluate import rollout_errors

log = logging.getLogger(__name__)


@dataclass
class WorldModelTrainConfig:
    data: tuple[str, ...] = ()  # recorded-transition datasets (`dexfuture data record-transitions`)
    out: str = ""
    tasks: tuple[str, ...] = ()  # empty = every task of the data
    init: str | None = None  # fine-tune this world-model folder (a run's checkpoint or `world_model/`)
    steps: int = 2000
    batch_size: int = 256
    unroll: int = 4
    lr: float = 1e-3
    warmup_steps: int = 100
    weight_decay: float = 0.01
    grad_clip: float = 1.0
    val_fraction: float = 0.1  # share of each task's source demos whose rollouts are held out
    log_every: int = 50
    val_every: int = 250
    checkpoint_every: int = 500
    seed: int = 0
    hidden_dim: int = 64
    num_layers: int = 2
    num_heads: int = 4
    torch_threads: int = 0


def lr_at(step: int, c: WorldModelTrainConfig) -> float:
    if step < c.warmup_steps:
        return c.lr * (step + 1) / c.warmup_steps
    progress = (step - c.warmup_steps) / max(1, c.steps - c.warmup_steps)
    return c.lr * (0.05 + 0.95 * 0.5 * (1 + math.cos(math.pi * min(progress, 1.0))))


def unrolled_loss(model: torch.nn.Module, batch: dict[str, torch.Tensor]) -> torch.Tensor:
    """Mean Smooth-L1 over the unrolled steps of (predicted − recorded state) / delta_std (``model``: the
    :class:`WorldModel` or its DistributedDataParallel wrapper)."""
    delta_std = getattr(model, "module", model).delta_std
    state, losses = batch["state"], []
    for k in range(batch["actions"].shape[1]):
        state = model(state, batch["actions"][:, k])
        losses.append(F.smooth_l1_loss((state - batch["next_states"][:, k]) / delta_std,
                                       torch.zeros_like(state), beta=1.0))  # fmt: skip
    return torch.stack(losses).mean()


class WorldModelTrainer:
    def __init__(self, config: WorldModelTrainConfig, *, resume: bool = True):
        self.config = c = config
        if not c.data:
            raise ValueError("train world-model: --data needs at least one recorded-transition dataset")
        if c.torch_threads:
            torch.set_num_threads(c.torch_threads)
        self.rank, self.world = dist_info()
        if c.batch_size % self.world:
            raise ValueError(f"--batch-size {c.batch_size} is not divisible by the {self.world} torchrun ranks")
        self.run = Path(c.out)
        self.run.mkdir(parents=True, exist_ok=True)
        train_src, val_src, self.seeds = [], [], {}
        for path in c.data:
            ds = DemoDataset(path)
            eps = ds.episode_indices(tasks=list(c.tasks) or None)
            tr, va = split_by_source_seed(ds, eps, c.val_fraction)
            train_src.append((ds, tr))
            val_src.append((ds, va))
            for e in tr:
                self.seeds.setdefault(ds.episodes[e]["task"], set()).add(int(ds.episodes[e].get("seed", -1)))
        self.windows = TransitionWindows(train_src, c.unroll)
        self.val_windows = TransitionWindows(val_src, 16) if any(v for _, v in val_src) else None
        if not len(self.windows):
            raise ValueError(f"train world-model: no windows of {c.unroll} steps in {list(c.data)} (tasks {c.tasks})")
        self.step = 0
        self.rng = np.random.default_rng(c.seed)
        # a fine-tuned model starts from its init's weights and also trained on what its init did
        init_model, init_meta = load_world_model(resolve_world_model_dir(c.init)) if c.init else (None, {})
        self.init_seeds = init_meta.get("train_seeds", {})
        latest = self.run / "latest"
        if resume and latest.exists():
            self._load(self.run / latest.read_text().strip())
        else:
            self._fresh(init_model)
        self.ddp = torch.nn.parallel.DistributedDataParallel(self.model) if self.world > 1 else None

    def _fresh(self, init_model: WorldModel | None) -> None:
        c = self.config
        if self.rank == 0:
            record = {**asdict(c), "git_commit": git_commit()}
            write_text_atomic(self.run / "config.json", json.dumps(record, indent=1, default=list))
        torch.manual_seed(c.seed)
        if init_model is not None:
            self.model = init_model
        else:
            self.model = WorldModel(WorldModelConfig(hidden_dim=c.hidden_dim, num_layers=c.num_layers,
                                                     num_heads=c.num_heads))  # fmt: skip
            self.model.set_normalisation(*(torch.from_numpy(x) for x in self.windows.normalisation()))
        self.model.train()
        self.optimizer = self._make_optimizer()

    def _make_optimizer(self) -> torch.optim.Optimizer:
        return torch.optim.AdamW(self.model.parameters(), lr=self.config.lr, weight_decay=self.config.weight_decay,
                                 betas=(0.9, 0.95))  # fmt: skip

    def meta(self) -> dict:
        c = self.config
        return {"step": self.step, "samples": self.step * c.batch_size, "data": list(c.data),
                "tasks": sorted(self.seeds),
                "train_seeds": {k: sorted(set(v) | set(self.init_seeds.get(k, ()))) for k, v in
                                {**{t: set() for t in self.init_seeds}, **self.seeds}.items()},
                "init": c.init, "seed": c.seed,
                "unroll": c.unroll, "transitions": self.windows.num_transitions, "git_commit": git_commit(),
                "train_config": asdict(c)}  # fmt: skip

    def save(self) -> Path:
        state = {"step": self.step, "optimizer": self.optimizer.state_dict(), "torch_rng": torch.get_rng_state(),
                 "numpy_rng": self.rng.bit_generator.state}  # fmt: skip

        def fill(tmp: Path) -> None:
            save_world_model(self.model, tmp / "world_model", meta=self.meta())
            torch.save(state, tmp / "training_state.pt")

        return commit_checkpoint(self.run, f"step_{self.step:06d}", fill)

    def _load(self, ckpt: Path) -> None:
        state = torch.load(training_state_path(ckpt), weights_only=False)
        self.model, _ = load_world_model(ckpt / "world_model")
        self.model.train()
        self.optimizer = self._make_optimizer()
        self.optimizer.load_state_dict(state["optimizer"])
        torch.set_rng_state(state["torch_rng"])
        self.rng.bit_generator.state = state["numpy_rng"]
        self.step = int(state["step"])
        log.info("resumed from %s (step %d)", ckpt, self.step)

    def train_step(self) -> dict[str, float]:
        c = self.config
        for group in self.optimizer.param_groups:
            group["lr"] = lr_at(self.step, c)
        self.model.train()
        ids = self.windows.sample(c.batch_size, self.rng)  # the same draw on every rank
        per_rank = c.batch_size // self.world
        batch = self.windows.batch(ids[self.rank * per_rank : (self.rank + 1) * per_rank])
        loss = unrolled_loss(self.ddp if self.ddp is not None else self.model, batch)
        self.optimizer.zero_grad(set_to_none=True)
        loss.backward()
        grad_norm = torch.nn.utils.clip_grad_norm_(self.model.parameters(), c.grad_clip)
        self.optimizer.step()
        self.step += 1
        return {"loss": float(loss.detach()), "grad_norm": float(grad_norm), "lr": self.optimizer.param_groups[0]["lr"]}

    def validate(self) -> dict[str, float]:
        if self.val_windows is None or not len(self.val_windows):
            return {}
        rows = rollout_errors(self.model, self.val_windows, horizons=(1, 16), num_windows=256, seed=self.config.seed)
        return {f"val/{r['model']}/h{r['horizon']}/{k}": v for r in rows for k, v in r.items()
                if k not in ("model", "horizon", "windows")}  # fmt: skip

    def train(self, *, progress: bool = True) -> list[dict]:
        """Train up to ``config.steps`` (:func:`dexfuture.train.loop.run_steps`) → the logged rows."""
        return run_steps(self, desc="world model", loss_key="loss", progress=progress)
