"""J_Dist's standing orders: cancelled jobs, recalled agents and fences, decided in the job book.

Hosts read them (published on every change, asked for on start and with each lease) and act on
them; this module only keeps them and decides when one may be forgotten. Synchronous, no I/O.
"""

from __future__ import annotations

from collections.abc import Iterable, Mapping
from dataclasses import dataclass, field
from typing import Any

from . import protocol as wire

FENCE_MEMORY = 10_000
"""Fences (agent, incarnation -> lowest valid epoch) a node or J_Dist keeps, the newest: one
is made only when J_Dist re-issues a lost agent, so this many re-issues later the oldest
stale copy has long been refused or drained; the bound keeps a site that runs for years flat
(and J_Dist's standing orders within a message's MAX_ITEMS, 10,000, which hosts decode)."""


@dataclass
class StandingOrders:
    """Cancelled jobs, recalled agents and fences; ``version`` counts every change."""

    cancelled: set[str] = field(default_factory=set)
    recalled: set[str] = field(default_factory=set)
    fenced: dict[tuple[str, str], int] = field(default_factory=dict)
    cancel_waits: dict[str, set[str]] = field(default_factory=dict)
    """Robot -> compacted cancelled jobs it may still be booked for (their cancel stays till it is not)."""
    version: int = 0
    limit: int = FENCE_MEMORY

    def cancel(self, job: str) -> None:
        self.cancelled.add(job)
        self.version += 1

    def recall(self, aid: str) -> None:
        self.recalled.add(aid)
        self.version += 1

    def fence(self, aid: str, inc: str, epoch: int) -> None:
        """Copies of ``aid`` (of incarnation ``inc``) below ``epoch`` are stale from now on."""
        self.fenced[(aid, inc)] = max(epoch, self.fenced.get((aid, inc), 0))
        if len(self.fenced) > self.limit:  # bounded: the oldest fence goes first
            del self.fenced[next(iter(self.fenced))]
        self.version += 1

    def forget(self, job: str, agents: Iterable[str], booked: Iterable[str]) -> None:
        """An ended job left memory: prune the orders only it needed.

        Safe because every agent of a compacted job came home or was written off (fenced):
        no current copy is out, so its recalls can match nothing, and J_Dist refuses any claim
        for it. A cancel stays while a robot may still be booked for the job (waiting for an
        agent that will never come: the cancel is what frees it) until a lease renewal shows
        that robot in another state. Fences stay (the newest ``limit``): a stale copy of that
        epoch may still be somewhere (a partitioned host, a robot lost mid-task) and must never act."""
        self.recalled.difference_update(agents)
        if job not in self.cancelled:
            return
        robots = set(booked)
        if not robots:
            self.cancelled.discard(job)
        for robot in robots:
            self.cancel_waits.setdefault(robot, set()).add(job)

    def robot_seen(self, robot: str, job: str | None) -> None:
        """A lease renewal showed ``robot`` in a state of ``job`` (None: free): cancels of
        compacted jobs it is no longer booked for can go."""
        waits = self.cancel_waits.get(robot)
        if not waits:
            return
        for j in [j for j in waits if j != job]:
            waits.discard(j)
            if not any(j in w for w in self.cancel_waits.values()):
                self.cancelled.discard(j)
        if not waits:
            del self.cancel_waits[robot]

    def state(self, inc: str, running: Iterable[str]) -> wire.ControlState:
        """The orders as hosts get them; recalls only for agents of jobs still ``running``."""
        live = set(running)
        return wire.ControlState(self.version, inc, sorted(self.cancelled),
                                 sorted(a for a in self.recalled if a.split(":", 1)[0] in live),
                                 [(a, i, e) for (a, i), e in self.fenced.items()])

    def to_json(self) -> dict[str, Any]:
        return {"cancelled": sorted(self.cancelled), "recalled": sorted(self.recalled),
                "fenced": [[a, i, e] for (a, i), e in self.fenced.items()],
                "control_version": self.version,
                "cancel_waits": {r: sorted(js) for r, js in sorted(self.cancel_waits.items())}}

    @classmethod
    def from_json(cls, d: Mapping[str, Any]) -> "StandingOrders":
        """Restored orders; ``version`` one past the saved one, so hosts take them as new."""
        return cls({str(j) for j in d["cancelled"]}, {str(a) for a in d["recalled"]},
                   {(str(a), str(i)): int(e) for a, i, e in d["fenced"]},
                   {str(r): {str(j) for j in js} for r, js in d.get("cancel_waits", {}).items()},
                   int(d["control_version"]) + 1)


__all__ = ["FENCE_MEMORY", "StandingOrders"]
