"""The Job Distributor J_Dist: the paper's Algorithm 1, its ledger and its service.

Packing (:func:`pack_job`), per sequence of a job:

* Case A, sequential tasks with distinct resources: one agent a task, each serving the
  state the previous one set (S1* -> S2^T2 -> S3^T3 -> S1*).
* Case B, independent sequences in one job: each sequence starts from S1*, so each books a
  robot of its own and they run in parallel.
* Case C, tasks that share resources: packed into one agent that runs them back to back on
  one robot. If resource sets chain (T1 and T3 share a resource, so T2 in between must be
  on the same robot anyway), the whole span is one agent; overlapping spans merge.

The ledger (:class:`ResourceLedger`) records which released agent holds which resource.
An agent is released only when every resource it needs is free; otherwise J_Dist waits for
the holder to come back and relinquish. Waiting is strictly first-come first-served per
resource (an agent never overtakes an earlier one that needs any of its resources).

Deadlock. Circular wait cannot arise: jobs are DAGs (Kahn's algorithm at load) and all
agents acquire resources in one global order (submission order). Hold-and-wait remains: a
robot booked for job J holds itself while it waits for J's next agent, and a roaming agent
holds its resources while it looks for a robot. If every robot were booked by sequences
whose next agents wait behind a sequence that has no robot, nothing could move. J_Dist
avoids that with admission control: a sequence's first agent (the one that books a robot)
is released only while the number of sequences in progress is below the number of robots
in the pool, and admission slots are handed out in the same first-come order. Every
started sequence therefore has a robot, and the earliest unfinished job always progresses.
"""

from __future__ import annotations

import asyncio
import json
import logging
from dataclasses import dataclass, field
from typing import Any, Iterable, Mapping, Sequence

from .agent import RETURNING, AgentTask, MobileAgent
from .config import jobs_from_json
from .errors import AgentRejected, ConfigError, MigrationError, TeopError
from .events import EventSink
from .model import DISTRIBUTOR, FREE, Job, RobotState, Site, Task
from .transport import Transport

log = logging.getLogger(__name__)


# -- Algorithm 1: packing ---------------------------------------------------------------------


def group_shared(seq: Sequence[str], tasks: Mapping[str, Task],
                 handoff: frozenset[str] = frozenset()) -> list[list[str]]:
    """Split a sequence into agent groups: tasks that share resources go together (case C).

    A hand-off spot shared only by two consecutive tasks (one ends there, the next starts
    there) does not merge them: the ledger passes it from one agent to the next."""
    first: dict[str, int] = {}
    last: dict[str, int] = {}
    uses: dict[str, list[int]] = {}
    for i, tid in enumerate(seq):
        for r in tasks[tid].resources:
            uses.setdefault(r, []).append(i)
    for r, idx in uses.items():
        if r in handoff and len(idx) == 2 and idx[1] == idx[0] + 1:
            continue
        first[r], last[r] = idx[0], idx[-1]
    # Each shared resource spans [first, last]; merge overlapping spans.
    reach = list(range(len(seq)))
    for r in first:
        for i in range(first[r], last[r] + 1):
            reach[i] = max(reach[i], last[r])
    groups, i = [], 0
    while i < len(seq):
        end = reach[i]
        j = i
        while j <= end:
            end = max(end, reach[j])
            j += 1
        groups.append(list(seq[i:j]))
        i = j
    return groups


def pack_job(job: Job, tasks: Mapping[str, Task], site_prefix: str, epoch: int = 0,
             handoff: frozenset[str] = frozenset()) -> list[MobileAgent]:
    """Algorithm 1: pack a job into mobile agents (cases A, B and C), in release order."""
    agents: list[MobileAgent] = []
    for s, seq in enumerate(job.sequences):
        groups = group_shared(seq, tasks, handoff)
        for g, group in enumerate(groups):
            serves = FREE if g == 0 else RobotState(job.id, s, group[0])
            sets = FREE if g == len(groups) - 1 else RobotState(job.id, s, groups[g + 1][0])
            carried = [AgentTask(t, tuple(sorted(tasks[t].resources)), tasks[t].program,
                                 tasks[t].duration_s) for t in group]
            agents.append(MobileAgent(id=f"{job.id}:{s}:{group[0]}", site=site_prefix, job=job.id,
                                      seq=s, tasks=carried, serves=serves, sets=sets, epoch=epoch))
    return agents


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

    def release_one(self, agent_id: str, resource: str) -> None:
        if self._holder.get(resource) == agent_id:
            del self._holder[resource]

    def release(self, agent_id: str) -> list[str]:
        freed = [r for r, a in self._holder.items() if a == agent_id]
        for r in freed:
            del self._holder[r]
        return freed

    def snapshot(self) -> dict[str, str]:
        return dict(self._holder)


