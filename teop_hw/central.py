"""The centralized counterpart of the paper's Section 7.1.1 (Fig. 3): no mobile agents.

A **server** owns every shared resource and every robot's next step; the robots have every
task program on board a priori (the site's ``[[tasks]]``) and only ask and report, by
Zenoh request/reply through :class:`teop_hw.transport.Transport`::

    <prefix>/central/server        queryable of the server: ``ready``, ``done``, ``submit``, ``stats``
    <prefix>/central/robot/<id>    queryable of a robot: ``go`` (run this task now)
    <prefix>/central/go            the batched design's gos of one scheduling pass, one put

A free robot asks ``ready``; a robot that finished a task reports ``done`` (and, batched,
so asks for its next one). The server releases that task's resources, grants the resources of every
waiting robot whose next task is now free (strictly first come, first served per
resource) and answers the asker with ``go`` or ``wait``; every other robot it unblocked is
told ``go`` by a query of its own ("the server sends a message to R_{j+1} informing that
psi_i has been relinquished", Section 7.1.1). A robot is bound to a sequence of a job from
its first task to its last, as with the agents, and a new sequence is admitted only at
the head of one FIFO queue, as J_Dist admits jobs.

Two designs run side by side (``mode``):

* ``paper``, Section 7.1.1 as written: a robot asks the server when a task is to begin
  (``begin``: go or wait) and reports when it ended (``done``: acknowledged); the server tells
  each robot a waited-for resource is free by a ``go`` query of its own.
* ``batched``, the strongest central design we can write: the report of an end is also the
  request for the next task (its go comes in the reply), and every other go of one
  scheduling pass goes out as one put on ``<prefix>/central/go`` that the robots subscribe
  to (no round trip per go).

The baseline has no fault tolerance (nor had the paper's): a robot that stops answering a
go query fails its job (``batched`` puts are not answered, so it cannot even tell).
``python -m teop_hw.central SITE.toml --connect EP [--mode M]`` runs the server alone in its
own process, ``... --robot R1 --robot R2`` some robots' clients (the saturation sweep
measures the server's CPU there).
"""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import json
import logging
import resource
import signal
import sys
import time
from collections import deque
from dataclasses import dataclass
from typing import Any, Callable, Sequence

from drivers import make_driver
from drivers.base import RobotDriver

from . import protocol as wire
from .config import load_site
from .errors import DriverError, RunError, TeopError, TransportError
from .model import Job, NodeKind, Site
from .programs import run_program
from .runner import free_port
from .transport import Transport, open_session

log = logging.getLogger(__name__)

Record = dict[str, Any]
Sink = Callable[[Record], None]
ASK_TIMEOUT_S = 10.0


def server_key(t: Transport) -> str:
    return t.key(wire.CENTRAL_SERVER)


def robot_key(t: Transport, robot: str) -> str:
    return t.key(wire.central_robot(robot))


def go_key(t: Transport) -> str:
    return t.key(wire.CENTRAL_GO)


MODES = ("paper", "batched")
"""Section 7.1.1's central server as written, and the strongest central design (see above)."""


def _cpu_s() -> float:
    r = resource.getrusage(resource.RUSAGE_SELF)
    return r.ru_utime + r.ru_stime


@dataclass
class _Binding:
    job: str
    seq: int
    tasks: tuple[str, ...]
    index: int = 0  # the task the robot runs or waits to run

    @property
    def task(self) -> str:
        return self.tasks[self.index]


@dataclass
class _JobState:
    job: Job
    left: int  # sequences not yet finished
    failed: str = ""


@dataclass
class ServerStats:
    requests: int = 0
    go_sent: int = 0
    grants: int = 0
    cpu_s: float = 0.0
    busy_s: float = 0.0  # time spent inside request handlers


Grant = tuple[str, dict[str, Any]]  # (robot, order: job, seq, task)


