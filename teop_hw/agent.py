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
import json
from dataclasses import dataclass, field
from typing import AbstractSet, Any, Callable, Protocol, Sequence

from .errors import AgentRejected
from .model import FREE, MigrationSpec, RobotState, Step
from .programs import parse_program

ROAMING, RETURNING = "roaming", "returning"


@dataclass
class AgentTask:
    """One task an agent carries: its id, resources, program and nominal duration."""

    task: str
    resources: tuple[str, ...]
    program: tuple[Step, ...]
    duration_s: float

    def to_json(self) -> dict[str, Any]:
        return {"task": self.task, "resources": list(self.resources),
                "program": [s.to_json() for s in self.program], "duration_s": self.duration_s}


@dataclass
class MobileAgent:
    """The payload that travels between hosts (JSON on the wire)."""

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
    misses: int = 0
    outcome: dict[str, Any] | None = None
    plan: list[str] = field(default_factory=list)
    plan_version: int = 0
    inc: str = ""
    """The incarnation of the distributor that issued it (a new one without saved state
    never honours an older one's agents)."""
    rerun: bool = False
    """Re-issued after a robot was lost mid-task: its task runs again, logged as a rerun."""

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

    def remember(self, node: str) -> None:
        """Record a visit: the memory behind the conscientious choice."""
        self.visits[node] = self.hops

    def to_bytes(self) -> bytes:
        return json.dumps({
            "v": 1, "id": self.id, "site": self.site, "job": self.job, "seq": self.seq,
            "tasks": [t.to_json() for t in self.tasks], "serves": self.serves.to_json(),
            "sets": self.sets.to_json(), "epoch": self.epoch, "mode": self.mode,
            "hop_seq": self.hop_seq, "hops": self.hops, "visits": self.visits,
            "misses": self.misses, "outcome": self.outcome, "plan": self.plan,
            "plan_version": self.plan_version, "inc": self.inc, "rerun": self.rerun,
        }, separators=(",", ":")).encode()

    @classmethod
    def from_bytes(cls, raw: bytes, *, site: str) -> "MobileAgent":
        """Parse and validate a received agent; anything off raises AgentRejected."""
        try:
            d = json.loads(raw)
            if not isinstance(d, dict) or d.get("v") != 1:
                raise ValueError("not a version-1 agent")
            if d["site"] != site:
                raise AgentRejected(f"agent {d.get('id')!r} belongs to site {d['site']!r}, not {site!r}")
            tasks = []
            for t in d["tasks"]:
                program, sub, reason = parse_program(t["program"])
                if program is None:
                    raise ValueError(f"task {t.get('task')!r} program{sub}: {reason}")
                duration = float(t["duration_s"])
                if not duration > 0:
                    raise ValueError("duration_s must be > 0")
                tasks.append(AgentTask(_s(t["task"]), tuple(_s(r) for r in t["resources"]),
                                       program, duration))
            if not tasks:
                raise ValueError("an agent carries at least one task")
            mode = d["mode"]
            if mode not in (ROAMING, RETURNING):
                raise ValueError(f"unknown mode {mode!r}")
            visits = {_s(k): int(v) for k, v in dict(d["visits"]).items()}
            outcome = d.get("outcome")
            if outcome is not None and not isinstance(outcome, dict):
                raise ValueError("outcome must be an object")
            plan = [_s(t) for t in d.get("plan", [])]
            return cls(_s(d["id"]), site, _s(d["job"]), int(d["seq"]), tasks,
                       RobotState.from_json(d["serves"]), RobotState.from_json(d["sets"]),
                       int(d["epoch"]), mode, int(d["hop_seq"]), int(d["hops"]), visits,
                       int(d["misses"]), outcome, plan, int(d.get("plan_version", 0)),
                       _s(d.get("inc", "")), bool(d.get("rerun", False)))
        except AgentRejected:
            raise
        except (ValueError, KeyError, TypeError, AttributeError) as exc:
            raise AgentRejected(f"malformed agent: {exc}") from None


def _s(value: Any) -> str:
    if not isinstance(value, str):
        raise ValueError(f"expected a string, got {type(value).__name__}")
    return value


# -- migration policy ---------------------------------------------------------------------


class StateBoard(Protocol):
    """What a host knows of the robots' states from their beacons."""

    def matches(self, serves: RobotState) -> set[str]: ...

    def booked_for(self, job: str | None, seq: int | None) -> set[str]: ...

    async def wait_for(self, serves: RobotState, timeout: float) -> bool: ...


@dataclass(frozen=True)
class MigrationPolicy:
    """Conscientious choice of the next hop, and the back-off of an unmatched agent."""

    spec: MigrationSpec = MigrationSpec()

    def next_hop(self, agent: MobileAgent, neighbours: Sequence[str], *,
                 exclude: AbstractSet[str] = frozenset(), prefer: AbstractSet[str] = frozenset(),
                 distance: Callable[[str], int] | None = None) -> str | None:
        candidates = [n for n in neighbours if n not in exclude]
        if not candidates:
            return None
        if distance is not None:  # guided: shortest path first, least recently visited on ties
            return min(candidates, key=lambda n: (distance(n), agent.visits.get(n, -1)))
        # A neighbour whose beacon shows a state this agent serves goes first.
        for n in candidates:
            if n in prefer:
                return n
        for n in candidates:
            if n not in agent.visits:
                return n
        return min(candidates, key=lambda n: agent.visits[n])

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
            agent.mode = RETURNING
            agent.outcome = dict(outcome)
            await host.return_home(agent)
            return
        agent.misses += 1
        agent.remember(host.node_id)
        matches = host.board.matches(agent.serves)
        if policy.spec.policy == "guided" and not matches:
            # No robot is in the state this agent serves yet. If one is busy with this job,
            # wait at that robot (it will be the one); else wait here for a beacon.
            booked = host.board.booked_for(agent.serves.job, agent.serves.seq)
            if booked and host.node_id not in booked:
                if await _leave(agent, host, policy, toward=booked):
                    return
                continue
            await host.board.wait_for(agent.serves, policy.spec.backoff_max_s)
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
