"""PPO training loop: rollouts → GAE → update → logs → checkpoints that resume exactly.

Run folder layout::

    run/
      config.json            resolved TrainConfig (+ git commit)
      metrics.jsonl          one line per iteration (every reward term, SR, KL, clip fraction, ...)
      tb/                    TensorBoard events (if tensorboard is installed)
      checkpoints/iter_000010/   policy/ (config.json + model.safetensors + tracking.json) + training_state.pt,
                                 written as one atomic folder
      latest -> checkpoints/iter_XXXXXX (a text file naming it, replaced atomically after the folder)
      resumes.jsonl          one line per resume: iteration, git commit, the config it went on with

Under ``torchrun --nproc_per_node N`` every rank steps its own env batch (``num_envs`` envs, its episodes and
action noise seeded by the rank; the policy's init the same on every rank), the observation normalisers and
the update's statistics are reduced over the ranks, the gradients averaged (:mod:`dexfuture.train.ppo.algorithm`),
and rank 0 logs and writes the checkpoints, which hold every rank's env and RNG state: a resume with the same
number of ranks continues exactly.
"""

from __future__ import annotations

import functools
import json
import logging
import shutil
import time
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path

import numpy as np
import torch
from tqdm import tqdm

from dexfuture.atomic import write_text_atomic
from dexfuture.data.completion import TaskCompletion
from dexfuture.data.io import DemoDataset
from dexfuture.metrics import summarize
from dexfuture.models.checkpoint import (
    TRAIN_SEEDS_KEY,
    load_checkpoint,
    resolve_policy_dir,
    train_seeds_record,
    write_policy,
)
from dexfuture.models.policy import PolicyConfig, make_policy
from dexfuture.sim.env import EnvConfig, TrackingEnv, load_episodes
from dexfuture.spec.vec_env import VecEnv
from dexfuture.train.distributed import all_gather_cat, dist_info, gather_objects
from dexfuture.train.logging import RunLogger, commit_checkpoint, git_commit, training_state_path
from dexfuture.train.memory import retain_freed_memory
from dexfuture.train.ppo.algorithm import PPO, PPOHyperParams
from dexfuture.train.ppo.gae import compute_gae
from dexfuture.train.ppo.schedule import Anneal
from dexfuture.train.ppo.targets import make_training_source

log = logging.getLogger(__name__)

RANK_SEED_STRIDE = 100_003  # rank r's envs and action noise use seed + r × this (rank 0: the seed itself)


@dataclass
class TrainConfig:
    data: str = ""
    out: str = "runs/policy"
    target: str = "demo"  # demo | none | predicted
    target_options: dict = field(default_factory=dict)  # the source's options (dexfuture.train.ppo.targets)
    init_policy: str = ""  # a policy folder whose weights and normalisers start a fresh run (fine-tuning)
    arch: str = "linktf"  # linktf | mlp
    tasks: tuple[str, ...] = ()
    split: str = "train"
    iterations: int = 100
    horizon: int = 32
    num_envs: int = 32
    seed: int = 0
    checkpoint_every: int = 10
    random_start: bool = True
    ppo: PPOHyperParams = field(default_factory=PPOHyperParams)
    anneal: Anneal = field(default_factory=Anneal)  # log-std ceiling and contact margin over iterations
    policy: dict = field(default_factory=dict)  # PolicyConfig overrides (e.g. ff_dim)
    env: dict = field(default_factory=dict)  # EnvConfig overrides (e.g. wrist_action="pose"; reward={"pace": 1})
    torch_threads: int = 0
    retain_memory: bool = False  # keep freed heap memory for reuse (dexfuture.train.memory; faster, more RSS)


def _to_torch(obs: dict[str, np.ndarray]) -> dict[str, torch.Tensor]:
    return {k: torch.from_numpy(np.ascontiguousarray(v)) for k, v in obs.items()}