class Scheduler:
    """The server's decisions, without I/O (so the same rules also give the ideal schedule).

    ``ready`` and ``done`` return the grants they made, the asker's own among them."""

    def __init__(self, site: Site, *, sink: Sink | None = None,
                 clock: Callable[[], float] = time.time) -> None:
        self.site = site
        self.sink = sink or (lambda rec: None)
        self.clock = clock
        self.pending: deque[tuple[str, int, tuple[str, ...]]] = deque()  # sequences not yet admitted
        self.holder: dict[str, str] = {}  # resource -> robot
        self.bound: dict[str, _Binding] = {}
        self.waiting: list[str] = []  # robots waiting for a grant, in arrival order
        self.jobs: dict[str, _JobState] = {}
        self.finished: dict[str, str] = {}  # job -> "" (done) or the reason it failed
        self.grant_log: list[tuple[float, str, str, str]] = []  # (ts, grant|release, resource, robot)
        self.grants = 0
        self.gone: set[str] = set()  # robots that stopped answering
        self.on_finish: Callable[[str], None] = lambda job: None

    def submit(self, jobs: Sequence[Job]) -> tuple[list[str], list[Grant]]:
        for job in jobs:
            if job.id in self.jobs:
                raise RunError(f"job {job.id} was already submitted")
            for t in job.tasks:
                if t not in self.site.tasks:
                    raise RunError(f"job {job.id}: unknown task {t}")
        ids = []
        for job in jobs:
            seqs = [s for s in job.sequences if s]
            self.jobs[job.id] = _JobState(job, len(seqs))
            self.sink({"kind": "job_submitted", "ts": self.clock(), "job": job.id, "tasks": job.tasks,
                       "sequences": [list(s) for s in seqs]})
            for i, s in enumerate(seqs):
                self.pending.append((job.id, i, tuple(s)))
            if not seqs:
                self._finish(job.id, "")
            ids.append(job.id)
        return ids, self._schedule()

    def ready(self, robot: str) -> list[Grant]:
        """``robot`` is free and asks for work."""
        if robot in self.bound:
            raise ValueError(f"{robot} is bound to a job and cannot be ready")
        return self._wait(robot)

    def done(self, robot: str, job: str, task: str, ok: bool = True, reason: str = "") -> list[Grant]:
        """``robot`` ended ``task`` of ``job``: its resources are free; it asks for its next."""
        b = self.bound.get(robot)
        if b is None or b.job != job or b.task != task:
            raise ValueError(f"{robot} reports {task} of {job}, which it was not granted")
        now = self.clock()
        for r in sorted(self.site.tasks[task].resources):
            if self.holder.get(r) == robot:
                del self.holder[r]
                self.grant_log.append((now, "release", r, robot))
        js = self.jobs[job]
        if not ok and not js.failed:
            js.failed = f"{task} failed on {robot}: {reason}"
            # the job ends: its sequences not yet started are dropped, its robots that wait are free
            self.pending = deque(p for p in self.pending if p[0] != job)
            for other, ob in list(self.bound.items()):
                if ob.job == job and other in self.waiting:
                    del self.bound[other]
        b.index += 1
        if js.failed or b.index >= len(b.tasks):
            del self.bound[robot]
            js.left = sum(1 for rb in self.bound.values() if rb.job == job) if js.failed else js.left - 1
            if js.left <= 0:
                self._finish(job, js.failed)
        return self._wait(robot)

    def lost(self, robot: str, reason: str) -> list[Grant]:
        """``robot`` did not take a go: it gets nothing more, its job fails and what it was
        granted is free again."""
        self.gone.add(robot)
        if robot in self.waiting:
            self.waiting.remove(robot)
        b = self.bound.get(robot)
        return self.done(robot, b.job, b.task, False, reason) if b is not None else self._schedule()

    def _wait(self, robot: str) -> list[Grant]:
        if robot not in self.waiting and robot not in self.gone:
            self.waiting.append(robot)
        return self._schedule()

    def _finish(self, job: str, reason: str) -> None:
        if job in self.finished:
            return
        self.finished[job] = reason
        rec: Record = {"kind": "job_failed" if reason else "job_done", "ts": self.clock(), "job": job}
        if reason:
            rec["reason"] = reason
        self.sink(rec)
        self.on_finish(job)

    def _schedule(self) -> list[Grant]:
        """Grant what can be granted, oldest waiter first.

        A waiter that cannot be granted reserves what it needs, so nobody behind it in the
        queue takes those resources first (no starvation of multi-resource tasks)."""
        reserved: set[str] = set()
        grants: list[Grant] = []
        still: list[str] = []
        admitted = 0  # sequences admitted in this pass, from the head of the queue
        blocked = False  # the head cannot start: nobody jumps it (FIFO admission)
        for robot in self.waiting:
            b = self.bound.get(robot)
            if b is None:
                if blocked or admitted >= len(self.pending):
                    still.append(robot)
                    continue
                job, seq, tasks = self.pending[admitted]
                need = self.site.tasks[tasks[0]].resources
            else:
                need = self.site.tasks[b.task].resources
            if any(r in self.holder or r in reserved for r in need):
                reserved |= need
                still.append(robot)
                blocked = blocked or b is None
                continue
            if b is None:
                admitted += 1
                b = self.bound[robot] = _Binding(job, seq, tasks)
            now = self.clock()
            for r in sorted(need):
                self.holder[r] = robot
                self.grant_log.append((now, "grant", r, robot))
            self.grants += 1
            grants.append((robot, {"job": b.job, "seq": b.seq, "task": b.task}))
        for _ in range(admitted):
            self.pending.popleft()
        self.waiting = still
        return grants


