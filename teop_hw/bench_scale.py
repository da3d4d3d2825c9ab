"""``teop bench scale``: the same site at growing sizes, each walk, side by side (issue 12).

For every size and policy a ring with chords is generated (:mod:`teop_hw.gen`: 10% robots,
10% resource nodes, the rest relays, 10 jobs of 10 tasks) and run in a fresh process (so
each row's peak memory is its own) with the hosts spread over ``--processes`` workers. A
row reports the result and the checker's verdict, the start-up time (from launching the
run's process until every host is up and the robots registered), the idle CPU floor (the
site up, no job yet), the peak resident memory (sum over the processes and the largest),
hops per task, the hand-over (a task's enabling end to its start) p50/p90, CPU and wall time.
The machine's load average is recorded with every row: figures measured while other work
runs are not a quiet machine's.
"""

from __future__ import annotations

import argparse
import asyncio
import json
import os
import resource
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any, Sequence

from .bench import handover_overheads
from .checker import check_records
from .config import load_site
from .errors import ConfigError, RunError, TeopError
from .gen import write_ring
from .runner import SiteRun, _peak_rss_mb, nominal_work_s, split_nodes

POLICIES = ("guided", "conscientious")
ROW_TIMEOUT_S = 1800.0


def _cpu_self_s() -> float:
    me = resource.getrusage(resource.RUSAGE_SELF)
    return me.ru_utime + me.ru_stime


def _cpu_children_s() -> float:
    kids = resource.getrusage(resource.RUSAGE_CHILDREN)
    return kids.ru_utime + kids.ru_stime


def _proc_cpu_s(pid: int) -> float:
    """CPU seconds of a live process from /proc (0 when it is gone)."""
    try:
        fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
        return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")
    except (OSError, ValueError, IndexError):
        return 0.0


def _threads(pid: int | str = "self") -> int:
    try:
        return len(os.listdir(f"/proc/{pid}/task"))
    except OSError:
        return 0


def percentile(values: Sequence[float], q: float) -> float | None:
    if not values:
        return None
    s = sorted(values)
    return s[min(len(s) - 1, int(round(q * (len(s) - 1))))]


