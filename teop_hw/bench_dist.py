"""``teop bench distributor``: the distributor's cost per event against its backlog.

The job book and its ledger are driven directly, without Zenoh (they are synchronous and
network-free): a site of ``robots`` robots where every job is the same chain of tasks, so
every waiting job queues for the same resources; ``queued`` jobs wait behind the ones in
progress, and each finished job is replaced by a new one so the backlog stays constant.
Timed: the handling of one event, an agent returning (ledger, reconciliation, the release
it unblocks) or a robot reporting a resource freed mid-task, in microseconds. Also counted:
how many waiting agents each event looked at.
"""

from __future__ import annotations

import gc
import sys
import time
from pathlib import Path
from typing import Any, Sequence, TextIO

from . import cliargs
from .agent import RETURNING, MobileAgent
from .bench import write_json
from .config import site_from_dict
from .jobbook import JobBook
from .model import FREE, Job, RobotState, Site

TASKS = 3


def _site(robots: int) -> Site:
    return site_from_dict({
        "site": {"name": "bench-dist"},
        "distributor": {"neighbours": ["R1"]},
        "resources": [{"id": f"psi{i}"} for i in range(1, TASKS + 1)] + [{"id": "spot", "handoff": True}],
        "tasks": [{"id": f"T{i}", "duration_s": 1,
                   # T1 ends at the hand-off spot, T2 starts there and releases it mid-task
                   "resources": [f"psi{i}"] + (["spot"] if i in (1, 2) else []),
                   "program": [{"op": "release", "resources": ["spot"]}] if i == 2 else [{"op": "sort"}]}
                  for i in range(1, TASKS + 1)],
        "nodes": [{"id": f"R{i}", "kind": "robot", "driver": "timed", "neighbours": ["X"]}
                  for i in range(1, robots + 1)] + [{"id": "X", "kind": "relay", "neighbours": ["R1"]}],
    }, "<bench site>")


class _Sink:
    """The book's effects, kept in memory (no network): agents sent wait here to run."""

    def __init__(self) -> None:
        self.out: dict[str, MobileAgent] = {}

    def emit(self, kind: str, **fields: Any) -> None:
        pass

    def send(self, agent: MobileAgent, entries: Sequence[str] | None) -> None:
        self.out[agent.id] = agent

    def orders_changed(self) -> None:
        pass

    def take_out(self, robot: str, reason: str) -> None:
        pass

    def new_version(self, version: int) -> None:
        pass


def _pct(xs: list[float], p: float) -> float:
    xs = sorted(xs)
    return xs[min(len(xs) - 1, int(p / 100 * len(xs)))]


def measure(queued: int, *, events: int = 2000, robots: int = 4) -> dict[str, Any]:
    """Per-event cost with ``queued`` jobs waiting behind ``robots`` in progress."""
    site = _site(robots)
    sink = _Sink()
    book = JobBook(site, sink, "bench")
    for r in range(1, robots + 1):
        book.robot_joined(f"R{r}")
    n = 0

    def submit(k: int) -> None:
        nonlocal n
        book.submit([Job(f"J{n + i}", (tuple(f"T{t}" for t in range(1, TASKS + 1)),)) for i in range(k)])
        n += k

    submit(queued + robots)
    state = {f"R{r}": FREE for r in range(1, robots + 1)}
    returns: list[float] = []
    releases: list[float] = []
    examined: list[int] = []
    gc.collect()
    while len(returns) < events:
        aid = next((a for a, ag in sink.out.items() if ag.serves in state.values()), None)
        if aid is None:
            raise RuntimeError("the bench's site stalled: no agent matches a robot")
        agent = sink.out.pop(aid)
        robot = next(r for r, s in state.items() if s == agent.serves)
        book.claimed(book.jobs[agent.job], agent, robot)  # the robot's claim, as Recovery records it
        if "spot" in agent.resources and agent.task_ids[0] == "T2":  # the mid-task release
            t0 = time.perf_counter()
            book.resource_released(agent.id, agent.epoch, agent.inc, robot, ["spot"])
            releases.append((time.perf_counter() - t0) * 1e6)
        last = agent.task_ids[-1]
        nxt = agent.plan[agent.plan.index(last) + 1] if agent.plan.index(last) + 1 < len(agent.plan) else None
        state[robot] = RobotState(agent.job, agent.seq, nxt) if nxt else FREE
        back = MobileAgent(agent.id, agent.site, agent.job, agent.seq, agent.tasks, agent.serves, agent.sets,
                           epoch=agent.epoch, mode=RETURNING, plan=list(agent.plan), inc=agent.inc,
                           outcome={"ok": True, "robot": robot, "next": nxt, "now": list(agent.plan),
                                    "stdb_version": 0})
        before = book.queues.examined
        t0 = time.perf_counter()
        book.agent_returned(back)
        returns.append((time.perf_counter() - t0) * 1e6)
        examined.append(book.queues.examined - before)
        if nxt is None:
            submit(1)  # the backlog stays where it was
    waiting_jobs = len(book.jobs) - robots
    return {"queued": queued, "robots": robots, "events": len(returns), "jobs_waiting_at_end": waiting_jobs,
            "jobs_in_memory": len(book.jobs), "jobs_compacted": len(book.ended),
            "return_us_p50": round(_pct(returns, 50), 2), "return_us_p99": round(_pct(returns, 99), 2),
            "release_us_p50": round(_pct(releases, 50), 2) if releases else None,
            "release_us_p99": round(_pct(releases, 99), 2) if releases else None,
            "examined_per_return_max": max(examined)}


def bench_distributor(queued: Sequence[int], *, events: int = 2000, robots: int = 4,
                      out: TextIO = sys.stdout) -> dict[str, Any]:
    rows = []
    for q in queued:
        row = measure(q, events=events, robots=robots)
        rows.append(row)
        print(f"queued {q:>6}: return p50 {row['return_us_p50']:>7.1f} us  p99 {row['return_us_p99']:>7.1f} us"
              f"  release p50 {row['release_us_p50']:>6.1f} us  p99 {row['release_us_p99']:>6.1f} us"
              f"  (looked at <= {row['examined_per_return_max']} waiting agents a return)", file=out, flush=True)
    base = rows[0]["return_us_p50"]
    return {"rows": rows, "events": events, "robots": robots,
            "p50_ratio_to_first": [round(r["return_us_p50"] / base, 2) for r in rows]}


def add_parser(bsub: Any) -> None:
    """``teop bench distributor`` (registered by cli.py)."""
    p = bsub.add_parser("distributor", help="the distributor's cost per event against its backlog",
                        description="Drives the job book and ledger without Zenoh: QUEUED jobs wait "
                                    "behind ROBOTS in progress; times each return and mid-task "
                                    "release (microseconds, p50/p99).")
    p.add_argument("--queued", type=cliargs.counts, default=[50, 500, 5000], metavar="50,500,5000")
    p.add_argument("--events", type=cliargs.count, default=2000, help="returns timed per backlog")
    p.add_argument("--robots", type=cliargs.count, default=4)
    p.add_argument("--json", type=Path, metavar="FILE")


def run_cli(args: Any, out: TextIO = sys.stdout) -> int:
    data = bench_distributor(args.queued, events=args.events, robots=args.robots, out=out)
    if args.json:
        write_json(args.json, data)
    return 0


__all__ = ["add_parser", "bench_distributor", "measure", "run_cli"]
