"""Result tables: per-task markdown and per-episode CSV."""

from __future__ import annotations

import csv
import os
import tempfile
from collections.abc import Mapping, Sequence
from pathlib import Path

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
    out.parent.mkdir(parents=True, exist_ok=True)
    keys = list(dict.fromkeys(k for r in rows for k in r))
    fd, tmp = tempfile.mkstemp(suffix=".csv", dir=out.parent)
    with os.fdopen(fd, "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=keys)
        w.writeheader()
        w.writerows(rows)
    os.chmod(tmp, 0o644)  # mkstemp makes 0600 files
    os.replace(tmp, out)
    return out