async def run_row(site_path: Path, *, processes: int, time_scale: float, idle_s: float,
                  launched: float, events: Path | None, timeout_s: float | None) -> dict[str, Any]:
    """One site, started, left idle, then its jobs run to the end (in this process)."""
    site = load_site(site_path)
    row: dict[str, Any] = {"nodes": len(site.nodes), "robots": len(site.robot_nodes),
                           "policy": site.migration.policy, "processes": processes,
                           "time_scale": time_scale, "load_before": [round(x, 2) for x in os.getloadavg()]}
    cpu0 = _cpu_self_s()
    async with SiteRun(site, events_path=events, time_scale=time_scale, processes=processes) as run:
        assert run.log is not None and run.distributor is not None
        row["startup_s"] = round(time.time() - launched, 3)
        pids = run.worker_pids
        row["threads"] = [_threads()] + [_threads(p) for p in pids]

        def cpu_now() -> list[float]:
            return [_cpu_self_s()] + [_proc_cpu_s(p) for p in pids]

        if idle_s > 0:
            await asyncio.sleep(min(1.0, idle_s))  # start-up chatter settles first
            c0, t0 = cpu_now(), time.monotonic()
            await asyncio.sleep(idle_s)
            spent = [b - a for a, b in zip(c0, cpu_now())]
            took = time.monotonic() - t0
            row["idle_cpu_pct"] = round(100 * sum(spent) / took, 2)
            row["idle_cpu_pct_by_process"] = [round(100 * x / took, 2) for x in spent]
        ids = set(run.distributor.submit(site.jobs))
        limit = timeout_s or 60.0 + 3.0 * nominal_work_s(site, site.jobs) * time_scale
        t_jobs = time.monotonic()
        if not await run.log.wait_finished(ids, timeout=limit):
            for jid in run.distributor.book.unfinished():
                run.distributor.fail_job(jid, f"bench row timed out after {limit:.0f} s")
            await run.log.wait_finished(ids, timeout=5.0)
        row["jobs_s"] = round(time.monotonic() - t_jobs, 3)
        await run.log.settle()
        records = list(run.log.records)
        finished = dict(run.log.finished)
    report = check_records(records)
    main_mb = _peak_rss_mb()
    workers_mb = list(run.worker_peak_mb)
    done = [j for j, r in finished.items() if r["kind"] == "job_done"]
    failed = {j: r.get("reason", "") for j, r in finished.items() if r["kind"] == "job_failed"}
    tasks = sum(1 for r in records if r["kind"] == "task_end")
    moves = [r for r in records if r["kind"] == "agent_hop"]
    hops = len(moves)
    part = {n: i for i, nodes in enumerate(split_nodes(site, processes)) for n in nodes}
    between = [r for r in moves if r.get("src") in part and r.get("dst") in part]
    local = sum(1 for r in between if part[r["src"]] == part[r["dst"]])
    over = handover_overheads(records)
    row.update({
        "result": "ok" if report.ok and not failed and len(done) == len(ids) else
                  f"{len(failed)} jobs failed" if failed else "check failed" if not report.ok else "unfinished",
        "check": "ok" if report.ok else [str(v) for v in report.violations[:5]],
        "jobs": len(ids), "jobs_done": len(done), "tasks": tasks, "hops": hops,
        "hops_per_task": round(hops / tasks, 2) if tasks else None,
        "hops_in_process_pct": round(100 * local / len(between), 1) if between else None,
        "handover_ms": {"p50": _ms(percentile(over, 0.5)), "p90": _ms(percentile(over, 0.9)),
                        "max": _ms(max(over) if over else None), "n": len(over)},
        "rss_mb": {"sum": round(main_mb + sum(workers_mb), 1), "max": round(max([main_mb, *workers_mb]), 1),
                   "main": round(main_mb, 1), "workers": [round(w, 1) for w in workers_mb]},
        "cpu_s": round(_cpu_self_s() - cpu0 + _cpu_children_s(), 2),
        "failures": dict(list(failed.items())[:3]),
        "load_after": [round(x, 2) for x in os.getloadavg()],
    })
    return row


def _ms(seconds: float | None) -> float | None:
    return None if seconds is None else round(seconds * 1e3, 2)


def _row_main(argv: Sequence[str]) -> int:
    """The child process of one row: ``python -m teop_hw.bench_scale SITE --out FILE ...``."""
    p = argparse.ArgumentParser(prog="teop_hw.bench_scale")
    p.add_argument("site", type=Path)
    p.add_argument("--out", type=Path, required=True)
    p.add_argument("--processes", type=int, default=1)
    p.add_argument("--time-scale", type=float, default=0.05)
    p.add_argument("--idle", type=float, default=0.0)
    p.add_argument("--launched", type=float, required=True)
    p.add_argument("--events", type=Path)
    p.add_argument("--timeout", type=float)
    a = p.parse_args(argv)
    try:
        row = asyncio.run(run_row(a.site, processes=a.processes, time_scale=a.time_scale, idle_s=a.idle,
                                  launched=a.launched, events=a.events, timeout_s=a.timeout))
    except TeopError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 1
    a.out.write_text(json.dumps(row))
    return 0


