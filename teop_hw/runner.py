"""Run a whole site on this machine: a Zenoh router, the event log, J_Dist and every host.

One Zenoh session per process: the router (listening on loopback only, multicast scouting
off) carries the event log, J_Dist and, with ``processes == 1``, every host, each on its own
:class:`Transport` handle; a hop between two hosts of one process stays in it. With
``processes > 1`` the hosts are spread over worker processes (each worker is ``teop host`` on
a share of the nodes, one client session for all of them), as the paper spread 100 nodes
over 10 PCs.
"""

from __future__ import annotations

import asyncio
import contextlib
import os
import resource
import signal
import socket
import subprocess
import sys
import time
from collections import deque
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Mapping, Sequence

import zenoh

from drivers import needs_world
from sim_backend.layout import LAYOUTS
from sim_backend.render import render_png
from sim_backend.world import World

from . import event_catalogue as ev
from . import protocol as wire
from .checker import Report, check_records
from .distributor import JobDistributor
from .errors import ConfigError, NothingListens, RunError, TeopError
from .events import EventLog, EventSink
from .fleet import ClearCommand, clearer, hold_text
from .host import Host
from .keys import embedded_security, open_site_transport, site_guard
from .memory_transport import MemoryNetwork
from .model import Job, NodeKind, Site
from .robotfactory import make_driver
from .sequence import Edit
from .telemetry import publish_telemetry
from .transport import Transport, open_session, sessions_for

START_AT_ONCE = 64  # hosts starting concurrently (each waits ~1 s to claim its node)
DESCRIBE_AT_MOST = 12  # `teop host` prints a line per robot's device up to this many robots
ROUTER_RETRY_S = (0.5, 5.0)  # `teop host` waiting for its router: first and longest pause between tries


def free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def default_events_path(site: Site) -> Path:
    stamp = time.strftime("%Y%m%d-%H%M%S")
    return Path("teop-runs") / f"{site.name}-{stamp}-{os.getpid()}.jsonl"


def nominal_work_s(site: Site, jobs: Sequence[Job]) -> float:
    return sum(site.tasks[t].duration_s for job in jobs for t in job.tasks)


@dataclass
class RunResult:
    site: str
    events_path: Path | None
    jobs: list[str]
    done: list[str]
    failed: dict[str, str]
    wall_s: float
    cpu_s: float
    peak_rss_mb: float
    worker_peak_mb: list[float]
    records: list[dict[str, Any]] = field(repr=False, default_factory=list)
    report: Report | None = None
    world: dict[str, Any] | None = None
    script_errors: list[str] = field(default_factory=list)
    loop_hz: dict[str, float] = field(default_factory=dict)
    """Each in-process robot's median control-loop rate (robots whose driver measures it)."""

    @property
    def makespan_s(self) -> float:
        starts = [r["ts"] for r in self.records if r["kind"] == ev.TASK_START]
        ends = [r["ts"] for r in self.records if r["kind"] == ev.TASK_END]
        return (max(ends) - min(starts)) if starts and ends else 0.0


def build_world(site: Site):
    """The site's simulated world, or None when it has none."""
    if site.world is None:
        return None
    w = site.world
    return World(LAYOUTS[w.layout](), seed=w.seed, noise=w.noise, physics_hz=w.physics_hz,
                 items=w.items, charger=w.charger)


