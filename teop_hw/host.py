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
from typing import Any, Mapping, Sequence

from drivers.base import RobotDriver

from .agent import ROAMING, MigrationPolicy, MobileAgent, run_agent
from .errors import AgentRejected, DriverError, MigrationError, TeopError
from .events import EventSink
from .model import DISTRIBUTOR, FREE, NodeKind, NodeSpec, RobotState, Site
from .programs import run_program
from .transport import Transport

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

    def forget(self, robot: str) -> None:
        self._states.pop(robot, None)

    def matches(self, serves: RobotState) -> set[str]:
        return {r for r, (s, busy) in self._states.items() if s == serves and not busy}

    def get(self, robot: str) -> tuple[RobotState, bool] | None:
        return self._states.get(robot)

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
        self._tasks: set[asyncio.Task] = set()
        self.stopped = asyncio.Event()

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
        t.serve(t.key("node", self.node_id, "inbox"), self._on_inbox)
        for _key, payload in await t.gather(t.key("state", "*"), timeout=0.5):
            self._on_beacon("", payload)
        t.declare_token(t.key("alive", "node", self.node_id))
        if self.driver is not None:
            self._beacon()
            t.declare_token(t.key("alive", "robot", self.node_id))
            self.events.emit("robot_joined", robot=self.node_id, reason="started")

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
        task.add_done_callback(self._tasks.discard)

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

    # -- receiving agents ----------------------------------------------------------------------------
    async def _on_inbox(self, payload: bytes, _key: str) -> bytes:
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

    async def _host_agent(self, agent: MobileAgent) -> None:
        try:
            await run_agent(agent, self, self.policy)
        finally:
            self._present.pop(agent.key, None)

    # -- the platform offered to agents (Algorithm 2) ---------------------------------------------------
    def neighbours(self) -> Sequence[str]:
        return self.node.neighbours

    def try_book(self, agent: MobileAgent) -> bool:
        if not self.is_robot or self.resident is not None or self.state != agent.serves:
            return False
        self.resident = agent
        self._beacon()
        return True

    async def commence_execution(self, agent: MobileAgent) -> dict[str, Any]:
        assert self.driver is not None and self.resident is agent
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

    def update_state(self, agent: MobileAgent, outcome: Mapping[str, Any]) -> None:
        self.state = agent.sets if outcome.get("ok") and agent.job not in self._cancelled else FREE
        self.resident = None
        self._beacon()

    async def migrate(self, agent: MobileAgent, dst: str) -> bool:
        agent.hop_seq += 1
        agent.hops += 1
        try:
            await self.transport.request(self.transport.key("node", dst, "inbox"), agent.to_bytes(),
                                         timeout=self.site.migration.ack_timeout_s)
        except MigrationError as exc:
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
