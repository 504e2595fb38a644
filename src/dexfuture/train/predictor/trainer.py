"""Supervised training of the future-state predictor on demonstration windows (paper Algorithm 1).

    run/
      config.json            the PredictorTrainConfig + git commit
      metrics.jsonl          one line per logged step (every loss term, lr, samples/s, validation loss)
      tb/                    the same as TensorBoard scalars
      checkpoints/step_N/    predictor/ (a predictor folder, loads alone) + training_state.pt
      latest                 relative path of the newest complete checkpoint
      resumes.jsonl          one line per resume

Batches are drawn from a generator seeded by (seed, step), the optimiser and learning-rate schedule are
saved with each checkpoint, so a run resumed from step N is bit-identical to one that never stopped.
Under ``torchrun`` (``WORLD_SIZE`` > 1) each rank takes its slice of the same global batch and the
gradients are averaged by DDP (gloo on CPU, nccl on GPUs): the update equals a single process's on the
combined batch. Only rank 0 writes.
"""

from __future__ import annotations

import json
import logging
import math
import shutil
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np
import torch
import torch.distributed as dist

from dexfuture.atomic import write_text_atomic
from dexfuture.data.io import DemoDataset
from dexfuture.models.encoders import make_encoder
from dexfuture.models.encoders.cache import ensure_features
from dexfuture.models.precision import resolve_precision
from dexfuture.models.predictor.batch import model_inputs, model_targets
from dexfuture.models.predictor.checkpoint import load_predictor, save_predictor
from dexfuture.models.predictor.config import HORIZON_SCHEDULES, PredictorConfig
from dexfuture.models.predictor.loss import predictor_loss
from dexfuture.models.predictor.model import FuturePredictor
from dexfuture.train.distributed import dist_info
from dexfuture.train.logging import commit_checkpoint, git_commit, training_state_path
from dexfuture.train.loop import run_steps
from dexfuture.train.predictor.closed_loop import ClosedLoopWindows, MixedWindows
from dexfuture.train.predictor.data import PredictorWindows, change_scales

log = logging.getLogger(__name__)


@dataclass
class PredictorTrainConfig:
    data: str = ""
    out: str = ""
    tasks: tuple = ()  # training tasks (empty = every task of the dataset)
    split: str = "train"  # demos trained on; the dataset's "heldout" split of the same tasks is the monitor set
    encoder: str = "efficientnet_lite0"
    encoder_weights: str | None = None  # local weights (DINOv2); the embedded default needs none
    cache_dir: str | None = None  # feature cache (default: <data>/features)
    use_vision: bool = True
    horizons: str = "h16"  # a schedule of HORIZON_SCHEDULES
    history: int = 8
    model: dict = field(default_factory=dict)  # PredictorConfig overrides (hidden_dim, num_layers, ...)
    steps: int = 2000
    batch_size: int = 32  # global (split across torchrun ranks)
    lr: float = 3e-4
    weight_decay: float = 0.05
    warmup_steps: int = 100
    min_lr_ratio: float = 0.1
    schedule_from: int = 0  # the step the warm-up + cosine start at (a continued run's own schedule, e.g. DAgger)
    grad_clip: float = 1.0
    start_frames: int = 0  # with start_share > 0: windows below this frame are drawn start_share of each batch
    start_share: float = 0.0
    # horizons computed per step (0 = the whole schedule): each step draws this many of the schedule's
    # horizons (from the (seed, step) generator) and runs the transformer's queries for those only. The
    # queries of different horizons never interact, so this is the full loss's unbiased estimate at
    # about train_horizons / M of the compute; validation always scores every horizon
    train_horizons: int = 0
    # closed-loop windows (DAgger rounds, .npz of train/predictor/closed_loop.py, rolled out on ``data``):
    # closed_loop_share of every batch is drawn from them
    closed_loop: tuple = ()
    closed_loop_share: float = 0.0
    precision: str = "auto"  # bf16 autocast | fp32 | auto: bf16 where the CPU runs it natively (AMX)
    seed: int = 0
    checkpoint_every: int = 500
    log_every: int = 10
    val_every: int = 250
    val_batches: int = 4
    torch_threads: int = 0


