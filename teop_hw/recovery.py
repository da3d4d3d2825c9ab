"""Leases, fencing and the recovery of lost agents: the distributor's side of faults.

Timing argument (the README's "Leases and fencing" says the same):

* A robot renews its lease with the distributor every ``lease_s / 4``. A renewal counts
  from the moment the robot *sent* it, so the robot's own idea of its lease always ends no
  later than the distributor's (``last renewal received + lease_s``).
* Every driver call of a task goes through the robot's lease gate: once the lease has run
  out, the robot stops its motors and holds the task until a renewal succeeds.
* The distributor declares a robot lost only when it has heard nothing from it for
  ``lease_s + safety_delay_s``. By then the robot has been standing still for at least
  ``safety_delay_s`` (which covers clock-rate drift and the last message in flight), so
  the lost robot and the robot that takes over its re-issued agent never move at once.
* A re-issued agent carries ``epoch + 1``; every host, and the distributor's claim check
  before a task starts, refuses a lower epoch, so a stale copy that resurfaces (a paused
  host resumed, a partition healed) cannot start a task.

Agents lost while roaming (with a relay host, or in doubt after a hand-over) are found by
a custody audit: every live host says which agents it holds; an agent out in the ledger
that no host holds twice in a row is re-issued with the same state it served.

Bookings (unsigned sites): an agent released for a sequence whose robot is already booked
carries ``booked_for = ROBOT@TOKEN`` and that robot starts it without a claim round trip,
if its lease is valid, its token is that one and no return of its own is still unanswered.
So the distributor knows of at most one copy that may run there unclaimed (the first
booked one of the sequence, once the previous agent is home), and treats it as running
when the robot is lost, as it treats a claimed one. The token changes at every start of
the distributor and every loss of the robot (a robot learns it with each lease), so no
booking outlives the lease it was made under; a booked copy that no host holds is
re-issued only after its robot has fenced it (``revoke``) or been declared lost.
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
import secrets
import time
from typing import Any, Awaitable, Callable, Protocol

from . import protocol as wire
from .agent import MobileAgent
from .errors import AgentRejected, StorageError, TransportError
from .events import EventSink
from .jobbook import JobBook, JobState
from .migration import Liveness
from .model import Site
from .transport import Transport

log = logging.getLogger(__name__)


Handler = Callable[[bytes, str], Awaitable[bytes]]


class RecoveryHost(Protocol):
    """What recovery needs of its distributor: the book it decides with, the network, the save
    gate, and the few distributor moves a lease or a loss sets off."""

    site: Site
    transport: Transport
    book: JobBook
    events: EventSink
    nodes: Liveness
    condition: dict[str, tuple[float, wire.Lease]]
    unsaved: StorageError | None
    sending: set[str]  # agents handed to a neighbour, not yet acked

    def logged(self, handler: Handler) -> Handler: ...

    def refused(self, key: str, reason: str) -> None: ...

    def persist(self) -> bool: ...

    async def until_saved(self) -> None: ...

    def lease_proved(self, robot: str, in_pool: bool) -> None: ...

    def take_out(self, robot: str, reason: str) -> None: ...

    def unpark(self, robot: str) -> None: ...

    def parked_agents(self) -> set[str]: ...

    async def robot_order(self, robot: str, d: dict[str, Any]) -> dict[str, Any]: ...


class Recovery:
    """Robot leases, claims, custody audits and re-issue, for one distributor (:class:`RecoveryHost`)."""

    def __init__(self, jd: RecoveryHost) -> None:
        self.jd = jd
        self.seen: dict[str, float] = {}  # robot -> monotonic time of its last lease or claim
        self.resident: dict[str, tuple[str, str, int]] = {}  # robot -> agent running on it
        self.lost: set[str] = set()  # declared lost; told so when it renews again
        self.started = time.monotonic()
        self._tasks: set[asyncio.Task] = set()
        self._audit_due: float | None = None
        self._down_at: dict[str, float] = {}  # node -> monotonic time its token last vanished
        self._tokens: dict[str, str] = {}  # robot -> booking token (new per start and per loss)
        self.booked: dict[tuple[str, str, int], str] = {}  # copy released booked -> robot
        self.claims = 0  # claims answered (bookings spare them)

    # -- life cycle -----------------------------------------------------------------------------
    def start(self) -> None:
        t = self.jd.transport
        self.started = time.monotonic()
        t.serve(t.key(wire.JDIST_LEASE), self.jd.logged(self._on_lease))
        t.serve(t.key(wire.JDIST_CLAIM), self.jd.logged(self._on_claim))
        t.serve(t.key(wire.JDIST_DOUBT), self._on_doubt)
        self.jd.nodes.listen(self._on_node)
        self._spawn(self._watchdog())
        for _js, agent in self.jd.book.out_agents():  # restarted with saved state: its bookings stand
            if agent.booked_for:
                self.booked[agent.key] = agent.booked_for.split("@", 1)[0]
        if any(js.out for js in self.jd.book.jobs.values()):
            # Restarted with saved state: agents are somewhere; look once hosts had time to renew.
            self.schedule_audit(self.spec.lease_s + self.spec.safety_delay_s)

    def stop(self) -> None:
        for task in list(self._tasks):
            task.cancel()

    def _spawn(self, coro: Any) -> None:
        task = asyncio.ensure_future(coro)
        self._tasks.add(task)
        task.add_done_callback(self._tasks.discard)

    @property
    def spec(self):
        return self.jd.site.migration

    # -- the robots' side: leases, claims and bookings ------------------------------------------
    def token_of(self, robot: str) -> str:
        token = self._tokens.get(robot)
        if token is None:
            token = self._tokens[robot] = secrets.token_hex(6)
        return token

    def book_for(self, agent: MobileAgent, robot: str) -> None:
        """Release ``agent`` to ``robot``, booked for its sequence: no claim there."""
        agent.booked_for = f"{robot}@{self.token_of(robot)}"
        self.booked[agent.key] = robot

    def _robot(self, robot: str) -> str:
        node = self.jd.site.nodes.get(robot)
        if node is None or node.robot is None:
            raise AgentRejected(f"{robot[:40]!r} is not a robot of this site")
        return robot

    async def _on_lease(self, payload: bytes, _key: str) -> bytes:
        d = wire.decode(payload, wire.Lease, what="lease renewal")
        robot = self._robot(d.robot)
        resident = tuple(d.resident) if d.resident is not None else None
        self.seen[robot] = time.monotonic()
        self.jd.lease_proved(robot, d.in_pool)
        self.jd.condition[robot] = (time.time(), d)  # how it is, for the operator's status
        self.jd.book.robot_seen(robot, d.state.job if d.state is not None else None)
        lost = robot in self.lost
        held, resumed = "", False
        if lost:
            self.lost.discard(robot)
            state = wire.state_of(d.state)
            if self.jd.book.robot_back(robot, resident, state) or (
                    not self.jd.book.holds.get(robot) and robot in self.jd.book.stakes()):
                # Back before anyone cleared it, with its agent (or its agent came home, and it is
                # still booked for that sequence): the job goes on where it stopped.
                resumed, lost = True, False
                if resident is not None:
                    self.resident[robot] = resident
            else:
                self.resident.pop(robot, None)
                kept = self.jd.book.holds.get(robot)
                if kept:
                    held = kept[-1].reason
                    self.jd.take_out(robot, held)
                self.jd.events.emit("robot_reconnected", robot=robot, held=bool(kept),
                                    reason="declared lost earlier; " + (
                                        "its zone stays held until an operator clears it" if kept else
                                        "its stale agents were dropped"))
            self.jd.persist()
        elif resident is not None and (cur := self._current(*resident)) is not None:
            holder = cur[0].robot_of.get(cur[1].seq)
            if holder == robot:
                self.resident[robot] = resident
            else:
                # Only the robot the book has for that sequence runs its agent: a false name is
                # ignored (logged), the real holder's claim and residency stand.
                self.jd.refused(_key, f"lease of {robot} names {resident[0][:40]!r} as resident, whose "
                                      f"sequence the book has on {holder or 'no robot'}")
        elif resident is None:
            self.resident.pop(robot, None)
        return wire.encode(wire.LeaseGrant(ok=True, lost=lost, inc=self.jd.book.inc,
                                           control_version=self.jd.book.orders.version,
                                           token=self.token_of(robot), held=held, resumed=resumed))

    async def _on_claim(self, payload: bytes, _key: str) -> bytes:
        """A robot asks, before a task starts, whether its agent is the current copy."""
        d = wire.decode(payload, wire.Claim, what="claim")
        robot = self._robot(d.robot)
        aid, inc, epoch = d.agent
        self.claims += 1
        if robot in self.lost:
            return wire.encode(wire.ClaimVerdict(ok=False, lost=True))
        if robot in self.jd.book.holds:
            # Out of service after a failed task until an operator clears it: no task, and the
            # agent, not stale, moves on to another robot.
            return wire.encode(wire.ClaimVerdict(ok=False))
        found = self._current(aid, inc, epoch)
        if found is None:
            return wire.encode(wire.ClaimVerdict(ok=False, stale=True))
        js, agent = found
        if js.finished or agent.seq != d.seq:
            return wire.encode(wire.ClaimVerdict(ok=False, stale=True))
        # One copy runs on one robot: a second copy of it (a re-send after a restart, a hand-over
        # in doubt) claimed by another robot while the first robot is not lost is refused.
        holder = js.robot_of.get(agent.seq)
        twin = next((r for r, res in self.resident.items() if res == (aid, inc, epoch) and r != robot), None)
        for other in (holder, twin):
            if other is not None and other != robot and other not in self.lost:
                self.jd.events.emit("agent_rejected", agent=aid, node=robot,
                                    reason=f"claimed by {robot} while {other} holds its sequence")
                return wire.encode(wire.ClaimVerdict(ok=False, stale=True))
        if self.jd.unsaved is not None and not self.jd.persist():
            # The disk is full: no task starts unsaved. Refused once the robot's ask has timed
            # out (its host then backs off instead of walking the agent on at once); the agent
            # asks again, and is judged afresh then.
            with contextlib.suppress(asyncio.TimeoutError):
                await asyncio.wait_for(self.jd.until_saved(), self.spec.ack_timeout_s + 0.2)
            return wire.encode(wire.ClaimVerdict(ok=False))
        self.seen[robot] = time.monotonic()
        was = self.resident.get(robot), js.robot_of.get(agent.seq)
        self.resident[robot] = (aid, inc, epoch)
        self.jd.book.claimed(js, agent, robot)
        if not self.jd.persist():  # not saved: the claim did not happen (the agent asks again)
            self._undo_claim(robot, js, agent.seq, *was)
            return wire.encode(wire.ClaimVerdict(ok=False))
        return wire.encode(wire.ClaimVerdict(ok=True))

    def _undo_claim(self, robot: str, js: JobState, seq: int, resident: "tuple[str, str, int] | None",
                    holder: str | None) -> None:
        if resident is None:
            self.resident.pop(robot, None)
        else:
            self.resident[robot] = resident
        if holder is None:
            js.robot_of.pop(seq, None)
        else:
            js.robot_of[seq] = holder

    def runner(self, key: tuple[str, str, int]) -> str | None:
        """The robot the book has running this copy (claimed, or held where it stood), if any.
        (A booked copy of an unsigned site may not have started: a recall of it is no lie.)"""
        robot = next((r for r, res in self.resident.items() if res == key), None)
        if robot is None:
            robot = next((h.robot for hs in self.jd.book.holds.values() for h in hs if h.agent == key[0]), None)
        return robot

    def returned(self, aid: str) -> None:
        """An agent came home: the robot it ran on holds nothing of it any more."""
        for robot in [r for r, res in self.resident.items() if res[0] == aid]:
            del self.resident[robot]
        for key in [k for k in self.booked if k[0] == aid]:
            del self.booked[key]

    async def _on_doubt(self, payload: bytes, _key: str) -> bytes:
        d = wire.decode(payload, wire.Doubt, what="doubt report")
        self.jd.events.emit("agent_in_doubt_reported", agent=list(d.agent), node=d.node, reporter=d.reporter)
        self.schedule_audit(self.spec.safety_delay_s)
        return b"ack"

    def _current(self, aid: str, inc: str, epoch: int) -> tuple[JobState, MobileAgent] | None:
        """The job and agent if (aid, inc, epoch) is the copy now out, else None."""
        return self.jd.book.current(aid, inc, epoch)

    # -- deciding: robots lost, agents lost -------------------------------------------------------
    def _on_node(self, node: str, alive: bool) -> None:
        if alive:
            return
        self._down_at[node] = time.monotonic()
        self.jd.events.emit("node_down", node=node)
        self.schedule_audit(self.spec.safety_delay_s)

    def stakes(self) -> set[str]:
        """Robots that hold something: an agent running, or a sequence booked."""
        return set(self.resident) | self.jd.book.stakes()

    async def _watchdog(self) -> None:
        limit = self.spec.lease_s + self.spec.safety_delay_s
        while True:
            await asyncio.sleep(min(0.1, limit / 10))
            now = time.monotonic()
            for robot in sorted(self.stakes() - self.lost):
                last = self.seen.get(robot, self.started)
                if now - last > limit:
                    self.robot_lost(robot, f"no lease renewal for {now - last:.1f} s")
            if self._audit_due is not None and now >= self._audit_due:
                self._audit_due = None
                self._spawn(self._audit_logged())

    def robot_lost(self, robot: str, reason: str) -> None:
        """The robot has stood still for at least the safety delay. What its agent holds on
        the floor stays held (it may stand there); the job book takes back the rest."""
        jd = self.jd
        self.lost.add(robot)
        self._tokens.pop(robot, None)  # its bookings die with this lease
        res = self.resident.pop(robot, None)
        started = res is not None
        booked = self._booked_on(robot)
        if res is None and booked:
            res = booked[0]  # it may have started unclaimed: the first booked copy counts as running
        cur = self._current(*res) if res is not None else None
        data = sorted(r for r in cur[1].resources if not jd.site.resources[r].physical) if cur else []
        quiet_s = time.monotonic() - self.seen.get(robot, self.started)
        jd.events.emit("robot_lost", robot=robot, reason=reason, agent=res[0] if res else None,
                       **({"started": started, "data_locks": data} if cur else {}))
        jd.book.robot_lost(robot, res, started=started, since=time.time() - quiet_s)
        jd.unpark(robot)
        jd.persist()

    def _booked_on(self, robot: str) -> list[tuple[str, str, int]]:
        """The copies booked for ``robot`` still out, first in its sequence's plan first (and
        forgotten: the robot's bookings end with it)."""
        keys = [k for k, r in self.booked.items() if r == robot]
        for k in keys:
            del self.booked[k]
        out = [(k, cur) for k in keys if (cur := self._current(*k)) is not None]
        out.sort(key=lambda kc: (kc[1][0].order, kc[1][0].seqs[kc[1][1].seq].pos.get(kc[1][1].task_ids[0], 1e9)))
        return [k for k, _cur in out]

    def schedule_audit(self, delay_s: float) -> None:
        due = time.monotonic() + delay_s
        if self._audit_due is None or due < self._audit_due:
            self._audit_due = due

    async def _custody(self) -> set[tuple[str, str, int]]:
        """Agents some live host holds, or handed to a live node in the last 2 s (a reply
        per host comes at its own moment, so an agent on the move shows up in neither)."""
        t = self.jd.transport
        held: set[tuple[str, str, int]] = set()
        now = time.monotonic()
        for _key, payload in await t.gather(t.key(wire.ALL_CUSTODY), timeout=1.0):
            try:
                d = wire.decode_reply(payload, wire.Custody, what="custody report")
            except TransportError as exc:
                log.info("%s", exc)
                continue
            held |= {(a, i, e) for a, i, e, _resident in d.present}
            # Handed to a node that has been up ever since (a restarted node lost it).
            held |= {(a, i, e) for a, i, e, dst, age in d.recent
                     if age < 2.0 and dst in self.jd.nodes and now - age > self._down_at.get(dst, -1e18) + 0.05}
        return held

    def _unaccounted(self, held: set[tuple[str, str, int]]) -> list[tuple[JobState, MobileAgent]]:
        running = set(self.resident.values())
        kept = self.jd.book.held_agents() | self.jd.parked_agents()  # with a lost robot, or parked here
        out = []
        for js, agent in self.jd.book.out_agents():  # a failed job's agents still hold resources till home
            key = (agent.id, agent.inc, agent.epoch)
            if key in held or key in running or agent.id in self.jd.sending or agent.id in js.returned \
                    or agent.id in kept:
                continue
            out.append((js, agent))
        return out

    async def _audit_logged(self) -> None:
        try:
            await self._audit()
        except asyncio.CancelledError:
            raise
        except Exception as exc:  # a bug here must show, and the next fault audits again
            log.exception("custody audit failed")
            self.jd.events.emit("host_error", node="jdist", reason=f"custody audit: {type(exc).__name__}: {exc}")

    async def _unbooked(self, agent: MobileAgent) -> bool:
        """A missing copy may be re-issued: it was not booked, or its robot is lost, or its
        robot has fenced it just now (``revoke``: it never starts it unclaimed after that)."""
        robot = self.booked.get(agent.key)
        if robot is None or robot in self.lost:
            return True
        try:
            reply = await self.jd.robot_order(robot, {"op": "revoke", "robot": robot, "agent": list(agent.key)})
        except AgentRejected as exc:  # its host does not answer: its lease will tell
            log.info("revoke of %s at %s: %s", agent.id, robot, exc)
            return False
        if reply.get("present"):
            return False
        self.booked.pop(agent.key, None)
        return True

    async def _audit(self, rounds: int = 12) -> None:
        """Re-issue agents that no live host holds in two audits in a row (hand-overs in
        flight land in between); go on while some agent is only seen in transit."""
        before: set[tuple[str, str, int]] = set()
        for _ in range(rounds):
            missing = {(js.job.id, a.id, a.epoch): (js, a) for js, a in self._unaccounted(await self._custody())}
            if missing:
                self.jd.events.emit("custody_audit", missing=sorted(a.id for _, a in missing.values()))
            lost = [missing[k] for k in missing.keys() & before]
            lost = [(js, a) for js, a in lost if await self._unbooked(a)]
            for js, agent in lost:
                why = ("lost in transit or with a host that stopped "
                       f"(nodes down: {', '.join(sorted(set(self._down_at) - self.jd.nodes.names())) or 'none'})")
                if js.finished:  # its job has failed: nothing to re-run, only resources to free
                    self.jd.book.write_off(js, agent, why)
                    self.jd.book.try_release()
                else:
                    self.jd.book.reissue(js, agent, why)
            if lost:
                self.jd.persist()
            before = set(missing) - {(js.job.id, a.id, a.epoch - 1) for js, a in lost}
            if not missing:
                return
            await asyncio.sleep(0.3)


__all__ = ["Recovery"]
