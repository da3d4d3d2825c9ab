"""The independent invariant checker behind ``teop check EVENTS.jsonl``.

It trusts nothing but the log and proves, from ``task_start``/``task_end`` intervals and the
jobs' sequences in ``job_submitted``:

1. mutual exclusion: per resource, intervals of different robots never overlap;
2. one task at a time per robot;
3. order: within a sequence of a job, task i+1 starts after task i ended, on the same robot;
4. exactly once: every task of every done job ran once (a re-run after a fault is marked
   ``rerun: true`` and follows a failed attempt); with on-the-fly edits the job's last plan
   (``job_replanned``) is the one that must have run, and order is checked along it;
5. nothing lost: every submitted job ends in ``job_done`` or ``job_failed`` with a reason;
6. physical safety: the simulation recorded no ``collision`` and no ``zone_shared``.

A ``resource_released`` record (a hand-off spot the robot has left, mid-task) ends that
resource's interval early.

Timestamps of different PCs are compared directly, so clocks must agree (NTP);
``tolerance_s`` forgives that much skew.
"""

from __future__ import annotations

from collections import defaultdict
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Iterable

from .events import read_log


@dataclass
class Interval:
    robot: str
    job: str
    task: str
    agent: str
    resources: tuple[str, ...]
    start: float
    end: float | None = None
    ok: bool | None = None
    rerun: bool = False
    line: int = 0


@dataclass
class Report:
    violations: list[str] = field(default_factory=list)
    jobs: int = 0
    tasks_run: int = 0
    robots: int = 0
    events: int = 0

    @property
    def ok(self) -> bool:
        return not self.violations

    def add(self, invariant: int, text: str) -> None:
        names = {0: "log", 1: "mutual exclusion", 2: "one task per robot", 3: "order",
                 4: "exactly once", 5: "nothing lost", 6: "physical safety"}
        self.violations.append(f"invariant {invariant} ({names[invariant]}): {text}")


def check_file(path: str | Path, *, tolerance_s: float = 0.0) -> Report:
    records, problems = read_log(path)
    report = check_records(records, tolerance_s=tolerance_s)
    for p in problems:
        report.add(0, p)
    return report


