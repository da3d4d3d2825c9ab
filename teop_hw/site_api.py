"""The seam between a running site and whoever operates it (the console, the CLI, scripts).

Two things, the same whether the site runs in this process or on other PCs:

* :class:`SiteStream`: the site's records as a typed, in-process stream. A subscriber gets
  a :class:`SiteState` snapshot (everything known so far) and then every later record as an
  async iterator, so a late subscriber sees the same state as one that was there from the
  start. Records are the event log's (``ts``, ``kind``, ...), plus ``live_*`` records made
  from liveliness tokens, state beacons and robot telemetry, which never go into the log.
* :class:`SiteControl`: the one control facade: submit, edit, drain, resume, cancel, set a
  battery threshold, pause/resume the distributor, status. Every action is an acknowledged
  query to the distributor (``jdist/submit``, ``jdist/edit``, ``jdist/control``,
  ``jdist/status``), asked again after an unknown outcome until the action's bound (the one
  retry rule of every operator client: the CLI's ``teop submit/fleet/cancel/edit`` use it too);
  a refusal raises :class:`ControlError` with the distributor's one-line reason and changes nothing.

Back ends: :func:`open_embedded` (a :class:`~teop_hw.runner.SiteRun` on this machine, its
control and records reached through the same queries as a remote site), :func:`open_remote`
(``teop tui --connect``) and :func:`open_replay` (a finished log, read-only).
"""

from __future__ import annotations

import asyncio
import contextlib
import copy
import time
from collections import deque
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, AsyncIterator, Callable, Sequence

from . import protocol as wire
from .config import load_jobs, read_toml
from .errors import ConfigError, RunError, TeopError, TransportError
from .event_catalogue import LIVE_KINDS, LIVE_NODE, LIVE_POOL, LIVE_STATE, LIVE_STATUS, LIVE_TELEMETRY
from .events import read_log, records_of
from .fleet import clear_command, operator_name
from .keys import embedded_security, open_site_transport
from .migration import Delivery, hand_over
from .model import DISTRIBUTOR, NodeKind, Site
from .runner import Script, SiteRun
from .sequence import Edit
from .telemetry import publish_telemetry
from .transport import Transport

Record = dict[str, Any]
"""One event-log record: ``ts`` (Unix seconds), ``kind`` and the kind's fields."""

"""Records made from liveliness, beacons, telemetry and status replies (never logged)."""

CONTROL_OPS = ("drain", "resume", "clear", "cancel", "threshold", "pause", "unpause")
ASK_S = 5.0  # one query's wait for J_Dist's answer (an unknown outcome is asked again up to the action's bound)
REPLY_LIMIT = 256 << 20  # J_Dist's own answers (a long run's status names every job it ever had)
REACH_S = 2.0  # how long a new session looks for J_Dist's liveliness token before its first query


class ControlError(TeopError):
    """An operator action the site refused (or could not be asked); nothing changed."""

    def __init__(self, action: str, reason: str, *, refused: bool = True) -> None:
        self.said = reason
        """The reason as the distributor gave it (a command line prints it whole)."""
        reason = reason.removeprefix(f"{action}: ").removeprefix(f"{action.split()[0]}: ")
        self.action, self.reason = action, reason
        self.refused = refused
        """True: the distributor said no; False: it could not be asked, or did not answer."""
        super().__init__(f"{action}: {reason}")


# -- the state a console shows ------------------------------------------------------------------
@dataclass
class RobotView:
    id: str
    driver: str = ""
    host_up: bool = False
    in_pool: bool = False
    state: str = "S1*"
    job: str | None = None  # the job the robot is booked for (its state's job)
    busy: bool = False
    task: str | None = None  # the task running now
    task_job: str | None = None
    task_started: float | None = None
    nominal_s: float | None = None
    battery_mv: float | None = None
    threshold_mv: float | None = None
    link: str | None = None
    pose: tuple[float, float, float] | None = None
    carrying: bool = False
    left_reason: str | None = None
    tasks_done: int = 0
    stdb_version: int = 0
    deferred: bool = False
    lost: bool = False  # declared lost by J_Dist (no lease renewal), until it renews again
    link_since: float | None = None  # when its link was last lost or restored


@dataclass
class AgentView:
    id: str
    job: str = ""
    tasks: list[str] = field(default_factory=list)
    resources: list[str] = field(default_factory=list)
    kind: str = "task"  # "task" (Algorithm 2) or "sequence" (mu_seq)
    at: str = DISTRIBUTOR
    sets: str = ""  # the state it moves its robot to (S1* when the sequence ends)
    resident: bool = False
    hops: int = 0
    epoch: int = 0


