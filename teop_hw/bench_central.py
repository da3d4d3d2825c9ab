"""``teop bench central``: the paper's Fig. 3, mobile agents against a central scheduler.

Both systems run in one run, on the same generated site (a ring with chords like
``configs/emulation-100.toml``: 10% robots, 10% resource nodes, the rest relays) and the
same jobs (J jobs of N sequential tasks T1..TN, task Ti holding psi_i, Sort, Merge, Add,
Sub and Div repeated, 2 s each, times the time scale). The batches of both alternate, so
a busy machine slows both alike.

Measured per batch:

* seconds per task: the mean over jobs of (the job's last task_end - its first
  task_start) / N, in site seconds (divided by the time scale): 2 s plus the cost of the
  hand-overs or grants and of waiting for a resource the previous job holds;
* messages per task: counted at the transport boundary (:class:`WireCounter` wraps every
  :class:`~teop_hw.transport.Transport` of this process): each query, each reply, each put,
  split by site so the idle side's traffic never lands in the other's count. Event-log
  traffic (``events/``, ``log/``) is counted apart and excluded, on both sides.

``--sweep`` grows robots and the task rate with the server in its own process, to find
where it saturates a core, and runs the agents (hosts in worker processes) on the same
load.
"""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import dataclasses
import json
import os
import resource
import statistics
import sys
import tempfile
import time
from collections import Counter
from contextlib import AsyncExitStack
from pathlib import Path
from typing import Any, AsyncIterator, Callable, Mapping, Sequence, TextIO

from . import cliargs
from .bench import write_json
from .central import CentralRun
from .checker import check_records
from .config import site_from_dict
from .errors import ConfigError, RunError
from .model import Job, Site
from .runner import SiteRun
from .transport import Outcome, Transport

OPS = ("sort", "merge", "add", "sub", "div")
TASK_SECONDS = 2.0  # the paper's emulated tasks (Section 7.1)
PAPER_FIG3 = ("Section 7.1.1 (Fig. 3): below 30 tasks per job the centralized mechanism performs "
              "'a tad better'; beyond 30 its average time per task rises rapidly, the agents' "
              "only gradually. The paper gives the curves, not their values.")


# -- sites -----------------------------------------------------------------------------------------


