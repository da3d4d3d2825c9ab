"""Figures from an event log: task durations and their spread, idle periods, makespan.

Times use the robots' own clock (``robot_time_s``, simulated seconds) where the log has it,
else wall-clock ``ts``."""

from __future__ import annotations

import statistics
from collections import defaultdict
from typing import Any, Sequence


def _t(rec: dict[str, Any]) -> float:
    return float(rec.get("robot_time_s", rec["ts"]))


def task_durations(records: Sequence[dict[str, Any]]) -> dict[str, dict[str, float]]:
    """Per task id: n, min, median, max and spread (max - min) of its run times."""
    starts = {}
    runs: dict[str, list[float]] = defaultdict(list)
    for r in sorted(records, key=lambda r: r["ts"]):
        key = (r.get("robot"), r.get("job"), r.get("task"))
        if r["kind"] == "task_start":
            starts[key] = _t(r)
        elif r["kind"] == "task_end" and r.get("ok") and key in starts:
            runs[r["task"]].append(_t(r) - starts.pop(key))
    return {task: {"n": len(v), "min": round(min(v), 2), "median": round(statistics.median(v), 2),
                   "max": round(max(v), 2), "spread": round(max(v) - min(v), 2)}
            for task, v in sorted(runs.items())}


def idle_periods(records: Sequence[dict[str, Any]]) -> list[dict[str, Any]]:
    """Waits of a robot between two tasks of one job (its next agent or resource not there)."""
    last_end: dict[tuple[str, str], dict[str, Any]] = {}
    out = []
    for r in sorted(records, key=lambda r: r["ts"]):
        if r["kind"] == "task_end" and r.get("ok"):
            last_end[(r["robot"], r["job"])] = r
        elif r["kind"] == "task_start":
            prev = last_end.pop((r["robot"], r["job"]), None)
            if prev is not None:
                out.append({"robot": r["robot"], "job": r["job"], "after": prev["task"],
                            "before": r["task"], "seconds": round(_t(r) - _t(prev), 3)})
    return out


def makespan(records: Sequence[dict[str, Any]]) -> float:
    starts = [_t(r) for r in records if r["kind"] == "task_start"]
    ends = [_t(r) for r in records if r["kind"] == "task_end"]
    return (max(ends) - min(starts)) if starts and ends else 0.0
