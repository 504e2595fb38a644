"""Result tables: per-task and per-method markdown with 95 % intervals and a paired test, and their CSVs.

Every number a table prints comes from :func:`summary_records` (one record per method and scope, the
scope a task or ``"all"``); the markdown renders those records and :func:`write_rows_csv` writes the same
records as the summary CSV, so the two never disagree.

- SR: % of episodes that succeeded, with its Wilson 95 % interval. Where the episode rows carry
  ``survived`` and ``completed`` (success = survived and completed), survival % and completion % are
  shown the same way; rows without them (older CSVs) get no such columns.
- E_t, E_r, E_j, E_ft: the mean over episodes with a Student-t 95 % interval (the markdown shows E_t's,
  the CSV all four).
- p: for every method but the baseline (the PD floor), the exact McNemar test of its successes against
  the baseline's on the same episodes, paired by ``(task, episode)``; the counts beside it are the
  discordant episodes (only this method succeeded : only the baseline did). Two methods scored on
  different episodes are refused, not paired.
"""

from __future__ import annotations

import csv
import io
import math
from collections.abc import Iterable, Mapping, Sequence
from pathlib import Path
from typing import Any

from dexfuture.atomic import write_text_atomic
from dexfuture.eval.stats import discordant_pairs, mcnemar_exact, mean_interval, wilson_interval
from dexfuture.metrics import METRIC_KEYS, as_flag

BASELINE = "PD floor"
#: episode outcome key → its column in tables and CSVs; ``success`` always, the other two where rows have them
OUTCOMES = {"success": "SR", "survived": "survived", "completed": "completed"}
ALL = "all"  # the scope of a record over every task


def outcome_keys(rows: Sequence[Mapping]) -> tuple[str, ...]:
    """``("success",)``, plus ``"survived", "completed"`` when every row has both."""
    split = rows and all("survived" in r and "completed" in r for r in rows)
    return ("success", "survived", "completed") if split else ("success",)


def _by_episode(rows: Sequence[Mapping], method: str) -> dict[tuple[str, int], Mapping]:
    out: dict[tuple[str, int], Mapping] = {}
    for r in rows:
        try:
            key = (str(r["task"]), int(r["episode"]))
        except KeyError as e:
            missing = e.args[0]
            raise ValueError(f"{method}: an episode row has no {missing!r} (episodes pair by task, episode)") from None
        if key in out:
            raise ValueError(f"{method}: episode {key[0]}#{key[1]} appears twice")
        out[key] = r
    return out


def _some(keys: Sequence[tuple[str, int]], limit: int = 3) -> str:
    shown = ", ".join(f"{t}#{e}" for t, e in keys[:limit])
    return shown + (", ..." if len(keys) > limit else "")


def paired_outcomes(
    rows: Sequence[Mapping], baseline_rows: Sequence[Mapping], *, method: str, baseline: str, key: str = "success"
) -> tuple[int, int]:
    """``(b, c)`` over the episodes both scored: b = only ``method`` got ``key``, c = only ``baseline`` did.

    Raises ValueError (one line) when the two episode sets, keyed by ``(task, episode)``, differ.
    """
    mine, theirs = _by_episode(rows, method), _by_episode(baseline_rows, baseline)
    if mine.keys() != theirs.keys():
        only_mine, only_theirs = sorted(mine.keys() - theirs.keys()), sorted(theirs.keys() - mine.keys())
        parts = [f"{len(k)} only in {m} ({_some(k)})" for m, k in ((method, only_mine), (baseline, only_theirs)) if k]
        raise ValueError(f"cannot pair {method} with {baseline}: their episode sets differ: {'; '.join(parts)}")
    keys = sorted(mine)
    return discordant_pairs([as_flag(mine[k][key]) for k in keys], [as_flag(theirs[k][key]) for k in keys])


