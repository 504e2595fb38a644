"""``dexfuture`` command line: demos, tracking floor, and the embedded main job.

Every subcommand parses into a typed config; bad flags or bad files end with one line on stderr
(``dexfuture: error: ...``) and exit status 2, never a traceback (set DEXFUTURE_DEBUG=1 to see one).
"""

from __future__ import annotations

import argparse
import logging
import os
import sys
import time
from pathlib import Path

log = logging.getLogger("dexfuture")


def _add_tasks_arg(p: argparse.ArgumentParser, default: str = "all") -> None:
    p.add_argument("--tasks", default=default, help="comma-separated task names, or 'all' (see `dexfuture tasks`)")


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="dexfuture", description=__doc__.splitlines()[0])
    sub = parser.add_subparsers(dest="command", required=True)

    sub.add_parser("tasks", help="list the registered tasks and their splits")

    demos = sub.add_parser("demos", help="procedural demonstrations").add_subparsers(dest="demos_cmd", required=True)
    g = demos.add_parser("generate", help="generate demos of tasks into a dataset directory")
    _add_tasks_arg(g)
    g.add_argument("--per-task", type=int, default=4, help="demos per task (seeds seed..seed+N-1)")
    g.add_argument("--seed", type=int, default=0)
    g.add_argument("--out", required=True, help="dataset directory to create")
    g.add_argument("--no-rgb", action="store_true", help="skip rendering egocentric RGB")
    g.add_argument("--image-size", type=int, default=224)
    g.add_argument("--overwrite", action="store_true")
    g.add_argument("--workers", type=int, default=1, help="processes generating demos in parallel")
    v = demos.add_parser("video", help="mp4 of one episode from the egocentric camera")
    v.add_argument("--data", required=True)
    v.add_argument("--episode", type=int, default=0)
    v.add_argument("--out", required=True)
    s = demos.add_parser("sheet", help="one PNG with a tool-use frame of every task")
    s.add_argument("--data", required=True)
    s.add_argument("--out", required=True)
    c = demos.add_parser("check", help="plausibility table (penetration, contact) over seeds")
    _add_tasks_arg(c)
    c.add_argument("--seeds", type=int, default=5)

    f = sub.add_parser("floor", help="tracking floor: replay demos with a plain PD controller")
    f.add_argument("--data", required=True, help="dataset directory (from `demos generate`)")
    f.add_argument("--split", default="heldout", choices=["train", "heldout", "all"])
    f.add_argument("--max-episodes-per-task", type=int, default=0, help="0 = all")
    f.add_argument("--csv", default=None, help="write per-episode rows here")
    f.add_argument("--markdown", default=None, help="write the per-task table here")

    tr = sub.add_parser("train", help="training").add_subparsers(dest="train_cmd", required=True)
    tp = tr.add_parser("policy", help="PPO on the tracking env (resumes from --out if a checkpoint exists)")
    tp.add_argument("--data", required=True, help="dataset of demos (references)")
    tp.add_argument("--target", default="demo", choices=["demo", "none"])
    tp.add_argument("--arch", default="linktf", choices=["linktf", "mlp"])
    _add_tasks_arg(tp)
    tp.add_argument("--out", required=True, help="run folder")
    tp.add_argument("--iterations", type=int, default=100)
    tp.add_argument("--num-envs", type=int, default=32)
    tp.add_argument("--horizon", type=int, default=32)
    tp.add_argument("--minibatch", type=int, default=1024)
    tp.add_argument("--seed", type=int, default=0)
    tp.add_argument("--checkpoint-every", type=int, default=10)
    tp.add_argument("--no-resume", action="store_true")
    tp.add_argument("--wrist-action", default="pose", choices=["pose", "force"],
                    help="pose: goal of the impedance wrist drive (default); force: wrist wrench")
    tp.add_argument("--action-base", default="target", choices=["target", "current"],
                    help="what a = 0 means: track the target's next state (default) or hold still")
    tp.add_argument("--thresholds", default="train", choices=["train", "test"],
                    help="failure thresholds that end training episodes: train = test × 1.5 (default), or test")
    tp.add_argument("--first-frame-start", type=float, default=0.0,
                    help="probability that a training episode starts at frame 0 instead of a random frame")
    tp.add_argument("--task-sampling", default="uniform", choices=["uniform", "failure"],
                    help="new training episodes: uniform over demos, or tasks weighted by recent failure rate")
    tp.add_argument("--epochs", type=int, default=5, help="PPO epochs per iteration")
    tp.add_argument("--lr", type=float, default=3e-4, help="initial learning rate (KL-adaptive)")
    tp.add_argument("--kl-target", type=float, default=0.008)
    tp.add_argument("--max-log-std", type=float, default=None,
                    help="ceiling on the policy's log std, kept after every update (fine-tuning with less noise)")
    tp.add_argument("--init-log-std", type=float, default=None,
                    help="initial log std of the Gaussian policy, in action units (default: PolicyConfig's, -2)")
    tp.add_argument("--torch-threads", type=int, default=0, help="0 = torch default")

    ev = sub.add_parser("eval", help="evaluation").add_subparsers(dest="eval_cmd", required=True)
    ep = ev.add_parser("policy", help="SR, E_t, E_r, E_j, E_ft per task on held-out demos")
    ep.add_argument("--ckpt", required=True,
                    help="bundled:NAME, policy folder, checkpoint folder, or run folder (uses latest)")
    ep.add_argument("--data", required=True)
    ep.add_argument("--target", default=None, choices=["demo", "none"], help="default: the one it was trained with")
    _add_tasks_arg(ep)
    ep.add_argument("--split", default="heldout", choices=["train", "heldout", "all"])
    ep.add_argument("--episodes", type=int, default=5, help="episodes per task")
    ep.add_argument("--out", default=None, help="folder for eval.csv and one mp4 per task")
    ep.add_argument("--no-video", action="store_true", help="with --out: write eval.csv only (rendering is slow)")

    ec = ev.add_parser("compare", help="PD floor and several policies on the same held-out demos, one table")
    ec.add_argument("--data", required=True)
    ec.add_argument("--policies", required=True, help="comma-separated: bundled:NAME, policy/checkpoint/run folders")
    ec.add_argument("--split", default="heldout", choices=["train", "heldout", "all"])
    ec.add_argument("--episodes", type=int, default=5, help="episodes per task")
    ec.add_argument("--out", default=None, help="folder for each policy's eval.csv and videos")
    ec.add_argument("--markdown", default=None, help="write the comparison table here")
    ec.add_argument("--no-video", action="store_true", help="with --out: write eval.csv files only")

    r = sub.add_parser("run", help="main job: demos of every task, contact sheet, video, tracking floor")
    r.add_argument("--out", default="runs/main", help="output directory")
    r.add_argument("--per-task", type=int, default=2)
    r.add_argument("--image-size", type=int, default=224)
    r.add_argument("--eval-per-task", type=int, default=2,
                   help="held-out demos per task the bundled policies are evaluated on (0 = skip)")
    return parser


