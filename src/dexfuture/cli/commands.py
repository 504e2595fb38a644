"""One plain function per ``dexfuture`` command, each taking its typed config (``configs.py``).

The functions call each other with configs (``run_main_job`` → ``generate``, ``floor``, ``eval_table1``),
never with parsed argv. Library modules are imported inside the functions: ``--help`` imports no MuJoCo
or torch, and a module that moves needs its import changed on one line here.
"""

from __future__ import annotations

import os
import time
from collections.abc import Callable
from pathlib import Path

from dexfuture.cli import planning
from dexfuture.cli.configs import (
    CheckCommand,
    Command,
    ConvertOakInk2Command,
    EvalCompareCommand,
    EvalHorizonsCommand,
    EvalPolicyCommand,
    EvalPredictorCommand,
    EvalStridesCommand,
    EvalTable1Command,
    EvalTable4Command,
    ExportPredictorCommand,
    FloorCommand,
    GenerateCommand,
    RecordTransitionsCommand,
    RunCommand,
    SheetCommand,
    TasksCommand,
    TrainAverageCommand,
    TrainDaggerCommand,
    TrainPolicyCommand,
    TrainPredictorCommand,
    TrainWorldModelCommand,
    VideoCommand,
    comma_list,
)


def _open_dataset(path: str | os.PathLike):
    """The demo dataset at ``path``, validated on open (one-line ``DatasetError`` otherwise)."""
    from dexfuture.data.io import DemoDataset

    return DemoDataset(path)


def _split(split: str) -> str | None:
    return None if split == "all" else split


def _chosen_episodes(data, ds, split: str, per_task: int, tasks: list[str] | None = None) -> list[int]:
    """Indices of the episodes the floor and every policy are scored on: the first ``per_task`` (0 = all) of
    each task of the split, in dataset order (``dexfuture.eval.protocol.select_episodes``)."""
    from dexfuture.eval.protocol import select_episodes

    indices = select_episodes(ds.episodes, ds.episode_indices(split=_split(split), tasks=tasks), per_task)
    if not indices:
        raise ValueError(f"{data}: no episodes in split {split!r}" + (f" of tasks {','.join(tasks)}" if tasks else ""))
    return indices


def _protocol_notes(cfg, ds, indices: list[int]) -> list[str]:
    """Table header lines: which demos, how many per task against ``cfg.min_episodes_per_task``."""
    from dexfuture.eval.protocol import count_per_task, episode_count_notes

    counts = count_per_task(ds.episodes, indices)
    return [f"{cfg.split} demos of {cfg.data}", *episode_count_notes(counts, minimum=cfg.min_episodes_per_task)]


def list_tasks(cfg: TasksCommand) -> list[str]:
    """Print the registered tasks (paper id, split, tool / object) → their names; with ``--data``, the
    dataset's recorded tasks (converted OakInk2 primitives) are registered from it and listed too."""
    from dexfuture.data.tasks import get_task_info, registered_tasks

    if cfg.data is not None:
        _open_dataset(cfg.data)  # registers the tasks its episodes carry
    names = registered_tasks(recorded=True)
    print(f"{'name':<18} {'paper id':<9} {'split':<8} tool / object")
    for name in names:
        t = get_task_info(name)
        print(f"{name:<18} {t.paper_id:<9} {t.split:<8} {t.tool} / {t.object}")
    return names


def convert_oakink2(cfg: ConvertOakInk2Command) -> Path:
    """Convert OakInk2 task ids into the dataset ``cfg.out`` → the dataset directory."""
    from dexfuture.data.oakink2.convert import ConvertConfig, convert

    conv = ConvertConfig(root=cfg.root, mano_dir=cfg.mano, tasks=tuple(cfg.tasks), camera=cfg.camera,
                         rgb=not cfg.no_rgb, image_size=cfg.image_size, split=cfg.split, overwrite=cfg.overwrite,
                         mano_origin=cfg.mano_origin)
    t0 = time.time()
    residual = []
    out = convert(cfg.out, conv, on_episode=lambda ep: residual.append(ep.meta["retarget_residual"]))
    tips = max(r[side]["tip_mean_mm"] for r in residual for side in ("right", "left"))
    print(f"wrote {len(conv.tasks)} OakInk2 task(s) to {out} in {time.time() - t0:.1f} s "
          f"(mean fingertip retarget residual, worst hand: {tips:.2f} mm); list them with "
          f"`dexfuture tasks --data {out}`")  # fmt: skip
    return out


def generate(cfg: GenerateCommand) -> Path:
    """Generate ``cfg.per_task`` demos of each task into ``cfg.out`` → the dataset directory."""
    from dexfuture.data.demos.generate import GenerateConfig, generate_dataset, resolve_tasks

    gen = GenerateConfig(
        tasks=tuple(resolve_tasks(cfg.tasks)), per_task=cfg.per_task, seed=cfg.seed, render=not cfg.no_rgb,
        image_size=cfg.image_size, overwrite=cfg.overwrite, workers=cfg.workers,
    )  # fmt: skip
    t0 = time.time()
    out = generate_dataset(cfg.out, gen)
    n, seconds = len(gen.tasks) * gen.per_task, time.time() - t0
    print(f"wrote {n} demos to {out} in {seconds:.1f} s ({60 * n / seconds:.1f} demos/min)")
    return out


def video(cfg: VideoCommand) -> Path:
    """mp4 of episode ``cfg.episode`` from the egocentric camera → the file."""
    from dexfuture.eval.video import episode_video

    ds = _open_dataset(cfg.data)
    if not cfg.episode < ds.num_episodes:
        raise ValueError(f"--episode {cfg.episode} out of range: {cfg.data} has {ds.num_episodes} episodes")
    out = episode_video(ds, cfg.episode, cfg.out)
    print(out)
    return out


