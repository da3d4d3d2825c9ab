"""The mobile agent: the paper's Algorithm 2, its payload and its migration policy.

An agent carries its task program(s), the resources it holds (it *is* the token for them),
the job-bound state it serves and the state it sets, and its memory of visits. On a node it
compares the robot's state with the one it serves; on a match it stays resident while the
robot runs the task(s), sets the next state, leaves and goes back to the Job Distributor to
relinquish. Otherwise it moves on conscientiously: to the neighbour it visited least
recently, never-visited ones first.

No busy spinning: an agent's first round over the nodes it knows is immediate; after that
full round without a match it dwells at each node, twice as long at every further miss
(exponential back-off up to ``backoff_max_s``). The dwell is interruptible: hosts keep a board of the robot states
they hear on the site's state beacons, and a dwelling agent resumes its walk as soon as a
robot enters a state it serves. The beacon decides only *when* to walk; the agent still has
to reach the robot and find the state there, so mutual exclusion never rests on it.
"""

from __future__ import annotations

import asyncio
from dataclasses import dataclass, field
from typing import AbstractSet, Any, Callable, Protocol, Sequence, cast

import msgspec

from . import protocol, walk
from .errors import AgentRejected
from .model import FREE, MigrationSpec, RobotState, Step

ROAMING, RETURNING = "roaming", "returning"


@dataclass(frozen=True)
class AgentTask:
    """One task an agent carries: its id, resources, program and nominal duration."""

    task: str
    resources: tuple[str, ...]
    program: tuple[Step, ...]
    duration_s: float

    def to_json(self) -> dict[str, Any]:
        return {"task": self.task, "resources": list(self.resources),
                "program": [s.to_json() for s in self.program], "duration_s": self.duration_s}

    def wire(self) -> protocol.TaskWire:
        """The task as it travels (built once: a task's fields never change)."""
        cached = self.__dict__.get("_wire")
        if cached is None:
            cached = protocol.TaskWire(self.task, list(self.resources),
                                       msgspec.Raw(protocol.program_raw(self.program)), self.duration_s)
            object.__setattr__(self, "_wire", cached)
        return cached

    @classmethod
    def from_wire(cls, w: protocol.TaskWire) -> "AgentTask":
        task = cls(w.task, tuple(w.resources), protocol.program_of(w.program, task=w.task), w.duration_s)
        object.__setattr__(task, "_wire", w)  # forwarded as received: its program is not re-encoded
        return task


VISIT_MEMORY = 64
"""Nodes an agent remembers (the most recently visited): the conscientious walk's memory,
bounded so an agent's payload does not grow with the site. A node forgotten counts as never
visited, which is what it is to a walk that has not seen it for this long."""


