"""Predictor tables: Table 2 (per task), the per-horizon table and Table 3 (horizon-schedule ablation).

Every table is built from :meth:`PredictorReport.to_rows` records; the markdown renders them and the CSV
writes the same numbers in long form (one row per table row and forecaster, every metric with its
``_low`` / ``_high`` 95 % episode-bootstrap bounds), so the two never disagree.

- **Table 2**: rows = tasks, then "mean over tasks" (mean of per-task means); per forecaster the 3D error
  (cm), UV error (px), PCK@5 and PCK@10 (%), each averaged over the evaluated horizons.
- **Per-horizon table**: rows = horizon (control steps, and ms at 60 Hz), the same columns, averaged over
  tasks.
- **Table 3**: one report per horizon schedule (e.g. "h8", "h16", "h24": predictors trained and scored
  on different horizon sets); rows = task × schedule, metrics averaged over *each schedule's own*
  horizons. Longer schedules average over harder, later horizons, so a second block averages every
  schedule over the horizons they all share, the like-for-like comparison.

Labelled reports (``{"seen": report, "unseen": report}``, or one report split with
:meth:`PredictorReport.split_by_label`) give one table per label. ``group="hand"`` tables score the 56
hand links, ``group="scene"`` the entities (only forecasters that predict them have numbers).
"""

from __future__ import annotations

import csv
import io
import math
from collections.abc import Mapping, Sequence
from pathlib import Path

from dexfuture.atomic import write_text_atomic
from dexfuture.eval.predictor.metrics import ALL_HORIZONS, GROUPS, MEAN_OVER_TASKS, METRICS, has_metric
from dexfuture.eval.predictor.runner import PredictorReport

CONTROL_HZ = 60.0
#: metric → (column title, decimals)
COLUMNS: dict[str, tuple[str, int]] = {
    "err_3d_cm": ("3D (cm)", 2),
    "err_uv_px": ("UV (px)", 1),
    "pck5": ("PCK@5 (%)", 1),
    "pck10": ("PCK@10 (%)", 1),
}
LEGEND = ("mean [95 % CI, bootstrap over episodes]; 3D: mean link distance, UV: mean pixel distance at the "
          "stored image size, PCK@x: % of links within x px; windows whose t + h is past the episode end "
          "are left out of that horizon")  # fmt: skip

FEW_EPISODES_NOTE = ("a bootstrap over fewer than ~10 episodes per task gives intervals that are too narrow "
                     "(it cannot see episodes unlike those drawn): read those as rough")  # fmt: skip

Reports = PredictorReport | Mapping[str, PredictorReport]


def _labelled(reports: Reports) -> dict[str, PredictorReport]:
    return {"": reports} if isinstance(reports, PredictorReport) else dict(reports)


def _check_group(group: str) -> None:
    if group not in GROUPS:
        raise ValueError(f"group must be one of {GROUPS}, got {group!r}")


def _cell(rec: Mapping | None, key: str, digits: int) -> str:
    if rec is None or math.isnan(rec[key]):
        return "–"
    lo, hi = rec[f"{key}_low"], rec[f"{key}_high"]
    if math.isnan(lo):
        return f"{rec[key]:.{digits}f}"
    return f"{rec[key]:.{digits}f} [{lo:.{digits}f}–{hi:.{digits}f}]"


def _forecasters(rows: Sequence[Mapping], group: str) -> list[str]:
    """Forecasters in first-seen order that have numbers for ``group``."""
    names = list(dict.fromkeys(r["forecaster"] for r in rows))
    return [f for f in names if has_metric([r for r in rows if r["forecaster"] == f], f"{group}_err_3d_cm")]


def _markdown(title: str, row_head: Sequence[str], row_labels: Sequence[Sequence[str]],
              cells: Sequence[Sequence[Mapping | None]], forecasters: Sequence[str], group: str,
              notes: Sequence[str]) -> str:  # fmt: skip
    """A table: ``row_labels[i]`` then, per forecaster, its four metric cells from ``cells[i][j]``."""
    head = [*row_head, *(f"{f}: {COLUMNS[m][0]}" for f in forecasters for m in METRICS)]
    lines = [f"### {title}", "", *(f"- {n}" for n in [*notes, LEGEND]), ""]
    lines += ["| " + " | ".join(head) + " |", "|" + "---|" * len(row_head) + "---:|" * (len(head) - len(row_head))]
    for labels, recs in zip(row_labels, cells):
        values = [_cell(rec, f"{group}_{m}", COLUMNS[m][1]) for rec in recs for m in METRICS]
        lines.append("| " + " | ".join([*labels, *values]) + " |")
    return "\n".join(lines)


def _count(recs: Sequence[Mapping | None], key: str) -> str:
    """The largest ``key`` count among a table row's records (forecasters score the same windows)."""
    values = [int(r[key]) for r in recs if r is not None]
    return str(max(values)) if values else "–"


def _index(rows: Sequence[Mapping]) -> dict[tuple, Mapping]:
    return {(r["forecaster"], r["task"], r["horizon"]): r for r in rows}


