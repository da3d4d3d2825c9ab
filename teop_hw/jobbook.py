"""The job book: J_Dist's decisions, as a synchronous state machine with no network in it.

It holds every running job's plan (the one source of truth: :attr:`SeqPlan.tasks`; an agent
gets a copy when it is released), the agents packed for it (:mod:`packing`), the ledger and
the release queues (:mod:`ledger`), and decides:

* release: which waiting agents go now (resources free, first come first served,
  admission for agents that book a robot);
* return: an agent came home; its resources go back and its outcome is reconciled with
  the plan (the robot decided its next task from its own database; its order is the order);
* edits: every edit is checked against every job in flight before it is applied, then each
  plan is replanned (a sequence not started yet is packed again from its new plan);
* faults: a job fails once, with a reason; a lost robot's work is re-issued or written off;
  a task that failed on a live robot keeps its resources held and the robot out of service
  until an operator clears it (``on_task_failure = "hold"``, :meth:`JobBook.clear`).

What it decides reaches the world only through :class:`Effects` (events, agents sent,
recalls, fences, cancels, a new database version), which :class:`~teop_hw.distributor.
JobDistributor` wires to Zenoh. Tests drive it directly.

Deadlock. Circular wait cannot arise: jobs are DAGs (Kahn's algorithm at load) and all
agents acquire resources in one global order (submission order). Hold-and-wait remains: a
robot booked for job J holds itself while it waits for J's next agent, and a roaming agent
holds its resources while it looks for a robot. If every robot were booked by sequences
whose next agents wait behind a sequence that has no robot, nothing could move. The book
avoids that with admission control: a sequence's first agent (the one that books a robot)
is released only while the number of sequences in progress is below the number of robots
in the pool, and admission slots are handed out in the same first-come order. Every
started sequence therefore has a robot, and the earliest unfinished job always progresses.
Edits can break the one order (a task moved or inserted before an agent that already holds
what it needs, and may wait for it): wound-wait recalls that younger holder and queues it
again behind (:meth:`JobBook._wound`).
"""

from __future__ import annotations

import time
from collections import OrderedDict
from dataclasses import dataclass, field
from typing import Any, Callable, Iterable, Iterator, Mapping, Protocol, Sequence

from .agent import RETURNING, ROAMING, MobileAgent
from .errors import AgentRejected, ConfigError
from .ledger import Key, ReleaseQueues, ResourceLedger
from .model import FREE, Job, RobotState, Site, Task
from .packing import carry, pack_job, pack_sequence
from .programs import parse_program
from .sequence import Edit, EditError, StateTransitionDB, apply_edits


class Effects(Protocol):
    """What the book's decisions do outside it (the distributor sends them over Zenoh)."""

    def emit(self, kind: str, **fields: Any) -> None: ...

    def send(self, agent: MobileAgent, entries: Sequence[str] | None) -> None: ...

    def recall(self, agent_id: str) -> None: ...

    def fence(self, agent_id: str, epoch: int) -> None: ...

    def cancelled(self, job_id: str) -> None: ...

    def new_version(self, version: int) -> None: ...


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

    def plans(self) -> list[list[str]]:
        return [list(sp.tasks) for sp in self.seqs]


def task_from_edit(edit: Edit, base: Task | None, resources_known: Iterable[str]) -> Task | None:
    """The task definition an insert or replace brings (None: it brings none); EditError if
    it is not a valid task."""
    if edit.kind not in ("insert", "replace") or (edit.program is None and edit.resources is None
                                                  and edit.duration_s is None and base is not None):
        return None
    program = base.program if base else ()
    if edit.program is not None:
        parsed, sub, reason = parse_program(list(edit.program))
        if parsed is None:
            raise EditError(f"{edit.kind} {edit.task}: program{sub}: {reason}")
        program = parsed
    resources = frozenset(edit.resources) if edit.resources is not None else (
        base.resources if base else frozenset())
    if not resources:
        raise EditError(f"{edit.kind} {edit.task}: a task must hold at least one resource")
    known = set(resources_known)
    unknown = sorted(r for r in resources if r not in known)
    if unknown:
        raise EditError(f"{edit.kind} {edit.task}: unknown resource {unknown[0]!r}")
    duration = edit.duration_s if edit.duration_s is not None else (base.duration_s if base else 1.0)
    if not duration > 0:
        raise EditError(f"{edit.kind} {edit.task}: duration_s must be > 0")
    return Task(edit.task, resources, program, duration,
                base.description if base else "", base.idempotent if base else False)


ENDED_MEMORY = 10_000
"""Ended jobs whose id and outcome J_Dist keeps in memory (the newest): a job id is refused
again and its outcome answered in ``status`` for this many; the event log (and ``--state``)
keep every one."""


class Ended(OrderedDict[str, "str | None"]):
    """Ended jobs, id -> failure reason (None: done), bounded by count: the oldest go first."""

    def __init__(self, limit: int = ENDED_MEMORY) -> None:
        super().__init__()
        self.limit = limit

    def __setitem__(self, key: str, value: str | None) -> None:
        super().__setitem__(key, value)
        if len(self) > self.limit:
            self.popitem(last=False)


