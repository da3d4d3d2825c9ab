"""The host: one per node, the agent platform of that node.

It receives agents (acknowledging a hand-over only once it owns the agent), runs
Algorithm 2 for each (:func:`teop_hw.agent.run_agent`), forwards them, keeps the node's
robot state and, on a robot node, drives the paired robot through the driver interface.
Relay and resource nodes only pass agents on.
"""

from __future__ import annotations

import asyncio
import contextlib
import inspect
import logging
import secrets
import time
from collections import deque
from typing import Any, Callable, Sequence, cast

from drivers.base import LinkState, RobotDriver
from drivers.link import LinkedDriver

from . import protocol as wire
from . import walk
from .agent import ROAMING, VISIT_MEMORY, MigrationPolicy, MobileAgent, run_agent
from .errors import AgentRejected, DriverError, Fenced, RunError, TeopError, TransportError
from .events import EventSink
from .migration import FENCE_MEMORY, Delivery, HandOver, HopFilter, Liveness, hand_over
from .model import DISTRIBUTOR, FREE, NodeKind, NodeSpec, RobotState, Site
from .programs import run_program
from .sequence import SequenceAgent, StateTransitionDB, apply_edits, next_task
from .transport import LEASE_MS, Outcome, Transport

FLOOR_MV = 5500.0  # below this a robot cannot drive (the sim's motors stop there too)
LINK_POLL_S = 0.2  # how often a host looks at its driver's link (a cheap read, no I/O)

log = logging.getLogger(__name__)


class StateBoard:
    """The robot states this host has heard on the beacons, and waiters on them.

    A beacon also says whether the robot takes new work (in the pool, not draining, its
    lease valid): an agent that would book a robot (it serves S1*) is attracted only by
    robots that do, so a drained robot never makes agents spin towards it."""

    def __init__(self) -> None:
        self._states: dict[str, tuple[RobotState, bool, bool]] = {}
        self._working: dict[str, tuple[str, int | None]] = {}  # robot -> the job and sequence it runs now
        self._waiters: dict[RobotState, list[asyncio.Future]] = {}
        self._booked: dict[tuple[str, int | None], list[asyncio.Future]] = {}  # woken when a robot takes a job

    def update(self, robot: str, state: RobotState, busy: bool, accepting: bool = True,
               working: RobotState | None = None) -> None:
        self._states[robot] = (state, busy, accepting)
        if working is not None and working.job is not None:
            self._working[robot] = (working.job, working.seq)
        else:
            self._working.pop(robot, None)
        for job, seq in ((state.job, state.seq), (working.job, working.seq) if working else (None, None)):
            if job is not None:
                for fut in self._booked.get((job, seq), ()):
                    if not fut.done():
                        fut.set_result(True)
        if self._serves(state, busy, accepting, state):
            for fut in self._waiters.get(state, ()):
                if not fut.done():
                    fut.set_result(True)

    def forget(self, robot: str) -> None:
        self._states.pop(robot, None)
        self._working.pop(robot, None)

    @staticmethod
    def _serves(state: RobotState, busy: bool, accepting: bool, serves: RobotState) -> bool:
        return state == serves and not busy and (accepting or not serves.free)

    def matches(self, serves: RobotState) -> set[str]:
        return {r for r, (s, busy, acc) in self._states.items() if self._serves(s, busy, acc, serves)}

    def booked_for(self, job: str | None, seq: int | None) -> set[str]:
        """Robots now working on (or waiting in) that job's sequence."""
        if job is None:
            return set()
        return ({r for r, (s, _, _) in self._states.items() if s.job == job and s.seq == seq}
                | {r for r, js in self._working.items() if js == (job, seq)})

    async def wait_for(self, serves: RobotState, timeout: float, *, booked: bool = False) -> bool:
        """True as soon as some robot is free in ``serves`` (or, with ``booked``, as soon as a
        robot takes that job's sequence); False after ``timeout``."""
        if self.matches(serves) or (booked and self.booked_for(serves.job, serves.seq)):
            return True
        fut = asyncio.get_running_loop().create_future()
        lists = [self._waiters.setdefault(serves, [])]
        if booked and serves.job is not None:
            lists.append(self._booked.setdefault((serves.job, serves.seq), []))
        for waiting in lists:
            waiting.append(fut)
        try:
            return await asyncio.wait_for(fut, timeout)
        except asyncio.TimeoutError:
            return False
        finally:
            self._unwait(serves, fut)

    def _unwait(self, serves: RobotState, fut: asyncio.Future) -> None:
        _discard(self._waiters, serves, fut)
        if serves.job is not None:
            _discard(self._booked, (serves.job, serves.seq), fut)


def _discard(table: dict[Any, list[asyncio.Future]], key: Any, fut: asyncio.Future) -> None:
    waiting = table.get(key)
    if waiting and fut in waiting:
        waiting.remove(fut)
        if not waiting:
            del table[key]


class _HostsShare:
    """What the hosts of one process share on a site: one per session, on a handle of its
    own, closed with the last host that leaves."""

    NAME = ""

    def __init__(self, transport: Transport) -> None:
        self._transport = transport
        self._users: set[str] = set()

    @classmethod
    def of(cls, transport: Transport) -> Any:
        return transport.session_local(cls.NAME, lambda: cls(transport.share()))

    async def leave(self, node_id: str) -> None:
        self._users.discard(node_id)
        if not self._users:
            self._transport.drop_session_local(self.NAME, self)
            self._close()
            await self._transport.close()

    def _close(self) -> None:
        pass


