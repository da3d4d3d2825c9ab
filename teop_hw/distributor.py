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
import secrets
import time
from dataclasses import dataclass, field
from typing import Any, Iterable, Mapping, Sequence

from .agent import RETURNING, AgentTask, MobileAgent
from .config import jobs_from_json
from .errors import AgentRejected, ConfigError, RunError
from .events import EventSink
from .migration import Delivery, Liveness, hand_over
from .model import DISTRIBUTOR, FREE, Job, RobotState, Site, Task
from .programs import parse_program
from .sequence import Edit, EditError, SequenceAgent, StateTransitionDB, apply_edits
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
        if r in handoff and idx == list(range(idx[0], idx[-1] + 1)):
            continue  # a spot handed along a run of consecutive tasks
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


def carry(tasks: Mapping[str, Task], tid: str) -> AgentTask:
    t = tasks[tid]
    return AgentTask(tid, tuple(sorted(t.resources)), t.program, t.duration_s)


def pack_sequence(job: str, s: int, seq: Sequence[str], tasks: Mapping[str, Task], site_prefix: str,
                  *, epoch: int = 0, handoff: frozenset[str] = frozenset(), first_is_head: bool = True,
                  version: int = 0) -> list[MobileAgent]:
    """Algorithm 1 for one sequence: an agent per group of tasks (cases A and C)."""
    groups = group_shared(seq, tasks, handoff)
    agents = []
    for g, group in enumerate(groups):
        serves = FREE if g == 0 and first_is_head else RobotState(job, s, group[0])
        sets = FREE if g == len(groups) - 1 else RobotState(job, s, groups[g + 1][0])
        agents.append(MobileAgent(id=f"{job}:{s}:{group[0]}", site=site_prefix, job=job, seq=s,
                                  tasks=[carry(tasks, t) for t in group], serves=serves, sets=sets,
                                  epoch=epoch, plan=list(seq), plan_version=version))
    return agents


def pack_job(job: Job, tasks: Mapping[str, Task], site_prefix: str, epoch: int = 0,
             handoff: frozenset[str] = frozenset(), version: int = 0) -> list[MobileAgent]:
    """Algorithm 1: pack a job into mobile agents (cases A, B and C), in release order.

    Case B falls out of the loop: every sequence's first agent serves S1*, so each
    independent sequence books a robot of its own."""
    return [a for s, seq in enumerate(job.sequences)
            for a in pack_sequence(job.id, s, seq, tasks, site_prefix, epoch=epoch,
                                   handoff=handoff, version=version)]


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
class _SeqPlan:
    """J_Dist's current plan for one sequence of a running job."""

    tasks: list[str]
    pos: dict[str, float]
    done: set[str] = field(default_factory=set)
    ran: list[str] = field(default_factory=list)  # done tasks, in the order they ran
    agent_of: dict[str, str] = field(default_factory=dict)
    finished: bool = False


@dataclass
class _JobState:
    job: Job
    order: int
    seqs: list[_SeqPlan]
    agents: dict[str, MobileAgent] = field(default_factory=dict)
    pending: set[str] = field(default_factory=set)
    out: set[str] = field(default_factory=set)
    returned: set[str] = field(default_factory=set)
    recalled: set[str] = field(default_factory=set)
    robot_of: dict[int, str] = field(default_factory=dict)  # sequence -> robot booked for it
    failed: str | None = None
    finished: bool = False