def lr_at(step: int, cfg: PredictorTrainConfig) -> float:
    """Linear warm-up from ``schedule_from``, then cosine decay to ``min_lr_ratio · lr`` at ``steps``."""
    step, steps = step - cfg.schedule_from, cfg.steps - cfg.schedule_from
    if step < cfg.warmup_steps:
        return cfg.lr * (step + 1) / cfg.warmup_steps
    span = max(1, steps - cfg.warmup_steps)
    progress = min(1.0, (step - cfg.warmup_steps) / span)
    return cfg.lr * (cfg.min_lr_ratio + (1 - cfg.min_lr_ratio) * 0.5 * (1 + math.cos(math.pi * progress)))


class PredictorTrainer:
    def __init__(self, config: PredictorTrainConfig, *, resume: bool = True):
        self.config = c = config
        if c.torch_threads:
            torch.set_num_threads(c.torch_threads)
        if c.horizons not in HORIZON_SCHEDULES:
            raise ValueError(f"--horizons: expected one of {sorted(HORIZON_SCHEDULES)}, got {c.horizons!r}")
        c.precision = resolve_precision(c.precision)  # ValueError for an unknown one
        if not 0 <= c.train_horizons <= len(HORIZON_SCHEDULES[c.horizons]):
            raise ValueError(f"--train-horizons: expected 0 (all) to {len(HORIZON_SCHEDULES[c.horizons])} "
                             f"(the {c.horizons} schedule's horizons), got {c.train_horizons}")  # fmt: skip
        if not 0.0 <= c.start_share < 1.0 or c.start_frames < 0:
            raise ValueError(f"--start-share: expected [0, 1) and --start-frames ≥ 0, got {c.start_share}, "
                             f"{c.start_frames}")  # fmt: skip
        self.rank, self.world = dist_info()
        if c.batch_size % self.world:
            raise ValueError(f"--batch-size {c.batch_size} is not divisible by the {self.world} torchrun ranks")
        self.run = Path(c.out)
        self.dataset = DemoDataset(c.data)
        tasks = list(c.tasks) or None
        unknown = sorted(set(tasks or ()) - set(self.dataset.task_names))
        if unknown:
            raise ValueError(f"{c.data}: tasks {unknown} not in the dataset (it has {self.dataset.task_names})")
        self.train_episodes = self.dataset.episode_indices(None if c.split == "all" else c.split, tasks)
        self.val_episodes = [] if c.split == "all" else self.dataset.episode_indices("heldout", tasks)
        store = None
        encoder_sha = None
        if c.use_vision:
            encoder = make_encoder(c.encoder, weights=c.encoder_weights)
            if self.rank == 0:  # one rank encodes; the others open the finished cache
                store = ensure_features(self.dataset, encoder, cache_dir=c.cache_dir, progress=True)
            if self.world > 1:
                dist.barrier()
            if self.rank != 0:
                store = ensure_features(self.dataset, encoder, cache_dir=c.cache_dir, progress=False)
            encoder_sha = encoder.weights_sha256
            del encoder
        self.encoder_sha = encoder_sha
        horizons = HORIZON_SCHEDULES[c.horizons]
        info = self.dataset.info
        overrides = dict(c.model)
        model_cfg = PredictorConfig(
            encoder=c.encoder, use_vision=c.use_vision, history=c.history, horizons=horizons,
            entity_slots=int(info["entity_slots"]), num_anchors=int(info["num_anchors"]),
            image_size=tuple(self.dataset.image_size or (224, 224)),
            **({"feature_dim": store.feature_dim, "feature_grid": tuple(store.grid)} if store is not None else {}),
            **_normalisation_from_stats(self.dataset.stats), **overrides,
        )  # fmt: skip
        self.windows = PredictorWindows(self.dataset, store, episodes=self.train_episodes, history=c.history,
                                        horizons=horizons)  # fmt: skip
        if c.closed_loop and c.closed_loop_share > 0:
            closed = ClosedLoopWindows(self.dataset, list(c.closed_loop), history=c.history, horizons=horizons,
                                       with_features=store is not None)  # fmt: skip
            self.windows = MixedWindows(self.windows, closed, c.closed_loop_share)
        elif c.closed_loop_share > 0:
            raise ValueError("--closed-loop-share: no --closed-loop windows given")
        self.val_windows = (
            PredictorWindows(self.dataset, store, episodes=self.val_episodes, history=c.history, horizons=horizons)
            if self.val_episodes else None
        )  # fmt: skip
        torch.manual_seed(c.seed)
        self.model = FuturePredictor(model_cfg)
        self.step = 0
        latest = self.run / "latest"
        if resume and latest.exists():
            self._load(self.run / latest.read_text().strip())
            if self.rank == 0:
                with open(self.run / "resumes.jsonl", "a") as f:
                    f.write(json.dumps({"step": self.step, "git_commit": git_commit(), "config": asdict(c)},
                                       default=list) + "\n")  # fmt: skip
        else:
            demo_windows = getattr(self.windows, "demo", self.windows)  # the scales: the demos' own changes
            scales = change_scales(demo_windows, entity_of_hand=model_cfg.entity_of_hand, seed=c.seed)
            self.model.heads.set_scales({k: torch.from_numpy(v) for k, v in scales.items()})
            self.optimizer = self._make_optimizer()
            if self.rank == 0:
                self.run.mkdir(parents=True, exist_ok=True)
                for leftover in self.run.glob("checkpoints/.step_*.tmp"):
                    shutil.rmtree(leftover, ignore_errors=True)
                record = {**asdict(c), "git_commit": git_commit()}
                write_text_atomic(self.run / "config.json", json.dumps(record, indent=1, default=list))
        self.ddp = (
            torch.nn.parallel.DistributedDataParallel(self.model) if self.world > 1 else None
        )  # fmt: skip

    # -- pieces ---------------------------------------------------------------------------------------
    def _make_optimizer(self) -> torch.optim.Optimizer:
        decay, no_decay = [], []
        for name, p in self.model.named_parameters():
            (no_decay if p.dim() < 2 or "norm" in name or name.endswith(("slot", "frame", "memory_age", "patch_pos"))
             else decay).append(p)  # fmt: skip
        groups = [{"params": decay, "weight_decay": self.config.weight_decay},
                  {"params": no_decay, "weight_decay": 0.0}]  # fmt: skip
        return torch.optim.AdamW(groups, lr=self.config.lr, betas=(0.9, 0.95))

    def meta(self) -> dict:
        c = self.config
        seeds: dict[str, list[int]] = {}
        for e in self.train_episodes:
            ep = self.dataset.episodes[e]
            seeds.setdefault(ep["task"], []).append(int(ep.get("seed", -1)))
        return {
            "step": self.step, "samples": self.step * c.batch_size, "encoder": c.encoder,
            "encoder_weights_sha256": self.encoder_sha, "data": c.data, "split": c.split,
            "tasks": sorted(seeds), "train_seeds": {k: sorted(v) for k, v in seeds.items()},
            "seed": c.seed, "git_commit": git_commit(), "horizons": c.horizons,
        }  # fmt: skip

    def save(self) -> Path:
        state = {"step": self.step, "optimizer": self.optimizer.state_dict(), "torch_rng": torch.get_rng_state()}

        def fill(tmp: Path) -> None:
            save_predictor(self.model, tmp / "predictor", meta=self.meta())
            torch.save(state, tmp / "training_state.pt")

        return commit_checkpoint(self.run, f"step_{self.step:06d}", fill)

    def _load(self, ckpt: Path) -> None:
        state_path = training_state_path(ckpt)
        model, meta = load_predictor(ckpt / "predictor")
        if meta.get("encoder_weights_sha256") != self.encoder_sha:
            raise ValueError(f"{ckpt}: trained on features of encoder weights {meta.get('encoder_weights_sha256')}, "
                             f"this run's are {self.encoder_sha}")  # fmt: skip
        self.model = model.train()
        self.optimizer = self._make_optimizer()
        state = torch.load(state_path, weights_only=False)
        self.optimizer.load_state_dict(state["optimizer"])
        torch.set_rng_state(state["torch_rng"])
        self.step = int(state["step"])
        log.info("resumed from %s (step %d)", ckpt, self.step)

    def horizon_ids(self, step: int) -> torch.Tensor | None:
        """The schedule's horizons step ``step`` trains (sorted; None = all); the same on every rank and
        after a resume."""
        k, m = self.config.train_horizons, len(self.model.config.horizons)
        if k == 0 or k == m:
            return None
        rng = np.random.default_rng([int(self.config.seed), int(step), 1])
        return torch.from_numpy(np.sort(rng.choice(m, size=k, replace=False)))

    def _loss(
        self, batch: dict[str, torch.Tensor], horizon_ids: torch.Tensor | None = None
    ) -> tuple[torch.Tensor, dict[str, float]]:
        module = self.ddp if self.ddp is not None else self.model
        inputs = model_inputs(batch)
        if horizon_ids is not None:
            inputs["horizon_ids"] = horizon_ids
        with torch.autocast("cpu", dtype=torch.bfloat16, enabled=self.config.precision == "bf16"):
            out = module(inputs)
        targets = model_targets(batch, self.model.config.entity_of_hand)
        return predictor_loss(out, targets, self.model.heads, self.model.config)

    def train_step(self) -> dict[str, float]:
        c = self.config
        ids = self.windows.sample(c.batch_size, seed=c.seed, step=self.step, start_frames=c.start_frames,
                                  start_share=c.start_share)  # fmt: skip
        per_rank = c.batch_size // self.world
        ids = ids[self.rank * per_rank : (self.rank + 1) * per_rank]
        self.model.train()
        for group in self.optimizer.param_groups:
            group["lr"] = lr_at(self.step, c)
        loss, logs = self._loss(self.windows.batch(ids), self.horizon_ids(self.step))
        self.optimizer.zero_grad(set_to_none=True)
        loss.backward()
        grad_norm = torch.nn.utils.clip_grad_norm_(self.model.parameters(), c.grad_clip)
        self.optimizer.step()
        self.step += 1
        return {**logs, "grad_norm": float(grad_norm), "lr": self.optimizer.param_groups[0]["lr"]}

    @torch.no_grad()
    def validate(self) -> dict[str, float]:
        """Mean loss terms on ``val_batches`` fixed batches of the held-out demos of the training tasks."""
        if self.val_windows is None:
            return {}
        self.model.eval()
        rows = []
        for j in range(self.config.val_batches):
            ids = self.val_windows.sample(self.config.batch_size, seed=10_000 + self.config.seed, step=j)
            with torch.autocast("cpu", dtype=torch.bfloat16, enabled=self.config.precision == "bf16"):
                batch = self.val_windows.batch(ids)  # read once: inputs and targets come from it
                out = self.model(model_inputs(batch))
            _, logs = predictor_loss(out, model_targets(batch, self.model.config.entity_of_hand),
                                     self.model.heads, self.model.config)  # fmt: skip
            rows.append(logs)
        return {f"val/{k}": float(np.mean([r[k] for r in rows])) for k in rows[0]}

    def train(self, *, progress: bool = True) -> list[dict]:
        """Train up to ``config.steps`` (:func:`dexfuture.train.loop.run_steps`) → the logged rows."""
        return run_steps(self, desc="predictor", loss_key="loss/total", progress=progress)


def _normalisation_from_stats(stats: dict) -> dict:
    """Input normalisation of the positions/velocities from the dataset's ``stats.json``."""
    try:
        mean = np.asarray(stats["link_pos"]["mean"], dtype=np.float64).reshape(-1, 3)
        std = np.asarray(stats["link_pos"]["std"], dtype=np.float64).reshape(-1, 3)
        vel = np.asarray(stats["link_vel"]["std"], dtype=np.float64)
    except (KeyError, TypeError, ValueError):
        return {}
    return {"pos_center": tuple(float(v) for v in mean.mean(axis=0)), "pos_scale": float(max(std.max(), 1e-3) * 2),
            "vel_scale": float(max(vel.max(), 1e-3) * 2)}  # fmt: skip