def emulation_site_dict(nodes: int = 100, tasks: int = 10, *, robots: int | None = None,
                        resource_nodes: int | None = None, task_seconds: float = TASK_SECONDS,
                        policy: str | None = None, name: str | None = None,
                        jobs: Sequence[Job] = (), task_specs: Sequence[dict[str, Any]] = ()) -> dict[str, Any]:
    """A generated emulation site: node i links to i+1 and i+7 (a ring with chords); robots
    and resource nodes spread evenly (10% each by default), relays in between.

    Tasks T1..T``tasks`` hold psi1..psi``tasks`` (Sort, Merge, Add, Sub, Div repeated), or
    ``task_specs`` (site-file task tables) replace them."""
    robots = max(1, nodes // 10) if robots is None else robots
    resource_nodes = max(0, nodes // 10) if resource_nodes is None else resource_nodes
    if nodes < 2 or robots < 1 or robots + resource_nodes > nodes:
        raise ConfigError("<bench central>", "--nodes", f"{nodes} nodes cannot hold {robots} robots "
                                                        f"and {resource_nodes} resource nodes")
    specs = list(task_specs) or [{"id": f"T{i}", "resources": [f"psi{i}"], "duration_s": task_seconds,
                                  "program": [{"op": OPS[(i - 1) % len(OPS)]}]} for i in range(1, tasks + 1)]
    resources = list(dict.fromkeys(r for t in specs for r in t["resources"]))
    width = len(str(nodes - 1))
    ids = [f"N{i:0{width}d}" for i in range(nodes)]
    robot_at = {round(k * nodes / robots) for k in range(robots)}
    free = [i for i in range(nodes) if i not in robot_at]
    step = nodes / max(1, resource_nodes)
    res_at: dict[int, int] = {}
    for k in range(resource_nodes):  # halfway between robots, or the nearest free slot
        want = int(k * step + step / 2) % nodes
        at = min((i for i in free if i not in res_at), key=lambda i: ((i - want) % nodes, i))
        res_at[at] = k
    node_list: list[dict[str, Any]] = []
    for i, nid in enumerate(ids):
        neigh = sorted({ids[(i + 1) % nodes], ids[(i + 7) % nodes]} - {nid})
        node: dict[str, Any] = {"id": nid, "neighbours": neigh}
        if i in robot_at:
            node.update(kind="robot", driver="timed")
        elif i in res_at:
            node.update(kind="resource", resource=resources[res_at[i] % len(resources)])
        else:
            node["kind"] = "relay"
        node_list.append(node)
    data: dict[str, Any] = {
        "site": {"name": name or f"bench-central-{nodes}"},
        "distributor": {"neighbours": sorted({ids[0], ids[nodes // 2]})},
        "resources": [{"id": r} for r in resources],
        "tasks": specs,
        "nodes": node_list,
    }
    if policy:
        data["migration"] = {"policy": policy}
    if jobs:
        data["jobs"] = [{"id": j.id, "sequences": [list(s) for s in j.sequences]} for j in jobs]
    return data


def _toml_value(v: Any) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, (int, float)):
        return repr(v)
    if isinstance(v, str):
        return json.dumps(v)
    if isinstance(v, list):
        return "[" + ", ".join(_toml_value(x) for x in v) + "]"
    if isinstance(v, dict):
        return "{ " + ", ".join(f"{k} = {_toml_value(x)}" for k, x in v.items()) + " }"
    raise TypeError(f"cannot write {type(v).__name__} as TOML")


def to_toml(data: dict[str, Any]) -> str:
    """TOML for a generated site (tables and arrays of tables of plain values)."""
    out: list[str] = []
    for key, value in data.items():
        rows = value if isinstance(value, list) else [value]
        for row in rows:
            out.append(f"[[{key}]]" if isinstance(value, list) else f"[{key}]")
            out += [f"{k} = {_toml_value(v)}" for k, v in row.items()]
            out.append("")
    return "\n".join(out)


def build_site(data: dict[str, Any], directory: Path) -> Site:
    """Write the site to ``directory`` (worker processes load it from there) and load it."""
    path = directory / f"{data['site']['name']}.toml"
    path.write_text(to_toml(data))
    return site_from_dict(data, path)


def pipeline_jobs(tasks: int, jobs: int, tag: str) -> list[Job]:
    return [Job(f"J{tag}.{j}", (tuple(f"T{i}" for i in range(1, tasks + 1)),)) for j in range(1, jobs + 1)]


# -- counting messages ---------------------------------------------------------------------------


class WireCounter:
    """Counts messages at the transport boundary of every Transport in this process.

    A query is one message and its reply (or refusal) another; a put is one message and
    each delivery to a subscriber is counted apart (``delivery``). Keys are grouped by the
    site prefix they start with; ``events/`` and ``log/`` keys are the event log's."""

    def __init__(self, prefixes: Sequence[str]) -> None:
        self.prefixes = sorted(prefixes, key=len, reverse=True)
        self.counts: Counter[tuple[str, str, str]] = Counter()  # (prefix, coord|log, what)
        self._saved: dict[str, Any] = {}

    def _add(self, key: str, what: str, n: int = 1) -> None:
        prefix = next((p for p in self.prefixes if key.startswith(p + "/")), "")
        rest = key[len(prefix) + 1:] if prefix else key
        kind = "log" if rest.startswith(("events/", "log/")) else "coord"
        self.counts[(prefix, kind, what)] += n

    def __enter__(self) -> "WireCounter":
        ask, gather, publish, subscribe = Transport.ask, Transport.gather, Transport.publish, Transport.subscribe
        self._saved = {"ask": ask, "gather": gather, "publish": publish, "subscribe": subscribe}
        counter = self

        async def counted_ask(t: Transport, key: str, payload: bytes, *, timeout: float) -> Any:
            answer = await ask(t, key, payload, timeout=timeout)
            counter._add(key, "query")
            if answer.outcome in (Outcome.ACKED, Outcome.REFUSED):
                counter._add(key, "reply")
            return answer

        async def counted_gather(t: Transport, key_expr: str, payload: bytes = b"", *,
                                 timeout: float = 2.0) -> Any:
            replies = await gather(t, key_expr, payload, timeout=timeout)
            counter._add(key_expr, "query")
            counter._add(key_expr, "reply", len(replies))
            return replies

        def counted_publish(t: Transport, key: str, payload: bytes, **kw: Any) -> None:
            publish(t, key, payload, **kw)
            counter._add(key, "put")

        def counted_subscribe(t: Transport, key_expr: str, callback: Callable[[str, bytes], None]) -> None:
            def on_sample(key: str, payload: bytes) -> None:
                counter._add(key, "delivery")
                callback(key, payload)

            subscribe(t, key_expr, on_sample)

        for name, fn in (("ask", counted_ask), ("gather", counted_gather), ("publish", counted_publish),
                         ("subscribe", counted_subscribe)):
            setattr(Transport, name, fn)
        return self

    def __exit__(self, *exc: Any) -> None:
        for name, fn in self._saved.items():
            setattr(Transport, name, fn)

    def snapshot(self) -> Counter[tuple[str, str, str]]:
        return Counter(self.counts)

    def since(self, snap: Counter[tuple[str, str, str]], prefix: str) -> dict[str, int]:
        """Messages of ``prefix`` since ``snap``: coordination (queries, replies, puts), the
        log's, and deliveries of puts to subscribers."""
        d = {k: v - snap.get(k, 0) for k, v in self.counts.items() if k[0] == prefix}
        coord = sum(v for (_, kind, what), v in d.items() if kind == "coord" and what != "delivery")
        log = sum(v for (_, kind, what), v in d.items() if kind == "log" and what != "delivery")
        deliveries = sum(v for (_, kind, what), v in d.items() if kind == "coord" and what == "delivery")
        by_what = Counter[str]()
        for (_, kind, what), v in d.items():
            if kind == "coord":
                by_what[what] += v
        return {"coord": coord, "log": log, "deliveries": deliveries, **{f"coord_{k}": v for k, v in by_what.items()}}


# -- figures from records --------------------------------------------------------------------------


def job_spans(records: Sequence[dict[str, Any]], jobs: set[str]) -> dict[str, tuple[float, float, int]]:
    """Per job: (first task_start, last task_end, tasks ended ok)."""
    out: dict[str, list[float]] = {}
    for r in records:
        if r.get("job") not in jobs or r["kind"] not in ("task_start", "task_end"):
            continue
        span = out.setdefault(r["job"], [float("inf"), float("-inf"), 0])
        if r["kind"] == "task_start":
            span[0] = min(span[0], r["ts"])
        else:
            span[1] = max(span[1], r["ts"])
            span[2] += 1 if r.get("ok") else 0
    return {j: (s[0], s[1], int(s[2])) for j, s in out.items()}


def seconds_per_task(records: Sequence[dict[str, Any]], jobs: set[str], tasks: int, time_scale: float) -> float:
    spans = job_spans(records, jobs)
    if not spans or len(spans) < len(jobs):
        return float("nan")
    return statistics.mean((end - start) / tasks for start, end, _ in spans.values()) / time_scale


def steady_rate(records: Sequence[dict[str, Any]], jobs: set[str]) -> float:
    """Task completions per second over the middle 80% of completions."""
    return rate_of([r["ts"] for r in records if r["kind"] == "task_end" and r.get("job") in jobs and r.get("ok")])


def middle_80(stamps: Sequence[float]) -> tuple[float, float, int]:
    """The first and last of the middle 80% of ``stamps`` and how many fall between them."""
    ends = sorted(stamps)
    return ends[len(ends) // 10], ends[(9 * len(ends)) // 10], (9 * len(ends)) // 10 - len(ends) // 10


def rate_of(stamps: Sequence[float]) -> float:
    """Events per second over the middle 80% of ``stamps``."""
    if len(stamps) < 5:
        return 0.0
    lo, hi, n = middle_80(stamps)
    return n / (hi - lo) if hi > lo else 0.0


def makespan(records: Sequence[dict[str, Any]], jobs: set[str]) -> float:
    spans = job_spans(records, jobs)
    if not spans:
        return 0.0
    return max(s[1] for s in spans.values()) - min(s[0] for s in spans.values())


def _median(xs: Sequence[float]) -> float:
    good = [x for x in xs if x == x]
    return statistics.median(good) if good else float("nan")


def _r(x: float, nd: int = 4) -> float | None:
    return round(x, nd) if x == x else None


# -- the comparison ---------------------------------------------------------------------------------

CLOSE_LIMIT_S = 60.0


@contextlib.asynccontextmanager
async def bounded(ctx: Any, name: str, out: TextIO, limit_s: float = CLOSE_LIMIT_S) -> AsyncIterator[Any]:
    """``async with ctx``, but a stop that hangs is reported and left behind, not waited for
    (a bench must end with its figures)."""
    obj = await ctx.__aenter__()
    try:
        yield obj
    finally:
        try:
            await asyncio.wait_for(ctx.__aexit__(None, None, None), limit_s)
        except asyncio.TimeoutError:
            print(f"  warning: {name} did not stop within {limit_s:.0f} s; left behind", file=out, flush=True)


async def bench_central(tasks_per_job: Sequence[int], *, nodes: int = 100, jobs: int = 10,
                        robots: int | None = None, time_scale: float = 0.05, repeats: int = 1,
                        policy: str | None = None, processes: int = 1,
                        out: TextIO = sys.stdout) -> dict[str, Any]:
    """The three systems on one site, batch after batch; one row per tasks-per-job."""
    counts = list(dict.fromkeys(tasks_per_job))
    with tempfile.TemporaryDirectory(prefix="teop-central-") as tmp:
        site = build_site(emulation_site_dict(nodes, max(counts), robots=robots, policy=policy), Path(tmp))
        central_site = dataclasses.replace(site, prefix=site.prefix + "-central")
        batched_site = dataclasses.replace(site, prefix=site.prefix + "-central-batched")
        n_robots = len(site.robot_nodes)
        print(f"bench central: {len(site.nodes)} nodes, {n_robots} robots, {jobs} jobs per batch, "
              f"tasks of {TASK_SECONDS} s x time scale {time_scale}, policy {site.migration.policy}, "
              f"{repeats} repeat(s)", file=out, flush=True)
        rows = []
        with WireCounter([site.prefix, central_site.prefix, batched_site.prefix]) as wire:
            async with AsyncExitStack() as stack:
                t0 = time.monotonic()
                agents = await stack.enter_async_context(bounded(
                    SiteRun(site, events_path=None, time_scale=time_scale, processes=processes), "the agents' site", out))
                central = await stack.enter_async_context(bounded(
                    CentralRun(central_site, time_scale=time_scale), "the central run", out))
                batched = await stack.enter_async_context(bounded(
                    CentralRun(batched_site, time_scale=time_scale, mode="batched"), "the batched central run", out))
                print(f"  the three systems up in {time.monotonic() - t0:.1f} s", file=out, flush=True)
                for n in counts:
                    res: dict[str, list[float]] = {k: [] for k in ("a_spt", "c_spt", "a_msg", "c_msg", "a_log",
                                                                   "a_del", "c_del", "a_hops", "a_mk", "c_mk",
                                                                   "b_spt", "b_msg", "b_mk")}
                    for rep in range(repeats):
                        tag = f"{n}r{rep}"
                        a = await _agents_batch(agents, wire, site.prefix, n, jobs, tag, time_scale)
                        c = await _central_batch(central, wire, central_site.prefix, n, jobs, tag, time_scale)
                        b = await _central_batch(batched, wire, batched_site.prefix, n, jobs, tag, time_scale)
                        for k, v in (("b_spt", b["spt"]), ("b_msg", b["msgs"]), ("b_mk", b["makespan"])):
                            res[k].append(v)
                        for k, v in (("a_spt", a["spt"]), ("c_spt", c["spt"]), ("a_msg", a["msgs"]),
                                     ("c_msg", c["msgs"]), ("a_log", a["log"]), ("a_del", a["deliveries"]),
                                     ("c_del", c["deliveries"]), ("a_hops", a["hops"]), ("a_mk", a["makespan"]),
                                     ("c_mk", c["makespan"])):
                            res[k].append(v)
                        print(f"  tasks/job {n:3d} run {rep + 1}: agents {a['spt']:.3f} s/task "
                              f"{a['msgs']:.1f} msgs/task ({a['hops']:.1f} hops/task), central "
                              f"{c['spt']:.3f} s/task {c['msgs']:.1f} msgs/task, batched central "
                              f"{b['spt']:.3f} s/task {b['msgs']:.1f} msgs/task", file=out, flush=True)
                    rows.append(_row(n, res, time_scale))
                agents_records = list(agents.log.records) if agents.log else []
                central_records = list(central.records)
                batched_records = list(batched.records)
                grants = list(central.server.grant_log) if central.server else []
                b_grants = list(batched.server.grant_log) if batched.server else []
        a_check, c_check = check_records(agents_records), check_records(central_records)
        b_check = check_records(batched_records)
    verdict = _verdict(rows)
    print(f"  check: agents {'ok' if a_check.ok else a_check.violations[:3]}, central "
          f"{'ok' if c_check.ok else c_check.violations[:3]}, batched central "
          f"{'ok' if b_check.ok else b_check.violations[:3]}; {verdict}", file=out, flush=True)
    return {"bench": "central", "nodes": len(site.nodes), "robots": n_robots, "jobs_per_batch": jobs,
            "time_scale": time_scale, "repeats": repeats, "policy": site.migration.policy,
            "processes": processes, "rows": rows,
            "agents_check": "ok" if a_check.ok else a_check.violations[:20],
            "central_check": "ok" if c_check.ok else c_check.violations[:20],
            "central_batched_check": "ok" if b_check.ok else b_check.violations[:20],
            "central_overlaps": grant_overlaps(grants), "central_batched_overlaps": grant_overlaps(b_grants),
            "verdict": verdict, "paper": PAPER_FIG3}


def _row(n: int, res: Mapping[str, list[float]], time_scale: float) -> dict[str, Any]:
    """One tasks-per-job point of the bench: the medians of its repeats, the overheads, the ratios."""
    row: dict[str, Any] = {"tasks_per_job": n,
           "agents_s_per_task": _r(_median(res["a_spt"])),
           "central_s_per_task": _r(_median(res["c_spt"])),
           "agents_msgs_per_task": _r(_median(res["a_msg"]), 2),
           "central_msgs_per_task": _r(_median(res["c_msg"]), 2),
           "agents_log_msgs_per_task": _r(_median(res["a_log"]), 2),
           "agents_deliveries_per_task": _r(_median(res["a_del"]), 2),
           "central_deliveries_per_task": _r(_median(res["c_del"]), 2),
           "agents_hops_per_task": _r(_median(res["a_hops"]), 2),
           "agents_makespan_s": _r(_median(res["a_mk"]), 3),
           "central_makespan_s": _r(_median(res["c_mk"]), 3),
           "agents_s_per_task_runs": [_r(x) for x in res["a_spt"]],
           "central_s_per_task_runs": [_r(x) for x in res["c_spt"]],
           "central_batched_s_per_task": _r(_median(res["b_spt"])),
           "central_batched_msgs_per_task": _r(_median(res["b_msg"]), 2),
           "central_batched_makespan_s": _r(_median(res["b_mk"]), 3),
           "nominal_s_per_task": TASK_SECONDS}
    a_spt, c_spt = row["agents_s_per_task"], row["central_s_per_task"]
    for side, spt in (("agents", a_spt), ("central", c_spt)):  # wall-clock ms a task costs
        row[f"{side}_overhead_ms_per_task"] = (
            round((spt - TASK_SECONDS) * time_scale * 1e3, 2) if spt else None)
    row["agents_over_central"] = _r(a_spt / c_spt) if a_spt and c_spt else None
    b_spt = row["central_batched_s_per_task"]
    row["agents_over_central_batched"] = _r(a_spt / b_spt) if a_spt and b_spt else None
    return row


def _verdict(rows: Sequence[dict[str, Any]]) -> str:
    ratios = [(r["tasks_per_job"], r["agents_over_central"]) for r in rows if r["agents_over_central"]]
    if not ratios:
        return "no comparison (a side did not finish)"
    worst = max(ratios, key=lambda x: x[1])
    within = all(x <= 1.10 for _, x in ratios)
    last = max(ratios)[1]
    batched = [r["agents_over_central_batched"] for r in rows if r.get("agents_over_central_batched")]
    return (f"agents/central time per task {min(x for _, x in ratios):.3f}..{worst[1]:.3f} "
            f"(worst at {worst[0]} tasks/job); within 10% everywhere: {'yes' if within else 'no'}; "
            f"ahead at {max(ratios)[0]} tasks/job: {'yes' if last < 1.0 else 'no'}"
            + (f"; agents/batched central {min(batched):.3f}..{max(batched):.3f}" if batched else ""))


def grant_overlaps(grants: Sequence[tuple[float, str, str, str]]) -> list[str]:
    """Resources the server granted to a robot while another still held them."""
    holder: dict[str, str] = {}
    bad = []
    for ts, kind, res, robot in grants:
        if kind == "grant":
            if res in holder:
                bad.append(f"{res} granted to {robot} at {ts:.3f} while {holder[res]} held it")
            holder[res] = robot
        elif holder.get(res) == robot:
            del holder[res]
    return bad


async def _agents_batch(run: SiteRun, wire: WireCounter, prefix: str, n: int, jobs: int, tag: str,
                        time_scale: float) -> dict[str, float]:
    assert run.log is not None and run.distributor is not None  # SiteRun.__aenter__ sets both
    batch = pipeline_jobs(n, jobs, tag)
    snap, hops0 = wire.snapshot(), run.log.counts["agent_hop"]
    ids = set(run.distributor.submit(batch))
    timeout = 60.0 + 3.0 * (jobs + n) * TASK_SECONDS * time_scale
    if not await run.log.wait_finished(ids, timeout=timeout):
        raise RunError(f"agents: the batch of {n} tasks per job did not finish within {timeout:.0f} s")
    msgs = wire.since(snap, prefix)
    hops = run.log.counts["agent_hop"] - hops0
    await run.log.settle(quiet_s=0.1, max_s=1.0)
    recs = run.log.records
    return _figures(recs, ids, n, jobs, time_scale, msgs) | {"hops": hops / (n * jobs)}


async def _central_batch(run: CentralRun, wire: WireCounter, prefix: str, n: int, jobs: int, tag: str,
                         time_scale: float) -> dict[str, float]:
    batch = pipeline_jobs(n, jobs, tag)
    snap = wire.snapshot()
    ids = await run.submit(batch)
    timeout = 60.0 + 3.0 * (jobs + n) * TASK_SECONDS * time_scale
    if not await run.wait_finished(ids, timeout=timeout):
        raise RunError(f"central: the batch of {n} tasks per job did not finish within {timeout:.0f} s")
    msgs = wire.since(snap, prefix)
    return _figures(run.records, ids, n, jobs, time_scale, msgs)


def _figures(records: Sequence[dict[str, Any]], ids: set[str], n: int, jobs: int, time_scale: float,
             msgs: dict[str, int]) -> dict[str, float]:
    tasks = n * jobs
    return {"spt": seconds_per_task(records, ids, n, time_scale), "msgs": msgs["coord"] / tasks,
            "log": msgs["log"] / tasks, "deliveries": msgs["deliveries"] / tasks,
            "makespan": makespan(records, ids) / time_scale}


# -- the saturation sweep ----------------------------------------------------------------------------


def _children_cpu() -> float:
    """CPU seconds used so far by this process's live child processes (from /proc; 0 elsewhere)."""
    total, me = 0, str(os.getpid())
    tick = os.sysconf("SC_CLK_TCK") if hasattr(os, "sysconf") else 100
    for entry in Path("/proc").iterdir() if Path("/proc").is_dir() else ():
        if not entry.name.isdigit():
            continue
        try:
            fields = (entry / "stat").read_text().rsplit(")", 1)[1].split()
        except (OSError, IndexError):
            continue
        if len(fields) > 12 and fields[1] == me:  # fields after the name: state, ppid, ...
            total += int(fields[11]) + int(fields[12])  # utime, stime
    return total / tick


def _cpu_self() -> float:
    r = resource.getrusage(resource.RUSAGE_SELF)
    return r.ru_utime + r.ru_stime


async def bench_sweep(robot_counts: Sequence[int], task_seconds: Sequence[float], *, nodes: int = 100,
                      processes: int = 2, policy: str | None = None,
                      out: TextIO = sys.stdout) -> list[dict[str, Any]]:
    """Per robot count R and task length d (real seconds): 3R jobs of R tasks on a site of
    ``nodes`` nodes, an offered load of R/d tasks/s. The central server runs in its own
    process (its CPU is measured there) and its robots in ``processes`` others; the agents'
    hosts run in ``processes`` worker processes and this process keeps J_Dist, the event log
    and the router (its CPU is J_Dist's share)."""
    rows = []
    for r in robot_counts:
        for d in task_seconds:
            with tempfile.TemporaryDirectory(prefix="teop-sweep-") as tmp:
                kw: dict[str, Any] = {"robots": r, "task_seconds": d, "resource_nodes": min(nodes - r, nodes // 10)}
                site = build_site(emulation_site_dict(nodes, r, policy=policy, name=f"bench-sweep-{r}", **kw),
                                  Path(tmp))
                central_site = build_site(emulation_site_dict(nodes, r, name=f"bench-sweep-{r}-central", **kw),
                                          Path(tmp))
                batched_site = build_site(emulation_site_dict(nodes, r, name=f"bench-sweep-{r}-batched", **kw),
                                          Path(tmp))
                row = await _sweep_point(site, central_site, batched_site, r, d, processes)
            rows.append(row)
            print(f"  robots {r:3d}, tasks of {d * 1e3:.0f} ms (offered {row['offered_tasks_per_s']:.0f}/s): "
                  f"central {row['central_tasks_per_s']:.0f}/s, its server {row['central_server_cpu_pct']:.0f}% "
                  f"of a core ({row['central_server_cpu_ms_per_task']:.3f} ms CPU a task), its robots' processes "
                  f"{row['central_robot_processes_cpu_pct']:.0f}%; agents {row['agents_tasks_per_s']:.0f}/s, "
                  f"J_Dist's process {row['agents_jdist_process_cpu_pct']:.0f}%, hosts' processes "
                  f"{row['agents_host_processes_cpu_pct']:.0f}%; batched central "
                  f"{row['central_batched_tasks_per_s']:.0f}/s; tasks/s per core: agents "
                  f"{row['agents_tasks_per_s_per_core']}, central {row['central_tasks_per_s_per_core']}, batched "
                  f"{row['central_batched_tasks_per_s_per_core']}", file=out, flush=True)
    return rows


async def _central_point(central_site: Site, jobs: Sequence[Job], timeout: float, processes: int,
                         mode: str) -> dict[str, Any]:
    """One central design at one sweep point: tasks/s, its server's CPU and its robots' processes'."""
    async with bounded(CentralRun(central_site, robot_processes=processes, mode=mode),
                       f"the {mode} central run", sys.stderr) as central:
        s0 = await central.server_stats()
        w0, k0 = time.monotonic(), _children_cpu()
        ids = await central.submit(jobs)
        ok = await central.wait_finished(ids, timeout)
        w1 = time.monotonic()
        k1 = _children_cpu()
        s1 = await central.server_stats(since=len(s0["done_ts"]))
    server_cpu = s1["cpu_s"] - s0["cpu_s"]
    return {"rate": rate_of(s1["done_ts"]), "server_cpu_s": server_cpu, "robots_cpu_s": (k1 - k0) - server_cpu,
            "wall_s": w1 - w0, "requests": s1["requests"] - s0["requests"], "finished": ok}


def _per_core(rate: float, cpu_s: float, wall_s: float) -> float | None:
    """Tasks per second per core busy: the rate over the cores the side's processes kept busy."""
    cores = cpu_s / wall_s if wall_s > 0 else 0.0
    return round(rate / cores, 1) if cores > 0 else None


async def _sweep_point(site: Site, central_site: Site, batched_site: Site, r: int, d: float,
                       processes: int) -> dict[str, Any]:
    timeout = 120.0 + 6.0 * 4 * r * d
    jobs = pipeline_jobs(r, 3 * r, f"{r}d{d:g}")
    tasks = r * 3 * r
    c = await _central_point(central_site, jobs, timeout, processes, "paper")
    b = await _central_point(batched_site, jobs, timeout, processes, "batched")
    async with bounded(SiteRun(site, events_path=None, processes=processes), "the agents' site", sys.stderr) as agents:
        assert agents.log is not None and agents.distributor is not None  # set by __aenter__
        cpu0, w2, h0 = _cpu_self(), time.monotonic(), _children_cpu()
        aids = set(agents.distributor.submit(jobs))
        ok_a = await agents.log.wait_finished(aids, timeout=timeout)
        cpu1, w3, h1 = _cpu_self(), time.monotonic(), _children_cpu()
        await agents.log.settle(quiet_s=0.1, max_s=1.0)
        a_rate = steady_rate(agents.log.records, aids)
    c_rate, b_rate = c["rate"], b["rate"]
    return {"robots": r, "task_s": d, "offered_tasks_per_s": round(r / d, 1),
            "central_tasks_per_s": round(c_rate, 1), "agents_tasks_per_s": round(a_rate, 1),
            "central_batched_tasks_per_s": round(b_rate, 1),
            "central_server_cpu_pct": round(100 * c["server_cpu_s"] / c["wall_s"], 1),
            "central_server_requests": c["requests"],
            "central_server_cpu_ms_per_task": round(1e3 * c["server_cpu_s"] / max(1, tasks), 4),
            "central_server_core_saturates_at_tasks_per_s": round(tasks / c["server_cpu_s"])
            if c["server_cpu_s"] > 0 else None,
            "central_batched_server_cpu_pct": round(100 * b["server_cpu_s"] / b["wall_s"], 1),
            "central_batched_server_core_saturates_at_tasks_per_s": round(tasks / b["server_cpu_s"])
            if b["server_cpu_s"] > 0 else None,
            "agents_jdist_process_cpu_pct": round(100 * (cpu1 - cpu0) / (w3 - w2), 1),
            "agents_host_processes_cpu_pct": round(100 * (h1 - h0) / (w3 - w2), 1),
            "central_robot_processes_cpu_pct": round(100 * c["robots_cpu_s"] / c["wall_s"], 1),
            # every process of a side, J_Dist's (with the router and the log) and the hosts' for the agents
            "agents_tasks_per_s_per_core": _per_core(a_rate, (cpu1 - cpu0) + (h1 - h0), w3 - w2),
            "central_tasks_per_s_per_core": _per_core(c_rate, c["server_cpu_s"] + c["robots_cpu_s"], c["wall_s"]),
            "central_batched_tasks_per_s_per_core": _per_core(b_rate, b["server_cpu_s"] + b["robots_cpu_s"],
                                                              b["wall_s"]),
            "central_finished": c["finished"], "central_batched_finished": b["finished"], "agents_finished": ok_a}


# -- the figure ----------------------------------------------------------------------------------------


def plot_central(data: dict[str, Any], out: str | Path) -> Path:
    """Fig. 3: average time per task against tasks per job, both systems (and messages)."""
    import matplotlib  # here: ~0.5 s to import, only the plots need it

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    out = Path(out)
    rows = sorted(data["rows"], key=lambda r: r["tasks_per_job"])
    if not rows:
        raise ConfigError(str(out), "rows", "no benchmark results to plot")
    n = [r["tasks_per_job"] for r in rows]
    fig, (ax, bx) = plt.subplots(1, 2, figsize=(10, 4.2))
    ax.plot(n, [r["agents_s_per_task"] for r in rows], "-", marker="s", color="#1f77b4",
            label="mobile agents (teop-hw)")
    ax.plot(n, [r["central_s_per_task"] for r in rows], "--", marker="o", color="#d62728",
            label="central server (Sec. 7.1.1)")
    if all(r.get("central_batched_s_per_task") for r in rows):
        ax.plot(n, [r["central_batched_s_per_task"] for r in rows], "-.", marker="D", color="#2ca02c",
                label="central server, batched (go in the reply)")
    ax.axhline(TASK_SECONDS, color="k", linestyle=":", linewidth=0.8, label="task length")
    ax.set_xlabel("tasks per job")
    ax.set_ylabel("average time per task (site s)")
    ax.set_xticks(n)
    ax.grid(linestyle=":", linewidth=0.5)
    ax.legend(fontsize=8)
    ax.set_title(f"Fig. 3: {data['nodes']} nodes, {data['robots']} robots, time scale {data['time_scale']}",
                 fontsize=10)
    bx.plot(n, [r["agents_msgs_per_task"] for r in rows], "-", marker="s", color="#1f77b4", label="agents")
    bx.plot(n, [r["central_msgs_per_task"] for r in rows], "--", marker="o", color="#d62728", label="central")
    if all(r.get("central_batched_msgs_per_task") for r in rows):
        bx.plot(n, [r["central_batched_msgs_per_task"] for r in rows], "-.", marker="D", color="#2ca02c",
                label="central, batched")
    bx.set_xlabel("tasks per job")
    bx.set_ylabel("messages per task (queries, replies, puts)")
    bx.set_xticks(n)
    bx.grid(linestyle=":", linewidth=0.5)
    bx.legend(fontsize=8)
    fig.tight_layout()
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, dpi=130)
    plt.close(fig)
    return out


def plot_sweep(rows: Sequence[dict[str, Any]], out: str | Path) -> Path:
    import matplotlib  # here: ~0.5 s to import, only the plots need it

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    out = Path(out)
    fig, ax = plt.subplots(figsize=(6.5, 4.2))
    pts = sorted(rows, key=lambda r: r["offered_tasks_per_s"])
    x = [r["offered_tasks_per_s"] for r in pts]
    ax.plot(x, x, "k:", linewidth=0.8, label="offered")
    ax.plot(x, [r["central_tasks_per_s"] for r in pts], "--o", color="#d62728", label="central server (Sec. 7.1.1)")
    if all(r.get("central_batched_tasks_per_s") for r in pts):
        ax.plot(x, [r["central_batched_tasks_per_s"] for r in pts], "-.D", color="#2ca02c", label="central, batched")
    ax.plot(x, [r["agents_tasks_per_s"] for r in pts], "-s", color="#1f77b4", label="mobile agents")
    ax.set_xscale("log")
    ax.set_yscale("log")
    ax.set_xlabel("offered load (robots / task length, tasks/s)")
    ax.set_ylabel("tasks completed per second")
    ax.grid(linestyle=":", linewidth=0.5)
    ax.legend(fontsize=8)
    fig.tight_layout()
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, dpi=130)
    plt.close(fig)
    return out


# -- CLI ---------------------------------------------------------------------------------------------------


def _floats(text: str) -> list[float]:
    try:
        values = [float(x) for x in text.split(",") if x.strip()]
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text[:40]!r} is not a list like 0.1,0.03") from None
    if not values or min(values) <= 0 or max(values) > 60 or len(values) > 32:
        raise argparse.ArgumentTypeError(f"{text[:40]!r}: seconds between 0 and 60")
    return values


def add_parser(bsub: Any) -> None:
    """``teop bench central`` (registered by cli.py)."""
    p = bsub.add_parser("central", help="Fig. 3: mobile agents against a central scheduler",
                        description="Runs the mobile-agent system and a central scheduler over Zenoh "
                                    "request/reply on the same generated site and jobs, batch after "
                                    "batch; per tasks-per-job the average time per task and the "
                                    "messages per task of both.")
    p.add_argument("--tasks-per-job", type=cliargs.counts, default=[5, 10, 20, 30, 50], metavar="5,10,20,30,50")
    p.add_argument("--nodes", type=cliargs.count, default=100)
    p.add_argument("--robots", type=cliargs.count, default=None, help="robots (default: 10%% of the nodes)")
    p.add_argument("--jobs", type=cliargs.count, default=10, help="jobs per batch (default 10)")
    p.add_argument("--time-scale", type=cliargs.ranged("time_scale"), default=0.05, metavar="X")
    p.add_argument("--repeats", type=cliargs.count, default=1, help="runs per point; the median is reported")
    p.add_argument("--policy", choices=("conscientious", "guided"), default=None,
                   help="the agents' walk (default: the site default)")
    p.add_argument("--processes", type=cliargs.ranged("processes"), default=1, metavar="N",
                   help="agents' hosts in N worker processes (messages are then counted only here); "
                        "in the sweep, the processes of the agents' hosts and of the central robots (at least 2)")
    p.add_argument("--sweep", action="store_true",
                   help="also grow robots and the task rate to find where the server saturates a core")
    p.add_argument("--sweep-robots", type=cliargs.counts, default=[10, 40], metavar="10,40")
    p.add_argument("--sweep-task-seconds", type=_floats, default=[0.05, 0.01, 0.002], metavar="0.05,0.01,0.002")
    p.add_argument("--json", type=Path, metavar="FILE", help="write the rows (a JSON list)")
    p.add_argument("--plot", type=Path, metavar="FILE.png", help="draw Fig. 3")


async def run_cli(args: Any, out: TextIO = sys.stdout) -> int:
    data = await bench_central(args.tasks_per_job, nodes=args.nodes, jobs=args.jobs, robots=args.robots,
                               time_scale=args.time_scale, repeats=args.repeats, policy=args.policy,
                               processes=args.processes, out=out)
    if args.sweep:
        data["sweep"] = await bench_sweep(args.sweep_robots, args.sweep_task_seconds, nodes=args.nodes,
                                          policy=args.policy, processes=max(2, args.processes), out=out)
    written = []
    if args.json:
        write_json(args.json, data["rows"])
        write_json(args.json.with_suffix(".full.json"), data)
        written += [f"{args.json} (the rows)", f"{args.json.with_suffix('.full.json')} (everything)"]
        if args.sweep:  # each side's tasks/s per core of all its processes, per sweep point
            keys = ("robots", "task_s", "agents_tasks_per_s", "central_tasks_per_s", "central_batched_tasks_per_s",
                    "agents_tasks_per_s_per_core", "central_tasks_per_s_per_core",
                    "central_batched_tasks_per_s_per_core")
            write_json(args.json.with_suffix(".sweep.json"), [{k: r.get(k) for k in keys} for r in data["sweep"]])
            written.append(f"{args.json.with_suffix('.sweep.json')} (the sweep's tasks/s per core)")
    if args.plot:
        plot_central(data, args.plot)
        written.append(f"{args.plot} (time and messages per task)")
        if args.sweep:
            sweep_png = args.plot.with_name(args.plot.stem + "-sweep.png")
            plot_sweep(data["sweep"], sweep_png)
            written.append(f"{sweep_png} (tasks/s against the offered load)")
    for what in written:
        print(f"  wrote {what}", file=out, flush=True)
    ok = (data["agents_check"] == "ok" and data["central_check"] == "ok" and data["central_batched_check"] == "ok"
          and not data["central_overlaps"] and not data["central_batched_overlaps"])
    return 0 if ok else 1
