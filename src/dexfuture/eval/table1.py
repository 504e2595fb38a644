"""Table 1 of the paper on the embedded suite: every row on the same test demos, in one run.

A row is (policy, target source): the learned trackers with the privileged demo target (the oracle
block), the per-link transformer with no target, and the hierarchy — the predicted target of a
predictor that never saw the task (the paper's protocol) or of one that trained on other demos of it.
Two rows the paper lacks say what each level buys: the PD drives following the predicted target with
no learned low level (:class:`FollowTarget`, action 0), and the demo-target policy fed predicted
targets without being trained on them. The PD floor (:func:`dexfuture.eval.floor.replay_pd`) is the
paired baseline of every row; ``PD drives, demo target`` is the same zero-action controller inside the
tracking env, which separates what the env's controller does from what the predicted target does.
"""

from __future__ import annotations

import time
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path

import torch

from dexfuture.control.predicted import PREDICTOR_ROLES, DemoObservations, PredictedTargets, route_predictors
from dexfuture.control.target_sources import make_target_source
from dexfuture.eval.rollout import EvalConfig, evaluate_policy
from dexfuture.models.predictor.model import FuturePredictor
from dexfuture.sim.env import EnvConfig, EpisodeData
from dexfuture.spec.layout import ACTION_DIM

#: the zero-action controller's row key in ``policies``
FOLLOW = "follow"


class FollowTarget:
    """The PD drives following the target, no learned low level: action 0 (the env's residual action base
    puts the wrist drive on the target's wrist pose and the fingers on its joint angles, squeezed)."""

    @torch.no_grad()
    def act(self, obs: Mapping[str, torch.Tensor], deterministic: bool = True, **_) -> torch.Tensor:
        return torch.zeros(obs["proprio"].shape[0], ACTION_DIM)


@dataclass(frozen=True)
class Table1Row:
    name: str
    policy: str  # key of ``policies`` (FOLLOW: :class:`FollowTarget`)
    target: str  # "demo" | "none" | "predicted" | "demo_reanchored" (privileged: a perfect receding-horizon predictor)
    predictor: str | None = None  # with "predicted": "unseen" (never saw the task) or "seen"
    refresh_stride: int | None = None  # with "predicted": S for this row (None: the run's)
    asynchronous: bool = False  # with "predicted": the predictor in its own thread, the policy never waiting
    forecast_delay: int = 0  # with "predicted": each forecast put in place this many steps after its window

    def __post_init__(self) -> None:
        if (self.target == "predicted") != (self.predictor in PREDICTOR_ROLES):
            raise ValueError(f"{self.name}: a predicted target needs predictor 'unseen' or 'seen', others none")
        if (self.asynchronous or self.forecast_delay) and self.target != "predicted":
            raise ValueError(f"{self.name}: only a predicted target has an asynchronous mode or a forecast delay")


def default_rows(
    policies: Sequence[str], roles: Sequence[str] = PREDICTOR_ROLES, *, reanchored: bool = False,
    asynchronous: bool = False, forecast_delay: int = 0,
) -> list[Table1Row]:
    """The table's rows for the policies there are (keys ``mlp_demo``, ``linktf_demo``, ``linktf_none``,
    ``dexfuture``) and the predictor roles asked for, in the paper's order; with ``reanchored`` (meaningful
    under time-aligned judging only) also the PD drives on the demo re-anchored at the pointer every S steps
    (:class:`~dexfuture.control.target_sources.ReanchoredDemoTargets`): what a perfect predictor would give;
    with ``asynchronous`` each DexFuture row also with the predictor in its own thread (the policy never
    waiting; ``PredictedTargets(asynchronous=True)``), next to the synchronous one; with ``forecast_delay`` D
    each also with every forecast put in place D steps after its window (the thread's delay in one robot's
    real time, emulated deterministically)."""
    have = set(policies) | {FOLLOW}
    rows = [
        Table1Row("PD drives, demo target", FOLLOW, "demo"),
        Table1Row("MLP, demo target", "mlp_demo", "demo"),
        Table1Row("per-link transformer, demo target", "linktf_demo", "demo"),
        Table1Row("per-link transformer, no target", "linktf_none", "none"),
    ]
    if reanchored:
        rows.append(Table1Row("PD drives, demo re-anchored every S (a perfect predictor)", FOLLOW, "demo_reanchored"))
    for role in roles:
        label = "unseen-task predictor" if role == "unseen" else "same-task predictor"
        rows.append(Table1Row(f"DexFuture ({label})", "dexfuture", "predicted", role))
        if asynchronous:
            rows.append(Table1Row(f"DexFuture ({label}, asynchronous predictor)", "dexfuture", "predicted", role,
                                  asynchronous=True))  # fmt: skip
        if forecast_delay:
            rows.append(Table1Row(f"DexFuture ({label}, forecasts {forecast_delay} steps late)", "dexfuture",
                                  "predicted", role, forecast_delay=forecast_delay))  # fmt: skip
        rows += [
            Table1Row(f"PD drives, predicted target ({label})", FOLLOW, "predicted", role),
            Table1Row(f"demo-target transformer, predicted target ({label})", "linktf_demo", "predicted", role),
        ]
    return [r for r in rows if r.policy in have]