def sheet(cfg: SheetCommand) -> Path:
    """One PNG with a tool-use frame of every task → the file."""
    from dexfuture.eval.video import contact_sheet

    out = contact_sheet(_open_dataset(cfg.data), cfg.out)
    print(out)
    return out


def check(cfg: CheckCommand) -> list:
    """Record seeds 0..N-1 of every task and print their plausibility → the reports."""
    from dexfuture.data.demos.base import record_demo
    from dexfuture.data.demos.generate import make_demo, resolve_tasks, scene_config

    names = resolve_tasks(cfg.tasks)
    reports = []
    print(f"{'task':<18} {'seed':>4} {'frames':>6} {'pen mm':>7} {'contact':>7} {'drift m':>9}")
    for name in names:
        for seed in range(cfg.seeds):
            scene, demo = make_demo(name, seed, scene_config(224))
            _, _, rep = record_demo(scene, demo)
            reports.append(rep)
            print(f"{name:<18} {seed:>4} {rep.num_frames:>6} {1000 * rep.max_penetration_m:>7.1f} "
                  f"{rep.use_contact_fraction:>7.2f} {rep.max_attach_drift_m:>9.1e}")  # fmt: skip
    return reports


def floor(cfg: FloorCommand) -> list[dict]:
    """Replay the split's demos with the plain PD controller → one metrics row per episode."""
    from tqdm import tqdm

    from dexfuture.eval.floor import FloorConfig, replay_pd
    from dexfuture.eval.tables import per_task_markdown, write_rows_csv

    ds = _open_dataset(cfg.data)
    indices = _chosen_episodes(cfg.data, ds, cfg.split, cfg.max_episodes_per_task)
    fields = [f for f in ds.frame_fields if f != "rgb"]
    rows = [  # ``episode``: the dataset index, by which the floor pairs with policies on the same episodes
        dict(replay_pd(ds.episode(i, fields=fields), ds.episodes[i], FloorConfig(grasp_squeeze=cfg.grasp_squeeze)),
             episode=i)
        for i in tqdm(indices, desc="floor", unit="ep")
    ]
    label = "PD floor" + (f", grasp squeeze {cfg.grasp_squeeze:g} rad" if cfg.grasp_squeeze else "")
    table = per_task_markdown(rows, notes=[label, *_protocol_notes(cfg, ds, indices)])
    print(table)
    if cfg.csv:
        write_rows_csv(rows, cfg.csv)
    if cfg.markdown:
        Path(cfg.markdown).parent.mkdir(parents=True, exist_ok=True)
        Path(cfg.markdown).write_text(table + "\n")
    return rows


def train_policy(cfg: TrainPolicyCommand) -> list[dict]:
    """PPO on the tracking env, resuming from ``cfg.out`` unless ``no_resume`` → the iterations' log rows."""
    from dexfuture.data.demos.generate import resolve_tasks
    from dexfuture.train.distributed import init_distributed
    from dexfuture.train.ppo.algorithm import PPOHyperParams
    from dexfuture.train.ppo.runner import PPORunner, TrainConfig

    rank, _ = init_distributed()  # under torchrun: one env batch per rank, gradients averaged
    if cfg.tasks != "all":
        _open_dataset(cfg.data)  # registers the recorded (e.g. OakInk2) tasks a dataset carries
    train = TrainConfig(
        data=str(cfg.data), out=str(cfg.out), target=cfg.target, arch=cfg.arch,
        tasks=tuple(resolve_tasks(cfg.tasks)) if cfg.tasks != "all" else (), iterations=cfg.iterations,
        horizon=cfg.horizon, num_envs=cfg.num_envs, seed=cfg.seed, checkpoint_every=cfg.checkpoint_every,
        ppo=PPOHyperParams(minibatch=cfg.minibatch, epochs=cfg.epochs, lr=cfg.lr, kl_target=cfg.kl_target,
                           max_log_std=cfg.max_log_std, precision=cfg.precision, anchor_coef=cfg.anchor),
        anneal=_anneal(cfg),
        env={"wrist_action": cfg.wrist_action, "action_base": cfg.action_base, "thresholds": cfg.thresholds,
             "first_frame_start": cfg.first_frame_start, "task_sampling": cfg.task_sampling,
             "judge_timing": cfg.judge_timing, "backend": cfg.backend, "grasp_squeeze": cfg.grasp_squeeze,
             **({"reward": reward} if (reward := _reward_options(cfg)) else {}),
             **({} if cfg.train_contact_margin is None else {"train_contact_margin_m": cfg.train_contact_margin})},
        torch_threads=cfg.torch_threads, retain_memory=cfg.retain_memory,
        policy={"critic": cfg.critic, **{k: v for k, v in (("init_log_std", cfg.init_log_std),
                                                             ("init_log_std_fingers", cfg.init_log_std_fingers))
                                           if v is not None}},
        target_options={"refresh_stride": cfg.refresh_stride} if cfg.target == "demo_reanchored" else {} if cfg.target
        != "predicted" else {
            "predictors": list(cfg.predictors), "role": cfg.predictor_role, "observations": cfg.predictor_inputs,
            "refresh_stride": cfg.refresh_stride},
        init_policy=cfg.init_policy,
    )  # fmt: skip
    rows = PPORunner(train, resume=not cfg.no_resume).train(progress=rank == 0)
    if rank != 0:
        return rows
    if rows:
        last = rows[-1]
        print(f"iteration {last['iteration']}: reward {last['reward/total']:.2f}, "
              f"SR {last.get('episode/SR', float('nan')):.1f} %, {last['steps_per_s']:.0f} env steps/s")  # fmt: skip
    latest = (Path(cfg.out) / "latest").read_text().strip()
    print(f"checkpoints in {cfg.out}/checkpoints (latest: {latest})")
    return rows


