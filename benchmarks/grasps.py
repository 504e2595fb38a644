"""Grasp physics: how deep the hands sit inside their tools and how hard they grip, at reset, under the PD
floor and under learned policies.

    python benchmarks/grasps.py [--tasks all] [--per-task 8] [--seed 5000] [--starts 4] [--no-floor]
        [--data DIR [--split heldout]] [--policy SPEC[,SPEC...]]... [--num-envs 16] [--threads 1] [--json OUT]
        [--grasp-squeeze RAD]

Demos are generated like ``dexfuture demos generate --seed SEED --per-task N`` (demo i of a task has
seed SEED + i), or, with ``--data``, are a dataset's episodes: the first ``--per-task`` (0 = all) of each
task of ``--split``, in dataset order (the ones ``dexfuture floor`` and ``eval compare`` pick). For each,
with :class:`dexfuture.sim.contacts.ContactReader`:

- **reset**: the demo's frame 0 and ``--starts`` random frames are written kinematically and settled
  the way the env and the floor start an episode (:func:`dexfuture.sim.physics.settle_reference_frame` onto the
  squeezed reference fingers), then ``mj_forward`` at rest;
- **floor**: the PD floor (:func:`dexfuture.eval.floor.replay_pd`) replays the demo; every control step
  it reaches is read;
- **policy** (``--policy SPEC``, repeatable or comma-separated; a spec as ``dexfuture eval policy --ckpt``
  takes: ``bundled:NAME``, a policy, checkpoint or run folder): the policy's deterministic rollout from
  frame 0 in the tracking env it trained with, test-mode failure rule
  (:func:`dexfuture.eval.rollout.evaluate_policy`); every step is read, each episode's last included (the
  observer runs right after the physics, before the env resets a finished env).

Per state: the deepest hand–entity penetration (mm; palm and fingers, both hands), and for each hand
that the demo says holds its entity at that frame, the summed normal force on it (N) and that force
over the entity's weight. Which hand holds its entity when is the demo script's hold intervals; for a
dataset episode those of its procedural twin (the task's generator at the episode's seed), trusted only
where the twin reproduces the stored phases, finger angles and wrist rotations: an episode without one
adds penetration samples only. Tables give median / p95 / max over states, and the episodes' success
(floor and policies). The known script faults
(docs/policies.md, "Known limits") are measured from the same floor episodes:

- shear_paper: how far (mm) the sheet is from its reference after 8 floor steps;
- stir_bowl: the reference's peak left-hand joint speed in the release (rad/s) and the largest
  left-hand joint lag behind the reference over the release (rad);
- wipe_board_small: the largest error (rad) of the right index finger's flexion joints in the use phase;
- pour_mug: the fraction of seeds whose mug moves more than 1 cm in the right hand's wrist frame (or is
  lost: the episode fails) while the demo holds it.
"""

from __future__ import annotations

import argparse
import json
import time
from dataclasses import dataclass, field, replace

import mujoco
import numpy as np
from tqdm import tqdm

from dexfuture.cli.commands import resolve_policy_dir  # a spec means what it means to `eval policy --ckpt`
from dexfuture.data.demos.base import PHASES, record_demo
from dexfuture.data.demos.generate import make_demo, resolve_tasks, scene_config
from dexfuture.data.io import DemoDataset
from dexfuture.eval.floor import FloorConfig, replay_pd, scene_for_episode
from dexfuture.eval.protocol import check_train_seeds, demo_seeds, select_episodes
from dexfuture.eval.rollout import EvalConfig, evaluate_policy
from dexfuture.geometry.rotations import quat_conj, quat_rotate, wxyz_to_xyzw
from dexfuture.models.checkpoint import PolicyCheckpoint, load_checkpoint
from dexfuture.sim.contacts import ContactReader
from dexfuture.sim.env import EnvConfig, EpisodeData
from dexfuture.sim.hands.mano import DOF_NAMES
from dexfuture.sim.physics import GRASP_SQUEEZE, settle_reference_frame, squeezed_fingers
from dexfuture.sim.scene import HAND_ENTITY_SLOT, Scene

