"""Result tables: per-task markdown and per-episode CSV."""

from __future__ import annotations

import csv
import io
from collections.abc import Mapping, Sequence
from pathlib import Path

from dexfuture.atomic import write_text_atomic
from dexfuture.metrics import summarize


def floor_markdown(per_task: Mapping[str, Mapping], rows: Sequence[Mapping]) -> str:
    """Markdown table: task | episodes | SR % | E_t cm | E_r deg | E_j cm | E_ft cm | mean steps."""
    lines = [
        "| task | episodes | SR (%) | E_t (cm) | E_r (deg) | E_j (cm) | E_ft (cm) | steps survived |",
        "|---|---:|---:|---:|---:|---:|---:|---:|",
    ]

    def fmt(name: str, s: Mapping) -> str:
        return (f"| {name} | {s['episodes']} | {s['SR']:.1f} | {s['E_t']:.2f} | {s['E_r']:.1f} | {s['E_j']:.2f} "
                f"| {s['E_ft']:.2f} | {s['steps']:.0f} |")  # fmt: skip

    for name, s in per_task.items():
        lines.append(fmt(name, s))
    lines.append(fmt("**all**", summarize(rows)))
    return "\n".join(lines)


def write_rows_csv(rows: Sequence[Mapping], out: str | Path) -> Path:
    out = Path(out)
    keys = list(dict.fromkeys(k for r in rows for k in r))
    text = io.StringIO(newline="")
    w = csv.DictWriter(text, fieldnames=keys)
    w.writeheader()
    w.writerows(rows)
    write_text_atomic(out, text.getvalue())
    return out


def comparison_markdown(summaries: Mapping[str, Mapping], rows_by_method: Mapping[str, Sequence[Mapping]]) -> str:
    """One row per method: overall SR and errors, then the SR of every task (tasks as columns)."""
    from dexfuture.metrics import group_by_task

    per_task = {m: group_by_task(rows) for m, rows in rows_by_method.items()}
    tasks = sorted({t for p in per_task.values() for t in p})
    head = "| method | episodes | SR (%) | E_t (cm) | E_r (deg) | E_j (cm) | E_ft (cm) | " + " | ".join(tasks) + " |"
    lines = [head, "|---|" + "---:|" * (6 + len(tasks))]
    for m, s in summaries.items():
        cells = [f"{per_task[m][t]['SR']:.0f}" if t in per_task[m] else "–" for t in tasks]
        lines.append(f"| {m} | {s['episodes']} | {s['SR']:.1f} | {s['E_t']:.2f} | {s['E_r']:.1f} | {s['E_j']:.2f} "
                     f"| {s['E_ft']:.2f} | " + " | ".join(cells) + " |")  # fmt: skip
    return "\n".join(lines)
