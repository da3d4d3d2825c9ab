"""Leases, fencing and the recovery of lost agents: the distributor's side of faults.

Timing argument (the README's "Leases and fencing" says the same):

* A robot renews its lease with the distributor every ``lease_s / 4``. A renewal counts
  from the moment the robot *sent* it, so the robot's own idea of its lease always ends no
  later than the distributor's (``last renewal received + lease_s``).
* Every driver call of a task goes through the robot's lease gate: once the lease has run
  out, the robot stops its motors and holds the task until a renewal succeeds.
* The distributor declares a robot lost only when it has heard nothing from it for
  ``lease_s + safety_delay_s``. By then the robot has been standing still for at least
  ``safety_delay_s`` (which covers clock-rate drift and the last message in flight), so
  the lost robot and the robot that takes over its re-issued agent never move at once.
* A re-issued agent carries ``epoch + 1``; every host, and the distributor's claim check
  before a task starts, refuses a lower epoch, so a stale copy that resurfaces (a paused
  host resumed, a partition healed) cannot start a task.

Agents lost while roaming (with a relay host, or in doubt after a hand-over) are found by
a custody audit: every live host says which agents it holds; an agent out in the ledger
that no host holds twice in a row is re-issued with the same state it served.
"""

from __future__ import annotations

import asyncio
import json
import logging
import time
from typing import TYPE_CHECKING, Any

from .agent import ROAMING, MobileAgent
from .errors import AgentRejected
from .model import FREE

if TYPE_CHECKING:
    from .distributor import JobDistributor, _JobState

log = logging.getLogger(__name__)