def _spawn_row(site: Path, out: Path, *, processes: int, time_scale: float, idle_s: float,
               events: Path | None, timeout_s: float | None) -> dict[str, Any]:
    cmd = [sys.executable, "-m", "teop_hw.bench_scale", str(site), "--out", str(out),
           "--processes", str(processes), "--time-scale", repr(time_scale), "--idle", repr(idle_s),
           "--launched", repr(time.time())]
    if events is not None:
        cmd += ["--events", str(events)]
    if timeout_s is not None:
        cmd += ["--timeout", repr(timeout_s)]
    wall0 = time.monotonic()
    try:
        proc = subprocess.run(cmd, stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE,
                              text=True, timeout=(timeout_s or ROW_TIMEOUT_S) + 120)
    except subprocess.TimeoutExpired:
        return {"result": "timed out (no row)"}
    if proc.returncode != 0 or not out.is_file():
        lines = [ln for ln in proc.stderr.splitlines() if ln.strip()]
        why = next((ln for ln in reversed(lines) if ln.startswith("error:")), lines[-1] if lines else "")
        return {"result": f"failed (exit {proc.returncode}): {why.removeprefix('error: ')[:300]}"}
    row = json.loads(out.read_text())
    row["wall_s"] = round(time.monotonic() - wall0, 2)
    return row


def bench_scale(sizes: Sequence[int], policies: Sequence[str], *, processes: int, time_scale: float,
                seed: int = 0, jobs: int = 10, tasks: int = 10, idle_s: float = 3.0,
                timeout_s: float | None = None, keep: Path | None = None, out=sys.stdout) -> dict[str, Any]:
    """Every size x policy as its own run; the rows and the command that re-measures them."""
    for pol in policies:
        if pol not in POLICIES:
            raise ConfigError("<command line>", "--policy", f"unknown policy {pol!r} ({', '.join(POLICIES)})")
    rows: list[dict[str, Any]] = []
    with tempfile.TemporaryDirectory(prefix="teop-bench-scale-") as tmp:
        work = keep or Path(tmp)
        work.mkdir(parents=True, exist_ok=True)
        for n in sizes:
            for pol in policies:
                site = write_ring(work / f"ring-{n}-{pol}.toml", n, seed=seed, jobs=jobs, tasks=tasks, policy=pol)
                events = work / f"ring-{n}-{pol}.jsonl" if keep else None
                row = {"nodes": n, "policy": pol, "processes": processes}
                row.update(_spawn_row(site, work / f"row-{n}-{pol}.json", processes=processes,
                                      time_scale=time_scale, idle_s=idle_s, events=events, timeout_s=timeout_s))
                rows.append(row)
                print(format_row(row), file=out, flush=True)
    return {"bench": "scale", "sizes": list(sizes), "policies": list(policies), "processes": processes,
            "time_scale": time_scale, "seed": seed, "jobs": jobs, "tasks_per_job": tasks, "idle_s": idle_s,
            "cpus": os.cpu_count(), "rows": rows,
            "note": "measured with the load averages shown per row; rerun on a quiet machine to compare"}


def format_row(row: dict[str, Any]) -> str:
    if "rss_mb" not in row:
        return f"nodes={row['nodes']} {row['policy']} procs={row['processes']}: {row['result']}"
    h = row["handover_ms"]
    return (f"nodes={row['nodes']} {row['policy']} procs={row['processes']}: {row['result']}, "
            f"start-up {row['startup_s']} s, idle {row.get('idle_cpu_pct', '-')}% of a core, "
            f"rss sum {row['rss_mb']['sum']} MB max {row['rss_mb']['max']} MB, hops/task {row['hops_per_task']}, "
            f"hand-over p50 {h['p50']} ms p90 {h['p90']} ms, cpu {row['cpu_s']} s, jobs {row['jobs_s']} s "
            f"(load {row['load_before'][0]})")