def run_table1(
    episodes: Sequence[EpisodeData],
    rows: Sequence[Table1Row],
    policies: Mapping[str, tuple[object, EnvConfig]],
    folds: Sequence[tuple[FuturePredictor, Mapping]] = (),
    *,
    episodes_per_task: int,
    refresh_stride: int = 4,
    encoder=None,
    num_envs: int = 16,
    video_dir: str | Path | None = None,
    timings: dict | None = None,
    demo_observations: tuple | None = None,
    timing: str = "clock",
) -> dict[str, list[dict]]:
    """Every row on ``episodes`` (the first ``episodes_per_task`` of each task, frame 0, test thresholds) →
    {row name: metrics rows}. ``policies``: {key: (policy, the env config it trained with)}; FOLLOW may be
    left out (it then runs in ``linktf_demo``'s env config). Predicted rows build one
    :class:`PredictedTargets` per row over ``folds`` (``encoder`` shared). ``timings``, if given, gets per row
    the wall seconds, the env steps evaluated and the source's encode / predict seconds.
    ``demo_observations`` = (dataset, feature store) of the evaluated demos: a diagnostic in which the
    predictor reads the recorded demo instead of the rollout (open loop, privileged — not a deployable row).
    ``timing``: ``EnvConfig.judge_timing`` of every row ("aligned": judged against the reference frame the
    motion reached, not the demo's clock)."""
    tasks = sorted({ep.task for ep in episodes})
    results: dict[str, list[dict]] = {}
    for row in rows:
        if row.policy == FOLLOW and FOLLOW not in policies:
            base = policies.get("linktf_demo", (None, EnvConfig()))[1]
            policy, env_config = FollowTarget(), base
        else:
            policy, env_config = policies[row.policy]
        if row.target == "predicted":
            by_task = route_predictors(folds, tasks, row.predictor)
            stride = row.refresh_stride or refresh_stride
            observations = DemoObservations(*demo_observations) if demo_observations else None
            source = PredictedTargets(by_task, refresh_stride=stride, encoder=encoder, observations=observations,
                                      asynchronous=row.asynchronous, forecast_delay=row.forecast_delay)  # fmt: skip
        elif row.target == "demo_reanchored":
            source = make_target_source(row.target, refresh_stride=row.refresh_stride or refresh_stride)
        else:
            source = make_target_source(row.target)
        videos = None if video_dir is None else str(Path(video_dir) / _slug(row.name))
        config = EvalConfig(episodes_per_task=episodes_per_task, target=row.target, num_envs=num_envs,
                            video_dir=videos, timing=timing)  # fmt: skip
        t0 = time.perf_counter()
        try:
            rows_out = evaluate_policy(policy, episodes, config, target_source=source, env_config=env_config)
        finally:
            if hasattr(source, "close"):
                source.close()
        if timings is not None:
            steps = sum(int(r["steps"]) for r in rows_out)
            timings[row.name] = {"seconds": time.perf_counter() - t0, "env_steps": steps,
                                 **getattr(source, "timings", {})}  # fmt: skip
            if row.asynchronous or row.forecast_delay:
                timings[row.name]["staleness"] = dict(source.staleness)
        results[row.name] = rows_out
    return results


