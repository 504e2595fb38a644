"""Grasp physics: how deep the hands sit inside their tools and how hard they grip, at reset and under the PD floor.

    python benchmarks/grasps.py [--tasks all] [--per-task 8] [--seed 5000] [--starts 4] [--no-floor] [--json OUT]

Demos are generated like ``dexfuture demos generate --seed SEED --per-task N`` (demo i of a task has
seed SEED + i). For each, with :class:`dexfuture.sim.contacts.ContactReader`:

- **reset**: the demo's frame 0 and ``--starts`` random frames are written kinematically and settled
  the way the env and the floor start an episode (:func:`dexfuture.sim.physics.settle_grasp` onto the
  squeezed reference fingers), then ``mj_forward`` at rest;
- **floor**: the PD floor (:func:`dexfuture.eval.floor.replay_pd`) replays the demo; every control step
  it reaches is read.

Per state: the deepest hand–entity penetration (mm; palm and fingers, both hands), and for each hand
that the demo says holds its entity at that frame, the summed normal force on it (N) and that force
over the entity's weight. Tables give median / p95 / max over states. The known script faults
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
from dataclasses import dataclass, field

import mujoco
import numpy as np

from dexfuture.data.demos.base import PHASES, record_demo
from dexfuture.data.demos.generate import make_demo, resolve_tasks, scene_config
from dexfuture.eval.floor import FloorConfig, replay_pd
from dexfuture.geometry.rotations import quat_conj, quat_rotate, wxyz_to_xyzw
from dexfuture.sim.contacts import ContactReader
from dexfuture.sim.hands.mano import DOF_NAMES
from dexfuture.sim.physics import GRASP_SQUEEZE, settle_grasp
from dexfuture.sim.scene import HAND_ENTITY_SLOT

SLIP_M = 0.01  # a held mug that moves this far in its wrist frame has slipped
INDEX_FLEX = [DOF_NAMES.index(f"j_index{s}") for s in ("1z", "2", "3")]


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


def squeezed(scene, joint_pos: np.ndarray) -> np.ndarray:
    """The finger targets (2, 22) that the env and the floor drive a reference frame's grasp with."""
    lo = np.stack([h.dof_lower for h in scene.hands])
    hi = np.stack([h.dof_upper for h in scene.hands])
    return np.clip(joint_pos + GRASP_SQUEEZE * np.stack([h.flexion_mask for h in scene.hands]), lo, hi)


def settled_contacts(scene, reader: ContactReader, frames, t: int):
    """Contacts of reference frame ``t`` after the reset's grasp settling, read at rest."""
    data = mujoco.MjData(scene.model)
    n = scene.num_entities
    scene.set_configuration(
        data, wrist_pos=frames["wrist_pos"][t], wrist_quat=frames["wrist_quat"][t],
        joint_pos=frames["joint_pos"][t], entity_pos=frames["entity_pos"][t, :n],
        entity_quat=frames["entity_quat"][t, :n], forward=False,
    )  # fmt: skip
    targets = squeezed(scene, frames["joint_pos"][t])
    settle_grasp(scene, data, targets, scene.config.grasp_settle_steps)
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