def markdown(data: dict[str, Any]) -> str:
    lines = ["| nodes | policy | procs | result | start-up | idle CPU | peak RSS (sum / max) | hops/task "
             "| hops in process | hand-over p50 / p90 | CPU | load |",
             "| --- | --- | --- | --- | --- | --- | --- | --- | --- | --- | --- | --- |"]
    for r in data["rows"]:
        if "rss_mb" not in r:
            lines.append(f"| {r['nodes']} | {r['policy']} | {r['processes']} | {r['result']} | | | | | | | | |")
            continue
        h = r["handover_ms"]
        lines.append(f"| {r['nodes']} | {r['policy']} | {r['processes']} | {r['result']} | {r['startup_s']} s "
                     f"| {r.get('idle_cpu_pct', '-')}% | {r['rss_mb']['sum']} / {r['rss_mb']['max']} MB "
                     f"| {r['hops_per_task']} | {r.get('hops_in_process_pct', '-')}% | {h['p50']} / {h['p90']} ms "
                     f"| {r['cpu_s']} s | {r['load_before'][0]} |")
    return "\n".join(lines)


def _sizes(text: str) -> list[int]:
    try:
        sizes = [int(x) for x in text.split(",") if x.strip()]
    except ValueError:
        raise argparse.ArgumentTypeError(f"comma-separated node counts, got {text!r}") from None
    if not sizes or any(n < 10 or n % 10 for n in sizes):
        raise argparse.ArgumentTypeError(f"node counts are multiples of 10, got {text!r}")
    return sizes


def _policies(text: str) -> list[str]:
    pols = [x.strip() for x in text.split(",") if x.strip()]
    bad = [p for p in pols if p not in POLICIES]
    if not pols or bad:
        raise argparse.ArgumentTypeError(f"policies among {', '.join(POLICIES)}, got {text!r}")
    return pols


def add_parser(bsub: Any) -> None:
    """``teop bench scale`` (registered by :mod:`teop_hw.cli`)."""
    b = bsub.add_parser("scale", help="generated rings of growing size, both walks (issue 12's table)",
                        description="Generate a ring with chords per size (10% robots, 10% resource nodes, "
                                    "10 jobs of 10 tasks), run each in its own process, report start-up, "
                                    "idle CPU, memory, hops/task and hand-over latency.")
    b.add_argument("--nodes", type=_sizes, default=[10, 100, 300, 1000], metavar="N,N,...")
    b.add_argument("--policy", type=_policies, default=list(POLICIES), metavar="P,P")
    b.add_argument("--processes", type=int, default=4, metavar="K")
    b.add_argument("--time-scale", type=float, default=0.05, metavar="X")
    b.add_argument("--seed", type=int, default=0)
    b.add_argument("--jobs", type=int, default=10)
    b.add_argument("--tasks", type=int, default=10, help="tasks per job")
    b.add_argument("--idle", type=float, default=3.0, metavar="S", help="seconds of idle CPU measured per row")
    b.add_argument("--timeout", type=float, metavar="S", help="per row (default: 60 + 3x the nominal work)")
    b.add_argument("--keep", type=Path, metavar="DIR", help="keep the generated sites and event logs here")
    b.add_argument("--json", type=Path, metavar="FILE")
    b.add_argument("--markdown", type=Path, metavar="FILE", help="also write the table as Markdown")


async def main(args: argparse.Namespace) -> int:
    if args.processes < 1:
        raise ConfigError("<command line>", "--processes", f"at least 1, got {args.processes}")
    data = await asyncio.to_thread(
        bench_scale, args.nodes, args.policy, processes=args.processes, time_scale=args.time_scale,
        seed=args.seed, jobs=args.jobs, tasks=args.tasks, idle_s=args.idle, timeout_s=args.timeout, keep=args.keep)
    table = markdown(data)
    try:  # the files first: a closed stdout must not lose them
        if args.json:
            args.json.write_text(json.dumps(data, indent=1) + "\n")
        if args.markdown:
            args.markdown.write_text(table + "\n")
    except OSError as exc:
        raise RunError(f"cannot write the results: {exc}") from exc
    print(table, flush=True)
    return 0 if all(r.get("result") == "ok" for r in data["rows"]) else 1


if __name__ == "__main__":
    raise SystemExit(_row_main(sys.argv[1:]))
