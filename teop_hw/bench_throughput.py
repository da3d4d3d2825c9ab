"""``teop bench throughput``: jobs per second through a generated ring, and where a stage's time goes.

The run is what a user types (``teop gen ring --nodes 100 --jobs 200 --tasks 10 --duration
0.001`` then ``teop run SITE --processes 4``), done ``--repeats`` times; each row gives:

* jobs per second over the middle 80% of completions (``job_done`` records), and tasks per second;
* how much of the middle window each shared resource was held (release to return) and each
  robot ran a task: which of the two bounds the run;
* the stage chain of a resource handed from one job to the next (every job runs T1..Tn on
  psi1..psin, so each resource passes from job to job): the p50 of
  ``task_end`` of job A -> ``agent_returned`` at J_Dist -> the next job's agent released ->
  its first hand-over acknowledged -> ``task_start`` of job B, and the whole gap;
* CPU seconds of the run (this process and its workers) and the check.
"""

from __future__ import annotations

import argparse
import os
import statistics
import sys
import tempfile
import time
from collections import defaultdict
from pathlib import Path
from typing import Any, Sequence, TextIO

from . import cliargs
from .bench import write_json
from .bench_central import middle_80, rate_of
from .checker import check_records
from .config import load_site
from .errors import ConfigError
from .gen import write_ring
from .runner import run_site

CHAIN = ("end_to_returned", "returned_to_released", "released_to_first_hop", "first_hop_to_start", "gap")


def _p50(xs: Sequence[float]) -> float | None:
    return round(statistics.median(xs) * 1e3, 2) if xs else None


def window(records: Sequence[dict[str, Any]]) -> tuple[float, float]:
    """The middle 80% of job completions (the window the rate is measured over)."""
    ends = sorted(r["ts"] for r in records if r["kind"] == "job_done")
    if len(ends) < 5:
        return (ends[0], ends[-1]) if ends else (0.0, 0.0)
    lo, hi, _n = middle_80(ends)
    return lo, hi


def utilisation(records: Sequence[dict[str, Any]], lo: float, hi: float) -> tuple[dict[str, float], dict[str, float]]:
    """Share of [lo, hi] each resource was out with an agent, and each robot ran a task."""
    span = max(hi - lo, 1e-9)
    held: dict[str, float] = defaultdict(float)
    busy: dict[str, float] = defaultdict(float)
    out: dict[tuple[str, str], float] = {}
    running: dict[str, float] = {}
    for r in sorted(records, key=lambda r: r["ts"]):
        kind = r["kind"]
        if kind == "agent_released":
            for res in r.get("resources") or ():
                out[(res, r["agent"])] = r["ts"]
        elif kind in ("agent_returned", "agent_fenced"):
            for res in r.get("resources") or ():
                t0 = out.pop((res, r["agent"]), None)
                if t0 is not None:
                    held[res] += max(0.0, min(r["ts"], hi) - max(t0, lo))
        elif kind == "task_start":
            running[r["robot"]] = r["ts"]
        elif kind == "task_end" and r.get("robot") in running:
            t0 = running.pop(r["robot"])
            busy[r["robot"]] += max(0.0, min(r["ts"], hi) - max(t0, lo))
    return ({k: round(v / span, 3) for k, v in sorted(held.items())},
            {k: round(v / span, 3) for k, v in sorted(busy.items())})


def stage_chain(records: Sequence[dict[str, Any]]) -> dict[str, float | None]:
    """p50 milliseconds of each leg of a resource's hand-on from one job to the next."""
    first: dict[str, dict[str, dict[str, Any]]] = defaultdict(dict)
    hops: dict[str, list[dict[str, Any]]] = defaultdict(list)
    for r in records:
        aid = r.get("agent")
        if not isinstance(aid, str):
            continue
        if r["kind"] == "agent_hop":
            hops[aid].append(r)
        elif r["kind"] in ("agent_released", "task_start", "task_end", "agent_returned"):
            first[aid].setdefault(r["kind"], r)
    by_resource: dict[str, list[str]] = defaultdict(list)
    for aid, d in first.items():
        rel = d.get("agent_released")
        if rel and rel.get("resources"):
            by_resource[rel["resources"][0]].append(aid)
    legs: dict[str, list[float]] = {k: [] for k in CHAIN}
    for agents in by_resource.values():
        agents.sort(key=lambda a: first[a]["agent_released"]["ts"])
        for a_id, b_id in zip(agents, agents[1:]):
            a, b = first[a_id], first[b_id]
            if not {"task_end", "agent_returned"} <= a.keys() or "task_start" not in b:
                continue
            out = min((h["ts"] for h in hops[b_id] if h.get("src") == "jdist"), default=None)
            if out is None:
                continue
            legs["end_to_returned"].append(a["agent_returned"]["ts"] - a["task_end"]["ts"])
            legs["returned_to_released"].append(b["agent_released"]["ts"] - a["agent_returned"]["ts"])
            legs["released_to_first_hop"].append(out - b["agent_released"]["ts"])
            legs["first_hop_to_start"].append(b["task_start"]["ts"] - out)
            legs["gap"].append(b["task_start"]["ts"] - a["task_end"]["ts"])
    return {k: _p50(v) for k, v in legs.items()}