async def start_hosts(site: Site, node_ids: Sequence[str], connect: Sequence[str], *,
                      time_scale: float, world=None, transport: Transport | None = None,
                      at_once: int = START_AT_ONCE, security: Any = None) -> list[tuple[Host, Transport]]:
    """Start these nodes' hosts (robots connect their drivers), each on its own handle of one
    session: ``transport``'s, or one opened on ``connect`` for them (it closes with the last)."""
    if transport is None:  # teop host: signed and over TLS when the site file's [security] says so
        security = security or site_guard(site)
        base = await open_site_transport(site, node_ids[0] if node_ids else "", connect=connect, security=security)
    else:
        base = transport
    started: list[tuple[Host, Transport]] = []
    gate = asyncio.Semaphore(max(1, at_once))

    async def start(nid: str) -> None:
        node = site.nodes[nid]
        driver = None
        if node.kind is NodeKind.ROBOT and node.robot is not None:
            driver = make_driver(node.robot.driver, nid, node.robot.options, world=world)
        handle = base.share() if security is None else security.share(base, nid)  # a guard per node
        host = Host(site, node, handle, driver=driver, time_scale=time_scale)
        started.append((host, handle))
        async with gate:
            await host.start()

    try:
        results = await asyncio.gather(*(start(n) for n in node_ids), return_exceptions=True)
        for res in results:
            if isinstance(res, BaseException):
                raise res
    except BaseException:
        await stop_hosts(started)
        raise
    finally:
        if transport is None:
            await base.close()  # the hosts' handles keep the session open
    order = {n: i for i, n in enumerate(node_ids)}
    return sorted(started, key=lambda item: order[item[0].node_id])


async def stop_hosts(hosts: Sequence[tuple[Host, Transport]]) -> None:
    await asyncio.gather(*(h.stop() for h, _ in hosts), return_exceptions=True)
    await asyncio.gather(*(t.close() for _, t in hosts), return_exceptions=True)


async def serve_hosts(site: Site, node_ids: Sequence[str], connect: Sequence[str], *,
                      time_scale: float) -> None:
    """``teop host``: run these nodes' hosts until a signal.

    The first SIGINT/SIGTERM drains: robots finish the job they are booked for and every
    agent here moves on before the host leaves; a second one stops at once."""
    loop = asyncio.get_running_loop()
    stop = asyncio.Event()
    signals = 0

    def on_signal() -> None:
        nonlocal signals
        signals += 1
        stop.set()
        if signals > 1:
            for h, _ in hosts:
                h.abort()
            drain.cancel()

    hosts: list[tuple[Host, Transport]] = []
    drain: asyncio.Future = loop.create_future()
    for sig in (signal.SIGINT, signal.SIGTERM):
        with contextlib.suppress(NotImplementedError, RuntimeError):
            loop.add_signal_handler(sig, on_signal)
    delay = ROUTER_RETRY_S[0]
    while True:  # a host started before its router (`teop jdist --listen`) waits for it
        try:
            hosts = await start_hosts(site, node_ids, connect, time_scale=time_scale)
            break
        except NothingListens:
            _say(f"teop host: no router answers on {', '.join(connect)} yet (is `teop jdist` running?); "
                 f"trying again in {delay:g} s")
        with contextlib.suppress(asyncio.TimeoutError):
            await asyncio.wait_for(stop.wait(), delay)
            return
        delay = min(ROUTER_RETRY_S[1], delay * 2)
    robots = [h.node_id for h, _ in hosts if h.is_robot]
    names = [h.node_id for h, _ in hosts]
    shown = ", ".join(names) if len(names) <= 12 else f"{len(names)} nodes ({', '.join(names[:10])}, ...)"
    print(f"teop host: hosting {shown} of site {site.prefix} "
          f"({len(robots)} robots) via {', '.join(connect)}; Ctrl-C drains, twice stops",
          file=sys.stderr, flush=True)
    for h, _ in hosts:
        if h.is_robot:
            if len(robots) <= DESCRIBE_AT_MOST:
                _say(f"teop host: {await h.describe()}")
            h.say = lambda text: _say(f"teop host: {text}")
    if len(robots) > DESCRIBE_AT_MOST:
        _say(f"teop host: {len(robots)} robots connected (`teop fleet status` shows each one's link and battery)")
    leases = asyncio.ensure_future(_report_leases(site, [h for h, _ in hosts if h.is_robot]))
    # batteries, thresholds and links for consoles attached to this site
    telemetry = asyncio.ensure_future(publish_telemetry(hosts[0][1], lambda: [h for h, _ in hosts]))
    try:
        await stop.wait()
        print("teop host: draining (finishing booked jobs, handing agents on); Ctrl-C again to stop now",
              file=sys.stderr, flush=True)
        drain = asyncio.ensure_future(asyncio.gather(*(h.shutdown() for h, _ in hosts)))
        with contextlib.suppress(asyncio.CancelledError):
            await drain
    finally:
        telemetry.cancel()
        leases.cancel()
        await stop_hosts(hosts)


