"""mu_seq on a node: the node's copy of the state transition database, and the courier
that carries a new version on to the robots left (nearest first, by the site's hop table).
"""

from __future__ import annotations

import time
from typing import AbstractSet, Callable, Sequence

from . import protocol as wire
from . import walk
from .errors import TransportError
from .events import EventSink
from .migration import ANSWERED, HandOver, only, send_agent
from .model import DISTRIBUTOR, Site
from .sequence import SequenceAgent, StateTransitionDB
from .transport import Transport

FETCH_TIMEOUT_S = 1.0  # a host asks J_Dist for the current database this long


class SequenceCourier:
    """The database this node runs on, and mu_seq's visits here.

    ``adopt(old_version)`` is called after every update (the robot runtime applies the new
    edits to its jobs); ``alive_of(node)`` says whether a neighbour's host is up."""

    def __init__(self, transport: Transport, site: Site, node_id: str, neighbours: Sequence[str],
                 events: EventSink, *, robot: bool, adopt: Callable[[int], None],
                 alive_of: Callable[[str], Callable[[], bool]]) -> None:
        self.transport = transport
        self.site = site
        self.node_id = node_id
        self.neighbours = neighbours
        self.events = events
        self.robot = robot
        self._adopt = adopt
        self._alive_of = alive_of
        self.stdb = StateTransitionDB()
        self.grant = ("", "")  # (mu_seq copy, J_Dist's grant) the database came under

    def stdb_reply(self) -> bytes:
        """What J_Dist restarted without its state asks a robot: its database, and whence."""
        agent, grant = self.grant
        w = wire.stdb_wire(self.stdb)
        return wire.encode(wire.StdbWire(w.version, w.edits, agent, grant))

    async def fetch(self) -> None:
        """Catch up from J_Dist (a host joining a running site, or back in the pool)."""
        t = self.transport
        try:
            w = wire.decode_reply(await t.request(t.key(wire.JDIST_STDB), b"", timeout=FETCH_TIMEOUT_S),
                                  wire.StdbWire, what="state transition database")
            db = wire.stdb_of(w)
        except TransportError:
            return
        old = self.stdb.version
        if self.stdb.update(db.version, db.edits):
            self.grant = (w.agent, w.grant)
            self.events.emit("sequence_updated", robot=self.node_id, version=db.version,
                             agent="fetched", since_release_ms=None)
            self._adopt(old)

    def _learn(self, sa: SequenceAgent) -> None:
        old = self.stdb.version
        if self.robot and old > sa.db.version:
            sa.updated = list(sa.targets)  # a newer version is out: this copy is redundant
        if self.robot and self.stdb.update(sa.db.version, sa.db.edits):
            self.grant = (sa.id, sa.grant)
            self.events.emit("sequence_updated", robot=self.node_id, version=self.stdb.version,
                             agent=sa.id, since_release_ms=round((time.time() - sa.released_ts) * 1e3, 3))
            self._adopt(old)
        if self.node_id in sa.targets and self.node_id not in sa.updated:
            sa.updated.append(self.node_id)

    async def carry(self, sa: SequenceAgent) -> None:
        """mu_seq here: rewrite the database, then head for the nearest robot left; once none
        is left (or none can be reached), report to J_Dist."""
        sa.visits[self.node_id] = sa.hops
        self._learn(sa)

        def left() -> list[str]:
            return [t for t in sa.targets if t not in sa.updated]

        def choose(tried: AbstractSet[str]) -> str | None:
            targets = left()
            if not targets:
                return None
            return walk.next_hop(sa, self.neighbours, exclude=tried, distance=walk.distance(self.site, set(targets)))

        def skipped(dst: str, _res: HandOver) -> None:
            if dst in left():
                sa.missed.append(dst)  # J_Dist sends it again; a host coming up fetches the db
                sa.updated.append(dst)

        t = self.transport
        sent = await send_agent(t, sa, choose, lambda dst: t.key(wire.node_inbox(dst)),
                                timeout=self.site.migration.ack_timeout_s, alive_of=self._alive_of,
                                skipped=skipped)
        if sent.dst is not None:
            # Acked, or in doubt with a dead receiver: J_Dist's watchdog resends what is missing.
            self.events.emit("agent_hop", agent=sa.id, src=self.node_id, dst=sent.dst)
            return
        sa.missed += [r for r in left() if r not in sa.missed]  # nowhere to go: report what was reached
        home = await send_agent(t, sa, only(DISTRIBUTOR), lambda _dst: t.key(wire.JDIST_RETURN),
                                timeout=self.site.migration.ack_timeout_s, ends=ANSWERED, wait=True,
                                count_hop=False)  # the report home is a hand-over, but no hop of the walk
        if home.result is not None and home.result.ok:
            self.events.emit("agent_hop", agent=sa.id, src=self.node_id, dst=DISTRIBUTOR)


__all__ = ["SequenceCourier"]
