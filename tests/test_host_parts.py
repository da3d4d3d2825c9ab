"""Each part of the host alone, through its public methods: the standing orders and the
inbox, the lease keeper and the lease-gated driver, the pool and battery, the robot runtime
and its typed progress, the mu_seq courier, and ``migration.send_agent`` under them.

Parts that speak to the site do it over a real Zenoh router on 127.0.0.1; the robot is a
fake at the driver interface (the hardware edge), the event sink a recorder at the part's
boundary. Nothing sleeps for a fixed time: the tests wait on events and futures.
"""

from __future__ import annotations

import asyncio
import socket
import time
from typing import Any, AsyncIterator

import pytest

from drivers.base import LinkState, RobotDriver
from teop_hw import protocol as wire
from teop_hw import walk
from teop_hw.agent import AgentTask, MobileAgent
from teop_hw.errors import AgentRejected, Fenced
from teop_hw.host_courier import SequenceCourier
from teop_hw.host_inbox import Inbox, StandingOrders
from teop_hw.host_lease import LeaseGatedDriver, LeaseKeeper
from teop_hw.host_pool import FLOOR_MV, RobotPool
from teop_hw.host_runtime import Progress, RobotRuntime
from teop_hw.migration import ANSWERED, FENCE_MEMORY, Delivery, only, send_agent
from teop_hw.model import FREE, MigrationSpec, RobotState, Step
from teop_hw.sequence import Edit, SequenceAgent, StateTransitionDB
from teop_hw.transport import Outcome, Transport, open_session

from .conftest import chain_site

PREFIX = "teop/parts-test"


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


class Net:
    def __init__(self) -> None:
        self.endpoint = f"tcp/127.0.0.1:{_free_port()}"
        self.router: Any = None
        self.transports: list[Transport] = []

    async def open(self) -> Transport:
        t = await Transport.open(PREFIX, connect=[self.endpoint])
        self.transports.append(t)
        return t


@pytest.fixture
async def net() -> AsyncIterator[Net]:
    n = Net()
    n.router = await asyncio.to_thread(open_session, mode="router", listen=[n.endpoint])
    try:
        yield n
    finally:
        await asyncio.gather(*(t.close() for t in n.transports), return_exceptions=True)
        await asyncio.to_thread(n.router.close)


async def _served(t: Transport, key: str, timeout: float = 5.0) -> None:
    """Wait until a query on ``key`` finds a receiver (declarations propagate)."""
    end = time.monotonic() + timeout
    while (await t.ask(key, b"ping", timeout=1.0)).outcome is Outcome.NO_RECEIVER:
        assert time.monotonic() < end, f"nobody serves {key}"


class Recorder:
    """The event sink at a part's boundary: what the part logged, in order."""

    def __init__(self) -> None:
        self.records: list[dict[str, Any]] = []

    def emit(self, kind: str, **fields: Any) -> dict[str, Any]:
        rec = {"kind": kind, **fields}
        self.records.append(rec)
        return rec

    def kinds(self) -> list[str]:
        return [r["kind"] for r in self.records]


class FakeRobot(RobotDriver):
    """A robot at the driver interface: wheels, a battery reading, calls counted."""

    def __init__(self, robot_id: str = "R1", mv: float = 8000.0) -> None:
        super().__init__(robot_id)
        self.mv = mv
        self.calls: list[str] = []
        self.stopped = asyncio.Event()

    async def connect(self) -> None:
        self.calls.append("connect")

    async def close(self) -> None:
        self.calls.append("close")

    async def battery_mv(self) -> int:
        return int(self.mv)

    def battery_reading_mv(self) -> float | None:
        return self.mv

    def link_state(self) -> LinkState:
        return LinkState.OK

    async def set_wheel_speeds(self, left_pct: float, right_pct: float) -> None:
        self.calls.append(f"wheels {left_pct:g} {right_pct:g}")

    async def stop(self) -> None:
        self.calls.append("stop")
        self.stopped.set()


def _agent(aid: str = "J1:0:T1", *, job: str = "J1", task: str = "T1", serves: RobotState = FREE,
           plan: list[str] | None = None, epoch: int = 0, inc: str = "i1") -> MobileAgent:
    return MobileAgent(id=aid, site=PREFIX, job=job, seq=0,
                       tasks=[AgentTask(task, ("psi1",), (Step("sort"),), 0.01)],
                       serves=serves, sets=RobotState(job, 0, "T2"), epoch=epoch, inc=inc,
                       plan=list(plan or []))


