"""What a node takes in: the distributor's standing orders and the agents handed to it.

:class:`StandingOrders` is the node's copy of the distributor's cancelled jobs, recalled
agents and fences (agent, incarnation -> lowest valid epoch). :class:`Inbox` acknowledges a
hand-over only once it owns the agent: idempotent on (agent, epoch, hop id), so a retry of a
hand-over already taken is acknowledged without running the agent twice; a stale copy
(fenced) is refused. It also answers the recovery audit (which agents are here, which went on).
"""

from __future__ import annotations

import time
from collections import deque
from typing import Callable

from . import protocol as wire
from .agent import ROAMING, MobileAgent
from .errors import AgentRejected
from .events import EventSink
from .migration import FENCE_MEMORY, HopFilter
from .model import MigrationSpec
from .sequence import SequenceAgent
from .transport import LEASE_MS

RECENT_HOPS = 512  # hand-overs a node remembers for the recovery audit
RECENT_S = 30.0  # and how long it reports them


class StandingOrders:
    """The distributor's standing orders as this node last heard them.

    ``on_fence(agent, incarnation, epoch)`` is called after every fence (the host stops a
    resident copy it makes stale)."""

    def __init__(self, on_fence: Callable[[str, str, int], None] = lambda _a, _i, _e: None) -> None:
        self._cancelled: set[str] = set()
        self._recalled: set[str] = set()
        self._fence: dict[tuple[str, str], int] = {}  # (agent, incarnation) -> lowest valid epoch
        self.version = -1
        self.inc: str | None = None  # whose standing orders these are
        self._on_fence = on_fence

    def apply(self, orders: wire.ControlState) -> set[str]:
        """Take newer orders; the jobs cancelled by them (not cancelled before)."""
        if orders.inc != self.inc:
            # A new distributor (restarted without its state): job and agent ids repeat, so
            # the old one's cancels and recalls mean nothing to it. Fences carry their incarnation.
            self.inc, self.version = orders.inc, -1
            self._cancelled, self._recalled = set(), set()
        if orders.version <= self.version:
            return set()
        self.version = orders.version
        new = set(orders.cancelled) - self._cancelled
        self._cancelled |= new
        self._recalled |= set(orders.recalled)
        for aid, inc, epoch in orders.fenced:
            self.fence(aid, inc, epoch)
        return new

    def clear(self) -> None:
        """Forget every order (a host started from scratch knows none until it hears them)."""
        self._cancelled, self._recalled, self._fence = set(), set(), {}
        self.inc, self.version = None, -1

    def stale(self, inc: str, version: int) -> bool:
        """A lease grant says the distributor has orders this node has not seen."""
        return inc != self.inc or version > self.version

    def fence(self, aid: str, inc: str, epoch: int) -> None:
        """Copies of (aid, inc) below ``epoch`` are stale from now on."""
        key = (aid, inc)
        if epoch > self._fence.get(key, 0):
            self._fence[key] = epoch
            if len(self._fence) > FENCE_MEMORY:  # bounded: the oldest fence goes first
                del self._fence[next(iter(self._fence))]
        self._on_fence(aid, inc, epoch)

    def lowest_epoch(self, aid: str, inc: str) -> int:
        """The lowest epoch of (aid, inc) not fenced (0: none is)."""
        return self._fence.get((aid, inc), 0)

    def fenced(self, agent: MobileAgent) -> bool:
        return self.lowest_epoch(agent.id, agent.inc) > agent.epoch

    def cancelled(self, job: str) -> bool:
        return job in self._cancelled

    def recalled(self, agent_id: str) -> bool:
        return agent_id in self._recalled


class Inbox:
    """The agents this node holds, and the hand-overs that brought and took them.

    ``admit(agent)`` returns why a node cannot take a new agent now ('' when it can);
    ``host(agent)`` / ``carry(mu_seq)`` start what was taken."""

    def __init__(self, node_id: str, site_prefix: str, spec: MigrationSpec, orders: StandingOrders,
                 events: EventSink, *, admit: Callable[[MobileAgent], str],
                 host: Callable[[MobileAgent], object], carry: Callable[[SequenceAgent], object]) -> None:
        self.node_id = node_id
        self.site_prefix = site_prefix
        self.orders = orders
        self.events = events
        self._admit, self._host, self._carry = admit, host, carry
        self.present: dict[tuple[str, str, int], MobileAgent] = {}
        # a sender's retries come at most ack timeout + back-off apart, and stop once our token is gone
        self._hops = HopFilter(window_s=4 * (spec.ack_timeout_s + 1.0) + LEASE_MS / 1000)
        self._recent: deque[tuple[str, str, int, str, float]] = deque(maxlen=RECENT_HOPS)

    async def on_inbox(self, payload: bytes, _key: str) -> bytes:
        """A hand-over: acknowledged once this node owns the agent, refused with the reason."""
        try:
            msg = wire.decode_inbox(payload)  # decoded once: what runs here is this object
            if isinstance(msg, wire.SequenceWire):
                return self._take_sequence_agent(wire.sequence_agent_of(msg, site=self.site_prefix))
            agent = MobileAgent.from_wire(msg, site=self.site_prefix)
            if agent.mode != ROAMING:
                raise AgentRejected(f"agent {agent.id!r} is returning; it goes to the distributor")
            if self.orders.fenced(agent):
                raise AgentRejected(f"agent {agent.id!r} epoch {agent.epoch} is stale "
                                    f"(epoch {self.orders.lowest_epoch(agent.id, agent.inc)} seen)")
        except AgentRejected as exc:
            self.events.emit("agent_rejected", node=self.node_id, reason=str(exc))
            raise
        if self._hops.taken(agent.key, agent.hop_seq):
            return wire.ACK  # the sender retried a hand-over we already took
        why = self._admit(agent)
        if why:
            raise AgentRejected(why)
        self._hops.take(agent.key, agent.hop_seq)
        self.orders.fence(agent.id, agent.inc, agent.epoch)  # lower epochs are stale from now on
        self.present[agent.key] = agent
        self._host(agent)
        return wire.ACK

    def _take_sequence_agent(self, sa: SequenceAgent) -> bytes:
        if self._hops.taken(sa.key, sa.hop_seq):
            return wire.ACK
        self._hops.take(sa.key, sa.hop_seq)
        self._carry(sa)
        return wire.ACK

    def holds(self, key: tuple[str, str, int]) -> bool:
        return key in self.present

    def left(self, agent: MobileAgent) -> None:
        """The agent is no longer here (handed on, returned, dropped)."""
        self.present.pop(agent.key, None)

    def handed_on(self, agent: MobileAgent, dst: str) -> None:
        self._recent.append((agent.id, agent.inc, agent.epoch, dst, time.monotonic()))

    def custody(self, resident: MobileAgent | None) -> wire.Custody:
        """Which agents this node holds, and which it handed on lately (recovery audits)."""
        now = time.monotonic()
        present = [(a.id, a.inc, a.epoch, a is resident) for a in self.present.values()]
        recent = [(aid, inc, ep, dst, round(now - t, 3)) for aid, inc, ep, dst, t in self._recent
                  if now - t < RECENT_S]
        return wire.Custody(self.node_id, present, recent)


__all__ = ["Inbox", "StandingOrders"]
