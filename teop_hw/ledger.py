"""The resource ledger and admission: who holds which resource, and who is released next.

The ledger (:class:`ResourceLedger`) records which released agent holds which resource, one
holder per resource, ever. An agent waiting for release (:class:`ReleaseQueues`) stands in
a first-come first-served queue for each resource it needs, and, if it would book a robot
(it serves S1* for a sequence not yet started), in the admission queue as well.

Release rule, the same as a scan of the whole waiting list in priority order would give:
an agent is released when every resource it needs is free, it is at the head of each of
their queues (it never overtakes an earlier agent that needs one of them), and, if it books
a robot, fewer earlier agents wait for admission than there are free admission slots
(slots are handed out in the same first-come order; a blocked head keeps its slot).

Resources kept after a task failed on its robot (until an operator clears it) are ordinary
holds here, on purpose: who waits for one keeps its place in every queue and a head keeps its
admission slot. Letting later agents overtake it is not safe: a later agent of its own job
could take a hand-off spot first and wait for it for ever, and a later head admitted in its
place could leave it no slot at all once the robot that held the zone does not come back.

Wound-wait. An edit (or a replan after one) can put a waiting agent before an agent that
already holds what it needs, and the holder may be waiting for it: "move T3 after T2" while
T5's agent holds the hand-off spot T3 needs, or X inserted into an older job while a younger
job's X agent holds x. The job book then recalls the younger holder (if it has not started)
and queues it again behind the older one; :meth:`ReleaseQueues.ahead_of` names who stands
before a given priority in a resource's queue.

Per-event cost. An event can only unblock the heads it touches: a freed resource, the
agent behind one that left a queue, or the first ``slots`` entries of the admission queue
when slots grow or its order changes. Only those are examined (:meth:`ReleaseQueues.ready`),
so a return costs the same with 50 or 5,000 agents waiting.
"""

from __future__ import annotations

from bisect import bisect_left, insort
from dataclasses import dataclass
from itertools import islice
from typing import Iterable, Iterator

Key = tuple[int, int, float, int]
"""Release priority: (job order, sequence, position of the agent's first task, arrival)."""


class ResourceLedger:
    """Which released agent holds which resource. One holder per resource, ever."""

    def __init__(self) -> None:
        self._holder: dict[str, str] = {}

    def held(self) -> set[str]:
        return set(self._holder)

    def holder(self, resource: str) -> str | None:
        return self._holder.get(resource)

    def acquire(self, agent_id: str, resources: Iterable[str]) -> None:
        resources = list(resources)
        taken = [r for r in resources if r in self._holder]
        if taken:  # a bug, never a wait: callers check first
            raise RuntimeError(f"resources {taken} already held by {[self._holder[r] for r in taken]}")
        for r in resources:
            self._holder[r] = agent_id

    def release_one(self, agent_id: str, resource: str) -> bool:
        if self._holder.get(resource) == agent_id:
            del self._holder[resource]
            return True
        return False

    def release(self, agent_id: str, resources: Iterable[str] | None = None) -> list[str]:
        """Give back what ``agent_id`` holds (of ``resources``, if given: no scan of the ledger)."""
        if resources is None:
            resources = [r for r, a in self._holder.items() if a == agent_id]
        return [r for r in resources if self.release_one(agent_id, r)]

    def snapshot(self) -> dict[str, str]:
        return dict(self._holder)

    def items(self) -> list[tuple[str, str]]:
        """(resource, holder) pairs, in the order they were taken."""
        return list(self._holder.items())


@dataclass
class _Entry:
    key: Key
    resources: tuple[str, ...]
    head: bool