def _task_order(rows: Sequence[Mapping]) -> list[str]:
    tasks = sorted({r["task"] for r in rows if r["task"] != MEAN_OVER_TASKS})
    return [*tasks, MEAN_OVER_TASKS]


def _label_title(base: str, label: str, group: str) -> str:
    parts = [base, *([label] if label else []), *(["scene (entities)"] if group == "scene" else [])]
    return " — ".join(parts)


def _horizon_note(report: PredictorReport) -> str:
    hs = report.horizons
    ms = ", ".join(f"{h}" for h in hs)
    return (f"horizons h = {ms} control steps ({1000 * hs[0] / CONTROL_HZ:.0f}–{1000 * hs[-1] / CONTROL_HZ:.0f} ms "
            f"at {CONTROL_HZ:.0f} Hz); history {report.history + 1} frames; windows every {report.stride} steps; "
            f"{len(report.episodes)} episodes")  # fmt: skip


# ---- Table 2 ------------------------------------------------------------------------------------


def table2_rows(reports: Reports, *, group: str = "hand") -> list[dict]:
    """Long-form Table 2 records: per label, task (then "mean over tasks") and forecaster, the
    horizon-averaged record with a ``label`` column first."""
    _check_group(group)
    out = []
    for label, report in _labelled(reports).items():
        rows = report.to_rows()
        idx = _index(rows)
        for task in _task_order(rows):
            for f in _forecasters(rows, group):
                if (f, task, ALL_HORIZONS) in idx:
                    out.append(_csv_record(label, idx[(f, task, ALL_HORIZONS)], group))
    return out


def table2_markdown(reports: Reports, *, group: str = "hand", notes: Sequence[str] = ()) -> str:
    """Table 2: one markdown table per label, rows = tasks and "mean over tasks", columns per forecaster."""
    _check_group(group)
    parts = []
    for label, report in _labelled(reports).items():
        rows = report.to_rows()
        idx, fs = _index(rows), _forecasters(rows, group)
        tasks = _task_order(rows)
        cells = [[idx.get((f, t, ALL_HORIZONS)) for f in fs] for t in tasks]
        labels = [
            [f"**{t}**" if t == MEAN_OVER_TASKS else t, _count(recs, "episodes")] for t, recs in zip(tasks, cells)
        ]
        notes_here = [*notes, _horizon_note(report) + "; metrics averaged over the horizons", FEW_EPISODES_NOTE]
        title = _label_title("Table 2", label, group)
        parts.append(_markdown(title, ["task", "episodes"], labels, cells, fs, group, notes_here))
    return "\n\n".join(parts)


# ---- per horizon --------------------------------------------------------------------------------


def horizon_rows(reports: Reports, *, group: str = "hand") -> list[dict]:
    """Long-form per-horizon records (averaged over tasks): per label, horizon and forecaster."""
    _check_group(group)
    out = []
    for label, report in _labelled(reports).items():
        rows = report.to_rows()
        idx = _index(rows)
        for h in report.horizons:
            for f in _forecasters(rows, group):
                out.append(_csv_record(label, idx[(f, MEAN_OVER_TASKS, h)], group))
    return out


def horizon_markdown(reports: Reports, *, group: str = "hand", notes: Sequence[str] = ()) -> str:
    """Rows = horizon (steps and ms), columns per forecaster, each the mean over tasks of per-task means."""
    _check_group(group)
    parts = []
    for label, report in _labelled(reports).items():
        rows = report.to_rows()
        idx, fs = _index(rows), _forecasters(rows, group)
        cells = [[idx.get((f, MEAN_OVER_TASKS, h)) for f in fs] for h in report.horizons]
        labels = [[str(h), f"{1000 * h / CONTROL_HZ:.0f}", _count(recs, "windows")]
                  for h, recs in zip(report.horizons, cells)]  # fmt: skip
        title = _label_title("Per horizon (mean over tasks)", label, group)
        notes_here = [*notes, _horizon_note(report), "windows: windows whose t + h is inside the episode"]
        parts.append(_markdown(title, ["h (steps)", "ms", "windows"], labels, cells, fs, group, notes_here))
    return "\n\n".join(parts)


# ---- Table 3 ------------------------------------------------------------------------------------


def common_horizons(schedules: Mapping[str, PredictorReport]) -> tuple[int, ...]:
    """Horizons every schedule's report evaluated, ascending."""
    sets = [set(r.horizons) for r in schedules.values()]
    return tuple(sorted(set.intersection(*sets))) if sets else ()


def _schedule_rows(schedules: Mapping[str, PredictorReport], common: bool) -> dict[str, list[dict]]:
    shared = common_horizons(schedules)
    if common and not shared:
        raise ValueError("the schedules share no horizon")
    return {s: (r.rows_over(shared) if common else r.to_rows()) for s, r in schedules.items()}