def check_records(records: Iterable[dict[str, Any]], *, tolerance_s: float = 0.0) -> Report:
    records = sorted(records, key=lambda r: r["ts"])
    report = Report(events=len(records))
    intervals: list[Interval] = []
    open_: dict[tuple[str, str, str], Interval] = {}
    jobs: dict[str, list[list[str]]] = {}
    ever: dict[str, set[str]] = {}  # every task any plan of the job had (edits change plans)
    ends: dict[str, dict[str, Any]] = {}
    released: dict[tuple[str, str], float] = {}
    agents_out: dict[str, int] = {}
    for rec in records:
        kind = rec["kind"]
        line = rec.get("_line", 0)
        try:
            if kind in ("job_submitted", "job_replanned"):
                seqs = rec.get("sequences") or [rec["tasks"]]
                job = str(rec["job"])
                if kind == "job_replanned" and job not in jobs:
                    report.add(0, f"line {line}: job {job} replanned before it was submitted")
                jobs[job] = [list(map(str, s)) for s in seqs]
                ever.setdefault(job, set()).update(t for s in jobs[job] for t in s)
            elif kind == "task_start":
                key = (str(rec["robot"]), str(rec["job"]), str(rec["task"]))
                if key in open_:
                    report.add(2, f"line {line}: {key[0]} starts {key[2]} of {key[1]} again "
                                  "before it ended")
                iv = Interval(key[0], key[1], key[2], str(rec.get("agent", "")),
                              tuple(map(str, rec["resources"])), float(rec["ts"]),
                              rerun=bool(rec.get("rerun", False)), line=line)
                open_[key] = iv
                intervals.append(iv)
            elif kind == "task_end":
                key = (str(rec["robot"]), str(rec["job"]), str(rec["task"]))
                iv = open_.pop(key, None)
                if iv is None:
                    report.add(0, f"line {line}: task_end of {key[2]} ({key[1]}) on {key[0]} "
                                  "without a task_start")
                    continue
                iv.end, iv.ok = float(rec["ts"]), bool(rec["ok"])
            elif kind == "agent_released":
                agents_out[str(rec["agent"])] = line
            elif kind == "agent_returned":
                agents_out.pop(str(rec["agent"]), None)
            elif kind == "resource_released":
                for r in rec["resources"]:
                    released.setdefault((str(rec["agent"]), str(r)), float(rec["ts"]))
            elif kind == "collision":
                report.add(6, f"line {line}: robots {', '.join(map(str, rec['robots']))} collided "
                              f"at {rec.get('sim_time_s')} s (simulated)")
            elif kind == "zone_shared":
                report.add(6, f"line {line}: robots {', '.join(map(str, rec['robots']))} were in "
                              f"{rec['zone']} together at {rec.get('sim_time_s')} s (simulated)")
            elif kind in ("job_done", "job_failed"):
                job = str(rec["job"])
                if job in ends:
                    report.add(5, f"line {line}: job {job} ends twice")
                ends[job] = rec
                if kind == "job_failed" and not str(rec.get("reason", "")).strip():
                    report.add(5, f"line {line}: job {job} failed without a reason")
        except (KeyError, TypeError, ValueError) as exc:
            report.add(0, f"line {line}: {kind} record lacks or garbles a field ({exc})")
    for iv in open_.values():
        report.add(5, f"line {iv.line}: {iv.robot} started {iv.task} of {iv.job} and never ended it")
    for agent, line in agents_out.items():
        report.add(5, f"line {line}: agent {agent} was released and never came back to relinquish")

    closed = [iv for iv in intervals if iv.end is not None]
    report.jobs, report.tasks_run = len(jobs), len(closed)
    report.robots = len({iv.robot for iv in intervals})

    # 1. mutual exclusion per resource, 2. one task at a time per robot
    by_resource: dict[str, list[Interval]] = defaultdict(list)
    by_robot: dict[str, list[Interval]] = defaultdict(list)
    for iv in closed:
        for r in iv.resources:
            cut = released.get((iv.agent, r))
            if cut is not None and iv.start <= cut < (iv.end or cut):
                by_resource[r].append(Interval(iv.robot, iv.job, iv.task, iv.agent, iv.resources,
                                               iv.start, cut, iv.ok, iv.rerun, iv.line))
            else:
                by_resource[r].append(iv)
        by_robot[iv.robot].append(iv)
    for resource, ivs in by_resource.items():
        for a, b in _overlaps(ivs, tolerance_s):
            if a.robot != b.robot:
                report.add(1, f"{resource} held by {a.robot} ({a.task} of {a.job}, "
                              f"{a.start:.3f}-{a.end:.3f}) and {b.robot} ({b.task} of {b.job}, "
                              f"{b.start:.3f}-{b.end:.3f}) at once")
    for robot, ivs in by_robot.items():
        for a, b in _overlaps(ivs, tolerance_s):
            report.add(2, f"{robot} runs {a.task} of {a.job} and {b.task} of {b.job} at once")

    # 3. order, 4. exactly once
    runs: dict[tuple[str, str], list[Interval]] = defaultdict(list)
    for iv in closed:
        runs[(iv.job, iv.task)].append(iv)
    for (job, task), ivs in runs.items():
        if job not in jobs:
            report.add(4, f"task {task} ran for job {job}, which was never submitted")
        elif task not in ever.get(job, set()):
            report.add(4, f"task {task} ran for job {job}, which has no such task")
        oks = [iv for iv in ivs if iv.ok]
        if len(oks) > 1:
            report.add(4, f"task {task} of {job} ran {len(oks)} times")
        for prev, iv in zip(ivs, ivs[1:]):
            if not iv.rerun:
                report.add(4, f"task {task} of {job} started again at line {iv.line} "
                              "without being logged as a re-run")
            elif prev.ok:
                report.add(4, f"task {task} of {job} re-run at line {iv.line} after it succeeded")
    for job, seqs in jobs.items():
        done = ends.get(job, {}).get("kind") == "job_done"
        for seq in seqs:
            for i, task in enumerate(seq):
                ok_runs = [iv for iv in runs.get((job, task), []) if iv.ok]
                if done and not ok_runs:
                    report.add(4, f"job {job} is done but task {task} never ran to its end")
                if i == 0 or not ok_runs:
                    continue
                prev_runs = [iv for iv in runs.get((job, seq[i - 1]), []) if iv.ok]
                if not prev_runs:
                    report.add(3, f"task {task} of {job} ran but its predecessor {seq[i - 1]} did not")
                    continue
                prev, cur = prev_runs[-1], ok_runs[0]
                if cur.start + tolerance_s < (prev.end or 0):
                    report.add(3, f"task {task} of {job} started at {cur.start:.3f} before "
                                  f"{seq[i - 1]} ended at {prev.end:.3f}")
                if cur.robot != prev.robot:
                    report.add(3, f"task {task} of {job} ran on {cur.robot} but {seq[i - 1]} "
                                  f"on {prev.robot}: a sequence stays on one robot")

    # 5. nothing lost
    for job in jobs:
        if job not in ends:
            report.add(5, f"job {job} was submitted and never ended (no job_done or job_failed)")
    for job in ends:
        if job not in jobs:
            report.add(5, f"job {job} ended but was never submitted")
    return report


def _overlaps(ivs: list[Interval], tolerance_s: float):
    """Pairs of intervals that overlap by more than ``tolerance_s`` (sweep by start)."""
    ivs = sorted(ivs, key=lambda iv: iv.start)
    active: list[Interval] = []
    for iv in ivs:
        active = [a for a in active if (a.end or 0) - tolerance_s > iv.start]
        for a in active:
            yield a, iv
        active.append(iv)
