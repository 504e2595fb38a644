"""Result tables: SR with Wilson intervals, McNemar against the floor paired by (task, episode), survival and
completion columns only where the rows have them, and a summary CSV with the same numbers."""

import csv
import random

import pytest

from dexfuture.eval.stats import wilson_interval
from dexfuture.eval.tables import comparison_markdown, per_task_markdown, summary_records, write_rows_csv

# task a: floor 2/10, method 8/10 (6 episodes only the method succeeds on); task b: floor 10/10, method 9/10
FLOOR_A = [True, True] + [False] * 8
METHOD_A = [True] * 8 + [False] * 2
FLOOR_B = [True] * 10
METHOD_B = [True] * 9 + [False]


def _rows(a, b, e_t=1.0, split=False):
    rows = []
    for task, outcomes, first in (("a", a, 0), ("b", b, 10)):
        for i, ok in enumerate(outcomes):
            row = dict(task=task, episode=first + i, success=ok, E_t=e_t + 0.1 * i, E_r=3.0, E_j=0.5, E_ft=1.0,
                       steps=100 if ok else 40)  # fmt: skip
            if split:  # survived on all but the last episode of a task; completed exactly when successful
                row.update(survived=ok or i == len(outcomes) - 1, completed=ok)
            rows.append(row)
    return rows


def _compare(split=False):
    method = _rows(METHOD_A, METHOD_B, e_t=2.0, split=split)
    random.Random(0).shuffle(method)  # pairing goes by (task, episode), not by position
    return {"PD floor": _rows(FLOOR_A, FLOOR_B, split=split), "m": method}


def _record(records, method, task):
    (rec,) = [r for r in records if r["method"] == method and r["task"] == task]
    return rec


def test_records_pair_the_method_with_the_floor_episode_by_episode():
    records = summary_records(_compare())
    assert [(r["method"], r["task"]) for r in records] == [
        ("PD floor", "all"), ("PD floor", "a"), ("PD floor", "b"), ("m", "all"), ("m", "a"), ("m", "b")
    ]  # fmt: skip
    m = _record(records, "m", "all")
    assert (m["episodes"], m["n_success"], m["SR"]) == (20, 17, 85.0)
    assert (m["SR_low"], m["SR_high"]) == pytest.approx(tuple(100 * v for v in wilson_interval(17, 20)))
    # 6 episodes only the method succeeded on, 1 only the floor did: p = 2 · (C(7,0) + C(7,1)) / 2⁷
    assert (m["vs"], m["only_method"], m["only_baseline"]) == ("PD floor", 6, 1)
    assert m["p_mcnemar"] == pytest.approx(16 / 128)
    a, b = _record(records, "m", "a"), _record(records, "m", "b")
    assert (a["only_method"], a["only_baseline"], a["p_mcnemar"]) == (6, 0, pytest.approx(2 / 64))
    assert (b["only_method"], b["only_baseline"], b["p_mcnemar"]) == (0, 1, 1.0)
    assert "p_mcnemar" not in _record(records, "PD floor", "all")
    assert m["E_t"] == pytest.approx(2.45) and m["E_t_low"] < 2.45 < m["E_t_high"]
    assert "survived" not in m and "completed" not in m  # old rows: no such columns


def test_comparison_markdown_prints_intervals_p_and_per_task_columns():
    table = comparison_markdown(_compare(), notes=["heldout demos of D"])
    lines = table.splitlines()
    assert lines[0] == "- heldout demos of D" and "exact McNemar vs PD floor" in lines[1] and lines[2] == ""
    head, _, floor, m = lines[3:]
    assert head == ("| method | episodes | SR (%) | p vs PD floor | E_t (cm) | E_r (deg) | E_j (cm) | E_ft (cm) "
                    "| a | b |")  # fmt: skip
    assert floor.startswith("| PD floor | 20 | 60.0 [38.7, 78.1] | – | 1.45 [") and floor.endswith("| 20 | 100 |")
    assert m.startswith("| m | 20 | 85.0 [64.0, 94.8] | 0.125 (6:1) | 2.45 [") and m.endswith("| 80 | 90 |")


