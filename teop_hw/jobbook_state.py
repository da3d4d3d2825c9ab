"""The job book's state: plans, holds, ended jobs and the primitives every decision uses.

:class:`BookCore` holds what a distributor knows (jobs, ledger, release queues, admission,
holds, standing orders) and the small moves on it (queue an agent, end a sequence, fail or
finish a job, compact an ended one). The decisions built on it are in :mod:`jobbook_plans`
(release, plan surgery, wound-wait), :mod:`jobbook_faults` (holds, lost robots, re-issue)
and :mod:`jobbook` (submission, returns, edits). Synchronous, no I/O: what it decides leaves
through :class:`Effects`.
"""

from __future__ import annotations

import hashlib
import json
from collections import OrderedDict
from dataclasses import dataclass, field
from typing import Any, Iterator, Mapping, Protocol, Sequence

from . import protocol as wire
from .agent import MobileAgent
from .ledger import Key, ReleaseQueues, ResourceLedger
from .model import Job, Site, Task
from .sequence import StateTransitionDB
from .standing_orders import StandingOrders


class Effects(Protocol):
    """What the book's decisions do outside it (the distributor sends them over Zenoh)."""

    def emit(self, kind: str, **fields: Any) -> None: ...

    def send(self, agent: MobileAgent, entries: Sequence[str] | None) -> None: ...

    def orders_changed(self) -> None:
        """The standing orders (:attr:`BookCore.orders`) changed: publish them."""

    def new_version(self, version: int) -> None: ...

    def take_out(self, robot: str, reason: str) -> None:
        """A robot must leave the pool (a failed task holds its zone): drain it."""


@dataclass
class SeqPlan:
    """The current plan for one sequence of a running job."""

    tasks: list[str]
    pos: dict[str, float]
    done: set[str] = field(default_factory=set)
    ran: list[str] = field(default_factory=list)  # done tasks, in the order they ran
    agent_of: dict[str, str] = field(default_factory=dict)
    finished: bool = False

    def left(self) -> list[str]:
        return [t for t in self.tasks if t not in self.done]


@dataclass
class Hold:
    """What a robot may still stand in, kept held until it is safe: after a task failed on a
    live robot (``cause = "failed"``), or after the robot was lost during a task or with its
    next agent booked (``cause = "lost"``). Nobody else gets those resources and the robot is
    out of service until an operator clears it, or (lost only) it comes back and carries on."""

    robot: str
    job: str
    agent: str
    resources: list[str]
    reason: str
    cause: str = "failed"
    task: str = ""
    since: float = 0.0  # Unix seconds
    started: bool = True  # lost: False when its booked copy may not have started

    def to_json(self) -> dict[str, Any]:
        return {"robot": self.robot, "job": self.job, "agent": self.agent,
                "resources": list(self.resources), "reason": self.reason, "cause": self.cause,
                "task": self.task, "since": self.since, "started": self.started}

    @classmethod
    def from_json(cls, d: Mapping[str, Any]) -> "Hold":
        return cls(str(d["robot"]), str(d["job"]), str(d["agent"]), [str(r) for r in d["resources"]],
                   str(d["reason"]), str(d.get("cause", "failed")), str(d.get("task", "")),
                   float(d.get("since", 0.0)), bool(d.get("started", True)))


CLEAR_THEN = ("fail", "rerun", "restart")
"""What ``clear`` does with the task a lost robot held: fail its job (the safe default),
re-run it on another robot (idempotent tasks), or have this robot run it again from its start."""


@dataclass
class JobState:
    job: Job
    order: int
    seqs: list[SeqPlan]
    agents: dict[str, MobileAgent] = field(default_factory=dict)
    pending: set[str] = field(default_factory=set)
    out: set[str] = field(default_factory=set)
    returned: set[str] = field(default_factory=set)
    recalled: set[str] = field(default_factory=set)
    robot_of: dict[int, str] = field(default_factory=dict)  # sequence -> robot booked for it
    failed: str | None = None
    finished: bool = False
    digest: str = ""
    """The submission's :func:`submission_digest` (a repeat of it is the same job, not a new one)."""

    def plans(self) -> list[list[str]]:
        return [list(sp.tasks) for sp in self.seqs]





ENDED_MEMORY = 10_000
"""Ended jobs whose id and outcome J_Dist keeps in memory (the newest): a job id is refused
again and its outcome answered in ``status`` for this many; the event log (and ``--state``)
keep every one."""


class Ended(OrderedDict[str, "str | None"]):
    """Ended jobs, id -> failure reason (None: done), bounded by count: the oldest go first.
    ``digests`` keeps their submissions' digests (when known), with the same bound."""

    def __init__(self, limit: int = ENDED_MEMORY) -> None:
        super().__init__()
        self.limit = limit
        self.digests: dict[str, str] = {}

    def __setitem__(self, key: str, value: str | None) -> None:
        super().__setitem__(key, value)
        if len(self) > self.limit:
            old, _ = self.popitem(last=False)
            self.digests.pop(old, None)

    def clear(self) -> None:
        super().clear()
        self.digests.clear()