class CentralServer:
    """The scheduler behind ``<prefix>/central/server``; tells unblocked robots to go."""

    def __init__(self, site: Site, transport: Transport, *, sink: Sink | None = None, mode: str = "paper") -> None:
        if mode not in MODES:
            raise RunError(f"central: mode {mode!r} is not one of {', '.join(MODES)}")
        self.site = site
        self.t = transport
        self.mode = mode
        self._next: dict[str, dict[str, Any]] = {}  # paper: a robot's go decided at its done, told at its begin
        self.scheduler = Scheduler(site, sink=sink)
        self.scheduler.on_finish = lambda job: self._changed.set()
        self.stats = ServerStats()
        self._changed = asyncio.Event()
        self._tasks: set[asyncio.Task] = set()
        self._cpu0 = _cpu_s()
        self.seen: set[str] = set()  # robots that asked
        self.done_ts: list[float] = []  # when each done report arrived (the sweep's throughput)

    @property
    def finished(self) -> dict[str, str]:
        return self.scheduler.finished

    @property
    def grant_log(self) -> list[tuple[float, str, str, str]]:
        return self.scheduler.grant_log

    async def start(self) -> None:
        self.t.serve(server_key(self.t), self._on_request)

    async def stop(self) -> None:
        for task in list(self._tasks):
            task.cancel()
        await asyncio.gather(*self._tasks, return_exceptions=True)

    def submit(self, jobs: Sequence[Job]) -> list[str]:
        ids, grants = self.scheduler.submit(jobs)
        self._send(grants, None)
        return ids

    async def wait_finished(self, jobs: set[str], timeout: float) -> bool:
        end = time.monotonic() + timeout
        while not jobs <= self.finished.keys():
            self._changed.clear()
            left = end - time.monotonic()
            if left <= 0:
                return False
            with contextlib.suppress(asyncio.TimeoutError):
                await asyncio.wait_for(self._changed.wait(), left)
        return True

    def _send(self, grants: list[Grant], asker: str | None) -> dict[str, Any] | None:
        """Tell every granted robot but the asker to go (``batched``: in one put), and return
        the asker's order (its reply)."""
        mine = None
        others: dict[str, dict[str, Any]] = {}
        for robot, order in grants:
            if robot == asker:
                mine = order
            else:
                others[robot] = order
        if others and self.mode == "batched":
            self.stats.go_sent += len(others)
            self.t.publish(go_key(self.t), json.dumps({"orders": others}).encode())
        else:
            for robot, order in others.items():
                task = asyncio.ensure_future(self._send_go(robot, order))
                self._tasks.add(task)
                task.add_done_callback(self._tasks.discard)
        return mine

    async def _on_request(self, payload: bytes, _key: str) -> bytes:
        t0 = time.perf_counter()
        self.stats.requests += 1
        try:
            req = json.loads(payload)
            if not isinstance(req, dict):
                raise ValueError("a request is a JSON object")
            op = req.get("op")
            if op == "stats":
                s = self.stats
                return json.dumps({"requests": s.requests, "go_sent": s.go_sent, "grants": self.scheduler.grants,
                                   "cpu_s": round(_cpu_s() - self._cpu0, 4), "busy_s": round(s.busy_s, 4),
                                   "robots": sorted(self.seen), "finished": sorted(self.finished),
                                   "done_ts": self.done_ts[int(req.get("since", 0)):]}).encode()
            if op == "submit":
                jobs = [Job(str(j["id"]), tuple(tuple(str(t) for t in s) for s in j["sequences"]))
                        for j in req["jobs"]]
                return json.dumps({"accepted": self.submit(jobs)}).encode()
            robot = str(req.get("robot"))
            node = self.site.nodes.get(robot)
            if node is None or node.kind is not NodeKind.ROBOT:
                raise ValueError(f"not a robot of this site: {robot!r}")
            self.seen.add(robot)
            if op == "ready":
                grants = self.scheduler.ready(robot)
            elif op == "begin" and self.mode == "paper":
                # the robot asks to begin its next task: go if its resources were free at its done
                held = self._next.pop(robot, None)
                return json.dumps({"go": held} if held else {"wait": True}).encode()
            elif op == "done":
                self.done_ts.append(time.time())
                grants = self.scheduler.done(robot, str(req.get("job")), str(req.get("task")),
                                             bool(req.get("ok")), str(req.get("reason", "")))
                if self.mode == "paper":  # a report, acknowledged; its next go waits for its begin
                    order = self._send(grants, robot)
                    if order:
                        self._next[robot] = order
                    return b'{"ok": true}'
            else:
                raise ValueError(f"unknown op {op!r}")
            order = self._send(grants, robot)
            return json.dumps({"go": order} if order else {"wait": True}).encode()
        finally:
            self.stats.busy_s += time.perf_counter() - t0

    async def _send_go(self, robot: str, order: dict[str, Any]) -> None:
        self.stats.go_sent += 1
        answer = await self.t.ask(robot_key(self.t, robot), json.dumps({"op": "go", **order}).encode(),
                                  timeout=ASK_TIMEOUT_S)
        if not answer.ok:
            log.warning("central: %s did not take its go for %s: %s", robot, order["task"], answer.reason)
            self._send(self.scheduler.lost(robot, f"robot did not answer ({answer.reason})"), None)