def _cmd_tasks(args) -> None:
    from dexfuture.sim.tasks import get_task, registered_tasks

    print(f"{'name':<18} {'paper id':<9} {'split':<8} tool / object")
    for name in registered_tasks():
        t = get_task(name)
        print(f"{name:<18} {t.paper_id:<9} {t.split:<8} {t.tool} / {t.object}")


def _cmd_generate(args) -> Path:
    from dexfuture.data.demos.generate import GenerateConfig, generate_dataset, resolve_tasks

    if args.per_task < 1:
        raise ValueError(f"--per-task must be ≥ 1, got {args.per_task}")
    if not 32 <= args.image_size <= 1024:
        raise ValueError(f"--image-size must be in [32, 1024], got {args.image_size}")
    cfg = GenerateConfig(
        tasks=tuple(resolve_tasks(args.tasks)), per_task=args.per_task, seed=args.seed,
        render=not args.no_rgb, image_size=args.image_size, overwrite=args.overwrite,
        workers=max(1, getattr(args, "workers", 1)),
    )  # fmt: skip
    t0 = time.time()
    out = generate_dataset(args.out, cfg)
    n = len(cfg.tasks) * cfg.per_task
    print(f"wrote {n} demos to {out} in {time.time() - t0:.1f} s ({60 * n / (time.time() - t0):.1f} demos/min)")
    return out