def _record(method: str, scope: str, rows: Sequence[Mapping], outcomes: Sequence[str]) -> dict[str, Any]:
    n = len(rows)
    rec: dict[str, Any] = {"method": method, "task": scope, "episodes": n}
    for key in outcomes:
        col = OUTCOMES[key]
        k = sum(as_flag(r[key]) for r in rows)
        low, high = wilson_interval(k, n)
        rec.update({f"n_{key}": k, col: 100.0 * k / n if n else math.nan,
                    f"{col}_low": 100.0 * low, f"{col}_high": 100.0 * high})  # fmt: skip
    for key in METRIC_KEYS:
        mean, low, high = mean_interval(float(r[key]) for r in rows)
        rec.update({key: mean, f"{key}_low": low, f"{key}_high": high})
    rec["steps"] = sum(float(r["steps"]) for r in rows) / n if n else math.nan
    return rec


def summary_records(
    rows_by_method: Mapping[str, Sequence[Mapping]], *, baseline: str | None = BASELINE
) -> list[dict[str, Any]]:
    """One record per method and scope (``"all"`` first, then every task by name): episodes, each outcome's
    count, % and Wilson interval (``SR``, ``SR_low``, ``SR_high``, ``n_success``, ...), each error's mean
    and t interval (``E_t``, ``E_t_low``, ``E_t_high``, ...), mean ``steps``; and for every method but
    ``baseline`` (when it is one of the methods) the paired test against it: ``vs``, ``only_method``,
    ``only_baseline``, ``p_mcnemar``."""
    base_rows = rows_by_method.get(baseline) if baseline is not None else None
    records = []
    for method, rows in rows_by_method.items():
        rows = list(rows)
        outcomes = outcome_keys(rows)
        paired = base_rows is not None and method != baseline
        if paired:  # the whole sets must match before any per-task pairing
            paired_outcomes(rows, base_rows, method=method, baseline=baseline)
        tasks = sorted({str(r["task"]) for r in rows})
        for scope in (ALL, *tasks):
            mine = rows if scope == ALL else [r for r in rows if str(r["task"]) == scope]
            rec = _record(method, scope, mine, outcomes)
            if paired:
                theirs = base_rows if scope == ALL else [r for r in base_rows if str(r["task"]) == scope]
                b, c = paired_outcomes(mine, theirs, method=method, baseline=baseline)
                rec.update(vs=baseline, only_method=b, only_baseline=c, p_mcnemar=mcnemar_exact(b, c))
            records.append(rec)
    return records


# ---- markdown -----------------------------------------------------------------------------------


def _pct(rec: Mapping, col: str) -> str:
    if col not in rec or math.isnan(rec[col]):
        return "–"
    return f"{rec[col]:.1f} [{rec[f'{col}_low']:.1f}, {rec[f'{col}_high']:.1f}]"


def _err(rec: Mapping, key: str, digits: int, interval: bool = False) -> str:
    mean = rec[key]
    if math.isnan(mean):
        return "–"
    if not interval or math.isnan(rec[f"{key}_low"]):
        return f"{mean:.{digits}f}"
    return f"{mean:.{digits}f} [{rec[f'{key}_low']:.{digits}f}, {rec[f'{key}_high']:.{digits}f}]"


def _p(rec: Mapping) -> str:
    if "p_mcnemar" not in rec:
        return "–"
    p = rec["p_mcnemar"]
    return f"{'<0.001' if p < 0.001 else f'{p:.3f}'} ({rec['only_method']}:{rec['only_baseline']})"


def _outcome_columns(records: Iterable[Mapping]) -> list[str]:
    """SR, plus survived / completed where any record has them."""
    have = {col for rec in records for col in OUTCOMES.values() if col in rec}
    return [col for col in OUTCOMES.values() if col in have]


def _header(notes: Sequence[str]) -> list[str]:
    return [*(f"- {line}" for line in notes), ""] if notes else []


_LEGEND = "(%): share of episodes [Wilson 95 % CI]; E_t: mean [Student-t 95 % CI]; E_r, E_j, E_ft: means"