class JobDistributor:
    """J_Dist as a service on its own Zenoh session."""

    def __init__(self, site: Site, transport: Transport) -> None:
        self.site = site
        self.transport = transport
        # no batching delay: scripts and `submit --wait` react to its records
        self.events = EventSink(transport, DISTRIBUTOR, flush_delay_s=0.0)
        self.ledger = ResourceLedger()
        self.tasks: dict[str, Task] = dict(site.tasks)
        self.db = StateTransitionDB()
        self._jobs: dict[str, _JobState] = {}
        self._waiting: list[MobileAgent] = []
        self._active_seqs: set[tuple[str, int]] = set()
        self._robots: set[str] = set()
        self._entry_visits: dict[str, int] = {}
        self._sends = 0
        self._tasks: set[asyncio.Task] = set()
        self._handoff = frozenset(r.id for r in site.resources.values() if r.handoff)
        self._seq_pending: dict[int, set[str]] = {}  # version -> robots not yet confirmed
        self.inc = secrets.token_hex(4)
        """This distributor's incarnation: agents it issues carry it (kept in --state)."""
        self.nodes = Liveness()
        self.paused = False
        self._cancelled: set[str] = set()
        self._recalled: set[str] = set()
        self._fenced: dict[tuple[str, str], int] = {}
        self._control_version = 0
        self._sending: set[str] = set()
        self.store: Any = None  # a StateStore when run with --state
        from .recovery import Recovery

        self.recovery = Recovery(self)

    async def start(self) -> None:
        t = self.transport
        if await t.alive(t.key("alive", "jdist"), timeout=0.5):
            raise RunError(f"a Job Distributor already runs on site {self.site.prefix}; stop it first")
        t.serve(t.key("jdist", "control"), self._on_control)
        t.serve(t.key("jdist", "control-state"), self._on_control_state)
        self.recovery.start()
        t.serve(t.key("jdist", "inbox"), self._on_return)
        t.serve(t.key("jdist", "submit"), self._on_submit)
        t.serve(t.key("jdist", "status"), self._on_status)
        t.serve(t.key("jdist", "release"), self._on_release)
        t.serve(t.key("jdist", "edit"), self._on_edit)
        t.serve(t.key("jdist", "stdb"), self._on_stdb)
        t.serve(t.key("jdist", "freed"), self._on_freed)
        t.watch_tokens(t.key("alive", "robot", "*"), self._on_robot_token)
        self.nodes.watch(t, t.key("alive", "node", "*"))
        t.declare_token(t.key("alive", "jdist"))

    async def stop(self) -> None:
        self.recovery.stop()
        for task in list(self._tasks):
            task.cancel()
        await self.events.flush(1.0)
        self.events.close()

    # -- standing orders: cancelled jobs, recalled and fenced agents ----------------------------
    def control_state(self) -> dict[str, Any]:
        live = {jid for jid, js in self._jobs.items() if not js.finished}
        return {"version": self._control_version, "inc": self.inc,
                "cancelled": sorted(self._cancelled),
                "recalled": sorted(a for a in self._recalled if a.split(":", 1)[0] in live),
                "fenced": [[a, i, e] for (a, i), e in self._fenced.items()]}

    def _orders_changed(self) -> None:
        """Standing orders changed: publish them (hosts also read them on start and lease)."""
        self._control_version += 1
        self.transport.publish(self.transport.key("control", "state"),
                               json.dumps(self.control_state()).encode())

    def recall(self, aid: str) -> None:
        self._recalled.add(aid)
        self._orders_changed()

    def fence(self, aid: str, epoch: int) -> None:
        """Copies of ``aid`` below ``epoch`` are stale everywhere from now on."""
        self._fenced[(aid, self.inc)] = max(epoch, self._fenced.get((aid, self.inc), 0))
        self._orders_changed()

    async def _on_control_state(self, _payload: bytes, _key: str) -> bytes:
        return json.dumps(self.control_state()).encode()

    async def _on_control(self, payload: bytes, _key: str) -> bytes:
        """The operator's control plane: each order answered once applied, or refused."""
        try:
            d = json.loads(payload)
            if not isinstance(d, dict):
                raise TypeError("not an object")
        except (ValueError, TypeError, RecursionError):
            raise AgentRejected("malformed control message") from None
        return json.dumps(await self.order(d)).encode()

    async def order(self, d: dict[str, Any]) -> dict[str, Any]:
        """Apply one operator order (also from scripts and the console); the reply says what
        was applied. Raises AgentRejected with the reason when it cannot be applied."""
        op = str(d.get("op"))
        if op in ("drain", "resume", "threshold"):
            name = d.get("robot")
            node = self.site.nodes.get(name) if isinstance(name, str) else None
            if node is None or node.robot is None:
                raise AgentRejected(f"{op}: {str(name)[:40]!r} is not a robot of site {self.site.name}")
            robot = node.id
            t = self.transport
            res = await hand_over(t, t.key("node", robot, "control"), json.dumps(d).encode(),
                                  timeout=self.site.migration.ack_timeout_s,
                                  alive=lambda: robot in self.nodes, give_up_s=5.0)
            if res.delivery is Delivery.ACKED:
                reply = json.loads(res.reply)
                self.events.emit("operator_order", op=op, robot=robot, applied=reply.get("applied"))
                return dict(reply)
            if res.delivery is Delivery.REFUSED:
                raise AgentRejected(f"{op} {robot}: {res.reason}")
            raise AgentRejected(f"{op} {robot}: its host is not running ({res.reason})")
        if op == "cancel":
            name = d.get("job")
            js = self._jobs.get(name) if isinstance(name, str) else None
            if js is None:
                raise AgentRejected(f"cancel: no job {str(name)[:40]!r}")
            job = js.job.id
            if js.finished:
                raise AgentRejected(f"cancel: job {job} has already ended "
                                    f"({'failed' if js.failed else 'done'})")
            self.fail_job(job, "cancelled by the operator")
            return {"applied": f"job {job} cancelled"}
        if op in ("pause", "unpause"):
            self.paused = op == "pause"
            self.events.emit("distributor_paused" if self.paused else "distributor_resumed")
            if not self.paused:
                self._try_release()
            return {"applied": "distributor paused: no new agent is released"
                    if self.paused else "distributor resumed"}
        if op == "status":
            return self.status()
        raise AgentRejected(f"unknown order {op[:40]!r} (drain, resume, threshold, cancel, pause, unpause, status)")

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
        """Accept jobs (already validated); they may arrive at any time. Edits made so far
        apply to them from the start."""
        accepted = []
        edits = [e for _, e in self.db.edits]
        for job in jobs:
            if job.id in self._jobs:
                raise ConfigError("<submit>", f"jobs.{job.id}", "a job with this id was already submitted")
            seqs = tuple(tuple(apply_edits(seq, edits)) for seq in job.sequences)
            job = Job(job.id, tuple(s for s in seqs if s))
            js = _JobState(job, len(self._jobs),
                           [_SeqPlan(list(seq), {t: float(i) for i, t in enumerate(seq)}) for seq in job.sequences])
            self._jobs[job.id] = js
            self.events.emit("job_submitted", job=job.id, tasks=job.tasks,
                             sequences=[list(s) for s in job.sequences])
            for agent in pack_job(job, self.tasks, self.site.prefix, handoff=self._handoff,
                                  version=self.db.version):
                self._queue(js, agent)
            accepted.append(job.id)
        self._try_release()
        self.persist()
        return accepted

    def _queue(self, js: _JobState, agent: MobileAgent) -> None:
        agent.inc = self.inc
        base, n = agent.id, 1
        while agent.id in js.agents:  # a task deleted and inserted again gets a fresh agent
            n += 1
            agent.id = f"{base}#{n}"
        js.agents[agent.id] = agent
        js.pending.add(agent.id)
        for t in agent.task_ids:
            js.seqs[agent.seq].agent_of[t] = agent.id
        self._waiting.append(agent)

    def _order_key(self, agent: MobileAgent) -> tuple:
        js = self._jobs[agent.job]
        return (js.order, agent.seq, js.seqs[agent.seq].pos.get(agent.task_ids[0], 0.0))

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

    async def _on_stdb(self, _payload: bytes, _key: str) -> bytes:
        return json.dumps(self.db.to_json()).encode()

    def status(self) -> dict[str, Any]:
        return {
            "robots": sorted(self._robots),
            "held": self.ledger.snapshot(),
            "waiting": [a.id for a in sorted(self._waiting, key=self._order_key)],
            "active_sequences": sorted(f"{j}.{s}" for j, s in self._active_seqs),
            "stdb_version": self.db.version,
            "jobs": {jid: ("failed" if js.failed else "done" if js.finished else "running")
                     for jid, js in self._jobs.items()},
            "plans": {jid: [sp.tasks for sp in js.seqs] for jid, js in self._jobs.items()
                      if not js.finished},
            "reasons": {jid: js.failed for jid, js in self._jobs.items() if js.failed},
            "paused": self.paused,
            "lost_robots": sorted(self.recovery.lost),
        }

    # -- Algorithm 1: release when resources are free, else wait ----------------------------------
    def _try_release(self) -> None:
        if self.paused:
            return
        held = self.ledger.held()
        blocked: set[str] = set()
        slots = len(self._robots) - len(self._active_seqs)
        released = False
        self._waiting.sort(key=self._order_key)
        for agent in list(self._waiting):
            needs = set(agent.resources)
            # A re-issued agent that books a new robot for a started sequence has its slot.
            head = agent.serves.free and (agent.job, agent.seq) not in self._active_seqs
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
            js = self._jobs[agent.job]
            if head:
                self._active_seqs.add((agent.job, agent.seq))
            js.pending.discard(agent.id)
            js.out.add(agent.id)
            agent.plan = self.plan_for(js, agent)
            agent.plan_version = self.db.version
            self.events.emit("agent_released", agent=agent.id, job=agent.job,
                             tasks=agent.task_ids, resources=agent.resources,
                             serves=agent.serves.label(), sets=agent.sets.label(),
                             epoch=agent.epoch, **({"rerun": True} if agent.rerun else {}))
            robot = js.robot_of.get(agent.seq)
            guided = self.site.migration.policy == "guided" and robot in self._robots
            released = True
            # Guided: the sequence's robot is known, so the agent starts there.
            self.dispatch(agent, [robot] if robot is not None and guided and not head else None)
        if released:
            self.persist()  # saved before any send of it can leave

    @staticmethod
    def plan_for(js: _JobState, agent: MobileAgent) -> list[str]:
        """The plan an agent carries: a robot it books from S1* takes the sequence from
        there (a sequence moved to a new robot has tasks done elsewhere already)."""
        sp = js.seqs[agent.seq]
        return [t for t in sp.tasks if t not in sp.done] if agent.serves.free else list(sp.tasks)

    def _spawn(self, coro) -> None:
        task = asyncio.ensure_future(coro)
        self._tasks.add(task)
        task.add_done_callback(self._tasks.discard)

    def dispatch(self, agent: MobileAgent | SequenceAgent, entries: Sequence[str] | None = None) -> None:
        """Send an agent out; from now until a neighbour acks it J_Dist has it in custody."""
        self._sending.add(agent.id)
        self._spawn(self._send(agent, entries))

    def persist(self) -> None:
        """One transaction per decision when run with --state (no-op otherwise)."""
        if self.store is not None:
            self.store.save(self)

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
                    self._sends += 1
                    self._entry_visits[dst] = self._sends
                    agent.hop_seq += 1
                    agent.hops += 1
                    res = await hand_over(self.transport, self.transport.key("node", dst, "inbox"),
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
            self._sending.discard(agent.id)

    # -- agents coming back -----------------------------------------------------------------------
    async def _on_return(self, payload: bytes, _key: str) -> bytes:
        try:
            raw = json.loads(payload)
        except ValueError:
            raise AgentRejected("malformed agent: not JSON") from None
        if isinstance(raw, dict) and raw.get("type") == "sequence":
            seq_agent = SequenceAgent.from_json(raw, site=self.site.prefix)
            self.events.emit("sequence_done", agent=seq_agent.id, version=seq_agent.db.version,
                             updated=seq_agent.updated, missed=seq_agent.missed, hops=seq_agent.hops)
            self._seq_pending.get(seq_agent.db.version, set()).difference_update(seq_agent.updated)
            missed = [r for r in seq_agent.missed if r in self._robots]
            if missed and seq_agent.db.version == self.db.version and seq_agent.retries < 3:
                again = SequenceAgent(id=f"{seq_agent.id}r", site=self.site.prefix, db=seq_agent.db,
                                      targets=missed, released_ts=seq_agent.released_ts,
                                      retries=seq_agent.retries + 1)
                self.dispatch(again, missed)
            return b"ack"
        agent = MobileAgent.from_bytes(payload, site=self.site.prefix)
        js = self._jobs.get(agent.job)
        if js is None or agent.id not in js.agents or agent.mode != RETURNING:
            raise AgentRejected(f"agent {agent.id!r} was not released by this distributor")
        if agent.inc != self.inc:
            raise AgentRejected(f"agent {agent.id!r} was issued by another distributor incarnation")
        if agent.epoch != js.agents[agent.id].epoch:
            raise AgentRejected(f"agent {agent.id!r} epoch {agent.epoch} is stale "
                                f"(re-issued with epoch {js.agents[agent.id].epoch})")
        if agent.id in js.returned:
            return b"ack"  # a retried hand-over: already relinquished
        if agent.id not in js.out:
            raise AgentRejected(f"agent {agent.id!r} is not out")
        self.relinquish(agent)
        self.persist()
        return b"ack"

    async def _on_freed(self, payload: bytes, _key: str) -> bytes:
        """A robot ended its part of a job because an edit left it nothing to do."""
        try:
            d = json.loads(payload)
            job, seq, robot = str(d["job"]), int(d["seq"]), str(d["robot"])
        except (ValueError, KeyError, TypeError):
            raise AgentRejected("malformed report") from None
        js = self._jobs.get(job)
        if js is None or js.finished or not 0 <= seq < len(js.seqs) or js.seqs[seq].finished:
            return b"ack"
        sp = js.seqs[seq]
        for t in [t for t in sp.tasks if t not in sp.done]:
            self._drop_task(js, seq, t, f"robot {robot} had finished this job's part when the edit came")
        self.events.emit("job_replanned", job=job, version=self.db.version,
                         sequences=[list(p.tasks) for p in js.seqs])
        self._end_sequence(js, seq)
        self._check_finished(js)
        self._try_release()
        self.persist()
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
        if js is None or agent_id not in js.out or js.agents[agent_id].epoch != epoch \
                or str(d.get("inc", self.inc)) != self.inc:
            if js is not None and agent_id in js.returned:
                return b"ack"
            raise AgentRejected(f"agent {agent_id!r} is not out")
        freed = [r for r in wanted if self.ledger.holder(r) == agent_id]
        for r in freed:
            self.ledger.release_one(agent_id, r)
        if freed:
            self.events.emit("resource_released", agent=agent_id, job=job, robot=robot, resources=freed)
            self._try_release()
            self.persist()
        return b"ack"

    def relinquish(self, agent: MobileAgent) -> None:
        js = self._jobs[agent.job]
        self.recovery.returned(agent.id)
        js.out.discard(agent.id)
        js.returned.add(agent.id)
        outcome = agent.outcome or {}
        ok = bool(outcome.get("ok"))
        freed = self.ledger.release(agent.id)
        self.events.emit("agent_returned", agent=agent.id, job=agent.job, resources=freed, ok=ok,
                         hops=agent.hops)
        sp = js.seqs[agent.seq]
        if outcome.get("robot"):
            js.robot_of[agent.seq] = str(outcome["robot"])
        if ok:
            sp.done |= set(agent.task_ids)
            sp.ran += [t for t in agent.task_ids if t not in sp.ran]
            for t in agent.task_ids:  # a copy queued for a task that has now run (re-inserted)
                other = sp.agent_of.get(t)
                if other and other != agent.id:
                    self._discard_agent(js, other)
                sp.agent_of.pop(t, None)
            self._reconcile(js, agent.seq, agent.task_ids[-1],
                            outcome["next"] if "next" in outcome else
                            (None if agent.sets.free else agent.sets.task),
                            outcome.get("now"), int(outcome.get("stdb_version", 0)))
        elif not outcome.get("cancelled") and js.failed is None:
            self._fail(js, str(outcome.get("reason") or "task failed"))
        elif agent.serves.free and not sp.done and not sp.finished and js.failed is None:
            # A recalled first agent never booked a robot: the sequence has not started.
            self._active_seqs.discard((agent.job, agent.seq))
            self._restart_sequence(js, agent.seq)
        self._check_finished(js)
        self._try_release()

    def _reconcile(self, js: _JobState, s: int, last: str, nxt: str | None,
                   robot_plan: Sequence[str] | None = None, robot_version: int = 0) -> None:
        """The robot decided its next task from its own database; follow it. Tasks of the
        plan it will not run (an insert its database did not have yet) are not run for this
        job; its order is the order."""
        sp = js.seqs[s]
        if robot_plan is not None:
            robot_plan = [str(t) for t in robot_plan]
            newer = [t for t in sp.tasks if t not in robot_plan and t not in sp.done
                     and self._introduced_after(t, robot_version)]
            skip = [t for t in sp.tasks if t not in sp.done and t not in robot_plan and t not in newer]
            # What ran, in the order it ran; then the robot's order for what it will run;
            # then J_Dist's inserts the robot has not heard of yet.
            order = [t for t in sp.ran if t in sp.tasks] + \
                    [t for t in robot_plan if t in sp.tasks and t not in sp.done] + newer
            order += [t for t in sp.tasks if t not in order]
            reordered = order != sp.tasks
            for i, t in enumerate(order):
                sp.pos[t] = float(i)
            sp.tasks = order
            if nxt is None:
                skip += [t for t in newer]
            if reordered and not skip:
                self.events.emit("job_replanned", job=js.job.id, version=self.db.version,
                                 sequences=[list(p.tasks) for p in js.seqs])
        else:
            after = sp.pos.get(last, -1.0)
            remaining = [t for t in sp.tasks if t not in sp.done and sp.pos[t] > after]
            if nxt is None:
                skip = remaining
            elif nxt in remaining:
                skip = remaining[:remaining.index(nxt)]
            else:
                skip = []  # the robot waits for a task deleted since; mu_seq moves it on
        for t in skip:
            self._drop_task(js, s, t, "the robot had passed that point when the edit reached it")
        if skip:
            self.events.emit("job_replanned", job=js.job.id, version=self.db.version,
                             sequences=[list(p.tasks) for p in js.seqs])
        if nxt is None or not [t for t in sp.tasks if t not in sp.done]:
            self._end_sequence(js, s)

    def _introduced_after(self, task: str, robot_version: int) -> bool:
        """An edit the robot's database did not have yet put ``task`` into the plan: keep it,
        the robot takes it once mu_seq reaches it (or reports it passed)."""
        return any(v > robot_version and e.kind in ("insert", "move") and e.task == task
                   for v, e in self.db.edits)

    def _discard_agent(self, js: _JobState, aid: str) -> None:
        agent = js.agents[aid]
        if aid in js.pending:
            js.pending.discard(aid)
            js.returned.add(aid)
            if agent in self._waiting:
                self._waiting.remove(agent)
        elif aid in js.out:
            js.recalled.add(aid)
            self.recall(aid)

    def _restart_sequence(self, js: _JobState, s: int) -> None:
        """Re-pack a sequence that has not started, so its (new) first task books a robot."""
        sp = js.seqs[s]
        for t in list(sp.tasks):
            aid = sp.agent_of.pop(t, None)
            if aid:
                self._discard_agent(js, aid)
        if not sp.tasks:
            self._end_sequence(js, s)
            return
        for agent in pack_sequence(js.job.id, s, sp.tasks, self.tasks, self.site.prefix,
                                   handoff=self._handoff, version=self.db.version):
            self._queue(js, agent)

    def _end_sequence(self, js: _JobState, s: int) -> None:
        js.seqs[s].finished = True
        self._active_seqs.discard((js.job.id, s))

    def _drop_task(self, js: _JobState, s: int, task: str, reason: str) -> None:
        """Take ``task`` out of a running job's plan, with its agent if that carries only it."""
        sp = js.seqs[s]
        if task in sp.tasks:
            sp.tasks.remove(task)
        aid = sp.agent_of.pop(task, None)
        self.events.emit("task_skipped", job=js.job.id, task=task, reason=reason)
        if aid is None:
            return
        agent = js.agents[aid]
        if aid in js.pending:
            head = agent.serves.free
            agent.tasks = [t for t in agent.tasks if t.task != task]
            if not agent.tasks:
                js.pending.discard(aid)
                js.returned.add(aid)
                self._waiting.remove(agent)
                if head and not sp.done:
                    self._restart_sequence(js, s)  # the next task now starts the sequence
            elif not head:
                agent.serves = RobotState(js.job.id, s, agent.tasks[0].task)
        elif aid in js.out and len(agent.tasks) == 1:
            js.recalled.add(aid)
            self.recall(aid)

    def _fail(self, js: _JobState, reason: str) -> None:
        js.failed = reason
        for agent in [a for a in self._waiting if a.job == js.job.id]:
            self._waiting.remove(agent)
            js.pending.discard(agent.id)
        for key in [k for k in self._active_seqs if k[0] == js.job.id]:
            self._active_seqs.discard(key)
        self._cancelled.add(js.job.id)
        self._orders_changed()
        self.events.emit("job_failed", job=js.job.id, reason=reason)
        js.finished = True
        self.persist()

    def _check_finished(self, js: _JobState) -> None:
        if js.failed is None and not js.finished and not js.out and not js.pending \
                and all(sp.finished or not [t for t in sp.tasks if t not in sp.done] for sp in js.seqs):
            js.finished = True
            for s in range(len(js.seqs)):
                self._end_sequence(js, s)
            self.events.emit("job_done", job=js.job.id)
            self.persist()

    def fail_job(self, job_id: str, reason: str) -> None:
        """Give up on a job (operator or run timeout); its agents are recalled."""
        js = self._jobs.get(job_id)
        if js is not None and not js.finished:
            self._fail(js, reason)

    def agents_out(self) -> set[str]:
        """Agents released and not yet back (or written off)."""
        return {a for js in self._jobs.values() for a in js.out}

    def unfinished(self) -> list[str]:
        return [jid for jid, js in self._jobs.items() if not js.finished]

    # -- on-the-fly programming -----------------------------------------------------------------
    async def _on_edit(self, payload: bytes, _key: str) -> bytes:
        try:
            edit = Edit.from_json(json.loads(payload))
        except (ValueError, KeyError, TypeError) as exc:
            raise ValueError(f"malformed edit: {exc}") from None
        try:
            version = self.edit(edit)
        except EditError as exc:
            raise ValueError(str(exc)) from None
        return json.dumps({"version": version}).encode()

    def _validate(self, edit: Edit) -> Task | None:
        """Raise EditError if the edit cannot apply; the task an insert brings, if new."""
        known = self.tasks
        new_task = None
        if edit.kind not in ("insert", "delete", "move", "replace"):
            raise EditError(f"unknown edit {edit.kind!r}")
        if edit.program is not None or edit.resources is not None or edit.duration_s is not None:
            if edit.kind not in ("insert", "replace"):
                raise EditError(f"{edit.kind}: program, resources and duration go with insert or replace")
        base = known.get(edit.task)
        if edit.kind == "insert" and base is None and edit.program is None:
            raise EditError(f"insert: task {edit.task!r} is not defined (give its program and resources)")
        if edit.kind != "insert" and base is None:
            raise EditError(f"{edit.kind}: unknown task {edit.task!r}")
        if edit.kind in ("insert", "replace") and (edit.program is not None or edit.resources is not None
                                                   or edit.duration_s is not None or base is None):
            program = base.program if base else ()
            if edit.program is not None:
                parsed, sub, reason = parse_program(list(edit.program))
                if parsed is None:
                    raise EditError(f"{edit.kind} {edit.task}: program{sub}: {reason}")
                program = parsed
            resources = frozenset(edit.resources) if edit.resources is not None else (
                base.resources if base else frozenset())
            if not resources:
                raise EditError(f"{edit.kind} {edit.task}: a task must hold at least one resource")
            unknown = sorted(r for r in resources if r not in self.site.resources)
            if unknown:
                raise EditError(f"{edit.kind} {edit.task}: unknown resource {unknown[0]!r}")
            duration = edit.duration_s if edit.duration_s is not None else (base.duration_s if base else 1.0)
            if not duration > 0:
                raise EditError(f"{edit.kind} {edit.task}: duration_s must be > 0")
            new_task = Task(edit.task, resources, program, duration)
        if edit.kind in ("insert", "move"):
            if edit.after is None:
                raise EditError(f"{edit.kind} {edit.task}: say after which task")
            if edit.after not in known:
                raise EditError(f"{edit.kind} {edit.task}: unknown task {edit.after!r}")
            if edit.after == edit.task:
                raise EditError(f"{edit.kind} {edit.task}: a task cannot follow itself")
        for js in self._jobs.values():
            if js.finished:
                continue
            for sp in js.seqs:
                if edit.kind == "insert" and edit.after in sp.tasks and edit.task in sp.tasks:
                    raise EditError(f"insert {edit.task} after {edit.after} would make job {js.job.id} "
                                    f"cyclic: {edit.task} is already in its sequence")
                applies = edit.kind == "insert" and edit.after in sp.tasks and edit.after not in sp.done
                if applies and any(edit.task in (o.tasks + list(o.done)) for o in js.seqs if o is not sp):
                    raise EditError(f"insert {edit.task}: job {js.job.id} has it in another sequence "
                                    "already (a task appears once per job)")
                if applies and edit.task in sp.done:
                    raise EditError(f"insert {edit.task}: it has already run in job {js.job.id}")
                if edit.kind == "delete" and sp.tasks == [edit.task] and not sp.done:
                    raise EditError(f"delete {edit.task} would leave job {js.job.id} with an empty sequence")
        return new_task

    def edit(self, *edits: Edit) -> int:
        """Apply edits to the sequence (Python API; ``teop edit`` calls it over Zenoh), as
        one new database version carried by one sweep of mu_seq.

        Returns the new version. A bad edit raises EditError and changes nothing (in a
        batch, the edits before it stay applied only if they were valid on their own)."""
        if not edits:
            return self.db.version
        version = self.db.version + 1
        applied = 0
        try:
            for edit in edits:
                new_task = self._validate(edit)
                if new_task is not None:
                    self.tasks[edit.task] = new_task
                self.db.edits.append((version, edit))
                self.db.version = version
                applied += 1
                for js in self._jobs.values():
                    if not js.finished:
                        self._replan(js, edit)
                self.events.emit("sequence_edit", version=version, edit=edit.to_json(),
                                 text=edit.describe())
        finally:
            if applied:  # what was applied must reach the robots, whatever came after
                self._release_sequence_agents()
                for js in list(self._jobs.values()):
                    self._check_finished(js)
                self._try_release()
                self.persist()
        return version

    def _replan(self, js: _JobState, edit: Edit) -> None:
        changed = False
        for s, sp in enumerate(js.seqs):
            if sp.finished:
                continue
            if edit.kind == "replace":
                for aid in [a for a in js.pending if edit.task in js.agents[a].task_ids]:
                    agent = js.agents[aid]
                    agent.tasks = [carry(self.tasks, t.task) if t.task == edit.task else t for t in agent.tasks]
                continue
            passed = set(sp.done)
            new = apply_edits(sp.tasks, [edit], passed)
            if new == sp.tasks:
                continue
            changed = True
            for t in [t for t in sp.tasks if t not in new and t not in sp.done]:
                sp.tasks.remove(t)
                self._drop_task(js, s, t, f"deleted ({edit.describe()})")
            if edit.kind in ("insert", "move"):
                i = new.index(edit.task)
                before = sp.pos[new[i - 1]] if i > 0 else -1.0
                after = next((sp.pos[t] for t in new[i + 1:] if t in sp.pos and t != edit.task), before + 2.0)
                sp.pos[edit.task] = (before + after) / 2
            sp.tasks = [t for t in new]
            if edit.kind == "insert":
                agent = pack_sequence(js.job.id, s, [edit.task], self.tasks, self.site.prefix,
                                      first_is_head=False, version=self.db.version)[0]
                nxt = new[new.index(edit.task) + 1] if new.index(edit.task) + 1 < len(new) else None
                agent.sets = RobotState(js.job.id, s, nxt) if nxt else FREE
                self._queue(js, agent)
        if changed:
            self.events.emit("job_replanned", job=js.job.id, sequences=[list(sp.tasks) for sp in js.seqs],
                             version=self.db.version)

    def _release_sequence_agents(self) -> None:
        """mu_seq: a copy per robot (at most 16), so the new version spreads in parallel
        along shortest paths instead of one long sweep."""
        robots = sorted(self._robots)
        if not robots:
            return
        entries = list(self.site.distributor_neighbours)
        hops = self.site.hops
        copies = max(1, min(len(robots), 16))
        self._seq_pending[self.db.version] = set(robots)
        self._spawn(self._watch_sequence(self.db.version))
        for i in range(copies):
            targets = robots[i::copies]
            agent = SequenceAgent(id=f"mu_seq-v{self.db.version}-{i + 1}", site=self.site.prefix,
                                  db=StateTransitionDB(self.db.version, list(self.db.edits)),
                                  targets=targets, released_ts=time.time())
            self.events.emit("sequence_released", agent=agent.id, version=self.db.version,
                             targets=agent.targets)
            # Enter the network at the neighbour nearest to this copy's robots.
            entry = min(entries, key=lambda e: min(hops.get(e, {}).get(t, 10**6) for t in targets))
            self.dispatch(agent, [entry] + [e for e in entries if e != entry])

    async def _watch_sequence(self, version: int, wait_s: float = 3.0) -> None:
        """A copy of mu_seq that has not reported back in time is sent again, straight to
        the robots it had (a copy can be lost with a host, or stall)."""
        for attempt in range(3):
            await asyncio.sleep(wait_s)
            left = self._seq_pending.get(version, set()) & self._robots
            if not left or version != self.db.version:
                break
            again = SequenceAgent(id=f"mu_seq-v{version}-again{attempt + 1}", site=self.site.prefix,
                                  db=StateTransitionDB(self.db.version, list(self.db.edits)),
                                  targets=sorted(left), released_ts=time.time())
            self.events.emit("sequence_released", agent=again.id, version=version, targets=again.targets)
            self.dispatch(again, sorted(left))
        self._seq_pending.pop(version, None)