def _cmd_video(args) -> None:
    from dexfuture.data.dataset import DemoDataset
    from dexfuture.eval.video import episode_video

    ds = DemoDataset(args.data)
    if not 0 <= args.episode < ds.num_episodes:
        raise ValueError(f"--episode {args.episode} out of range: {args.data} has {ds.num_episodes} episodes")
    print(episode_video(ds, args.episode, args.out))


def _cmd_sheet(args) -> None:
    from dexfuture.data.dataset import DemoDataset
    from dexfuture.eval.video import contact_sheet

    print(contact_sheet(DemoDataset(args.data), args.out))


def _cmd_check(args) -> None:
    from dexfuture.data.demos.base import record_demo
    from dexfuture.data.demos.generate import make_demo, resolve_tasks, scene_config

    print(f"{'task':<18} {'seed':>4} {'frames':>6} {'pen mm':>7} {'contact':>7} {'drift m':>9}")
    for name in resolve_tasks(args.tasks):
        for seed in range(args.seeds):
            scene, demo = make_demo(name, seed, scene_config(224))
            _, _, rep = record_demo(scene, demo)
            print(f"{name:<18} {seed:>4} {rep.num_frames:>6} {1000 * rep.max_penetration_m:>7.1f} "
                  f"{rep.use_contact_fraction:>7.2f} {rep.max_attach_drift_m:>9.1e}")  # fmt: skip


def _cmd_floor(args) -> list[dict]:
    from dexfuture.data.dataset import DemoDataset
    from dexfuture.eval.floor import FloorConfig, replay_pd
    from dexfuture.eval.tables import floor_markdown, write_rows_csv
    from dexfuture.metrics import group_by_task

    ds = DemoDataset(args.data)
    split = None if args.split == "all" else args.split
    indices = ds.episode_indices(split=split)
    if args.max_episodes_per_task:
        per: dict[str, int] = {}
        keep = []
        for i in indices:
            task = ds.episodes[i]["task"]
            if per.get(task, 0) < args.max_episodes_per_task:
                per[task] = per.get(task, 0) + 1
                keep.append(i)
        indices = keep
    if not indices:
        raise ValueError(f"{args.data}: no episodes in split {args.split!r}")
    from tqdm import tqdm

    rows = []
    fields = [f for f in ds.frame_fields if f != "rgb"]
    for i in tqdm(indices, desc="floor", unit="ep"):
        rows.append(replay_pd(ds.episode(i, fields=fields), ds.episodes[i], FloorConfig()))
    table = floor_markdown(group_by_task(rows), rows)
    print(table)
    if args.csv:
        write_rows_csv(rows, args.csv)
    if args.markdown:
        Path(args.markdown).parent.mkdir(parents=True, exist_ok=True)
        Path(args.markdown).write_text(table + "\n")
    return rows