@dataclass
class MobileAgent:
    """The payload that travels between hosts (:class:`teop_hw.protocol.AgentWire` on the wire)."""

    id: str
    site: str
    job: str
    seq: int
    tasks: list[AgentTask]
    serves: RobotState
    sets: RobotState
    epoch: int = 0
    mode: str = ROAMING
    hop_seq: int = 0
    hops: int = 0
    visits: dict[str, int] = field(default_factory=dict)
    """Node -> hop count at the last visit, least recently visited first (bounded)."""
    misses: int = 0
    outcome: dict[str, Any] | None = None
    plan: list[str] = field(default_factory=list)
    plan_version: int = 0
    inc: str = ""
    """The incarnation of the distributor that issued it (a new one without saved state
    never honours an older one's agents)."""
    rerun: bool = False
    """Re-issued after a robot was lost mid-task: its task runs again, logged as a rerun."""
    grant: str = ""
    """The distributor's word on this agent (see :mod:`teop_hw.security`); hosts pass it on."""
    booked_for: str = ""
    """``ROBOT@TOKEN`` when J_Dist released it to the robot booked for its sequence (no claim there)."""

    @property
    def resources(self) -> list[str]:
        return sorted({r for t in self.tasks for r in t.resources})

    @property
    def task_ids(self) -> list[str]:
        return [t.task for t in self.tasks]

    @property
    def key(self) -> tuple[str, str, int]:
        """Identity of one incarnation of the agent (the epoch fences re-issued copies)."""
        return (self.id, self.inc, self.epoch)

    def remember(self, node: str, limit: int = VISIT_MEMORY) -> None:
        """Record a visit: the memory behind the conscientious choice (the last ``limit`` nodes)."""
        visits = self.visits
        visits.pop(node, None)
        visits[node] = self.hops
        while len(visits) > max(1, limit):
            del visits[next(iter(visits))]

    def wire(self) -> protocol.AgentWire:
        return protocol.AgentWire(
            id=self.id, site=self.site, job=self.job, seq=self.seq, tasks=[t.wire() for t in self.tasks],
            serves=protocol.state_wire(self.serves), sets=protocol.state_wire(self.sets), epoch=self.epoch,
            mode=cast(Any, self.mode), hop_seq=self.hop_seq, hops=self.hops, visits=self.visits, misses=self.misses,
            outcome=protocol.clip(self.outcome), plan=self.plan, plan_version=self.plan_version, inc=self.inc,
            rerun=self.rerun, grant=self.grant, booked_for=self.booked_for)

    def to_bytes(self) -> bytes:
        return protocol.encode(self.wire())

    @classmethod
    def from_wire(cls, w: protocol.AgentWire, *, site: str) -> "MobileAgent":
        """A received agent, checked; anything off raises AgentRejected."""
        if w.site != site:
            raise AgentRejected(f"agent {w.id[:40]!r} belongs to site {w.site[:40]!r}, not {site!r}")
        if not w.tasks:
            raise AgentRejected("malformed agent: an agent carries at least one task")
        # Visits in the order they were made, so the least recent one is forgotten first.
        visits = dict(sorted(w.visits.items(), key=lambda kv: kv[1])) if w.visits else {}
        return cls(w.id, site, w.job, w.seq, [AgentTask.from_wire(t) for t in w.tasks],
                   protocol.state_of(w.serves), protocol.state_of(w.sets), w.epoch, w.mode, w.hop_seq,
                   w.hops, visits, w.misses, dict(w.outcome) if w.outcome is not None else None,
                   list(w.plan), w.plan_version, w.inc, w.rerun, w.grant, w.booked_for)

    @classmethod
    def from_bytes(cls, raw: bytes, *, site: str) -> "MobileAgent":
        """Parse and validate a received agent; anything off raises AgentRejected."""
        wire = protocol.decode(raw, protocol.AgentWire, what="agent")
        return cls.from_wire(wire, site=site)


# -- migration policy ---------------------------------------------------------------------


class StateBoard(Protocol):
    """What a host knows of the robots' states from their beacons."""

    def matches(self, serves: RobotState) -> set[str]: ...

    def booked_for(self, job: str | None, seq: int | None) -> set[str]: ...

    async def wait_for(self, serves: RobotState, timeout: float, *, booked: bool = False) -> bool: ...


@dataclass(frozen=True)
class MigrationPolicy:
    """Conscientious choice of the next hop, and the back-off of an unmatched agent."""

    spec: MigrationSpec = MigrationSpec()
    memory: int = VISIT_MEMORY
    """How many of the most recently visited nodes an agent remembers."""

    def next_hop(self, agent: MobileAgent, neighbours: Sequence[str], *,
                 exclude: AbstractSet[str] = frozenset(), prefer: AbstractSet[str] = frozenset(),
                 distance: Callable[[str], int] | None = None) -> str | None:
        """The walk's choice (:func:`teop_hw.walk.next_hop`): guided with ``distance``."""
        return walk.next_hop(agent, neighbours, exclude=exclude, prefer=prefer, distance=distance)

    def dwell_s(self, agent: MobileAgent) -> float:
        """Seconds to dwell before the next hop: 0 in the first round, then doubling with
        every further miss up to ``backoff_max_s`` (a beacon still wakes a dwelling agent).

        ``agent.misses`` counts the miss just made, so the first round (one miss per node
        known) has ``misses <= known``."""
        past = agent.misses - max(1, len(agent.visits))
        if past < 1:
            return 0.0
        return min(self.spec.backoff_max_s, self.spec.backoff_base_s * 2 ** min(past - 1, 30))


# -- Algorithm 2 ----------------------------------------------------------------------------