class BeaconBoard(StateBoard, _HostsShare):
    """The one board of a process's hosts on a site: every beacon is opened and decoded
    once per process, not once per host, and the hosts here set their own robots' states
    directly (their echoes are ignored)."""

    NAME = "beacon-board"

    def __init__(self, transport: Transport) -> None:
        StateBoard.__init__(self)
        _HostsShare.__init__(self, transport)
        self._local: set[str] = set()  # robot nodes hosted in this process
        self._dormant: dict[str, tuple[tuple[RobotState, bool, bool], tuple[str, int | None] | None]] = {}
        """Robots whose host's token vanished: their last state, restored when it comes back."""
        self._ready: asyncio.Future | None = None

    async def join(self, node_id: str, *, robot: bool) -> None:
        """``node_id``'s host uses this board from now on (it has heard every beacon so far)."""
        self._users.add(node_id)
        if robot:
            self._local.add(node_id)
        if self._ready is None:
            self._ready = asyncio.ensure_future(self._start())
        await asyncio.shield(self._ready)

    async def _start(self) -> None:
        t = self._transport
        t.watch_tokens(t.key(wire.ALIVE_NODES), self._on_node_token)
        t.subscribe(t.key(wire.BEACONS), self._on_beacon)
        for _key, payload in await t.gather(t.key(wire.BEACONS), timeout=0.5):
            self._on_beacon("", payload)

    def _on_node_token(self, key: str, alive: bool) -> None:
        """A host gone (crashed, frozen, cut off) serves no agent: agents stop heading for its
        robot and wait (backing off) instead of walking to it and back. Its last state comes
        back with its token (an idle robot does not beacon again; this host's own session may
        be the one that was cut off), and its next beacon corrects it."""
        robot = key.rsplit("/", 1)[-1]
        if robot in self._local:
            return
        if not alive:
            last = self._states.get(robot)
            if last is not None:
                self._dormant[robot] = (last, self._working.get(robot))
            self.forget(robot)
        elif robot not in self._states and robot in self._dormant:
            (state, busy, accepting), working = self._dormant.pop(robot)
            self.update(robot, state, busy, accepting,
                        RobotState(working[0], working[1], None) if working else None)

    def _on_beacon(self, _key: str, payload: bytes) -> None:
        try:
            b = wire.decode(payload, wire.Beacon, what="beacon")
        except AgentRejected as exc:
            log.debug("ignoring a beacon: %s", exc)
            return
        if b.robot not in self._local:  # a local robot's state is set directly, never from an echo
            self._dormant.pop(b.robot, None)
            self.update(b.robot, wire.state_of(b.state), b.busy, b.accepting,
                        wire.state_of(b.working) if b.working else None)


class ProcessSink(_HostsShare):
    """The event sink the hosts of one process share on an unsigned site (source ``hosts``)."""

    NAME = "event-sink"

    def __init__(self, transport: Transport) -> None:
        super().__init__(transport)
        self.sink = EventSink(transport, "hosts")

    def join(self, node_id: str) -> EventSink:
        self._users.add(node_id)
        return self.sink

    def _close(self) -> None:
        self.sink.close()