class Recovery:
    """Robot leases, claims, custody audits and re-issue, for one :class:`JobDistributor`."""

    def __init__(self, jd: "JobDistributor") -> None:
        self.jd = jd
        self.seen: dict[str, float] = {}  # robot -> monotonic time of its last lease or claim
        self.resident: dict[str, tuple[str, str, int]] = {}  # robot -> agent running on it
        self.lost: set[str] = set()  # declared lost; told so when it renews again
        self.started = time.monotonic()
        self._tasks: set[asyncio.Task] = set()
        self._audit_due: float | None = None
        self._down_at: dict[str, float] = {}  # node -> monotonic time its token last vanished

    # -- life cycle -----------------------------------------------------------------------------
    def start(self) -> None:
        t = self.jd.transport
        self.started = time.monotonic()
        t.serve(t.key("jdist", "lease"), self._on_lease)
        t.serve(t.key("jdist", "claim"), self._on_claim)
        t.serve(t.key("jdist", "doubt"), self._on_doubt)
        self.jd.nodes.listen(self._on_node)
        self._spawn(self._watchdog())
        if any(js.out for js in self.jd._jobs.values() if not js.finished):
            # Restarted with saved state: agents are somewhere; look once hosts had time to renew.
            self.schedule_audit(self.spec.lease_s + self.spec.safety_delay_s)

    def stop(self) -> None:
        for task in list(self._tasks):
            task.cancel()

    def _spawn(self, coro: Any) -> None:
        task = asyncio.ensure_future(coro)
        self._tasks.add(task)
        task.add_done_callback(self._tasks.discard)

    @property
    def spec(self):
        return self.jd.site.migration

    # -- the robots' side: leases and claims ------------------------------------------------------
    def _robot(self, d: dict[str, Any]) -> str:
        robot = d.get("robot")
        node = self.jd.site.nodes.get(robot) if isinstance(robot, str) else None
        if node is None or node.robot is None:
            raise AgentRejected(f"{str(robot)[:40]!r} is not a robot of this site")
        return str(robot)

    async def _on_lease(self, payload: bytes, _key: str) -> bytes:
        try:
            d = json.loads(payload)
            robot = self._robot(d)
            res = d.get("resident")
            resident = (str(res[0]), str(res[1]), int(res[2])) if res else None
        except (ValueError, TypeError, IndexError, RecursionError, AttributeError):
            raise AgentRejected("malformed lease renewal") from None
        self.seen[robot] = time.monotonic()
        lost = robot in self.lost
        if lost:
            self.lost.discard(robot)
            self.resident.pop(robot, None)
            self.jd.events.emit("robot_reconnected", robot=robot,
                                reason="declared lost earlier; its stale agents were dropped")
        elif resident is not None and self._current(*resident) is not None:
            self.resident[robot] = resident
        elif resident is None:
            self.resident.pop(robot, None)
        return json.dumps({"ok": True, "lost": lost, "inc": self.jd.inc,
                           "control_version": self.jd._control_version}).encode()

    async def _on_claim(self, payload: bytes, _key: str) -> bytes:
        """A robot asks, before a task starts, whether its agent is the current copy."""
        try:
            d = json.loads(payload)
            robot = self._robot(d)
            aid, inc, epoch = str(d["agent"][0]), str(d["agent"][1]), int(d["agent"][2])
            seq = int(d["seq"])
        except (ValueError, KeyError, TypeError, IndexError, RecursionError, AttributeError):
            raise AgentRejected("malformed claim") from None
        if robot in self.lost:
            return json.dumps({"ok": False, "lost": True}).encode()
        found = self._current(aid, inc, epoch)
        if found is None:
            return json.dumps({"ok": False, "stale": True}).encode()
        js, agent = found
        if js.finished or agent.seq != seq:
            return json.dumps({"ok": False, "stale": True}).encode()
        self.seen[robot] = time.monotonic()
        self.resident[robot] = (aid, inc, epoch)
        js.robot_of[agent.seq] = robot
        self.jd.persist()
        return json.dumps({"ok": True}).encode()

    def returned(self, aid: str) -> None:
        """An agent came home: the robot it ran on holds nothing of it any more."""
        for robot in [r for r, res in self.resident.items() if res[0] == aid]:
            del self.resident[robot]

    async def _on_doubt(self, payload: bytes, _key: str) -> bytes:
        try:
            d = json.loads(payload)
            node = str(d["node"])
        except (ValueError, KeyError, TypeError, RecursionError):
            raise AgentRejected("malformed doubt report") from None
        self.jd.events.emit("agent_in_doubt_reported", agent=d.get("agent"), node=node,
                            reporter=d.get("reporter"))
        self.schedule_audit(self.spec.safety_delay_s)
        return b"ack"

    def _current(self, aid: str, inc: str, epoch: int) -> "tuple[_JobState, MobileAgent] | None":
        """The job and agent if (aid, inc, epoch) is the copy now out, else None."""
        if inc != self.jd.inc:
            return None
        js = self.jd._jobs.get(aid.split(":", 1)[0])
        if js is None or aid not in js.out:
            return None
        agent = js.agents[aid]
        return (js, agent) if agent.epoch == epoch else None

    # -- deciding: robots lost, agents lost -------------------------------------------------------
    def _on_node(self, node: str, alive: bool) -> None:
        if alive:
            return
        self._down_at[node] = time.monotonic()
        self.jd.events.emit("node_down", node=node)
        self.schedule_audit(self.spec.safety_delay_s)

    def stakes(self) -> set[str]:
        """Robots that hold something: an agent running, or a sequence booked."""
        out = set(self.resident)
        for js in self.jd._jobs.values():
            if js.finished:
                continue
            for s, robot in js.robot_of.items():
                if not js.seqs[s].finished:
                    out.add(robot)
        return out

    async def _watchdog(self) -> None:
        limit = self.spec.lease_s + self.spec.safety_delay_s
        while True:
            await asyncio.sleep(min(0.1, limit / 10))
            now = time.monotonic()
            for robot in sorted(self.stakes() - self.lost):
                last = self.seen.get(robot, self.started)
                if now - last > limit:
                    self.robot_lost(robot, f"no lease renewal for {now - last:.1f} s")
            if self._audit_due is not None and now >= self._audit_due:
                self._audit_due = None
                self._spawn(self._audit_logged())

    def robot_lost(self, robot: str, reason: str) -> None:
        """The robot has stood still for at least the safety delay: take its work back."""
        jd = self.jd
        self.lost.add(robot)
        res = self.resident.pop(robot, None)
        jd.events.emit("robot_lost", robot=robot, reason=reason,
                       agent=res[0] if res else None)
        for js in list(jd._jobs.values()):
            if js.finished:
                continue
            for s in [s for s, r in js.robot_of.items() if r == robot and not js.seqs[s].finished]:
                del js.robot_of[s]
                self._rebook(js, s, robot, res)
        jd.persist()
        jd._try_release()

    def _rebook(self, js: "_JobState", s: int, robot: str, res: tuple[str, str, int] | None) -> None:
        """Sequence ``s`` of ``js`` lost its robot: the work left books another robot from S1*.

        If a task was running there, its agent is re-run from S1* (an idempotent task) or
        the job fails; the later agents keep the states they serve, which the new robot
        reaches. If the robot was waiting between tasks, the agent of its next task books
        the new robot."""
        jd = self.jd
        mine = [js.agents[a] for a in sorted(js.out | js.pending) if js.agents[a].seq == s]
        running = next((a for a in mine if res is not None and res[0] == a.id and a.id in js.out), None)
        if running is not None:
            task = running.tasks[0].task
            if not all(jd.tasks[t.task].idempotent if t.task in jd.tasks else False for t in running.tasks):
                reason = (f"robot {robot} was lost during task {task} of this job, "
                          "which is not idempotent (declare idempotent = true to re-run it)")
                self.write_off(js, running, reason)
                jd._fail(js, reason)
                return
            self.reissue(js, running, f"robot {robot} lost during {task}", serves_free=True, rerun=True)
            return
        pos = js.seqs[s].pos
        waiting = [a for a in mine if a.serves.job == js.job.id and a.serves.seq == s]
        if not waiting:
            return
        nxt = min(waiting, key=lambda a: pos.get(str(a.serves.task), 1e9))
        if nxt.id in js.pending:
            nxt.serves = FREE  # it will book a new robot when released
        else:
            self.reissue(js, nxt, f"robot {robot} booked for this sequence was lost", serves_free=True)

    def write_off(self, js: "_JobState", agent: MobileAgent, reason: str) -> None:
        """The copy is gone with its robot and will not be re-issued: fence it and give its
        resources back (it can never come home to relinquish them)."""
        jd = self.jd
        jd.events.emit("agent_fenced", agent=agent.id, job=agent.job, epoch=agent.epoch,
                       resources=agent.resources, reason=reason, reissued=False)
        jd.fence(agent.id, agent.epoch + 1)
        jd.ledger.release(agent.id)
        js.out.discard(agent.id)
        js.returned.add(agent.id)

    def reissue(self, js: "_JobState", agent: MobileAgent, reason: str, *,
                serves_free: bool = False, rerun: bool = False) -> None:
        """Fence the copy out there (epoch + 1 from now on) and send a fresh one."""
        jd = self.jd
        old = agent.epoch
        jd.events.emit("agent_fenced", agent=agent.id, job=agent.job, epoch=old,
                       resources=agent.resources, reason=reason)
        jd.fence(agent.id, old + 1)
        agent.epoch = old + 1
        agent.mode, agent.hop_seq, agent.hops, agent.visits, agent.misses = ROAMING, 0, 0, {}, 0
        agent.outcome = None
        if serves_free:
            agent.serves = FREE
        agent.rerun = rerun
        agent.plan = jd.plan_for(js, agent)
        agent.plan_version = jd.db.version
        jd.events.emit("agent_released", agent=agent.id, job=agent.job, tasks=agent.task_ids,
                       resources=agent.resources, serves=agent.serves.label(), sets=agent.sets.label(),
                       epoch=agent.epoch, reissued=True, **({"rerun": True} if rerun else {}))
        jd.dispatch(agent)

    def schedule_audit(self, delay_s: float) -> None:
        due = time.monotonic() + delay_s
        if self._audit_due is None or due < self._audit_due:
            self._audit_due = due

    async def _custody(self) -> set[tuple[str, str, int]]:
        """Agents some live host holds, or handed to a live node in the last 2 s (a reply
        per host comes at its own moment, so an agent on the move shows up in neither)."""
        t = self.jd.transport
        held: set[tuple[str, str, int]] = set()
        now = time.monotonic()
        for _key, payload in await t.gather(t.key("node", "*", "custody"), timeout=1.0):
            try:
                d = json.loads(payload)
                held |= {(str(a), str(i), int(e)) for a, i, e, *_ in d["present"]}
                # Handed to a node that has been up ever since (a restarted node lost it).
                held |= {(str(a), str(i), int(e)) for a, i, e, dst, age in d["recent"]
                         if float(age) < 2.0 and str(dst) in self.jd.nodes
                         and now - float(age) > self._down_at.get(str(dst), -1e18) + 0.05}
            except (ValueError, KeyError, TypeError, RecursionError):
                continue
        return held

    def _unaccounted(self, held: set[tuple[str, str, int]]) -> list[tuple["_JobState", MobileAgent]]:
        running = set(self.resident.values())
        out = []
        for js in self.jd._jobs.values():
            for aid in sorted(js.out):  # a failed job's agents still hold resources till home
                agent = js.agents[aid]
                key = (aid, agent.inc, agent.epoch)
                if key in held or key in running or aid in self.jd._sending or aid in js.returned:
                    continue
                out.append((js, agent))
        return out

    async def _audit_logged(self) -> None:
        try:
            await self._audit()
        except asyncio.CancelledError:
            raise
        except Exception as exc:  # a bug here must show, and the next fault audits again
            log.exception("custody audit failed")
            self.jd.events.emit("host_error", node="jdist", reason=f"custody audit: {type(exc).__name__}: {exc}")

    async def _audit(self, rounds: int = 12) -> None:
        """Re-issue agents that no live host holds in two audits in a row (hand-overs in
        flight land in between); go on while some agent is only seen in transit."""
        before: set[tuple[str, str, int]] = set()
        for _ in range(rounds):
            missing = {(js.job.id, a.id, a.epoch): (js, a) for js, a in self._unaccounted(await self._custody())}
            if missing:
                self.jd.events.emit("custody_audit", missing=sorted(a.id for _, a in missing.values()))
            lost = [missing[k] for k in missing.keys() & before]
            for js, agent in lost:
                why = ("lost in transit or with a host that stopped "
                       f"(nodes down: {', '.join(sorted(set(self._down_at) - self.jd.nodes.names())) or 'none'})")
                if js.finished:  # its job has failed: nothing to re-run, only resources to free
                    self.write_off(js, agent, why)
                    self.jd._try_release()
                else:
                    self.reissue(js, agent, why)
            if lost:
                self.jd.persist()
            before = set(missing) - {(js.job.id, a.id, a.epoch - 1) for js, a in lost}
            if not missing:
                return
            await asyncio.sleep(0.3)


__all__ = ["Recovery"]