def step(task: str, seq: Any = 0) -> str:
    """A job's step: its task template, told apart by sequence when two sequences use it."""
    return task if not seq else f"{task}#{seq}"


def steps(sequences: list[list[str]]) -> list[str]:
    return [step(t, s) for s, seq in enumerate(sequences) for t in seq]


@dataclass
class JobView:
    id: str
    tasks: list[str] = field(default_factory=list)
    sequences: list[list[str]] = field(default_factory=list)
    done: list[str] = field(default_factory=list)
    running: list[str] = field(default_factory=list)
    skipped: list[str] = field(default_factory=list)
    status: str = "queued"  # queued, running, done, failed
    reason: str = ""
    submitted: float = 0.0
    ended: float | None = None

    @property
    def progress(self) -> float:
        total = len(set(self.tasks) - set(self.skipped))
        return min(1.0, len(self.done) / total) if total else 1.0


@dataclass
class Bar:
    """One task execution: a box in the Gantt chart."""

    robot: str
    job: str
    task: str
    start: float
    end: float | None = None
    ok: bool | None = None


SHOWN_ENDED = 500
"""Ended jobs the console keeps (the newest, with their Gantt bars); older ones only count."""


@dataclass
class SiteState:
    """Everything a console shows, folded from records (see :meth:`apply`)."""

    name: str
    time_scale: float = 1.0
    robots: dict[str, RobotView] = field(default_factory=dict)
    agents: dict[str, AgentView] = field(default_factory=dict)
    jobs: dict[str, JobView] = field(default_factory=dict)
    held: dict[str, str] = field(default_factory=dict)  # resource -> agent holding it
    nodes_up: set[str] = field(default_factory=set)
    bars: list[Bar] = field(default_factory=list)
    events: deque[Record] = field(default_factory=lambda: deque(maxlen=2000))
    edits: list[str] = field(default_factory=list)
    stdb_version: int = 0
    paused: bool = False
    agents_returned: int = 0
    hops: int = 0
    t0: float | None = None
    last_ts: float = 0.0
    sim_time_s: float | None = None
    items_packed: int | None = None
    nominal: dict[str, float] = field(default_factory=dict)  # task -> nominal seconds
    records: int = 0
    holds: dict[str, list[Record]] = field(default_factory=dict)
    """Robot -> what it holds out of service (a failed task, or lost during one), as J_Dist's status."""
    forgotten: dict[str, int] = field(default_factory=lambda: {"done": 0, "failed": 0})
    """Ended jobs no longer shown (beyond SHOWN_ENDED), by outcome: the counts stay right."""
    _ended: deque[str] = field(default_factory=deque)  # shown ended jobs, oldest first

    def job_counts(self) -> tuple[int, int, int]:
        """(done, failed, total) over every job seen, shown or forgotten."""
        done = sum(1 for j in self.jobs.values() if j.status == "done") + self.forgotten["done"]
        failed = sum(1 for j in self.jobs.values() if j.status == "failed") + self.forgotten["failed"]
        return done, failed, len(self.jobs) + self.forgotten["done"] + self.forgotten["failed"]

    def _ended_job(self, job: JobView) -> None:
        """A job ended: past SHOWN_ENDED ended jobs, the oldest go with their Gantt bars (the
        console runs for months; the log has them), a quarter at a time."""
        self._ended.append(job.id)
        if len(self._ended) <= SHOWN_ENDED + SHOWN_ENDED // 4:
            return
        gone = set()
        while len(self._ended) > SHOWN_ENDED:
            jid = self._ended.popleft()
            view = self.jobs.pop(jid, None)
            if view is not None:
                gone.add(jid)
                self.forgotten["failed" if view.status == "failed" else "done"] += 1
        self.bars = [b for b in self.bars if b.job not in gone]

    @classmethod
    def for_site(cls, site: Site, time_scale: float = 1.0) -> "SiteState":
        state = cls(site.name, time_scale)
        for node in site.robot_nodes:
            state.robots[node.id] = RobotView(node.id, driver=node.robot.driver if node.robot else "",
                                              threshold_mv=node.battery_threshold_mv,
                                              deferred=node.id in site.deferred)
        state.nominal = {t.id: t.duration_s for t in site.tasks.values()}
        return state

    def copy(self) -> "SiteState":
        return copy.deepcopy(self)

    def robot(self, rid: str) -> RobotView:
        view = self.robots.get(rid)
        if view is None:
            view = self.robots[rid] = RobotView(rid)
        return view

    def task_progress(self, r: RobotView, now: float) -> float | None:
        """How far the running task is, against its nominal duration (capped below 1)."""
        if r.task is None or r.task_started is None:
            return None
        nominal = (r.nominal_s or self.nominal.get(r.task, 0.0)) * self.time_scale
        return min(0.99, max(0.0, (now - r.task_started) / nominal)) if nominal > 0 else None

    def apply(self, rec: Record) -> None:
        """Fold one record into the state (unknown kinds are kept in the event list only)."""
        kind = str(rec.get("kind", ""))
        ts = float(rec.get("ts", 0.0) or 0.0)
        self.records += 1
        if kind not in LIVE_KINDS:
            self.events.append(rec)
            if ts and (self.t0 is None or ts < self.t0):
                self.t0 = ts
        self.last_ts = max(self.last_ts, ts)
        handler = getattr(self, f"_on_{kind}", None)
        if handler is not None:
            try:
                handler(rec, ts)
            except (KeyError, TypeError, ValueError, AttributeError):
                pass  # a malformed record must not stop the console; it stays in the event list

    # -- log records -----------------------------------------------------------------------------
    def _on_job_submitted(self, rec: Record, ts: float) -> None:
        jid = str(rec["job"])
        seqs = [list(s) for s in rec.get("sequences", [rec.get("tasks", [])])]
        self.jobs[jid] = JobView(jid, steps(seqs), seqs, submitted=ts)

    def _job(self, jid: str) -> JobView:
        job = self.jobs.get(jid)
        if job is None:
            job = self.jobs[jid] = JobView(jid)
        return job

    def _on_agent_released(self, rec: Record, ts: float) -> None:
        aid = str(rec["agent"])
        self.agents[aid] = AgentView(aid, str(rec.get("job", "")), list(rec.get("tasks", [])),
                                     list(rec.get("resources", [])), epoch=int(rec.get("epoch", 0) or 0),
                                     sets=str(rec.get("sets", "")))
        for res in rec.get("resources", []):
            self.held[str(res)] = aid
        job = self._job(str(rec.get("job", "")))
        if job.status == "queued":
            job.status = "running"

    def _on_sequence_released(self, rec: Record, ts: float) -> None:
        aid = str(rec["agent"])
        self.agents[aid] = AgentView(aid, job="", tasks=[f"v{rec.get('version', '?')}"], kind="sequence")

    def _on_agent_hop(self, rec: Record, ts: float) -> None:
        self.hops += 1
        aid = str(rec["agent"])
        agent = self.agents.get(aid)
        if agent is None:
            return  # an agent released before we attached: its next record names it
        agent.hops += 1
        agent.at = str(rec["dst"])
        agent.resident = False

    def _on_sequence_done(self, rec: Record, ts: float) -> None:
        self.agents.pop(str(rec.get("agent", "")), None)

    def _on_task_start(self, rec: Record, ts: float) -> None:
        rid, job, task = str(rec["robot"]), str(rec["job"]), str(rec["task"])
        r = self.robot(rid)
        r.task, r.task_job, r.task_started, r.busy = task, job, ts, True
        r.job, r.state = job, f"S^{task}"  # the state its agent serves
        self.bars.append(Bar(rid, job, task, ts))
        agent = self.agents.get(str(rec.get("agent", "")))
        if agent is not None:
            agent.at, agent.resident = rid, True
        j = self._job(job)
        j.status = "running" if j.status == "queued" else j.status
        if step(task, rec.get("seq")) not in j.running:
            j.running.append(step(task, rec.get("seq")))

    def _on_task_end(self, rec: Record, ts: float) -> None:
        rid, job, task = str(rec["robot"]), str(rec["job"]), str(rec["task"])
        r = self.robot(rid)
        if r.task == task:
            r.task, r.task_started = None, None
        r.tasks_done += 1
        for bar in reversed(self.bars):
            if bar.robot == rid and bar.task == task and bar.job == job and bar.end is None:
                bar.end, bar.ok = ts, bool(rec.get("ok", True))
                break
        r.busy = False
        agent = self.agents.get(str(rec.get("agent", "")))
        if agent is not None:
            agent.resident = False
            if agent.sets and (not agent.tasks or agent.tasks[-1] == task):
                free = agent.sets == "S1*" or not rec.get("ok", True)
                r.state = "S1*" if free else agent.sets.split("@", 1)[0]
                r.job = None if free else job
        j, label = self._job(job), step(task, rec.get("seq"))
        if label in j.running:
            j.running.remove(label)
        if rec.get("ok", True) and label not in j.done:
            j.done.append(label)

    def _on_agent_returned(self, rec: Record, ts: float) -> None:
        aid = str(rec["agent"])
        self.agents.pop(aid, None)
        self.agents_returned += 1
        for res in [r for r, holder in self.held.items() if holder == aid]:
            del self.held[res]

    def _on_resource_released(self, rec: Record, ts: float) -> None:
        aid = str(rec.get("agent", ""))
        for res in rec.get("resources", []):
            if self.held.get(str(res)) == aid:
                del self.held[str(res)]

    def _on_job_done(self, rec: Record, ts: float) -> None:
        job = self._job(str(rec["job"]))
        first = job.ended is None
        job.status, job.ended = "done", ts
        if first:
            self._ended_job(job)

    def _on_job_failed(self, rec: Record, ts: float) -> None:
        job = self._job(str(rec["job"]))
        first = job.ended is None
        job.status, job.ended, job.reason = "failed", ts, str(rec.get("reason", ""))
        for aid in [a.id for a in self.agents.values() if a.job == job.id and not a.resident]:
            self.agents.pop(aid, None)
        if first:
            self._ended_job(job)

    def _on_task_skipped(self, rec: Record, ts: float) -> None:
        job = self._job(str(rec["job"]))
        label = step(str(rec["task"]), rec.get("seq"))
        if label not in job.skipped:
            job.skipped.append(label)

    def _on_job_replanned(self, rec: Record, ts: float) -> None:
        if "sequences" in rec:
            job = self._job(str(rec["job"]))
            job.sequences = [list(s) for s in rec["sequences"]]
            seen = list(job.done)
            job.tasks = seen + [t for t in steps(job.sequences) if t not in seen]

    def _on_robot_joined(self, rec: Record, ts: float) -> None:
        r = self.robot(str(rec["robot"]))
        r.in_pool, r.left_reason, r.host_up = True, None, True

    def _on_robot_left(self, rec: Record, ts: float) -> None:
        r = self.robot(str(rec["robot"]))
        r.in_pool, r.left_reason = False, str(rec.get("reason", ""))

    def _on_sequence_edit(self, rec: Record, ts: float) -> None:
        self.stdb_version = max(self.stdb_version, int(rec.get("version", 0)))
        self.edits.append(f"v{rec.get('version')}: {rec.get('text') or rec.get('edit')}")

    def _on_sequence_updated(self, rec: Record, ts: float) -> None:
        r = self.robot(str(rec["robot"]))
        r.stdb_version = max(r.stdb_version, int(rec.get("version", 0)))

    def _on_resources_held(self, rec: Record, ts: float) -> None:
        robot = str(rec["robot"])
        hold = {k: rec.get(k) for k in ("robot", "job", "agent", "resources", "reason", "cause", "task")}
        hold["since"] = rec.get("since", ts)
        self.holds.setdefault(robot, []).append(hold)
        self.robot(robot).in_pool = False

    def _on_resources_cleared(self, rec: Record, ts: float) -> None:
        self.holds.pop(str(rec["robot"]), None)

    def _on_robot_lost(self, rec: Record, ts: float) -> None:
        r = self.robot(str(rec["robot"]))
        r.lost, r.in_pool = True, False

    def _on_robot_reconnected(self, rec: Record, ts: float) -> None:
        self.robot(str(rec["robot"])).lost = False

    _on_robot_resumed = _on_robot_reconnected

    def _on_link_lost(self, rec: Record, ts: float) -> None:
        r = self.robot(str(rec["robot"]))
        r.link, r.link_since = "lost", ts

    def _on_link_restored(self, rec: Record, ts: float) -> None:
        r = self.robot(str(rec["robot"]))
        r.link, r.link_since = "ok", ts

    def _on_distributor_paused(self, rec: Record, ts: float) -> None:
        self.paused = True

    def _on_distributor_resumed(self, rec: Record, ts: float) -> None:
        self.paused = False

    # -- live records ----------------------------------------------------------------------------
    def _on_live_node(self, rec: Record, ts: float) -> None:
        node = str(rec["node"])
        (self.nodes_up.add if rec["alive"] else self.nodes_up.discard)(node)
        if node in self.robots:
            self.robots[node].host_up = bool(rec["alive"])

    def _on_live_pool(self, rec: Record, ts: float) -> None:
        self.robot(str(rec["robot"])).in_pool = bool(rec["alive"])

    def _on_live_state(self, rec: Record, ts: float) -> None:
        r = self.robot(str(rec["robot"]))
        st = rec.get("state")
        if st:
            r.state, r.job = f"S^{st.get('task')}", st.get("job")
        else:
            r.state, r.job = "S1*", None
        r.busy = bool(rec.get("busy", False))
        for name in ("battery_mv", "threshold_mv"):
            if rec.get(name) is not None:
                setattr(r, name, float(rec[name]))
        if rec.get("link"):
            r.link = str(rec["link"])

    def _on_live_telemetry(self, rec: Record, ts: float) -> None:
        if rec.get("sim_time_s") is not None:
            self.sim_time_s = float(rec["sim_time_s"])
        if rec.get("items_packed") is not None:
            self.items_packed = int(rec["items_packed"])
        for rid, t in (rec.get("robots") or {}).items():
            r = self.robot(str(rid))
            if t.get("pose") is not None:
                x, y, h = t["pose"]
                r.pose = (float(x), float(y), float(h))
            for name in ("battery_mv", "threshold_mv"):
                if t.get(name) is not None:
                    setattr(r, name, float(t[name]))
            if t.get("link"):
                r.link = str(t["link"])
            if t.get("driver") and not r.driver:
                r.driver = str(t["driver"])
            if t.get("carrying") is not None:
                r.carrying = bool(t["carrying"])

    def _on_live_status(self, rec: Record, ts: float) -> None:
        """A ``jdist/status`` reply: the pool, the ledger and job states for a late subscriber."""
        st = rec["status"]
        pool = set(st.get("robots", []))
        for rid, r in self.robots.items():
            r.in_pool = rid in pool
        for rid in pool:
            self.robot(rid).in_pool = True
        if "held" in st:
            self.held = {str(k): str(v) for k, v in st["held"].items()}
        if "on_hold" in st:
            self.holds = {str(k): [dict(h) for h in v] for k, v in (st.get("on_hold") or {}).items() if v}
        if "lost_robots" in st:
            lost = set(st.get("lost_robots") or [])
            for rid, r in self.robots.items():
                r.lost = rid in lost
        for rid, info in (st.get("fleet") or {}).items():
            r = self.robot(str(rid))
            if not info.get("pool") and info.get("why"):
                r.left_reason = str(info["why"])
            if info.get("link"):
                r.link = str(info["link"])
            if info.get("battery_mv") is not None:
                r.battery_mv = float(info["battery_mv"])
        for jid, status in st.get("jobs", {}).items():
            job = self._job(str(jid))
            if status in ("done", "failed") and job.status not in ("done", "failed"):
                job.status = str(status)
        for jid, plans in st.get("plans", {}).items():
            job = self._job(str(jid))
            if not job.sequences:
                job.sequences = [list(p) for p in plans]
                job.tasks = steps(job.sequences)
        self.stdb_version = max(self.stdb_version, int(st.get("stdb_version", 0) or 0))
        if "paused" in st:
            self.paused = bool(st["paused"])