@dataclass
class _JobState:
    job: Job
    agents: dict[str, MobileAgent]
    out: set[str] = field(default_factory=set)
    returned: set[str] = field(default_factory=set)
    failed: str | None = None
    finished: bool = False


class JobDistributor:
    """J_Dist as a service on its own Zenoh session."""

    def __init__(self, site: Site, transport: Transport) -> None:
        self.site = site
        self.transport = transport
        self.events = EventSink(transport, DISTRIBUTOR)
        self.ledger = ResourceLedger()
        self._jobs: dict[str, _JobState] = {}
        self._waiting: list[MobileAgent] = []
        self._active_seqs: set[tuple[str, int]] = set()
        self._robots: set[str] = set()
        self._entry_visits: dict[str, int] = {}
        self._sends = 0
        self._tasks: set[asyncio.Task] = set()
        self._idle = asyncio.Event()
        self._idle.set()
        self._handoff = frozenset(r.id for r in site.resources.values() if r.handoff)

    async def start(self) -> None:
        t = self.transport
        t.serve(t.key("jdist", "inbox"), self._on_return)
        t.serve(t.key("jdist", "submit"), self._on_submit)
        t.serve(t.key("jdist", "status"), self._on_status)
        t.serve(t.key("jdist", "release"), self._on_release)
        t.watch_tokens(t.key("alive", "robot", "*"), self._on_robot_token)

    async def stop(self) -> None:
        for task in list(self._tasks):
            task.cancel()

    # -- pool -------------------------------------------------------------------------------------
    def _on_robot_token(self, key: str, alive: bool) -> None:
        robot = key.rsplit("/", 1)[-1]
        if alive:
            self._robots.add(robot)
        else:
            self._robots.discard(robot)
        self._try_release()

    @property
    def pool(self) -> set[str]:
        return set(self._robots)

    # -- submission -------------------------------------------------------------------------------
    def submit(self, jobs: Iterable[Job]) -> list[str]:
        """Accept jobs (already validated); they may arrive at any time."""
        accepted = []
        for job in jobs:
            if job.id in self._jobs:
                raise ConfigError("<submit>", f"jobs.{job.id}", "a job with this id was already submitted")
            agents = pack_job(job, self.site.tasks, self.site.prefix, handoff=self._handoff)
            self._jobs[job.id] = _JobState(job, {a.id: a for a in agents})
            self.events.emit("job_submitted", job=job.id, tasks=job.tasks,
                             sequences=[list(s) for s in job.sequences])
            self._waiting.extend(agents)
            accepted.append(job.id)
        self._idle.clear()
        self._try_release()
        return accepted

    async def _on_submit(self, payload: bytes, _key: str) -> bytes:
        try:
            data = json.loads(payload)
            source = str(data.get("source", "<submit>"))
            jobs = jobs_from_json(data.get("jobs"), source, self.site, taken=self._jobs)
        except (ValueError, AttributeError) as exc:
            raise ValueError(f"malformed submission: {exc}") from None
        except ConfigError as exc:
            raise ValueError(str(exc)) from None
        return json.dumps({"accepted": self.submit(jobs)}).encode()

    async def _on_status(self, _payload: bytes, _key: str) -> bytes:
        return json.dumps(self.status()).encode()

    def status(self) -> dict[str, Any]:
        return {
            "robots": sorted(self._robots),
            "held": self.ledger.snapshot(),
            "waiting": [a.id for a in self._waiting],
            "active_sequences": sorted(f"{j}.{s}" for j, s in self._active_seqs),
            "jobs": {jid: ("failed" if js.failed else "done" if js.finished else "running")
                     for jid, js in self._jobs.items()},
        }

    # -- Algorithm 1: release when resources are free, else wait ----------------------------------
    def _try_release(self) -> None:
        held = self.ledger.held()
        blocked: set[str] = set()
        slots = len(self._robots) - len(self._active_seqs)
        for agent in list(self._waiting):
            needs = set(agent.resources)
            head = agent.serves.free
            ok = not (needs & held) and not (needs & blocked)
            if head:
                ok = ok and slots > 0
                slots -= 1  # admission slots go in first-come order, like resources
            if not ok:
                blocked |= needs  # later agents must not overtake this one
                continue
            self._waiting.remove(agent)
            self.ledger.acquire(agent.id, needs)
            held |= needs
            if head:
                self._active_seqs.add((agent.job, agent.seq))
            self._jobs[agent.job].out.add(agent.id)
            self.events.emit("agent_released", agent=agent.id, job=agent.job,
                             tasks=agent.task_ids, resources=agent.resources,
                             serves=agent.serves.label(), sets=agent.sets.label(),
                             epoch=agent.epoch)
            self._spawn(self._send(agent))

    def _spawn(self, coro) -> None:
        task = asyncio.ensure_future(coro)
        self._tasks.add(task)
        task.add_done_callback(self._tasks.discard)

    async def _send(self, agent: MobileAgent) -> None:
        """Hand a released agent to one of J_Dist's neighbours; it is never dropped."""
        delay = 0.05
        while True:
            tried: set[str] = set()
            for _ in self.site.distributor_neighbours:
                dst = min((n for n in self.site.distributor_neighbours if n not in tried),
                          key=lambda n: self._entry_visits.get(n, -1))
                tried.add(dst)
                self._sends += 1
                self._entry_visits[dst] = self._sends
                agent.hop_seq += 1
                agent.hops += 1
                try:
                    await self.transport.request(self.transport.key("node", dst, "inbox"),
                                                 agent.to_bytes(),
                                                 timeout=self.site.migration.ack_timeout_s)
                except MigrationError as exc:
                    agent.hops -= 1
                    log.info("release of %s to %s failed: %s", agent.id, dst, exc.reason)
                    continue
                self.events.emit("agent_hop", agent=agent.id, src=DISTRIBUTOR, dst=dst)
                return
            await asyncio.sleep(delay)
            delay = min(2.0, delay * 2)

    # -- agents coming back -----------------------------------------------------------------------
    async def _on_return(self, payload: bytes, _key: str) -> bytes:
        agent = MobileAgent.from_bytes(payload, site=self.site.prefix)
        js = self._jobs.get(agent.job)
        if js is None or agent.id not in js.agents or agent.mode != RETURNING:
            raise AgentRejected(f"agent {agent.id!r} was not released by this distributor")
        if agent.epoch != js.agents[agent.id].epoch:
            raise AgentRejected(f"agent {agent.id!r} epoch {agent.epoch} is stale")
        if agent.id in js.returned:
            return b"ack"  # a retried hand-over: already relinquished
        if agent.id not in js.out:
            raise AgentRejected(f"agent {agent.id!r} is not out")
        self.relinquish(agent)
        return b"ack"

    async def _on_release(self, payload: bytes, _key: str) -> bytes:
        """A resident agent relinquishes hand-off resources its robot has left (mid-task)."""
        try:
            d = json.loads(payload)
            agent_id, epoch, robot = str(d["agent"]), int(d["epoch"]), str(d["robot"])
            wanted = [str(r) for r in d["resources"]]
        except (ValueError, KeyError, TypeError):
            raise AgentRejected("malformed release") from None
        job = agent_id.split(":", 1)[0]
        js = self._jobs.get(job)
        if js is None or agent_id not in js.out or js.agents[agent_id].epoch != epoch:
            if js is not None and agent_id in js.returned:
                return b"ack"
            raise AgentRejected(f"agent {agent_id!r} is not out")
        freed = [r for r in wanted if self.ledger.holder(r) == agent_id]
        for r in freed:
            self.ledger.release_one(agent_id, r)
        if freed:
            self.events.emit("resource_released", agent=agent_id, job=job, robot=robot, resources=freed)
            self._try_release()
        return b"ack"

    def relinquish(self, agent: MobileAgent) -> None:
        js = self._jobs[agent.job]
        js.out.discard(agent.id)
        js.returned.add(agent.id)
        outcome = agent.outcome or {}
        ok = bool(outcome.get("ok"))
        freed = self.ledger.release(agent.id)
        self.events.emit("agent_returned", agent=agent.id, job=agent.job, resources=freed, ok=ok,
                         hops=agent.hops)
        seq_key = (agent.job, agent.seq)
        if not ok or agent.sets.free:
            self._active_seqs.discard(seq_key)
        if not ok and not outcome.get("cancelled") and js.failed is None:
            self._fail(js, str(outcome.get("reason") or "task failed"))
        self._check_finished(js)
        self._try_release()

    def _fail(self, js: _JobState, reason: str) -> None:
        js.failed = reason
        for agent in [a for a in self._waiting if a.job == js.job.id]:
            self._waiting.remove(agent)
        for key in [k for k in self._active_seqs if k[0] == js.job.id]:
            self._active_seqs.discard(key)
        self.transport.publish(self.transport.key("control", "cancel"),
                               json.dumps({"job": js.job.id}).encode())
        self.events.emit("job_failed", job=js.job.id, reason=reason)
        js.finished = True

    def _check_finished(self, js: _JobState) -> None:
        if js.failed is None and not js.finished and js.returned == set(js.agents):
            js.finished = True
            self.events.emit("job_done", job=js.job.id)
        if all(j.finished and not j.out for j in self._jobs.values()):
            self._idle.set()

    def fail_job(self, job_id: str, reason: str) -> None:
        """Give up on a job (operator or run timeout); its agents are recalled."""
        js = self._jobs.get(job_id)
        if js is not None and not js.finished:
            self._fail(js, reason)

    def unfinished(self) -> list[str]:
        return [jid for jid, js in self._jobs.items() if not js.finished]