def simulate(site: Site, jobs: Sequence[Job], robots: Sequence[str]) -> list[Record]:
    """The schedule the server's rules give with zero overheads and the site's durations:
    task records on a virtual clock (seconds from 0), for the ideal a bench compares with."""
    import heapq

    now = 0.0
    records: list[Record] = []
    sched = Scheduler(site, sink=records.append, clock=lambda: now)
    running: list[tuple[float, int, str, dict[str, Any]]] = []
    n = 0

    def start(grants: list[Grant]) -> None:
        nonlocal n
        for robot, order in grants:
            task = site.tasks[order["task"]]
            base = {"robot": robot, "job": order["job"], "task": task.id, "seq": order["seq"],
                    "resources": sorted(task.resources)}
            records.append({"kind": "task_start", "ts": now, **base})
            n += 1
            heapq.heappush(running, (now + task.duration_s, n, robot, base))

    start(sched.submit(jobs)[1])
    for robot in robots:
        start(sched.ready(robot))
    while running:
        now, _, robot, base = heapq.heappop(running)
        records.append({"kind": "task_end", "ts": now, "ok": True, **base})
        start(sched.done(robot, base["job"], base["task"]))
    return records


class CentralRobot:
    """A robot client: programs on board, runs what the server says, reports back."""

    def __init__(self, site: Site, node_id: str, transport: Transport, driver: RobotDriver, *,
                 time_scale: float, sink: Sink | None = None, mode: str = "paper") -> None:
        if mode not in MODES:
            raise RunError(f"central: mode {mode!r} is not one of {', '.join(MODES)}")
        self.mode = mode
        self.site = site
        self.node_id = node_id
        self.t = transport
        self.driver = driver
        self.time_scale = time_scale
        self.sink = sink or (lambda rec: None)
        self.orders: asyncio.Queue[dict[str, Any]] = asyncio.Queue()
        self.tasks_run = 0
        self._stopping = False
        self._loop: asyncio.Task | None = None

    async def start(self) -> None:
        await self.driver.connect()
        self.t.serve(robot_key(self.t, self.node_id), self._on_go)
        if self.mode == "batched":
            self.t.subscribe(go_key(self.t), self._on_batch)
        self._loop = asyncio.ensure_future(self._run())

    async def stop(self) -> None:
        self._stopping = True
        if self._loop is not None:
            self._loop.cancel()
            # Python 3.11's wait_for (inside Transport.ask) can swallow a cancel that lands as
            # its reply does: the stop order wakes a loop that missed it
            self.orders.put_nowait({"op": "stop"})
            await asyncio.wait([self._loop], timeout=5.0)
        with contextlib.suppress(TeopError):
            await self.driver.close()

    async def _on_go(self, payload: bytes, _key: str) -> bytes:
        order = json.loads(payload)
        if not isinstance(order, dict) or order.get("op") != "go" or order.get("task") not in self.site.tasks:
            raise ValueError("not a go order for a task of this site")
        self.orders.put_nowait(order)
        return b"{}"

    def _on_batch(self, _key: str, payload: bytes) -> None:
        try:
            orders = json.loads(payload).get("orders") or {}
        except (ValueError, AttributeError):
            return  # not the server's batch: nothing for this robot
        order = orders.get(self.node_id) if isinstance(orders, dict) else None
        if isinstance(order, dict) and order.get("task") in self.site.tasks:
            self.orders.put_nowait(order)

    async def _ask(self, req: dict[str, Any]) -> None:
        reply = json.loads(await self.t.request(server_key(self.t), json.dumps(req).encode(),
                                                timeout=ASK_TIMEOUT_S))
        if reply.get("go"):
            self.orders.put_nowait(reply["go"])

    async def _run(self) -> None:
        await self._ask({"op": "ready", "robot": self.node_id})
        while not self._stopping:
            order = await self.orders.get()
            if self._stopping or order.get("op") == "stop":
                return
            task = self.site.tasks[order["task"]]
            base = {"robot": self.node_id, "job": order["job"], "task": task.id, "seq": order["seq"],
                    "resources": sorted(task.resources)}
            self.sink({"kind": "task_start", "ts": time.time(), **base})
            ok, reason = True, ""
            try:
                await run_program(task.program, self.driver, duration_s=task.duration_s,
                                  time_scale=self.time_scale)
            except DriverError as exc:
                ok, reason = False, str(exc)
            self.tasks_run += 1
            self.sink({"kind": "task_end", "ts": time.time(), "ok": ok, **base})
            await self._ask({"op": "done", "robot": self.node_id, "job": order["job"],
                             "task": task.id, "ok": ok, "reason": reason})
            if self.mode == "paper":  # Section 7.1.1: it asks to begin its next task
                await self._ask({"op": "begin", "robot": self.node_id})


