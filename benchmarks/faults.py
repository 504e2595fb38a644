"""Fault injection: SIGKILL a training run at random moments, resume it, check nothing is lost or corrupt.

    python benchmarks/faults.py [--kills 12] [--iterations 40] [--seed 0] [--data DATASET] [--workdir DIR]

A tiny PPO run (MLP, 2 envs × 8 steps, a checkpoint every iteration) is first trained uninterrupted: the
reference. The same run is then started in another folder and killed with SIGKILL ``--kills`` times,
resuming each time: half the kills after a random delay (during start-up, resume, rollouts, updates or a
write), half the moment a checkpoint write is seen to begin (plus a random 0–30 ms). After every kill:

- ``latest`` names a checkpoint whose folder loads completely (policy folder and training state), and the
  next start resumes from it (``resumes.jsonl``);
- every checkpoint folder loads, every JSON file parses, every complete metrics line parses;
- the metrics rows of the iterations run since the last resume equal the reference's, and the weights of
  the checkpoint ``latest`` names equal the reference's at that iteration (exactly: resume is bit-exact).

Then the run is let finish and its whole metrics log and every checkpoint's weights are compared with the
reference. Prints a table of the kills and a summary; exit status 1 if any check failed.
"""

from __future__ import annotations

import argparse
import json
import os
import random
import shutil
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import torch
from safetensors.torch import load_file

from dexfuture.models.checkpoint import load_checkpoint

#: metrics that depend on wall-clock time, not on the training state
TIMING_KEYS = ("steps_per_s", "rollout_steps_per_s")


def train_argv(data: Path, out: Path, iterations: int) -> list[str]:
    return [sys.executable, "-m", "dexfuture.cli", "train", "policy", "--data", str(data), "--out", str(out),
            "--arch", "mlp", "--target", "demo", "--iterations", str(iterations), "--num-envs", "2",
            "--horizon", "8", "--minibatch", "16", "--epochs", "1", "--checkpoint-every", "1",
            "--torch-threads", "1", "--seed", "0"]  # fmt: skip


def launch(argv: list[str], log: Path) -> subprocess.Popen:
    env = {**os.environ, "MUJOCO_GL": os.environ.get("MUJOCO_GL", "egl"), "OMP_NUM_THREADS": "1"}
    with open(log, "ab") as f:
        return subprocess.Popen(argv, stdout=f, stderr=subprocess.STDOUT, env=env)


def metrics_rows(run: Path) -> tuple[list[dict], int]:
    """(complete rows of metrics.jsonl, number of lines that do not parse)."""
    path = run / "metrics.jsonl"
    if not path.is_file():
        return [], 0
    rows, bad = [], 0
    for line in path.read_text().splitlines(keepends=True):
        try:
            rows.append(json.loads(line))
        except json.JSONDecodeError:
            bad += 1 if line.endswith("\n") else 0  # a line cut by the kill has no newline: dropped on resume
    return rows, bad


def comparable(row: dict) -> dict:
    return {k: v for k, v in row.items() if k not in TIMING_KEYS}


def writes_in_progress(run: Path) -> list[str]:
    ckpts = run / "checkpoints"
    found = [*ckpts.glob(".iter_*.tmp"), *ckpts.glob("iter_*.old")] if ckpts.is_dir() else []
    return sorted(p.name for p in [*found, *run.glob(".*.tmp")])


def weights(folder: Path) -> dict[str, torch.Tensor]:
    return load_file(str(folder / "policy" / "model.safetensors"))


def same_weights(a: dict, b: dict) -> bool:
    return a.keys() == b.keys() and all(torch.equal(a[k], b[k]) for k in a)


def check_files(run: Path) -> list[str]:
    """Problems with the run folder's files: checkpoint folders that do not load, JSON that does not parse."""
    problems = []
    for ckpt in sorted((run / "checkpoints").glob("iter_??????")):
        try:
            load_checkpoint(ckpt / "policy")
            torch.load(ckpt / "training_state.pt", weights_only=False)
        except Exception as e:  # noqa: BLE001 — any failure to load is what this bench reports
            problems.append(f"{ckpt.name}: {type(e).__name__}: {e}")
    for path in [*run.glob("config.json"), *(run / "checkpoints").glob("iter_??????/policy/*.json")]:
        try:
            json.loads(path.read_text())
        except (OSError, ValueError) as e:
            problems.append(f"{path.relative_to(run)}: {e}")
    for name in ("metrics.jsonl", "resumes.jsonl"):
        path = run / name
        lines = path.read_text().splitlines(keepends=True) if path.is_file() else []
        for i, line in enumerate(lines):
            try:
                json.loads(line)
            except ValueError:
                if line.endswith("\n") or name == "resumes.jsonl":
                    problems.append(f"{name} line {i + 1} does not parse")
    return problems


def resume_log(run: Path) -> list[dict]:
    path = run / "resumes.jsonl"
    return [json.loads(line) for line in path.read_text().splitlines()] if path.is_file() else []