SLIP_M = 0.01  # a held mug that moves this far in its wrist frame has slipped
INDEX_FLEX = [DOF_NAMES.index(f"j_index{s}") for s in ("1z", "2", "3")]
TWIN_ATOL = 1e-4  # rad: a dataset episode's procedural twin reproduces its stored angles within this (float32)


@dataclass
class Demo:
    """One reference episode, measured by every source (reset, floor, each policy)."""

    episode: EpisodeData  # frames (T, ...), entities, meta (task, seed, entities, phase): what the policies track
    scene: Scene  # its scene: the reset settling, the floor's readings
    held: np.ndarray | None  # (T, 2) bool, hand h holds its entity at frame t; None: not known

    @property
    def task(self) -> str:
        return self.episode.task

    @property
    def seed(self) -> int:
        return int(self.episode.meta.get("seed", -1))

    @property
    def phase(self) -> np.ndarray:
        """(T,) index into PHASES (all 0 where the episode records none)."""
        return np.asarray(self.episode.meta.get("phase", np.zeros(self.episode.length, int)))

    def held_at(self, t: int) -> np.ndarray:
        """(2,) bool: which hand holds its entity at frame ``t`` (neither where not known)."""
        if self.held is None:
            return np.zeros(2, bool)
        return self.held[min(t, len(self.held) - 1)]


def generated_demos(tasks: list[str], per_task: int, seed: int) -> list[Demo]:
    """Demo i of each task at seed ``seed + i``, recorded like ``dexfuture demos generate`` (no RGB)."""
    demos = []
    for task in tasks:
        for i in range(per_task):
            scene, demo = make_demo(task, seed + i, scene_config(64))
            frames, _, _ = record_demo(scene, demo)
            meta = {"task": task, "seed": seed + i, "entities": [e.to_json() for e in scene.entities],
                    "phase": demo.phase.tolist()}  # fmt: skip
            episode = EpisodeData(len(demos), task, frames, list(scene.entities), meta)
            demos.append(Demo(episode, scene, demo.attached))
    return demos


def dataset_demos(path: str, split: str, per_task: int, tasks: list[str] | None) -> list[Demo]:
    """The first ``per_task`` (0 = all) episodes of each task of ``split`` of the dataset at ``path``."""
    ds = DemoDataset(path)
    indices = select_episodes(ds.episodes, ds.episode_indices(split=None if split == "all" else split, tasks=tasks),
                              per_task)  # fmt: skip
    if not indices:
        raise ValueError(f"{path}: no episodes in split {split!r}" + (f" of tasks {','.join(tasks)}" if tasks else ""))
    demos = []
    for i in indices:
        episode = EpisodeData.from_dataset(ds, i)
        demos.append(Demo(episode, scene_for_episode(episode.meta, scene_config(64)), twin_hold_intervals(episode)))
    return demos


def twin_hold_intervals(episode: EpisodeData) -> np.ndarray | None:
    """(T, 2) bool hold intervals of a dataset episode from its procedural twin; None where there is no
    twin (no seed, a recorded task) or it does not reproduce the episode (a dataset of older scripts)."""
    seed = episode.meta.get("seed")
    if not isinstance(seed, int) or isinstance(seed, bool) or seed < 0:
        return None
    try:
        _, demo = make_demo(episode.task, seed, scene_config(64))
    except KeyError:  # a task without a demo generator
        return None
    f = episode.frames
    same = (
        demo.num_frames == episode.length
        and np.array_equal(demo.phase, np.asarray(episode.meta.get("phase", [])))
        and np.allclose(demo.joint_pos, f["joint_pos"], atol=TWIN_ATOL)
        and np.allclose(demo.wrist_quat, f["wrist_quat"], atol=TWIN_ATOL)
    )
    return demo.attached if same else None