# -- the stream -------------------------------------------------------------------------------------
class Subscription:
    """A late subscriber's view: ``snapshot`` now, then ``async for rec in subscription``."""

    def __init__(self, stream: "SiteStream", snapshot: SiteState) -> None:
        self.snapshot = snapshot
        self._stream = stream
        self._queue: asyncio.Queue[Record | None] = asyncio.Queue()

    def _put(self, rec: Record | None) -> None:
        self._queue.put_nowait(rec)

    def __aiter__(self) -> AsyncIterator[Record]:
        return self

    async def __anext__(self) -> Record:
        rec = await self._queue.get()
        if rec is None:
            raise StopAsyncIteration
        return rec

    def drain_nowait(self, limit: int = 10_000) -> list[Record]:
        """Every record queued so far (for a UI that folds records in batches)."""
        out: list[Record] = []
        while len(out) < limit:
            try:
                rec = self._queue.get_nowait()
            except asyncio.QueueEmpty:
                break
            if rec is None:
                self._queue.put_nowait(None)
                break
            out.append(rec)
        return out

    def close(self) -> None:
        self._stream._subs.discard(self)
        self._put(None)


class SiteStream:
    """Fan-out of one site's records to any number of in-process subscribers."""

    def __init__(self, state: SiteState) -> None:
        self.state = state
        self._subs: set[Subscription] = set()
        self._seen_ids: set[str] = set()
        self._closed = False

    def push(self, rec: Record) -> None:
        """Fold a record into the state and hand it to every subscriber (dupes by ``id`` dropped)."""
        rid = rec.get("id")
        if rid is not None:
            if rid in self._seen_ids:
                return  # the same record re-published on log/** and events/**
            self._seen_ids.add(str(rid))
        self.state.apply(rec)
        for sub in list(self._subs):
            sub._put(rec)

    def subscribe(self) -> Subscription:
        sub = Subscription(self, self.state.copy())
        if self._closed:
            sub._put(None)
        else:
            self._subs.add(sub)
        return sub

    def close(self) -> None:
        self._closed = True
        for sub in list(self._subs):
            sub.close()


