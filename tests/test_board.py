"""What the hosts of one process share (the beacon board, the event sink), and what wakes an
agent waiting on the board."""

from __future__ import annotations

import asyncio
from pathlib import Path

from teop_hw import protocol as wire
from teop_hw import walk
from teop_hw.bench_central import build_site, emulation_site_dict, pipeline_jobs
from teop_hw.host import StateBoard
from teop_hw.host_board import BeaconBoard
from teop_hw.memory_transport import MemoryNetwork
from teop_hw.model import FREE, RobotState
from teop_hw.runner import SiteRun

from .waits import until


def test_a_waiter_for_the_booked_robot_wakes_when_a_robot_takes_its_job() -> None:
    async def scenario() -> tuple[bool, bool, bool]:
        board = StateBoard()
        t2 = RobotState("J1", 0, "T2")
        other = asyncio.ensure_future(board.wait_for(RobotState("J9", 0, "T2"), 1.0, booked=True))
        mine = asyncio.ensure_future(board.wait_for(t2, 1.0, booked=True))
        plain = asyncio.ensure_future(board.wait_for(t2, 0.2))  # no booked: only a match wakes it
        await asyncio.sleep(0)  # a yield, not a wait: the three waiters register first
        board.update("R1", FREE, True, True, working=RobotState("J1", 0, "T1"))  # R1 runs J1's T1
        woke = await asyncio.wait_for(mine, 0.5)
        assert board.booked_for("J1", 0) == {"R1"} and board.matches(t2) == set()
        board.update("R1", t2, False, True)  # T1 done: R1 now waits for T2 of J1
        return woke, await plain, not other.done()

    assert asyncio.run(scenario()) == (True, True, True)


def test_agents_wait_at_the_booked_robot_and_leave_the_distributor_toward_it(tmp_path: Path) -> None:
    """Guided: a job's later agents walk to the robot that took the job while it runs the
    first task (not after it), and once J_Dist knows that robot it sends them out on its side."""
    site = build_site(emulation_site_dict(100, 3, policy="guided"), tmp_path)
    table = walk.hop_table(site)

    async def run() -> list[dict]:
        async with SiteRun(site, events_path=None, time_scale=0.05) as r:
            boards = {id(r.host(n).board) for n in site.nodes}
            assert len(boards) == 1  # one board for the process's hosts, not one per host
            assert len({id(r.host(n).events) for n in site.nodes}) == 1  # and one event sink
            ids = set(r.distributor.submit(pipeline_jobs(3, 2, "b")))
            assert await r.log.wait_finished(ids, timeout=60)
            await r.log.settle(quiet_s=0.1, max_s=1.0)
            return list(r.log.records)

    recs = asyncio.run(run())
    starts = {(r["job"], r["task"]): r for r in recs if r["kind"] == "task_start"}
    ends = {(r["job"], r["task"]): r for r in recs if r["kind"] == "task_end"}
    assert len(ends) == 6 and all(r["ok"] for r in ends.values())
    released = {r["agent"]: r["ts"] for r in recs if r["kind"] == "agent_released"}
    toward = early = 0
    for job in ("Jb.1", "Jb.2"):
        robot = starts[(job, "T1")]["robot"]
        assert all(starts[(job, t)]["robot"] == robot for t in ("T2", "T3"))
        for task in ("T2", "T3"):
            aid = starts[(job, task)]["agent"]
            hops = [r for r in recs if r["kind"] == "agent_hop" and r["agent"] == aid]
            # a hop is recorded by its sender once acked, which can be after the robot started it
            arrived = [h["ts"] for h in hops if h["dst"] == robot and h["ts"] <= ends[(job, task)]["ts"]]
            assert arrived, (job, task, hops)
            if released[aid] < starts[(job, "T1")]["ts"]:  # out before the robot was known
                assert min(arrived) < ends[(job, "T1")]["ts"], (job, task, hops)
                early += 1
            first = hops[0]
            claimed = starts[(job, "T1")]["ts"]
            if first["src"] == "jdist" and first["ts"] > claimed:  # released once the robot was known
                best = min(table.hops(n, robot) for n in site.distributor_neighbours)
                assert table.hops(first["dst"], robot) == best
                toward += 1
    assert early >= 2  # Jb.1's T2 and T3 go out with its T1
    assert toward >= 1  # Jb.2's agents wait for Jb.1's resources, so at least one left late


def test_the_hosts_records_reach_the_log_once_through_one_stream_per_process(tmp_path: Path) -> None:
    site = build_site(emulation_site_dict(30, 3), tmp_path)

    async def run() -> list[dict]:
        async with SiteRun(site, events_path=None, time_scale=0.05) as r:
            ids = set(r.distributor.submit(pipeline_jobs(3, 3, "s")))
            assert await r.log.wait_finished(ids, timeout=60)
            await r.log.settle(quiet_s=0.1, max_s=1.0)
            return list(r.log.records)

    recs = asyncio.run(run())
    hosts = [r for r in recs if r["kind"] in ("task_start", "task_end") or
             (r["kind"] == "agent_hop" and r["src"] != "jdist")]
    assert len([r for r in hosts if r["kind"] == "task_end"]) == 9
    assert {r["id"].rsplit("/", 2)[0] for r in hosts} == {"hosts"}  # one stream for the process
    ids = [r["id"] for r in recs]
    assert len(ids) == len(set(ids))  # and every record once


def test_a_board_that_missed_an_idle_robots_beacon_asks_the_robot() -> None:
    """An idle robot beacons once: a board whose process missed that beacon (lost on the wire,
    or its subscription not yet at the router) learns the robot's state from its token coming,
    by asking the robot; without it, agents waiting there would never hear of a free robot."""
    async def scenario() -> set[str]:
        net = MemoryNetwork(seed=3)
        gateway, robot = await net.open("teop/t"), await net.open("teop/t")
        board = BeaconBoard.of(gateway)
        await board.join("gateway", robot=False)  # before the robot's host starts: nothing to gather
        net.fault(robot.key(wire.state("R1")), lose_samples=1.0)  # its one beacon is lost
        beacon = wire.encode(wire.Beacon("R1", wire.state_wire(FREE), False, True))

        async def on_state(_payload: bytes, _key: str) -> bytes:
            return beacon

        robot.serve(robot.key(wire.state("R1")), on_state)
        robot.publish(robot.key(wire.state("R1")), beacon)
        robot.declare_token(robot.key(wire.alive_node("R1")))
        try:
            return set(await until(lambda: board.matches(FREE), 5.0, "R1 on the board"))
        finally:
            await board.leave("gateway")
            await robot.close()

    assert asyncio.run(scenario()) == {"R1"}