def _anneal(cfg):
    """``--anneal START,END`` with its final values → the run's ``schedule.Anneal`` (one-line errors)."""
    from dexfuture.train.ppo.schedule import Anneal

    finals = {"final_max_log_std": cfg.final_max_log_std, "final_contact_margin_m": cfg.final_train_contact_margin}
    if not cfg.anneal:
        if any(v is not None for v in finals.values()):
            raise ValueError("--final-max-log-std / --final-train-contact-margin need --anneal START,END")
        return Anneal()
    try:
        start, end = (int(x) for x in cfg.anneal)
    except ValueError:
        raise ValueError(f"--anneal: expected START,END (two iteration counts), got {','.join(cfg.anneal)}") from None
    if all(v is None for v in finals.values()):
        raise ValueError("--anneal: give --final-max-log-std and/or --final-train-contact-margin")
    try:
        return Anneal(start, end, **finals)
    except ValueError as e:
        raise ValueError(f"--anneal: {e.args[0]}") from None


def _reward_options(cfg: TrainPolicyCommand) -> dict:
    """The RewardConfig fields the command sets away from their defaults."""
    out: dict = {"pace": cfg.pace_reward} if cfg.pace_reward else {}
    if cfg.contact_reward:
        out["contact_kept"] = (cfg.contact_reward, cfg.contact_rate)
    if cfg.task_reward:
        out["task_event"] = cfg.task_reward
    if cfg.action_l2 is not None:
        out["action_l2"] = cfg.action_l2
    return out


def train_predictor(cfg: TrainPredictorCommand) -> list[dict]:
    """Supervised training of the future-state predictor (resumes from ``cfg.out`` unless ``no_resume``)."""
    from dexfuture.data.demos.generate import resolve_tasks
    from dexfuture.train.distributed import init_distributed
    from dexfuture.train.predictor.trainer import PredictorTrainConfig, PredictorTrainer

    rank, _ = init_distributed()
    if cfg.tasks != "all":
        _open_dataset(cfg.data)  # registers the recorded (e.g. OakInk2) tasks a dataset carries
    train = PredictorTrainConfig(
        data=str(cfg.data), out=str(cfg.out), tasks=tuple(resolve_tasks(cfg.tasks)) if cfg.tasks != "all" else (),
        split=cfg.split, encoder=cfg.encoder, encoder_weights=None if cfg.encoder_weights is None
        else str(cfg.encoder_weights), use_vision=not cfg.no_vision, horizons=cfg.horizons, history=cfg.history,
        steps=cfg.steps, batch_size=cfg.batch_size, lr=cfg.lr, warmup_steps=cfg.warmup_steps, seed=cfg.seed,
        checkpoint_every=cfg.checkpoint_every,
        precision=cfg.precision, torch_threads=cfg.torch_threads, start_frames=cfg.start_frames,
        start_share=cfg.start_share, train_horizons=cfg.train_horizons, closed_loop=comma_list(cfg.closed_loop),
        closed_loop_share=cfg.closed_loop_share,
        model={"hidden_dim": cfg.hidden_dim, "num_layers": cfg.num_layers, "vision_dropout": cfg.vision_dropout,
               "clock_steps": cfg.clock_steps},
    )  # fmt: skip
    rows = PredictorTrainer(train, resume=not cfg.no_resume).train()
    if rank == 0 and rows:
        last = rows[-1]
        print(f"step {last['step']}: loss {last['loss/total']:.4f}, {last['samples_per_s']:.1f} windows/s")
        print(f"checkpoints in {cfg.out}/checkpoints (latest: {(Path(cfg.out) / 'latest').read_text().strip()})")
    return rows


def train_dagger(cfg: TrainDaggerCommand) -> list[dict]:
    """DAgger rounds on a predictor run (``dexfuture.train.predictor.dagger``)."""
    from dataclasses import replace

    from dexfuture.train.predictor.dagger import run_dagger

    # the env settings: the driving policy's own (its observations), or --env-from's for the PD drives
    ckpt, _ = _load_policy_for_eval(cfg.env_from if cfg.driver == "pd" else cfg.driver)
    policy = None if cfg.driver == "pd" else ckpt.policy
    rows = run_dagger(cfg.run, rounds=cfg.rounds, steps_per_round=cfg.steps_per_round, share=cfg.share,
                      env_config=replace(ckpt.env_config, thresholds=cfg.thresholds), policy=policy,
                      driver=cfg.driver, refresh_stride=cfg.refresh_stride, max_steps=cfg.max_steps or None,
                      lr=cfg.lr or None, progress=True)  # fmt: skip
    for row in rows:
        print(f"round {row['round']}: {row['windows']} closed-loop windows, trained to step {row['step']}, "
              f"loss {row['loss']:.4f}")  # fmt: skip
    print(f"{cfg.run}: latest {(Path(cfg.run) / 'latest').read_text().strip()}")
    return rows


def export_predictor(cfg: ExportPredictorCommand) -> Path:
    from dexfuture.models.predictor.checkpoint import export_predictor as export

    src = resolve_predictor_dir(cfg.predictor)
    out = export(src, cfg.out)
    print(f"{out}: {src} with bf16 weights ({(out / 'model.safetensors').stat().st_size / 1e6:.1f} MB)")
    return out