class LeaseGate:
    """The driver as programs see it: every call waits for a valid lease first.

    When the robot's lease with the distributor has run out, the first call stops the motors
    and holds the task until the lease is renewed; if the distributor has fenced the agent
    meanwhile, the call raises :class:`Fenced` and the task ends without moving again."""

    def __init__(self, driver: RobotDriver, host: "Host") -> None:
        self._driver = driver
        self._host = host

    def __getattr__(self, name: str) -> Any:
        attr = getattr(self._driver, name)
        if not inspect.iscoroutinefunction(attr):
            return attr

        async def gated(*args: Any, **kwargs: Any) -> Any:
            await self._host.lease_ok()
            result = await attr(*args, **kwargs)
            await self._host.lease_ok()  # a call that outlived the lease (a frozen PC) counts not
            return result

        return gated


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
        self.state: RobotState = FREE
        self.resident: MobileAgent | None = None
        self._present: dict[tuple[str, str, int], MobileAgent] = {}
        # a sender's retries come at most ack timeout + back-off apart, and stop once our token is gone
        self._hops = HopFilter(window_s=4 * (site.migration.ack_timeout_s + 1.0) + LEASE_MS / 1000)
        self._fence: dict[tuple[str, str], int] = {}  # (agent, incarnation) -> lowest valid epoch
        self._recent: deque[tuple[str, str, int, str, float]] = deque(maxlen=512)
        self.peers = Liveness()
        self._cancelled: set[str] = set()
        self._recalled: set[str] = set()
        self._control_version = -1
        self._control_inc: str | None = None  # whose standing orders these are
        self._tasks: set[asyncio.Task] = set()
        self.stopped = asyncio.Event()
        self.closing = False
        self.stdb = StateTransitionDB()
        self.stdb_grant = ("", "")  # (mu_seq copy, J_Dist's grant) the database came under
        self._progress: dict[tuple[str, int], dict[str, Any]] = {}
        self.in_pool = False
        self.draining: str | None = None  # why the robot leaves the pool after this job
        self._job_start_mv: float | None = None
        self._last_mv: float | None = None
        self.max_job_drain_mv = 0.0
        self.battery_threshold_mv = float(node.battery_threshold_mv or 0.0)
        self.rejoin_mv = float(node.rejoin_mv or 0.0)
        self.lease_until = 0.0  # monotonic; a robot moves only before this
        self._resident_fenced: str | None = None
        self._lease_held_since: float | None = None  # wall clock when the robot stopped
        self.robot = LeaseGate(driver, self) if driver is not None else None
        self._beaconed_accepting: bool | None = None  # what the last beacon said
        self._held_reason = ""  # J_Dist holds this robot's ground after it was lost: why
        self._booking_token = ""  # from the last lease granted; a booking under another is claimed
        self._booking_inc = ""  # and the distributor incarnation that granted it
        self._returns_open = 0  # returns to the distributor not yet answered
        self._returns_answered = asyncio.Event()  # set while none is open
        self._returns_answered.set()
        self.say: Callable[[str], None] | None = None  # `teop host` prints link news with it

    @property
    def is_robot(self) -> bool:
        return self.driver is not None

    @property
    def accepting(self) -> bool:
        """Takes a new job: in the pool, not draining or closing, its lease valid, its link up."""
        return (self.in_pool and not self.draining and not self.closing
                and time.monotonic() < self.lease_until and self._link_up())

    def _link_up(self) -> bool:
        """The robot answers (a lost or closed link takes no task until it is back)."""
        if self.driver is None:
            return True
        try:
            return self.driver.link_state() in (LinkState.OK, LinkState.DEGRADED)
        except Exception:
            return False

    # -- life cycle ---------------------------------------------------------------------------------
    async def start(self) -> None:
        t = self.transport
        await self._claim_node()
        if self.driver is not None:
            try:
                await self.driver.connect()
            except DriverError:
                raise
            except Exception as exc:  # a driver bug or library error must not escape raw
                raise DriverError(self.node_id, f"connect failed: {exc}") from exc
            t.serve(t.key(wire.state(self.node_id)), self._on_state_query)
            # a J_Dist restarted without its state learns the site's edits from the robots
            t.serve(t.key(wire.node_stdb(self.node_id)), self._on_stdb)
            t.serve(t.key(wire.node_control(self.node_id)), self._on_control)
        t.subscribe(t.key(wire.CONTROL_STATE), self._on_control_state)
        t.serve(t.key(wire.node_inbox(self.node_id)), self._on_inbox)
        t.serve(t.key(wire.node_custody(self.node_id)), self._on_custody)
        for n in self.node.neighbours:
            self.peers.watch(t, t.key(wire.alive_node(n)))
        self.board = board = BeaconBoard.of(t)  # a board closed since __init__ is replaced
        await board.join(self.node_id, robot=self.is_robot)
        await self._fetch_control_state()
        t.declare_token(t.key(wire.alive_node(self.node_id)))
        if self.driver is not None:
            await self._fetch_db()  # a host joining a running site starts from the current one
            await self._renew_lease()
            self._join("started")  # its beacon says at once that the robot takes work
            if not self.in_pool:
                self._beacon()
            self._spawn(self._watch_battery())
            if isinstance(self.driver, LinkedDriver):  # a real link can drop (sim and timed robots have none)
                self._spawn(self._watch_link())
            self._spawn(self._lease_loop())

    async def _claim_node(self) -> None:
        """Refuse to host a node another live host runs. Each host answers for its node
        with its start time, so of two started at once the later one steps back; a host
        killed a moment ago cannot answer, and its token is left to vanish."""
        t = self.transport
        key = t.key(wire.node_owner(self.node_id))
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
                        raise RunError(f"node {self.node_id} is already hosted by another running teop "
                                       f"host on site {self.site.prefix}; stop that one first")
            await asyncio.sleep(0.1)
        # A host killed a moment ago leaves its token until Zenoh's link lease ends.
        deadline = time.monotonic() + LEASE_MS / 1000 + 1.0
        while time.monotonic() < deadline and await t.alive(t.key(wire.alive_node(self.node_id)), timeout=0.5):
            await asyncio.sleep(0.25)

    async def stop(self) -> None:
        self.closing = True
        for task in list(self._tasks):
            task.cancel()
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

    async def shutdown(self, grace_s: float = 60.0) -> None:
        """Leave the site without losing an agent (SIGINT/SIGTERM of ``teop host``).

        The robot takes no new job; a job it is booked for is finished (its agents still come
        here); agents roaming here move on; after ``grace_s`` whatever is left stays with the
        distributor's recovery (the node's token goes, its agents are re-issued)."""
        self.closing = True
        if self.is_robot:
            self._leave("shutdown")
            self._beacon()
        self.events.emit("host_draining", node=self.node_id, agents=len(self._present),
                         booked=None if self.state.free else self.state.label())
        end = time.monotonic() + grace_s
        while time.monotonic() < end and (self._present or (self.is_robot and not self.state.free)):
            await asyncio.sleep(0.05)
        left = len(self._present)
        self.events.emit("host_stopped", node=self.node_id, agents_left=left,
                         booked=None if self.state.free else self.state.label())
        await self.stop()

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
    def _working(self) -> RobotState | None:
        a = self.resident
        return RobotState(a.job, a.seq, a.tasks[0].task) if a is not None and a.tasks else None

    def _beacon_bytes(self) -> bytes:
        working = self._working()
        return wire.encode(wire.Beacon(self.node_id, wire.state_wire(self.state), self.resident is not None,
                                       self.accepting, wire.state_wire(working) if working else None))

    def _beacon(self) -> None:
        self._beaconed_accepting = self.accepting
        self.board.update(self.node_id, self.state, self.resident is not None, self._beaconed_accepting,
                          self._working())
        self.transport.publish(self.transport.key(wire.state(self.node_id)), self._beacon_bytes())

    async def _on_state_query(self, _payload: bytes, _key: str) -> bytes:
        return self._beacon_bytes()

    async def _on_stdb(self, _payload: bytes, _key: str) -> bytes:
        agent, grant = self.stdb_grant
        w = wire.stdb_wire(self.stdb)
        return wire.encode(wire.StdbWire(w.version, w.edits, agent, grant))

    async def _fetch_control_state(self) -> None:
        t = self.transport
        answer = await t.ask(t.key(wire.JDIST_CONTROL_STATE), b"", timeout=1.0)
        if answer.ok:
            self._on_control_state("", answer.payload)

    def _on_control_state(self, _key: str, payload: bytes) -> None:
        """The distributor's standing orders: cancelled jobs, recalled and fenced agents."""
        try:
            orders = wire.decode(payload, wire.ControlState, what="control state")
        except AgentRejected as exc:
            log.debug("ignoring standing orders: %s", exc)
            return
        version, inc = orders.version, orders.inc
        cancelled, recalled, fenced = set(orders.cancelled), set(orders.recalled), orders.fenced
        if inc != self._control_inc:
            # A new distributor (restarted without its state): job and agent ids repeat, so
            # the old one's cancels and recalls mean nothing to it. Fences carry their incarnation.
            self._control_inc, self._control_version = inc, -1
            self._cancelled, self._recalled = set(), set()
        if version <= self._control_version:
            return
        self._control_version = version
        for job in cancelled - self._cancelled:
            self._cancelled.add(job)
            if self.is_robot and self.state.job == job and self.resident is None:
                self.state = FREE  # booked for a job that will never come: free the robot
                self._beacon()
        self._recalled |= recalled
        for aid, inc, epoch in fenced:
            self._fence_agent(aid, inc, epoch)

    def _fence_agent(self, aid: str, inc: str, epoch: int) -> None:
        key = (aid, inc)
        if epoch > self._fence.get(key, 0):
            self._fence[key] = epoch
            if len(self._fence) > FENCE_MEMORY:  # bounded: the oldest fence goes first
                del self._fence[next(iter(self._fence))]
        res = self.resident
        if res is not None and res.id == aid and res.inc == inc and res.epoch < epoch:
            self._resident_fenced = f"agent {aid} was re-issued with epoch {epoch}"

    def job_cancelled(self, job: str) -> bool:
        return job in self._cancelled

    def recalled(self, agent_id: str) -> bool:
        return agent_id in self._recalled

    def fenced(self, agent: MobileAgent) -> bool:
        return self._fence.get((agent.id, agent.inc), 0) > agent.epoch

    def drop(self, agent: MobileAgent, reason: str) -> None:
        self.events.emit("agent_dropped", agent=agent.id, job=agent.job, node=self.node_id,
                         epoch=agent.epoch, reason=reason)

    async def _on_control(self, payload: bytes, _key: str) -> bytes:
        """Operator orders for this robot (forwarded by the distributor): answered once applied."""
        order = wire.decode(payload, wire.RobotOrder, what="control message")
        op = order.op
        if op == "drain":
            self.draining = self.draining or "operator"
            self._maybe_leave()
            self._beacon()
            applied = (f"{self.node_id} left the pool" if not self.in_pool else
                       f"{self.node_id} leaves the pool after its job ({self.state.label()})")
        elif op == "resume":
            self.draining = None
            self._join("operator")
            self._beacon()
            applied = f"{self.node_id} is in the pool"
        elif op == "restart":
            # Cleared after a loss, put back at its task's start by the operator: it runs it again.
            if order.state is None or self.resident is not None:
                raise AgentRejected("restart: the state the robot was put back in, on a robot without a task")
            self.state = wire.state_of(order.state)
            # A host restarted from scratch has forgotten what this job's sequence ran already.
            self._progress[(self.state.job, self.state.seq)] = {"now": [], "done": set(order.done or ()),
                                                                "version": -1}
            self._resident_fenced = None
            self._beacon()
            applied = f"{self.node_id} stands at the start of {self.state.task} of {self.state.job}"
        elif op == "revoke":
            if order.agent is None:
                raise AgentRejected("revoke: which agent (id, incarnation, epoch)")
            aid, inc, epoch = order.agent
            if (aid, inc, epoch) in self._present:
                return wire.encode(wire.RevokeReply(True))
            self._fence_agent(aid, inc, epoch + 1)  # J_Dist re-issues it: this copy never starts here
            return wire.encode(wire.RevokeReply(False, fenced=True))
        elif op == "threshold":
            mv = order.mv
            if mv is None or not 0 <= mv <= 20000:
                raise AgentRejected("threshold: mv must be a number from 0 to 20000")
            self.battery_threshold_mv = float(mv)
            applied = f"{self.node_id} battery threshold {mv:g} mV"
        else:
            raise AgentRejected(f"unknown robot order {op!r}")
        return wire.encode(wire.OrderApplied(applied, self.in_pool, self.state.label()))

    # -- the lease: a robot moves only while the distributor hears it ---------------------------------
    async def _renew_lease(self) -> bool:
        t = self.transport
        spec = self.site.migration
        res = self.resident
        payload = wire.encode(wire.Lease(self.node_id, wire.state_wire(self.state),
                                         res.key if res else None, self.in_pool, **self._condition()))
        sent = time.monotonic()
        answer = await t.ask(t.key(wire.JDIST_LEASE), payload, timeout=min(spec.ack_timeout_s, spec.lease_s / 2))
        if not answer.ok:
            self._booking_token = ""  # the distributor may be restarting: claim until it answers
            return False
        try:
            grant = wire.decode_reply(answer.payload, wire.LeaseGrant, what="lease grant")
        except TransportError as exc:
            log.warning("robot %s: %s", self.node_id, exc)
            self._booking_token = ""
            return False
        self._booking_token, self._booking_inc = grant.token, grant.inc
        if grant.resumed:
            log.warning("robot %s: back after J_Dist declared it lost; nobody had cleared it, so it "
                        "carries on with %s", self.node_id, self.resident.id if self.resident else "its job")
        if grant.held and grant.held != self._held_reason:
            log.warning("robot %s stays out of service: %s; make it safe, then `teop fleet clear %s`",
                        self.node_id, grant.held, self.node_id)
        self._held_reason = grant.held
        if grant.lost:
            # The distributor gave up on this robot while it was cut off: whatever it held was
            # re-issued. Drop it, forget the job it was booked for, and start again free.
            if self.resident is not None:
                self._resident_fenced = "the distributor declared this robot lost"
            self._progress.clear()
            if self.resident is None and not self.state.free:
                self.state = FREE
        if grant.inc != self._control_inc or grant.control_version > self._control_version:
            self._spawn(self._fetch_control_state())
        self.lease_until = sent + spec.lease_s
        return True

    async def _lease_loop(self) -> None:
        period = self.site.migration.lease_s / 4
        while True:
            await asyncio.sleep(period)
            was_valid = time.monotonic() < self.lease_until
            if await self._renew_lease() and not was_valid:
                self._beacon()  # accepting again

    async def lease_ok(self) -> None:
        """Return at once while the lease holds; else stop the robot and hold until renewed."""
        if self._resident_fenced:
            raise Fenced(self._resident_fenced)
        if time.monotonic() < self.lease_until:
            return
        held = time.time() - max(0.0, time.monotonic() - self.lease_until)
        self._lease_held_since = held
        self.events.emit("lease_expired", robot=self.node_id, ts=held,
                         agent=self.resident.id if self.resident else None)
        assert self.driver is not None
        with contextlib.suppress(Exception):
            await self.driver.stop()
        while time.monotonic() >= self.lease_until:
            if self._resident_fenced:
                raise Fenced(self._resident_fenced)
            await asyncio.sleep(0.05)
        if self._resident_fenced:
            raise Fenced(self._resident_fenced)
        self._lease_held_since = None
        self.events.emit("lease_renewed", robot=self.node_id)

    def _condition(self) -> dict[str, Any]:
        """How the robot is, as its lease tells the distributor (for the operator's status)."""
        mv = self.driver.battery_reading_mv() if self.driver is not None else None
        link = ""
        with contextlib.suppress(Exception):  # a driver bug must not stop the lease
            link = str(self.driver.link_state()) if self.driver is not None else ""
        return {"out": self.draining or ("" if self.in_pool else "not in the pool"), "link": link,
                "battery_mv": self._last_mv if mv is None else float(mv),
                "threshold_mv": self.threshold_mv() or None}

    async def describe(self) -> str:
        """One line for the operator: the device this robot's driver reached, its name,
        firmware and battery."""
        assert self.driver is not None
        info: dict[str, Any] = {}
        with contextlib.suppress(Exception):  # a robot that cannot say is still hosted
            info = dict(await self.driver.info())
        device = str(info.get("link") or "")
        find = getattr(self.driver, "_device", None)
        if not device and callable(find):
            device = str(find())
        mv = self.driver.battery_reading_mv()
        if mv is None:
            with contextlib.suppress(Exception):
                mv = float(await self.driver.battery_mv())
        parts = [f"{k} {info[k]}" for k in ("name", "firmware", "address") if info.get(k) not in (None, "")]
        parts.append(f"battery {mv:.0f} mV" if mv is not None else "battery unknown")
        return (f"{self.node_id}: {info.get('driver') or type(self.driver).__name__} robot"
                + (f" on {device}" if device else "") + ": " + ", ".join(parts))

    async def _watch_link(self) -> None:
        """Log (``link_lost`` / ``link_restored``) and say each loss and recovery of the
        robot's link; the driver reconnects by itself, this only tells."""
        assert self.driver is not None
        seen, lost_at = self.driver.link_state(), time.monotonic()
        while True:
            await asyncio.sleep(LINK_POLL_S)
            now = self.driver.link_state()
            if now == seen or now == LinkState.DISCONNECTED:  # disconnected: closing, not a fault
                seen = now
                continue
            res = self.resident
            where = {"job": res.job, "task": res.tasks[0].task} if res is not None and res.tasks else {}
            if now == LinkState.LOST:
                lost_at = time.monotonic()
                reason = str(getattr(self.driver, "link_reason", "") or "the robot stopped answering")
                self.events.emit("link_lost", robot=self.node_id, reason=reason, **where)
                wait = getattr(getattr(self.driver, "opts", None), "link_timeout_s", None)
                self._tell(f"{self.node_id}: link to the robot lost ({reason}); reconnecting"
                           + (f"; a task under way fails if it is not back within {wait:g} s" if wait else ""))
            elif seen == LinkState.LOST:
                down = time.monotonic() - lost_at
                mv = self.driver.battery_reading_mv()
                self.events.emit("link_restored", robot=self.node_id, down_s=round(down, 3), **where)
                self._tell(f"{self.node_id}: link to the robot restored after {down:.1f} s"
                           + (f" (battery {mv:.0f} mV)" if mv is not None else ""))
            seen = now
            if self.accepting != self._beaconed_accepting:
                self._beacon()  # whether it takes work changed with its link

    def _tell(self, text: str) -> None:
        if self.say is not None:
            self.say(text)

    # -- the robot pool: joining, draining, battery --------------------------------------------------
    async def _fetch_db(self) -> None:
        t = self.transport
        try:
            w = wire.decode_reply(await t.request(t.key(wire.JDIST_STDB), b"", timeout=1.0),
                                  wire.StdbWire, what="state transition database")
            db = wire.stdb_of(w)
        except TransportError:
            return
        old = self.stdb.version
        if self.stdb.update(db.version, db.edits):
            self.stdb_grant = (w.agent, w.grant)
            self.events.emit("sequence_updated", robot=self.node_id, version=db.version,
                             agent="fetched", since_release_ms=None)
            self._adopt(old)

    def _join(self, reason: str) -> None:
        if self.in_pool or self.closing:
            return
        if reason != "started":  # robots out of the pool missed mu_seq: catch up
            self._spawn(self._fetch_db())
        self.in_pool = True
        self._pool_token = self.transport.key(wire.alive_robot(self.node_id))
        self.transport.declare_token(self._pool_token)
        self.events.emit("robot_joined", robot=self.node_id, reason=reason)
        self._beacon()  # accepting now: agents stop passing this robot by
        if self.transport.guarded:  # on a signed site the pool token counts once a signed lease backs it
            self._spawn(self._renew_lease())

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
            except Exception:  # a flaky reading is retried; the task path reports real failures
                continue
            if self.accepting != self._beaconed_accepting:
                self._beacon()  # the link or the lease changed: say whether work is taken
            if self.in_pool:
                self._maybe_leave()
            elif self.draining == "battery":
                if mv >= max(self.rejoin_mv, self.threshold_mv() + 200.0):
                    self.draining = None
                    self._join("charged")

    # -- receiving agents ----------------------------------------------------------------------------
    async def _on_inbox(self, payload: bytes, _key: str) -> bytes:
        try:
            msg = wire.decode_inbox(payload)  # decoded once: what runs here is this object
            if isinstance(msg, wire.SequenceWire):
                return self._take_sequence_agent(wire.sequence_agent_of(msg, site=self.site.prefix))
            agent = MobileAgent.from_wire(msg, site=self.site.prefix)
            if agent.mode != ROAMING:
                raise AgentRejected(f"agent {agent.id!r} is returning; it goes to the distributor")
            if self.fenced(agent):
                raise AgentRejected(f"agent {agent.id!r} epoch {agent.epoch} is stale "
                                    f"(epoch {self._fence[(agent.id, agent.inc)]} seen)")
        except AgentRejected as exc:
            self.events.emit("agent_rejected", node=self.node_id, reason=str(exc))
            raise
        if self._hops.taken(agent.key, agent.hop_seq):
            return wire.ACK  # the sender retried a hand-over we already took
        if self.closing and not (self.is_robot and not agent.serves.free and agent.serves == self.state):
            # Only the job this robot is booked for still comes in; nothing is taken.
            raise AgentRejected(f"node {self.node_id} is shutting down")
        self._hops.take(agent.key, agent.hop_seq)
        self._fence_agent(agent.id, agent.inc, agent.epoch)  # lower epochs are stale from now on
        self._present[agent.key] = agent
        self._spawn(self._host_agent(agent))
        return wire.ACK

    async def _on_custody(self, _payload: bytes, _key: str) -> bytes:
        """Which agents this node holds, and which it handed on lately (recovery audits)."""
        now = time.monotonic()
        present = [(a.id, a.inc, a.epoch, a is self.resident) for a in self._present.values()]
        recent = [(aid, inc, ep, dst, round(now - t, 3)) for aid, inc, ep, dst, t in self._recent
                  if now - t < 30.0]
        return wire.encode(wire.Custody(self.node_id, present, recent))

    def _take_sequence_agent(self, sa: SequenceAgent) -> bytes:
        if self._hops.taken(sa.key, sa.hop_seq):
            return wire.ACK
        self._hops.take(sa.key, sa.hop_seq)
        self._spawn(self._run_sequence_agent(sa))
        return wire.ACK

    def _node_alive(self, node: str):
        return lambda: node in self.peers

    async def _to_distributor(self, key: str, payload: bytes, what: str) -> HandOver:
        """Hand a message to the distributor, however long it is away (it restarts, never
        moves): an unknown outcome is retried as is, an absent distributor waited for."""
        delay = 0.05
        warned = False
        while True:
            res = await hand_over(self.transport, self.transport.key(key), payload,
                                  timeout=self.site.migration.ack_timeout_s)
            if res.delivery is not Delivery.NO_RECEIVER:
                return res
            if not warned:
                log.warning("%s waits on %s: the distributor is not reachable", what, self.node_id)
                warned = True
            await asyncio.sleep(delay)
            delay = min(2.0, delay * 2)

    async def _run_sequence_agent(self, sa: SequenceAgent) -> None:
        """mu_seq on this node: rewrite the database, then head for the nearest robot left."""
        sa.visits[self.node_id] = sa.hops
        old = self.stdb.version
        if self.is_robot and old > sa.db.version:
            sa.updated = list(sa.targets)  # a newer version is out: this copy is redundant
        if self.is_robot and self.stdb.update(sa.db.version, sa.db.edits):
            self.stdb_grant = (sa.id, sa.grant)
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
            res = await hand_over(self.transport, self.transport.key(wire.node_inbox(dst)), sa.to_bytes(),
                                  timeout=self.site.migration.ack_timeout_s, alive=self._node_alive(dst))
            if res.delivery in (Delivery.REFUSED, Delivery.NO_RECEIVER):
                sa.hops -= 1
                tried.add(dst)
                if dst in left:
                    sa.missed.append(dst)  # J_Dist sends it again; a host coming up fetches the db
                    sa.updated.append(dst)
                continue
            # Acked, or in doubt with a dead receiver: J_Dist's watchdog resends what is missing.
            self.events.emit("agent_hop", agent=sa.id, src=self.node_id, dst=dst)
            return
        # every robot reached: end by reporting to J_Dist
        sa.hop_seq += 1
        res = await self._to_distributor(wire.JDIST_RETURN, sa.to_bytes(), f"mu_seq {sa.id}")
        if res.ok:
            self.events.emit("agent_hop", agent=sa.id, src=self.node_id, dst=DISTRIBUTOR)

    async def _host_agent(self, agent: MobileAgent) -> None:
        try:
            await run_agent(agent, self, self.policy)
        finally:
            self._present.pop(agent.key, None)

    # -- the platform offered to agents (Algorithm 2) ---------------------------------------------------
    def neighbours(self) -> Sequence[str]:
        return self.node.neighbours

    def distance_to(self, nodes: set[str]):
        return walk.hop_table(self.site).to(nodes)  # hops to robots only: R x N, not N x N

    async def try_book(self, agent: MobileAgent) -> bool:
        if not self.is_robot or self.resident is not None or self.state != agent.serves:
            return False
        if agent.serves.free:
            self._maybe_leave()  # a low battery is noticed before a new job, not during it
            if not self.accepting:
                return False  # a robot leaving the pool (or cut off) takes no new job
        elif time.monotonic() >= self.lease_until or not self._link_up():
            return False  # cut off from the site or from its robot: no task until it is back
        self.resident = agent  # reserved now: no other agent books the robot while we ask
        self._resident_fenced = None
        if self._returns_open and self._booked_here(agent, returns_open_ok=True):
            # The last agent's return is on its way: its answer comes sooner than a claim's would.
            with contextlib.suppress(asyncio.TimeoutError):
                await asyncio.wait_for(self._returns_answered.wait(), self.site.migration.ack_timeout_s)
        if self._booked_here(agent):
            self._beacon()
            return True
        t = self.transport
        claim = wire.encode(wire.Claim(self.node_id, agent.key, agent.job, agent.seq))
        answer = await t.ask(t.key(wire.JDIST_CLAIM), claim, timeout=self.site.migration.ack_timeout_s)
        verdict = wire.ClaimVerdict(ok=False)
        if answer.ok:
            try:
                verdict = wire.decode_reply(answer.payload, wire.ClaimVerdict, what="claim verdict")
            except TransportError as exc:
                log.warning("robot %s: %s", self.node_id, exc)
        if not verdict.ok:
            self.resident = None
            if verdict.stale:  # re-issued meanwhile: this copy must go
                self._fence_agent(agent.id, agent.inc, agent.epoch + 1)
            elif answer.outcome is not Outcome.ACKED:
                await asyncio.sleep(self.policy.spec.backoff_max_s)  # distributor away: no spin
            return False
        self._beacon()
        return True

    def _booked_here(self, agent: MobileAgent, *, returns_open_ok: bool = False) -> bool:
        """J_Dist released this copy to this robot under the current lease, and every return of
        this robot is answered, so J_Dist knows of no other copy that may run here unclaimed."""
        return (not agent.serves.free and not self.transport.guarded
                and (returns_open_ok or self._returns_open == 0)
                and bool(self._booking_token) and agent.booked_for == f"{self.node_id}@{self._booking_token}"
                and agent.inc == self._booking_inc and time.monotonic() < self.lease_until)

    async def commence_execution(self, agent: MobileAgent) -> dict[str, Any]:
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
                if i == 0 and agent.serves.free:
                    self._job_start_mv = float(await self.robot.battery_mv())
                result = await run_program(task.program, cast(RobotDriver, self.robot), duration_s=task.duration_s,
                                           time_scale=self.time_scale, params=params, release=release)
                await self.lease_ok()  # a task is done only if the lease held to its end
            except Fenced as exc:
                # Stopped since its lease ran out; the task ends where the robot stopped.
                held = self._lease_held_since or time.time()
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

    def _robot_clock(self) -> dict[str, float]:
        clock = getattr(self.driver, "clock_s", None)
        return {"robot_time_s": round(clock(), 4)} if clock else {}

    async def _release(self, agent: MobileAgent, resources: list[str]) -> None:
        """Relinquish hand-off resources mid-task; the robot waits until J_Dist has them."""
        payload = wire.encode(wire.Release(agent.id, agent.epoch, self.node_id, resources, agent.inc))
        res = await self._to_distributor(wire.JDIST_RELEASE, payload, f"release of {resources}")
        if res.delivery is Delivery.REFUSED:
            raise DriverError(self.node_id, f"release of {resources} refused: {res.reason}")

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
            if not outcome.get("ok") and not outcome.get("fenced") and self.site.on_task_failure == "hold":
                # Out of service now, before any agent books it: J_Dist holds its zone until cleared.
                self.draining = f"task {outcome.get('task')} failed: {outcome.get('reason')}"
            self.state = FREE
        if self.state.free:
            self._progress.pop(key, None)
            if self._job_start_mv is not None and self.driver is not None:
                mv = self.driver.battery_reading_mv()
                if mv is not None:
                    self.max_job_drain_mv = max(self.max_job_drain_mv, self._job_start_mv - mv)
                self._job_start_mv = None
        self.resident = None
        self._resident_fenced = None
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
        job, seq = self.state.job, self.state.seq
        if self.resident is not None or job is None or seq is None:
            return
        key = (job, seq)
        prog = self._progress.get(key)
        if prog is None:
            return
        nxt = next_task(prog["now"], prog["done"])
        if nxt == self.state.task:
            return
        self.state = RobotState(job, seq, nxt) if nxt else FREE
        if self.state.free:
            # Nothing left for this job here: say so, or J_Dist would wait for this robot.
            self._progress.pop(key, None)
            self._spawn(self._report_free(job, seq, prog))
        self._beacon()
        self._maybe_leave()

    async def _report_free(self, job: str, seq: int, prog: dict[str, Any]) -> None:
        payload = wire.encode(wire.Freed(job, seq, self.node_id, list(prog["now"]), self.stdb.version))
        res = await self._to_distributor(wire.JDIST_FREED, payload, f"report that {self.node_id} is free")
        if not res.ok:
            self.events.emit("host_error", node=self.node_id,
                             reason=f"the distributor refused the report that {job}.{seq} needs no more of "
                                    f"{self.node_id}: {res.reason}")

    async def migrate(self, agent: MobileAgent, dst: str) -> bool:
        agent.hop_seq += 1
        agent.hops += 1
        res = await hand_over(self.transport, self.transport.key(wire.node_inbox(dst)), agent.to_bytes(),
                              timeout=self.site.migration.ack_timeout_s, alive=self._node_alive(dst))
        if res.delivery is Delivery.ACKED:
            self._recent.append((agent.id, agent.inc, agent.epoch, dst, time.monotonic()))
            self.events.emit("agent_hop", agent=agent.id, src=self.node_id, dst=dst)
            return True
        if res.delivery is Delivery.IN_DOUBT:
            # The receiver died with the outcome unknown: it may hold a copy. Ours must not go
            # elsewhere; the distributor decides after the node's lease (re-issue, epoch + 1).
            self.events.emit("agent_in_doubt", agent=agent.id, job=agent.job, src=self.node_id, dst=dst,
                             epoch=agent.epoch, reason=res.reason)
            payload = wire.encode(wire.Doubt(agent.key, dst, self.node_id))
            self._spawn(self._to_distributor(wire.JDIST_DOUBT, payload, f"doubt about {agent.id}"))
            return True
        agent.hops -= 1
        log.debug("hop %s -> %s: %s (%s)", self.node_id, dst, res.delivery.value, res.reason)
        return False

    async def return_home(self, agent: MobileAgent) -> None:
        agent.hop_seq += 1
        agent.hops += 1
        self._returns_open += 1
        self._returns_answered.clear()
        try:
            res = await self._to_distributor(wire.JDIST_RETURN, agent.to_bytes(), f"agent {agent.id}")
        finally:
            self._returns_open -= 1
            if not self._returns_open:
                self._returns_answered.set()
        if res.delivery is Delivery.REFUSED:
            # The distributor will never take it (e.g. stale epoch): drop it loudly.
            self.events.emit("agent_rejected", node=DISTRIBUTOR, agent=agent.id, reason=res.reason)
            return
        self.events.emit("agent_hop", agent=agent.id, src=self.node_id, dst=DISTRIBUTOR)