def submission_digest(job: Job) -> str:
    """What makes two submissions of a job id the same one: its sequences as submitted."""
    raw = json.dumps([list(s) for s in job.sequences], separators=(",", ":")).encode()
    return hashlib.blake2b(raw, digest_size=12).hexdigest()


class BookCore:
    """What one distributor's book knows, and the primitives its decisions share."""

    def __init__(self, site: Site, fx: Effects, inc: str = "") -> None:
        self.site = site
        self.fx = fx
        self.inc = inc
        self.tasks: dict[str, Task] = dict(site.tasks)
        self.db = StateTransitionDB()
        self.ledger = ResourceLedger()
        self.queues = ReleaseQueues(self.ledger)
        self.jobs: dict[str, JobState] = {}
        """Jobs not yet compacted: running, or ended with agents still out."""
        self.ended: Ended = Ended()
        """Jobs ended and compacted out of memory: id -> failure reason (None: done), the newest
        ENDED_MEMORY of them."""
        self.active: set[tuple[str, int]] = set()
        self.robots: set[str] = set()
        self.paused = False
        self.handoff = frozenset(r.id for r in site.resources.values() if r.handoff)
        self.next_order = 0
        self.dirty: set[str] = set()
        """Jobs changed since the state store last saved them."""
        self._arrival = 0
        self._arrived: dict[str, int] = {}
        self.holds: dict[str, list[Hold]] = {}
        """Robot -> what its failed tasks keep held until :meth:`clear` (out of service meanwhile)."""
        self.orders = StandingOrders()
        """Cancelled jobs, recalled agents and fences the hosts act on."""

    def state_of(self, job_id: str) -> str | None:
        js = self.jobs.get(job_id)
        if js is not None:
            return "failed" if js.failed else "done" if js.finished else "running"
        if job_id in self.ended:
            return "failed" if self.ended[job_id] else "done"
        return None

    def known(self, job_id: str) -> bool:
        return job_id in self.jobs or job_id in self.ended

    def known_ids(self) -> Iterator[str]:
        """Every job id taken: ended (the newest ENDED_MEMORY) and in the book."""
        yield from self.ended
        yield from self.jobs

    def repeats(self, job: Job) -> bool:
        """``job`` was submitted before under its id, with the same content (a retried submit)."""
        js = self.jobs.get(job.id)
        digest = js.digest if js is not None else self.ended.digests.get(job.id, "")
        return bool(digest) and digest == submission_digest(job)

    def unfinished(self) -> list[str]:
        return [jid for jid, js in self.jobs.items() if not js.finished]

    def agents_out(self) -> set[str]:
        """Agents released and not yet back (or written off)."""
        return {a for js in self.jobs.values() for a in js.out}

    def out_agents(self) -> Iterator[tuple[JobState, MobileAgent]]:
        for js in self.jobs.values():
            for aid in sorted(js.out):
                yield js, js.agents[aid]

    def waiting(self, limit: int | None = None) -> list[str]:
        return self.queues.waiting(limit)

    def in_service(self) -> int:
        """Robots in the pool that may take work (not held out of service after a failed task)."""
        return len(self.robots) - sum(1 for r in self.holds if r in self.robots)

    def stakes(self) -> set[str]:
        """Robots booked for a sequence in progress."""
        out = set()
        for j, s in self.active:
            js = self.jobs.get(j)
            robot = js.robot_of.get(s) if js is not None else None
            if robot is not None and not js.finished and not js.seqs[s].finished:  # type: ignore[union-attr]
                out.add(robot)
        return out

    def current(self, aid: str, inc: str, epoch: int) -> tuple[JobState, MobileAgent] | None:
        """The job and agent if (aid, inc, epoch) is the copy now out, else None."""
        if inc != self.inc:
            return None
        js = self.jobs.get(aid.split(":", 1)[0])
        if js is None or aid not in js.out:
            return None
        agent = js.agents[aid]
        return (js, agent) if agent.epoch == epoch else None

    @staticmethod
    def plan_for(js: JobState, agent: MobileAgent) -> list[str]:
        """The plan an agent carries: a robot it books from S1* takes the sequence from
        there (a sequence moved to a new robot has tasks done elsewhere already)."""
        sp = js.seqs[agent.seq]
        return sp.left() if agent.serves.free else list(sp.tasks)

    def _key(self, js: JobState, agent: MobileAgent) -> Key:
        return (js.order, agent.seq, js.seqs[agent.seq].pos.get(agent.task_ids[0], 0.0), self._arrived[agent.id])

    def _head(self, agent: MobileAgent) -> bool:
        """Would book a robot: serves S1* for a sequence not in progress (a re-issued agent
        that books a new robot for a started sequence has its slot already)."""
        return agent.serves.free and (agent.job, agent.seq) not in self.active

    def _queue(self, js: JobState, agent: MobileAgent) -> None:
        agent.inc = self.inc
        base, n = agent.id, 1
        while agent.id in js.agents:  # a task deleted and inserted again gets a fresh agent
            n += 1
            agent.id = f"{base}#{n}"
        js.agents[agent.id] = agent
        js.pending.add(agent.id)
        for t in agent.task_ids:
            js.seqs[agent.seq].agent_of[t] = agent.id
        self._arrival += 1
        self._arrived[agent.id] = self._arrival
        self.queues.add(agent.id, self._key(js, agent), agent.resources, self._head(agent))
        self.dirty.add(js.job.id)

    def _unqueue(self, js: JobState, aid: str) -> None:
        js.pending.discard(aid)
        self.queues.remove(aid)
        self._arrived.pop(aid, None)

    def _sync(self, js: JobState) -> None:
        """Plans, tasks or admission of this job's waiting agents changed: their places in
        the queues follow (bounded by the job's size, not the backlog)."""
        for aid in js.pending:
            agent = js.agents[aid]
            self.queues.update(aid, self._key(js, agent), agent.resources, self._head(agent))
        self.dirty.add(js.job.id)

    def restore_waiting(self, js: JobState) -> None:
        """Put a restored job's waiting agents back in the queues (state store)."""
        for aid in sorted(js.pending):
            self._arrival += 1
            self._arrived[aid] = self._arrival
            agent = js.agents[aid]
            self.queues.add(aid, self._key(js, agent), agent.resources, self._head(agent))

    def _end_sequence(self, js: JobState, s: int) -> None:
        js.seqs[s].finished = True
        self.active.discard((js.job.id, s))
        self.dirty.add(js.job.id)

    def _fail(self, js: JobState, reason: str) -> None:
        js.failed = reason
        for aid in list(js.pending):
            self._unqueue(js, aid)
        for s in range(len(js.seqs)):
            self.active.discard((js.job.id, s))
        self.orders.cancel(js.job.id)
        self.fx.orders_changed()
        self.fx.emit("job_failed", job=js.job.id, reason=reason)
        js.finished = True
        self.dirty.add(js.job.id)
        self._compact(js)

    def _check_finished(self, js: JobState) -> None:
        if js.failed is None and not js.finished and not js.out and not js.pending \
                and all(sp.finished or not sp.left() for sp in js.seqs):
            js.finished = True
            for s in range(len(js.seqs)):
                self._end_sequence(js, s)
            self.fx.emit("job_done", job=js.job.id)
        self._compact(js)

    def _compact(self, js: JobState) -> None:
        """An ended job with nothing out leaves memory; its record is in the event log (and
        the state store), only its id and outcome stay, so it is never submitted twice."""
        if not js.finished or js.out or self.jobs.get(js.job.id) is not js:
            return
        del self.jobs[js.job.id]
        self.ended[js.job.id] = js.failed
        if js.digest:
            self.ended.digests[js.job.id] = js.digest
        self.dirty.add(js.job.id)
        for aid in js.pending:
            self.queues.remove(aid)
            self._arrived.pop(aid, None)
        self.orders.forget(js.job.id, js.agents, js.robot_of.values())  # orders only it needed go

    def claimed(self, js: JobState, agent: MobileAgent, robot: str) -> None:
        js.robot_of[agent.seq] = robot
        self.dirty.add(js.job.id)

    def _held_current(self, h: Hold) -> tuple[JobState, MobileAgent] | None:
        """The job and agent a hold keeps, if that agent is still out as it was held."""
        js = self.jobs.get(h.job)
        if js is None or h.agent not in js.out:
            return None
        return js, js.agents[h.agent]

    def held_agents(self) -> set[str]:
        """Agents kept by a hold: they cannot come home and are never re-issued by an audit."""
        return {h.agent for hs in self.holds.values() for h in hs}


    # -- standing orders ----------------------------------------------------------------------------
    def recall(self, aid: str) -> None:
        self.orders.recall(aid)
        self.fx.orders_changed()

    def fence(self, aid: str, epoch: int) -> None:
        """Copies of ``aid`` below ``epoch`` are stale everywhere from now on."""
        self.orders.fence(aid, self.inc, epoch)
        self.fx.orders_changed()

    def control_state(self) -> wire.ControlState:
        """The standing orders as hosts get them."""
        return self.orders.state(self.inc, self.unfinished())

    def robot_seen(self, robot: str, job: str | None) -> None:
        """A lease renewal showed ``robot`` in a state of ``job`` (None: free)."""
        self.orders.robot_seen(robot, job)


__all__ = ["CLEAR_THEN", "ENDED_MEMORY", "BookCore", "Effects", "Ended", "Hold", "JobState", "SeqPlan",
           "submission_digest"]
