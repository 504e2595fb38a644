"""The planning-baseline commands: record transitions, train the world model, Table 4."""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path

from dexfuture.cli.configs import EvalTable4Command, RecordTransitionsCommand, TrainWorldModelCommand


def _split(split: str) -> str | None:
    return None if split == "all" else split


def record_transitions(cfg: RecordTransitionsCommand) -> Path:
    """Rollouts with actions → a dataset (``dexfuture.train.world_model.record``)."""
    from dexfuture.data.demos.generate import resolve_tasks
    from dexfuture.models.checkpoint import resolve_policy_dir
    from dexfuture.train.world_model.record import RecordConfig
    from dexfuture.train.world_model.record import record_transitions as record

    driver = cfg.driver if cfg.driver == "floor" else str(resolve_policy_dir(cfg.driver))
    tasks = () if cfg.tasks == "all" else tuple(resolve_tasks(cfg.tasks))
    out = record(RecordConfig(data=str(cfg.data), out=str(cfg.out), tasks=tasks, split=_split(cfg.split), driver=driver,
                              noise_levels=cfg.noise_levels, noise_rho=cfg.noise_rho,
                              rollouts_per_demo=cfg.rollouts_per_demo, num_envs=cfg.num_envs, seed=cfg.seed,
                              overwrite=cfg.overwrite))  # fmt: skip
    print(f"recorded transitions in {out}")
    return out


def train_world_model(cfg: TrainWorldModelCommand) -> list[dict]:
    """Train (or fine-tune) the world model; prints its 1- and 16-step rollout errors on held-out rollouts
    beside copying the last state, and writes them to ``<out>/rollout_errors.md``."""
    from dexfuture.atomic import write_text_atomic
    from dexfuture.data.demos.generate import resolve_tasks
    from dexfuture.train.distributed import init_distributed
    from dexfuture.train.world_model.evaluate import format_rollout_errors, rollout_errors
    from dexfuture.train.world_model.trainer import WorldModelTrainConfig, WorldModelTrainer

    tasks = () if cfg.tasks == "all" else tuple(resolve_tasks(cfg.tasks))
    rank, _ = init_distributed()  # under torchrun: DDP over the ranks
    trainer = WorldModelTrainer(WorldModelTrainConfig(
        data=tuple(cfg.data), out=str(cfg.out), tasks=tasks, init=cfg.init, steps=cfg.steps, batch_size=cfg.batch_size,
        unroll=cfg.unroll, lr=cfg.lr, warmup_steps=cfg.warmup_steps, val_fraction=cfg.val_fraction,
        checkpoint_every=cfg.checkpoint_every, seed=cfg.seed, hidden_dim=cfg.hidden_dim, num_layers=cfg.num_layers,
        num_heads=cfg.num_heads, torch_threads=cfg.torch_threads), resume=not cfg.no_resume)  # fmt: skip
    rows = trainer.train(progress=rank == 0)
    if rank == 0 and trainer.val_windows is not None and len(trainer.val_windows):
        table = format_rollout_errors(rollout_errors(trainer.model, trainer.val_windows, horizons=(1, 16)))
        text = (f"Open-loop rollout errors on held-out rollouts ({len(trainer.val_windows)} windows of 16 steps; "
                f"512 drawn), step {trainer.step}:\n\n{table}\n")  # fmt: skip
        write_text_atomic(Path(cfg.out) / "rollout_errors.md", text)
        print(text)
    if rank == 0:
        print(f"world model in {cfg.out}/latest")
    return rows