def _cmd_train_policy(args) -> None:
    from dexfuture.data.demos.generate import resolve_tasks
    from dexfuture.train.ppo.algorithm import PPOHyperParams
    from dexfuture.train.ppo.runner import PPORunner, TrainConfig

    for name in ("iterations", "num_envs", "horizon", "minibatch", "epochs"):
        if getattr(args, name) < 1:
            raise ValueError(f"--{name.replace('_', '-')} must be ≥ 1, got {getattr(args, name)}")
    cfg = TrainConfig(
        data=args.data, out=args.out, target=args.target, arch=args.arch,
        tasks=tuple(resolve_tasks(args.tasks)) if args.tasks != "all" else (), iterations=args.iterations,
        horizon=args.horizon, num_envs=args.num_envs, seed=args.seed, checkpoint_every=args.checkpoint_every,
        ppo=PPOHyperParams(minibatch=args.minibatch, epochs=args.epochs, lr=args.lr, kl_target=args.kl_target,
                           max_log_std=args.max_log_std),
        env={"wrist_action": args.wrist_action, "action_base": args.action_base, "thresholds": args.thresholds,
             "first_frame_start": args.first_frame_start, "task_sampling": args.task_sampling},
        torch_threads=args.torch_threads,
        policy={} if args.init_log_std is None else {"init_log_std": args.init_log_std},
    )  # fmt: skip
    runner = PPORunner(cfg, resume=not args.no_resume)
    rows = runner.train()
    if rows:
        last = rows[-1]
        print(f"iteration {last['iteration']}: reward {last['reward/total']:.2f}, "
              f"SR {last.get('episode/SR', float('nan')):.1f} %, {last['steps_per_s']:.0f} env steps/s")  # fmt: skip
    print(f"checkpoints in {args.out}/checkpoints (latest: {(Path(args.out) / 'latest').read_text().strip()})")


def resolve_policy_dir(path: str) -> Path:
    """A policy folder from: ``bundled:NAME`` (shipped with the package), a policy folder, a checkpoint
    folder, or a run folder (its latest checkpoint)."""
    if path.startswith("bundled:"):
        from dexfuture.assets import bundled_policy

        return bundled_policy(path.split(":", 1)[1])
    p = Path(path)
    if (p / "config.json").is_file() and (p / "model.safetensors").is_file():
        return p
    if (p / "policy").is_dir():
        return p / "policy"
    if (p / "latest").is_file():
        return p / (p / "latest").read_text().strip() / "policy"
    raise FileNotFoundError(f"{path}: not a policy, checkpoint or run folder (no config.json/model.safetensors)")


def _cmd_eval_policy(args) -> list[dict]:
    import json

    from dexfuture.data.dataset import DemoDataset
    from dexfuture.eval.rollout import EvalConfig, evaluate_policy
    from dexfuture.eval.tables import floor_markdown, write_rows_csv
    from dexfuture.metrics import group_by_task
    from dexfuture.models.policy import load_policy
    from dexfuture.sim.env import EnvConfig, load_episodes
    from dexfuture.train.ppo.runner import TRACKING_FILE

    pdir = resolve_policy_dir(args.ckpt)
    policy = load_policy(pdir)
    # the policy folder says which target and env settings it trained with (tracking.json)
    tracking = pdir / TRACKING_FILE
    run_cfg = json.loads(tracking.read_text()) if tracking.is_file() else {}
    target = args.target or run_cfg.get("target", "demo")
    env_config = EnvConfig(**run_cfg.get("env", {}))
    ds = DemoDataset(args.data)
    tasks = None if args.tasks == "all" else args.tasks.split(",")
    episodes = load_episodes(ds, split=None if args.split == "all" else args.split, tasks=tasks)
    cfg = EvalConfig(episodes_per_task=args.episodes, target=target,
                     video_dir=str(Path(args.out) / "videos") if args.out and not args.no_video else None)  # fmt: skip
    rows = evaluate_policy(policy, episodes, cfg, env_config=env_config)
    print(f"policy {pdir} (target={target}), {len(rows)} episodes")
    print(floor_markdown(group_by_task(rows), rows))
    if args.out:
        write_rows_csv(rows, Path(args.out) / "eval.csv")
    return rows