def make_env(config: TrainConfig) -> TrackingEnv:
    """The tracking env a :class:`TrainConfig` describes: its dataset's episodes, env options and target source."""
    dataset = DemoDataset(config.data)
    episodes = load_episodes(
        dataset, split=None if config.split in (None, "all") else config.split, tasks=config.tasks or None
    )
    overrides = dict(config.env)
    reward = overrides.pop("reward", None)  # {RewardConfig field: value} over the defaults (e.g. pace)
    env_cfg = EnvConfig(num_envs=config.num_envs, random_start=config.random_start, seed=config.seed, **overrides)
    if reward:
        env_cfg = replace(env_cfg, reward=replace(env_cfg.reward, **reward))
    source = make_training_source(config.target, config.target_options, dataset, [ep.task for ep in episodes])
    return TrackingEnv(episodes, env_cfg, source, completion=TaskCompletion())


class PPORunner:
    """PPO on a :class:`~dexfuture.spec.vec_env.VecEnv`: ``env`` is injected (default: :func:`make_env`)."""

    def __init__(self, config: TrainConfig, *, env: VecEnv | None = None, resume: bool = True):
        self.config = config
        if config.torch_threads:
            torch.set_num_threads(config.torch_threads)
        if config.retain_memory and not retain_freed_memory():
            log.warning("retain_memory: this C library has no glibc mallopt; allocator left as it is")
        self.rank, self.world = dist_info()
        self.run = Path(config.out)
        rank_seed = config.seed + RANK_SEED_STRIDE * self.rank
        self.env = env if env is not None else make_env(replace(config, seed=rank_seed))
        self._episodes: list[dict] = []  # metric rows of the episodes that ended since the last log
        self._env_log: dict[str, float] = {}
        torch.manual_seed(config.seed)
        self.generator = torch.Generator().manual_seed(rank_seed)
        self.policy = make_policy(PolicyConfig(arch=config.arch, **config.policy))
        if config.init_policy:  # fine-tuning: start from a trained policy (weights, normalisers, log std)
            start = load_checkpoint(resolve_policy_dir(config.init_policy))
            if start.policy.config.arch != config.arch:
                raise ValueError(f"init_policy {config.init_policy}: a {start.policy.config.arch} policy, this run "
                                 f"trains {config.arch}")  # fmt: skip
            self.policy = start.policy
        self.ppo = PPO(self.policy, config.ppo)
        self._anneal_from = self._anneal_start_values()
        self.iteration = 0
        self.env_steps = 0
        self.obs = None
        # {task: demo seeds} earlier segments of this run trained on (None: a checkpoint that did not record them)
        self._earlier_train_seeds: dict[str, frozenset[int]] | None = {}
        if config.init_policy:  # what it trained on is this run's too (None: not recorded, nor then this run's)
            self._earlier_train_seeds = start.train_seeds
        latest = self.run / "latest"
        if resume and latest.exists():
            self._load(self.run / latest.read_text().strip())
            # the config may differ from config.json (new data, new options): keep a record of each resume
            if self.rank == 0:
                with open(self.run / "resumes.jsonl", "a") as f:
                    row = {"iteration": self.iteration, "git_commit": git_commit(), "config": asdict(config),
                           "ranks": self.world}  # fmt: skip
                    f.write(json.dumps(row, default=list) + "\n")
        else:
            self.run.mkdir(parents=True, exist_ok=True)
            if resume and self.rank == 0:  # nothing to resume from: drop what a killed attempt left
                self._drop_abandoned_writes()
            if self.rank == 0:
                cfg = asdict(config)
                cfg["git_commit"] = git_commit()
                cfg["ranks"] = self.world
                write_text_atomic(self.run / "config.json", json.dumps(cfg, indent=1, default=list))
            self.obs = self.env.reset()

    # ---- checkpoints --------------------------------------------------------------------------
    def checkpoint_meta(self) -> dict:
        """Training progress recorded in every saved policy folder (``tracking.json``, beside the target
        source, the fully resolved env config and the PPO hyper-parameters)."""
        c = self.config
        meta = {"arch": c.arch, "iteration": self.iteration, "env_steps": self.env_steps, "seed": c.seed,
                "data": c.data, "split": c.split, "tasks": list(c.tasks), "git_commit": git_commit()}  # fmt: skip
        if c.target_options:
            meta["target_options"] = dict(c.target_options)
        if c.init_policy:
            meta["init_policy"] = c.init_policy
        seeds = self.trained_seeds()
        if seeds is not None:
            meta[TRAIN_SEEDS_KEY] = seeds
        return meta

    def trained_seeds(self) -> dict[str, list[int]] | None:
        """``{task: demo seeds}`` this run trained on: its env's episodes that have a seed, and, after a resume,
        every seed the resumed checkpoint recorded (a resume on other data adds to them). None when unknown:
        an injected env that is not the tracking env, or a resume from a checkpoint that recorded none.
        Evaluation refuses to score a policy on these demos (``dexfuture.eval.protocol``)."""
        if not isinstance(self.env, TrackingEnv) or self._earlier_train_seeds is None:
            return None
        now = [(ep.task, ep.meta["seed"]) for ep in self.env.episodes
               if isinstance(ep.meta.get("seed"), int) and ep.meta["seed"] >= 0]  # fmt: skip
        earlier = [(task, seed) for task, seeds in self._earlier_train_seeds.items() for seed in seeds]
        return train_seeds_record([*earlier, *now])

    def save(self) -> Path:
        """Write ``checkpoints/iter_N`` (policy folder + training state) as one atomic folder, then point
        ``latest`` at it atomically: a kill at any moment leaves ``latest`` naming a complete checkpoint."""
        state = {
            "iteration": self.iteration, "env_steps": self.env_steps, "ppo": self.ppo.state_dict(),
            "torch_rng": torch.get_rng_state(), "generator": self.generator.get_state(),
            "env": self.env.get_state(), "obs": self.obs,
        }  # fmt: skip
        rank_states = gather_objects(state)  # every rank's env, RNGs, observation (a collective: all ranks save)
        if self.rank != 0:
            return self.run / "checkpoints" / f"iter_{self.iteration:06d}"
        if self.world > 1:
            state = {**state, "rank_states": rank_states}
        env_config = getattr(self.env, "config", None)  # None: an injected VecEnv that is not the tracking env
        if isinstance(env_config, EnvConfig):  # the physics engine is the evaluator's choice, not the policy's
            env_config = replace(env_config, backend="c", warp_device="")

        def fill(tmp: Path) -> None:
            write_policy(tmp / "policy", self.policy, target=self.config.target, ppo=asdict(self.config.ppo),
                         env_config=env_config if isinstance(env_config, EnvConfig) else None,
                         meta=self.checkpoint_meta())  # fmt: skip
            torch.save(state, tmp / "training_state.pt")

        return commit_checkpoint(self.run, f"iter_{self.iteration:06d}", fill)

    def _load(self, ckpt: Path) -> None:
        state_path = training_state_path(ckpt)
        saved = load_checkpoint(ckpt / "policy")
        self.policy, self._earlier_train_seeds = saved.policy, saved.train_seeds
        if saved.train_seeds is None:
            log.warning("%s records no training seeds: neither will the checkpoints of this run", ckpt / "policy")
        self.ppo = PPO(self.policy, self.config.ppo)
        state = torch.load(state_path, weights_only=False)
        ranks = len(state.get("rank_states", [state]))
        if ranks != self.world:
            raise ValueError(f"{state_path}: saved by {ranks} torchrun rank(s), this run has {self.world}: resume "
                             "with the same number of ranks")  # fmt: skip
        if self.world > 1:
            state = {**state, **state["rank_states"][self.rank]}
        self.ppo.load_state_dict(state["ppo"])
        torch.set_rng_state(state["torch_rng"])
        self.generator.set_state(state["generator"])
        self.env.set_state(state["env"])
        self.obs = state["obs"]
        self.iteration = int(state["iteration"])
        self.env_steps = int(state["env_steps"])
        if self.rank == 0:
            self._drop_abandoned_writes()
        log.info("resumed from %s (iteration %d)", ckpt, self.iteration)

    def _drop_abandoned_writes(self) -> None:
        """After a crash: remove half-written checkpoint folders (``.iter_N.*.tmp``, ``iter_N.old``) and the
        run folder's temporary files; keep one metrics row per iteration up to the checkpoint resumed from (0 on a
        start with no checkpoint yet): the later ones are about to be run again."""
        ckpts = self.run / "checkpoints"
        for leftover in [*ckpts.glob(".iter_*.tmp"), *ckpts.glob("iter_*.old")]:
            shutil.rmtree(leftover, ignore_errors=True)
        for leftover in self.run.glob(".*.tmp"):  # dexfuture.atomic's temporaries of latest, metrics.jsonl, ...
            leftover.unlink(missing_ok=True)
        metrics = self.run / "metrics.jsonl"
        if not metrics.is_file():
            return
        lines = metrics.read_text().splitlines(keepends=True)
        last = {}  # iteration → its last complete row (a line cut by the kill has no newline)
        for line in lines:
            if line.endswith("\n") and (it := json.loads(line).get("iteration", 0)) <= self.iteration:
                last[it] = line
        if list(last.values()) != lines:
            write_text_atomic(metrics, "".join(last[it] for it in sorted(last)))

    # ---- schedules -----------------------------------------------------------------------------
    def _anneal_start_values(self) -> dict[str, float]:
        """Where the annealed knobs start: the log-std ceiling at the run's ``max_log_std`` or the largest
        initial log std of its policy config (not the live one, so a resume starts from the same value), the
        contact margin at the env's own."""
        a = self.config.anneal
        if not a.active:
            return {}
        start = {}
        if a.final_max_log_std is not None:
            pc = self.policy.config
            initial = max(x for x in (pc.init_log_std, pc.init_log_std_fingers) if x is not None)
            start["max_log_std"] = self.config.ppo.max_log_std if self.config.ppo.max_log_std is not None else initial
        if a.final_contact_margin_m is not None:
            if not isinstance(self.env, TrackingEnv) or self.env.config.thresholds != "train":
                raise ValueError("anneal.final_contact_margin_m needs a tracking env with training thresholds")
            start["contact_margin_m"] = self.env.thresholds.contact_lost_m
        return start

    def _apply_anneal(self) -> dict[str, float]:
        """Set this iteration's log-std ceiling and contact margin → their values (for the log)."""
        a, now = self.config.anneal, {}
        if "max_log_std" in self._anneal_from:
            now["max_log_std"] = a.value(self._anneal_from["max_log_std"], a.final_max_log_std, self.iteration)
            self.ppo.set_max_log_std(now["max_log_std"])
        if "contact_margin_m" in self._anneal_from:
            now["contact_margin_m"] = a.value(self._anneal_from["contact_margin_m"], a.final_contact_margin_m,
                                              self.iteration)  # fmt: skip
            self.env.set_train_contact_margin(now["contact_margin_m"])
        return {f"anneal/{k}": v for k, v in now.items()}

    # ---- one iteration -------------------------------------------------------------------------
    def rollout(self) -> tuple[dict, dict]:
        cfg, env = self.config, self.env
        t_len, n = cfg.horizon, env.num_envs
        obs_buf = {k: torch.zeros((t_len, n, v.shape[1])) for k, v in self.obs.items()}
        actions = torch.zeros((t_len, n, env.action_dim))
        log_probs, values, rewards = (torch.zeros((t_len, n)) for _ in range(3))
        terminated, truncated = (torch.zeros((t_len, n), dtype=torch.bool) for _ in range(2))
        next_values = torch.zeros((t_len, n))
        term_sums: dict[str, float] = {}
        # act in the precision the update computes in: its first ratios are then exactly 1, and bf16 is faster
        policy = self.policy
        if cfg.ppo.precision != "fp32":
            policy = functools.partial(self.policy, precision=cfg.ppo.precision)
        for t in range(t_len):
            obs_t = _to_torch(self.obs)
            self.policy.update_normalizers({k: all_gather_cat(v) for k, v in obs_t.items()})  # every rank's envs
            with torch.no_grad():
                mean, log_std, value = policy(obs_t)
                noise = torch.randn(mean.shape, generator=self.generator)
                action = mean + noise * log_std.exp()
                logp = torch.distributions.Normal(mean, log_std.exp()).log_prob(action).sum(-1)
            self.obs, rew, term, trunc, info = env.step(action.numpy())
            for k in obs_buf:
                obs_buf[k][t] = obs_t[k]
            actions[t], log_probs[t], values[t] = action, logp, self.ppo.denorm_value(value)
            rewards[t] = torch.from_numpy(rew)
            terminated[t], truncated[t] = torch.from_numpy(term), torch.from_numpy(trunc)
            if trunc.any():  # bootstrap truncated episodes from the observation that ended them (those rows only)
                rows = np.flatnonzero(trunc)
                final = {k: torch.from_numpy(np.ascontiguousarray(v[rows])) for k, v in info["final_obs"].items()}
                with torch.no_grad():
                    next_values[t, torch.from_numpy(rows)] = self.ppo.denorm_value(policy(final)[2])
            for k, v in info["reward_terms"].items():
                term_sums[k] = term_sums.get(k, 0.0) + v / t_len
            self._episodes += info.get("episodes", [])
            self._env_log = info.get("log", {})
        with torch.no_grad():
            last_value = self.ppo.denorm_value(policy(_to_torch(self.obs))[2])
        adv, ret = compute_gae(
            rewards, values, terminated, truncated, next_values, last_value, gamma=cfg.ppo.gamma, lam=cfg.ppo.lam
        )
        batch = {
            "obs": {k: v.reshape(t_len * n, -1) for k, v in obs_buf.items()},
            "actions": actions.reshape(t_len * n, -1), "log_probs": log_probs.reshape(-1),
            "advantages": adv.reshape(-1), "returns": ret.reshape(-1), "values": values.reshape(-1),
        }  # fmt: skip
        stats = {f"reward/{k}": v for k, v in term_sums.items()}
        stats["reward/total"] = float(rewards.mean())
        stats["episodes/failed"] = float(terminated.sum())
        stats["episodes/truncated"] = float(truncated.sum())
        return batch, stats

    def train(self, iterations: int | None = None, progress: bool = True) -> list[dict]:
        total = iterations if iterations is not None else self.config.iterations
        logger = RunLogger(self.run) if self.rank == 0 else None
        rows = []
        bar = tqdm(total=total, initial=self.iteration, desc="ppo", unit="it", disable=not progress or self.rank != 0)
        try:
            while self.iteration < total:
                t0 = time.perf_counter()
                annealed = self._apply_anneal()
                batch, stats = self.rollout()
                stats.update(annealed)
                t_roll = time.perf_counter() - t0
                stats.update(self.ppo.update(batch, self.generator))
                self.iteration += 1
                self.env_steps += self.config.horizon * self.env.num_envs * self.world
                done, self._episodes = self._episodes, []
                if self.world > 1:  # the episodes every rank finished (rank 0 logs them)
                    done = [row for rank_rows in (gather_objects(done) or []) for row in rank_rows]
                if done:
                    s = summarize(done)
                    stats.update({f"episode/{k}": v for k, v in s.items()})
                    for task in sorted({row["task"] for row in done}):
                        stats[f"episode_SR/{task}"] = summarize([r for r in done if r["task"] == task])["SR"]
                stats.update(self._env_log)
                dt = time.perf_counter() - t0
                steps = self.config.horizon * self.env.num_envs * self.world
                stats.update(iteration=self.iteration, env_steps=self.env_steps, steps_per_s=steps / dt,
                             rollout_steps_per_s=steps / t_roll)  # fmt: skip
                if logger is not None:
                    logger.log(self.env_steps, stats)
                rows.append(stats)
                bar.set_postfix(r=f"{stats['reward/total']:.2f}", sr=f"{stats.get('episode/SR', float('nan')):.0f}",
                                kl=f"{stats['approx_kl']:.4f}")  # fmt: skip
                bar.update()
                if self.iteration % self.config.checkpoint_every == 0 or self.iteration == total:
                    self.save()
        finally:
            bar.close()
            if logger is not None:
                logger.close()
        return rows