def _load_forecaster(spec: str, role: str, ds, episodes: list[int], stores: dict, *, allow: bool):
    """(LearnedForecaster, meta) of the predictor ``spec`` on dataset ``ds``: refuses a predictor that trained
    on any of ``episodes`` (unless ``allow``) or whose encoder weights differ from the ones here; the feature
    cache of ``ds`` is made once per encoder (``stores``)."""
    from dexfuture.eval.predictor.learned import LearnedForecaster
    from dexfuture.models.encoders import ensure_features, make_encoder
    from dexfuture.models.predictor.checkpoint import check_encoder_weights, load_predictor

    model, meta = load_predictor(resolve_predictor_dir(spec))
    trained = {(t, int(s)) for t, seeds in meta.get("train_seeds", {}).items() for s in seeds}
    overlap = sorted({(ds.episodes[e]["task"], int(ds.episodes[e].get("seed", -1))) for e in episodes} & trained)
    if overlap and not allow:
        raise ValueError(f"{spec}: trained on {len(overlap)} of the evaluated demos (e.g. {overlap[0]}); "
                         "evaluate on other seeds (or pass --allow-train-seeds)")  # fmt: skip
    store = None
    if model.config.use_vision:
        key = (meta["encoder"], meta.get("encoder_weights_sha256"))
        if key not in stores:
            encoder = make_encoder(meta["encoder"])
            check_encoder_weights(spec, meta, encoder.weights_sha256, meta["encoder"])
            stores[key] = ensure_features(ds, encoder)
        store = stores[key]
    return LearnedForecaster(f"{role} {spec}", model, ds, store), meta


def eval_horizons(cfg: EvalHorizonsCommand) -> dict:
    """Table 3: each schedule's predictor and the constant-velocity baseline over that schedule's horizons, on
    the tasks none of the predictors trained on."""
    from dexfuture.eval.predictor.baselines import ConstantVelocity
    from dexfuture.eval.predictor.runner import evaluate_forecasters
    from dexfuture.eval.predictor.tables import write_predictor_tables

    ds = _open_dataset(cfg.data)
    specs = {}
    for item in cfg.predictors:
        name, sep, path = item.partition("=")
        if not sep or not name or not path:
            raise ValueError(f"--predictors: expected SCHEDULE=FOLDER, got {item!r}")
        specs[name] = path
    stores: dict = {}
    episodes = list(range(ds.num_episodes))
    loaded = {name: _load_forecaster(p, name, ds, episodes, stores, allow=cfg.allow_train_seeds)
              for name, p in specs.items()}  # fmt: skip
    trained = {tuple(sorted(meta.get("tasks", []))) for _, meta in loaded.values()}
    if len(trained) != 1:
        raise ValueError(f"--predictors: trained on different tasks {sorted(trained)}; Table 3 compares one fold")
    (fold_tasks,) = trained
    unseen = [t for t in ds.task_names if t not in fold_tasks]
    if not unseen:
        raise ValueError(f"{cfg.data}: every task was trained on; Table 3 reports unseen tasks")
    eval_eps = ds.episode_indices(None, unseen)
    schedules = {}
    for name, (forecaster, _) in loaded.items():
        c = forecaster.model.config
        schedules[name] = evaluate_forecasters(ds, {"DexFuture": forecaster, "constant velocity": ConstantVelocity()},
                                               episodes=eval_eps, history=c.history, horizons=c.horizons,
                                               stride=cfg.stride)  # fmt: skip
    notes = [f"test demos: {cfg.data}, unseen tasks {', '.join(unseen)}; windows every {cfg.stride} frames",
             "predictors: " + ", ".join(f"{k} = {v}" for k, v in specs.items())]  # fmt: skip
    written = write_predictor_tables({"unseen tasks": schedules[next(iter(schedules))]}, cfg.out,
                                     schedules=schedules, prefix="horizons", notes=notes)  # fmt: skip
    for path in written:
        if "table3" in path.name and path.suffix == ".md":
            print(path.read_text())
    return schedules