def _orders(inc: str, version: int, *, cancelled: tuple[str, ...] = (), recalled: tuple[str, ...] = (),
            fenced: tuple[tuple[str, str, int], ...] = ()) -> wire.ControlState:
    return wire.decode(wire.encode({"version": version, "inc": inc, "cancelled": list(cancelled),
                                    "recalled": list(recalled), "fenced": [list(f) for f in fenced]}),
                       wire.ControlState, what="control state")


# -- standing orders ---------------------------------------------------------------------------------
def test_standing_orders_take_newer_versions_and_a_new_distributor_starts_afresh() -> None:
    fences: list[tuple[str, str, int]] = []
    orders = StandingOrders(on_fence=lambda a, i, e: fences.append((a, i, e)))
    assert orders.apply(_orders("d1", 3, cancelled=("J1",), recalled=("A2",), fenced=(("A3", "d1", 2),))) == {"J1"}
    assert orders.cancelled("J1") and orders.recalled("A2") and fences == [("A3", "d1", 2)]
    assert orders.apply(_orders("d1", 3, cancelled=("J1", "J9"))) == set()  # not newer: ignored
    assert not orders.cancelled("J9")
    assert orders.apply(_orders("d1", 4, cancelled=("J1", "J9"))) == {"J9"}  # only what is new
    assert orders.stale("d1", 5) and orders.stale("d2", 0) and not orders.stale("d1", 4)
    stale = _agent("A3", epoch=1, inc="d1")
    assert orders.fenced(stale) and not orders.fenced(_agent("A3", epoch=2, inc="d1"))
    orders.apply(_orders("d2", 0))  # restarted without its state: ids repeat, old cancels mean nothing
    assert not orders.cancelled("J1") and not orders.recalled("A2")
    assert orders.fenced(stale)  # a fence carries its incarnation: it stays
    for n in range(FENCE_MEMORY + 1):  # bounded: the oldest fence goes first
        orders.fence(f"B{n}", "d2", 1)
    assert orders.lowest_epoch("A3", "d1") == 0 and orders.lowest_epoch(f"B{FENCE_MEMORY}", "d2") == 1


# -- the inbox -----------------------------------------------------------------------------------------
async def test_the_inbox_takes_an_agent_once_and_refuses_stale_copies_and_a_closing_node() -> None:
    events, orders = Recorder(), StandingOrders()
    hosted: list[MobileAgent] = []
    carried: list[SequenceAgent] = []
    closing = False
    inbox = Inbox("X1", PREFIX, MigrationSpec(), orders, events,  # type: ignore[arg-type]
                  admit=lambda a: "node X1 is shutting down" if closing else "",
                  host=hosted.append, carry=carried.append)
    agent = _agent(epoch=2)
    agent.hop_seq = 1
    payload = agent.to_bytes()
    assert await inbox.on_inbox(payload, "") == wire.ACK
    assert await inbox.on_inbox(payload, "") == wire.ACK  # the sender's retry: acked, not run again
    assert [a.key for a in hosted] == [agent.key] and inbox.holds(agent.key)
    assert orders.lowest_epoch(agent.id, agent.inc) == 2  # taking epoch 2 makes lower ones stale
    older = _agent(epoch=1)
    with pytest.raises(AgentRejected, match="stale"):
        await inbox.on_inbox(older.to_bytes(), "")
    assert events.kinds() == ["agent_rejected"]
    custody = inbox.custody(hosted[0])
    assert custody.present == [(agent.id, agent.inc, 2, True)]
    inbox.handed_on(agent, "R2")
    inbox.left(agent)
    custody = inbox.custody(None)
    assert custody.present == [] and [r[:4] for r in custody.recent] == [(agent.id, agent.inc, 2, "R2")]
    closing = True
    other = _agent("J2:0:T1", job="J2")
    for _ in range(2):  # a refusal takes nothing: the retry is refused again, never acked
        with pytest.raises(AgentRejected, match="shutting down"):
            await inbox.on_inbox(other.to_bytes(), "")
    assert not inbox.holds(other.key)
    sa = SequenceAgent(id="mu_seq-v1-1", site=PREFIX, db=StateTransitionDB(), targets=["R1"], hop_seq=1)
    assert await inbox.on_inbox(sa.to_bytes(), "") == wire.ACK
    assert await inbox.on_inbox(sa.to_bytes(), "") == wire.ACK
    assert [s.id for s in carried] == ["mu_seq-v1-1"]