def _slug(name: str) -> str:
    return "".join(c if c.isalnum() else "_" for c in name.lower()).strip("_")


def sr_bar_chart(records: Sequence[Mapping], path: str | Path, *, title: str = "Table 1: success rate") -> Path:
    """Bars of every row's overall SR with its Wilson 95 % interval (``summary_records``' ``all`` records)
    as a PNG."""
    from PIL import Image, ImageDraw

    overall = [r for r in records if r["task"] == "all"]
    bar_h, gap, left, top = 22, 8, 420, 40
    width, plot = 1000, 1000 - 420 - 60
    height = top + len(overall) * (bar_h + gap) + 40
    img = Image.new("RGB", (width, height), "white")
    d = ImageDraw.Draw(img)
    d.text((10, 10), title, fill="black")
    for pct in (0, 25, 50, 75, 100):
        x = left + plot * pct / 100
        d.line([(x, top - 5), (x, height - 30)], fill=(220, 220, 220))
        d.text((x - 8, height - 25), f"{pct}", fill="black")
    for i, rec in enumerate(overall):
        y = top + i * (bar_h + gap)
        sr, lo, hi = rec["SR"], rec["SR_low"], rec["SR_high"]
        hierarchy = "predicted" in rec["method"] or "DexFuture" in rec["method"]
        colour = (70, 120, 190) if hierarchy else (150, 150, 150)
        d.text((10, y + 5), f"{rec['method']} ({rec['episodes']})", fill="black")
        d.rectangle([left, y, left + plot * sr / 100, y + bar_h], fill=colour)
        xl, xh = left + plot * lo / 100, left + plot * hi / 100
        d.line([(xl, y + bar_h / 2), (xh, y + bar_h / 2)], fill="black", width=2)
        for x in (xl, xh):
            d.line([(x, y + 4), (x, y + bar_h - 4)], fill="black", width=2)
        d.text((left + plot * hi / 100 + 6, y + 5), f"{sr:.1f}", fill="black")
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + ".tmp")
    img.save(tmp, format="PNG")
    tmp.replace(path)
    return path


def stride_rows(policy: str, role: str, strides: Sequence[int]) -> list[Table1Row]:
    """The refresh-stride ablation: ``policy`` with the predicted target of ``role``, one row per S."""
    return [Table1Row(f"S = {s}", policy, "predicted", role, refresh_stride=int(s)) for s in strides]


def stride_markdown(results: Mapping[str, Sequence[Mapping]], timings: Mapping[str, Mapping], num_envs: int) -> str:
    """One line per S: SR [Wilson 95 %], E_t, and the evaluation's speed — env steps/s over the batch of
    ``num_envs`` (wall time of the whole rollout: render, encode, predict, policy, physics) and the seconds
    per env step the encoder and the predictor took."""
    from dexfuture.eval.tables import ALL, summary_records

    records = {r["method"]: r for r in summary_records(results, baseline=None) if r["task"] == ALL}
    lines = [f"| S (control steps) | episodes | SR (%) | E_t (cm) | env steps/s ({num_envs} envs) | encode ms/step "
             "| predict ms/step |", "|---:|---:|---:|---:|---:|---:|---:|"]  # fmt: skip
    for name, rec in records.items():
        t = timings[name]
        n = max(t["env_steps"], 1)
        lines.append(f"| {name.removeprefix('S = ')} | {rec['episodes']} | {rec['SR']:.1f} [{rec['SR_low']:.1f}, "
                     f"{rec['SR_high']:.1f}] | {rec['E_t']:.2f} | {t['env_steps'] / t['seconds']:.0f} | "
                     f"{1e3 * t.get('encode_s', 0) / n:.2f} | {1e3 * t.get('predict_s', 0) / n:.2f} |")  # fmt: skip
    return "\n".join(lines)