def eval_predictor(cfg: EvalPredictorCommand) -> dict:
    """Table 2 (per task: 3-D error, UV error, PCK@5/@10, with episode-bootstrap intervals) of the predictors
    and the baselines on the test demos, unseen tasks and seen tasks apart, plus one figure per task."""
    import numpy as np

    from dexfuture.data.demos.generate import resolve_tasks
    from dexfuture.eval.predictor.baselines import ConstantVelocity, NearestNeighbour, Stationary
    from dexfuture.eval.predictor.figure import contact_sheet, draw_forecast, save_png
    from dexfuture.eval.predictor.learned import TaskRouter
    from dexfuture.eval.predictor.runner import evaluate_forecasters
    from dexfuture.eval.predictor.tables import write_predictor_tables

    ds = _open_dataset(cfg.data)
    tasks = resolve_tasks(cfg.tasks) if cfg.tasks != "all" else list(ds.task_names)
    episodes = ds.episode_indices(None, tasks)
    if not episodes:
        raise ValueError(f"{cfg.data}: no episodes of tasks {tasks}")
    stores: dict[tuple, object] = {}

    def load(spec: str, role: str):
        return _load_forecaster(spec, role, ds, episodes, stores, allow=cfg.allow_train_seeds)

    folds = [load(p, "predictor") for p in cfg.predictors]
    ablations = [load(p, "no-vision") for p in cfg.ablations]
    config0 = folds[0][0].model.config
    for f, _ in folds + ablations:
        if (f.model.config.history, f.model.config.horizons) != (config0.history, config0.horizons):
            raise ValueError(f"{f.name}: history/horizons differ from {folds[0][0].name}'s; evaluate them apart")

    def route(members, seen: bool) -> dict[str, object]:
        out = {}
        for task in tasks:
            for forecaster, meta in members:
                if (task in meta.get("tasks", [])) == seen:
                    out[task] = forecaster
                    break
        return out

    neighbours = []
    for _, meta in folds:
        train_ds = _open_dataset(cfg.train_data or meta["data"])
        nn_episodes = train_ds.episode_indices(meta.get("split") if meta.get("split") != "all" else None,
                                               meta.get("tasks"))  # fmt: skip
        nn = NearestNeighbour()
        nn.fit(train_ds, nn_episodes, history=config0.history, horizons=config0.horizons)
        neighbours.append((nn, meta))
    reports = {}
    for label, seen in (("unseen tasks", False), ("seen tasks, held-out demos", True)):
        routed = route(folds, seen)
        if not routed:
            continue
        named = {"DexFuture": TaskRouter("DexFuture", routed, ds)}
        if ablations:
            routed_ablation = route(ablations, seen)
            if set(routed_ablation) == set(routed):
                named["no visual features"] = TaskRouter("no visual features", routed_ablation, ds)
        named["nearest neighbour"] = TaskRouter("nearest neighbour", route(neighbours, seen), ds)
        named["constant velocity"] = ConstantVelocity()
        named["stationary"] = Stationary()
        eval_eps = [e for e in episodes if ds.episodes[e]["task"] in routed]
        reports[label] = evaluate_forecasters(ds, named, episodes=eval_eps, history=config0.history,
                                              horizons=config0.horizons, stride=cfg.stride)  # fmt: skip
    notes = [f"test demos: {cfg.data} ({len(episodes)} episodes), windows every {cfg.stride} frames",
             "predictors: " + ", ".join(f"{p} (trained on {', '.join(m['tasks'])})" for p, (_, m)
                                        in zip(cfg.predictors, folds))]  # fmt: skip
    out = Path(cfg.out)
    written = write_predictor_tables(reports, out, notes=notes)
    # one figure per task: the middle window of its first test episode, predicted by a predictor that never saw it
    unseen = route(folds, False) or route(folds, True)
    images, titles = [], []
    for task in tasks:
        if task not in unseen:
            continue
        e = ds.episode_indices(None, [task])[0]
        t = ds.episodes[e]["length"] // 2
        fields = list(dict.fromkeys([*unseen[task].fields, "link_uv", "rgb"]))
        window = ds.window(e, t, history=config0.history, horizons=config0.horizons, fields=fields)
        batch = {k: v[None] for k, v in window.items() if not k.startswith("future/")}
        batch.update(episode=np.asarray([e]), t=np.asarray([t]), horizons=np.asarray(config0.horizons))
        pred = unseen[task].predict(batch)
        img = draw_forecast(window["hist/rgb"][-1], window["future/link_uv"].reshape(len(config0.horizons), -1, 2),
                            pred["link_uv"][0].reshape(len(config0.horizons), -1, 2), title=task,
                            horizons=config0.horizons, crop_margin_px=12)  # fmt: skip
        save_png(img, out / f"forecast_{task}.png")
        images.append(img)
        titles.append(task)
    if images:
        save_png(contact_sheet(images, titles, cols=4), out / "forecast_sheet.png")
    for path in written:
        if path.name.endswith("table2.md"):
            print(path.read_text())
    print(f"tables and figures in {out}")
    return reports


def resolve_policy_dir(path: str) -> Path:
    """:func:`dexfuture.models.checkpoint.resolve_policy_dir` (imported when called: ``--help`` stays light)."""
    from dexfuture.models.checkpoint import resolve_policy_dir as resolve

    return resolve(path)


def resolve_predictor_dir(path: str | os.PathLike) -> Path:
    """:func:`dexfuture.models.predictor.checkpoint.resolve_predictor_dir`, imported when called."""
    from dexfuture.models.predictor.checkpoint import resolve_predictor_dir as resolve

    return resolve(path)


def _load_policy_for_eval(path: str):
    """(checkpoint, policy folder) of a ``--ckpt`` spec: the policy folder carries the target and the fully
    resolved env settings it trained with, and (newer ones) the demo seeds it trained on."""
    from dexfuture.models.checkpoint import load_checkpoint

    pdir = resolve_policy_dir(path)
    return load_checkpoint(pdir), pdir


def _train_seed_notes(checkpoints: dict, ds, indices: list[int], allow: bool) -> list[str]:
    """Header lines on the policies' recorded training seeds (``{spec: checkpoint}``); a ValueError naming
    every policy that trained on an evaluated demo, unless ``allow``."""
    from dexfuture.eval.protocol import check_train_seeds, demo_seeds

    trained = {f"policy {spec}": ckpt.train_seeds for spec, ckpt in checkpoints.items()}
    return check_train_seeds(trained, demo_seeds(ds.episodes, indices), allow=allow)


def train_average(cfg: TrainAverageCommand) -> Path:
    from dexfuture.train.averaging import run_checkpoints, save_average

    paths = run_checkpoints(cfg.run, cfg.first, cfg.last)
    out = save_average(paths, cfg.out)
    print(f"{out}: mean weights of {len(paths)} checkpoints ({', '.join(p.parent.name for p in paths)})")
    return out