# -- send_agent ---------------------------------------------------------------------------------------
async def test_send_agent_counts_a_hop_per_receiver_and_takes_back_the_ones_that_did_not_take_it(net: Net) -> None:
    a, b = await net.open(), await net.open()
    got: list[MobileAgent] = []

    async def refuse(_payload: bytes, _key: str) -> bytes:
        raise AgentRejected("not here")

    async def take(payload: bytes, _key: str) -> bytes:
        got.append(MobileAgent.from_bytes(payload, site=PREFIX))
        return wire.ACK

    b.serve(b.key("n", "R"), refuse)
    b.serve(b.key("n", "S"), take)
    await _served(a, a.key("n", "R"))
    await _served(a, a.key("n", "S"))
    agent = _agent()
    skipped: list[tuple[str, Delivery]] = []
    order = ["Z", "R", "S"]  # Z: nobody there

    sent = await send_agent(a, agent, lambda tried: next((n for n in order if n not in tried), None),
                            lambda n: a.key("n", n), timeout=2.0,
                            skipped=lambda n, res: skipped.append((n, res.delivery)))
    assert sent.dst == "S" and sent.result is not None and sent.result.ok and not sent.in_doubt
    assert skipped == [("Z", Delivery.NO_RECEIVER), ("R", Delivery.REFUSED)]
    assert agent.hops == 1 and agent.hop_seq == 3  # a new hop id per receiver; one hop made
    assert [(g.hops, g.hop_seq) for g in got] == [(1, 3)]
    nowhere = _agent("J2:0:T1", job="J2")
    sent = await send_agent(a, nowhere, only("Z"), lambda n: a.key("n", n), timeout=2.0)
    assert sent.dst is None and nowhere.hops == 0 and nowhere.hop_seq == 1


async def test_send_agent_waits_for_an_absent_distributor_and_resends_the_same_hop(net: Net) -> None:
    a, b = await net.open(), await net.open()
    absent = asyncio.Event()
    got: list[bytes] = []

    async def take(payload: bytes, _key: str) -> bytes:
        got.append(payload)
        return wire.ACK

    agent = _agent()
    home = asyncio.ensure_future(send_agent(a, agent, only("jdist"), lambda _n: a.key("home"), timeout=2.0,
                                            ends=ANSWERED, wait=True,
                                            skipped=lambda _n, _res: absent.set()))
    await asyncio.wait_for(absent.wait(), 10)  # it found nobody and waits
    b.serve(b.key("home"), take)
    sent = await asyncio.wait_for(home, 20)
    assert sent.dst == "jdist" and sent.result is not None and sent.result.ok
    assert agent.hops == 1 and agent.hop_seq == 1  # the same hop, sent again, counted once
    assert MobileAgent.from_bytes(got[0], site=PREFIX).hop_seq == 1

    async def refuse(_payload: bytes, _key: str) -> bytes:
        raise AgentRejected("stale epoch")

    b.serve(b.key("strict"), refuse)
    await _served(a, a.key("strict"))
    sent = await send_agent(a, agent, only("jdist"), lambda _n: a.key("strict"), timeout=2.0,
                            ends=ANSWERED, wait=True)
    assert sent.result is not None and sent.result.delivery is Delivery.REFUSED  # its word ends it