# -- the control facade -------------------------------------------------------------------------------
class SiteControl:
    """Operate one site over acknowledged queries (see the module docstring)."""

    read_only = False

    def __init__(self, site: Site, transport: Any, stream: SiteStream, *,
                 start_host: Callable[[str], Any] | None = None, timeout_s: float = 5.0,
                 endpoints: Sequence[str] = ()) -> None:
        self.site = site
        self.endpoints = list(endpoints)
        """The Zenoh endpoints this site is reached on (what `teop fleet --connect` takes)."""
        self.transport = transport
        self.events = stream
        self._start_host = start_host
        self.timeout_s = timeout_s

    @classmethod
    def client(cls, site: Site, transport: Any, *, endpoints: Sequence[str] = ()) -> SiteControl:
        """A control for a command-line client (``teop submit``, ``teop fleet``): no console reads its stream."""
        return cls(site, transport, SiteStream(SiteState.for_site(site, 1.0)), endpoints=endpoints)

    @property
    def mode(self) -> str:
        return "embedded" if self._start_host is not None else "attached"

    async def reach(self, timeout_s: float = REACH_S) -> bool:
        """Wait (at most ``timeout_s``) until this session sees J_Dist's liveliness token: a
        session just opened may not know the route to its queryables yet."""
        deadline = time.monotonic() + timeout_s
        t = self.transport
        while True:
            with contextlib.suppress(TeopError):
                if await t.alive(t.key(wire.ALIVE_JDIST), timeout=min(0.5, timeout_s)):
                    return True
            if time.monotonic() >= deadline:
                return False
            await asyncio.sleep(0.05)

    async def _ask(self, action: str, key: str, payload: Any, *, timeout_s: float | None = None) -> bytes:
        """One acknowledged query to J_Dist, the one retry rule of every operator client: an
        unknown outcome is asked again of the same distributor until ``timeout_s`` (J_Dist
        restarts but never moves, and its submit, edit and orders are safe to repeat)."""
        t = self.transport
        give_up = self.timeout_s if timeout_s is None else timeout_s
        res = await hand_over(t, t.key(key), wire.encode(payload), timeout=min(ASK_S, give_up), give_up_s=give_up)
        if res.ok:
            return res.reply
        if res.delivery is Delivery.REFUSED:
            raise ControlError(action, _reason(res.reason))
        if res.delivery is Delivery.NO_RECEIVER:
            raise ControlError(action, f"no Job Distributor answers on site {self.site.prefix} "
                                       "(is `teop jdist` running, and does --connect reach it?)", refused=False)
        raise ControlError(action, f"the Job Distributor of {self.site.prefix} did not answer in {give_up:g} s",
                           refused=False)

    async def _reply(self, action: str, key: str, payload: Any, cls: Any, *, timeout_s: float | None = None) -> Any:
        try:
            return wire.decode(await self._ask(action, key, payload, timeout_s=timeout_s), cls,
                               what=f"answer to {action}", error=TransportError, limit=REPLY_LIMIT)
        except TransportError as exc:
            raise ControlError(action, str(exc), refused=False) from None

    def _robot(self, action: str, robot: str) -> str:
        node = self.site.nodes.get(robot)
        if node is None or node.kind is not NodeKind.ROBOT:
            known = ", ".join(n.id for n in self.site.robot_nodes)
            raise ControlError(action, f"unknown robot {robot!r} (robots: {known})")
        return robot

    async def control(self, op: str, *, timeout_s: float | None = None, **args: Any) -> str:
        """One ``jdist/control`` operation; returns the distributor's one-line ``applied``."""
        if op not in CONTROL_OPS:
            raise ControlError(op, f"unknown operation (one of {', '.join(CONTROL_OPS)})")
        reply = await self._reply(op, wire.JDIST_CONTROL, wire.OperatorOrder(op, **args), wire.ControlReply,
                                  timeout_s=timeout_s)
        applied = reply.applied or f"{op} applied"
        if op in ("pause", "unpause"):
            self.events.push({"ts": time.time(), "kind": LIVE_STATUS, "status": {"paused": op == "pause"}})
        return applied

    async def submit(self, jobs: Sequence[Record], *, source: str = "console", timeout_s: float | None = None
                     ) -> list[str]:
        """Submit job tables (as in a jobs file's ``[[jobs]]``); returns the accepted ids."""
        if not jobs:
            raise ControlError("submit", "no jobs to submit")
        reply = await self._reply("submit", wire.JDIST_SUBMIT, wire.Submission(list(jobs), source),
                                  wire.SubmitReply, timeout_s=timeout_s)
        return list(reply.accepted)

    async def submit_file(self, path: str | Path) -> list[str]:
        try:
            load_jobs(path, self.site)  # one-line errors naming the file, before anything is sent
            tables = read_toml(path).get("jobs", [])
        except ConfigError as exc:
            raise ControlError("submit", str(exc)) from None
        return await self.submit(tables, source=str(path))

    async def edit(self, edit: Edit) -> int:
        """Insert, delete, move or replace a task on the fly; returns the new sequence version."""
        reply = await self._reply(edit.describe(), wire.JDIST_EDIT, edit.to_json(), wire.EditReply)
        return int(reply.version)

    async def drain(self, robot: str) -> str:
        return await self.control("drain", robot=self._robot("drain", robot))

    async def resume(self, robot: str) -> str:
        return await self.control("resume", robot=self._robot("resume", robot))

    async def clear(self, robot: str, then: str | None = None) -> str:
        """Release what a robot holds (a failed task, or lost during one) and resume it
        (``teop fleet clear``); ``then`` says what happens to the held task (fail, rerun, restart)."""
        return await self.control("clear", robot=self._robot("clear", robot), by=f"{operator_name()} (console)",
                                  then=then)

    def clear_command(self, robot: str) -> str:
        """The shell command that clears ``robot`` from another terminal."""
        return clear_command(robot, self.site.path, self.endpoints)

    async def cancel(self, job: str) -> str:
        return await self.control("cancel", job=job)

    async def set_threshold(self, robot: str, mv: float) -> str:
        if not mv >= 0:
            raise ControlError("threshold", f"{mv} mV: a battery threshold is >= 0")
        return await self.control("threshold", robot=self._robot("threshold", robot), mv=float(mv))

    async def pause(self) -> str:
        return await self.control("pause")

    async def unpause(self) -> str:
        return await self.control("unpause")

    async def status(self, *, timeout_s: float | None = None) -> Record:
        return dict(await self._reply("status", wire.JDIST_STATUS, {}, wire.Status, timeout_s=timeout_s))

    async def fleet_status(self, *, timeout_s: float | None = None) -> Record:
        """The status as ``teop fleet status`` asks for it (the ``status`` order on ``jdist/control``)."""
        return dict(await self._reply("status", wire.JDIST_CONTROL, wire.OperatorOrder("status"), wire.Status,
                                      timeout_s=timeout_s))

    async def start_host(self, robot: str) -> str:
        """Start a robot's host (a robot joining); only a site run on this machine can."""
        self._robot("start", robot)
        if self._start_host is None:
            raise ControlError("start", f"attached to a remote site: run `teop host SITE.toml --node {robot} "
                                        "--connect ...` on the robot's PC")
        try:
            await self._start_host(robot)
        except TeopError as exc:
            raise ControlError("start", str(exc)) from None
        return f"host of {robot} started"


