"""Benchmarks: ``teop bench pipeline`` (paper Section 7.2's speedup experiment) and
``teop bench idle`` (the cost of agents that roam with nothing to serve)."""

from __future__ import annotations

import asyncio
import json
import resource
import statistics
import sys
import time
from pathlib import Path
from typing import Any, Sequence, TextIO

from . import protocol as wire
from .agent import AgentTask, MobileAgent
from .config import site_from_dict
from .model import RobotState, Site, Step
from .runner import SiteRun, run_site
from .sequence import Edit

OPS = ("sort", "merge", "add", "sub", "div")


def pipeline_site(robots: int, jobs: int, tasks: int, task_seconds: float) -> Site:
    """K robots all linked to each other and to J_Dist; tasks T1..Tn with resources psi1..psin."""
    rids = [f"R{i}" for i in range(1, robots + 1)]
    return site_from_dict({
        "site": {"name": f"bench-pipeline-{robots}"},
        "distributor": {"neighbours": rids},
        "resources": [{"id": f"psi{i}"} for i in range(1, tasks + 1)],
        "tasks": [{"id": f"T{i}", "resources": [f"psi{i}"], "duration_s": task_seconds,
                   "program": [{"op": OPS[(i - 1) % len(OPS)]}]} for i in range(1, tasks + 1)],
        "nodes": [{"id": r, "kind": "robot", "driver": "timed",
                   "neighbours": [o for o in rids if o != r]} for r in rids] if robots > 1 else
                 [{"id": "R1", "kind": "robot", "driver": "timed", "neighbours": ["X1"]},
                  {"id": "X1", "kind": "relay", "neighbours": ["R1"]}],
        "jobs": [{"id": f"J{j}", "sequences": [[f"T{i}" for i in range(1, tasks + 1)]]}
                 for j in range(1, jobs + 1)],
    }, f"<bench pipeline {robots} robots>")


def ideal_makespan_slots(robots: int, jobs: int, tasks: int) -> int:
    """Slots of the ideal pipeline: job j starts when a robot is free and T1 is free."""
    starts: list[int] = []
    for j in range(jobs):
        s = j  # T1 of job j cannot start before slot j (psi1 is used once per slot)
        if j >= robots:
            s = max(s, starts[j - robots] + tasks)
        starts.append(s)
    return starts[-1] + tasks


def handover_overheads(records: Sequence[dict[str, Any]]) -> list[float]:
    """Seconds from the task_end that enabled a task_start to that start.

    A start is enabled by the latest of: the previous task on the same robot, and the
    previous use of each of its resources."""
    recs = sorted((r for r in records if r["kind"] in ("task_start", "task_end")), key=lambda r: r["ts"])
    last_end_robot: dict[str, float] = {}
    last_end_res: dict[str, float] = {}
    out: list[float] = []
    for r in recs:
        if r["kind"] == "task_end":
            last_end_robot[r["robot"]] = r["ts"]
            for res in r["resources"]:
                last_end_res[res] = r["ts"]
            continue
        enablers = [last_end_robot.get(r["robot"])] + [last_end_res.get(x) for x in r["resources"]]
        known = [e for e in enablers if e is not None]
        if known:
            out.append(r["ts"] - max(known))
    return out


def _pct(values: Sequence[float], q: float) -> float:
    if not values:
        return 0.0
    s = sorted(values)
    return s[min(len(s) - 1, int(round(q * (len(s) - 1))))]