async def test_send_agent_in_rounds_counts_only_the_hop_that_was_taken(net: Net) -> None:
    """Two entries, both away: rounds go on (as J_Dist releasing an agent never drops it)
    until one comes up; each entry keeps its hop id across rounds, one hop is counted."""
    a, b = await net.open(), await net.open()
    rounds = asyncio.Event()
    skipped: list[str] = []

    def skip(dst: str, _res: object) -> None:
        skipped.append(dst)
        if len(skipped) >= 4:  # both were tried twice
            rounds.set()

    async def take(_payload: bytes, _key: str) -> bytes:
        return wire.ACK

    agent = _agent()
    order = ["E1", "E2"]
    sending = asyncio.ensure_future(send_agent(a, agent, lambda tried: next((n for n in order if n not in tried), None),
                                               lambda n: a.key("e", n), timeout=2.0, wait=True, skipped=skip))
    await asyncio.wait_for(rounds.wait(), 20)
    b.serve(b.key("e", "E2"), take)
    sent = await asyncio.wait_for(sending, 20)
    assert sent.dst == "E2" and skipped[:4] == ["E1", "E2", "E1", "E2"]
    assert agent.hops == 1 and agent.hop_seq == 2


async def test_send_agent_stops_at_a_receiver_that_died_with_the_outcome_unknown(net: Net) -> None:
    a, b = await net.open(), await net.open()
    asks: list[bytes] = []

    async def hang(payload: bytes, _key: str) -> bytes:
        asks.append(payload)
        await asyncio.Event().wait()  # never answers: the outcome stays unknown
        return wire.ACK

    b.serve(b.key("n", "D"), hang)
    await _served(a, a.key("n", "D"))  # its "ping" hangs too: an unknown outcome, so a receiver is there
    agent = _agent()
    asked = 0

    def alive() -> bool:
        nonlocal asked
        asked += 1
        return asked == 1  # up when the hand-over starts, its token gone after the timeout

    sent = await send_agent(a, agent, lambda tried: None if tried else "D", lambda n: a.key("n", n),
                            timeout=0.3, alive_of=lambda _n: alive)
    assert len(asks) == 2  # the ping, and the one hand-over (not retried after the receiver died)
    assert sent.dst == "D" and sent.in_doubt  # no other neighbour is tried: the copy may run there
    assert agent.hops == 1


# -- the lease keeper and the gated driver --------------------------------------------------------------
async def test_the_lease_keeper_renews_records_the_booking_and_holds_a_lapsed_robot(net: Net) -> None:
    host, jdist = await net.open(), await net.open()
    grants = [wire.LeaseGrant(ok=True, inc="d1", control_version=4, token="tok1")]

    async def lease(payload: bytes, _key: str) -> bytes:
        asked = wire.decode(payload, wire.Lease, what="lease")
        assert asked.robot == "R1"
        return wire.encode(grants[-1])

    jdist.serve(jdist.key(wire.JDIST_LEASE), lease)
    await _served(host, host.key(wire.JDIST_LEASE))
    robot, events = FakeRobot(), Recorder()
    resident: list[str] = []
    keeper = LeaseKeeper(host, "R1", MigrationSpec(lease_s=5.0), events,  # type: ignore[arg-type]
                         stop_robot=robot.stop, resident=lambda: resident[0] if resident else None)
    state = wire.Lease("R1", None, None, True)
    assert not keeper.valid()
    grant = await keeper.renew(state)
    assert grant is not None and grant.control_version == 4 and keeper.valid()
    assert keeper.booked("R1@tok1", "d1") and not keeper.booked("R1@tok0", "d1")
    assert not keeper.booked("R1@tok1", "d0")  # another distributor's booking

    keeper.until = time.monotonic() - 1  # the lease ran out (renewals did not come)
    held = asyncio.ensure_future(keeper.hold())
    await asyncio.wait_for(robot.stopped.wait(), 5)  # the first call stops the motors
    assert not held.done() and keeper.held_since is not None
    assert await keeper.renew(state) is not None
    await asyncio.wait_for(held, 5)
    assert events.kinds() == ["lease_expired", "lease_renewed"] and keeper.held_since is None

    resident.append("J1:0:T2")
    grants.append(wire.LeaseGrant(ok=True, lost=True, inc="d1", token="tok2"))
    await keeper.renew(state)  # J_Dist gave up on the robot meanwhile: its agent was re-issued
    with pytest.raises(Fenced, match="lost"):
        await keeper.hold()
    keeper.unfence()
    await keeper.hold()


