"""``teop bench soak --jobs N``: is every process's memory flat in the jobs already finished?

A lab's J_Dist runs for months, so nothing of a finished job may stay in memory (its record
is in the event log and, with ``--state``, in SQLite). The soak runs what a lab runs: ``teop
jdist --events FILE`` as the router and ``teop host`` processes for every node of a
generated ring (``teop gen ring``), each a process of its own; it submits N jobs of T tasks
in batches (at most two batches in flight, so the queue does not grow), samples each
process's resident memory (RSS, ``/proc/PID/status``) as jobs finish and prints, per
process, its RSS then and the growth in KB per finished job after the warm-up (a
least-squares slope over the samples), and whether the checker finds the log clean.
"""

from __future__ import annotations

import argparse
import asyncio
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any, Sequence, TextIO

from . import protocol as wire
from .bench import write_json
from .checker import check_file
from .config import load_site
from .errors import ConfigError, RunError
from .events import records_of
from .gen import write_ring
from .keys import open_site_transport
from .model import Site
from .runner import free_port, split_nodes
from .site_api import ControlError, SiteControl

START_TIMEOUT_S = 60.0
STALL_S = 60.0
"""No job finished for this long: the soak stops and says so."""


def rss_kb(pid: int) -> int | None:
    """Resident memory of a live process in KiB (None once it is gone)."""
    try:
        for line in Path(f"/proc/{pid}/status").read_text().splitlines():
            if line.startswith("VmRSS:"):
                return int(line.split()[1])
    except (OSError, ValueError, IndexError):
        return None
    return None


def slope(points: Sequence[tuple[float, float]]) -> float | None:
    """Least-squares slope of y over x (None for fewer than two distinct x)."""
    if len({x for x, _ in points}) < 2:
        return None
    n = len(points)
    mx = sum(x for x, _ in points) / n
    my = sum(y for _, y in points) / n
    sxx = sum((x - mx) ** 2 for x, _ in points)
    return sum((x - mx) * (y - my) for x, y in points) / sxx


def growth(samples: Sequence[dict[str, Any]], names: Sequence[str], warmup: int) -> dict[str, dict[str, Any]]:
    """Per process: RSS at the first sample past the warm-up and at the end, and KB per finished job."""
    after = [s for s in samples if s["finished"] >= warmup] or list(samples)
    out: dict[str, dict[str, Any]] = {}
    for name in names:
        pts = [(float(s["finished"]), float(s["rss_kb"][name])) for s in after if s["rss_kb"].get(name) is not None]
        k = slope(pts)
        out[name] = {"rss_mb_from": round(pts[0][1] / 1024, 1) if pts else None,
                     "rss_mb_to": round(pts[-1][1] / 1024, 1) if pts else None,
                     "kb_per_job": round(k, 3) if k is not None else None}
    return out


async def _listening(endpoint: str, proc: subprocess.Popen) -> None:
    host, port = endpoint.split("/", 1)[1].rsplit(":", 1)
    deadline = time.monotonic() + START_TIMEOUT_S
    while True:
        try:
            _r, w = await asyncio.open_connection(host, int(port))
            w.close()
            return
        except OSError:
            if proc.poll() is not None:
                raise RunError(f"soak: teop jdist exited with {proc.returncode} before it listened") from None
            if time.monotonic() > deadline:
                raise RunError(f"soak: teop jdist did not listen on {endpoint} in {START_TIMEOUT_S:g} s") from None
            await asyncio.sleep(0.2)


class _Counter:
    """Counts the job ends the site's log re-publishes (keeps no record)."""

    def __init__(self) -> None:
        self.done = 0
        self.failed = 0
        self.reasons: list[str] = []

    def __call__(self, _key: str, payload: bytes) -> None:
        for rec in records_of(payload):
            if rec.get("kind") == "job_done":
                self.done += 1
            elif rec.get("kind") == "job_failed":
                self.failed += 1
                if len(self.reasons) < 5:
                    self.reasons.append(f"{rec.get('job')}: {rec.get('reason')}")

    @property
    def finished(self) -> int:
        return self.done + self.failed


def _start_daemons(site: Site, site_path: Path, endpoint: str, events: Path, errors: Any, *,
                   host_processes: int, state: Path | None) -> dict[str, subprocess.Popen]:
    """``teop jdist`` listening on ``endpoint`` and the ``teop host`` processes of the ring."""
    py = [sys.executable, "-m", "teop_hw"]
    procs: dict[str, subprocess.Popen] = {
        "jdist": subprocess.Popen(py + ["jdist", str(site_path), "--listen", endpoint, "--events", str(events)]
                                  + (["--state", str(state)] if state is not None else []),
                                  stdin=subprocess.DEVNULL, stdout=errors, stderr=errors)}
    for i, part in enumerate(split_nodes(site, host_processes)):
        cmd = py + ["host", str(site_path), "--connect", endpoint]
        for nid in part:
            cmd += ["--node", nid]
        procs[f"hosts{i + 1}" if host_processes > 1 else "hosts"] = subprocess.Popen(
            cmd, stdin=subprocess.DEVNULL, stdout=errors, stderr=errors)
    return procs