def eval_policy(cfg: EvalPolicyCommand) -> list[dict]:
    """Roll the policy out on the split's demos → one metrics row per episode (SR, E_t, E_r, E_j, E_ft).

    Before any rollout the evaluated demos are checked against the seeds the checkpoint says it trained on.
    """
    from dataclasses import replace

    from dexfuture.eval.rollout import EvalConfig, evaluate_policy
    from dexfuture.eval.tables import per_task_markdown, summary_records, write_rows_csv
    from dexfuture.sim.env import EnvConfig, EpisodeData

    ckpt, pdir = _load_policy_for_eval(cfg.ckpt)
    target = cfg.target or ckpt.target
    ds = _open_dataset(cfg.data)
    tasks = None if cfg.tasks == "all" else cfg.tasks.split(",")
    indices = _chosen_episodes(cfg.data, ds, cfg.split, cfg.episodes, tasks)
    notes = _train_seed_notes({cfg.ckpt: ckpt}, ds, indices, cfg.allow_train_seeds)
    notes = [f"policy {pdir} (target={target})", *_protocol_notes(cfg, ds, indices), *notes]
    episodes = [EpisodeData.from_dataset(ds, i) for i in indices]
    video_dir = str(Path(cfg.out) / "videos") if cfg.out and not cfg.no_video else None
    rollout_cfg = EvalConfig(episodes_per_task=cfg.episodes, target=target, video_dir=video_dir)
    env_config = replace(ckpt.env_config or EnvConfig(), backend=cfg.backend)  # the engine is the evaluator's
    rows = evaluate_policy(ckpt.policy, episodes, rollout_cfg, env_config=env_config)
    print(per_task_markdown(rows, notes=notes))
    if cfg.out:
        write_rows_csv(rows, Path(cfg.out) / "eval.csv")
        write_rows_csv(summary_records({str(cfg.ckpt): rows}, baseline=None), Path(cfg.out) / "summary.csv")
    return rows


def _policy_label(spec: str, taken) -> str:
    """Table row name of a policy spec: the bundled name, else the folder name — or, for a checkpoint's
    ``.../<run>/checkpoints/iter_N/policy`` folder, ``<run>@iter_N``; made unique against ``taken``."""
    if spec.startswith("bundled:"):
        name = spec.split(":", 1)[1]
    else:
        path = Path(spec)
        name = path.name
        if name == "policy" and path.parent.parent.name == "checkpoints":
            name = f"{path.parent.parent.parent.name}@{path.parent.name}"
    label, k = name, 2
    while label in taken:
        label, k = f"{name} ({k})", k + 1
    return label


def eval_compare(cfg: EvalCompareCommand) -> dict[str, list[dict]]:
    """The PD floor and each policy on the same episodes → {row name: metrics rows}; prints one table (SR
    with 95 % intervals, every policy's paired McNemar test against the floor) and, with ``--out``, writes
    its numbers to ``summary.csv``.

    The dataset, every policy path, and every policy's recorded training seeds against the evaluated demos
    are checked first, so a typo in the last policy fails in a second, not after the floor and the other
    policies have run.
    """
    from dexfuture.eval.tables import BASELINE, comparison_markdown, summary_records, write_rows_csv

    ds = _open_dataset(cfg.data)
    indices = _chosen_episodes(cfg.data, ds, cfg.split, cfg.episodes)
    # every checkpoint loads (files, JSON, weights, layout version) before any work
    checkpoints = {spec: _load_policy_for_eval(spec)[0] for spec in cfg.policies}
    notes = [*_protocol_notes(cfg, ds, indices), *_train_seed_notes(checkpoints, ds, indices, cfg.allow_train_seeds)]
    shared = dict(data=cfg.data, split=cfg.split, min_episodes_per_task=cfg.min_episodes_per_task)
    results = {BASELINE: floor(FloorCommand(**shared, max_episodes_per_task=cfg.episodes,
                                            grasp_squeeze=cfg.floor_grasp_squeeze))}
    for spec in cfg.policies:
        name = _policy_label(spec, taken=results)
        results[name] = eval_policy(EvalPolicyCommand(
            ckpt=spec, **shared, episodes=cfg.episodes, out=Path(cfg.out) / name if cfg.out else None,
            no_video=cfg.no_video, allow_train_seeds=cfg.allow_train_seeds,
        ))  # fmt: skip
    table = comparison_markdown(results, baseline=BASELINE, notes=notes)
    if cfg.out:
        write_rows_csv(summary_records(results, baseline=BASELINE), Path(cfg.out) / "summary.csv")
    if cfg.markdown:
        Path(cfg.markdown).parent.mkdir(parents=True, exist_ok=True)
        Path(cfg.markdown).write_text(table + "\n")
    print(table)
    return results


def _hierarchy_inputs(cfg, specs: dict[str, str]):
    """The demos, policies and fold predictors of a Table 1 style run, every one loaded and checked (files,
    training seeds against the evaluated demos, encoder weights) before any rollout → (ds, indices,
    checkpoints, folds, encoder, notes)."""
    from dexfuture.eval.protocol import check_train_seeds, demo_seeds
    from dexfuture.models.encoders import make_encoder
    from dexfuture.models.predictor.checkpoint import check_encoder_weights, load_predictor

    ds = _open_dataset(cfg.data)
    indices = _chosen_episodes(cfg.data, ds, cfg.split, cfg.episodes)
    checkpoints = {key: _load_policy_for_eval(spec)[0] for key, spec in specs.items()}
    folds = [load_predictor(resolve_predictor_dir(p)) for p in cfg.predictors]
    trained = {f"policy {specs[k]}": c.train_seeds for k, c in checkpoints.items()}
    trained |= {f"predictor {p}": {t: set(s) for t, s in m.get("train_seeds", {}).items()}
                for p, (_, m) in zip(cfg.predictors, folds)}  # fmt: skip
    notes = [*_protocol_notes(cfg, ds, indices),
             *check_train_seeds(trained, demo_seeds(ds.episodes, indices), allow=cfg.allow_train_seeds)]  # fmt: skip
    encoder = None
    vision = [m for m, _ in folds if m.config.use_vision]
    if vision:
        encoder = make_encoder(vision[0].config.encoder)
        for p, (m, meta) in zip(cfg.predictors, folds):
            if m.config.use_vision:
                check_encoder_weights(p, meta, encoder.weights_sha256, encoder.name)
    notes += [*(f"{k}: {v}" for k, v in specs.items()),
              *(f"predictor {p}: trained on {', '.join(m.get('tasks', []))}"
                for p, (_, m) in zip(cfg.predictors, folds))]  # fmt: skip
    return ds, indices, checkpoints, folds, encoder, notes