@dataclass
class Samples:
    """Per-state samples of one task in one setting (reset or floor)."""

    depth_mm: list[float] = field(default_factory=list)  # deepest penetration per state
    grip_n: list[float] = field(default_factory=list)  # per holding hand and state
    grip_ratio: list[float] = field(default_factory=list)

    def add(self, contacts, held: np.ndarray) -> None:
        self.depth_mm.append(1000.0 * contacts.max_depth_m())
        force, ratio = contacts.own_grip()
        for h in np.flatnonzero(held):
            if np.isfinite(force[h]):
                self.grip_n.append(float(force[h]))
                self.grip_ratio.append(float(ratio[h]))


def settled_contacts(scene, reader: ContactReader, frames, t: int, squeeze: float = GRASP_SQUEEZE):
    """Contacts of reference frame ``t`` after the reset's grasp settling, read at rest."""
    data = mujoco.MjData(scene.model)
    targets = squeezed_fingers(scene, frames["joint_pos"][t], squeeze)
    settle_reference_frame(scene, data, frames, t, targets)
    data.ctrl[scene.actuator_ids.reshape(-1)] = targets.reshape(-1)
    mujoco.mj_forward(scene.model, data)
    return reader.read(data)


def in_wrist(data, scene, hand: int, slot: int) -> np.ndarray:
    """Position (3,) of entity ``slot`` in hand ``hand``'s wrist frame."""
    wq = wxyz_to_xyzw(data.xquat[scene.wrist_body_ids[hand]])
    return quat_rotate(quat_conj(wq), data.xpos[scene.entity_body_ids[slot]] - data.xpos[scene.wrist_body_ids[hand]])


def ref_in_wrist(frames, t: int, hand: int, slot: int) -> np.ndarray:
    wq = frames["wrist_quat"][t, hand]
    return quat_rotate(quat_conj(wq), frames["entity_pos"][t, slot] - frames["wrist_pos"][t, hand])


def run_episode(demo: Demo, starts: int, floor: bool, reset: Samples, rolled: Samples,
                squeeze: float = GRASP_SQUEEZE) -> dict:
    """Reset samples of ``demo`` (and, with ``floor``, the floor's samples and its script-fault measures), the
    reference's flexion targets closed by ``squeeze`` rad."""
    task, seed, scene, frames = demo.task, demo.seed, demo.scene, demo.episode.frames
    held = demo.held if demo.held is not None else np.zeros((demo.episode.length, 2), bool)
    reader = ContactReader(scene)
    rng = np.random.default_rng(seed if seed >= 0 else demo.episode.index)
    t_len = demo.episode.length
    for t in [0, *rng.integers(1, t_len - 1, starts)]:
        reset.add(settled_contacts(scene, reader, frames, int(t), squeeze), held[t])
    out = {"task": task, "seed": seed, "episode": demo.episode.index, "held_known": demo.held is not None}
    if not floor:
        return out
    phase = demo.phase
    log = {"sheet_8": np.nan, "index_err": 0.0, "left_lag_release": 0.0, "mug_drift": 0.0}

    def observe(t: int, scene_, data) -> None:
        rolled.add(reader.read(data), held[t])
        q = data.qpos[scene.joint_qpos_adr]
        if t == 8:
            log["sheet_8"] = float(np.linalg.norm(data.xpos[scene.entity_body_ids[1]] - frames["entity_pos"][8, 1]))
        if PHASES[phase[t]] == "use":
            log["index_err"] = max(
                log["index_err"], float(np.abs(q[0, INDEX_FLEX] - frames["joint_pos"][t, 0, INDEX_FLEX]).max())
            )
        if PHASES[phase[t]] == "release":
            log["left_lag_release"] = max(
                log["left_lag_release"], float(np.abs(q[1] - frames["joint_pos"][t, 1]).max())
            )
        if held[t, 0]:
            drift = np.linalg.norm(in_wrist(data, scene, 0, HAND_ENTITY_SLOT[0]) - ref_in_wrist(frames, t, 0, 0))
            log["mug_drift"] = max(log["mug_drift"], float(drift))

    row = replay_pd(frames, demo.episode.meta, FloorConfig(grasp_squeeze=squeeze), observe=observe)
    release = phase == PHASES.index("release")
    left_speed = np.abs(frames["joint_vel"][release, 1]).max() if release.any() else 0.0
    held_until = int(np.flatnonzero(held[:, 0]).max()) if held[:, 0].any() else 0
    survived = bool(row.get("survived", row["success"]))
    slipped = log["mug_drift"] > SLIP_M or (not survived and row["steps"] < held_until)
    out.update(success=bool(row["success"]), survived=survived, steps=int(row["steps"]),
               failed_by=row.get("failed_by"), sheet_8_mm=1000 * log["sheet_8"],
               index_err_rad=log["index_err"], release_speed_rad_s=float(left_speed),
               left_lag_release_rad=log["left_lag_release"], mug_drift_mm=1000 * log["mug_drift"],
               mug_slipped=bool(slipped))  # fmt: skip
    return out


