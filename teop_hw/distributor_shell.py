"""J_Dist's I/O shell: what the job book's decisions do on the network and on disk.

:class:`DistributorShell` implements the book's :class:`~teop_hw.jobbook_state.Effects`
(records, agents sent, standing orders published, robots taken out), parks agents whose
robot's host is down, forwards orders to robots' hosts, and gates every send and record on
the save of its decision when run with ``--state``. It decides nothing itself.
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
from typing import Any, Sequence

from . import protocol as wire
from . import walk
from .agent import MobileAgent
from .errors import AgentRejected, StorageError
from .events import DiskAlarm, EventSink
from .jobbook import JobBook
from .migration import Delivery, Liveness, hand_over
from .model import DISTRIBUTOR, Site
from .recovery import Handler, Recovery
from .security import opened_by
from .sequence import SequenceAgent
from .state_store import StateStore
from .transport import Transport

log = logging.getLogger(__name__)

SAVE_RETRY_S = 0.5
"""How often J_Dist tries again to save a decision a full disk refused."""

MESSAGE_REFUSED = "message_refused"
"""The record of a robot-side message J_Dist's book refused: ``signer``, ``key``, ``reason``."""


class DistributorShell:
    """The network and disk side of one J_Dist: the book's effects, parking, saving, sending."""

    book: JobBook
    """The decisions; ``book.inc`` is this distributor's incarnation (agents it issues carry it;
    kept in --state). Made by :class:`~teop_hw.distributor.JobDistributor`, the book's Effects."""
    recovery: Recovery
    """Leases, claims and audits (made by :class:`~teop_hw.distributor.JobDistributor`)."""

    def __init__(self, site: Site, transport: Transport) -> None:
        self.site = site
        self.transport = transport
        # no batching delay: scripts and `submit --wait` react to its records
        self.events = EventSink(transport, DISTRIBUTOR, flush_delay_s=0.0)
        self._entry_visits: dict[str, int] = {}
        self.sends = 0
        """Hand-overs to an entry neighbour so far (which one is next; kept in --state)."""
        self._tasks: set[asyncio.Task] = set()
        self.nodes = Liveness()
        self.sending: set[str] = set()
        """Agents handed to a neighbour and not acked yet: in J_Dist's custody meanwhile."""
        self._parked: dict[str, dict[str, tuple[MobileAgent, int]]] = {}
        """Robot -> agents held here for its booked sequence while its host is down (no walk)."""
        self._store: StateStore | None = None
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
        self.condition: dict[str, tuple[float, wire.Lease]] = {}
        """Robot -> (Unix time, its last lease renewal): how it said it is (link, battery, why out)."""

    @property
    def store(self) -> StateStore | None:
        """A StateStore when run with --state: then nothing of a decision leaves J_Dist (an
        agent, a record) before the decision is saved."""
        return self._store

    @store.setter
    def store(self, store: StateStore | None) -> None:
        self._store = store
        if store is not None:
            self.events.hold(self._save_soon)
        else:
            self.events.stop_holding()
            staged, self._staged = self._staged, []
            for agent, entries in staged:
                self._spawn(self._send(agent, entries))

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

    def orders_changed(self) -> None:
        """Standing orders changed: publish them (hosts also read them on start and lease)."""
        self.transport.publish(self.transport.key(wire.CONTROL_STATE), wire.encode(self.book.control_state()))

    def take_out(self, robot: str, reason: str) -> None:
        """A task failed on ``robot`` and its zone is held (or a lost robot's host came back
        without what its hold keeps): drain it (its host also drains itself; this reaches one
        that did not, and claims from it are refused meanwhile)."""
        self._spawn(self._drain_held(robot, reason))

    async def _drain_held(self, robot: str, reason: str) -> None:
        try:
            reply = await self.robot_order(robot, {"op": "drain", "robot": robot, "reason": reason})
        except AgentRejected as exc:
            log.info("robot %s held out of service, not drained: %s", robot, exc)
            return
        self.events.emit("operator_order", op="drain", robot=robot, applied=reply.get("applied"), by=DISTRIBUTOR,
                         reason=reason)

    # -- agents parked while their robot's host is down ------------------------------------------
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

    # -- refusals and orders to robots ------------------------------------------------------------
    def refused(self, key: str, reason: str) -> None:
        """Log a robot-side message the book refused (who signed it, where, why)."""
        who = opened_by()
        self.events.emit(MESSAGE_REFUSED, signer=who.name if who is not None else "", key=key[-120:],
                         reason=reason[:300])

    def logged(self, handler: Handler) -> Handler:
        """``handler`` whose refusals are also logged as :data:`MESSAGE_REFUSED` records."""
        async def run(payload: bytes, key: str) -> bytes:
            try:
                return await handler(payload, key)
            except AgentRejected as exc:
                self.refused(key, str(exc))
                raise
        return run

    async def robot_order(self, robot: str, d: dict[str, Any]) -> dict[str, Any]:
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

    # -- saving: nothing of a decision leaves before it is on disk --------------------------------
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

    # -- sending agents out -----------------------------------------------------------------------
    def _spawn(self, coro) -> None:
        task = asyncio.ensure_future(coro)
        self._tasks.add(task)
        task.add_done_callback(self._tasks.discard)

    def dispatch(self, agent: MobileAgent | SequenceAgent, entries: Sequence[str] | None = None) -> None:
        """Send an agent out; from now until a neighbour acks it J_Dist has it in custody.
        The one place an agent leaves J_Dist: with --state, once its release is saved."""
        self.sending.add(agent.id)
        if self.store is None:
            self._spawn(self._send(agent, entries))
            return
        self._staged.append((agent, entries))
        self._save_soon()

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
                    self.sends += 1
                    self._entry_visits[dst] = self.sends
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
            self.sending.discard(agent.id)


__all__ = ["MESSAGE_REFUSED", "SAVE_RETRY_S", "DistributorShell"]