def eval_table1(cfg: EvalTable1Command) -> dict[str, list[dict]]:
    """Table 1 on the embedded suite (``dexfuture.eval.table1``): the PD floor and every row on the same demos,
    in one run → {row: metrics rows}; markdown (overall with McNemar vs the floor, and per task), CSVs, chart."""
    from dexfuture.atomic import write_text_atomic
    from dexfuture.eval.table1 import default_rows, run_table1, sr_bar_chart
    from dexfuture.eval.tables import BASELINE, comparison_markdown, per_task_markdown, summary_records, write_rows_csv
    from dexfuture.sim.env import EpisodeData

    specs = {"mlp_demo": cfg.mlp, "linktf_demo": cfg.linktf, "linktf_none": cfg.linktf_none}
    if cfg.dexfuture:
        specs["dexfuture"] = cfg.dexfuture
    ds, indices, checkpoints, folds, encoder, notes = _hierarchy_inputs(cfg, specs)
    rows = default_rows(list(specs), cfg.roles.split(","), reanchored=cfg.timing == "aligned",
                        asynchronous=cfg.async_predictor, forecast_delay=cfg.forecast_delay)  # fmt: skip
    notes.append(f"rows: {len(rows)} + the PD floor; predicted targets refreshed every {cfg.refresh_stride} "
                 "control steps (60 Hz), interpolated between horizons in between")  # fmt: skip
    shared = dict(data=cfg.data, split=cfg.split, min_episodes_per_task=cfg.min_episodes_per_task)
    results = {}
    if cfg.timing == "clock":
        results[BASELINE] = floor(FloorCommand(**shared, max_episodes_per_task=cfg.episodes))
    else:  # the replay floor judges on the clock; its in-env twin (the PD drives on the demo target) is aligned
        notes.append("judged time-aligned: each state against the demo frame its motion reached (a pointer "
                     "advancing 0-30 frames a step; up to 1.5x the demo's length); the PD floor is the PD drives "
                     "following the demo target in the env")  # fmt: skip
    episodes = [EpisodeData.from_dataset(ds, i) for i in indices]
    policies = {k: (c.policy, c.env_config) for k, c in checkpoints.items()}
    out = Path(cfg.out)
    demo_obs = None
    if cfg.predictor_inputs == "demo":  # diagnostic: the predictor reads the recorded demo, not the rollout
        from dexfuture.models.encoders import ensure_features

        demo_obs = (ds, ensure_features(ds, encoder) if encoder is not None else None)
        notes.append("DIAGNOSTIC: the predicted rows' predictor reads the recorded test demo (open loop, "
                     "privileged), not the rollout")  # fmt: skip
    timings: dict[str, dict] = {}
    results |= run_table1(episodes, rows, policies, folds, episodes_per_task=cfg.episodes,
                          refresh_stride=cfg.refresh_stride, encoder=encoder, demo_observations=demo_obs,
                          video_dir=out / "videos" if cfg.video else None, timing=cfg.timing,
                          timings=timings)  # fmt: skip
    for name, t in timings.items():
        if "staleness" in t and t["staleness"]["refreshes"]:
            s = t["staleness"]
            notes.append(f"{name}: forecasts arrived {s['steps_sum'] / s['refreshes']:.2f} control steps after "
                         f"their window on average (max {s['steps_max']}), {t['env_steps'] / t['seconds']:.0f} env "
                         "steps/s")  # fmt: skip
    if cfg.timing == "aligned":
        results = {BASELINE: results.pop("PD drives, demo target"), **results}
    table = comparison_markdown(results, baseline=BASELINE, notes=notes)
    per_task = "\n\n".join(f"### {name}\n\n" + per_task_markdown(r) for name, r in results.items())
    records = summary_records(results, baseline=BASELINE)
    out.mkdir(parents=True, exist_ok=True)
    write_text_atomic(out / "table1.md", table + "\n")
    write_text_atomic(out / "table1_per_task.md", per_task + "\n")
    write_rows_csv(records, out / "summary.csv")
    write_rows_csv([dict(r, row=name) for name, rs in results.items() for r in rs], out / "episodes.csv")
    sr_bar_chart(records, out / "table1_sr.png")
    print(table)
    print(f"Table 1 in {out}/ (table1.md, table1_per_task.md, summary.csv, episodes.csv, table1_sr.png)")
    return results