def latest_iteration(run: Path) -> int:
    latest = run / "latest"
    return int(latest.read_text().strip().rsplit("_", 1)[1]) if latest.is_file() else 0


def wait_for_write(run: Path, proc: subprocess.Popen, timeout: float) -> bool:
    """Poll until a checkpoint write is under way: a new temporary ``iter_N`` folder or ``latest`` file."""
    ckpts, t_end = run / "checkpoints", time.monotonic() + timeout
    old = set(writes_in_progress(run))  # left by an earlier kill; the run removes them when it starts
    while time.monotonic() < t_end and proc.poll() is None:
        names = [p.name for p in os.scandir(ckpts)] if ckpts.is_dir() else []
        names += [p.name for p in os.scandir(run)] if run.is_dir() else []
        if any(n.startswith((".iter_", ".latest.")) and n not in old for n in names):
            return True
        time.sleep(0.0005)
    return False


def reference_run(data: Path, run: Path, iterations: int) -> tuple[dict[int, dict], float, float]:
    """Train uninterrupted → (rows by iteration, start-up s to the first row, s per iteration)."""
    t0 = time.monotonic()
    proc = launch(train_argv(data, run, iterations), run.with_suffix(".log"))
    stamps: dict[int, float] = {}
    while proc.poll() is None:
        rows, _ = metrics_rows(run)
        for r in rows:
            stamps.setdefault(r["iteration"], time.monotonic() - t0)
        time.sleep(0.05)
    if proc.returncode != 0:
        sys.exit(f"reference run failed (exit {proc.returncode}); see {run.with_suffix('.log')}")
    rows, _ = metrics_rows(run)
    first, last = min(stamps.values()), max(stamps.values())
    return {r["iteration"]: r for r in rows}, first, (last - first) / max(1, len(stamps) - 1)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--kills", type=int, default=12)
    ap.add_argument("--iterations", type=int, default=40)
    ap.add_argument("--seed", type=int, default=0, help="seeds the kill schedule")
    ap.add_argument("--data", help="demo dataset (default: make one: cut_bread,pour_mug × 2, no RGB)")
    ap.add_argument("--workdir", help="where the runs go (default: a temporary folder, removed if all checks pass)")
    args = ap.parse_args()
    rng = random.Random(args.seed)
    work = Path(args.workdir or tempfile.mkdtemp(prefix="dexfuture_faults_"))
    work.mkdir(parents=True, exist_ok=True)
    t_start = time.monotonic()
    data = Path(args.data) if args.data else work / "demos"
    if not args.data and not data.exists():
        generate = ["demos", "generate", "--tasks", "cut_bread,pour_mug", "--per-task", "2", "--no-rgb", "--out"]
        subprocess.run(
            [sys.executable, "-m", "dexfuture.cli", *generate, str(data)], check=True, stdout=subprocess.DEVNULL
        )

    ref_run, run = work / "reference", work / "faulted"
    ref_rows, startup_s, iter_s = reference_run(data, ref_run, args.iterations)
    print(f"reference: {len(ref_rows)} iterations, first row after {startup_s:.1f} s, {iter_s:.2f} s/iteration")
    ref_weights = {i: weights(ref_run / "checkpoints" / f"iter_{i:06d}") for i in ref_rows}

    argv = train_argv(data, run, args.iterations)
    log_path = run.with_suffix(".log")
    kills, failures, finished_early = [], [], 0
    resumed_from = 0  # the checkpoint the current launch resumes from
    modes = ["random", "write"] * ((args.kills + 1) // 2)
    rng.shuffle(modes)
    for n, mode in enumerate(modes[: args.kills], 1):
        rows_before, resumes_before = metrics_rows(run)[0], len(resume_log(run))
        left_before = set(writes_in_progress(run))  # an earlier kill's; the run removes them when it starts
        proc = launch(argv, log_path)
        t0 = time.monotonic()
        if mode == "write":
            seen = wait_for_write(run, proc, timeout=startup_s + 20 * iter_s + 30)
            time.sleep(rng.uniform(0.0, 0.03))
            if not seen:
                mode = "write (none seen)"
        else:
            time.sleep(rng.uniform(0.3 * startup_s, startup_s + 6 * iter_s))
        if proc.poll() is not None:
            if proc.returncode != 0:
                failures.append(f"kill {n}: the run failed (exit {proc.returncode}) before the kill; see {log_path}")
            finished_early = n
            break
        proc.send_signal(signal.SIGKILL)
        proc.wait()
        after_s = time.monotonic() - t0
        on_disk = [name for name in writes_in_progress(run) if name not in left_before]

        problems = check_files(run)
        latest = latest_iteration(run)
        ahead = [p.name for p in (run / "checkpoints").glob("iter_??????") if int(p.name[5:]) > latest]
        on_disk += [f"{name} (complete, not yet latest)" for name in sorted(ahead)]
        rows, bad = metrics_rows(run)
        new_rows = [r for r in rows if r["iteration"] > resumed_from]
        if bad:
            problems.append(f"{bad} metrics lines do not parse")
        expect = list(range(resumed_from + 1, resumed_from + 1 + len(new_rows)))
        if [r["iteration"] for r in new_rows] != expect:
            problems.append(f"rows since the resume are iterations {[r['iteration'] for r in new_rows]}, not {expect}")
        mismatched = [r["iteration"] for r in new_rows if comparable(r) != comparable(ref_rows[r["iteration"]])]
        if mismatched:
            problems.append(f"metrics of iterations {mismatched} differ from the reference")
        if latest and not same_weights(weights(run / "checkpoints" / f"iter_{latest:06d}"), ref_weights[latest]):
            problems.append(f"weights of iter_{latest} differ from the reference")
        if latest < resumed_from:
            problems.append(f"latest went back from {resumed_from} to {latest}")
        resumed = [r["iteration"] for r in resume_log(run)[resumes_before:]]  # empty: killed before it resumed
        if resumed not in ([], [resumed_from]) or (resumed and not resumed_from):
            problems.append(f"this start resumed from {resumed}, the last complete checkpoint was {resumed_from}")
        kept = [r for r in rows_before if r["iteration"] <= resumed_from]  # what the resume keeps of the log
        iters_run = 0 if rows in (rows_before, kept) else len(rows) - len(kept)
        phase = "write" if on_disk else "training" if iters_run else "start-up / resume"
        kills.append({"n": n, "mode": mode, "after_s": after_s, "phase": phase, "leftovers": ", ".join(on_disk),
                      "resumed_from": resumed_from, "iters_run": iters_run, "latest": latest,
                      "resumed": resumed[0] if resumed else "–" if resumed_from else "fresh",
                      "ok": not problems})  # fmt: skip
        failures += [f"kill {n}: {p}" for p in problems]
        resumed_from = latest

    resumes_before = len(resume_log(run))
    proc = launch(argv, log_path)  # let it finish
    proc.wait()
    if proc.returncode != 0:
        failures.append(f"final run failed (exit {proc.returncode}); see {log_path}")
    final_resume = [r["iteration"] for r in resume_log(run)[resumes_before:]]
    if final_resume != ([resumed_from] if resumed_from else []):
        failures.append(f"the final start resumed from {final_resume}, the last checkpoint was {resumed_from}")
    launches_resumed = [r["iteration"] for r in resume_log(run)]
    rows, bad = metrics_rows(run)
    if [r["iteration"] for r in rows] != sorted(ref_rows):
        failures.append(f"final metrics.jsonl iterations {[r['iteration'] for r in rows]} ≠ 1..{args.iterations}")
    diff = [r["iteration"] for r in rows if comparable(r) != comparable(ref_rows.get(r["iteration"], {}))]
    if diff:
        failures.append(f"final metrics of iterations {diff} differ from the reference")
    ckpt_diff = [
        i for i in ref_rows if not same_weights(weights(run / "checkpoints" / f"iter_{i:06d}"), ref_weights[i])
    ]
    if ckpt_diff:
        failures.append(f"final checkpoints {ckpt_diff} differ from the reference")
    failures += [f"final: {p}" for p in check_files(run)]
    if writes_in_progress(run):
        failures.append(f"final: leftovers {writes_in_progress(run)}")

    print("\n| kill | mode | after s | phase at kill | leftovers on disk | last checkpoint | resumed from "
          "| iterations run | latest after | ok |")  # fmt: skip
    print("|---:|---|---:|---|---|---:|---:|---:|---:|---|")
    for k in kills:
        print(f"| {k['n']} | {k['mode']} | {k['after_s']:.2f} | {k['phase']} | {k['leftovers'] or '–'} | "
              f"{k['resumed_from']} | {k['resumed']} | {k['iters_run']} | {k['latest']} | "
              f"{'yes' if k['ok'] else 'NO'} |")  # fmt: skip
    during_write = sum(k["phase"] == "write" for k in kills)
    print(f"\n{len(kills)} SIGKILLs ({during_write} during a checkpoint write), {len(launches_resumed)} resumes "
          f"(from iterations {launches_resumed}); final run: {len(rows)} metrics rows and "
          f"{len(ref_rows) - len(ckpt_diff)}/{len(ref_rows)} checkpoints identical to the uninterrupted reference; "
          f"{len(failures)} failed checks; {time.monotonic() - t_start:.0f} s in all ({work})")  # fmt: skip
    if finished_early:
        print(f"(the run reached iteration {args.iterations} before kill {finished_early}: raise --iterations)")
    for f in failures:
        print("FAIL", f)
    if not failures and not args.workdir:
        shutil.rmtree(work, ignore_errors=True)
    sys.exit(1 if failures else 0)


if __name__ == "__main__":
    main()
