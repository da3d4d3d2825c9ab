"""Typed model of a site: resources, tasks, jobs, nodes, robots, and robot states.

Everything here is built once by :mod:`teop_hw.config` from a validated file and then
passed around read-only (frozen dataclasses).
"""

from __future__ import annotations

import enum
from collections import deque
from dataclasses import dataclass, field
from functools import cached_property
from pathlib import Path
from typing import Any, Mapping


class NodeKind(enum.StrEnum):
    """The three node kinds of the paper's network W."""

    ROBOT = "robot"
    """R: hosts an agent platform and drives one paired robot."""
    RESOURCE = "resource"
    """Phi: a shared-resource node (smart rack, packing station); passes agents on."""
    RELAY = "relay"
    """Sigma: only passes agents on."""


@dataclass(frozen=True)
class Resource:
    """A shared resource. A ``handoff`` resource is a spot where one task of a sequence
    ends and the next begins: it passes from the one to the other (never merging them into
    one agent), and the next task releases it once the robot has left."""

    id: str
    description: str = ""
    handoff: bool = False


@dataclass(frozen=True)
class WorldSpec:
    """The simulated warehouse (pymunk) the site's ``sim`` robots live in."""

    layout: str = "paper-testbed"
    seed: int = 0
    noise: float = 0.0
    physics_hz: int = 100
    items: int = 4
    charger: bool = True


@dataclass(frozen=True)
class Step:
    """One step of a task program (the declarative step language of :mod:`programs`)."""

    op: str
    args: tuple[tuple[str, Any], ...] = ()

    def arg(self, name: str, default: Any = None) -> Any:
        return dict(self.args).get(name, default)

    def to_json(self) -> dict[str, Any]:
        return {"op": self.op, **dict(self.args)}

    @classmethod
    def from_json(cls, data: Mapping[str, Any]) -> "Step":
        items = {k: v for k, v in data.items() if k != "op"}
        return cls(str(data["op"]), tuple(sorted(items.items())))


@dataclass(frozen=True)
class Task:
    """A task template: the resources it holds, its program and its nominal duration."""

    id: str
    resources: frozenset[str]
    program: tuple[Step, ...]
    duration_s: float
    description: str = ""
    idempotent: bool = False
    """Safe to run again after an interrupted attempt (a robot lost mid-task): the
    distributor then re-runs it, logged ``rerun: true``; otherwise the job fails."""


@dataclass(frozen=True)
class Job:
    """A job: one or more sequences of task ids; sequences are independent of each other."""

    id: str
    sequences: tuple[tuple[str, ...], ...]

    @property
    def tasks(self) -> list[str]:
        return [t for seq in self.sequences for t in seq]


@dataclass(frozen=True)
class RobotSpec:
    """The robot paired with a robot node: which driver, and the driver's own options."""

    driver: str
    options: Mapping[str, Any] = field(default_factory=dict)


@dataclass(frozen=True)
class NodeSpec:
    id: str
    kind: NodeKind
    neighbours: tuple[str, ...]
    robot: RobotSpec | None = None
    resource: str | None = None
    battery_threshold_mv: float | None = None
    rejoin_mv: float | None = None


@dataclass(frozen=True)
class MigrationSpec:
    """How roaming agents pace themselves (see :class:`teop_hw.agent.MigrationPolicy`)."""

    ack_timeout_s: float = 2.0
    lease_s: float = 3.0
    """A robot that cannot renew its lease with the distributor for this long stops moving
    and holds its task (see README "Leases and fencing")."""
    safety_delay_s: float = 1.0
    """After a robot's lease ran out, the distributor waits this much longer before it
    re-issues that robot's agents (Chubby's lock-delay)."""
    backoff_base_s: float = 0.02
    backoff_max_s: float = 1.0
    policy: str = "conscientious"
    """``conscientious`` (the paper: least recently visited neighbour first) or ``guided``
    (towards the nearest robot whose beacon shows the state the agent serves; an agent
    with no such robot anywhere waits for one instead of walking)."""


@dataclass(frozen=True)
class ScriptStep:
    """A scripted change during a run: when an event matching ``when`` is logged (or
    ``at_s`` seconds after the start), do ``action`` (edit, drain, resume, start)."""

    when: Mapping[str, Any]
    action: str
    args: Mapping[str, Any]
    at_s: float | None = None
    delay_s: float = 0.0


@dataclass(frozen=True)
class Site:
    name: str
    prefix: str
    path: Path
    resources: Mapping[str, Resource]
    tasks: Mapping[str, Task]
    nodes: Mapping[str, NodeSpec]
    jobs: tuple[Job, ...]
    distributor_neighbours: tuple[str, ...]
    time_scale: float = 1.0
    migration: MigrationSpec = MigrationSpec()
    world: WorldSpec | None = None
    script: tuple[ScriptStep, ...] = ()
    deferred: tuple[str, ...] = ()
    """Robot nodes whose hosts start later (by a script step ``start``)."""

    @property
    def robot_nodes(self) -> list[NodeSpec]:
        return [n for n in self.nodes.values() if n.kind is NodeKind.ROBOT]

    @cached_property
    def hops(self) -> dict[str, dict[str, int]]:
        """Hop counts between every pair of nodes of the topology (BFS, computed once)."""
        out = {}
        for src in self.nodes:
            dist = {src: 0}
            queue = deque([src])
            while queue:
                n = queue.popleft()
                for m in self.nodes[n].neighbours:
                    if m not in dist:
                        dist[m] = dist[n] + 1
                        queue.append(m)
            out[src] = dist
        return out


# -- robot states -------------------------------------------------------------------------

DISTRIBUTOR = "jdist"
"""Node id of the Job Distributor in the agents' hop records."""


@dataclass(frozen=True, order=True)
class RobotState:
    """A robot's state, bound to a job: the paper's S_x^{Tj} "for job J".

    ``RobotState()`` is S1*, the free state. A robot that did T1 of job J2 (sequence 0) is
    in ``RobotState("J2", 0, "T2")``: waiting for T2 *of J2*. Because the job and sequence
    are part of the state, the T2 agent of J1 can never serve it.
    """

    job: str | None = None
    seq: int | None = None
    task: str | None = None

    @property
    def free(self) -> bool:
        return self.job is None

    def label(self) -> str:
        return "S1*" if self.free else f"S^{self.task}@{self.job}.{self.seq}"

    def to_json(self) -> dict[str, Any] | None:
        return None if self.free else {"job": self.job, "seq": self.seq, "task": self.task}

    @classmethod
    def from_json(cls, data: Mapping[str, Any] | None) -> "RobotState":
        if data is None:
            return FREE
        return cls(str(data["job"]), int(data["seq"]), str(data["task"]))


FREE = RobotState()