def _say(text: str) -> None:
    print(text, file=sys.stderr, flush=True)


async def _report_leases(site: Site, robots: Sequence[Host], period_s: float = 0.5) -> None:
    """Say when the robots wait for the Job Distributor (no lease granted) and when it answers."""
    granted: bool | None = None
    while robots:
        now = any(time.monotonic() < h.lease_until for h in robots)
        if now != granted:
            if not now:
                _say(f"teop host: waiting for the Job Distributor of site {site.name} ({site.prefix}; no answer to the lease "
                     f"renewal; asking every {site.migration.lease_s / 4:g} s); the robots take no work and "
                     "stand still meanwhile")
            elif granted is not None:
                _say("teop host: the Job Distributor answers; the robots have their lease again")
            granted = now
        await asyncio.sleep(period_s)


def split_nodes(site: Site, parts: int) -> list[list[str]]:
    """Contiguous runs of the nodes in breadth-first order from the distributor's entries:
    neighbours mostly share a process, so most hops never leave it."""
    order: list[str] = []
    seen: set[str] = set()
    for start in list(site.distributor_neighbours) + list(site.nodes):
        if start in seen or start not in site.nodes:
            continue
        seen.add(start)
        queue = deque([start])
        while queue:
            n = queue.popleft()
            order.append(n)
            for m in site.nodes[n].neighbours:
                if m not in seen:
                    seen.add(m)
                    queue.append(m)
    parts = max(1, min(parts, len(order)))
    return [order[len(order) * i // parts:len(order) * (i + 1) // parts] for i in range(parts)]


class SiteRun:
    """An embedded site: router, event log, distributor and hosts, as one context."""

    def __init__(self, site: Site, *, events_path: Path | None, time_scale: float = 1.0,
                 processes: int = 1, snapshot: tuple[Path, float] | None = None,
                 port: int | None = None, security: Any = None, tls: Mapping[str, str] | None = None,
                 network: MemoryNetwork | None = None) -> None:
        self.site = site
        self.network = network  # an in-memory wire instead of a Zenoh router (tests; one process)
        self.security = security  # a teop_hw.security.SiteSecurity: every handle guarded
        self.tls = tls  # Zenoh config insertions (teop_hw.keys.zenoh_tls): the router listens on tls/
        self.port = port
        self.world = build_world(site)
        self.snapshot = snapshot
        self._world_tasks: list[asyncio.Task] = []
        self.events_path = events_path
        self.time_scale = time_scale
        self.processes = processes
        self.endpoint = ""
        self._base: Transport | None = None  # the router's session: log, J_Dist, in-process hosts
        self._transports: list[Transport] = []
        self._hosts: list[tuple[Host, Transport]] = []
        self._workers: list[subprocess.Popen] = []
        self.log: EventLog | None = None
        self.distributor: JobDistributor | None = None
        self.alive: set[str] = set()
        self.worker_peak_mb: list[float] = []

    async def __aenter__(self) -> "SiteRun":
        try:
            await self._start()
        except BaseException:
            await self.close()
            raise
        return self

    async def __aexit__(self, *exc: Any) -> None:
        await self.close()

    async def _open(self, name: str = "") -> Transport:
        assert self._base is not None
        t = self._base.share() if self.security is None else self.security.share(self._base, name)
        self._transports.append(t)
        return t

    async def _start(self) -> None:
        if self.network is not None:
            if self.processes > 1:
                raise RunError("an in-memory site runs in one process")
            self._base = await self.network.open(self.site.prefix)
        else:
            scheme = "tls" if self.tls else "tcp"
            self.endpoint = f"{scheme}/127.0.0.1:{self.port or free_port()}"
            router: zenoh.Session = await asyncio.to_thread(
                open_session, mode="router", listen=[self.endpoint],
                max_sessions=sessions_for(len(self.site.nodes)), extra=self.tls)
            self._base = Transport(self.site.prefix, router, asyncio.get_running_loop())
        log_t = await self._open("log")
        self.log = EventLog(log_t, self.events_path)
        self.log.start()
        log_t.watch_tokens(log_t.key(wire.ALIVE_NODES), self._on_node_token)
        self.distributor = JobDistributor(self.site, await self._open("jdist"))
        await self.distributor.start()
        if self.world is not None:
            sink = EventSink(log_t, "world")
            self.world.on_breach = lambda rec: sink.emit(rec["kind"], **{k: v for k, v in rec.items() if k != "kind"})
            self._world_tasks.append(asyncio.ensure_future(self.world.run(self.time_scale)))
            if self.snapshot:
                self._world_tasks.append(asyncio.ensure_future(self._snapshot(*self.snapshot)))
        if self.processes <= 1:
            now = [n for n in self.site.nodes if n not in self.site.deferred]
            self._hosts = await start_hosts(self.site, now, [self.endpoint], time_scale=self.time_scale,
                                            world=self.world, transport=self._base, security=self.security)
        else:
            if any(n.robot is not None and needs_world(n.robot.driver, n.robot.options) for n in self.site.robot_nodes):
                raise RunError("simulated robots share one physics world: run them with --processes 1")
            self._spawn_workers()
        await self._wait_hosts_up(timeout=30.0 + 0.2 * len(self.site.nodes))

    def raise_if_world_died(self) -> None:
        for task in self._world_tasks:
            if task.done() and not task.cancelled() and task.exception() is not None:
                exc = task.exception()
                raise RunError(f"the simulated world stopped: {type(exc).__name__}: {exc}") from exc

    async def _snapshot(self, path: Path, at_s: float) -> None:
        while self.world.sim_time_s < at_s:
            await self.world.wait_ticks(10)
        await asyncio.to_thread(render_png, self.world, path)

    @property
    def worker_pids(self) -> list[int]:
        """Process ids of the worker processes still running (``processes > 1``)."""
        return [w.pid for w in self._workers if w.poll() is None]

    def _on_node_token(self, key: str, alive: bool) -> None:
        node = key.rsplit("/", 1)[-1]
        (self.alive.add if alive else self.alive.discard)(node)

    def _spawn_workers(self) -> None:
        if not self.site.path.is_file():
            raise RunError("--processes needs a site file on disk")
        for part in split_nodes(self.site, self.processes):
            cmd = [sys.executable, "-m", "teop_hw", "host", str(self.site.path),
                   "--connect", self.endpoint, "--time-scale", repr(self.time_scale)]
            for nid in part:
                cmd += ["--node", nid]
            self._workers.append(subprocess.Popen(cmd, stdin=subprocess.DEVNULL))

    async def start_host(self, node_id: str) -> Host:
        """Start the host of a node that was left out at start-up (a robot joining)."""
        if any(h.node_id == node_id for h, _ in self._hosts):
            raise RunError(f"host {node_id!r} is already running")
        started = await start_hosts(self.site, [node_id], [self.endpoint], time_scale=self.time_scale,
                                    world=self.world, transport=self._base, security=self.security)
        self._hosts += started
        return started[0][0]

    async def _wait_hosts_up(self, timeout: float) -> None:
        end = time.monotonic() + timeout
        want = set(self.site.nodes) - set(self.site.deferred)
        while not want <= self.alive:
            for w in self._workers:
                if w.poll() is not None:
                    raise RunError(f"a host process exited with status {w.returncode} at start-up")
            if time.monotonic() > end:
                missing = sorted(want - self.alive)
                raise RunError(f"hosts not up after {timeout:.0f} s: {', '.join(missing[:10])}"
                               + (" ..." if len(missing) > 10 else ""))
            await asyncio.sleep(0.05)
        # Robots must also be in the distributor's pool before jobs are admitted.
        robots = {n.id for n in self.site.robot_nodes} - set(self.site.deferred)
        assert self.distributor is not None
        while not robots <= self.distributor.book.robots:
            if time.monotonic() > end:
                raise RunError("robots did not register with the distributor")
            await asyncio.sleep(0.02)

    async def stop_host(self, node_id: str) -> None:
        """Stop one in-process host as if its PC went away (for fault drills and tests)."""
        for item in list(self._hosts):
            if item[0].node_id == node_id:
                self._hosts.remove(item)
                await stop_hosts([item])
                return
        raise RunError(f"no in-process host {node_id!r}")

    def host(self, node_id: str) -> Host:
        for h, _ in self._hosts:
            if h.node_id == node_id:
                return h
        raise RunError(f"no in-process host {node_id!r}")

    async def close(self) -> None:
        self.worker_peak_mb = [_vm_hwm_mb(w.pid) for w in self._workers if w.poll() is None]
        for w in self._workers:
            if w.poll() is None:
                w.send_signal(signal.SIGTERM)  # a worker drains: its robots are free by now
        if self.distributor:
            await self.distributor.stop()
        await stop_hosts(self._hosts)
        self._hosts = []
        for task in self._world_tasks:
            task.cancel()
        self._world_tasks = []
        for w in self._workers:
            try:
                await asyncio.to_thread(w.wait, 10)
            except subprocess.TimeoutExpired:
                w.kill()
                await asyncio.to_thread(w.wait)
        self._workers = []
        await asyncio.gather(*(t.close() for t in self._transports), return_exceptions=True)
        self._transports = []
        if self.log:
            self.log.close()
        if self._base is not None:  # the last handle: the router's session closes with it
            await self._base.close()
            self._base = None


def news(rec: dict[str, Any], clear: ClearCommand | None = None) -> str | None:
    """One line for a record an operator wants to see as it happens (edits, robots leaving...);
    a hold names the command that clears it (``clear``: robot -> command)."""
    kind = rec.get("kind")
    what = rec.get("robot") or rec.get("node") or rec.get("agent") or ""
    why = f" ({rec['reason']})" if rec.get("reason") else ""
    if kind == ev.SEQUENCE_EDIT:
        return f"edit applied: {rec.get('text') or rec.get('edit')} (sequence version {rec.get('version')})"
    if kind == ev.ROBOT_JOINED and rec.get("reason") == "started":
        return None  # every robot joins at start: only a re-join is news
    if kind in (ev.ROBOT_LEFT, ev.ROBOT_JOINED, ev.ROBOT_LOST, ev.NODE_DOWN, ev.AGENT_FENCED, ev.HOST_DRAINING,
                ev.DISTRIBUTOR_PAUSED, ev.OPERATOR_ORDER, ev.AGENT_IN_DOUBT, ev.TASK_SKIPPED, ev.LINK_LOST,
                ev.LINK_RESTORED, ev.ROBOT_RECONNECTED, ev.ROBOT_RESUMED):
        detail = f" {rec['task']} of {rec.get('job')}" if kind == ev.TASK_SKIPPED else ""
        return f"{kind.replace('_', ' ')}: {what}{detail}{why}"
    if kind == ev.JOB_FAILED:
        return f"job {rec.get('job')} failed{why}"
    if kind == ev.RESOURCES_HELD:
        hold = {**rec, "since": rec.get("since", rec.get("ts"))}
        return f"robot {hold_text(str(what), hold, clear or (lambda r: f'teop fleet clear {r}'))}"
    if kind == ev.RESOURCES_CLEARED:
        return f"robot {what} cleared by {rec.get('by') or 'an operator'}: {', '.join(rec.get('resources') or [])} free again"
    return None


class Progress:
    """Live one-line progress on stderr (overwritten on a terminal, every 5 s otherwise)."""

    def __init__(self, total_jobs: int, total_tasks: int, stream=sys.stderr, clear: ClearCommand | None = None) -> None:
        self.total_jobs, self.total_tasks = total_jobs, total_tasks
        self.stream = stream
        self.tty = stream.isatty()
        self.started = time.monotonic()
        self._last = 0.0
        self._seen = 0  # records already looked at for the news lines
        self._wall0 = time.time()
        self._planned: dict[str, int] = {}  # tasks per job in its latest plan (edits change it)
        self.clear = clear

    def show(self, log: EventLog, *, final: bool = False) -> None:
        now = time.monotonic()
        if not final and now - self._last < (0.5 if self.tty else 5.0):
            return
        self._last = now
        records = log.records
        for rec in list(records)[self._seen:]:
            if rec.get("kind") in (ev.JOB_SUBMITTED, ev.JOB_REPLANNED) and rec.get("job"):
                seqs = rec.get("sequences") or [rec.get("tasks") or []]
                self._planned[str(rec["job"])] = sum(len(q) for q in seqs)
            text = news(rec, self.clear)
            if text:
                at = float(rec.get("ts", time.time())) - self._wall0
                self.stream.write(("\r\033[K" if self.tty else "") + f"[{at:7.1f}s] {text}\n")
        self._seen = len(records)
        c = log.counts
        total = max(self.total_tasks, sum(self._planned.values()))
        line = (f"[{now - self.started:7.1f}s] jobs {len(log.finished)}/{self.total_jobs} "
                f"tasks {c['task_end']}/{total} hops {c['agent_hop']} "
                f"failed {c['job_failed']}")
        if self.tty:
            self.stream.write("\r" + line + ("\n" if final else ""))
        else:
            self.stream.write(line + "\n")
        self.stream.flush()


async def run_site(site: Site, *, events_path: Path | None, time_scale: float = 1.0,
                   processes: int = 1, timeout_s: float | None = None,
                   progress: bool = False, jobs: Sequence[Job] | None = None,
                   snapshot: tuple[Path, float] | None = None, port: int | None = None) -> RunResult:
    """Run ``site`` with its jobs (or ``jobs``) to the end; returns what happened."""
    jobs = list(site.jobs if jobs is None else jobs)
    if not jobs:
        raise ConfigError(str(site.path), "jobs", "the site has no [[jobs]] to run")
    if timeout_s is None:
        timeout_s = 60.0 + 3.0 * nominal_work_s(site, jobs) * time_scale
    wall0, cpu0 = time.monotonic(), _cpu_s()
    async with SiteRun(site, events_path=events_path, time_scale=time_scale, processes=processes,
                       snapshot=snapshot, port=port, security=embedded_security(site, processes=processes)) as run:
        assert run.log and run.distributor
        if progress:
            print(f"zenoh endpoint {run.endpoint} (for teop edit / teop fleet --connect)",
                  file=sys.stderr, flush=True)
        bar = Progress(len(jobs), sum(len(j.tasks) for j in jobs), clear=clearer(site, [run.endpoint])) \
            if progress else None
        script = Script(run) if site.script else None
        ids = set(run.distributor.submit(jobs))
        deadline = time.monotonic() + timeout_s
        while not await run.log.wait_finished(ids, timeout=0.5):
            if bar:
                bar.show(run.log)
            run.raise_if_world_died()
            if time.monotonic() > deadline:
                for jid in run.distributor.book.unfinished():
                    run.distributor.fail_job(jid, f"run timed out after {timeout_s:.0f} s")
                await run.log.wait_finished(ids, timeout=5.0)
                break
        script_errors: list[str] = []
        if script:
            await script.finish()
            script_errors = list(script.errors)
        await run.log.settle()
        if bar:
            bar.show(run.log, final=True)
        records = list(run.log.records)
        finished = dict(run.log.finished)
        loop_hz = {h.node_id: round(h.driver.loop_rate_hz(), 1) for h, _ in run._hosts
                   if h.driver is not None and h.driver.loop_rate_hz() > 0}
        world = None
        if run.world is not None:
            world = {"sim_time_s": round(run.world.sim_time_s, 2),
                     "items_packed": run.world.items_in_packaging(),
                     "breaches": list(run.world.breaches),
                     "robots": {n: {"pose": [round(v, 1) for v in r.pose],
                                    "battery_mv": round(r.battery_mv), "zones": run.world.zone_of(n)}
                                for n, r in run.world.robots.items()}}
    workers_mb = run.worker_peak_mb
    wall = time.monotonic() - wall0
    done = [j for j, r in finished.items() if r["kind"] == ev.JOB_DONE]
    failed = {j: r.get("reason", "") for j, r in finished.items() if r["kind"] == ev.JOB_FAILED}
    return RunResult(site.name, events_path, sorted(ids), sorted(done), failed, wall,
                     _cpu_s() - cpu0, _peak_rss_mb(), workers_mb, records, check_records(records),
                     world, script_errors, loop_hz)


class Script:
    """Carries out a site's ``[[script]]`` steps when their events show up in the log."""

    def __init__(self, run: SiteRun) -> None:
        self.run = run
        self.pending = list(run.site.script)
        self.errors: list[str] = []
        self._tasks: list[asyncio.Task] = []
        self._t0 = time.monotonic()
        assert run.log is not None and run.distributor is not None, "the run has started"
        self.log, self.dist = run.log, run.distributor
        self.log.on_event(self._on_event)
        for step in [s for s in self.pending if s.at_s is not None]:
            self.pending.remove(step)
            self._tasks.append(asyncio.ensure_future(self._later([step], (step.at_s or 0.0) * run.time_scale)))

    def _on_event(self, rec: dict[str, Any]) -> None:
        fired = [s for s in self.pending if all(str(rec.get(k)) == v for k, v in s.when.items())]
        for step in fired:
            self.pending.remove(step)
        edits = [s for s in fired if s.action == "edit" and not s.delay_s]
        if edits:  # edits set off by one event are one new version
            self._tasks.append(asyncio.ensure_future(self._later(edits, 0.0)))
        for step in fired:
            if step not in edits:
                self._tasks.append(asyncio.ensure_future(self._later([step], step.delay_s * self.run.time_scale)))

    async def _later(self, steps, delay_s: float) -> None:
        if delay_s > 0:
            await asyncio.sleep(delay_s)
        try:
            await self.apply(steps)
        except TeopError as exc:
            self.errors.append(str(exc))
            self.log.note("script_error", reason=str(exc), action=steps[0].action)

    async def apply(self, steps) -> None:
        dist = self.dist
        step = steps[0]
        if step.action == "edit":
            dist.edit(*(Edit.from_json(s.args) for s in steps))
        elif step.action in ("drain", "resume"):
            reply = await dist.order({"op": step.action, "robot": step.args["robot"]})
            self.log.note("script_applied", action=step.action, applied=reply.get("applied"))
        elif step.action == "start":
            await self.run.start_host(step.args["robot"])

    async def finish(self) -> None:
        await asyncio.gather(*self._tasks, return_exceptions=True)


def _cpu_s() -> float:
    me = resource.getrusage(resource.RUSAGE_SELF)
    kids = resource.getrusage(resource.RUSAGE_CHILDREN)
    return me.ru_utime + me.ru_stime + kids.ru_utime + kids.ru_stime


def _peak_rss_mb() -> float:
    """Peak resident memory of this process (ru_maxrss is in KiB on Linux)."""
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


def _vm_hwm_mb(pid: int) -> float:
    """Peak resident memory of a live worker, from /proc (0 where unavailable)."""
    try:
        for line in Path(f"/proc/{pid}/status").read_text().splitlines():
            if line.startswith("VmHWM:"):
                return int(line.split()[1]) / 1024.0
    except (OSError, ValueError, IndexError):
        pass
    return 0.0
