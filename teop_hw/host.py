"""The host: one per node, the agent platform of that node.

It receives agents (acknowledging a hand-over only once it owns the agent), runs
Algorithm 2 for each (:func:`teop_hw.agent.run_agent`), forwards them, keeps the node's
robot state and, on a robot node, drives the paired robot through the driver interface.
Relay and resource nodes only pass agents on.

:class:`Host` is the composition of its parts, each testable alone: the standing orders
and the inbox (:mod:`teop_hw.host_inbox`), the lease keeper and the lease-gated driver
(:mod:`teop_hw.host_lease`), the pool and battery (:mod:`teop_hw.host_pool`), the mu_seq
courier (:mod:`teop_hw.host_courier`) and the robot runtime (:mod:`teop_hw.host_runtime`);
what it keeps itself is the life cycle, the beacons, the operator's orders and the platform
Algorithm 2 runs on.
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
import secrets
import time
from typing import Any, Callable, Coroutine, Sequence

from drivers.base import RobotDriver
from drivers.link import LinkedDriver

from . import protocol as wire
from . import walk
from .agent import VISIT_MEMORY, MigrationPolicy, MobileAgent, run_agent
from .errors import AgentRejected, DriverError, RunError, TransportError
from .events import EventSink
from .host_board import BeaconBoard, ProcessSink, StateBoard
from .host_control import RobotControl
from .host_courier import SequenceCourier
from .host_inbox import Inbox, StandingOrders
from .host_lease import LeaseGatedDriver, LeaseKeeper
from .host_link import RobotLink
from .host_pool import FLOOR_MV, RobotPool
from .host_runtime import RobotRuntime
from .migration import ANSWERED, Delivery, Liveness, only, send_agent
from .model import DISTRIBUTOR, FREE, NodeKind, NodeSpec, RobotState, Site
from .sequence import StateTransitionDB
from .transport import LEASE_MS, Transport

log = logging.getLogger(__name__)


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
        # Unsigned: one sink for the process's hosts (a batch per process, not per host); a
        # signed record must come from its own node's key, so signed sites keep one each.
        self._shared_sink = None if transport.guarded else ProcessSink.of(transport)
        self.events = self._shared_sink.join(node.id) if self._shared_sink else EventSink(transport, node.id)
        self.board: StateBoard = BeaconBoard.of(transport)
        # a site's [migration] visit_memory once the schema has it; else the documented default
        self.policy = MigrationPolicy(site.migration, memory=int(getattr(site.migration, "visit_memory",
                                                                         VISIT_MEMORY)))
        self.peers = Liveness()
        self._tasks: set[asyncio.Task] = set()
        self._lease_task: asyncio.Task | None = None
        self.stopped = asyncio.Event()
        self.closing = False
        self.orders = StandingOrders(on_fence=self._on_fence)
        self.lease = LeaseKeeper(transport, node.id, site.migration, self.events,
                                 stop_robot=self._stop_robot, resident=self._resident_id)
        self.robot = LeaseGatedDriver(driver, self.lease) if driver is not None else None
        self.pool = (RobotPool(transport, node, self.events, driver, idle=self._idle, changed=self._beacon)
                     if driver is not None else None)
        self.courier = SequenceCourier(transport, site, node.id, node.neighbours, self.events,
                                       robot=driver is not None, adopt=self._adopt, alive_of=self._node_alive)
        self.runtime = RobotRuntime(transport, site, node, self.events, stdb=self.courier.stdb,
                                    orders=self.orders, lease=self.lease, robot=self.robot, pool=self.pool,
                                    time_scale=time_scale, beacon=self._beacon, spawn=self._spawn,
                                    accepting=lambda: self.accepting, link_up=self._link_up)
        self.inbox = Inbox(node.id, site.prefix, site.migration, self.orders, self.events,
                           admit=self._admits, host=lambda a: self._spawn(self._host_agent(a)),
                           carry=lambda sa: self._spawn(self.courier.carry(sa)))
        self._beaconed_accepting: bool | None = None  # what the last beacon said
        self.control = (RobotControl(node.id, self.pool, self.runtime, self.inbox, self.orders,
                                     join=self._join, beacon=self._beacon) if self.pool is not None else None)
        self.link = (RobotLink(driver, node.id, self.events, resident=lambda: self.resident,
                               changed=self._beacon_if_changed) if driver is not None else None)

    # -- the parts' state, as the rest of the system reads it ----------------------------------------
    @property
    def state(self) -> RobotState:
        return self.runtime.state

    @state.setter
    def state(self, value: RobotState) -> None:
        self.runtime.state = value

    @property
    def resident(self) -> MobileAgent | None:
        return self.runtime.resident

    @resident.setter
    def resident(self, agent: MobileAgent | None) -> None:
        self.runtime.resident = agent

    @property
    def present(self) -> dict[tuple[str, str, int], MobileAgent]:
        """The agents this node holds now, by (id, incarnation, epoch)."""
        return self.inbox.present

    @property
    def stdb(self) -> StateTransitionDB:
        return self.courier.stdb

    @property
    def in_pool(self) -> bool:
        return self.pool is not None and self.pool.in_pool

    @property
    def draining(self) -> str | None:
        return self.pool.draining if self.pool is not None else None

    @property
    def lease_until(self) -> float:
        """Monotonic time until which the robot may move."""
        return self.lease.until

    @property
    def battery_threshold_mv(self) -> float:
        return self.pool.battery_threshold_mv if self.pool is not None else 0.0

    def threshold_mv(self) -> float:
        return self.pool.threshold_mv() if self.pool is not None else 0.0

    @property
    def is_robot(self) -> bool:
        return self.driver is not None

    @property
    def accepting(self) -> bool:
        """Takes a new job: in the pool, not draining or closing, its lease valid, its link up."""
        return (self.in_pool and not self.draining and not self.closing
                and self.lease.valid() and self._link_up())

    def _link_up(self) -> bool:
        """The robot answers (a lost or closed link takes no task until it is back)."""
        return self.link is None or self.link.up()

    def _idle(self) -> bool:
        return self.state.free and self.resident is None

    def _resident_id(self) -> str | None:
        return self.resident.id if self.resident is not None else None

    async def _stop_robot(self) -> None:
        if self.driver is not None:
            await self.driver.stop()

    def _on_fence(self, aid: str, inc: str, epoch: int) -> None:
        res = self.resident
        if res is not None and res.id == aid and res.inc == inc and res.epoch < epoch:
            self.lease.fence(f"agent {aid} was re-issued with epoch {epoch}")

    def _adopt(self, old_version: int) -> None:
        self.runtime.adopt(old_version)

    def _admits(self, agent: MobileAgent) -> str:
        if self.closing and not (self.is_robot and not agent.serves.free and agent.serves == self.state):
            # Only the job this robot is booked for still comes in; nothing is taken.
            return f"node {self.node_id} is shutting down"
        return ""

    # -- life cycle ---------------------------------------------------------------------------------
    async def start(self) -> None:
        t = self.transport
        await claim_node(t, self.node_id, self.site.prefix)
        if self.driver is not None and self.control is not None:
            try:
                await self.driver.connect()
            except DriverError:
                raise
            except Exception as exc:  # a driver bug or library error must not escape raw
                raise DriverError(self.node_id, f"connect failed: {exc}") from exc
            t.serve(t.key(wire.state(self.node_id)), self._on_state_query)
            # a J_Dist restarted without its state learns the site's edits from the robots
            t.serve(t.key(wire.node_stdb(self.node_id)), self._on_stdb)
            t.serve(t.key(wire.node_control(self.node_id)), self.control.on_control)
        t.subscribe(t.key(wire.CONTROL_STATE), self.on_control_state)
        t.serve(t.key(wire.node_inbox(self.node_id)), self.inbox.on_inbox)
        t.serve(t.key(wire.node_custody(self.node_id)), self._on_custody)
        for n in self.node.neighbours:
            self.peers.watch(t, t.key(wire.alive_node(n)))
        self.board = board = BeaconBoard.of(t)  # a board closed since __init__ is replaced
        await board.join(self.node_id, robot=self.is_robot)
        await self._fetch_control_state()
        t.declare_token(t.key(wire.alive_node(self.node_id)))
        if self.pool is not None:
            await self.courier.fetch()  # a host joining a running site starts from the current one
            await self.renew_lease()
            self._join("started")  # its beacon says at once that the robot takes work
            if not self.in_pool:
                self._beacon()
            self._spawn(self.pool.watch(rejoin=lambda: self._join("charged"), tick=self._beacon_if_changed))
            if isinstance(self.driver, LinkedDriver) and self.link is not None:  # a real link can drop
                self._spawn(self.link.watch())
            self.resume_lease()

    async def stop(self) -> None:
        self.closing = True
        self.abort()
        if self.driver is not None:
            try:
                await self.driver.close()
            except Exception as exc:
                log.warning("closing robot %s: %s", self.node_id, exc)
        await self.events.flush(1.0)  # what this node logged reaches the log before it goes
        if self._shared_sink is not None:
            await self._shared_sink.leave(self.node_id)
        else:
            self.events.close()
        if isinstance(self.board, BeaconBoard):
            await self.board.leave(self.node_id)
        self.stopped.set()

    def abort(self) -> None:
        """Stop every task of this host at once, without a word (a second signal, or a PC
        that dies in a fault drill): no drain, no return; the agents here are left to recovery."""
        for task in list(self._tasks):
            task.cancel()

    async def shutdown(self, grace_s: float = 60.0) -> None:
        """Leave the site without losing an agent (SIGINT/SIGTERM of ``teop host``).

        The robot takes no new job; a job it is booked for is finished (its agents still come
        here); agents roaming here move on; after ``grace_s`` whatever is left stays with the
        distributor's recovery (the node's token goes, its agents are re-issued)."""
        self.closing = True
        if self.pool is not None:
            self.pool.leave("shutdown")
            self._beacon()
        self.events.emit("host_draining", node=self.node_id, agents=len(self.present),
                         booked=None if self.state.free else self.state.label())
        end = time.monotonic() + grace_s
        while time.monotonic() < end and (self.present or (self.is_robot and not self.state.free)):
            await asyncio.sleep(0.05)
        left = len(self.present)
        self.events.emit("host_stopped", node=self.node_id, agents_left=left,
                         booked=None if self.state.free else self.state.label())
        await self.stop()

    def _spawn(self, coro: Coroutine[Any, Any, Any]) -> asyncio.Task:
        task = asyncio.ensure_future(coro)
        self._tasks.add(task)
        task.add_done_callback(self._task_done)
        return task

    def _task_done(self, task: asyncio.Task) -> None:
        self._tasks.discard(task)
        if not task.cancelled() and task.exception() is not None:
            exc = task.exception()
            log.error("host %s: %s", self.node_id, exc, exc_info=exc)
            self.events.emit("host_error", node=self.node_id, reason=f"{type(exc).__name__}: {exc}")

    # -- beacons and control -------------------------------------------------------------------------
    def _beacon_bytes(self) -> bytes:
        working = self.runtime.working()
        return wire.encode(wire.Beacon(self.node_id, wire.state_wire(self.state), self.resident is not None,
                                       self.accepting, wire.state_wire(working) if working else None))

    def _beacon(self) -> None:
        self._beaconed_accepting = self.accepting
        self.board.update(self.node_id, self.state, self.resident is not None, self._beaconed_accepting,
                          self.runtime.working())
        self.transport.publish(self.transport.key(wire.state(self.node_id)), self._beacon_bytes())

    def _beacon_if_changed(self) -> None:
        if self.accepting != self._beaconed_accepting:
            self._beacon()  # the link or the lease changed: say whether work is taken

    async def _on_state_query(self, _payload: bytes, _key: str) -> bytes:
        return self._beacon_bytes()

    async def _on_stdb(self, _payload: bytes, _key: str) -> bytes:
        return self.courier.stdb_reply()

    async def _on_custody(self, _payload: bytes, _key: str) -> bytes:
        return wire.encode(self.inbox.custody(self.resident))

    async def _fetch_control_state(self) -> None:
        t = self.transport
        answer = await t.ask(t.key(wire.JDIST_CONTROL_STATE), b"", timeout=1.0)
        if answer.ok:
            self.on_control_state("", answer.payload)

    def on_control_state(self, _key: str, payload: bytes) -> None:
        """The distributor's standing orders (published, or fetched): cancelled jobs,
        recalled and fenced agents; a robot booked for a cancelled job is free again."""
        try:
            orders = wire.decode(payload, wire.ControlState, what="control state")
        except AgentRejected as exc:
            log.debug("ignoring standing orders: %s", exc)
            return
        cancelled = self.orders.apply(orders)
        if self.is_robot and self.state.job in cancelled and self.resident is None:
            self.state = FREE  # booked for a job that will never come: free the robot
            self._beacon()

    def job_cancelled(self, job: str) -> bool:
        return self.orders.cancelled(job)

    def recalled(self, agent_id: str) -> bool:
        return self.orders.recalled(agent_id)

    def fenced(self, agent: MobileAgent) -> bool:
        return self.orders.fenced(agent)

    def drop(self, agent: MobileAgent, reason: str) -> None:
        self.events.emit("agent_dropped", agent=agent.id, job=agent.job, node=self.node_id,
                         epoch=agent.epoch, reason=reason)

    # -- the lease: a robot moves only while the distributor hears it ---------------------------------
    async def renew_lease(self) -> bool:
        """Renew the robot's lease now; True when the distributor granted it."""
        assert self.pool is not None
        res = self.resident
        grant = await self.lease.renew(wire.Lease(self.node_id, wire.state_wire(self.state),
                                                  res.key if res else None, self.in_pool,
                                                  **self.pool.condition()))
        if grant is None:
            return False
        if grant.lost:
            # The distributor gave up on this robot while it was cut off: whatever it held was
            # re-issued. Drop it, forget the job it was booked for, and start again free.
            self.runtime.lost()
        if self.orders.stale(grant.inc, grant.control_version):
            self._spawn(self._fetch_control_state())
        return True

    def cut_lease(self) -> None:
        """Stop renewing the lease, as a host cut off from the distributor (fault drills)."""
        if self._lease_task is not None:
            self._lease_task.cancel()
            self._lease_task = None

    def resume_lease(self) -> None:
        """Renew the lease periodically (from start; again after :meth:`cut_lease`)."""
        if self._lease_task is None or self._lease_task.done():
            self._lease_task = self._spawn(self.lease.keep(self.renew_lease, renewed=self._beacon))

    async def describe(self) -> str:
        """One line for the operator: the device this robot's driver reached, its name,
        firmware and battery."""
        assert self.link is not None
        return await self.link.describe()

    @property
    def say(self) -> Callable[[str], None] | None:
        """How `teop host` prints the link's news (None: it is only logged)."""
        return self.link.say if self.link is not None else None

    @say.setter
    def say(self, say: Callable[[str], None] | None) -> None:
        if self.link is not None:
            self.link.say = say

    # -- the robot pool ------------------------------------------------------------------------------
    def _join(self, reason: str) -> None:
        if self.pool is None or self.pool.in_pool or self.closing:
            return
        if reason != "started":  # robots out of the pool missed mu_seq: catch up
            self._spawn(self.courier.fetch())
        self.pool.join(reason)
        if self.transport.guarded:  # on a signed site the pool token counts once a signed lease backs it
            self._spawn(self.renew_lease())

    # -- the platform offered to agents (Algorithm 2) ---------------------------------------------------
    async def _host_agent(self, agent: MobileAgent) -> None:
        try:
            await run_agent(agent, self, self.policy)
        finally:
            self.inbox.left(agent)

    def _node_alive(self, node: str) -> Callable[[], bool]:
        return lambda: node in self.peers

    def neighbours(self) -> Sequence[str]:
        return self.node.neighbours

    def distance_to(self, nodes: set[str]) -> Callable[[str], int]:
        return walk.distance(self.site, nodes)  # hops to robots only: R x N, not N x N

    async def try_book(self, agent: MobileAgent) -> bool:
        return await self.runtime.book(agent)

    def booked_here(self, agent: MobileAgent) -> bool:
        """J_Dist booked this copy for this robot: it starts without a claim."""
        return self.runtime.booked_here(agent)

    async def commence_execution(self, agent: MobileAgent) -> dict[str, Any]:
        return await self.runtime.commence(agent)

    def update_state(self, agent: MobileAgent, outcome: dict[str, Any]) -> None:
        """S_{x+1}: the successor this node's state transition database names."""
        self.runtime.update_state(agent, outcome)

    async def migrate(self, agent: MobileAgent, dst: str) -> bool:
        t = self.transport
        sent = await send_agent(t, agent, only(dst), lambda d: t.key(wire.node_inbox(d)),
                                timeout=self.site.migration.ack_timeout_s, alive_of=self._node_alive)
        if sent.dst is None:
            return False
        if not sent.in_doubt:
            self.inbox.handed_on(agent, dst)
            self.events.emit("agent_hop", agent=agent.id, src=self.node_id, dst=dst)
            return True
        # The receiver died with the outcome unknown: it may hold a copy. Ours must not go
        # elsewhere; the distributor decides after the node's lease (re-issue, epoch + 1).
        assert sent.result is not None
        self.events.emit("agent_in_doubt", agent=agent.id, job=agent.job, src=self.node_id, dst=dst,
                         epoch=agent.epoch, reason=sent.result.reason)
        payload = wire.encode(wire.Doubt(agent.key, dst, self.node_id))
        self._spawn(self.runtime.to_distributor(wire.JDIST_DOUBT, payload, f"doubt about {agent.id}"))
        return True

    async def return_home(self, agent: MobileAgent) -> None:
        t = self.transport
        async with self.runtime.returning():
            sent = await send_agent(t, agent, only(DISTRIBUTOR), lambda _d: t.key(wire.JDIST_RETURN),
                                    timeout=self.site.migration.ack_timeout_s, ends=ANSWERED, wait=True)
        res = sent.result
        assert res is not None  # with ``wait`` a send ends only with an answer
        if res.delivery is Delivery.REFUSED:
            # The distributor will never take it (e.g. stale epoch): drop it loudly.
            self.events.emit("agent_rejected", node=DISTRIBUTOR, agent=agent.id, reason=res.reason)
            return
        self.events.emit("agent_hop", agent=agent.id, src=self.node_id, dst=DISTRIBUTOR)