class CentralRun:
    """A central site on this machine: a loopback router, the server (here or in its own
    process) and one client session per robot."""

    def __init__(self, site: Site, *, time_scale: float = 1.0, server_process: bool = False,
                 robot_processes: int = 0, mode: str = "paper") -> None:
        if mode not in MODES:
            raise RunError(f"central: mode {mode!r} is not one of {', '.join(MODES)}")
        self.mode = mode
        self.site = site
        self.time_scale = time_scale
        self.server_process = server_process or robot_processes > 0
        self.robot_processes = robot_processes
        self.records: list[Record] = []
        self.endpoint = ""
        self.server: CentralServer | None = None
        self.robots: list[CentralRobot] = []
        self._client: Transport | None = None
        self._base: Transport | None = None
        self._router: Any = None
        self._transports: list[Transport] = []
        self._proc: Any = None
        self._robot_procs: list[Any] = []
        self._want: dict[str, int] = {}  # job -> tasks (to follow a server in its own process)

    async def __aenter__(self) -> "CentralRun":
        try:
            await self._start()
        except BaseException:
            await self.close()
            raise
        return self

    async def __aexit__(self, *exc: Any) -> None:
        await self.close()

    async def _open(self) -> Transport:
        """A handle on this process's one session, as the runner gives its hosts (a query
        between two handles of it is answered in-process, on both sides of a comparison)."""
        if self._base is None:
            self._base = await Transport.open(self.site.prefix, connect=[self.endpoint])
            self._transports.append(self._base)
        t = self._base.share()
        self._transports.append(t)
        return t

    async def _start(self) -> None:
        self.endpoint = f"tcp/127.0.0.1:{free_port()}"
        self._router = await asyncio.to_thread(open_session, mode="router", listen=[self.endpoint])
        self._client = await self._open()
        if self.server_process:
            import subprocess

            if not self.site.path.is_file():
                raise RunError("a central server in its own process needs the site file on disk")
            self._proc = subprocess.Popen([sys.executable, "-m", "teop_hw.central", str(self.site.path),
                                           "--connect", self.endpoint, "--mode", self.mode],
                                          stdin=subprocess.DEVNULL)
            await self._wait_server()
        else:
            self.server = CentralServer(self.site, await self._open(), sink=self.records.append, mode=self.mode)
            await self.server.start()
        if self.robot_processes > 0:
            import subprocess

            ids = [n.id for n in self.site.robot_nodes]
            for part in (ids[i::self.robot_processes] for i in range(self.robot_processes)):
                cmd = [sys.executable, "-m", "teop_hw.central", str(self.site.path), "--connect", self.endpoint,
                       "--time-scale", repr(self.time_scale), "--mode", self.mode]
                for rid in part:
                    cmd += ["--robot", rid]
                self._robot_procs.append(subprocess.Popen(cmd, stdin=subprocess.DEVNULL))
            await self._wait_server(robots=len(ids))
            return
        for node in self.site.robot_nodes:
            assert node.robot is not None  # robot nodes always have a driver spec
            driver = make_driver(node.robot.driver, node.id, node.robot.options)
            robot = CentralRobot(self.site, node.id, await self._open(), driver,
                                 time_scale=self.time_scale, sink=self.records.append, mode=self.mode)
            self.robots.append(robot)
            await robot.start()

    async def _wait_server(self, timeout: float = 30.0, robots: int = 0) -> None:
        """Until the server answers (and ``robots`` robots have asked it for work)."""
        end = time.monotonic() + timeout
        while time.monotonic() < end:
            for proc in [self._proc, *self._robot_procs]:
                if proc.poll() is not None:
                    raise RunError(f"a central process exited with status {proc.returncode} at start-up")
            answer = await self.client.ask(server_key(self.client), b'{"op": "stats"}', timeout=1.0)
            if answer.ok and len(json.loads(answer.payload)["robots"]) >= robots:
                return
            await asyncio.sleep(0.1)
        raise RunError(f"the central server (and its robots) not up within {timeout:.0f} s")

    @property
    def client(self) -> Transport:
        if self._client is None:
            raise RunError("the central run has not started")
        return self._client

    async def submit(self, jobs: Sequence[Job]) -> set[str]:
        self._want.update((j.id, len(j.tasks)) for j in jobs)
        if self.server is not None:
            return set(self.server.submit(jobs))
        req = {"op": "submit", "jobs": [{"id": j.id, "sequences": [list(s) for s in j.sequences]} for j in jobs]}
        reply = await self.client.request(server_key(self.client), json.dumps(req).encode(), timeout=ASK_TIMEOUT_S)
        return set(json.loads(reply)["accepted"])

    async def wait_finished(self, jobs: set[str], timeout: float) -> bool:
        """Until every job ended (asking the server when it runs in its own process)."""
        if self.server is not None:
            return await self.server.wait_finished(jobs, timeout)
        end = time.monotonic() + timeout
        while time.monotonic() < end:
            if jobs <= set((await self.server_stats())["finished"]):
                return True
            await asyncio.sleep(0.2)
        return False

    async def server_stats(self, since: int = 0) -> dict[str, Any]:
        """The server's counters, CPU, finished jobs and done reports from number ``since``."""
        req = json.dumps({"op": "stats", "since": since}).encode()
        return dict(json.loads(await self.client.request(server_key(self.client), req, timeout=ASK_TIMEOUT_S)))

    async def close(self) -> None:
        await asyncio.gather(*(r.stop() for r in self.robots), return_exceptions=True)
        if self.server is not None:
            await self.server.stop()
        for proc in [*self._robot_procs, self._proc]:
            if proc is not None and proc.poll() is None:
                proc.send_signal(signal.SIGTERM)
                try:
                    await asyncio.to_thread(proc.wait, 10)
                except Exception:
                    proc.kill()
        await asyncio.gather(*(t.close() for t in reversed(self._transports)), return_exceptions=True)
        self._transports = []
        self._base = None
        if self._router is not None:
            with contextlib.suppress(Exception):
                await asyncio.to_thread(self._router.close)
            self._router = None