def test_survival_and_completion_columns_only_where_the_rows_have_them():
    table = comparison_markdown(_compare(split=True)).splitlines()
    head = next(line for line in table if line.startswith("| method"))
    assert "| SR (%) | p vs PD floor | survived (%) | completed (%) | E_t (cm) |" in head
    m = next(line for line in table if line.startswith("| m |"))
    # method survived 17 + 2 (the last episode of each task) = 19 of 20, completed 17 of 20
    assert "| 0.125 (6:1) | 95.0 [76.4, 99.1] | 85.0 [64.0, 94.8] |" in m
    rec = _record(summary_records(_compare(split=True)), "m", "all")
    assert (rec["n_survived"], rec["n_completed"]) == (19, 17)
    per_task = per_task_markdown(_compare(split=True)["m"]).splitlines()
    assert "| task | episodes | SR (%) | survived (%) | completed (%) | E_t (cm) |" in per_task[2]
    assert per_task[4].startswith("| a | 10 | 80.0 [49.0, 94.3] | 90.0 [59.6, 98.2] | 80.0 [49.0, 94.3] |")
    assert per_task[-1].startswith("| **all** | 20 | 85.0 [64.0, 94.8] |")
    old = per_task_markdown(_compare()["m"]).splitlines()
    assert "survived (%)" not in "\n".join(old) and old[4].startswith("| a | 10 | 80.0 [49.0, 94.3] | 2.45 [")


def test_refuses_to_pair_different_episode_sets():
    results = _compare()
    results["m"] = [r for r in results["m"] if r["episode"] != 19]
    with pytest.raises(ValueError, match=r"cannot pair m with PD floor: their episode sets differ: 1 only in PD floor "
                                         r"\(b#19\)"):  # fmt: skip
        comparison_markdown(results)
    results = _compare()
    results["m"] = [dict(r, episode=r["episode"] + 100) if r["task"] == "a" else r for r in results["m"]]
    with pytest.raises(ValueError, match=r"10 only in m \(a#100, a#101, a#102, \.\.\.\); 10 only in PD floor"):
        summary_records(results)
    results = _compare()
    for r in results["m"]:
        del r["episode"]
    with pytest.raises(ValueError, match="m: an episode row has no 'episode'"):
        summary_records(results)
    # without a floor row there is nothing to pair: no p column, no refusal
    alone = comparison_markdown({"m": results["m"], "n": _compare()["m"][:3]}, notes=())
    assert "p vs" not in alone and "McNemar" not in alone


def test_summary_csv_holds_the_table_numbers(tmp_path):
    records = summary_records(_compare(split=True))
    out = write_rows_csv(records, tmp_path / "summary.csv")
    back = list(csv.DictReader(out.open()))
    assert len(back) == len(records) == 6
    m = next(r for r in back if r["method"] == "m" and r["task"] == "all")
    assert float(m["SR"]) == 85.0 and float(m["p_mcnemar"]) == pytest.approx(0.125)
    assert float(m["survived_low"]) == pytest.approx(100 * wilson_interval(19, 20)[0])
    assert float(m["E_t_high"]) == pytest.approx(_record(records, "m", "all")["E_t_high"])
    floor = next(r for r in back if r["method"] == "PD floor" and r["task"] == "all")
    assert floor["p_mcnemar"] == "" and floor["n_success"] == "12"


def test_rows_read_back_from_a_csv_pair_too(tmp_path):
    """Episode CSVs hold outcomes as "True" / "False": read back, they give the same table."""
    results = _compare(split=True)
    back = {}
    for name, rows in results.items():
        path = write_rows_csv(rows, tmp_path / f"{name}.csv")
        back[name] = list(csv.DictReader(path.open()))
    assert comparison_markdown(back) == comparison_markdown(results)