def policy_samples(
    checkpoint: PolicyCheckpoint, demos: list[Demo], *, num_envs: int, threads: int
) -> tuple[dict[str, Samples], list[dict]]:
    """({task: samples}, metrics rows) of the policy's deterministic rollouts from frame 0 of every demo."""
    by_index = {d.episode.index: d for d in demos}
    samples = {task: Samples() for task in dict.fromkeys(d.task for d in demos)}
    readers: dict[int, ContactReader] = {}  # per episode: its scene is built alike in whichever env runs it

    def observe(env_index: int, episode: EpisodeData, frame: int, scene: Scene, data: mujoco.MjData) -> None:
        if episode.index not in readers:
            readers[episode.index] = ContactReader(scene)
        samples[episode.task].add(readers[episode.index].read(data), by_index[episode.index].held_at(frame))

    env_config = replace(checkpoint.env_config or EnvConfig(), num_threads=threads)
    most = max(sum(d.task == task for d in demos) for task in samples)
    config = EvalConfig(episodes_per_task=most, target=checkpoint.target, num_envs=num_envs)
    rows = evaluate_policy(checkpoint.policy, [d.episode for d in demos], config, env_config=env_config,
                           observe=observe)  # fmt: skip
    return samples, rows


def stats(values) -> str:
    v = np.asarray(values, float)
    if not len(v):
        return "– | – | –"
    return f"{np.median(v):.2f} | {np.percentile(v, 95):.2f} | {v.max():.2f}"


def table(title: str, samples: dict[str, Samples], success: dict[str, list[bool]] | None = None) -> str:
    """Markdown: one row per task (and all), median / p95 / max of each measure; ``success`` ``{task: per
    episode}`` adds a column of successful episodes."""
    won = "" if success is None else " success |"
    lines = [f"**{title}**", "",
             f"| task |{won} states | pen. median (mm) | p95 | max | grip median (N) | p95 | max "
             "| grip/weight median | p95 | max |", "|---|" + "---:|" * (10 + (success is not None))]  # fmt: skip

    def won_cell(values) -> str:
        return "" if success is None else f" {sum(values)}/{len(values)} |"

    everything = Samples()
    for task, s in samples.items():
        lines.append(f"| {task} |{won_cell((success or {}).get(task, []))} {len(s.depth_mm)} | {stats(s.depth_mm)} "
                     f"| {stats(s.grip_n)} | {stats(s.grip_ratio)} |")  # fmt: skip
        for k in ("depth_mm", "grip_n", "grip_ratio"):
            getattr(everything, k).extend(getattr(s, k))
    every = [v for values in (success or {}).values() for v in values]
    lines.append(f"| **all** |{won_cell(every)} {len(everything.depth_mm)} | {stats(everything.depth_mm)} "
                 f"| {stats(everything.grip_n)} | {stats(everything.grip_ratio)} |")  # fmt: skip
    return "\n".join(lines)