async def _serve(site: Site, connect: Sequence[str], robots: Sequence[str], time_scale: float,
                 mode: str = "paper") -> None:
    """The server, or (``robots``) those robots' clients, until SIGTERM."""
    loop = asyncio.get_running_loop()
    stop = asyncio.Event()
    for sig in (signal.SIGINT, signal.SIGTERM):
        with contextlib.suppress(NotImplementedError, RuntimeError):
            loop.add_signal_handler(sig, stop.set)
    transports: list[Transport] = []
    server: CentralServer | None = None
    clients: list[CentralRobot] = []
    try:
        transports.append(await Transport.open(site.prefix, connect=connect))  # one session a process
        if not robots:
            server = CentralServer(site, transports[0], mode=mode)
            await server.start()
        for rid in robots:
            node = site.nodes.get(rid)
            if node is None or node.robot is None:
                raise RunError(f"{rid} is not a robot of site {site.name}")
            transports.append(transports[0].share())
            clients.append(CentralRobot(site, rid, transports[-1],
                                        make_driver(node.robot.driver, rid, node.robot.options), time_scale=time_scale,
                                        mode=mode))
            await clients[-1].start()
        await stop.wait()
    finally:
        await asyncio.gather(*(c.stop() for c in clients), return_exceptions=True)
        if server is not None:
            await server.stop()
        await asyncio.gather(*(t.close() for t in reversed(transports)), return_exceptions=True)


def main(argv: Sequence[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m teop_hw.central",
                                description="the central server of the Fig. 3 baseline on its own, or "
                                            "(--robot) some of its robots")
    p.add_argument("site")
    p.add_argument("--connect", action="append", required=True)
    p.add_argument("--robot", action="append", default=[], help="run this robot's client (repeat)")
    p.add_argument("--time-scale", type=float, default=1.0)
    p.add_argument("--mode", choices=MODES, default="paper", help="the design (see the module's docstring)")
    args = p.parse_args(argv)
    try:
        asyncio.run(_serve(load_site(args.site), args.connect, args.robot, args.time_scale, args.mode))
    except (TeopError, TransportError) as exc:
        print(f"central: {exc}", file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
