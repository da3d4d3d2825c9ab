"""The host: one per node, the agent platform of that node.

It receives agents (acknowledging a hand-over only once it owns the agent), runs
Algorithm 2 for each (:func:`teop_hw.agent.run_agent`), forwards them, keeps the node's
robot state and, on a robot node, drives the paired robot through the driver interface.
Relay and resource nodes only pass agents on.
"""

from __future__ import annotations

import asyncio
import json
import logging
import time
from typing import Any, Sequence

from drivers.base import RobotDriver

from .agent import ROAMING, MigrationPolicy, MobileAgent, run_agent
from .errors import AgentRejected, DriverError, MigrationError, TeopError
from .events import EventSink
from .model import DISTRIBUTOR, FREE, NodeKind, NodeSpec, RobotState, Site
from .programs import run_program
from .sequence import SequenceAgent, StateTransitionDB, apply_edits, next_task
from .transport import Transport

FLOOR_MV = 5500.0  # below this a robot cannot drive (the sim's motors stop there too)

log = logging.getLogger(__name__)


class StateBoard:
    """The robot states this host has heard on the beacons, and waiters on them."""

    def __init__(self) -> None:
        self._states: dict[str, tuple[RobotState, bool]] = {}
        self._waiters: list[tuple[RobotState, asyncio.Future]] = []

    def update(self, robot: str, state: RobotState, busy: bool) -> None:
        self._states[robot] = (state, busy)
        if not busy:
            for serves, fut in list(self._waiters):
                if serves == state and not fut.done():
                    fut.set_result(True)

    def matches(self, serves: RobotState) -> set[str]:
        return {r for r, (s, busy) in self._states.items() if s == serves and not busy}

    def booked_for(self, job: str | None, seq: int | None) -> set[str]:
        """Robots now working on (or waiting in) that job's sequence."""
        if job is None:
            return set()
        return {r for r, (s, _) in self._states.items() if s.job == job and s.seq == seq}

    async def wait_for(self, serves: RobotState, timeout: float) -> bool:
        """True as soon as some robot is free in ``serves``; False after ``timeout``."""
        if self.matches(serves):
            return True
        fut = asyncio.get_running_loop().create_future()
        item = (serves, fut)
        self._waiters.append(item)
        try:
            return await asyncio.wait_for(fut, timeout)
        except asyncio.TimeoutError:
            return False
        finally:
            self._waiters.remove(item)