def _reason(text: str) -> str:
    return text.removeprefix("refused: ").strip() or "refused"


def _live(d: dict[str, Any], kind: str, **fields: Any) -> Record:
    """A beacon or telemetry as a live record: its kind, time and id are ours, never the payload's
    (a beacon saying ``kind: job_done`` is still a beacon)."""
    return {**{k: v for k, v in d.items() if k != "id"}, **fields, "ts": time.time(), "kind": kind}


def _listen(transport: Any, stream: SiteStream, *, events: bool = True) -> None:
    """Feed ``stream`` from a site's bus: events (unless the run's own log feeds them),
    liveliness, beacons and telemetry."""

    def on_event(_key: str, payload: bytes) -> None:
        for rec in records_of(payload):  # one batch of the log's a message
            if "kind" in rec:
                stream.push(rec)

    def on_node(key: str, alive: bool) -> None:
        stream.push({"ts": time.time(), "kind": LIVE_NODE, "node": key.rsplit("/", 1)[-1], "alive": alive})

    def on_pool(key: str, alive: bool) -> None:
        stream.push({"ts": time.time(), "kind": LIVE_POOL, "robot": key.rsplit("/", 1)[-1], "alive": alive})

    def on_beacon(_key: str, payload: bytes) -> None:
        try:
            d = wire.decode(payload, Record, what="beacon")
            stream.push(_live(d, LIVE_STATE, robot=str(d["robot"])))
        except (TeopError, KeyError, TypeError):
            return

    def on_telemetry(_key: str, payload: bytes) -> None:
        try:
            d = wire.decode(payload, Record, what="telemetry")
        except TeopError:
            return
        stream.push(_live(d, LIVE_TELEMETRY))

    t = transport
    if events:
        t.subscribe(t.key(wire.EVENTS_ALL), on_event)
        t.subscribe(t.key(wire.LOG_ALL), on_event)
    t.subscribe(t.key(wire.BEACONS), on_beacon)
    t.subscribe(t.key(wire.TELEMETRY_ALL), on_telemetry)
    t.watch_tokens(t.key(wire.ALIVE_NODES), on_node)
    t.watch_tokens(t.key(wire.ALIVE_ROBOTS), on_pool)