def eval_strides(cfg: EvalStridesCommand) -> dict[str, list[dict]]:
    """The refresh-stride ablation: the policy with predicted targets refreshed every S steps, each S on the
    same demos → {"S = k": rows}; strides.md (SR, E_t, env steps/s, encode / predict ms per step)."""
    from dexfuture.atomic import write_text_atomic
    from dexfuture.eval.table1 import run_table1, stride_markdown, stride_rows
    from dexfuture.eval.tables import summary_records, write_rows_csv
    from dexfuture.sim.env import EpisodeData

    ds, indices, checkpoints, folds, encoder, notes = _hierarchy_inputs(cfg, {"policy": cfg.policy})
    episodes = [EpisodeData.from_dataset(ds, i) for i in indices]
    policies = {k: (c.policy, c.env_config) for k, c in checkpoints.items()}
    timings: dict[str, dict] = {}
    num_envs = 16
    rows = stride_rows("policy", cfg.role, [int(s) for s in cfg.strides])
    results = run_table1(episodes, rows, policies, folds, episodes_per_task=cfg.episodes, encoder=encoder,
                         num_envs=num_envs, timings=timings)  # fmt: skip
    table = "\n".join([*(f"- {n}" for n in notes), f"- predictor role: {cfg.role}", "", stride_markdown(
        results, timings, num_envs)])  # fmt: skip
    out = Path(cfg.out)
    out.mkdir(parents=True, exist_ok=True)
    write_text_atomic(out / "strides.md", table + "\n")
    write_rows_csv(summary_records(results, baseline=None), out / "summary.csv")
    write_rows_csv([dict(r, row=name) for name, rs in results.items() for r in rs], out / "episodes.csv")
    print(table)
    return results


def run_main_job(cfg: RunCommand) -> Path:
    """Demos of every task, contact sheet, episode video, tracking floor, and Table 1 of the bundled policies
    and predictors on fresh demos (unless ``eval_per_task`` is 0) → the output directory."""
    out = Path(cfg.out)
    data = out / "demos"
    workers = os.cpu_count() or 1
    generate(GenerateCommand(per_task=cfg.per_task, out=data, image_size=cfg.image_size, overwrite=True,
                             workers=workers))  # fmt: skip
    sheet(SheetCommand(data=data, out=out / "contact_sheet.png"))
    video(VideoCommand(data=data, episode=0, out=out / "episode0.mp4"))
    floor(FloorCommand(data=data, split="all", csv=out / "floor.csv", markdown=out / "tracking_floor.md"))
    made = "contact_sheet.png, episode0.mp4, tracking_floor.md, floor.csv"
    if cfg.eval_per_task > 0 and _run_bundled_table1(out, cfg.eval_per_task, workers):
        made += ", table1/ (table1.md, table1_per_task.md, summary.csv, episodes.csv, table1_sr.png)"
    print(f"main job done: {out}/ ({made})")
    return out


MAIN_JOB_EVAL_SEED = 2000  # the main job's Table 1 demos: seeds no shipped policy or predictor trained or was picked on


def _run_bundled_table1(out: Path, per_task: int, workers: int) -> bool:
    """Fresh demos of every task (seeds from ``MAIN_JOB_EVAL_SEED``: the shipped policies trained on seeds
    0–39 and were picked on the held-out ones among them, the predictors on fewer), then Table 1 on them:
    the PD floor, every bundled policy with its target, and the bundled fold predictors' predicted targets
    (each task by the fold that never saw it) followed by the PD drives, the demo-target transformer and,
    when one is bundled, the DexFuture policy; False if this install ships no policies or predictors."""
    from dexfuture.assets import bundled_policies, bundled_predictors

    policies, predictors = bundled_policies(), bundled_predictors()
    if not {"mlp_demo", "linktf_demo", "linktf_none"} <= set(policies) or not predictors:
        print("this install lacks the bundled policies or predictors: skipping Table 1")
        return False
    fresh = out / "eval_demos"
    generate(GenerateCommand(per_task=per_task, seed=MAIN_JOB_EVAL_SEED, out=fresh, no_rgb=True, image_size=64,
                             overwrite=True, workers=workers))  # fmt: skip
    eval_table1(EvalTable1Command(
        data=fresh, predictors=tuple(f"bundled:{n}" for n in predictors), roles="unseen", split="all",
        episodes=per_task, out=out / "table1",
        dexfuture="bundled:dexfuture" if "dexfuture" in policies else None,
    ))  # fmt: skip
    return True


# CLI path → (config, function); the parser is generated from this table
COMMANDS: dict[tuple[str, ...], tuple[type[Command], Callable]] = {
    ("tasks",): (TasksCommand, list_tasks),
    ("demos", "generate"): (GenerateCommand, generate),
    ("demos", "video"): (VideoCommand, video),
    ("demos", "sheet"): (SheetCommand, sheet),
    ("demos", "check"): (CheckCommand, check),
    ("data", "convert-oakink2"): (ConvertOakInk2Command, convert_oakink2),
    ("floor",): (FloorCommand, floor),
    ("train", "policy"): (TrainPolicyCommand, train_policy),
    ("train", "average"): (TrainAverageCommand, train_average),
    ("train", "predictor"): (TrainPredictorCommand, train_predictor),
    ("train", "export-predictor"): (ExportPredictorCommand, export_predictor),
    ("train", "dagger"): (TrainDaggerCommand, train_dagger),
    ("eval", "policy"): (EvalPolicyCommand, eval_policy),
    ("eval", "compare"): (EvalCompareCommand, eval_compare),
    ("eval", "predictor"): (EvalPredictorCommand, eval_predictor),
    ("eval", "predictor-horizons"): (EvalHorizonsCommand, eval_horizons),
    ("eval", "table1"): (EvalTable1Command, eval_table1),
    ("eval", "refresh-strides"): (EvalStridesCommand, eval_strides),
    ("data", "record-transitions"): (RecordTransitionsCommand, planning.record_transitions),
    ("train", "world-model"): (TrainWorldModelCommand, planning.train_world_model),
    ("eval", "table4"): (EvalTable4Command, planning.eval_table4),
    ("run",): (RunCommand, run_main_job),
}