class Host:
    """The agent platform of one node (implements :class:`teop_hw.agent.AgentPlatform`)."""

    def __init__(self, site: Site, node: NodeSpec, transport: Transport, *,
                 driver: RobotDriver | None = None, time_scale: float = 1.0) -> None:
        if (node.kind is NodeKind.ROBOT) != (driver is not None):
            raise ValueError("a robot node needs a driver; other nodes have none")
        self.site = site
        self.node = node
        self.node_id = node.id
        self.transport = transport
        self.driver = driver
        self.time_scale = time_scale
        self.events = EventSink(transport, node.id)
        self.board = StateBoard()
        self.policy = MigrationPolicy(site.migration)
        self.state: RobotState = FREE
        self.resident: MobileAgent | None = None
        self._present: dict[tuple[str, int], MobileAgent] = {}
        self._last_hop: dict[tuple[str, int], int] = {}
        self._cancelled: set[str] = set()
        self._recalled: set[str] = set()
        self._tasks: set[asyncio.Task] = set()
        self.stopped = asyncio.Event()
        self.stdb = StateTransitionDB()
        self._progress: dict[tuple[str, int], dict[str, Any]] = {}
        self.in_pool = False
        self.draining: str | None = None  # why the robot leaves the pool after this job
        self._job_start_mv: float | None = None
        self._last_mv: float | None = None
        self.max_job_drain_mv = 0.0
        self.battery_threshold_mv = float(node.battery_threshold_mv or 0.0)
        self.rejoin_mv = float(node.rejoin_mv or 0.0)

    @property
    def is_robot(self) -> bool:
        return self.driver is not None

    # -- life cycle ---------------------------------------------------------------------------------
    async def start(self) -> None:
        t = self.transport
        if self.driver is not None:
            try:
                await self.driver.connect()
            except DriverError:
                raise
            except Exception as exc:  # a driver bug or library error must not escape raw
                raise DriverError(self.node_id, f"connect failed: {exc}") from exc
            t.serve(t.key("state", self.node_id), self._on_state_query)
        t.subscribe(t.key("state", "*"), self._on_beacon)
        t.subscribe(t.key("control", "cancel"), self._on_cancel)
        t.subscribe(t.key("control", "recall"), self._on_recall)
        t.serve(t.key("node", self.node_id, "inbox"), self._on_inbox)
        for _key, payload in await t.gather(t.key("state", "*"), timeout=0.5):
            self._on_beacon("", payload)
        t.declare_token(t.key("alive", "node", self.node_id))
        if self.driver is not None:
            t.subscribe(t.key("control", "fleet"), self._on_fleet)
            await self._fetch_db()  # a host joining a running site starts from the current one
            self._beacon()
            self._join("started")
            self._spawn(self._watch_battery())

    async def stop(self) -> None:
        for task in list(self._tasks):
            task.cancel()
        if self.driver is not None:
            try:
                await self.driver.close()
            except Exception as exc:
                log.warning("closing robot %s: %s", self.node_id, exc)
        self.stopped.set()

    def _spawn(self, coro) -> None:
        task = asyncio.ensure_future(coro)
        self._tasks.add(task)
        task.add_done_callback(self._task_done)

    def _task_done(self, task: asyncio.Task) -> None:
        self._tasks.discard(task)
        if not task.cancelled() and task.exception() is not None:
            exc = task.exception()
            log.error("host %s: %s", self.node_id, exc, exc_info=exc)
            self.events.emit("host_error", node=self.node_id, reason=f"{type(exc).__name__}: {exc}")

    # -- beacons and control -------------------------------------------------------------------------
    def _beacon(self) -> None:
        payload = {"robot": self.node_id, "state": self.state.to_json(),
                   "busy": self.resident is not None}
        self.board.update(self.node_id, self.state, self.resident is not None)
        self.transport.publish(self.transport.key("state", self.node_id),
                               json.dumps(payload).encode())

    async def _on_state_query(self, _payload: bytes, _key: str) -> bytes:
        return json.dumps({"robot": self.node_id, "state": self.state.to_json(),
                           "busy": self.resident is not None}).encode()

    def _on_beacon(self, _key: str, payload: bytes) -> None:
        try:
            d = json.loads(payload)
            robot = str(d["robot"])
            if robot == self.node_id:
                return  # our own state is set locally, never from an echo
            self.board.update(robot, RobotState.from_json(d["state"]), bool(d["busy"]))
        except (ValueError, KeyError, TypeError):
            log.debug("ignoring malformed beacon %r", payload[:80])

    def _on_cancel(self, _key: str, payload: bytes) -> None:
        try:
            job = str(json.loads(payload)["job"])
        except (ValueError, KeyError, TypeError):
            return
        self._cancelled.add(job)
        if self.is_robot and self.state.job == job and self.resident is None:
            self.state = FREE  # booked for a job that will never come: free the robot
            self._beacon()

    def job_cancelled(self, job: str) -> bool:
        return job in self._cancelled

    def _on_recall(self, _key: str, payload: bytes) -> None:
        try:
            self._recalled |= {str(a) for a in json.loads(payload)["agents"]}
        except (ValueError, KeyError, TypeError):
            pass

    def recalled(self, agent_id: str) -> bool:
        return agent_id in self._recalled

    # -- the robot pool: joining, draining, battery --------------------------------------------------
    async def _fetch_db(self) -> None:
        t = self.transport
        try:
            db = StateTransitionDB.from_json(json.loads(await t.request(
                t.key("jdist", "stdb"), b"", timeout=1.0)))
        except (MigrationError, ValueError, KeyError, TypeError):
            return
        old = self.stdb.version
        if self.stdb.update(db.version, db.edits):
            self.events.emit("sequence_updated", robot=self.node_id, version=db.version,
                             agent="fetched", since_release_ms=None)
            self._adopt(old)

    def _join(self, reason: str) -> None:
        if self.in_pool:
            return
        if reason != "started":  # robots out of the pool missed mu_seq: catch up
            self._spawn(self._fetch_db())
        self.in_pool = True
        self._pool_token = self.transport.key("alive", "robot", self.node_id)
        self.transport.declare_token(self._pool_token)
        self.events.emit("robot_joined", robot=self.node_id, reason=reason)

    def _leave(self, reason: str) -> None:
        if not self.in_pool:
            return
        self.in_pool = False
        self.transport.undeclare_token(self._pool_token)
        self.events.emit("robot_left", robot=self.node_id, reason=reason)
        self._beacon()

    def threshold_mv(self) -> float:
        """Below this a robot does not start a job: enough for the rest of a job plus the
        way back to the bay (paper 7.2.4), learnt from the largest drain of a job so far."""
        learnt = FLOOR_MV + 1.25 * self.max_job_drain_mv if self.max_job_drain_mv else 0.0
        return max(self.battery_threshold_mv, learnt)

    def _on_fleet(self, _key: str, payload: bytes) -> None:
        try:
            d = json.loads(payload)
            robot, action = str(d["robot"]), str(d["action"])
        except (ValueError, KeyError, TypeError):
            return
        if robot != self.node_id:
            return
        if action == "drain":
            self.draining = "operator"
            self._maybe_leave()
        elif action == "resume":
            self.draining = None
            self._join("operator")

    def _battery_low(self) -> bool:
        mv = self.driver.battery_reading_mv() if self.driver else None
        if mv is None:
            mv = self._last_mv
        return mv is not None and bool(self.threshold_mv()) and mv < self.threshold_mv()

    def _maybe_leave(self) -> None:
        """Leave the pool once the robot is free (its job finished, back in the bay)."""
        if not (self.in_pool and self.state.free and self.resident is None):
            return
        if self.draining is None and self._battery_low():
            self.draining = "battery"
        if self.draining:
            self._leave(self.draining)

    async def _watch_battery(self) -> None:
        assert self.driver is not None
        while True:
            await asyncio.sleep(0.25)
            try:
                mv = self._last_mv = float(await self.driver.battery_mv())
            except TeopError:
                continue
            if self.in_pool:
                self._maybe_leave()
            elif self.draining == "battery":
                if mv >= max(self.rejoin_mv, self.threshold_mv() + 200.0):
                    self.draining = None
                    self._join("charged")

    # -- receiving agents ----------------------------------------------------------------------------
    async def _on_inbox(self, payload: bytes, _key: str) -> bytes:
        try:
            raw = json.loads(payload)
        except ValueError:
            raw = None
        if isinstance(raw, dict) and raw.get("type") == "sequence":
            return self._take_sequence_agent(raw)
        try:
            agent = MobileAgent.from_bytes(payload, site=self.site.prefix)
            if agent.mode != ROAMING:
                raise AgentRejected(f"agent {agent.id!r} is returning; it goes to the distributor")
        except AgentRejected as exc:
            self.events.emit("agent_rejected", node=self.node_id, reason=str(exc))
            raise
        key = agent.key
        if agent.hop_seq <= self._last_hop.get(key, -1):
            return b"ack"  # the sender retried a hand-over we already took
        self._last_hop[key] = agent.hop_seq
        self._present[key] = agent
        self._spawn(self._host_agent(agent))
        return b"ack"

    def _take_sequence_agent(self, raw: dict[str, Any]) -> bytes:
        try:
            sa = SequenceAgent.from_json(raw, site=self.site.prefix)
        except AgentRejected as exc:
            self.events.emit("agent_rejected", node=self.node_id, reason=str(exc))
            raise
        if sa.hop_seq <= self._last_hop.get(sa.key, -1):
            return b"ack"
        self._last_hop[sa.key] = sa.hop_seq
        self._spawn(self._run_sequence_agent(sa))
        return b"ack"

    async def _run_sequence_agent(self, sa: SequenceAgent) -> None:
        """mu_seq on this node: rewrite the database, then head for the nearest robot left."""
        sa.visits[self.node_id] = sa.hops
        old = self.stdb.version
        if self.is_robot and old > sa.db.version:
            sa.updated = list(sa.targets)  # a newer version is out: this copy is redundant
        if self.is_robot and self.stdb.update(sa.db.version, sa.db.edits):
            self.events.emit("sequence_updated", robot=self.node_id, version=self.stdb.version,
                             agent=sa.id, since_release_ms=round((time.time() - sa.released_ts) * 1e3, 3))
            self._adopt(old)
        if self.node_id in sa.targets and self.node_id not in sa.updated:
            sa.updated.append(self.node_id)
        hops = self.site.hops
        tried: set[str] = set()
        while True:
            left = [t for t in sa.targets if t not in sa.updated]
            if not left:
                break
            options = [n for n in self.neighbours() if n not in tried]
            if not options:
                sa.missed += [t for t in left if t not in sa.missed]
                break  # nowhere to go: report what was reached
            dst = min(options, key=lambda n: (min(hops.get(n, {}).get(t, 10**6) for t in left),
                                             sa.visits.get(n, -1)))
            sa.hop_seq += 1
            sa.hops += 1
            try:
                await self.transport.request(self.transport.key("node", dst, "inbox"), sa.to_bytes(),
                                             timeout=self.site.migration.ack_timeout_s)
            except MigrationError:
                sa.hops -= 1
                tried.add(dst)
                if dst in left:
                    sa.missed.append(dst)  # J_Dist sends it again; a host coming up fetches the db
                    sa.updated.append(dst)
                continue
            self.events.emit("agent_hop", agent=sa.id, src=self.node_id, dst=dst)
            return
        while True:  # every robot reached: end by reporting to J_Dist
            sa.hop_seq += 1
            try:
                await self.transport.request(self.transport.key("jdist", "inbox"), sa.to_bytes(),
                                             timeout=self.site.migration.ack_timeout_s)
                self.events.emit("agent_hop", agent=sa.id, src=self.node_id, dst=DISTRIBUTOR)
                return
            except MigrationError:
                await asyncio.sleep(0.2)

    async def _host_agent(self, agent: MobileAgent) -> None:
        try:
            await run_agent(agent, self, self.policy)
        finally:
            self._present.pop(agent.key, None)

    # -- the platform offered to agents (Algorithm 2) ---------------------------------------------------
    def neighbours(self) -> Sequence[str]:
        return self.node.neighbours

    def distance_to(self, nodes: set[str]):
        table = self.site.hops
        return lambda n: min((table.get(n, {}).get(t, 10**6) for t in nodes), default=10**6)

    def try_book(self, agent: MobileAgent) -> bool:
        if not self.is_robot or self.resident is not None or self.state != agent.serves:
            return False
        if agent.serves.free:
            self._maybe_leave()  # a low battery is noticed before a new job, not during it
            if not self.in_pool or self.draining:
                return False  # a robot leaving the pool takes no new job
        self.resident = agent
        self._beacon()
        return True

    async def commence_execution(self, agent: MobileAgent) -> dict[str, Any]:
        assert self.driver is not None and self.resident is agent
        if agent.serves.free:
            self._job_start_mv = float(await self.driver.battery_mv())
        params = self.node.robot.options if self.node.robot else {}

        async def release(resources: list[str]) -> None:
            await self._release(agent, resources)

        for i, task in enumerate(agent.tasks):
            fields = dict(robot=self.node_id, job=agent.job, task=task.task, agent=agent.id,
                          resources=list(task.resources), seq=agent.seq)
            self.events.emit("task_start", **fields, **self._robot_clock())
            try:
                result = await run_program(task.program, self.driver, duration_s=task.duration_s,
                                           time_scale=self.time_scale, params=params, release=release)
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

    def _robot_clock(self) -> dict[str, float]:
        clock = getattr(self.driver, "clock_s", None)
        return {"robot_time_s": round(clock(), 4)} if clock else {}

    async def _release(self, agent: MobileAgent, resources: list[str]) -> None:
        """Relinquish hand-off resources mid-task; the robot waits until J_Dist has them."""
        payload = json.dumps({"agent": agent.id, "epoch": agent.epoch, "robot": self.node_id,
                              "resources": resources}).encode()
        delay = 0.05
        while True:
            try:
                await self.transport.request(self.transport.key("jdist", "release"), payload,
                                             timeout=self.site.migration.ack_timeout_s)
                return
            except MigrationError as exc:
                if "refused" in exc.reason:
                    raise DriverError(self.node_id, f"release of {resources} refused: {exc.reason}") from None
                await asyncio.sleep(delay)
                delay = min(2.0, delay * 2)

    def update_state(self, agent: MobileAgent, outcome: dict[str, Any]) -> None:
        """S_{x+1}: the successor this node's state transition database names."""
        key = (agent.job, agent.seq)
        if outcome.get("ok") and agent.job not in self._cancelled:
            prog = self._progress.get(key)
            done = (prog["done"] if prog else set()) | {t.task for t in agent.tasks}
            plan = agent.plan or [t.task for t in agent.tasks]
            if prog is None or agent.plan_version > prog["version"]:
                # The plan J_Dist gave this agent, plus what this node learnt since.
                now = apply_edits(plan, self.stdb.since(agent.plan_version), done - {agent.tasks[-1].task})
            else:
                now = prog["now"]
            prog = {"now": now, "done": done, "version": max(self.stdb.version, agent.plan_version)}
            self._progress[key] = prog
            nxt = next_task(now, done) if agent.plan else (None if agent.sets.free else agent.sets.task)
            outcome["next"], outcome["stdb_version"] = nxt, self.stdb.version
            outcome["now"] = list(now)
            self.state = RobotState(agent.job, agent.seq, nxt) if nxt else FREE
        else:
            self.state = FREE
        if self.state.free:
            self._progress.pop(key, None)
            if self._job_start_mv is not None:
                mv = self.driver.battery_reading_mv()
                if mv is not None:
                    self.max_job_drain_mv = max(self.max_job_drain_mv, self._job_start_mv - mv)
                self._job_start_mv = None
        self.resident = None
        self._beacon()
        self._maybe_leave()

    def _adopt(self, old_version: int) -> None:
        """A newer database: each job in progress applies the new edits once, now. Edits
        about a point the robot has passed come too late for that job."""
        for prog in self._progress.values():
            # Per job: only edits newer than the plan it holds (moves are not idempotent).
            edits = [e for v, e in self.stdb.edits if v > prog["version"]]
            prog["now"] = apply_edits(prog["now"], edits, prog["done"])
            prog["version"] = self.stdb.version
        self._fix_waiting()

    def _fix_waiting(self) -> None:
        """A robot waiting for a task that was deleted moves on to the next one."""
        if self.resident is not None or self.state.free:
            return
        key = (self.state.job, self.state.seq)
        prog = self._progress.get(key)
        if prog is None:
            return
        nxt = next_task(prog["now"], prog["done"])
        if nxt == self.state.task:
            return
        job, seq = self.state.job, self.state.seq
        self.state = RobotState(job, seq, nxt) if nxt else FREE
        if self.state.free:
            # Nothing left for this job here: say so, or J_Dist would wait for this robot.
            self._progress.pop(key, None)
            self._spawn(self._report_free(job, seq, prog))
        self._beacon()
        self._maybe_leave()

    async def _report_free(self, job: str, seq: int, prog: dict[str, Any]) -> None:
        payload = json.dumps({"job": job, "seq": seq, "robot": self.node_id, "now": list(prog["now"]),
                              "stdb_version": self.stdb.version}).encode()
        for _ in range(20):
            try:
                await self.transport.request(self.transport.key("jdist", "freed"), payload,
                                             timeout=self.site.migration.ack_timeout_s)
                return
            except MigrationError:
                await asyncio.sleep(0.2)

    async def migrate(self, agent: MobileAgent, dst: str) -> bool:
        agent.hop_seq += 1
        agent.hops += 1
        payload = agent.to_bytes()
        for attempt in range(2):
            try:
                await self.transport.request(self.transport.key("node", dst, "inbox"), payload,
                                             timeout=self.site.migration.ack_timeout_s)
                break
            except MigrationError as exc:
                # No answer in time: the receiver may have taken it. The same copy (same hop
                # number) goes to the same receiver once more, which acks a duplicate without
                # running it; only then another neighbour is tried.
                if exc.reason == "no answer" and attempt == 0:
                    continue
                agent.hops -= 1
                log.debug("hop %s -> %s failed: %s", self.node_id, dst, exc.reason)
                return False
        self.events.emit("agent_hop", agent=agent.id, src=self.node_id, dst=dst)
        return True

    async def return_home(self, agent: MobileAgent) -> None:
        delay = 0.05
        while True:
            agent.hop_seq += 1
            agent.hops += 1
            try:
                await self.transport.request(self.transport.key("jdist", "inbox"), agent.to_bytes(),
                                             timeout=self.site.migration.ack_timeout_s)
            except MigrationError as exc:
                agent.hops -= 1
                if "refused" in exc.reason:
                    # The distributor will never take it (e.g. stale epoch): drop it loudly.
                    self.events.emit("agent_rejected", node=DISTRIBUTOR, reason=exc.reason)
                    return
                log.warning("agent %s waits on %s: distributor unreachable (%s)",
                            agent.id, self.node_id, exc.reason)
                await asyncio.sleep(delay)
                delay = min(2.0, delay * 2)
                continue
            self.events.emit("agent_hop", agent=agent.id, src=self.node_id, dst=DISTRIBUTOR)
            return