async def _catch_up(control: SiteControl) -> None:
    """What a late subscriber cannot have seen: robot states and the distributor's status."""
    t = control.transport
    with contextlib.suppress(TeopError):
        for _key, payload in await t.gather(t.key(wire.BEACONS), timeout=1.0):
            with contextlib.suppress(TeopError, KeyError, TypeError):
                d = wire.decode(payload, Record, what="beacon")
                control.events.push(_live(d, LIVE_STATE, robot=str(d["robot"])))
    with contextlib.suppress(ControlError):
        control.events.push({"ts": time.time(), "kind": LIVE_STATUS, "status": await control.status()})


def _local_hosts(run: Any) -> list[Any]:
    hosts = []
    for node in run.site.robot_nodes:
        with contextlib.suppress(RunError):
            hosts.append(run.host(node.id))
    return hosts


# -- back ends -----------------------------------------------------------------------------------------
@contextlib.asynccontextmanager
async def open_embedded(site: Site, *, events_path: Path | None, time_scale: float = 1.0,
                        port: int | None = None, submit_site_jobs: bool = True
                        ) -> AsyncIterator[tuple[SiteControl, Any]]:
    """Run ``site`` here (router, log, J_Dist, hosts, world); yields (control, run).

    Control goes through the run's Zenoh router exactly as an attached console's would;
    records come from the run's own event log (all of them, in its order), liveliness,
    beacons and telemetry from the bus as for an attached console."""
    security = embedded_security(site)  # a secured site: the console is one more guarded session
    async with SiteRun(site, events_path=events_path, time_scale=time_scale, port=port,
                       security=security) as run:
        assert run.log is not None and run.distributor is not None
        stream = SiteStream(SiteState.for_site(site, time_scale))
        transport = (await security.open_transport("operator", connect=[run.endpoint]) if security is not None
                     else await Transport.open(site.prefix, connect=[run.endpoint]))
        tasks: list[asyncio.Task] = []
        script: Any = None
        try:
            # The run's log is the complete, ordered record: replay it, then follow it (no await
            # in between, so no record falls between the two).
            for rec in list(run.log.records):
                stream.push(rec)
            run.log.on_event(stream.push)
            _listen(transport, stream, events=False)
            control = SiteControl(site, transport, stream, start_host=run.start_host, endpoints=[run.endpoint])
            tasks.append(asyncio.ensure_future(publish_telemetry(  # a site session speaks for its robots
                run.distributor.transport, lambda: _local_hosts(run), run.world)))
            await _catch_up(control)
            if site.script:  # the site's [[script]] runs as under `teop run`
                script = Script(run)
            if submit_site_jobs and site.jobs:
                run.distributor.submit(site.jobs)
            yield control, run
        finally:
            if script is not None:
                with contextlib.suppress(asyncio.TimeoutError, asyncio.CancelledError):
                    await asyncio.wait_for(script.finish(), 0.5)  # steps still waiting are dropped
            for task in tasks:
                task.cancel()
            stream.close()
            await transport.close()