async def test_the_gated_driver_waits_for_the_lease_and_stops_a_fenced_task() -> None:
    robot, events = FakeRobot(), Recorder()
    keeper = LeaseKeeper(None, "R1", MigrationSpec(), events,  # type: ignore[arg-type]
                         stop_robot=robot.stop, resident=lambda: None)
    gated = LeaseGatedDriver(robot, keeper)
    keeper.until = time.monotonic() + 60
    await gated.set_wheel_speeds(50, 40)
    assert robot.calls == ["wheels 50 40"] and gated.robot_id == "R1" and gated.battery_reading_mv() == 8000
    assert gated.own_clock is robot.own_clock and gated.control_period_s == robot.control_period_s
    keeper.fence("agent J1:0:T1 was re-issued with epoch 1")
    with pytest.raises(Fenced, match="re-issued"):
        await gated.set_wheel_speeds(50, 50)
    assert robot.calls == ["wheels 50 40"]  # the fenced call never reached the robot
    with pytest.raises(Exception, match="cannot see colours"):  # what the driver cannot do, it says
        keeper.unfence()
        await gated.floor_colour()


# -- the pool and battery ------------------------------------------------------------------------------
async def test_the_pool_declares_its_token_learns_the_threshold_and_leaves_when_low(net: Net) -> None:
    site = chain_site(robots=2, jobs=1)
    node = site.nodes["R1"]
    t, watcher = await net.open(), await net.open()
    robot, events = FakeRobot(), Recorder()
    idle = True
    changes: list[bool] = []
    pool = RobotPool(t, node, events, robot, idle=lambda: idle,  # type: ignore[arg-type]
                     changed=lambda: changes.append(pool.in_pool))
    key = watcher.key(wire.alive_robot("R1"))
    assert pool.join("started") and not pool.join("again")
    end = time.monotonic() + 5
    while not await watcher.alive(key, timeout=0.5):  # the token reaches the other session
        assert time.monotonic() < end, "the pool token never appeared"
    assert pool.threshold_mv() == 0.0 and not pool.battery_low()
    pool.job_started(8000.0)
    robot.mv = 7200.0
    pool.job_ended()
    assert pool.max_job_drain_mv == 800.0 and pool.threshold_mv() == FLOOR_MV + 1000.0
    robot.mv = 6400.0
    idle = False
    pool.maybe_leave()  # busy: a low battery is acted on once the robot is free
    assert pool.in_pool
    idle = True
    pool.maybe_leave()
    assert not pool.in_pool and pool.draining == "battery"
    assert pool.condition()["out"] == "battery" and pool.condition()["battery_mv"] == 6400.0
    assert changes == [True, False]
    assert [(r["kind"], r["reason"]) for r in events.records] == [("robot_joined", "started"),
                                                                  ("robot_left", "battery")]


# -- the robot runtime -----------------------------------------------------------------------------
def test_the_runtime_keeps_a_typed_progress_per_job_and_applies_new_edits_once() -> None:
    site = chain_site(robots=2, jobs=1)
    events, orders, stdb = Recorder(), StandingOrders(), StateTransitionDB()
    keeper = LeaseKeeper(None, "R1", site.migration, events,  # type: ignore[arg-type]
                         stop_robot=FakeRobot().stop, resident=lambda: None)
    beacons: list[RobotState] = []
    spawned: list[Any] = []
    runtime = RobotRuntime(None, site, site.nodes["R1"], events, stdb=stdb,  # type: ignore[arg-type]
                           orders=orders, lease=keeper, robot=None, pool=None, time_scale=1.0,
                           beacon=lambda: beacons.append(runtime.state), spawn=spawned.append)
    agent = _agent(plan=["T1", "T2", "T3"])
    runtime.resident = agent
    outcome: dict[str, Any] = {"ok": True}
    runtime.update_state(agent, outcome)
    assert runtime.state == RobotState("J1", 0, "T2") and runtime.resident is None
    assert runtime.progress[("J1", 0)] == Progress(["T1", "T2", "T3"], {"T1"}, 0)
    assert outcome["next"] == "T2" and outcome["now"] == ["T1", "T2", "T3"]
    stdb.update(1, [(1, Edit("delete", "T2"))])
    runtime.adopt(0)  # the robot waits for T2, which is gone: it moves on to T3
    assert runtime.progress[("J1", 0)] == Progress(["T1", "T3"], {"T1"}, 1)
    assert runtime.state == RobotState("J1", 0, "T3") and beacons[-1] == runtime.state
    runtime.adopt(1)  # the same version again changes nothing (edits are not idempotent)
    assert runtime.progress[("J1", 0)].now == ["T1", "T3"]
    stdb.update(2, [(1, Edit("delete", "T2")), (2, Edit("delete", "T3"))])
    runtime.adopt(1)  # nothing left of the job here: free, and J_Dist is told
    assert runtime.state == FREE and ("J1", 0) not in runtime.progress
    assert [c.__qualname__ for c in spawned] == ["RobotRuntime._report_free"]
    for c in spawned:
        c.close()
    failed = _agent("J2:0:T1", job="J2", plan=["T1"])
    runtime.resident = failed
    runtime.update_state(failed, {"ok": False, "reason": "motor"})
    assert runtime.state == FREE and not runtime.progress
    runtime.restart(RobotState("J2", 0, "T1"), {"T0"})
    assert runtime.progress[("J2", 0)] == Progress([], {"T0"})


