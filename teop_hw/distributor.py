"""The Job Distributor J_Dist (the paper's Algorithm 1) as a service on its own Zenoh session.

Algorithm 1 lives in three parts, each easy to read on its own:

* :mod:`teop_hw.packing`: pure packing of a job into agents (cases A, B and C);
* :mod:`teop_hw.ledger`: the resource ledger and the release queues (first come first
  served per resource, admission for agents that book a robot);
* :mod:`teop_hw.jobbook`: the job book, a synchronous state machine that owns every running
  job's plan and makes every decision (release, return, replan, reconcile, fail).

This module only wires the job book to the network: the queryables J_Dist answers, the
hand-over of released agents (:meth:`JobDistributor.dispatch`, the one place an agent leaves
J_Dist), the standing orders it publishes and mu_seq, the sequence agent.
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
import secrets
import time
from typing import Any, Iterator, Mapping, Sequence

import msgspec

from . import protocol as wire
from . import walk
from .agent import MobileAgent
from .config import jobs_from_json
from .errors import AgentRejected, ConfigError, RunError, StorageError, TeopError
from .events import DiskAlarm, EventSink
from .jobbook import JobBook, JobState, SeqPlan
from .ledger import ReleaseQueues, ResourceLedger
from .migration import FENCE_MEMORY, Delivery, Liveness, hand_over
from .model import DISTRIBUTOR, Job, Site, Task
from .packing import carry, group_shared, pack_job, pack_sequence
from .security import SiteGuard, opened_by
from .sequence import Edit, EditError, SequenceAgent, StateTransitionDB
from .transport import Transport

log = logging.getLogger(__name__)

SAVE_RETRY_S = 0.5
"""How often J_Dist tries again to save a decision a full disk refused."""

STATUS_WAITING = 100
"""Waiting agents a status lists (the first in release order; ``waiting_count`` says how many)."""

MESSAGE_REFUSED = "message_refused"
"""The record of a robot-side message J_Dist's book refused: ``signer``, ``key``, ``reason``."""

_JobState, _SeqPlan = JobState, SeqPlan  # the names the state store and older callers use


class _JobsView(Mapping[str, JobState]):
    """Every job J_Dist knows: those in the book, and the ids of those compacted (ended)."""

    def __init__(self, book: JobBook) -> None:
        self._book = book

    def __getitem__(self, jid: str) -> JobState:
        return self._book.jobs[jid]

    def __contains__(self, jid: object) -> bool:
        return isinstance(jid, str) and self._book.known(jid)

    def __iter__(self) -> Iterator[str]:
        yield from self._book.ended
        yield from self._book.jobs

    def __len__(self) -> int:
        return len(self._book.jobs) + len(self._book.ended)