async def bench_pipeline(robot_counts: Sequence[int], *, jobs: int, tasks: int, task_seconds: float,
                         events_dir: Path | None, out: TextIO | None = None) -> dict[str, Any]:
    out = out or sys.stdout  # looked up now: a test's captured stdout, not the one at import
    results = []
    base = None
    counts = list(dict.fromkeys(robot_counts))
    if 1 not in counts:
        counts.insert(0, 1)  # speedups are over one robot, so one robot always runs first
    counts.sort()
    for k in counts:
        site = pipeline_site(k, jobs, tasks, task_seconds)
        path = events_dir / f"robots-{k}.jsonl" if events_dir else None
        res = await run_site(site, events_path=path)
        hops = sum(1 for r in res.records if r["kind"] == "agent_hop")
        n_tasks = sum(1 for r in res.records if r["kind"] == "task_end")
        over = handover_overheads(res.records)
        makespan = res.makespan_s
        if base is None:
            base = makespan  # counts[0] == 1
        ideal = ideal_makespan_slots(1, jobs, tasks) / ideal_makespan_slots(k, jobs, tasks)
        speedup = base / makespan if makespan else 0.0
        row: dict[str, Any] = {
            "robots": k, "makespan_s": round(makespan, 4), "speedup": round(speedup, 4),
            "ideal_speedup": round(ideal, 4), "ratio_to_ideal": round(speedup / ideal, 4),
            "jobs_done": len(res.done), "jobs_failed": len(res.failed),
            "hops_per_task": round(hops / n_tasks, 3) if n_tasks else None,
            "handover_overhead_ms": {"median": round(statistics.median(over) * 1e3, 3) if over else None,
                                     "p99": round(_pct(over, 0.99) * 1e3, 3),
                                     "max": round(max(over) * 1e3, 3) if over else None,
                                     "n": len(over)},
            "check": "ok" if res.report and res.report.ok else (res.report.violations if res.report else "?"),
            "events": str(path) if path else None,
        }
        results.append(row)
        print(f"robots={k}: makespan {makespan:.3f} s, speedup {speedup:.3f} (ideal {ideal:.3f}, "
              f"{100 * speedup / ideal:.1f}%), hops/task {row['hops_per_task']}, hand-over "
              f"median {row['handover_overhead_ms']['median']} ms p99 {row['handover_overhead_ms']['p99']} ms, "
              f"check {'ok' if row['check'] == 'ok' else 'FAILED'}", file=out, flush=True)
    return {"bench": "pipeline", "jobs": jobs, "tasks": tasks, "task_seconds": task_seconds,
            "results": results}


def idle_site(relays: int, policy: str = "conscientious") -> Site:
    robots = ["R1", "R2", "R3", "R4"]
    rel = [f"X{i}" for i in range(1, relays + 1)]
    ring = robots + rel
    nodes = []
    for i, n in enumerate(ring):
        kind = "robot" if n in robots else "relay"
        node = {"id": n, "kind": kind, "neighbours": [ring[(i + 1) % len(ring)]]}
        if kind == "robot":
            node["driver"] = "timed"
        nodes.append(node)
    return site_from_dict({
        "site": {"name": "bench-idle"},
        "migration": {"policy": policy},  # conscientious: the agents roam (guided ones wait)
        "distributor": {"neighbours": ["R1"]},
        "resources": [{"id": "psi"}],
        "tasks": [{"id": "T", "resources": ["psi"], "duration_s": 1, "program": [{"op": "sort"}]}],
        "nodes": nodes,
    }, "<bench idle>")