@contextlib.asynccontextmanager
async def open_remote(site: Site, connect: Sequence[str], *, time_scale: float = 1.0
                      ) -> AsyncIterator[SiteControl]:
    """Attach to a site running elsewhere (``teop jdist`` / ``teop host`` processes)."""
    transport = await open_site_transport(site, "operator", connect=list(connect))
    stream = SiteStream(SiteState.for_site(site, time_scale))
    try:
        _listen(transport, stream)
        control = SiteControl(site, transport, stream, endpoints=list(connect))
        await control.reach()
        await _catch_up(control)
        yield control
    finally:
        stream.close()
        await transport.close()


class ReplayControl(SiteControl):
    """A finished run's log, shown read-only: every action is refused."""

    read_only = True

    def __init__(self, site: Site, stream: SiteStream, path: Path) -> None:
        super().__init__(site, None, stream)
        self.path = path

    @property
    def mode(self) -> str:
        return "replay"

    async def _ask(self, action: str, key: str, payload: Any, *, timeout_s: float | None = None) -> bytes:
        raise ControlError(action, f"replay of {self.path} is read-only")

    async def start_host(self, robot: str) -> str:
        raise ControlError("start", f"replay of {self.path} is read-only")


def open_replay(site: Site, path: str | Path, *, time_scale: float = 1.0) -> ReplayControl:
    """A console over a finished log: the state at the log's end."""
    path = Path(path)
    if not path.is_file():
        raise ConfigError(str(path), "", "no such file")
    records, problems = read_log(path)
    if problems and not records:
        raise ConfigError(str(path), "", problems[0])
    stream = SiteStream(SiteState.for_site(site, time_scale))
    for rec in records:
        rec.pop("_line", None)
        stream.push(rec)
    stream.close()
    return ReplayControl(site, stream, path)