class JobDistributor:
    """J_Dist (Algorithm 1) as a service on its own Zenoh session: the job book's network."""

    def __init__(self, site: Site, transport: Transport) -> None:
        self.site = site
        self.transport = transport
        # no batching delay: scripts and `submit --wait` react to its records
        self.events = EventSink(transport, DISTRIBUTOR, flush_delay_s=0.0)
        self.inc = secrets.token_hex(4)
        """This distributor's incarnation: agents it issues carry it (kept in --state)."""
        self.book = JobBook(site, self, self.inc)
        self._entry_visits: dict[str, int] = {}
        self._sends = 0
        self._tasks: set[asyncio.Task] = set()
        self._seq_pending: dict[int, set[str]] = {}  # version -> robots not yet confirmed
        self.nodes = Liveness()
        self._cancelled: set[str] = set()
        self._recalled: set[str] = set()
        self._fenced: dict[tuple[str, str], int] = {}
        self._cancel_waits: dict[str, set[str]] = {}
        """Robot -> compacted cancelled jobs it may still be booked for (their cancel stays till it is not)."""
        self._control_version = 0
        self._sending: set[str] = set()
        self._parked: dict[str, dict[str, tuple[MobileAgent, int]]] = {}
        """Robot -> agents held here for its booked sequence while its host is down (no walk)."""
        self._store: Any = None
        self.alarm = DiskAlarm(emit=self.events.emit)
        """Says once that the disk of --state (or --events) is full and once that it has room."""
        self.unsaved: StorageError | None = None
        """Why the last decision is not on disk yet (its sends and records wait for the save)."""
        self._saved = asyncio.Event()
        self._saved.set()
        self._staged: list[tuple[MobileAgent | SequenceAgent, Sequence[str] | None]] = []
        self._save_due = False
        self.restored = False
        """True once state was loaded from --state."""
        from .recovery import Recovery

        self.recovery = Recovery(self)
        self.book.take_out = self._take_out
        self.book.forget = self._forget_orders
        self._unproven: set[str] = set()  # robot tokens seen, awaiting a signed lease renewal after them
        self.condition: dict[str, tuple[float, wire.Lease]] = {}
        """Robot -> (Unix time, its last lease renewal): how it said it is (link, battery, why out)."""

    @property
    def store(self) -> Any:
        """A StateStore when run with --state: then nothing of a decision leaves J_Dist (an
        agent, a record) before the decision is saved."""
        return self._store

    @store.setter
    def store(self, store: Any) -> None:
        self._store = store
        if store is not None:
            self.events.hold(self._save_soon)
        else:
            self.events.stop_holding()
            staged, self._staged = self._staged, []
            for agent, entries in staged:
                self._spawn(self._send(agent, entries))

    # -- the book's state, under the names callers use ---------------------------------------------
    @property
    def inc(self) -> str:
        return self._inc

    @inc.setter
    def inc(self, value: str) -> None:
        self._inc = value
        if "book" in self.__dict__:
            self.book.inc = value

    @property
    def ledger(self) -> ResourceLedger:
        return self.book.ledger

    @property
    def db(self) -> StateTransitionDB:
        return self.book.db

    @property
    def tasks(self) -> dict[str, Task]:
        return self.book.tasks

    @property
    def _jobs(self) -> _JobsView:
        return _JobsView(self.book)

    @property
    def paused(self) -> bool:
        return self.book.paused

    @paused.setter
    def paused(self, value: bool) -> None:
        self.book.pause(value)

    @property
    def pool(self) -> set[str]:
        return set(self.book.robots)

    # -- Effects: what the book's decisions do on the network -----------------------------------
    def emit(self, kind: str, **fields: Any) -> None:
        self.events.emit(kind, **fields)

    def send(self, agent: MobileAgent, entries: Sequence[str] | None) -> None:
        js = self.book.jobs.get(agent.job)
        robot = js.robot_of.get(agent.seq) if js is not None and not agent.serves.free else None
        if robot is not None and robot not in self.nodes and (
                robot not in self.recovery.lost or robot in self.book.holds):
            # Its robot's host is gone (crashed, frozen, cut off): a walk would find nobody to
            # serve, so the agent waits here until the host is back, the loss is decided, or
            # (a lost robot holding its ground) an operator clears it.
            self._parked.setdefault(robot, {})[agent.id] = (agent, agent.epoch)
            self.events.emit("agent_parked", agent=agent.id, job=agent.job, robot=robot,
                             reason=f"the host of {robot}, booked for this sequence, is down")
            return
        agent.booked_for = ""
        if (robot is not None and robot not in self.recovery.lost and robot not in self.book.holds
                and not self.transport.guarded):  # a signed agent's fields are J_Dist's word
            self.recovery.book_for(agent, robot)  # it may start there without a claim
        if entries is None and robot is not None and self.site.migration.policy == "guided":
            # the neighbour nearest the robot booked for its sequence first: it walks there anyway
            entries = walk.by_distance(self.site, self.site.distributor_neighbours, {robot})
        self.dispatch(agent, entries)

    def parked_agents(self) -> set[str]:
        """Agents released and kept here (their copy out is this one: no host holds it)."""
        return {aid for agents in self._parked.values() for aid, (a, epoch) in agents.items() if a.epoch == epoch}

    def unpark(self, robot: str) -> None:
        """Send on what waited for ``robot``'s host (parked again if it still must wait)."""
        for agent, epoch in self._parked.pop(robot, {}).values():
            if agent.epoch == epoch and self.book.current(*agent.key) is not None:  # not re-issued, not ended
                self.send(agent, None)

    def _on_node(self, node: str, alive: bool) -> None:
        if alive and node in self._parked:
            self.unpark(node)

    def cancelled(self, job_id: str) -> None:
        self._cancelled.add(job_id)
        self._orders_changed()

    def new_version(self, version: int) -> None:
        self._release_sequence_agents()

    # -- life cycle -------------------------------------------------------------------------------
    async def start(self) -> None:
        t = self.transport
        if await t.alive(t.key(wire.ALIVE_JDIST), timeout=0.5):
            raise RunError(f"a Job Distributor already runs on site {self.site.prefix}; stop it first")
        t.serve(t.key(wire.JDIST_CONTROL), self._on_control)
        t.serve(t.key(wire.JDIST_CONTROL_STATE), self._on_control_state)
        self.recovery.start()
        t.serve(t.key(wire.JDIST_RETURN), self.logged(self._on_return))
        t.serve(t.key(wire.JDIST_SUBMIT), self._on_submit)
        t.serve(t.key(wire.JDIST_STATUS), self._on_status)
        t.serve(t.key(wire.JDIST_RELEASE), self.logged(self._on_release))
        t.serve(t.key(wire.JDIST_EDIT), self._on_edit)
        t.serve(t.key(wire.JDIST_STDB), self._on_stdb)
        t.serve(t.key(wire.JDIST_FREED), self.logged(self._on_freed))
        t.watch_tokens(t.key(wire.ALIVE_ROBOTS), self._on_robot_token)
        self.nodes.watch(t, t.key(wire.ALIVE_NODES))
        self.nodes.listen(self._on_node)
        t.declare_token(t.key(wire.ALIVE_JDIST))

    def refused(self, key: str, reason: str) -> None:
        """Log a robot-side message the book refused (who signed it, where, why)."""
        who = opened_by()
        self.events.emit(MESSAGE_REFUSED, signer=who.name if who is not None else "", key=key[-120:],
                         reason=reason[:300])

    def logged(self, handler: Any) -> Any:
        """``handler`` whose refusals are also logged as :data:`MESSAGE_REFUSED` records."""
        async def run(payload: bytes, key: str) -> bytes:
            try:
                return await handler(payload, key)
            except AgentRejected as exc:
                self.refused(key, str(exc))
                raise
        return run

    async def learn_edits(self, robot: str, timeout: float = 1.0) -> int:
        """Ask a robot that joined for its state transition database and adopt it if it is
        newer (a J_Dist restarted without its state, or edits made through another one), so
        jobs run the site's current sequence, not version 0 of it. Returns the version."""
        t = self.transport
        key = t.key(wire.node_stdb(robot))
        try:
            w = wire.decode_reply(await t.request(key, b"", timeout=timeout), wire.StdbWire,
                                  what="state transition database")
            db = wire.stdb_of(w)
        except TeopError as exc:
            log.info("state transition database of %s: %s", robot, exc)
            return self.db.version
        old = self.db.version
        guard = t.guard
        if db.version > old and isinstance(guard, SiteGuard) and not t.local(key) and \
                not guard.vouches(_seq_granted(self.site.prefix, w.agent, db), w.grant):
            # Only an operator's signed edit changes the sequence: a database no grant of a
            # distributor covers is a robot's (or a thief's) word, not the site's.
            self.events.emit(MESSAGE_REFUSED, signer=robot, key=key[-120:],
                             reason=f"state transition database v{db.version} of {robot} carries no "
                                    "grant of this site's distributor" if not w.grant else
                                    f"state transition database v{db.version} of {robot}: its grant does "
                                    "not match (forged or altered)")
            return old
        if self.book.adopt(db):
            self.events.emit("sequence_adopted", version=db.version, robot=robot, previous=old,
                             reason=f"robot {robot} had a newer state transition database")
            self.persist()
        return self.db.version

    async def stop(self) -> None:
        self.recovery.stop()
        for task in list(self._tasks):
            task.cancel()
        await self.events.flush(1.0)
        self.events.close()

    # -- standing orders: cancelled jobs, recalled and fenced agents ----------------------------
    def control_state(self) -> wire.ControlState:
        jobs = self.book.jobs
        return wire.ControlState(
            self._control_version, self.inc, sorted(self._cancelled),
            sorted(a for a in self._recalled
                   if (js := jobs.get(a.split(":", 1)[0])) is not None and not js.finished),
            [(a, i, e) for (a, i), e in self._fenced.items()])

    def _orders_changed(self) -> None:
        """Standing orders changed: publish them (hosts also read them on start and lease)."""
        self._control_version += 1
        self.transport.publish(self.transport.key(wire.CONTROL_STATE), wire.encode(self.control_state()))

    def recall(self, aid: str) -> None:
        self._recalled.add(aid)
        self._orders_changed()

    def fence(self, aid: str, epoch: int) -> None:
        """Copies of ``aid`` below ``epoch`` are stale everywhere from now on."""
        self._fenced[(aid, self.inc)] = max(epoch, self._fenced.get((aid, self.inc), 0))
        if len(self._fenced) > FENCE_MEMORY:  # bounded: the oldest fence goes first
            del self._fenced[next(iter(self._fenced))]
        self._orders_changed()

    def _forget_orders(self, js: JobState) -> None:
        """An ended job left memory: prune the standing orders only it needed.

        Safe because every agent of a compacted job came home or was written off (fenced):
        no current copy is out, so its recalls can match nothing, and J_Dist refuses any claim
        for it. A cancel stays while a robot may still be booked for the job (waiting for an
        agent that will never come: the cancel is what frees it) until a lease renewal shows
        that robot in another state. Fences stay (the newest FENCE_MEMORY): a stale copy of that
        epoch may still be somewhere (a partitioned host, a robot lost mid-task) and must never act."""
        job = js.job.id
        self._recalled.difference_update(js.agents)
        if job not in self._cancelled:
            return
        booked = set(js.robot_of.values())
        if not booked:
            self._cancelled.discard(job)
        for robot in booked:
            self._cancel_waits.setdefault(robot, set()).add(job)

    def robot_state_seen(self, robot: str, job: str | None) -> None:
        """A lease renewal showed ``robot`` in a state of ``job`` (None: free): cancels of
        compacted jobs it is no longer booked for can go."""
        waits = self._cancel_waits.get(robot)
        if not waits:
            return
        for j in [j for j in waits if j != job]:
            waits.discard(j)
            if not any(j in w for w in self._cancel_waits.values()):
                self._cancelled.discard(j)
        if not waits:
            del self._cancel_waits[robot]

    async def _on_control_state(self, _payload: bytes, _key: str) -> bytes:
        return wire.encode(self.control_state())

    async def _on_control(self, payload: bytes, _key: str) -> bytes:
        """The operator's control plane: each order answered once applied, or refused."""
        d = wire.order_of(wire.decode(payload, wire.OperatorOrder, what="control message"))
        reply = await self.order(d)
        if self.unsaved is not None and d.get("op") != "status":
            raise AgentRejected(f"{self.unsaved}: order applied, it takes effect once it is saved")
        return wire.encode(reply)

    async def order(self, d: dict[str, Any]) -> dict[str, Any]:
        """Apply one operator order (also from scripts and the console); the reply says what
        was applied. Raises AgentRejected with the reason when it cannot be applied."""
        op = str(d.get("op"))
        if op != "status":
            try:
                self.saved_or_raise()
            except StorageError as exc:
                raise AgentRejected(f"{exc}: order not applied") from None
        if op in ("drain", "resume", "threshold", "clear"):
            name = d.get("robot")
            node = self.site.nodes.get(name) if isinstance(name, str) else None
            if node is None or node.robot is None:
                raise AgentRejected(f"{op}: {str(name)[:40]!r} is not a robot of site {self.site.name}")
            robot = node.id
            if op == "clear":
                return await self._clear(robot, str(d.get("by") or "operator")[:80], str(d.get("then") or "fail"))
            reply = await self._robot_order(robot, d)
            self.events.emit("operator_order", op=op, robot=robot, applied=reply.get("applied"))
            return reply
        if op == "cancel":
            name = d.get("job")
            state = self.book.state_of(name) if isinstance(name, str) else None
            if state is None:
                raise AgentRejected(f"cancel: no job {str(name)[:40]!r}")
            if state != "running":
                raise AgentRejected(f"cancel: job {name} has already ended ({state})")
            self.fail_job(str(name), "cancelled by the operator")
            return {"applied": f"job {name} cancelled"}
        if op in ("pause", "unpause"):
            self.book.pause(op == "pause")
            self.events.emit("distributor_paused" if self.paused else "distributor_resumed")
            self.persist()
            return {"applied": "distributor paused: no new agent is released"
                    if self.paused else "distributor resumed"}
        if op == "status":
            return self.status()
        raise AgentRejected(f"unknown order {op[:40]!r} "
                            "(drain, resume, threshold, clear, cancel, pause, unpause, status)")

    async def _robot_order(self, robot: str, d: dict[str, Any]) -> dict[str, Any]:
        """Forward an order to the robot's host; its reply, or AgentRejected with the reason."""
        op = str(d.get("op"))
        t = self.transport
        res = await hand_over(t, t.key(wire.node_control(robot)), wire.encode(d),
                              timeout=self.site.migration.ack_timeout_s,
                              alive=lambda: robot in self.nodes, give_up_s=5.0)
        if res.delivery is Delivery.ACKED:
            return dict(wire.decode_reply(res.reply, wire.RobotReply, what=f"answer of {robot} to {op}"))
        if res.delivery is Delivery.REFUSED:
            raise AgentRejected(f"{op} {robot}: {res.reason}")
        raise AgentRejected(f"{op} {robot}: its host is not running ({res.reason})")

    # -- robots held out of service after a failed task ---------------------------------------------
    def take_out_held(self, robot: str, reason: str) -> None:
        """A lost robot's host is back without what its hold keeps (restarted): out of service."""
        self._take_out(robot, reason)

    def _take_out(self, robot: str, reason: str) -> None:
        """A task failed on ``robot`` and its zone is held: drain it (its host also drains
        itself; this reaches one that did not, and claims from it are refused meanwhile)."""
        self._spawn(self._drain_held(robot, reason))

    async def _drain_held(self, robot: str, reason: str) -> None:
        try:
            reply = await self._robot_order(robot, {"op": "drain", "robot": robot, "reason": reason})
        except AgentRejected as exc:
            log.info("robot %s held out of service, not drained: %s", robot, exc)
            return
        self.events.emit("operator_order", op="drain", robot=robot, applied=reply.get("applied"), by=DISTRIBUTOR,
                         reason=reason)

    async def _clear(self, robot: str, by: str, then: str = "fail") -> dict[str, Any]:
        """``teop fleet clear``: the operator has seen to the robot; release what it held and
        put it back in the pool. For a robot lost mid-task ``then`` decides its task's fate."""
        holds = self.book.holds.get(robot)
        if not holds:
            raise AgentRejected(f"clear: {robot} holds nothing (no failed task or loss keeps it out of service)")
        try:
            self.book.check_clear(robot, then)
        except EditError as exc:
            raise AgentRejected(str(exc)) from None
        lost = self.book.lost_task(robot)
        if then == "restart" and lost is not None:
            # The robot, put back at the task's start, must be in that state before the agent goes.
            if robot not in self.nodes:
                raise AgentRejected(f"clear {robot} --then restart: its host is not running; start it "
                                    "first (it stays out of service), then clear")
            js, agent = lost
            state = msgspec.to_builtins(wire.state_wire(agent.serves))
            await self._robot_order(robot, {"op": "restart", "robot": robot, "state": state,
                                            "done": sorted(js.seqs[agent.seq].done)})
            self.recovery.lost.discard(robot)
        released = self.book.clear(robot, by, then)
        self.unpark(robot)
        self.persist()
        try:
            reply = await self._robot_order(robot, {"op": "resume", "robot": robot})
            back = str(reply.get("applied", f"{robot} is in the pool"))
        except AgentRejected as exc:
            back = f"not resumed ({exc}); it joins the pool when its host starts"
        self.events.emit("operator_order", op="clear", robot=robot, applied=back, by=by, resources=released,
                         then=then if lost is not None else None)
        fate = {"fail": "its job failed", "rerun": "its task runs again on another robot",
                "restart": f"{robot} runs its task again from the start"}[then] if lost is not None else ""
        return {"applied": f"{robot} cleared: released {', '.join(released) or 'nothing'}; "
                           f"{fate + '; ' if fate else ''}{back}",
                "released": released, "then": then if lost is not None else None}

    # -- pool -------------------------------------------------------------------------------------
    def _on_robot_token(self, key: str, alive: bool) -> None:
        robot = key.rsplit("/", 1)[-1]
        node = self.site.nodes.get(robot)
        if node is None or node.robot is None:  # a token anyone could declare: never in the pool
            self.events.emit("message_rejected", node=DISTRIBUTOR, key=key[:200], signer="",
                             reason=f"liveliness token for {robot[:40]!r}, not a robot of this site")
            return
        if alive and self.transport.guarded and robot not in self.pool:
            self._unproven.add(robot)  # a token carries no signature: a signed lease renewal sent
            return                     # after it, saying the robot is in the pool, must prove it
        self._unproven.discard(robot)
        self._pool_changed(robot, alive)

    def lease_proved(self, robot: str, in_pool: bool) -> None:
        """A signed lease renewal from ``robot``: a token waiting for that proof joins the pool."""
        if robot in self._unproven and in_pool:
            self._unproven.discard(robot)
            self._pool_changed(robot, True)

    def _pool_changed(self, robot: str, alive: bool) -> None:
        if alive:
            self._spawn(self.learn_edits(robot))
            holds = [h for h in self.book.holds.get(robot, ()) if h.cause == "failed"]
            if holds:  # back (a restarted host) while its failed task's zone is held: out again
                self._take_out(robot, holds[-1].reason)  # (a lost one's lease renewal decides)
            self.book.robot_joined(robot)
        else:
            self.book.robot_left(robot)
        self.persist()

    # -- submission and status --------------------------------------------------------------------
    def submit(self, jobs: Sequence[Job] | Any, source: str = "<submit>") -> list[str]:
        """Accept jobs (already validated); they may arrive at any time. Edits made so far
        apply to them from the start; a job naming a task an edit deleted is refused
        (ConfigError), and so is the whole batch with it.

        The jobs are accepted only once saved (with --state): a save that fails takes them
        back and raises StorageError, so nothing of them runs."""
        self.saved_or_raise()
        order, mark = self.book.next_order, self.events.held
        accepted = self.book.submit(list(jobs), source, release=False)
        theirs = self.events.held
        if not self.persist():
            self.book.withdraw(accepted, order)
            self.events.discard_held(mark, theirs)  # their job_submitted records: they were not taken
            assert self.unsaved is not None
            raise self.unsaved
        self.book.try_release()
        self.persist()  # if this save fails, the releases wait for it; the jobs are on disk
        return accepted

    async def _on_submit(self, payload: bytes, _key: str) -> bytes:
        try:
            data = wire.decode(payload, wire.Submission, what="submission")
            source = data.source
            jobs = jobs_from_json(data.jobs, source, self.site, taken=self._jobs)
            accepted = self.submit(jobs, source)
        except StorageError as exc:
            raise ValueError(f"{exc}: nothing accepted") from None
        except (ValueError, AttributeError) as exc:
            raise ValueError(f"malformed submission: {exc}") from None
        except ConfigError as exc:
            raise ValueError(str(exc)) from None
        return wire.encode(wire.SubmitReply(accepted))

    async def _on_status(self, _payload: bytes, _key: str) -> bytes:
        return wire.encode(self.status())

    async def _on_stdb(self, _payload: bytes, _key: str) -> bytes:
        w = wire.stdb_wire(self.db)
        guard = self.transport.guard
        if not isinstance(guard, SiteGuard):
            return wire.encode(w)
        # Granted as a mu_seq copy is: a host that fetched it can show J_Dist's word for it later.
        agent = f"stdb-v{self.db.version}"
        grant = guard.grant(_seq_granted(self.site.prefix, agent, self.db))
        return wire.encode(wire.StdbWire(w.version, w.edits, agent, grant))

    def status(self) -> dict[str, Any]:
        book = self.book
        jobs: dict[str, str] = {jid: "failed" if r else "done" for jid, r in book.ended.items()}
        jobs.update({jid: ("failed" if js.failed else "done" if js.finished else "running")
                     for jid, js in book.jobs.items()})
        reasons = {jid: r for jid, r in book.ended.items() if r}
        reasons.update({jid: js.failed for jid, js in book.jobs.items() if js.failed})
        return {
            "robots": sorted(book.robots),
            "held": self.ledger.snapshot(),
            "on_hold": {robot: [h.to_json() for h in hs] for robot, hs in sorted(book.holds.items())},
            "waiting": book.waiting(STATUS_WAITING),
            "waiting_count": len(book.queues),
            "active_sequences": sorted(f"{j}.{s}" for j, s in book.active),
            "stdb_version": self.db.version,
            "jobs": jobs,
            "plans": {jid: js.plans() for jid, js in book.jobs.items() if not js.finished},
            "reasons": reasons,
            "paused": self.paused,
            "lost_robots": sorted(self.recovery.lost),
            "fleet": self.fleet(),
            # what J_Dist remembers: flat in the jobs already finished (ended ids up to their limit)
            "memory": {"jobs": len(book.jobs), "ended_ids": len(book.ended), "ended_limit": book.ended.limit,
                       "waiting_agents": len(book.queues), "fences": len(self._fenced),
                       "cancels": len(self._cancelled), "recalls": len(self._recalled)},
        }

    def fleet(self) -> dict[str, dict[str, Any]]:
        """Every robot of the site as the operator needs it: in the pool or not and why,
        its host, link and battery as its last lease renewal said (``report_age_s`` ago)."""
        out: dict[str, dict[str, Any]] = {}
        now = time.time()
        for node in self.site.robot_nodes:
            robot = node.id
            seen, lease = self.condition.get(robot, (None, None))
            holds = self.book.holds.get(robot) or []
            in_pool = robot in self.book.robots
            if holds:  # out of service where it stands, until an operator clears it
                h = holds[-1].to_json()
                why = (f"held: lost during task {h.get('task') or '?'} of job {h.get('job')}" if h.get("cause") == "lost"
                       else f"held: {h.get('reason') or 'a failed task'}")
            elif robot in self.recovery.lost:
                why = "lost: no lease renewal, it stopped where it was"
            elif robot not in self.nodes:
                why = "its host is not running"
            elif lease is not None and lease.out:
                why = _out_words(lease, in_pool)
            else:
                why = "" if in_pool else "not in the pool"
            out[robot] = {
                "pool": in_pool and not holds and robot not in self.recovery.lost,
                "why": why,
                "host": robot in self.nodes,
                "lost": robot in self.recovery.lost,
                "held": [h.to_json() for h in holds],
                "link": lease.link or None if lease is not None else None,
                "battery_mv": lease.battery_mv if lease is not None else None,
                "threshold_mv": lease.threshold_mv if lease is not None else None,
                "report_age_s": round(now - seen, 1) if seen is not None else None,
            }
        return out

    def fail_job(self, job_id: str, reason: str) -> None:
        """Give up on a job (operator or run timeout); its agents are recalled."""
        if self.book.fail_job(job_id, reason):
            self.persist()

    def agents_out(self) -> set[str]:
        """Agents released and not yet back (or written off)."""
        return self.book.agents_out()

    def unfinished(self) -> list[str]:
        return self.book.unfinished()

    @staticmethod
    def plan_for(js: JobState, agent: MobileAgent) -> list[str]:
        return JobBook.plan_for(js, agent)

    # -- sending agents out -----------------------------------------------------------------------
    def _spawn(self, coro) -> None:
        task = asyncio.ensure_future(coro)
        self._tasks.add(task)
        task.add_done_callback(self._tasks.discard)

    def dispatch(self, agent: MobileAgent | SequenceAgent, entries: Sequence[str] | None = None) -> None:
        """Send an agent out; from now until a neighbour acks it J_Dist has it in custody.
        The one place an agent leaves J_Dist: with --state, once its release is saved."""
        self._sending.add(agent.id)
        if self.store is None:
            self._spawn(self._send(agent, entries))
            return
        self._staged.append((agent, entries))
        self._save_soon()

    def persist(self) -> bool:
        """One transaction per decision when run with --state (no-op otherwise). Called
        before the loop runs again, so a decision is saved before its sends and records
        leave. False when the save failed (a full disk): they wait, and J_Dist tries again
        until it can save, saying once that the disk is full and once that it has room."""
        if self.store is None:
            self.book.dirty.clear()
            return True
        try:
            self.store.save(self, force=self.unsaved is not None)
        except StorageError as exc:
            if self.unsaved is None:
                self._saved.clear()
                self._spawn(self._save_until_room())
            self.unsaved = exc
            self.alarm.failed("state", exc, "decisions wait until they are saved; nothing new is "
                                            "accepted until there is room")
            return False
        if self.unsaved is not None:
            self.unsaved = None
            self._saved.set()
            self.alarm.cleared("state")
        self.events.release()
        staged, self._staged = self._staged, []
        for agent, entries in staged:
            self._spawn(self._send(agent, entries))
        return True

    def saved_or_raise(self) -> None:
        """StorageError if a decision still waits for the disk (and saving it fails again):
        asked for something new, J_Dist takes nothing it could not save."""
        if self.unsaved is not None and not self.persist():
            raise self.unsaved

    async def until_saved(self) -> None:
        """Wait until every decision so far is on disk (at once without --state)."""
        await self._saved.wait()

    def _save_soon(self) -> None:
        """A record or a send waits for its decision's save: save on the next loop turn at
        the latest (a decision's own persist() comes first)."""
        if self._save_due:
            return
        self._save_due = True
        with contextlib.suppress(RuntimeError):  # no loop: the next persist() sends them
            asyncio.get_running_loop().call_soon(self._save_now)

    def _save_now(self) -> None:
        self._save_due = False
        if self.unsaved is None:
            self.persist()

    async def _save_until_room(self) -> None:
        while self.unsaved is not None:
            await asyncio.sleep(SAVE_RETRY_S)
            self.persist()

    async def _send(self, agent: MobileAgent | SequenceAgent, entries: Sequence[str] | None = None) -> None:
        """Hand a released agent to one of J_Dist's neighbours; it is never dropped: a
        neighbour that is down or refuses is skipped, one that died with the outcome unknown
        leaves the agent in doubt, for the recovery audit to settle."""
        entries = list(entries or self.site.distributor_neighbours)
        delay = 0.05
        try:
            while True:
                tried: set[str] = set()
                for _ in entries:
                    left = [n for n in entries if n not in tried]
                    dst = left[0] if isinstance(agent, SequenceAgent) else \
                        min(left, key=lambda n: self._entry_visits.get(n, -1))
                    tried.add(dst)
                    self._sends += 1
                    self._entry_visits[dst] = self._sends
                    agent.hop_seq += 1
                    agent.hops += 1
                    res = await hand_over(self.transport, self.transport.key(wire.node_inbox(dst)),
                                          agent.to_bytes(), timeout=self.site.migration.ack_timeout_s,
                                          alive=lambda d=dst: d in self.nodes)  # type: ignore[misc]
                    if res.delivery is Delivery.ACKED:
                        self.events.emit("agent_hop", agent=agent.id, src=DISTRIBUTOR, dst=dst)
                        return
                    if res.delivery is Delivery.IN_DOUBT:
                        self.events.emit("agent_in_doubt", agent=agent.id, src=DISTRIBUTOR, dst=dst,
                                         reason=res.reason)
                        if isinstance(agent, MobileAgent):
                            self.recovery.schedule_audit(self.site.migration.safety_delay_s)
                        return
                    agent.hops -= 1
                    log.info("release of %s to %s: %s %s", agent.id, dst, res.delivery.value, res.reason)
                await asyncio.sleep(delay)
                delay = min(2.0, delay * 2)
        finally:
            self._sending.discard(agent.id)

    # -- agents and reports coming back -----------------------------------------------------------
    async def _on_return(self, payload: bytes, _key: str) -> bytes:
        w = wire.decode_inbox(payload)
        if isinstance(w, wire.SequenceWire):
            self._sequence_back(wire.sequence_agent_of(w, site=self.site.prefix))
            return wire.ACK
        agent = MobileAgent.from_wire(w, site=self.site.prefix)
        if self.book.agent_returned(agent, self.recovery.runner(agent.key)):
            self.recovery.returned(agent.id)
        if not self.persist():
            await self.until_saved()  # acknowledged once saved: the host keeps it meanwhile
        return wire.ACK

    async def _on_freed(self, payload: bytes, _key: str) -> bytes:
        """A robot ended its part of a job because an edit left it nothing to do."""
        d = wire.decode(payload, wire.Freed, what="report that a robot is free")
        self.book.freed(d.job, d.seq, d.robot)
        if not self.persist():
            await self.until_saved()
        return wire.ACK

    async def _on_release(self, payload: bytes, _key: str) -> bytes:
        """A resident agent relinquishes hand-off resources its robot has left (mid-task)."""
        d = wire.decode(payload, wire.Release, what="release")
        if not d.inc:  # a missing field is a refusal, never J_Dist's own value
            raise AgentRejected(f"release of {d.agent[:40]!r} by {d.robot[:40]!r} names no incarnation (inc)")
        self.book.resource_released(d.agent, d.epoch, d.inc, d.robot, d.resources)
        if not self.persist():
            await self.until_saved()
        return wire.ACK

    def relinquish(self, agent: MobileAgent) -> None:
        self.recovery.returned(agent.id)
        self.book.relinquish(agent)

    def _try_release(self) -> None:
        self.book.try_release()

    # -- on-the-fly programming -----------------------------------------------------------------
    async def _on_edit(self, payload: bytes, _key: str) -> bytes:
        try:
            edit = Edit.from_json(wire.decode(payload, wire.Record, what="edit"))
        except (ValueError, KeyError, TypeError) as exc:
            raise ValueError(f"malformed edit: {exc}") from None
        try:
            self.saved_or_raise()
            version = self.edit(edit)
        except StorageError as exc:
            raise ValueError(f"{exc}: edit not applied") from None
        except EditError as exc:
            raise ValueError(str(exc)) from None
        if self.unsaved is not None:
            raise ValueError(f"{self.unsaved}: edit applied, it takes effect once it is saved")
        return wire.encode(wire.EditReply(version))

    def edit(self, *edits: Edit) -> int:
        """Apply edits to the sequence (Python API; ``teop edit`` calls it over Zenoh), as
        one new database version carried by one sweep of mu_seq. Every edit is checked
        against every job in flight first.

        Returns the new version. A bad edit raises EditError and changes nothing (in a
        batch, the edits before it stay applied only if they were valid on their own)."""
        try:
            return self.book.edit(*edits)
        finally:
            self.persist()

    def _release_sequence_agents(self) -> None:
        """mu_seq: a copy per robot (at most 16), so the new version spreads in parallel
        along shortest paths instead of one long sweep."""
        robots = sorted(self.book.robots)
        if not robots:
            return
        entries = list(self.site.distributor_neighbours)
        copies = max(1, min(len(robots), 16))
        self._seq_pending[self.db.version] = set(robots)
        self._spawn(self._watch_sequence(self.db.version))
        for i in range(copies):
            targets = robots[i::copies]
            agent = SequenceAgent(id=f"mu_seq-v{self.db.version}-{i + 1}", site=self.site.prefix,
                                  db=StateTransitionDB(self.db.version, list(self.db.edits)),
                                  targets=targets, released_ts=time.time())
            self.events.emit("sequence_released", agent=agent.id, version=self.db.version,
                             targets=agent.targets)
            # Enter the network at the neighbour nearest to this copy's robots.
            entry = walk.nearest(self.site, entries, set(targets))
            self.dispatch(agent, [entry] + [e for e in entries if e != entry])

    async def _watch_sequence(self, version: int, wait_s: float = 3.0) -> None:
        """A copy of mu_seq that has not reported back in time is sent again, straight to
        the robots it had (a copy can be lost with a host, or stall)."""
        for attempt in range(3):
            await asyncio.sleep(wait_s)
            left = self._seq_pending.get(version, set()) & self.book.robots
            if not left or version != self.db.version:
                break
            again = SequenceAgent(id=f"mu_seq-v{version}-again{attempt + 1}", site=self.site.prefix,
                                  db=StateTransitionDB(self.db.version, list(self.db.edits)),
                                  targets=sorted(left), released_ts=time.time())
            self.events.emit("sequence_released", agent=again.id, version=version, targets=again.targets)
            self.dispatch(again, sorted(left))
        self._seq_pending.pop(version, None)

    def _sequence_back(self, seq_agent: SequenceAgent) -> None:
        self.events.emit("sequence_done", agent=seq_agent.id, version=seq_agent.db.version,
                         updated=seq_agent.updated, missed=seq_agent.missed, hops=seq_agent.hops)
        self._seq_pending.get(seq_agent.db.version, set()).difference_update(seq_agent.updated)
        missed = [r for r in seq_agent.missed if r in self.book.robots]
        if missed and seq_agent.db.version == self.db.version and seq_agent.retries < 3:
            again = SequenceAgent(id=f"{seq_agent.id}r", site=self.site.prefix, db=seq_agent.db,
                                  targets=missed, released_ts=seq_agent.released_ts,
                                  retries=seq_agent.retries + 1)
            self.dispatch(again, missed)


def _seq_granted(prefix: str, agent: str, db: StateTransitionDB) -> dict[str, Any]:
    """What J_Dist's grant over a database covers, as for a mu_seq copy carrying it."""
    return {"type": "sequence", "site": prefix, "id": agent, "db": db.to_json()}


def _out_words(lease: wire.Lease, in_pool: bool) -> str:
    """A host's draining reason in the operator's words."""
    why = lease.out
    if why == "battery":
        mv, lim = lease.battery_mv, lease.threshold_mv
        why = "battery low" + (f": {mv:.0f} mV, below its threshold {lim:.0f} mV" if mv and lim else "")
        why += "; rejoins once charged"
    elif why == "operator":
        why = "drained by the operator (`teop fleet resume` brings it back)"
    elif why == "shutdown":
        why = "its host is stopping"
    return f"leaves the pool after its job: {why}" if in_pool else why


__all__ = ["JobDistributor", "ReleaseQueues", "ResourceLedger", "carry", "group_shared", "pack_job",
           "pack_sequence"]