async def bench_idle(*, agents: int, seconds: float, relays: int = 6, warmup_s: float = 3.0,
                     policy: str = "conscientious", out: TextIO = sys.stdout) -> dict[str, Any]:
    """Release ``agents`` agents that serve a state no robot is in; measure this process's CPU."""
    site = idle_site(relays, policy)
    async with SiteRun(site, events_path=None) as run:
        assert run.log is not None and run.distributor is not None  # SiteRun.__aenter__ sets both
        t = run.distributor.transport
        for i in range(agents):
            ghost = MobileAgent(id=f"ghost:{i}", site=site.prefix, job=f"ghost{i}", seq=0,
                                tasks=[AgentTask("T", ("psi",), (Step("sort"),), 1.0)],
                                serves=RobotState(f"ghost{i}", 0, "T"), sets=RobotState(),
                                hop_seq=1, hops=1)
            await t.request(t.key(wire.node_inbox(site.distributor_neighbours[0])), ghost.to_bytes(),
                            timeout=2.0)
        await asyncio.sleep(warmup_s)
        hops0 = run.log.counts["agent_hop"]
        cpu0, wall0 = _cpu(), time.monotonic()
        await asyncio.sleep(seconds)
        cpu1, wall1 = _cpu(), time.monotonic()
        hops1 = run.log.counts["agent_hop"]
    pct = 100.0 * (cpu1 - cpu0) / (wall1 - wall0)
    row = {"bench": "idle", "agents": agents, "policy": policy, "nodes": len(site.nodes),
           "seconds": round(wall1 - wall0, 3),
           "cpu_percent_of_one_core": round(pct, 2),
           "hops_per_second": round((hops1 - hops0) / (wall1 - wall0), 2)}
    print(f"{agents} idle agents ({policy}) on {len(site.nodes)} nodes: {pct:.1f}% of one core, "
          f"{row['hops_per_second']} hops/s", file=out, flush=True)
    return row


def _cpu() -> float:
    r = resource.getrusage(resource.RUSAGE_SELF)
    return r.ru_utime + r.ru_stime


def write_json(path: Path, data: Any) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(data, indent=2) + "\n")


async def bench_sequence(site: Site, *, edits: int, interval_s: float, time_scale: float,
                         processes: int = 1, out: TextIO = sys.stdout) -> dict[str, Any]:
    """Apply ``edits`` reorders while the site's jobs run; how long until every robot has
    each new version (``sequence_updated`` after ``sequence_released``)."""
    tasks = [t for t in site.jobs[0].sequences[0]] if site.jobs else []
    if len(tasks) < 3:
        raise ValueError("the site's first job needs at least 3 tasks to reorder")
    async with SiteRun(site, events_path=None, time_scale=time_scale, processes=processes) as run:
        assert run.log is not None and run.distributor is not None  # SiteRun.__aenter__ sets both
        run.distributor.submit(site.jobs)
        for i in range(edits):
            await asyncio.sleep(interval_s)
            a, b = (tasks[2], tasks[1]) if i % 2 == 0 else (tasks[1], tasks[2])
            run.distributor.edit(Edit("move", a, after=tasks[0]))
        await asyncio.sleep(1.0)
        await run.log.settle()
        records = list(run.log.records)
    robots = len(site.robot_nodes)
    delays = [r["since_release_ms"] for r in records if r["kind"] == "sequence_updated"]
    per_version: dict[int, list[float]] = {}
    for r in records:
        if r["kind"] == "sequence_updated":
            per_version.setdefault(r["version"], []).append(r["since_release_ms"])
    complete = [max(v) for v in per_version.values() if len(v) == robots]
    row: dict[str, Any] = {"bench": "sequence", "site": site.name, "robots": robots, "nodes": len(site.nodes),
           "processes": processes,
           "edits": edits, "updates": len(delays),
           "versions_reaching_every_robot": len(complete),
           "update_ms": {"median": round(statistics.median(delays), 2) if delays else None,
                         "p99": round(_pct(delays, 0.99), 2), "max": round(max(delays), 2) if delays else None},
           "all_robots_ms": {"median": round(statistics.median(complete), 2) if complete else None,
                             "max": round(max(complete), 2) if complete else None}}
    print(f"mu_seq on {len(site.nodes)} nodes / {robots} robots, {edits} edits while jobs run: "
          f"{row['versions_reaching_every_robot']}/{edits} versions reached every robot; per robot "
          f"median {row['update_ms']['median']} ms max {row['update_ms']['max']} ms; last robot "
          f"median {row['all_robots_ms']['median']} ms max {row['all_robots_ms']['max']} ms",
          file=out, flush=True)
    return row