async def claim_node(t: Transport, node_id: str, site_prefix: str) -> None:
    """Refuse to host a node another live host runs. Each host answers for its node
    with its start time, so of two started at once the later one steps back; a host
    killed a moment ago cannot answer, and its token is left to vanish."""
    key = t.key(wire.node_owner(node_id))
    mine = (time.time(), secrets.token_hex(4))
    answer_bytes = wire.encode(mine)

    async def answer(_payload: bytes, _key: str) -> bytes:
        return answer_bytes

    t.serve(key, answer)
    for _ in range(2):  # again after a moment: a twin may have declared since
        for _k, payload in await t.gather(key, timeout=0.5):
            with contextlib.suppress(TransportError):
                other = tuple(wire.decode_reply(payload, wire.Owner, what="node owner"))
                if other != mine and other < mine:
                    raise RunError(f"node {node_id} is already hosted by another running teop "
                                   f"host on site {site_prefix}; stop that one first")
        await asyncio.sleep(0.1)
    # A host killed a moment ago leaves its token until Zenoh's link lease ends.
    deadline = time.monotonic() + LEASE_MS / 1000 + 1.0
    while time.monotonic() < deadline and await t.alive(t.key(wire.alive_node(node_id)), timeout=0.5):
        await asyncio.sleep(0.25)


__all__ = ["FLOOR_MV", "BeaconBoard", "Host", "ProcessSink", "StateBoard", "claim_node"]