def _cmd_run(args) -> None:
    out = Path(args.out)
    data = out / "demos"
    ns = argparse.Namespace
    _cmd_generate(ns(tasks="all", per_task=args.per_task, seed=0, out=str(data), no_rgb=False,
                     image_size=args.image_size, overwrite=True, workers=os.cpu_count() or 1))  # fmt: skip
    _cmd_sheet(ns(data=str(data), out=str(out / "contact_sheet.png")))
    _cmd_video(ns(data=str(data), episode=0, out=str(out / "episode0.mp4")))
    _cmd_floor(ns(data=str(data), split="all", max_episodes_per_task=0, csv=str(out / "floor.csv"),
                  markdown=str(out / "tracking_floor.md")))  # fmt: skip
    made = "contact_sheet.png, episode0.mp4, tracking_floor.md, floor.csv"
    if args.eval_per_task > 0:
        _run_bundled_policies(out, args.eval_per_task)
        made += ", policies.md, policies/<name>/eval.csv + videos"
    print(f"main job done: {out}/ ({made})")


def _run_bundled_policies(out: Path, per_task: int) -> None:
    """Held-out demos (seed % 5 == 4) of every task, then the PD floor and every bundled policy on them."""
    from dexfuture.assets import bundled_policies

    names = bundled_policies()
    if not names:
        print("no bundled policies in this install: skipping the policy evaluation")
        return
    heldout = out / "heldout_demos"
    _cmd_generate(argparse.Namespace(tasks="all", per_task=5 * per_task, seed=0, out=str(heldout), no_rgb=True,
                                     image_size=64, overwrite=True, workers=os.cpu_count() or 1))  # fmt: skip
    _cmd_eval_compare(argparse.Namespace(
        data=str(heldout), policies=",".join(f"bundled:{n}" for n in names), split="heldout", episodes=per_task,
        out=str(out / "policies"), markdown=str(out / "policies.md"), no_video=False,
    ))  # fmt: skip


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


def _cmd_eval_compare(args) -> dict[str, list[dict]]:
    """The PD floor and each policy on the same episodes → one comparison table (markdown)."""
    from dexfuture.eval.tables import comparison_markdown
    from dexfuture.metrics import summarize

    ns = argparse.Namespace
    specs = [p for p in args.policies.split(",") if p]
    if not specs:
        raise ValueError("--policies: give at least one policy (bundled:NAME or a folder)")
    results = {"PD floor": _cmd_floor(ns(data=args.data, split=args.split, max_episodes_per_task=args.episodes,
                                         csv=None, markdown=None))}  # fmt: skip
    for spec in specs:
        name = _policy_label(spec, taken=results)
        out = str(Path(args.out) / name) if args.out else None
        results[name] = _cmd_eval_policy(ns(ckpt=spec, data=args.data, target=None, tasks="all", split=args.split,
                                            episodes=args.episodes, out=out, no_video=args.no_video))  # fmt: skip
    table = comparison_markdown({k: summarize(v) for k, v in results.items()}, results)
    if args.markdown:
        Path(args.markdown).parent.mkdir(parents=True, exist_ok=True)
        Path(args.markdown).write_text(table + "\n")
    print(table)
    return results


COMMANDS = {
    "tasks": _cmd_tasks, "floor": _cmd_floor, "run": _cmd_run,
    ("demos", "generate"): _cmd_generate, ("demos", "video"): _cmd_video,
    ("demos", "sheet"): _cmd_sheet, ("demos", "check"): _cmd_check,
    ("train", "policy"): _cmd_train_policy, ("eval", "policy"): _cmd_eval_policy,
    ("eval", "compare"): _cmd_eval_compare,
}  # fmt: skip


def main(argv: list[str] | None = None) -> int:
    logging.basicConfig(level=logging.WARNING, format="%(levelname)s %(name)s: %(message)s")
    log.setLevel(logging.INFO)
    args = build_parser().parse_args(argv)
    sub = {"demos": "demos_cmd", "train": "train_cmd", "eval": "eval_cmd"}.get(args.command)
    key = (args.command, getattr(args, sub)) if sub else args.command
    try:
        COMMANDS[key](args)
    except (ValueError, KeyError, FileNotFoundError, FileExistsError, RuntimeError) as e:
        if os.environ.get("DEXFUTURE_DEBUG"):
            raise
        msg = e.args[0] if isinstance(e, KeyError) and e.args else str(e)
        print(f"dexfuture: error: {' '.join(str(msg).split())}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