def success_by_task(rows: list[dict]) -> dict[str, list[bool]]:
    by: dict[str, list[bool]] = {}
    for row in rows:
        by.setdefault(row["task"], []).append(bool(row["success"]))
    return by


def fault_table(episodes: list[dict]) -> str:
    by = {}
    for e in episodes:
        by.setdefault(e["task"], []).append(e)
    lines = ["**script faults (PD floor)**", "", "| task | measure | per seed | summary |", "|---|---|---|---|"]

    def row(task, name, key, fmt, summary):
        if task not in by:
            return
        vals = [e[key] for e in by[task]]
        lines.append(f"| {task} | {name} | {' '.join(fmt.format(v) for v in vals)} | {summary(vals)} |")

    row(
        "shear_paper",
        "sheet off its reference after 8 steps (mm)",
        "sheet_8_mm",
        "{:.1f}",
        lambda v: f"median {np.median(v):.1f}, max {np.max(v):.1f}",
    )
    row(
        "stir_bowl",
        "reference's peak left-hand joint speed in the release (rad/s)",
        "release_speed_rad_s",
        "{:.1f}",
        lambda v: f"max {np.max(v):.1f}",
    )
    row(
        "stir_bowl",
        "left-hand joint lag in the release (rad)",
        "left_lag_release_rad",
        "{:.2f}",
        lambda v: f"max {np.max(v):.2f}",
    )
    row(
        "wipe_board_small",
        "right index flexion error in the use phase (rad)",
        "index_err_rad",
        "{:.2f}",
        lambda v: f"median {np.median(v):.2f}, max {np.max(v):.2f}",
    )
    row(
        "pour_mug",
        f"mug drift in the wrist frame while held (mm; slip > {1000 * SLIP_M:.0f} mm or lost)",
        "mug_drift_mm",
        "{:.1f}",
        lambda v: f"{sum(e['mug_slipped'] for e in by['pour_mug'])}/{len(v)} slipped",
    )
    lines += ["", "| task | floor SR (%) | survived (%) | per seed (S success, s survived only, . failed: step) |",
              "|---|---:|---:|---|"]  # fmt: skip
    for task, eps in by.items():
        marks = " ".join(
            "S" if e["success"] else "s" if e["survived"] else f".{e['steps']}{(e['failed_by'] or '?')[:4]}"
            for e in eps
        )
        lines.append(f"| {task} | {100 * np.mean([e['success'] for e in eps]):.1f} "
                     f"| {100 * np.mean([e['survived'] for e in eps]):.1f} | {marks} |")  # fmt: skip
    return "\n".join(lines)


