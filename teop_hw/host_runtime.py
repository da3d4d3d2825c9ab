"""The robot runtime: the robot's state (S_x), the agent resident on it, the tasks it runs
and, per job sequence, the progress that decides the robot's next state.

A job's progress (:class:`Progress`) is the plan the robot follows for that sequence (the
plan J_Dist gave its agent, with the database edits learnt since), the tasks done, and the
database version the plan reflects: a newer database applies its edits once, now, to each
job in progress (edits about a point the robot has passed come too late for that job).
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
import time
from dataclasses import dataclass, field
from typing import Any, AsyncIterator, Callable, Coroutine, cast

from drivers.base import RobotDriver

from . import protocol as wire
from .agent import MobileAgent
from .errors import DriverError, Fenced, TeopError, TransportError
from .events import EventSink
from .host_inbox import StandingOrders
from .host_lease import LeaseGatedDriver, LeaseKeeper
from .host_pool import RobotPool
from .migration import Delivery, HandOver, send_message
from .model import FREE, NodeSpec, RobotState, Site
from .programs import run_program
from .sequence import StateTransitionDB, apply_edits, next_task
from .transport import Outcome, Transport

log = logging.getLogger(__name__)


@dataclass
class Progress:
    """How far one job's sequence has come on this robot."""

    now: list[str]
    """The plan this robot follows for the sequence (task ids in order)."""
    done: set[str] = field(default_factory=set)
    """The tasks of the sequence done here."""
    version: int = -1
    """The database version the plan reflects (-1: none yet, every edit applies)."""

    def next_task(self) -> str | None:
        return next_task(self.now, self.done)