def eval_table4(cfg: EvalTable4Command) -> dict[str, list[dict]]:
    """Table 4 (``dexfuture.eval.table4``): the DexWM rows, the simulator-model CEM, the floor in the planner's
    action space, DexFuture and the demo-target oracle on the same demos, each with its one-env speed."""
    from dexfuture.atomic import write_text_atomic
    from dexfuture.control.planned import CEMConfig
    from dexfuture.control.predicted import PredictedTargets, route_predictors
    from dexfuture.control.target_sources import make_target_source
    from dexfuture.data.demos.generate import resolve_tasks
    from dexfuture.data.io import DemoDataset
    from dexfuture.eval.protocol import (
        check_train_seeds,
        count_per_task,
        demo_seeds,
        episode_count_notes,
        select_episodes,
    )
    from dexfuture.eval.table1 import Table1Row, run_table1
    from dexfuture.eval.table4 import planner_rows, policy_speed, run_planner_rows, table4_markdown
    from dexfuture.eval.tables import write_rows_csv
    from dexfuture.models.checkpoint import load_checkpoint, resolve_policy_dir
    from dexfuture.models.encoders import make_encoder
    from dexfuture.models.predictor.checkpoint import load_predictor, resolve_predictor_dir
    from dexfuture.models.world_model import load_world_model, resolve_world_model_dir
    from dexfuture.sim.env import EpisodeData

    tasks = resolve_tasks(cfg.tasks)
    ds = DemoDataset(cfg.data)
    indices = select_episodes(ds.episodes, ds.episode_indices(split=_split(cfg.split), tasks=tasks), cfg.episodes)
    if not indices:
        raise ValueError(f"{cfg.data}: no episodes in split {cfg.split!r} of tasks {','.join(tasks)}")
    episodes = [EpisodeData.from_dataset(ds, i) for i in indices]
    models, trained = {}, {}
    for key, spec in (("base", cfg.world_model), ("finetuned", cfg.world_model_finetuned)):
        if spec:
            models[key], meta = load_world_model(resolve_world_model_dir(spec))
            trained[f"world model {spec}"] = {t: set(s) for t, s in meta.get("train_seeds", {}).items()}
    ckpt = load_checkpoint(resolve_policy_dir(cfg.policy))
    folds = [load_predictor(resolve_predictor_dir(p)) for p in cfg.predictors]
    trained[f"policy {cfg.policy}"] = ckpt.train_seeds
    trained |= {f"predictor {p}": {t: set(s) for t, s in m.get("train_seeds", {}).items()}
                for p, (_, m) in zip(cfg.predictors, folds)}  # fmt: skip
    counts = count_per_task(ds.episodes, indices)
    notes = [f"{cfg.split} demos of {cfg.data}", *episode_count_notes(counts, minimum=cfg.min_episodes_per_task),
             *check_train_seeds(trained, demo_seeds(ds.episodes, indices),
                                allow=cfg.allow_train_seeds)]  # fmt: skip
    cem = CEMConfig.paper() if cfg.budget == "paper" else CEMConfig.dexwm_original()
    if cfg.cem_samples is not None:
        cem = replace(cem, samples=cfg.cem_samples, elites=max(1, round(cem.elites * cfg.cem_samples / cem.samples)))
    if cfg.cem_iterations is not None:
        cem = replace(cem, iterations=cfg.cem_iterations)
    notes.append(f"CEM budget ({cfg.budget}): horizon {cem.horizon}, {cem.samples} samples, {cem.elites} elites, "
                 f"{cem.iterations} iterations; rollouts stop at the goal horizon (later steps cannot change the "
                 "cost); goal = the demo's state 1 or 16 steps ahead (privileged, as the paper's GT "
                 "target)")  # fmt: skip
    notes.append(f"speed: one env, the whole control step (decision + physics), mean of {cfg.speed_steps} steps "
                 "after a warm-up, every row in this process on this machine")  # fmt: skip
    rows = planner_rows(cfg.goal_horizons, cfg.simulator_horizons, finetuned="finetuned" in models,
                        goal_prior=cfg.goal_prior_std)
    notes.append(f"CEM initial std {cem.init_std} (action units)" + (
        f"; the goal-command-prior rows {cfg.goal_prior_std}" if cfg.goal_prior_std else ""))
    results, speeds = run_planner_rows(rows, episodes, models, cem=cem, episodes_per_task=cfg.episodes,
                                       speed_steps=cfg.speed_steps, num_envs=cfg.num_envs, seed=cfg.seed,
                                       progress=lambda name: print(f"... {name}", flush=True))  # fmt: skip
    encoder = None
    vision = [m for m, _ in folds if m.config.use_vision]
    if vision:
        encoder = make_encoder(vision[0].config.encoder)
    dexfuture = "DexFuture (Pred target, Horizon 16)"
    oracle = "per-link transformer (demo target)"
    t1_rows = [Table1Row(dexfuture, "policy", "predicted", "unseen", refresh_stride=cfg.refresh_stride),
               Table1Row(oracle, "policy", "demo")]  # fmt: skip
    print(f"... {dexfuture}, {oracle}", flush=True)
    results |= run_table1(episodes, t1_rows, {"policy": (ckpt.policy, ckpt.env_config)}, folds,
                          episodes_per_task=cfg.episodes, refresh_stride=cfg.refresh_stride, encoder=encoder,
                          num_envs=cfg.num_envs)  # fmt: skip
    by_task = route_predictors(folds, tasks, "unseen")
    speeds[dexfuture] = policy_speed(
        ckpt.policy, lambda: PredictedTargets(by_task, refresh_stride=cfg.refresh_stride, encoder=encoder),
        episodes[0], ckpt.env_config, steps=max(cfg.speed_steps, 4 * cfg.refresh_stride))  # fmt: skip
    speeds[oracle] = policy_speed(ckpt.policy, lambda: make_target_source("demo"), episodes[0], ckpt.env_config,
                                  steps=max(cfg.speed_steps, 16))  # fmt: skip
    notes.append(f"DexFuture row: {cfg.policy} following the targets of the fold predictor that never saw the task "
                 f"({', '.join(cfg.predictors)}), refreshed every {cfg.refresh_stride} steps; its speed is the full "
                 "loop (render, encode, amortised prediction, policy, physics)")  # fmt: skip
    table = table4_markdown(results, speeds, reference=dexfuture, notes=notes)
    out = Path(cfg.out)
    out.mkdir(parents=True, exist_ok=True)
    from dexfuture.eval.tables import summary_records

    records = [dict(r, hz=speeds[r["method"]]["hz"]) for r in summary_records(results, baseline=None)]
    write_text_atomic(out / "table4.md", table + "\n")
    write_rows_csv(records, out / "summary.csv")
    write_rows_csv([dict(r, row=name) for name, rs in results.items() for r in rs], out / "episodes.csv")
    print(table)
    print(f"Table 4 in {out}/ (table4.md, summary.csv, episodes.csv)")
    return results