class JobBook:
    """Plans, agents, ledger and admission of one distributor; every decision synchronous."""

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
        self.take_out: Callable[[str, str], None] = lambda robot, reason: None
        """Called when a robot must leave the pool (a failed task holds its zone): the distributor drains it."""
        self.forget: Callable[[JobState], None] = lambda js: None
        """Called when an ended job leaves memory: standing orders only it needed can go."""

    # -- queries ----------------------------------------------------------------------------------
    def state_of(self, job_id: str) -> str | None:
        js = self.jobs.get(job_id)
        if js is not None:
            return "failed" if js.failed else "done" if js.finished else "running"
        if job_id in self.ended:
            return "failed" if self.ended[job_id] else "done"
        return None

    def known(self, job_id: str) -> bool:
        return job_id in self.jobs or job_id in self.ended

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

    # -- the fleet --------------------------------------------------------------------------------
    def robot_joined(self, robot: str) -> None:
        self.robots.add(robot)
        self.try_release()

    def robot_left(self, robot: str) -> None:
        self.robots.discard(robot)
        self.try_release()

    def pause(self, paused: bool) -> None:
        self.paused = paused
        if not paused:
            self.try_release()

    # -- submission -------------------------------------------------------------------------------
    def check_submission(self, jobs: Sequence[Job], source: str = "<submit>") -> None:
        """ConfigError for a job that cannot be taken: its id is taken, or it names a task an
        edit has deleted (it would be silently rewritten otherwise)."""
        edits = [e for _, e in self.db.edits]
        seen: set[str] = set()
        for job in jobs:
            if self.known(job.id) or job.id in seen:
                raise ConfigError(source, f"jobs.{job.id}", "a job with this id was already submitted")
            seen.add(job.id)
            for s, seq in enumerate(job.sequences):
                kept = apply_edits(seq, edits)
                gone = [t for t in seq if t not in kept]
                if gone:
                    i = list(seq).index(gone[0])
                    raise ConfigError(source, f"jobs.{job.id}.sequences[{s}][{i}]",
                                      f"task {gone[0]} was deleted by an edit (sequence version "
                                      f"{self.db.version}); leave it out or insert it again")

    def submit(self, jobs: Iterable[Job], source: str = "<submit>", *, release: bool = True) -> list[str]:
        """Accept jobs (already validated); edits made so far apply to them from the start.
        ``release=False``: queue their agents only (J_Dist saves them before any goes)."""
        jobs = list(jobs)
        self.check_submission(jobs, source)
        edits = [e for _, e in self.db.edits]
        accepted = []
        for job in jobs:
            seqs = tuple(tuple(apply_edits(seq, edits)) for seq in job.sequences)
            job = Job(job.id, tuple(s for s in seqs if s))
            js = JobState(job, self.next_order,
                          [SeqPlan(list(seq), {t: float(i) for i, t in enumerate(seq)}) for seq in job.sequences])
            self.next_order += 1
            self.jobs[job.id] = js
            self.dirty.add(job.id)
            self.fx.emit("job_submitted", job=job.id, tasks=job.tasks, sequences=[list(s) for s in job.sequences])
            for agent in pack_job(job, self.tasks, self.site.prefix, handoff=self.handoff,
                                  version=self.db.version):
                self._queue(js, agent)
            accepted.append(job.id)
        if release:
            self.try_release()
        return accepted

    def withdraw(self, job_ids: Iterable[str], next_order: int) -> None:
        """Take back jobs just submitted with ``release=False`` (their save failed): as if
        they had never come."""
        for jid in job_ids:
            js = self.jobs.pop(jid, None)
            if js is None:
                continue
            for aid in list(js.pending):
                self._unqueue(js, aid)
            self.dirty.discard(jid)
        self.next_order = next_order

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

    # -- release ----------------------------------------------------------------------------------
    def try_release(self) -> list[MobileAgent]:
        """Release every agent that may go now; each leaves through ``fx.send``."""
        if self.paused:
            return []
        self._wound()
        released, started = [], []
        for aid in self.queues.ready(self.in_service() - len(self.active)):
            js = self.jobs[aid.split(":", 1)[0]]
            agent = js.agents[aid]
            head = self._head(agent)
            self._arrived.pop(aid, None)
            if head:
                self.active.add((agent.job, agent.seq))
            js.pending.discard(aid)
            js.out.add(aid)
            self.dirty.add(js.job.id)
            agent.plan = self.plan_for(js, agent)
            agent.plan_version = self.db.version
            self.fx.emit("agent_released", agent=agent.id, job=agent.job, tasks=agent.task_ids,
                         resources=agent.resources, serves=agent.serves.label(), sets=agent.sets.label(),
                         epoch=agent.epoch, **({"rerun": True} if agent.rerun else {}))
            robot = js.robot_of.get(agent.seq)
            guided = self.site.migration.policy == "guided" and robot in self.robots
            # Guided: the sequence's robot is known, so the agent starts there.
            self.fx.send(agent, [robot] if robot is not None and guided and not head else None)
            if head:
                started.append(js)
            released.append(agent)
        for js in started:  # other agents of a sequence now started no longer need admission
            if js.job.id in self.jobs:
                self._sync(js)
        return released

    # -- agents coming back -----------------------------------------------------------------------
    def agent_returned(self, agent: MobileAgent, runner: str | None = None) -> bool:
        """A returning agent reached J_Dist. True if it relinquished now, False for a retried
        hand-over already taken; AgentRejected if it is not an agent J_Dist has out, or its
        outcome is not one the book's robot for it could have produced (``runner``: the robot
        the distributor has running this copy, see :meth:`check_outcome`)."""
        js = self.jobs.get(agent.job)
        if js is None and agent.job in self.ended and agent.mode == RETURNING and agent.inc == self.inc:
            return False  # its job has ended and nothing of it is out: a retry, or a stale copy
        if js is None or agent.id not in js.agents or agent.mode != RETURNING:
            raise AgentRejected(f"agent {agent.id!r} was not released by this distributor")
        if agent.inc != self.inc:
            raise AgentRejected(f"agent {agent.id!r} was issued by another distributor incarnation")
        if agent.epoch != js.agents[agent.id].epoch:
            raise AgentRejected(f"agent {agent.id!r} epoch {agent.epoch} is stale "
                                f"(re-issued with epoch {js.agents[agent.id].epoch})")
        if agent.id in js.returned:
            return False  # a retried hand-over: already relinquished
        if agent.id not in js.out:
            raise AgentRejected(f"agent {agent.id!r} is not out")
        self.check_outcome(js, agent, runner)
        self.relinquish(agent)
        return True

    def check_outcome(self, js: JobState, agent: MobileAgent, runner: str | None) -> None:
        """AgentRejected unless the book could have produced this return: an outcome naming a
        robot (a task ran: done, failed, held) names the robot the book has for the agent's
        sequence; one naming none is a recall J_Dist made, of a copy no robot runs. (The guard
        makes sure the signer hosts the robot an outcome names.)"""
        outcome = agent.outcome or {}
        named = outcome.get("robot")
        holder = js.robot_of.get(agent.seq)
        if named is not None or outcome.get("ok"):
            if not isinstance(named, str) or not named:
                raise AgentRejected(f"agent {agent.id!r} returned done without naming its robot")
            if named != holder or (runner is not None and named != runner):
                raise AgentRejected(f"agent {agent.id!r} returned with an outcome on {named[:40]!r}; the book has "
                                    f"{runner or holder or 'no robot'} running it")
            return
        if not outcome.get("cancelled"):
            raise AgentRejected(f"agent {agent.id!r} returned with an outcome naming no robot that is no recall")
        if agent.id not in js.recalled and js.failed is None:
            raise AgentRejected(f"agent {agent.id!r} returned as recalled, but this distributor did not recall it")
        if runner is not None:
            raise AgentRejected(f"agent {agent.id!r} returned as recalled while it runs on {runner}; only "
                                f"{runner} returns it")

    def relinquish(self, agent: MobileAgent) -> None:
        js = self.jobs[agent.job]
        mine = js.agents[agent.id]
        self._came_home(agent.id)
        js.out.discard(agent.id)
        js.returned.add(agent.id)
        self.dirty.add(js.job.id)
        outcome = agent.outcome or {}
        ok = bool(outcome.get("ok"))
        robot = str(outcome.get("robot") or "")
        hold: Hold | None = None
        if not ok and robot and not outcome.get("cancelled") and not outcome.get("fenced") \
                and self.site.on_task_failure == "hold":
            # The robot failed mid-task and may still stand in the zone: the zone stays its own.
            task = str(outcome.get("task") or agent.task_ids[0])
            hold = Hold(robot, agent.job, agent.id,
                        [r for r in mine.resources if self.ledger.holder(r) == agent.id],
                        f"task {task} of {agent.job} failed: {outcome.get('reason') or 'no reason given'}",
                        cause="failed", task=task, since=time.time())
            self.holds.setdefault(robot, []).append(hold)
            self.fx.emit("resources_held", robot=robot, job=agent.job, agent=agent.id,
                         resources=hold.resources, reason=hold.reason, cause="failed", task=task)
            freed = []
        else:
            freed = self.ledger.release(agent.id, mine.resources)
            self.queues.freed(freed)
        self.fx.emit("agent_returned", agent=agent.id, job=agent.job, resources=freed, ok=ok, hops=agent.hops,
                     **({"robot": robot} if robot else {}))
        sp = js.seqs[agent.seq]
        if outcome.get("robot"):
            js.robot_of[agent.seq] = str(outcome["robot"])
        if ok:
            sp.done |= set(agent.task_ids)
            sp.ran += [t for t in agent.task_ids if t not in sp.ran]
            for t in agent.task_ids:  # a copy queued for a task that has now run (re-inserted)
                other = sp.agent_of.get(t)
                if other and other != agent.id:
                    self._discard_agent(js, other)
                sp.agent_of.pop(t, None)
            self._reconcile(js, agent.seq, agent.task_ids[-1],
                            outcome["next"] if "next" in outcome else
                            (None if agent.sets.free else agent.sets.task),
                            outcome.get("now"), int(outcome.get("stdb_version", 0)))
        elif not outcome.get("cancelled") and js.failed is None:
            self._fail(js, str(outcome.get("reason") or "task failed"))
        elif agent.serves.free and not sp.done and not sp.finished and js.failed is None:
            # A recalled first agent never booked a robot: the sequence has not started.
            self.active.discard((agent.job, agent.seq))
            self._restart_sequence(js, agent.seq)
        self._check_finished(js)
        if hold is not None:
            self.take_out(robot, hold.reason)
        self.try_release()

    def clear(self, robot: str, by: str, then: str = "fail") -> list[str]:
        """An operator cleared ``robot`` (it is safe: out of the zone, or put back): what it
        held goes back and it counts for admission again. For a robot lost mid-task ``then``
        says what becomes of that task (:data:`CLEAR_THEN`). Returns the resources released;
        KeyError if it held nothing, EditError (nothing changed) if ``then`` cannot apply."""
        holds = self.check_clear(robot, then)
        lost = [h for h in holds if h.cause == "lost" and self._held_current(h) is not None]
        del self.holds[robot]
        # Cleared first: the hold ends before its agent is fenced, written off or re-issued.
        self.fx.emit("resources_cleared", robot=robot, resources=[r for h in holds for r in h.resources], by=by,
                     jobs=sorted({h.job for h in holds}), then=then if lost else None)
        released: list[str] = []
        for h in holds:
            cur = self._held_current(h) if h.cause == "lost" else None
            if cur is None:
                released += self.ledger.release(h.agent, h.resources)
                continue
            js, agent = cur
            seq = agent.seq
            if then == "fail" or js.finished:
                reason = (f"robot {robot} was lost during task {h.task} of this job; the operator cleared it "
                          "and chose to fail the job")
                released += [r for r in agent.resources if self.ledger.holder(r) == agent.id]
                self.write_off(js, agent, reason)
                if not js.finished:
                    self._fail(js, reason)
            elif then == "rerun":
                js.robot_of.pop(seq, None)
                self.reissue(js, agent, f"robot {robot} lost during {h.task}; cleared by {by}: re-run elsewhere",
                             serves_free=True, rerun=True)
            else:  # restart: this robot, put back at the task's start, runs it again
                js.robot_of[seq] = robot
                self.reissue(js, agent, f"robot {robot} lost during {h.task}; cleared by {by}: "
                             "it runs the task again from its start", rerun=True)
        self.queues.freed(released)
        self.try_release()
        return released

    def check_clear(self, robot: str, then: str) -> list[Hold]:
        """The holds ``clear(robot, by, then)`` would end; KeyError/EditError as clear raises."""
        holds = self.holds[robot]
        if then not in CLEAR_THEN:
            raise EditError(f"clear {robot}: then must be one of {', '.join(CLEAR_THEN)}, not {then!r}")
        for h in holds:
            cur = self._held_current(h) if h.cause == "lost" else None
            if then == "rerun" and cur is not None and not all(
                    self.tasks[t].idempotent if t in self.tasks else False for t in cur[1].task_ids):
                raise EditError(f"clear {robot} --then rerun: task {h.task} of {h.job} is not idempotent "
                                "(declare idempotent = true to allow a re-run, or use --then fail or restart)")
        return holds

    def lost_task(self, robot: str) -> tuple[JobState, MobileAgent] | None:
        """The job and agent a lost robot's hold keeps (still out), if any."""
        for h in self.holds.get(robot, ()):
            cur = self._held_current(h) if h.cause == "lost" else None
            if cur is not None:
                return cur
        return None

    def _came_home(self, aid: str) -> None:
        """The agent a lost robot's hold keeps came home: the robot ended its task itself."""
        for robot, holds in list(self.holds.items()):
            mine = [h for h in holds if h.cause == "lost" and h.agent == aid]
            if not mine:
                continue
            rest = [h for h in holds if h not in mine]
            if rest:
                self.holds[robot] = rest
            else:
                del self.holds[robot]
            for h in mine:
                self.fx.emit("robot_resumed", robot=robot, job=h.job, agent=h.agent, task=h.task,
                             resources=h.resources, reason="its agent came home: the robot ended the task itself")

    def _held_current(self, h: Hold) -> tuple[JobState, MobileAgent] | None:
        """The job and agent a hold keeps, if that agent is still out as it was held."""
        js = self.jobs.get(h.job)
        if js is None or h.agent not in js.out:
            return None
        return js, js.agents[h.agent]

    def held_agents(self) -> set[str]:
        """Agents kept by a hold: they cannot come home and are never re-issued by an audit."""
        return {h.agent for hs in self.holds.values() for h in hs}

    def resource_released(self, agent_id: str, epoch: int, inc: str, robot: str, wanted: Sequence[str]) -> None:
        """A resident agent relinquishes hand-off resources its robot has left (mid-task)."""
        job = agent_id.split(":", 1)[0]
        js = self.jobs.get(job)
        holder = js.robot_of.get(js.agents[agent_id].seq) if js is not None and agent_id in js.agents else None
        if js is None or agent_id not in js.out or js.agents[agent_id].epoch != epoch or inc != self.inc:
            if (js is not None and agent_id in js.returned and holder == robot) or (js is None and job in self.ended):
                return  # a retried release of its own robot (the job's ledger has nothing more of it)
            raise AgentRejected(f"agent {agent_id!r} is not out" + (f" (and {robot[:40]!r} is not its robot)"
                                                                     if holder != robot else ""))
        if holder != robot:
            raise AgentRejected(f"{robot[:40]!r} released {', '.join(wanted)[:80]} for agent {agent_id!r}; the "
                                f"book has {holder or 'no robot'} running it")
        freed = [r for r in wanted if self.ledger.release_one(agent_id, r)]
        if freed:
            for h in (h for hs in self.holds.values() for h in hs if h.cause == "lost" and h.agent == agent_id):
                # Its robot, lost and back (or its message late), says it has left these: not its ground now.
                h.resources = [r for r in h.resources if r not in freed]
            self.queues.freed(freed)
            self.fx.emit("resource_released", agent=agent_id, job=job, robot=robot, resources=freed)
            self.dirty.add(job)
            self.try_release()

    def freed(self, job: str, seq: int, robot: str) -> None:
        """A robot ended its part of a job because an edit left it nothing to do."""
        js = self.jobs.get(job)
        if js is None or js.finished or not 0 <= seq < len(js.seqs) or js.seqs[seq].finished:
            return
        holder = js.robot_of.get(seq)
        if holder != robot:
            raise AgentRejected(f"{robot[:40]!r} reports sequence {seq} of {job} free; the book has "
                                f"{holder or 'no robot'} on it")
        sp = js.seqs[seq]
        for t in sp.left():
            self._drop_task(js, seq, t, f"robot {robot} had finished this job's part when the edit came")
        self.fx.emit("job_replanned", job=job, version=self.db.version, sequences=js.plans())
        self._end_sequence(js, seq)
        self._sync(js)
        self._check_finished(js)
        self.try_release()

    def _reconcile(self, js: JobState, s: int, last: str, nxt: str | None,
                   robot_plan: Sequence[str] | None = None, robot_version: int = 0) -> None:
        """The robot decided its next task from its own database; follow it. Tasks of the
        plan it will not run (an insert its database did not have yet) are not run for this
        job; its order is the order."""
        sp = js.seqs[s]
        if robot_plan is not None:
            robot_plan = [str(t) for t in robot_plan]
            newer = [t for t in sp.tasks if t not in robot_plan and t not in sp.done
                     and self._introduced_after(t, robot_version)]
            skip = [t for t in sp.tasks if t not in sp.done and t not in robot_plan and t not in newer]
            # What ran, in the order it ran (a task an agent out carried runs even if deleted
            # meanwhile); then the robot's order for what it will run; then J_Dist's inserts
            # the robot has not heard of yet.
            order = list(sp.ran) + \
                    [t for t in robot_plan if t in sp.tasks and t not in sp.done] + newer
            order += [t for t in sp.tasks if t not in order]
            reordered = order != sp.tasks
            for i, t in enumerate(order):
                sp.pos[t] = float(i)
            sp.tasks = order
            if nxt is None:
                skip += [t for t in newer]
            if reordered and not skip:
                self.fx.emit("job_replanned", job=js.job.id, version=self.db.version, sequences=js.plans())
        else:
            after = sp.pos.get(last, -1.0)
            remaining = [t for t in sp.left() if sp.pos[t] > after]
            if nxt is None:
                skip = remaining
            elif nxt in remaining:
                skip = remaining[:remaining.index(nxt)]
            else:
                skip = []  # the robot waits for a task deleted since; mu_seq moves it on
        for t in skip:
            self._drop_task(js, s, t, "the robot had passed that point when the edit reached it")
        if skip:
            self.fx.emit("job_replanned", job=js.job.id, version=self.db.version, sequences=js.plans())
        if nxt is None or not sp.left():
            self._end_sequence(js, s)
        else:
            self._unstrand(js, s)
        self._sync(js)

    def _introduced_after(self, task: str, robot_version: int) -> bool:
        """An edit the robot's database did not have yet put ``task`` into the plan: keep it,
        the robot takes it once mu_seq reaches it (or reports it passed)."""
        return any(v > robot_version and e.kind in ("insert", "move") and e.task == task
                   for v, e in self.db.edits)

    # -- plan surgery -----------------------------------------------------------------------------
    def _discard_agent(self, js: JobState, aid: str) -> None:
        if aid in js.pending:
            self._unqueue(js, aid)
            js.returned.add(aid)
        elif aid in js.out:
            js.recalled.add(aid)
            self.fx.recall(aid)
        self.dirty.add(js.job.id)

    def _restart_sequence(self, js: JobState, s: int) -> None:
        """Re-pack a sequence that has not started, so its (new) first task books a robot."""
        sp = js.seqs[s]
        for t in list(sp.tasks):
            aid = sp.agent_of.pop(t, None)
            if aid:
                self._discard_agent(js, aid)
        if not sp.tasks:
            self._end_sequence(js, s)
            return
        for agent in pack_sequence(js.job.id, s, sp.tasks, self.tasks, self.site.prefix,
                                   handoff=self.handoff, version=self.db.version):
            self._queue(js, agent)

    def _end_sequence(self, js: JobState, s: int) -> None:
        js.seqs[s].finished = True
        self.active.discard((js.job.id, s))
        self.dirty.add(js.job.id)

    def _drop_task(self, js: JobState, s: int, task: str, reason: str) -> None:
        """Take ``task`` out of a running job's plan, with its agent if that carries only it."""
        sp = js.seqs[s]
        if task in sp.tasks:
            sp.tasks.remove(task)
        aid = sp.agent_of.pop(task, None)
        self.fx.emit("task_skipped", job=js.job.id, task=task, reason=reason)
        self.dirty.add(js.job.id)
        if aid is None:
            return
        agent = js.agents[aid]
        if aid in js.pending:
            head = agent.serves.free
            agent.tasks = [t for t in agent.tasks if t.task != task]
            if not agent.tasks:
                self._unqueue(js, aid)
                js.returned.add(aid)
                if head and not sp.done:
                    self._restart_sequence(js, s)  # the next task now starts the sequence
            elif not head:
                agent.serves = RobotState(js.job.id, s, agent.tasks[0].task)
        elif aid in js.out and (len(agent.tasks) == 1 or agent.tasks[0].task == task):
            # No robot will set the state it serves any more: call it back. If it carried
            # more tasks, they go in a new agent serving the state of the first one left (a
            # copy that was running already comes home done, and the new one is dropped).
            js.recalled.add(aid)
            self.fx.recall(aid)
            rest = [t.task for t in agent.tasks if t.task != task]
            if rest and not agent.serves.free:
                spare = MobileAgent(id=f"{js.job.id}:{s}:{rest[0]}", site=agent.site, job=js.job.id, seq=s,
                                    tasks=[carry(self.tasks, t) for t in rest],
                                    serves=RobotState(js.job.id, s, rest[0]), sets=agent.sets,
                                    plan=list(sp.tasks), plan_version=self.db.version)
                self._queue(js, spare)

    def _wound(self) -> None:
        """Wound-wait: no agent out that has not started holds a resource an agent with an
        earlier priority waits for. An edit (or a replan) can put a task before an agent that
        already holds what the task needs while that agent waits for the task (its robot
        reaches its state only after it, or its job is admitted only after the older one):
        both would wait for ever. The younger holder is recalled and an agent for its tasks
        queued again, behind the older one. A recall is a request: a copy that has already
        started (a booked one may start unclaimed) runs to its end and comes home done, and
        the copy queued again is dropped then (:meth:`relinquish`). A holder that has given
        back a hand-off spot has surely started and is left alone, so the two copies are
        never out at once. An admitted sequence's agent is not recalled for an agent whose
        sequence is not admitted: it does not wait for it, and queued behind it would wait
        for an admission its own sequence's slot holds up. Cost: the resources held, each
        looked up once."""
        wounded: dict[str, tuple[JobState, MobileAgent, str]] = {}
        for r, aid in self.ledger.items():
            first = self.queues.first(r)
            if first is None or aid in wounded:
                continue
            js = self.jobs.get(aid.split(":", 1)[0])
            if js is None or js.finished or aid not in js.out or aid in js.recalled:
                continue
            agent = js.agents[aid]
            key = (js.order, agent.seq, js.seqs[agent.seq].pos.get(agent.task_ids[0], 0.0), 0)
            # S1*: it waits for no agent, only a robot that admission keeps for it.
            if first >= key or agent.serves.free or any(self.ledger.holder(x) != aid for x in agent.resources) \
                    or any(h.agent == aid for hs in self.holds.values() for h in hs):
                continue
            admitted = (agent.job, agent.seq) in self.active
            for wid in self.queues.ahead_of(r, key):
                if not admitted or (wid.split(":", 1)[0], self.jobs[wid.split(":", 1)[0]].agents[wid].seq) \
                        in self.active:
                    wounded[aid] = (js, agent, f"{wid} comes first and needs {r}")
                    break
        for js, agent, reason in wounded.values():
            self._requeue(js, agent, reason)

    def _requeue(self, js: JobState, agent: MobileAgent, reason: str) -> None:
        """Recall ``agent`` (it holds what an older agent needs) and queue its tasks again."""
        sp = js.seqs[agent.seq]
        js.recalled.add(agent.id)
        self.fx.recall(agent.id)
        rest = [t for t in agent.task_ids if t in sp.tasks and t not in sp.done]
        self.fx.emit("agent_recalled", agent=agent.id, job=agent.job, resources=agent.resources,
                     reason=reason, requeued=rest)
        if rest:
            self._queue(js, MobileAgent(id=f"{js.job.id}:{agent.seq}:{rest[0]}", site=agent.site, job=js.job.id,
                                        seq=agent.seq, tasks=[carry(self.tasks, t.task) if t.task in self.tasks
                                                              else t for t in agent.tasks if t.task in rest],
                                        serves=RobotState(js.job.id, agent.seq, rest[0]), sets=agent.sets,
                                        plan=list(sp.tasks), plan_version=self.db.version))
        self.dirty.add(js.job.id)

    def _unstrand(self, js: JobState, s: int) -> None:
        """An agent carrying several tasks (case C) serves the state of its first one, and a
        robot runs them back to back: if the plan no longer has them as one run in that order
        (an edit moved one away), no robot would ever be in the state it serves. It is called
        back (or, still waiting, dropped) and each task left gets an agent of its own."""
        sp = js.seqs[s]
        for aid in sorted(js.out | js.pending):
            agent = js.agents[aid]
            if agent.seq != s or len(agent.tasks) < 2 or agent.serves.free or aid in js.recalled:
                continue
            present = [t for t in agent.task_ids if t in sp.tasks]
            if not present or present[0] != agent.task_ids[0]:
                continue  # its first task was deleted: _drop_task saw to it
            i = sp.tasks.index(present[0])
            if sp.tasks[i:i + len(present)] == present:
                continue
            if aid in js.out:
                js.recalled.add(aid)
                self.fx.recall(aid)
            else:
                self._unqueue(js, aid)
                js.returned.add(aid)
            for t in [t for t in present if t not in sp.done]:
                k = sp.tasks.index(t)
                nxt = sp.tasks[k + 1] if k + 1 < len(sp.tasks) else None
                self._queue(js, MobileAgent(id=f"{js.job.id}:{s}:{t}", site=agent.site, job=js.job.id, seq=s,
                                            tasks=[carry(self.tasks, t)], serves=RobotState(js.job.id, s, t),
                                            sets=RobotState(js.job.id, s, nxt) if nxt else FREE,
                                            plan=list(sp.tasks), plan_version=self.db.version))
        self.dirty.add(js.job.id)

    # -- ends -------------------------------------------------------------------------------------
    def _fail(self, js: JobState, reason: str) -> None:
        js.failed = reason
        for aid in list(js.pending):
            self._unqueue(js, aid)
        for s in range(len(js.seqs)):
            self.active.discard((js.job.id, s))
        self.fx.cancelled(js.job.id)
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
        self.dirty.add(js.job.id)
        for aid in js.pending:
            self.queues.remove(aid)
            self._arrived.pop(aid, None)
        self.forget(js)

    def fail_job(self, job_id: str, reason: str) -> bool:
        """Give up on a job (operator or run timeout); its agents are recalled."""
        js = self.jobs.get(job_id)
        if js is None or js.finished:
            return False
        self._fail(js, reason)
        self.try_release()
        return True

    # -- faults: robots and agents lost -----------------------------------------------------------
    def claimed(self, js: JobState, agent: MobileAgent, robot: str) -> None:
        js.robot_of[agent.seq] = robot
        self.dirty.add(js.job.id)

    def robot_lost(self, robot: str, resident: tuple[str, str, int] | None, *,
                   started: bool = True, since: float | None = None) -> Hold | None:
        """The robot has stood still for at least the safety delay. If its agent (``resident``;
        ``started`` False for a booked copy that may not have started) holds a physical
        resource (the robot may still stand there) or runs a task that must not run twice,
        the agent keeps everything it holds, the job waits, and the robot is out of service
        until it comes back (:meth:`robot_back`) or an operator clears it: a freeze of any
        length fails no job by itself. Otherwise (data locks, an idempotent task) the task is
        re-run on another robot at once."""
        hold = None
        for j, s in sorted(self.active, key=lambda k: (self.jobs[k[0]].order if k[0] in self.jobs else -1, k[1])):
            js = self.jobs.get(j)
            if js is None or js.finished or js.seqs[s].finished or js.robot_of.get(s) != robot:
                continue
            if hold is None and (hold := self._hold_ground(js, s, robot, resident, started, since)) is not None:
                continue
            del js.robot_of[s]
            self.dirty.add(j)
            self._rebook(js, s, robot, resident)
        self.try_release()
        return hold

    def _hold_ground(self, js: JobState, s: int, robot: str, res: tuple[str, str, int] | None,
                     started: bool, since: float | None) -> Hold | None:
        cur = self.current(*res) if res is not None else None
        if cur is None or cur[0] is not js or cur[1].seq != s:
            return None
        agent = cur[1]
        mine = [r for r in agent.resources if self.ledger.holder(r) == agent.id]
        physical = any(self.site.resources[r].physical for r in mine if r in self.site.resources)
        idempotent = all(self.tasks[t].idempotent if t in self.tasks else False for t in agent.task_ids)
        if not physical and idempotent:
            return None  # data locks only and a task that may run again: re-run it elsewhere now
        task = agent.task_ids[0]
        where = ", ".join(mine)
        reason = (f"robot {robot} was lost during task {task} of {js.job.id} and may still stand in {where}"
                  if started else
                  f"robot {robot} was lost with task {task} of {js.job.id} booked (it may have started it, "
                  f"or not) and may stand in {where}")
        hold = Hold(robot, js.job.id, agent.id, mine, reason, cause="lost", task=task,
                    since=time.time() if since is None else since, started=started)
        self.holds.setdefault(robot, []).append(hold)
        self.dirty.add(js.job.id)
        self.fx.emit("resources_held", robot=robot, job=js.job.id, agent=agent.id, resources=mine,
                     reason=reason, cause="lost", task=task, started=started)
        return hold

    def robot_back(self, robot: str, resident: tuple[str, str, int] | None, state: RobotState) -> bool:
        """A robot declared lost renews its lease again. If nobody cleared it and its host still
        knows what its hold keeps (the same agent resident, or it stands in that job's
        sequence: the task not started yet, or done with its agent on the way home), it
        carries on: the hold ends (the agent still holds its resources until it comes home)
        and True. Else its holds stay until an operator clears it."""
        holds = [h for h in self.holds.get(robot, ()) if h.cause == "lost"]
        if not holds or len(holds) != len(self.holds[robot]):
            return False
        for h in holds:
            cur = self._held_current(h)
            if cur is None:
                return False
            js, agent = cur
            if resident is not None:
                if resident != agent.key:
                    return False
            elif state.job != h.job or state.seq != agent.seq:
                # A host restarted from scratch cannot say where the robot is. (One that kept its
                # memory knows the job: the task is still to start, or done with its agent on the
                # way home, whose return relinquishes as usual.)
                return False
        del self.holds[robot]
        for h in holds:
            self.fx.emit("robot_resumed", robot=robot, job=h.job, agent=h.agent, task=h.task,
                         resources=h.resources)
            self.dirty.add(h.job)
        self.try_release()
        return True

    def _rebook(self, js: JobState, s: int, robot: str, res: tuple[str, str, int] | None) -> None:
        """Sequence ``s`` of ``js`` lost its robot: the work left books another robot from S1*.

        If a task was running there, its agent is re-run from S1* (an idempotent task) or
        the job fails; the later agents keep the states they serve, which the new robot
        reaches. If the robot was waiting between tasks, the agent of its next task books
        the new robot."""
        mine = [js.agents[a] for a in sorted(js.out | js.pending) if js.agents[a].seq == s]
        running = next((a for a in mine if res is not None and res[0] == a.id and a.id in js.out), None)
        if running is not None:
            task = running.tasks[0].task
            if not all(self.tasks[t.task].idempotent if t.task in self.tasks else False for t in running.tasks):
                reason = (f"robot {robot} was lost during task {task} of this job, "
                          "which is not idempotent (declare idempotent = true to re-run it)")
                self.write_off(js, running, reason)
                self._fail(js, reason)
                return
            self.reissue(js, running, f"robot {robot} lost during {task}", serves_free=True, rerun=True)
            return
        pos = js.seqs[s].pos
        # A recalled agent (its task was deleted) serves a state no robot will reach again.
        waiting = [a for a in mine if a.serves.job == js.job.id and a.serves.seq == s and a.id not in js.recalled]
        if not waiting:
            return
        nxt = min(waiting, key=lambda a: pos.get(str(a.serves.task), 1e9))
        if nxt.id in js.pending:
            nxt.serves = FREE  # it will book a new robot when released
            self._sync(js)
        else:
            self.reissue(js, nxt, f"robot {robot} booked for this sequence was lost", serves_free=True)

    def write_off(self, js: JobState, agent: MobileAgent, reason: str) -> None:
        """The copy is gone with its robot and will not be re-issued: fence it and give its
        resources back (it can never come home to relinquish them)."""
        self.fx.emit("agent_fenced", agent=agent.id, job=agent.job, epoch=agent.epoch,
                     resources=agent.resources, reason=reason, reissued=False)
        self.fx.fence(agent.id, agent.epoch + 1)
        self.queues.freed(self.ledger.release(agent.id, agent.resources))
        js.out.discard(agent.id)
        js.returned.add(agent.id)
        self.dirty.add(js.job.id)
        self._compact(js)

    def reissue(self, js: JobState, agent: MobileAgent, reason: str, *,
                serves_free: bool = False, rerun: bool = False) -> None:
        """Fence the copy out there (epoch + 1 from now on) and send a fresh one."""
        again = js.seqs[agent.seq].agent_of.get(agent.task_ids[0])
        if agent.id in js.recalled and again is not None and again in js.pending and again != agent.id:
            # Recalled by wound-wait (it may have started) and queued again: the fresh copy is
            # recalled too, so the copy queued again runs the task in its place (books the next
            # robot, says it is a re-run); this one only comes home with the resources.
            spare = js.agents[again]
            spare.serves = FREE if serves_free else spare.serves
            spare.rerun = spare.rerun or rerun
            serves_free = rerun = False
            self._sync(js)
        old = agent.epoch
        self.fx.emit("agent_fenced", agent=agent.id, job=agent.job, epoch=old,
                     resources=agent.resources, reason=reason)
        self.fx.fence(agent.id, old + 1)
        agent.epoch = old + 1
        agent.mode, agent.hop_seq, agent.hops, agent.visits, agent.misses = ROAMING, 0, 0, {}, 0
        agent.outcome = None
        if serves_free:
            agent.serves = FREE
        agent.rerun = rerun
        agent.plan = self.plan_for(js, agent)
        agent.plan_version = self.db.version
        self.dirty.add(js.job.id)
        self.fx.emit("agent_released", agent=agent.id, job=agent.job, tasks=agent.task_ids,
                     resources=agent.resources, serves=agent.serves.label(), sets=agent.sets.label(),
                     epoch=agent.epoch, reissued=True, **({"rerun": True} if rerun else {}))
        self.fx.send(agent, None)

    # -- on-the-fly programming -------------------------------------------------------------------
    def validate(self, edit: Edit) -> Task | None:
        """Raise EditError if the edit cannot apply to every job in flight; the task an
        insert or replace brings, if any."""
        known = self.tasks
        if edit.kind not in ("insert", "delete", "move", "replace"):
            raise EditError(f"unknown edit {edit.kind!r}")
        if edit.program is not None or edit.resources is not None or edit.duration_s is not None:
            if edit.kind not in ("insert", "replace"):
                raise EditError(f"{edit.kind}: program, resources and duration go with insert or replace")
        base = known.get(edit.task)
        if edit.kind == "insert" and base is None and edit.program is None:
            raise EditError(f"insert: task {edit.task!r} is not defined (give its program and resources)")
        if edit.kind != "insert" and base is None:
            raise EditError(f"{edit.kind}: unknown task {edit.task!r}")
        new_task = task_from_edit(edit, base, self.site.resources)
        if edit.kind in ("insert", "move"):
            if edit.after is None:
                raise EditError(f"{edit.kind} {edit.task}: say after which task")
            if edit.after not in known:
                raise EditError(f"{edit.kind} {edit.task}: unknown task {edit.after!r}")
            if edit.after == edit.task:
                raise EditError(f"{edit.kind} {edit.task}: a task cannot follow itself")
        tasks = dict(known)
        if new_task is not None:
            tasks[edit.task] = new_task
        for js in self.jobs.values():
            if js.finished:
                continue
            for sp in js.seqs:
                if edit.kind == "insert" and edit.after in sp.tasks and edit.after not in sp.done \
                        and edit.task in sp.tasks:
                    raise EditError(f"insert {edit.task} after {edit.after} would make job {js.job.id} "
                                    f"cyclic: {edit.task} is already in its sequence")
                applies = edit.kind == "insert" and edit.after in sp.tasks and edit.after not in sp.done
                if applies and any(edit.task in (o.tasks + list(o.done)) for o in js.seqs if o is not sp):
                    raise EditError(f"insert {edit.task}: job {js.job.id} has it in another sequence "
                                    "already (a task appears once per job)")
                if applies and edit.task in sp.done:
                    raise EditError(f"insert {edit.task}: it has already run in job {js.job.id}")
                if edit.kind == "delete" and sp.tasks == [edit.task] and not sp.done:
                    raise EditError(f"delete {edit.task} would leave job {js.job.id} with an empty sequence")
                if sp.finished:
                    continue
                new = apply_edits(sp.tasks, [edit], sp.done)
                broken = self._chain_breaks(new, sp.done, tasks) - self._chain_breaks(sp.tasks, sp.done, known)
                if broken:
                    a, b, spot = sorted(broken, key=lambda x: new.index(x[1]))[0]
                    where = f"right after {a}" if a else "first (from S1*)"
                    raise EditError(f"{edit.describe()} would make job {js.job.id} run {b} {where}, but {b} "
                                    f"begins at hand-off spot {spot}, where "
                                    f"{a + ' does not end' if a else 'a robot in S1* is not'}; nothing changed")
        return new_task

    def _chain_breaks(self, plan: Sequence[str], done: Iterable[str],
                      tasks: Mapping[str, Task]) -> set[tuple[str | None, str, str]]:
        """Hand-over points of a plan where a task begins at a hand-off spot (its program
        releases it once the robot has driven off) that the task before it does not end at.
        Only steps not yet run count."""
        done = set(done)
        out: set[tuple[str | None, str, str]] = set()
        prev: str | None = None
        for t in plan:
            if t not in done:
                for spot in sorted(self._begins_at(tasks, t) - self._ends_at(tasks, prev)):
                    out.add((prev, t, spot))
            prev = t
        return out

    def _begins_at(self, tasks: Mapping[str, Task], tid: str) -> set[str]:
        task = tasks.get(tid)
        if task is None:
            return set()
        return {r for s in task.program if s.op == "release" for r in (s.arg("resources") or ())} & self.handoff

    def _ends_at(self, tasks: Mapping[str, Task], tid: str | None) -> set[str]:
        task = tasks.get(tid) if tid is not None else None
        if task is None:
            return set()
        return (set(task.resources) & self.handoff) - self._begins_at(tasks, tid)  # type: ignore[arg-type]

    def edit(self, *edits: Edit) -> int:
        """Apply edits as one new database version; returns it. A bad edit raises EditError
        and changes nothing (in a batch, the edits before it stay applied only if they were
        valid on their own)."""
        if not edits:
            return self.db.version
        version = self.db.version + 1
        applied = 0
        try:
            for edit in edits:
                new_task = self.validate(edit)
                if new_task is not None:
                    self.tasks[edit.task] = new_task
                self.db.edits.append((version, edit))
                self.db.version = version
                applied += 1
                for js in list(self.jobs.values()):
                    if not js.finished:
                        self._replan(js, edit)
                self.fx.emit("sequence_edit", version=version, edit=edit.to_json(), text=edit.describe())
        finally:
            if applied:  # what was applied must reach the robots, whatever came after
                self.fx.new_version(version)
                for js in list(self.jobs.values()):
                    self._check_finished(js)
                self.try_release()
        return version

    def adopt(self, db: StateTransitionDB) -> bool:
        """Take a newer database found on a robot (a J_Dist restarted without its state):
        the edits it has and the book lacks are replanned into the jobs in flight, apply to
        jobs submitted from now on, and reach the robots that lack them (``fx.new_version``).
        They are facts on the robots already, so they are not refused."""
        if db.version <= self.db.version:
            return False
        mine = self.db.version
        self.db = StateTransitionDB(db.version, list(db.edits))
        for v, e in db.edits:
            try:
                task = task_from_edit(e, self.tasks.get(e.task), self.site.resources)
            except EditError:
                task = None  # the robots run it as it is; new jobs cannot name it
            if task is not None:
                self.tasks[e.task] = task
            if v > mine:
                for js in list(self.jobs.values()):
                    if not js.finished:
                        self._replan(js, e)
        self.fx.new_version(db.version)
        for js in list(self.jobs.values()):
            self._check_finished(js)
        self.try_release()
        return True

    def _started(self, js: JobState, s: int) -> bool:
        return bool(js.seqs[s].done) or any(js.agents[a].seq == s for a in js.out)

    def _replan(self, js: JobState, edit: Edit) -> None:
        changed = False
        for s, sp in enumerate(js.seqs):
            if sp.finished:
                continue
            if edit.kind == "replace":
                for aid in [a for a in js.pending if edit.task in js.agents[a].task_ids]:
                    agent = js.agents[aid]
                    agent.tasks = [carry(self.tasks, t.task) if t.task == edit.task else t for t in agent.tasks]
                self._sync(js)
                continue
            new = apply_edits(sp.tasks, [edit], set(sp.done))
            if new == sp.tasks:
                continue
            changed = True
            if not self._started(js, s):
                # Not started: pack it again from its new plan (its first task books the robot).
                for t in [t for t in sp.tasks if t not in new]:
                    self.fx.emit("task_skipped", job=js.job.id, task=t, reason=f"deleted ({edit.describe()})")
                for aid in list(sp.agent_of.values()):
                    self._discard_agent(js, aid)
                sp.agent_of.clear()
                sp.tasks = list(new)
                sp.pos = {t: float(i) for i, t in enumerate(new)}
                self._restart_sequence(js, s)
                continue
            for t in [t for t in sp.tasks if t not in new and t not in sp.done]:
                sp.tasks.remove(t)
                self._drop_task(js, s, t, f"deleted ({edit.describe()})")
            if edit.kind in ("insert", "move"):
                i = new.index(edit.task)
                before = sp.pos[new[i - 1]] if i > 0 else -1.0
                after = next((sp.pos[t] for t in new[i + 1:] if t in sp.pos and t != edit.task), before + 2.0)
                sp.pos[edit.task] = (before + after) / 2
            sp.tasks = list(new)
            if edit.kind == "insert":
                agent = pack_sequence(js.job.id, s, [edit.task], self.tasks, self.site.prefix,
                                      first_is_head=False, version=self.db.version)[0]
                nxt = new[new.index(edit.task) + 1] if new.index(edit.task) + 1 < len(new) else None
                agent.sets = RobotState(js.job.id, s, nxt) if nxt else FREE
                self._queue(js, agent)
            self._unstrand(js, s)
        self._sync(js)
        if changed:
            self.fx.emit("job_replanned", job=js.job.id, sequences=js.plans(), version=self.db.version)


__all__ = ["Effects", "Hold", "JobBook", "JobState", "SeqPlan", "task_from_edit"]
