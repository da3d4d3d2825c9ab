"""J_Dist's side of on-the-fly programming: edits applied to the book, mu_seq (the sequence
agent) carrying each new database version to every robot, and the database a robot that
joins has (adopted when it is newer and vouched for)."""

from __future__ import annotations

import asyncio
import logging
import time
from typing import Any

from . import protocol as wire
from . import walk
from .distributor_shell import MESSAGE_REFUSED, DistributorShell
from .errors import StorageError, TeopError
from .security import SiteGuard
from .sequence import Edit, EditError, SequenceAgent, StateTransitionDB

log = logging.getLogger(__name__)


class SequenceCourier(DistributorShell):
    """Edits and mu_seq, on top of the shell."""

    def __init__(self, *args: Any, **kwargs: Any) -> None:
        super().__init__(*args, **kwargs)
        self._seq_pending: dict[int, set[str]] = {}  # version -> robots not yet confirmed

    def new_version(self, version: int) -> None:
        """Effects: the book has a new database version; mu_seq carries it to the robots."""
        self._release_sequence_agents()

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
            return self.book.db.version
        old = self.book.db.version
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
        return self.book.db.version

    async def _on_stdb(self, _payload: bytes, _key: str) -> bytes:
        w = wire.stdb_wire(self.book.db)
        guard = self.transport.guard
        if not isinstance(guard, SiteGuard):
            return wire.encode(w)
        # Granted as a mu_seq copy is: a host that fetched it can show J_Dist's word for it later.
        agent = f"stdb-v{self.book.db.version}"
        grant = guard.grant(_seq_granted(self.site.prefix, agent, self.book.db))
        return wire.encode(wire.StdbWire(w.version, w.edits, agent, grant))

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
        self._seq_pending[self.book.db.version] = set(robots)
        self._spawn(self._watch_sequence(self.book.db.version))
        for i in range(copies):
            targets = robots[i::copies]
            agent = SequenceAgent(id=f"mu_seq-v{self.book.db.version}-{i + 1}", site=self.site.prefix,
                                  db=StateTransitionDB(self.book.db.version, list(self.book.db.edits)),
                                  targets=targets, released_ts=time.time())
            self.events.emit("sequence_released", agent=agent.id, version=self.book.db.version,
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
            if not left or version != self.book.db.version:
                break
            again = SequenceAgent(id=f"mu_seq-v{version}-again{attempt + 1}", site=self.site.prefix,
                                  db=StateTransitionDB(self.book.db.version, list(self.book.db.edits)),
                                  targets=sorted(left), released_ts=time.time())
            self.events.emit("sequence_released", agent=again.id, version=version, targets=again.targets)
            self.dispatch(again, sorted(left))
        self._seq_pending.pop(version, None)

    def _sequence_back(self, seq_agent: SequenceAgent) -> None:
        self.events.emit("sequence_done", agent=seq_agent.id, version=seq_agent.db.version,
                         updated=seq_agent.updated, missed=seq_agent.missed, hops=seq_agent.hops)
        self._seq_pending.get(seq_agent.db.version, set()).difference_update(seq_agent.updated)
        missed = [r for r in seq_agent.missed if r in self.book.robots]
        if missed and seq_agent.db.version == self.book.db.version and seq_agent.retries < 3:
            again = SequenceAgent(id=f"{seq_agent.id}r", site=self.site.prefix, db=seq_agent.db,
                                  targets=missed, released_ts=seq_agent.released_ts,
                                  retries=seq_agent.retries + 1)
            self.dispatch(again, missed)


def _seq_granted(prefix: str, agent: str, db: StateTransitionDB) -> dict[str, Any]:
    """What J_Dist's grant over a database covers, as for a mu_seq copy carrying it."""
    return {"type": "sequence", "site": prefix, "id": agent, "db": db.to_json()}


__all__ = ["SequenceCourier"]