def run_episode(task: str, seed: int, starts: int, floor: bool, reset: Samples, rolled: Samples) -> dict:
    scene, demo = make_demo(task, seed, scene_config(64))
    frames, _, _ = record_demo(scene, demo)
    reader = ContactReader(scene)
    rng = np.random.default_rng(seed)
    t_len = demo.num_frames
    for t in [0, *rng.integers(1, t_len - 1, starts)]:
        reset.add(settled_contacts(scene, reader, frames, int(t)), demo.attached[t])
    out = {"task": task, "seed": seed}
    if not floor:
        return out
    phase = np.asarray(demo.phase)
    log = {"sheet_8": np.nan, "index_err": 0.0, "left_lag_release": 0.0, "mug_drift": 0.0}

    def observe(t: int, scene_, data) -> None:
        rolled.add(reader.read(data), demo.attached[t])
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
        if demo.attached[t, 0]:
            drift = np.linalg.norm(in_wrist(data, scene, 0, HAND_ENTITY_SLOT[0]) - ref_in_wrist(frames, t, 0, 0))
            log["mug_drift"] = max(log["mug_drift"], float(drift))

    meta = {"task": task, "seed": seed, "entities": [e.to_json() for e in scene.entities]}
    row = replay_pd(frames, meta, FloorConfig(), observe=observe)
    release = phase == PHASES.index("release")
    left_speed = np.abs(frames["joint_vel"][release, 1]).max() if release.any() else 0.0
    held_until = int(np.flatnonzero(demo.attached[:, 0]).max()) if demo.attached[:, 0].any() else 0
    survived = bool(row.get("survived", row["success"]))
    slipped = log["mug_drift"] > SLIP_M or (not survived and row["steps"] < held_until)
    out.update(success=bool(row["success"]), survived=survived, steps=int(row["steps"]),
               failed_by=row.get("failed_by"), sheet_8_mm=1000 * log["sheet_8"],
               index_err_rad=log["index_err"], release_speed_rad_s=float(left_speed),
               left_lag_release_rad=log["left_lag_release"], mug_drift_mm=1000 * log["mug_drift"],
               mug_slipped=bool(slipped))  # fmt: skip
    return out


def stats(values) -> str:
    v = np.asarray(values, float)
    if not len(v):
        return "– | – | –"
    return f"{np.median(v):.2f} | {np.percentile(v, 95):.2f} | {v.max():.2f}"


def table(title: str, samples: dict[str, Samples]) -> str:
    lines = [f"**{title}**", "",
             "| task | states | pen. median (mm) | p95 | max | grip median (N) | p95 | max "
             "| grip/weight median | p95 | max |", "|---|---:|" + "---:|" * 9]  # fmt: skip
    everything = Samples()
    for task, s in samples.items():
        lines.append(
            f"| {task} | {len(s.depth_mm)} | {stats(s.depth_mm)} | {stats(s.grip_n)} | {stats(s.grip_ratio)} |"
        )
        for k in ("depth_mm", "grip_n", "grip_ratio"):
            getattr(everything, k).extend(getattr(s, k))
    lines.append(f"| **all** | {len(everything.depth_mm)} | {stats(everything.depth_mm)} | {stats(everything.grip_n)} "
                 f"| {stats(everything.grip_ratio)} |")  # fmt: skip
    return "\n".join(lines)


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


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--tasks", default="all")
    p.add_argument("--per-task", type=int, default=8)
    p.add_argument("--seed", type=int, default=5000)
    p.add_argument("--starts", type=int, default=4, help="random start frames per demo (besides frame 0)")
    p.add_argument("--no-floor", action="store_true", help="reset measurements only")
    p.add_argument("--json", default=None, help="write per-episode fault measures and samples here")
    args = p.parse_args()
    t0 = time.time()
    reset, rolled, episodes = {}, {}, []
    for task in resolve_tasks(args.tasks):
        reset[task], rolled[task] = Samples(), Samples()
        for i in range(args.per_task):
            episodes.append(run_episode(task, args.seed + i, args.starts, not args.no_floor, reset[task], rolled[task]))
    print(table(f"at reset (frame 0 + {args.starts} random frames per demo, settled, at rest)", reset))
    if not args.no_floor:
        print()
        print(table("through PD-floor episodes (every control step reached)", rolled))
        print()
        print(fault_table(episodes))
    print(f"\n{len(episodes)} demos in {time.time() - t0:.0f} s")
    if args.json:
        with open(args.json, "w") as f:
            json.dump({"episodes": episodes, "reset": {k: v.__dict__ for k, v in reset.items()},
                       "floor": {k: v.__dict__ for k, v in rolled.items()}}, f)  # fmt: skip


if __name__ == "__main__":
    main()