class AgentPlatform(Protocol):
    """What a host offers an agent (the paper's migrate_to, get_state, update_state ...)."""

    @property
    def node_id(self) -> str: ...

    @property
    def board(self) -> StateBoard: ...

    @property
    def closing(self) -> bool:
        """The node is shutting down: agents move on without dwelling."""

    def neighbours(self) -> Sequence[str]: ...

    def job_cancelled(self, job: str) -> bool: ...

    def distance_to(self, nodes: set[str]) -> Callable[[str], int]:
        """Hops from a neighbour to the nearest of ``nodes`` (the site's topology)."""

    def recalled(self, agent_id: str) -> bool: ...

    def fenced(self, agent: MobileAgent) -> bool:
        """True if the distributor re-issued this agent with a higher epoch (a stale copy)."""

    def drop(self, agent: MobileAgent, reason: str) -> None:
        """Forget a stale copy (logged), without returning it anywhere."""

    async def try_book(self, agent: MobileAgent) -> bool:
        """The robot's state == agent.serves, it is free to run and the distributor confirms
        the agent is current: make the agent resident. False on a non-robot node, a
        mismatch, or when the distributor cannot confirm it now."""

    async def commence_execution(self, agent: MobileAgent) -> dict[str, Any]:
        """Run the agent's task(s) back to back; return the outcome (``ok``, ``reason``)."""

    def update_state(self, agent: MobileAgent, outcome: dict[str, Any]) -> None:
        """Set the robot's next state (agent.sets, unless the node's database says else)."""

    async def migrate(self, agent: MobileAgent, dst: str) -> bool:
        """Hand the agent over to ``dst``; True once the receiver has acknowledged."""

    async def return_home(self, agent: MobileAgent) -> None:
        """Hand the agent back to the Job Distributor (retrying until it is taken)."""


async def run_agent(agent: MobileAgent, host: AgentPlatform, policy: MigrationPolicy) -> None:
    """Algorithm 2, from the agent's arrival at ``host`` until it leaves it."""
    while True:
        if host.fenced(agent):
            host.drop(agent, "fenced: re-issued with a higher epoch")
            return
        if host.job_cancelled(agent.job) or host.recalled(agent.id):
            agent.mode = RETURNING
            agent.outcome = {"ok": False, "reason": "recalled by the distributor", "cancelled": True}
            await host.return_home(agent)
            return
        if await host.try_book(agent):  # S_x == get_state(R_k): resident until the task is done
            outcome = await host.commence_execution(agent)
            host.update_state(agent, outcome)
            if outcome.get("fenced"):
                host.drop(agent, str(outcome.get("reason", "fenced")))
                return
            await asyncio.sleep(0)  # an agent the new state woke claims (its start) before this return
            agent.mode = RETURNING
            agent.outcome = dict(outcome)
            await host.return_home(agent)
            return
        agent.misses += 1
        agent.remember(host.node_id, policy.memory)
        matches = host.board.matches(agent.serves)
        if policy.spec.policy == "guided" and not matches:
            # No robot is in the state this agent serves yet. If one is busy with this job,
            # wait at that robot (it will be the one); else wait here for a beacon.
            booked = host.board.booked_for(agent.serves.job, agent.serves.seq)
            if booked and host.node_id not in booked:
                if await _leave(agent, host, policy, toward=booked):
                    return
                continue
            # Not at that robot yet: woken also when a robot takes this job, to go and wait there.
            await host.board.wait_for(agent.serves, policy.spec.backoff_max_s, booked=not booked)
            continue
        dwell = 0.0 if matches or host.closing else policy.dwell_s(agent)
        if dwell > 0 and await host.board.wait_for(agent.serves, dwell):
            # Woken by a beacon: look again here first, then walk on without dwelling.
            agent.misses = 0
            continue
        if await _leave(agent, host, policy):
            return


async def _leave(agent: MobileAgent, host: AgentPlatform, policy: MigrationPolicy,
                 toward: set[str] | None = None) -> bool:
    """leave_robot(R_k): migrate to the next neighbour; the agent stays here until one acks.

    False when no neighbour took it; the caller then looks at this node again."""
    tried: set[str] = set()
    while True:
        prefer = toward if toward else host.board.matches(agent.serves)
        distance = host.distance_to(prefer) if policy.spec.policy == "guided" and prefer else None
        dst = policy.next_hop(agent, host.neighbours(), exclude=tried, prefer=prefer, distance=distance)
        if dst is None:
            # Every neighbour refused or is gone: the agent stays here; look again later.
            await asyncio.sleep(policy.spec.backoff_max_s)
            return False
        if await host.migrate(agent, dst):
            return True
        tried.add(dst)


__all__ = ["AgentTask", "MobileAgent", "MigrationPolicy", "AgentPlatform", "run_agent",
           "ROAMING", "RETURNING", "FREE"]