def policy_specs(values: list[str]) -> list[str]:
    """``--policy`` values (each possibly comma-separated) → the specs, in order, each once."""
    return list(dict.fromkeys(spec.strip() for v in values for spec in v.split(",") if spec.strip()))


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--tasks", default="all", help="comma-separated task names, or all")
    p.add_argument(
        "--per-task",
        type=int,
        default=8,
        help="demos generated per task; with --data: the first N episodes of each task (0 = all)",
    )
    p.add_argument("--seed", type=int, default=5000, help="seed of each task's first generated demo")
    p.add_argument("--data", default=None, help="measure on this dataset's episodes instead of generating demos")
    p.add_argument("--split", choices=("train", "heldout", "all"), default="heldout", help="with --data: which demos")
    p.add_argument("--starts", type=int, default=4, help="random start frames per demo (besides frame 0)")
    p.add_argument("--grasp-squeeze", type=float, default=GRASP_SQUEEZE,
                   help="rad added to every flexion target at reset and in the floor (policies: their own)")
    p.add_argument("--no-floor", action="store_true", help="skip the PD floor (reset and policies still measured)")
    p.add_argument(
        "--policy",
        action="append",
        default=[],
        metavar="SPEC",
        help="also measure this policy's rollouts (bundled:NAME, a policy / checkpoint / run folder); "
        "repeatable or comma-separated",
    )
    p.add_argument("--num-envs", type=int, default=16, help="policy rollouts batched per env")
    p.add_argument("--threads", type=int, default=1, help="physics threads of the policies' env (same numbers)")
    p.add_argument("--json", default=None, help="write per-episode fault measures, policy rows and samples here")
    args = p.parse_args()
    if args.per_task < (0 if args.data else 1) or args.starts < 0 or args.num_envs < 1 or args.threads < 1:
        p.error("--per-task must be ≥ 1 (≥ 0 with --data), --starts ≥ 0, --num-envs and --threads ≥ 1")
    t0 = time.time()
    specs = policy_specs(args.policy)
    try:  # every input is checked (dataset, tasks, policy files) before any rollout
        if args.data:
            demos = dataset_demos(args.data, args.split, args.per_task, None if args.tasks == "all" else
                                  [t for t in args.tasks.split(",") if t])  # fmt: skip
        else:
            demos = generated_demos(resolve_tasks(args.tasks), args.per_task, args.seed)
        checkpoints = {spec: load_checkpoint(resolve_policy_dir(spec)) for spec in specs}
    except (OSError, ValueError, KeyError) as e:
        p.error(e.args[0] if isinstance(e, KeyError) and e.args else str(e))
    source = f"{args.split} demos of {args.data}" if args.data else f"demos generated from seed {args.seed}"
    print(f"{len(demos)} {source}")
    unknown = [d for d in demos if d.held is None]
    if unknown:
        print(f"WARNING: {len(unknown)} episodes without hold intervals (no procedural twin reproduces them, e.g. "
              f"{unknown[0].task} episode {unknown[0].episode.index}): penetration only, no grip samples")  # fmt: skip
    meta = [d.episode.meta for d in demos]
    trained = {f"policy {spec}": ckpt.train_seeds for spec, ckpt in checkpoints.items()}
    for note in check_train_seeds(trained, demo_seeds(meta, range(len(demos))), allow=True) if specs else []:
        print(note)
    reset = {task: Samples() for task in dict.fromkeys(d.task for d in demos)}
    rolled = {task: Samples() for task in reset}
    episodes = [
        run_episode(d, args.starts, not args.no_floor, reset[d.task], rolled[d.task], args.grasp_squeeze)
        for d in tqdm(demos, desc="reset + floor" if not args.no_floor else "reset", unit="demo")
    ]
    policies = {}
    for spec, ckpt in checkpoints.items():
        t1 = time.time()
        samples, rows = policy_samples(ckpt, demos, num_envs=args.num_envs, threads=args.threads)
        policies[spec] = {"samples": samples, "rows": rows, "seconds": time.time() - t1, "ckpt": ckpt}
    print()
    print(table(f"at reset (frame 0 + {args.starts} random frames per demo, settled, at rest)", reset))
    if not args.no_floor:
        print()
        print(table("through PD-floor episodes (every control step reached)", rolled, success_by_task(episodes)))
    for spec, run in policies.items():
        ckpt = run["ckpt"]
        print()
        title = (f"through policy {spec} episodes ({ckpt.path}, target={ckpt.target}; every step; "
                 f"{run['seconds']:.0f} s)")  # fmt: skip
        print(table(title, run["samples"], success_by_task(run["rows"])))
    if not args.no_floor:
        print()
        print(fault_table(episodes))
    print(f"\n{len(episodes)} demos, {len(policies)} policies in {time.time() - t0:.0f} s")
    if args.json:
        by_policy = {
            spec: {"rows": run["rows"], "samples": {k: v.__dict__ for k, v in run["samples"].items()}}
            for spec, run in policies.items()
        }
        with open(args.json, "w") as f:
            json.dump({"episodes": episodes, "reset": {k: v.__dict__ for k, v in reset.items()},
                       "floor": {k: v.__dict__ for k, v in rolled.items()}, "policies": by_policy}, f)  # fmt: skip


if __name__ == "__main__":
    main()