class ReleaseQueues:
    """Agents waiting for release: a FIFO queue per resource plus the admission queue."""

    def __init__(self, ledger: ResourceLedger | None = None) -> None:
        self.ledger = ledger if ledger is not None else ResourceLedger()
        self._items: dict[str, _Entry] = {}
        self._queue: dict[str, list[tuple[Key, str]]] = {}  # resource -> sorted waiting agents
        self._admission: list[tuple[Key, str]] = []  # sorted agents that would book a robot
        self._order: list[tuple[Key, str]] = []  # every waiting agent, sorted: status reads its head
        self._candidates: set[str] = set()
        self._admission_changed = False
        self._last_slots = 0
        self.examined = 0
        """Agents looked at by :meth:`ready` so far (the per-event cost, for benches and tests)."""

    def __len__(self) -> int:
        return len(self._items)

    def __contains__(self, agent_id: object) -> bool:
        return agent_id in self._items

    def entry(self, agent_id: str) -> tuple[Key, tuple[str, ...], bool] | None:
        e = self._items.get(agent_id)
        return None if e is None else (e.key, e.resources, e.head)

    def waiting(self, limit: int | None = None) -> list[str]:
        """Waiting agents in release priority order (the first ``limit``: no sort of the backlog)."""
        head = self._order if limit is None else self._order[:max(limit, 0)]
        return [aid for _, aid in head]

    def queue(self, resource: str) -> list[str]:
        return [aid for _, aid in self._queue.get(resource, [])]

    def first(self, resource: str) -> Key | None:
        """The priority of the first agent waiting for ``resource`` (None: nobody waits)."""
        q = self._queue.get(resource)
        return q[0][0] if q else None

    def ahead_of(self, resource: str, key: Key) -> Iterator[str]:
        """Agents waiting for ``resource`` whose priority comes before ``key``, first first
        (lazily: the caller usually needs the first one)."""
        q = self._queue.get(resource, [])
        return (aid for _, aid in islice(q, bisect_left(q, (key, ""))))

    # -- changes ----------------------------------------------------------------------------------
    def add(self, agent_id: str, key: Key, resources: Iterable[str], head: bool) -> None:
        if agent_id in self._items:
            raise RuntimeError(f"agent {agent_id} already waits")
        e = _Entry(key, tuple(sorted(set(resources))), head)
        self._items[agent_id] = e
        insort(self._order, (key, agent_id))
        for r in e.resources:
            insort(self._queue.setdefault(r, []), (key, agent_id))
        if head:
            insort(self._admission, (key, agent_id))
            self._admission_changed = True
        self._candidates.add(agent_id)

    def remove(self, agent_id: str) -> None:
        """Take a waiting agent out (released, discarded or re-packed); who stood behind it
        may go now."""
        e = self._items.pop(agent_id, None)
        if e is None:
            return
        self._candidates.discard(agent_id)
        item = (e.key, agent_id)
        del self._order[bisect_left(self._order, item)]
        for r in e.resources:
            q = self._queue[r]
            i = bisect_left(q, item)
            del q[i]
            if i == 0 and q:
                self._candidates.add(q[0][1])
            if not q:
                del self._queue[r]
        if e.head:
            del self._admission[bisect_left(self._admission, item)]
            self._admission_changed = True

    def update(self, agent_id: str, key: Key, resources: Iterable[str], head: bool) -> None:
        """The agent's priority, resources or need of admission changed (an edit, a replan)."""
        e = self._items.get(agent_id)
        resources = tuple(sorted(set(resources)))
        if e is not None and (e.key, e.resources, e.head) == (key, resources, head):
            return
        self.remove(agent_id)
        self.add(agent_id, key, resources, head)

    def freed(self, resources: Iterable[str]) -> None:
        """Resources came back to the ledger: the head of each of their queues may go."""
        for r in resources:
            q = self._queue.get(r)
            if q:
                self._candidates.add(q[0][1])

    # -- deciding -------------------------------------------------------------------------------------
    def _can_go(self, agent_id: str, e: _Entry, slots: int) -> bool:
        self.examined += 1
        item = (e.key, agent_id)
        for r in e.resources:
            if self.ledger.holder(r) is not None or self._queue[r][0] != item:
                return False
        return not e.head or bisect_left(self._admission, item) < slots

    def ready(self, slots: int) -> list[str]:
        """Release every agent that may go now (in priority order), with ``slots`` admission
        slots free: each leaves its queues and holds its resources in the ledger."""
        if slots > self._last_slots:
            self._admission_changed = True
        if self._admission_changed:
            self._candidates.update(aid for _, aid in self._admission[:max(slots, 0)])
            self._admission_changed = False
        candidates = sorted((self._items[aid].key, aid) for aid in self._candidates)
        self._candidates.clear()
        released = []
        for _, aid in candidates:
            e = self._items[aid]
            if not self._can_go(aid, e, slots):
                continue
            self.remove(aid)
            self._candidates.clear()  # who stood behind it waits for what it now holds
            self.ledger.acquire(aid, e.resources)
            if e.head:
                slots -= 1
                self._admission_changed = False  # ranks behind it moved up as slots went down
            released.append(aid)
        self._last_slots = slots
        return released


__all__ = ["Key", "ReleaseQueues", "ResourceLedger"]
