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

It keeps the standing orders too (:mod:`standing_orders`: cancelled jobs, recalled agents,
fences). What it decides reaches the world only through :class:`Effects` (events, agents
sent, the standing orders published, a robot taken out, a new database version), which
:class:`~teop_hw.distributor.JobDistributor` wires to Zenoh. Tests drive it directly.

The book is built in layers, one module each: :mod:`jobbook_state` (what it knows and the
primitives), :mod:`jobbook_plans` (release, plan surgery, wound-wait), :mod:`jobbook_faults`
(holds, lost robots, re-issue) and this one (the fleet, submission, returns, edits; the edit
checks themselves are the pure functions of :mod:`edit_check`).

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
again behind (:meth:`~teop_hw.jobbook_plans.PlanSurgery._wound`).
"""

from __future__ import annotations

import time
from typing import Iterable, Sequence

import msgspec

from . import protocol as wire
from .agent import RETURNING, MobileAgent
from .edit_check import task_from_edit, validate_edit
from .errors import AgentRejected, ConfigError
from .jobbook_faults import FaultBook
from .jobbook_state import CLEAR_THEN, ENDED_MEMORY, Effects, Ended, Hold, JobState, SeqPlan, submission_digest
from .model import Job, Task
from .packing import pack_job
from .sequence import Edit, EditError, StateTransitionDB, apply_edits


class JobBook(FaultBook):
    """Plans, agents, ledger and admission of one distributor; every decision synchronous."""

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
            digest = submission_digest(job)
            seqs = tuple(tuple(apply_edits(seq, edits)) for seq in job.sequences)
            job = Job(job.id, tuple(s for s in seqs if s))
            js = JobState(job, self.next_order,
                          [SeqPlan(list(seq), {t: float(i) for i, t in enumerate(seq)}) for seq in job.sequences],
                          digest=digest)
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
        outcome = wire.outcome_of(agent.outcome)  # typed once: a malformed one is refused here
        self.check_outcome(js, agent, outcome, runner)
        self.relinquish(agent, outcome)
        return True

    def check_outcome(self, js: JobState, agent: MobileAgent, outcome: wire.TaskOutcome,
                      runner: str | None) -> None:
        """AgentRejected unless the book could have produced this return: an outcome naming a
        robot (a task ran: done, failed, held) names the robot the book has for the agent's
        sequence; one naming none is a recall J_Dist made, of a copy no robot runs. (The guard
        makes sure the signer hosts the robot an outcome names.)"""
        named = outcome.robot if isinstance(outcome.robot, str) else None
        holder = js.robot_of.get(agent.seq)
        if named is not None or outcome.ok:
            if not named:
                raise AgentRejected(f"agent {agent.id!r} returned done without naming its robot")
            if named != holder or (runner is not None and named != runner):
                raise AgentRejected(f"agent {agent.id!r} returned with an outcome on {named[:40]!r}; the book has "
                                    f"{runner or holder or 'no robot'} running it")
            return
        if not outcome.cancelled:
            raise AgentRejected(f"agent {agent.id!r} returned with an outcome naming no robot that is no recall")
        if agent.id not in js.recalled and js.failed is None:
            raise AgentRejected(f"agent {agent.id!r} returned as recalled, but this distributor did not recall it")
        if runner is not None:
            raise AgentRejected(f"agent {agent.id!r} returned as recalled while it runs on {runner}; only "
                                f"{runner} returns it")

    def relinquish(self, agent: MobileAgent, outcome: wire.TaskOutcome) -> None:
        """An agent the book has out is home with ``outcome`` (checked): its resources go back
        (or stay held where its robot may stand) and the plan follows what the robot ran."""
        js = self.jobs[agent.job]
        mine = js.agents[agent.id]
        self._came_home(agent.id)
        js.out.discard(agent.id)
        js.returned.add(agent.id)
        self.dirty.add(js.job.id)
        ok = outcome.ok
        robot = _text(outcome.robot)
        hold: Hold | None = None
        if not ok and robot and not outcome.cancelled and not outcome.fenced \
                and self.site.on_task_failure == "hold":
            # The robot failed mid-task and may still stand in the zone: the zone stays its own.
            task = _text(outcome.task) or agent.task_ids[0]
            hold = Hold(robot, agent.job, agent.id,
                        [r for r in mine.resources if self.ledger.holder(r) == agent.id],
                        f"task {task} of {agent.job} failed: {_text(outcome.reason) or 'no reason given'}",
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
        if robot:
            js.robot_of[agent.seq] = robot
        if ok:
            sp.done |= set(agent.task_ids)
            sp.ran += [t for t in agent.task_ids if t not in sp.ran]
            for t in agent.task_ids:  # a copy queued for a task that has now run (re-inserted)
                other = sp.agent_of.get(t)
                if other and other != agent.id:
                    self._discard_agent(js, other)
                sp.agent_of.pop(t, None)
            self._reconcile(js, agent.seq, agent.task_ids[-1],
                            outcome.next if outcome.next is not msgspec.UNSET else
                            (None if agent.sets.free else agent.sets.task),
                            outcome.now if isinstance(outcome.now, list) else None,
                            outcome.stdb_version if isinstance(outcome.stdb_version, int) else 0)
        elif not outcome.cancelled and js.failed is None:
            self._fail(js, _text(outcome.reason) or "task failed")
        elif agent.serves.free and not sp.done and not sp.finished and js.failed is None:
            # A recalled first agent never booked a robot: the sequence has not started.
            self.active.discard((agent.job, agent.seq))
            self._restart_sequence(js, agent.seq)
        self._check_finished(js)
        if hold is not None:
            self.fx.take_out(robot, hold.reason)
        self.try_release()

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

    def fail_job(self, job_id: str, reason: str) -> bool:
        """Give up on a job (operator or run timeout); its agents are recalled."""
        js = self.jobs.get(job_id)
        if js is None or js.finished:
            return False
        self._fail(js, reason)
        self.try_release()
        return True

    def validate(self, edit: Edit) -> Task | None:
        """Raise EditError if the edit cannot apply to every job in flight; the task an
        insert or replace brings, if any."""
        return validate_edit(edit, self.tasks, self.jobs.values(), self.site.resources, self.handoff)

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


def _text(value: object) -> str:
    """An outcome's text field, "" when it is left out (UNSET) or null."""
    return value if isinstance(value, str) else ""


__all__ = ["CLEAR_THEN", "ENDED_MEMORY", "Effects", "Ended", "Hold", "JobBook", "JobState", "SeqPlan",
           "task_from_edit"]