async def run_row(*, nodes: int, jobs: int, tasks: int, task_s: float, processes: int, policy: str | None,
                  directory: Path) -> dict[str, Any]:
    path = write_ring(directory / f"ring-{nodes}.toml", nodes, jobs=jobs, tasks=tasks, duration_s=task_s,
                      policy=policy)
    site = load_site(path)
    t0 = time.monotonic()
    res = await run_site(site, events_path=directory / "events.jsonl", processes=processes)
    wall = time.monotonic() - t0
    recs = res.records
    lo, hi = window(recs)
    held, busy = utilisation(recs, lo, hi)
    check = check_records(recs)
    done = [r["ts"] for r in recs if r["kind"] == "job_done"]
    task_ends = [r["ts"] for r in recs if r["kind"] == "task_end" and r.get("ok")]
    return {"jobs_per_s": round(rate_of(done), 2), "tasks_per_s": round(rate_of(task_ends), 1),
            "jobs_done": len(res.done), "jobs_failed": len(res.failed), "wall_s": round(wall, 3),
            "cpu_s": round(res.cpu_s, 3),
            "resource_held": round(statistics.mean(held.values()), 3) if held else None,
            "robot_busy": round(statistics.mean(busy.values()), 3) if busy else None,
            "chain_ms": stage_chain(recs), "check": "ok" if check.ok else check.violations[:5]}


async def bench_throughput(*, nodes: int = 100, jobs: int = 200, tasks: int = 10, task_s: float = 0.001,
                           processes: int = 4, repeats: int = 3, policy: str | None = None,
                           out: TextIO = sys.stdout) -> dict[str, Any]:
    print(f"bench throughput: ring of {nodes} nodes, {jobs} jobs of {tasks} tasks of {task_s * 1e3:g} ms, "
          f"{processes} host process(es), {repeats} run(s)", file=out, flush=True)
    rows = []
    for rep in range(repeats):
        with tempfile.TemporaryDirectory(prefix="teop-throughput-") as tmp:
            row = await run_row(nodes=nodes, jobs=jobs, tasks=tasks, task_s=task_s, processes=processes,
                                policy=policy, directory=Path(tmp))
        rows.append(row)
        c = row["chain_ms"]
        print(f"  run {rep + 1}: {row['jobs_per_s']:.1f} jobs/s ({row['tasks_per_s']:.0f} tasks/s), "
              f"{row['jobs_done']}/{jobs} done, resources held {row['resource_held']:.0%}, robots running "
              f"tasks {row['robot_busy']:.0%}; hand-on gap p50 {c['gap']} ms (end->returned "
              f"{c['end_to_returned']}, released->first hop {c['released_to_first_hop']}, first hop->start "
              f"{c['first_hop_to_start']}); CPU {row['cpu_s']:.1f} s in {row['wall_s']:.1f} s; check "
              f"{row['check'] if row['check'] != 'ok' else 'ok'}", file=out, flush=True)
    rates = sorted(r["jobs_per_s"] for r in rows)
    summary = {"min": rates[0], "median": round(statistics.median(rates), 2), "max": rates[-1]}
    print(f"  jobs/s over the middle 80% of completions: min {summary['min']}, median {summary['median']}, "
          f"max {summary['max']}; load average {os.getloadavg()[0]:.2f}", file=out, flush=True)
    return {"bench": "throughput", "nodes": nodes, "jobs": jobs, "tasks": tasks, "task_s": task_s,
            "processes": processes, "policy": policy, "rows": rows, "jobs_per_s": summary,
            "load_average": [round(x, 2) for x in os.getloadavg()]}


def add_parser(bsub: Any) -> None:
    """``teop bench throughput`` (registered by cli.py)."""
    p = bsub.add_parser("throughput", help="jobs per second through a generated ring",
                        description="Runs a generated ring (teop gen ring) with many short jobs, as "
                                    "teop run does, and reports jobs/s over the middle 80% of "
                                    "completions, what bounds it and where a stage's time goes.")
    p.add_argument("--nodes", type=cliargs.count, default=100)
    p.add_argument("--jobs", type=cliargs.count, default=200)
    p.add_argument("--tasks", type=cliargs.count, default=10)
    p.add_argument("--task-ms", type=float, default=1.0, metavar="MS", help="nominal milliseconds per task")
    p.add_argument("--processes", type=cliargs.count, default=4)
    p.add_argument("--repeats", type=cliargs.count, default=3)
    p.add_argument("--policy", choices=("conscientious", "guided"))
    p.add_argument("--json", type=Path, metavar="FILE")


async def run_cli(args: argparse.Namespace, out: TextIO = sys.stdout) -> int:
    if not 0 < args.task_ms <= 60_000:
        raise ConfigError("<command line>", "--task-ms", f"between 0 and 60000, got {args.task_ms:g}")
    data = await bench_throughput(nodes=args.nodes, jobs=args.jobs, tasks=args.tasks, task_s=args.task_ms / 1e3,
                                  processes=args.processes, repeats=args.repeats, policy=args.policy, out=out)
    if args.json:
        write_json(args.json, data)
    return 0 if all(r["check"] == "ok" and not r["jobs_failed"] for r in data["rows"]) else 1