async def _robots_joined(control: SiteControl, site: Site, procs: dict[str, subprocess.Popen]) -> None:
    """Until J_Dist's status lists every robot of the site (RunError if a daemon dies first)."""
    robots = {n.id for n in site.robot_nodes}
    deadline = time.monotonic() + START_TIMEOUT_S
    while True:
        for name, p in procs.items():
            if p.poll() is not None:
                raise RunError(f"soak: {name} exited with {p.returncode} before the jobs started")
        try:
            status = await control.status(timeout_s=5.0)
            if robots <= set(status.get("robots") or ()):
                return
        except ControlError as exc:
            if exc.refused:
                raise
        if time.monotonic() > deadline:
            raise RunError(f"soak: the robots did not all join in {START_TIMEOUT_S:g} s")
        await asyncio.sleep(0.3)


async def _stop_daemons(procs: dict[str, subprocess.Popen]) -> None:
    """SIGINT to each, as an operator's Ctrl-C; killed if one is not gone in 30 s."""
    for p in procs.values():
        if p.poll() is None:
            p.send_signal(signal.SIGINT)
    for p in procs.values():
        try:
            await asyncio.to_thread(p.wait, 30.0)
        except subprocess.TimeoutExpired:
            p.kill()
            p.wait()


async def soak(*, jobs: int, nodes: int = 100, tasks: int = 10, task_s: float = 0.001, host_processes: int = 1,
               batch: int = 200, samples: int = 40, warmup: int = 1000, directory: Path,
               check: bool = True, state: bool = False, out: TextIO | None = None) -> dict[str, Any]:
    out = out or sys.stdout  # looked up now (a test's captured stdout)
    site_path = write_ring(directory / f"ring-{nodes}.toml", nodes, jobs=1, tasks=tasks, duration_s=task_s)
    site = load_site(site_path)
    events = directory / "events.jsonl"
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    errors = (directory / "daemons.err").open("ab")  # what the daemons say, if one fails
    procs = _start_daemons(site, site_path, endpoint, events, errors, host_processes=host_processes,
                           state=directory / "state.sqlite" if state else None)
    names = list(procs)
    count = _Counter()
    sampled: list[dict[str, Any]] = []
    every = max(1, jobs // max(1, samples))
    t0 = time.monotonic()
    transport = None
    try:
        await _listening(endpoint, procs["jdist"])  # the router listens before the client connects
        transport = await open_site_transport(site, "operator", connect=[endpoint])
        transport.subscribe(transport.key(wire.LOG_ALL), count)
        control = SiteControl.client(site, transport, endpoints=[endpoint])
        await _robots_joined(control, site, procs)
        sequence = [f"T{t}" for t in range(1, tasks + 1)]
        submitted = 0
        next_sample = 0
        last, moved = 0, time.monotonic()
        while count.finished < jobs:
            while submitted < jobs and submitted - count.finished < 2 * batch:
                n = min(batch, jobs - submitted)
                table = {"id": f"soak{submitted // batch:05d}", "count": n, "sequences": [sequence]}
                await control.submit([table], source="soak", timeout_s=10.0)
                submitted += n
            if count.finished >= next_sample:
                sampled.append({"finished": count.finished, "t_s": round(time.monotonic() - t0, 2),
                                "rss_kb": {name: rss_kb(p.pid) for name, p in procs.items()}})
                next_sample = count.finished + every
                line = "  ".join(f"{n} {v / 1024:.1f} MB" for n, v in sampled[-1]["rss_kb"].items() if v)
                print(f"soak: {count.finished}/{jobs} jobs ended  {line}", file=out, flush=True)
            if count.finished != last:
                last, moved = count.finished, time.monotonic()
            elif time.monotonic() - moved > STALL_S:
                raise RunError(f"soak: no job ended for {STALL_S:g} s at {count.finished}/{jobs}")
            for name, p in procs.items():
                if p.poll() is not None:
                    raise RunError(f"soak: {name} exited with {p.returncode} at {count.finished}/{jobs} jobs")
            await asyncio.sleep(0.05)
        sampled.append({"finished": count.finished, "t_s": round(time.monotonic() - t0, 2),
                        "rss_kb": {name: rss_kb(p.pid) for name, p in procs.items()}})
        wall = time.monotonic() - t0
    finally:
        if transport is not None:
            await transport.close()
        await _stop_daemons(procs)
        errors.close()
    result: dict[str, Any] = {
        "bench": "soak", "jobs": jobs, "nodes": nodes, "tasks": tasks, "task_s": task_s,
        "host_processes": host_processes, "state": state, "warmup_jobs": warmup, "jobs_done": count.done,
        "jobs_failed": count.failed, "failures": count.reasons, "wall_s": round(wall, 1),
        "jobs_per_s": round(count.finished / wall, 1) if wall > 0 else None,
        "events": str(events), "growth": growth(sampled, names, warmup), "samples": sampled}
    if check:
        report = await asyncio.to_thread(check_file, events)
        result["check"] = "ok" if report.ok else report.violations[:5]
    return result


def format_result(res: dict[str, Any]) -> str:
    lines = [f"soak: {res['jobs']} jobs of {res['tasks']} tasks of {res['task_s'] * 1e3:g} ms on a ring of "
             f"{res['nodes']} nodes: {res['jobs_done']} done, {res['jobs_failed']} failed in {res['wall_s']} s "
             f"({res['jobs_per_s']} jobs/s)" + (", J_Dist with --state" if res.get("state") else ""),
             f"memory growth per finished job after the first {res['warmup_jobs']} (least squares over the samples):",
             f"  {'process':<10} {'RSS from':>10} {'RSS to':>10} {'KB/job':>8}"]
    for name, g in res["growth"].items():
        lines.append(f"  {name:<10} {g['rss_mb_from']!s:>7} MB {g['rss_mb_to']!s:>7} MB {g['kb_per_job']!s:>8}")
    if "check" in res:
        lines.append(f"check of {res['events']}: {res['check'] if res['check'] != 'ok' else 'clean'}")
    return "\n".join(lines)


def add_parser(bsub: Any) -> None:
    """``teop bench soak`` (registered by cli.py)."""
    p = bsub.add_parser("soak", help="memory of J_Dist and the hosts as jobs finish (flat in history?)",
                        description="Runs teop jdist --events and teop host processes for a generated ring, "
                                    "submits N jobs in batches, samples every process's RSS as jobs finish "
                                    "and prints the growth in KB per finished job after the warm-up.")
    p.add_argument("--jobs", type=int, default=5000, metavar="N", help="jobs to run (default 5000)")
    p.add_argument("--nodes", type=int, default=100, help="ring size, a multiple of 10 (default 100)")
    p.add_argument("--tasks", type=int, default=10, help="tasks per job (default 10)")
    p.add_argument("--task-seconds", type=float, default=0.001, metavar="S", help="per task (default 0.001)")
    p.add_argument("--host-processes", type=int, default=1, metavar="P",
                   help="teop host processes the nodes are split over (default 1)")
    p.add_argument("--batch", type=int, default=200, help="jobs per submission (default 200)")
    p.add_argument("--warmup", type=int, default=1000, metavar="J",
                   help="finished jobs before the growth is measured (default 1000)")
    p.add_argument("--samples", type=int, default=40, help="memory samples over the run (default 40)")
    p.add_argument("--dir", type=Path, metavar="DIR", help="keep the site and the event log here")
    p.add_argument("--no-check", action="store_true", help="skip the checker on the log (long soaks)")
    p.add_argument("--state", action="store_true", help="run J_Dist with --state (its SQLite file in the directory)")
    p.add_argument("--json", type=Path, metavar="FILE", help="write the result (with every sample) as JSON")


async def run_cli(args: argparse.Namespace, out: TextIO | None = None) -> int:
    out = out or sys.stdout
    for flag, value, lo in (("--jobs", args.jobs, 1), ("--tasks", args.tasks, 1), ("--batch", args.batch, 1),
                            ("--host-processes", args.host_processes, 1), ("--samples", args.samples, 2),
                            ("--warmup", args.warmup, 0)):
        if value < lo:
            raise ConfigError("<command line>", flag, f"at least {lo}, got {value}")
    if not 0 < args.task_seconds <= 60:
        raise ConfigError("<command line>", "--task-seconds", f"between 0 and 60 s, got {args.task_seconds:g}")
    if args.warmup >= args.jobs:
        raise ConfigError("<command line>", "--warmup", f"fewer than --jobs ({args.jobs}), got {args.warmup}")
    with tempfile.TemporaryDirectory(prefix="teop-soak-") as tmp:
        directory = args.dir or Path(tmp)
        res = await soak(jobs=args.jobs, nodes=args.nodes, tasks=args.tasks, task_s=args.task_seconds,
                         host_processes=args.host_processes, batch=args.batch, samples=args.samples,
                         warmup=args.warmup, directory=directory, check=not args.no_check,
                         state=args.state, out=out)
        if args.dir is None:
            res["events"] = "(removed with the temporary directory; keep it with --dir)"
    print(format_result(res), file=out)
    if args.json:
        write_json(args.json, res)
        print(f"wrote {args.json}", file=out)
    return 0 if res["jobs_failed"] == 0 and res.get("check", "ok") == "ok" else 1