class RobotRuntime:
    """The state of one node's robot and the agent resident on it (a node without a robot
    has only the state, always free)."""

    def __init__(self, transport: Transport, site: Site, node: NodeSpec, events: EventSink, *,
                 stdb: StateTransitionDB, orders: StandingOrders, lease: LeaseKeeper,
                 robot: LeaseGatedDriver | None, pool: RobotPool | None, time_scale: float,
                 beacon: Callable[[], None], spawn: Callable[[Coroutine[Any, Any, Any]], object],
                 accepting: Callable[[], bool] = lambda: False, link_up: Callable[[], bool] = lambda: True) -> None:
        self.transport = transport
        self.site = site
        self.node = node
        self.node_id = node.id
        self.events = events
        self.stdb = stdb
        self.orders = orders
        self.lease = lease
        self.robot = robot
        self.pool = pool
        self.time_scale = time_scale
        self._beacon = beacon
        self._spawn = spawn
        self.state: RobotState = FREE
        self.resident: MobileAgent | None = None
        self.progress: dict[tuple[str | None, int | None], Progress] = {}
        self._accepting = accepting
        self._link_up = link_up
        self._returns_open = 0  # returns to the distributor not yet answered
        self._returns_answered = asyncio.Event()  # set while none is open
        self._returns_answered.set()

    def working(self) -> RobotState | None:
        """The task the resident agent runs now (for the beacon)."""
        a = self.resident
        return RobotState(a.job, a.seq, a.tasks[0].task) if a is not None and a.tasks else None

    def restart(self, state: RobotState, done: set[str]) -> None:
        """Put back at the start of ``state``'s task by the operator after a loss: a host
        restarted from scratch has forgotten what the sequence ran already, so ``done`` says."""
        self.state = state
        self.progress[(state.job, state.seq)] = Progress([], set(done))
        self.lease.unfence()

    def lost(self) -> None:
        """J_Dist declared this robot lost: what it was booked for was re-issued."""
        self.progress.clear()
        if self.resident is None and not self.state.free:
            self.state = FREE

    # -- booking: an agent becomes resident -------------------------------------------------------
    async def book(self, agent: MobileAgent) -> bool:
        """The robot's state is what the agent serves, it may run, and J_Dist confirms the
        copy (a claim, unless it booked this copy for this robot): the agent is resident."""
        if self.pool is None or self.resident is not None or self.state != agent.serves:
            return False
        if agent.serves.free:
            self.pool.maybe_leave()  # a low battery is noticed before a new job, not during it
            if not self._accepting():
                return False  # a robot leaving the pool (or cut off) takes no new job
        elif not self.lease.valid() or not self._link_up():
            return False  # cut off from the site or from its robot: no task until it is back
        self.resident = agent  # reserved now: no other agent books the robot while we ask
        self.lease.unfence()
        if self._returns_open and self._booked_here(agent, returns_open_ok=True):
            # The last agent's return is on its way: its answer comes sooner than a claim's would.
            with contextlib.suppress(asyncio.TimeoutError):
                await asyncio.wait_for(self._returns_answered.wait(), self.site.migration.ack_timeout_s)
        if self.booked_here(agent):
            self._beacon()
            return True
        if not await self._claim(agent):  # the claim cleared the reservation
            return False
        self._beacon()
        return True

    async def _claim(self, agent: MobileAgent) -> bool:
        t = self.transport
        claim = wire.encode(wire.Claim(self.node_id, agent.key, agent.job, agent.seq))
        answer = await t.ask(t.key(wire.JDIST_CLAIM), claim, timeout=self.site.migration.ack_timeout_s)
        verdict = wire.ClaimVerdict(ok=False)
        if answer.ok:
            try:
                verdict = wire.decode_reply(answer.payload, wire.ClaimVerdict, what="claim verdict")
            except TransportError as exc:
                log.warning("robot %s: %s", self.node_id, exc)
        if verdict.ok:
            return True
        self.resident = None
        if verdict.stale:  # re-issued meanwhile: this copy must go
            self.orders.fence(agent.id, agent.inc, agent.epoch + 1)
        elif answer.outcome is not Outcome.ACKED:
            await asyncio.sleep(self.site.migration.backoff_max_s)  # distributor away: no spin
        return False

    def booked_here(self, agent: MobileAgent) -> bool:
        """J_Dist released this copy to this robot under the current lease, and every return of
        this robot is answered, so J_Dist knows of no other copy that may run here unclaimed:
        it starts without a claim."""
        return self._booked_here(agent)

    def _booked_here(self, agent: MobileAgent, *, returns_open_ok: bool = False) -> bool:
        return (not agent.serves.free and not self.transport.guarded
                and (returns_open_ok or self._returns_open == 0)
                and self.lease.booked(agent.booked_for, agent.inc))

    @contextlib.asynccontextmanager
    async def returning(self) -> AsyncIterator[None]:
        """While an agent of this robot is on its way back to J_Dist (a booking waits for it)."""
        self._returns_open += 1
        self._returns_answered.clear()
        try:
            yield
        finally:
            self._returns_open -= 1
            if not self._returns_open:
                self._returns_answered.set()

    # -- running the tasks -------------------------------------------------------------------------
    def _robot_clock(self) -> dict[str, float]:
        clock = getattr(self.robot.inner if self.robot else None, "clock_s", None)
        return {"robot_time_s": round(clock(), 4)} if clock else {}

    async def commence(self, agent: MobileAgent) -> dict[str, Any]:
        """Run the resident agent's task(s) back to back; the outcome."""
        assert self.robot is not None and self.resident is agent
        params = self.node.robot.options if self.node.robot else {}

        async def release(resources: list[str]) -> None:
            await self._release(agent, resources)

        for i, task in enumerate(agent.tasks):
            fields = dict(robot=self.node_id, job=agent.job, task=task.task, agent=agent.id,
                          resources=list(task.resources), seq=agent.seq, epoch=agent.epoch)
            if agent.rerun:
                fields["rerun"] = True
            self.events.emit("task_start", **fields, **self._robot_clock())
            try:
                if i == 0 and agent.serves.free and self.pool is not None:
                    self.pool.job_started(float(await self.robot.battery_mv()))
                result = await run_program(task.program, cast(RobotDriver, self.robot), duration_s=task.duration_s,
                                           time_scale=self.time_scale, params=params, release=release)
                await self.lease.hold()  # a task is done only if the lease held to its end
            except Fenced as exc:
                # Stopped since its lease ran out; the task ends where the robot stopped.
                held = self.lease.held_since or time.time()
                self.events.emit("task_end", **fields, ok=False, reason=f"fenced: {exc}", fenced=True, ts=held)
                return {"ok": False, "fenced": True, "robot": self.node_id, "task": task.task,
                        "reason": f"fenced: {exc}"}
            except TeopError as exc:
                self.events.emit("task_end", **fields, ok=False, reason=str(exc), **self._robot_clock())
                return {"ok": False, "robot": self.node_id, "task": task.task, "reason": str(exc)}
            except Exception as exc:  # a driver bug: the task failed, the host goes on
                log.exception("task %s on %s", task.task, self.node_id)
                reason = f"robot {self.node_id}: {type(exc).__name__}: {exc}"
                self.events.emit("task_end", **fields, ok=False, reason=reason)
                return {"ok": False, "robot": self.node_id, "task": task.task, "reason": reason}
            self.events.emit("task_end", **fields, ok=True, seconds=result["seconds"], **self._robot_clock())
            if i + 1 < len(agent.tasks):
                self.state = RobotState(agent.job, agent.seq, agent.tasks[i + 1].task)
        return {"ok": True, "robot": self.node_id}

    async def _release(self, agent: MobileAgent, resources: list[str]) -> None:
        """Relinquish hand-off resources mid-task; the robot waits until J_Dist has them."""
        payload = wire.encode(wire.Release(agent.id, agent.epoch, self.node_id, resources, agent.inc))
        res = await self.to_distributor(wire.JDIST_RELEASE, payload, f"release of {resources}")
        if res.delivery is Delivery.REFUSED:
            raise DriverError(self.node_id, f"release of {resources} refused: {res.reason}")

    async def to_distributor(self, key: str, payload: bytes, what: str) -> HandOver:
        t = self.transport
        return await send_message(t, t.key(key), payload, timeout=self.site.migration.ack_timeout_s,
                                  what=f"{what} on {self.node_id}")

    def update_state(self, agent: MobileAgent, outcome: dict[str, Any]) -> None:
        """S_{x+1}: the successor this node's state transition database names."""
        key = (agent.job, agent.seq)
        if outcome.get("ok") and not self.orders.cancelled(agent.job):
            prog = self.progress.get(key)
            done = (prog.done if prog else set()) | {t.task for t in agent.tasks}
            plan = agent.plan or [t.task for t in agent.tasks]
            if prog is None or agent.plan_version > prog.version:
                # The plan J_Dist gave this agent, plus what this node learnt since.
                now = apply_edits(plan, self.stdb.since(agent.plan_version), done - {agent.tasks[-1].task})
            else:
                now = prog.now
            prog = Progress(now, done, max(self.stdb.version, agent.plan_version))
            self.progress[key] = prog
            nxt = prog.next_task() if agent.plan else (None if agent.sets.free else agent.sets.task)
            outcome["next"], outcome["stdb_version"] = nxt, self.stdb.version
            outcome["now"] = list(now)
            self.state = RobotState(agent.job, agent.seq, nxt) if nxt else FREE
        else:
            if (not outcome.get("ok") and not outcome.get("fenced") and self.site.on_task_failure == "hold"
                    and self.pool is not None):
                # Out of service now, before any agent books it: J_Dist holds its zone until cleared.
                self.pool.draining = f"task {outcome.get('task')} failed: {outcome.get('reason')}"
            self.state = FREE
        if self.state.free:
            self.progress.pop(key, None)
            if self.pool is not None:
                self.pool.job_ended()
        self.resident = None
        self.lease.unfence()
        self._beacon()
        if self.pool is not None:
            self.pool.maybe_leave()

    def adopt(self, old_version: int) -> None:
        """A newer database: each job in progress applies the new edits once, now."""
        for prog in self.progress.values():
            # Per job: only edits newer than the plan it holds (moves are not idempotent).
            edits = [e for v, e in self.stdb.edits if v > prog.version]
            prog.now = apply_edits(prog.now, edits, prog.done)
            prog.version = self.stdb.version
        self._fix_waiting()

    def _fix_waiting(self) -> None:
        """A robot waiting for a task that was deleted moves on to the next one."""
        job, seq = self.state.job, self.state.seq
        if self.resident is not None or job is None or seq is None:
            return
        key = (job, seq)
        prog = self.progress.get(key)
        if prog is None:
            return
        nxt = prog.next_task()
        if nxt == self.state.task:
            return
        self.state = RobotState(job, seq, nxt) if nxt else FREE
        if self.state.free:
            # Nothing left for this job here: say so, or J_Dist would wait for this robot.
            self.progress.pop(key, None)
            self._spawn(self._report_free(job, seq, prog))
        self._beacon()
        if self.pool is not None:
            self.pool.maybe_leave()

    async def _report_free(self, job: str, seq: int, prog: Progress) -> None:
        payload = wire.encode(wire.Freed(job, seq, self.node_id, list(prog.now), self.stdb.version))
        res = await self.to_distributor(wire.JDIST_FREED, payload, f"report that {self.node_id} is free")
        if not res.ok:
            self.events.emit("host_error", node=self.node_id,
                             reason=f"the distributor refused the report that {job}.{seq} needs no more of "
                                    f"{self.node_id}: {res.reason}")


__all__ = ["Progress", "RobotRuntime"]