def table3_rows(schedules: Mapping[str, PredictorReport], *, group: str = "hand", common: bool = False) -> list[dict]:
    """Long-form Table 3 records: task (then "mean over tasks") × schedule × forecaster, averaged over each
    schedule's own horizons (``common=False``) or over the horizons all schedules share (``common=True``);
    columns ``schedule`` and ``averaged_over`` come first."""
    _check_group(group)
    by_schedule = _schedule_rows(schedules, common)
    shared = common_horizons(schedules)
    out = []
    for task in _task_order([r for rows in by_schedule.values() for r in rows]):
        for s, rows in by_schedule.items():
            idx = _index(rows)
            over = shared if common else schedules[s].horizons
            for f in _forecasters(rows, group):
                if (f, task, ALL_HORIZONS) in idx:
                    rec = _csv_record(s, idx[(f, task, ALL_HORIZONS)], group, label_key="schedule")
                    out.append({"schedule": s, "averaged_over": " ".join(map(str, over)), **rec})
    return out


def table3_markdown(schedules: Mapping[str, PredictorReport], *, group: str = "hand", notes: Sequence[str] = ()) -> str:
    """Table 3: rows = task × schedule, per forecaster the metrics averaged over each schedule's own horizons;
    then, when the schedules' horizons differ, the same over the horizons they share."""
    _check_group(group)
    shared = common_horizons(schedules)
    blocks = [(False, "own horizons")]
    if any(set(r.horizons) != set(shared) for r in schedules.values()):
        blocks.append((True, f"common horizons h = {', '.join(map(str, shared))}"))
    parts = []
    for common, what in blocks:
        by_schedule = _schedule_rows(schedules, common)
        all_rows = [r for rows in by_schedule.values() for r in rows]
        fs = _forecasters(all_rows, group)
        idx = {s: _index(rows) for s, rows in by_schedule.items()}
        labels, cells = [], []
        for task in _task_order(all_rows):
            for s in schedules:
                recs = [idx[s].get((f, task, ALL_HORIZONS)) for f in fs]
                labels.append([f"**{task}**" if task == MEAN_OVER_TASKS else task, s, _count(recs, "episodes")])
                cells.append(recs)
        sched_note = "; ".join(f"{s}: h = {', '.join(map(str, r.horizons))}" for s, r in schedules.items())
        title = _label_title(f"Table 3 — horizon schedules, {what}", "", group)
        parts.append(_markdown(title, ["task", "schedule", "episodes"], labels, cells, fs, group, [*notes, sched_note]))
    return "\n\n".join(parts)


# ---- CSV and files ------------------------------------------------------------------------------


def _csv_record(label: str, rec: Mapping, group: str, *, label_key: str = "label") -> dict:
    out = {label_key: label, "task": rec["task"], "horizon": rec["horizon"], "forecaster": rec["forecaster"],
           "group": group, "episodes": rec["episodes"], "windows": rec["windows"]}  # fmt: skip
    for m in METRICS:
        key = f"{group}_{m}"
        out.update({m: rec[key], f"{m}_low": rec[f"{key}_low"], f"{m}_high": rec[f"{key}_high"]})
    return out


def rows_to_csv(rows: Sequence[Mapping]) -> str:
    """CSV text of ``rows``: columns = every key in first-seen order, empty where a row lacks one."""
    keys = list(dict.fromkeys(k for r in rows for k in r))
    text = io.StringIO(newline="")
    writer = csv.DictWriter(text, fieldnames=keys)
    writer.writeheader()
    writer.writerows(rows)
    return text.getvalue()


def write_predictor_tables(
    reports: Reports,
    out_dir: str | Path,
    *,
    schedules: Mapping[str, PredictorReport] | None = None,
    prefix: str = "predictor",
    notes: Sequence[str] = (),
) -> list[Path]:
    """Write Table 2, the per-horizon table (and Table 3 if ``schedules`` is given) as ``<prefix>_*.md`` /
    ``.csv`` under ``out_dir``, atomically; scene tables too where any forecaster predicts entities.
    Also the full record dump ``<prefix>_records.csv``. Returns the paths written."""
    out_dir = Path(out_dir)
    labelled = _labelled(reports)
    groups = ["hand"]
    if any(has_metric(r.to_rows(), "scene_err_3d_cm") for r in labelled.values()):
        groups.append("scene")
    written: list[Path] = []

    def put(name: str, text: str) -> None:
        path = out_dir / name
        write_text_atomic(path, text if text.endswith("\n") else text + "\n")
        written.append(path)

    for group in groups:
        tag = "" if group == "hand" else "_scene"
        put(f"{prefix}_table2{tag}.md", table2_markdown(labelled, group=group, notes=notes))
        put(f"{prefix}_table2{tag}.csv", rows_to_csv(table2_rows(labelled, group=group)))
        put(f"{prefix}_horizons{tag}.md", horizon_markdown(labelled, group=group, notes=notes))
        put(f"{prefix}_horizons{tag}.csv", rows_to_csv(horizon_rows(labelled, group=group)))
        if schedules:
            put(f"{prefix}_table3{tag}.md", table3_markdown(schedules, group=group, notes=notes))
            csv_rows = table3_rows(schedules, group=group) + table3_rows(schedules, group=group, common=True)
            put(f"{prefix}_table3{tag}.csv", rows_to_csv(csv_rows))
    records = [{"label": lab, **r} for lab, rep in labelled.items() for r in rep.to_rows()]
    put(f"{prefix}_records.csv", rows_to_csv(records))
    return written