# -- the mu_seq courier -----------------------------------------------------------------------------
async def test_the_courier_updates_the_database_and_heads_for_the_nearest_robot_left(net: Net) -> None:
    site = chain_site(robots=3, jobs=1)  # a ring R1 - R2 - R3 - X1
    here, there = await net.open(), await net.open()
    got: asyncio.Queue[SequenceAgent] = asyncio.Queue()
    homes: asyncio.Queue[SequenceAgent] = asyncio.Queue()
    refuse = False

    async def inbox(payload: bytes, _key: str) -> bytes:
        if refuse:
            raise AgentRejected("node R2 is shutting down")
        msg = wire.decode_inbox(payload)
        assert isinstance(msg, wire.SequenceWire)
        got.put_nowait(wire.sequence_agent_of(msg, site=PREFIX))
        return wire.ACK

    async def home(payload: bytes, _key: str) -> bytes:
        msg = wire.decode_inbox(payload)
        assert isinstance(msg, wire.SequenceWire)
        homes.put_nowait(wire.sequence_agent_of(msg, site=PREFIX))
        return wire.ACK

    there.serve(there.key(wire.node_inbox("R2")), inbox)
    there.serve(there.key(wire.JDIST_RETURN), home)
    await _served(here, here.key(wire.JDIST_RETURN))
    events = Recorder()
    adopted: list[int] = []
    courier = SequenceCourier(here, site, "R1", site.nodes["R1"].neighbours, events,  # type: ignore[arg-type]
                              robot=True, adopt=adopted.append, alive_of=lambda _n: lambda: True)
    assert walk.nearest(site, site.nodes["R1"].neighbours, {"R3"}) == "R2"
    db = StateTransitionDB(1, [(1, Edit("delete", "T2"))])
    sa = SequenceAgent(id="mu_seq-v1-1", site=PREFIX, db=db, targets=["R1", "R3"], released_ts=time.time())
    await courier.carry(sa)
    assert courier.stdb.version == 1 and adopted == [0]
    moved = await asyncio.wait_for(got.get(), 10)
    assert moved.updated == ["R1"] and moved.hops == 1 and moved.visits == {"R1": 0}
    assert [(r["kind"], r.get("dst")) for r in events.records] == [("sequence_updated", None), ("agent_hop", "R2")]

    refuse = True  # R2 refuses and X1 has no host: report home what was reached
    again = SequenceAgent(id="mu_seq-v1-2", site=PREFIX, db=db, targets=["R3"], released_ts=time.time())
    await courier.carry(again)
    back = await asyncio.wait_for(homes.get(), 10)
    assert back.missed == ["R3"] and back.hops == 0 and back.hop_seq == 3  # both hops tried taken back
    assert events.records[-1]["dst"] == "jdist"


def test_one_hop_table_answers_every_which_neighbour_next() -> None:
    site = chain_site(robots=3, jobs=1, relays=2)  # R1 R2 R3 X1 X2 on a ring
    table = walk.hop_table(site)
    assert walk.distance(site, {"R3"})("R1") == table.hops("R1", "R3") == 2
    assert walk.by_distance(site, ["X2", "X1", "R2"], {"R3"}) == ["X1", "R2", "X2"]
    assert walk.nearest(site, ["X2", "X1"], {"R1", "R3"}) == "X2"  # ties: the first given
    assert walk.distance(site, {"nowhere"})("R1") == walk.FAR