def per_task_markdown(rows: Sequence[Mapping], *, notes: Sequence[str] = ()) -> str:
    """One method's table: a row per task and an **all** row (episodes, SR % [CI], survived / completed
    % [CI] where the rows have them, E_t [CI], E_r, E_j, E_ft, mean steps tracked), below ``notes``."""
    records = summary_records({"": rows}, baseline=None)
    cols = _outcome_columns(records)
    head = ["task", "episodes", *(f"{c} (%)" for c in cols), "E_t (cm)", "E_r (deg)", "E_j (cm)", "E_ft (cm)",
            "mean steps"]  # fmt: skip
    lines = [*_header([*notes, _LEGEND]), "| " + " | ".join(head) + " |", "|---|" + "---:|" * (len(head) - 1)]
    for rec in [*records[1:], records[0]]:  # tasks, then all
        name = "**all**" if rec["task"] == ALL else rec["task"]
        cells = [name, str(rec["episodes"]), *(_pct(rec, c) for c in cols), _err(rec, "E_t", 2, interval=True),
                 _err(rec, "E_r", 1), _err(rec, "E_j", 2), _err(rec, "E_ft", 2), _err(rec, "steps", 0)]  # fmt: skip
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines)


def comparison_markdown(
    rows_by_method: Mapping[str, Sequence[Mapping]], *, baseline: str | None = BASELINE, notes: Sequence[str] = ()
) -> str:
    """One row per method: episodes, SR % [CI], the McNemar p against ``baseline`` (with the discordant
    counts), survived / completed % [CI] where the rows have them, E_t [CI], E_r, E_j, E_ft, then the SR
    of every task (tasks as columns); below ``notes`` (one line each) and a legend."""
    records = summary_records(rows_by_method, baseline=baseline)
    overall = [r for r in records if r["task"] == ALL]
    per_task = {(r["method"], r["task"]): r for r in records if r["task"] != ALL}
    tasks = sorted({task for _, task in per_task})
    cols = _outcome_columns(overall)
    paired = baseline is not None and baseline in rows_by_method and len(rows_by_method) > 1
    legend = _LEGEND + (f"; p: exact McNemar vs {baseline}, paired by (task, episode) "
                        f"(only this method : only {baseline} succeeded)" if paired else "")  # fmt: skip
    head = ["method", "episodes", "SR (%)", *([f"p vs {baseline}"] if paired else []),
            *(f"{c} (%)" for c in cols[1:]), "E_t (cm)", "E_r (deg)", "E_j (cm)", "E_ft (cm)", *tasks]  # fmt: skip
    lines = [*_header([*notes, legend]), "| " + " | ".join(head) + " |", "|---|" + "---:|" * (len(head) - 1)]
    for rec in overall:
        m = rec["method"]
        task_sr = [f"{per_task[(m, t)]['SR']:.0f}" if (m, t) in per_task else "–" for t in tasks]
        cells = [m, str(rec["episodes"]), _pct(rec, "SR"), *([_p(rec)] if paired else []),
                 *(_pct(rec, c) for c in cols[1:]), _err(rec, "E_t", 2, interval=True), _err(rec, "E_r", 1),
                 _err(rec, "E_j", 2), _err(rec, "E_ft", 2), *task_sr]  # fmt: skip
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines)


# ---- CSV ----------------------------------------------------------------------------------------


def write_rows_csv(rows: Sequence[Mapping], out: str | Path) -> Path:
    """Rows (episode rows, or :func:`summary_records`) as a CSV; columns = every key, first-seen order,
    empty where a row lacks one."""
    out = Path(out)
    keys = list(dict.fromkeys(k for r in rows for k in r))
    text = io.StringIO(newline="")
    w = csv.DictWriter(text, fieldnames=keys)
    w.writeheader()
    w.writerows(rows)
    write_text_atomic(out, text.getvalue())
    return out
