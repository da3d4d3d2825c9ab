"""A lost robot holds its ground (issue 17), at the seams in one process: the zones a robot
lost mid-task may still stand in stay held until it comes back and carries on, or an
operator clears it and chooses what becomes of the task; the checker's invariant 9.

The same on real processes (kill -9, SIGSTOP, a cut link) is in tests/faults/."""

from __future__ import annotations

import asyncio
import dataclasses
import json

import pytest

from teop_hw.checker import check_records
from teop_hw.errors import MigrationError
from teop_hw.model import Site
from teop_hw.runner import SiteRun

from .conftest import chain_site, kinds
from .test_checker import Log, _violations
from .test_safety import _crash, _first

FAST = {"migration": {"ack_timeout_s": 0.5, "lease_s": 1.0, "safety_delay_s": 0.5}}


def _site(*, idempotent: bool, robots: int = 3, jobs: int = 4, seconds: float = 0.4) -> Site:
    site = chain_site(robots=robots, jobs=jobs, tasks=3, seconds=seconds, extra=FAST)  # psi are zones
    return dataclasses.replace(site, tasks={k: dataclasses.replace(t, idempotent=idempotent)
                                            for k, t in site.tasks.items()})


async def _order(run: SiteRun, **d) -> dict:
    t = run.distributor.transport
    return json.loads(await t.request(t.key("jdist", "control"), json.dumps(d).encode(), timeout=10.0))


def _intruders(records: list[dict], robot: str, zones: set[str], after: float, before: float) -> list[dict]:
    return [r for r in records if r["kind"] == "task_start" and r["robot"] != robot
            and after < r["ts"] < before and zones & set(r["resources"])]


async def _lost_mid_t2(run: SiteRun, site: Site) -> tuple[dict, dict]:
    run.distributor.submit(site.jobs)
    start = await _first(run, lambda r: r["kind"] == "task_start" and r["task"] == "T2" and r["robot"] != "R1")
    await _crash(run, start["robot"])
    held = await _first(run, lambda r: r["kind"] == "resources_held" and r.get("cause") == "lost", timeout=10)
    return start, held


async def test_a_robot_lost_mid_task_keeps_its_zone_until_the_operator_clears_it_and_fails_the_job():
    site = _site(idempotent=False)
    async with SiteRun(site, events_path=None) as run:
        start, held = await _lost_mid_t2(run, site)
        victim = start["robot"]
        assert held["robot"] == victim and held["job"] == start["job"] and held["resources"] == ["psi2"]
        status = run.distributor.status()
        (hold,) = status["on_hold"][victim]
        assert hold["cause"] == "lost" and hold["task"] == "T2" and hold["since"] <= held["ts"]
        assert victim in status["lost_robots"]
        await asyncio.sleep(2.0)  # the behaviour under test: the others go on around the held zone
        recs = list(run.log.records)
        assert not _intruders(recs, victim, {"psi2"}, start["ts"], 1e18), "psi2 given away while held"
        assert not kinds(recs, "job_failed"), "a lost robot fails no job by itself"
        with pytest.raises(MigrationError, match="not idempotent"):
            await _order(run, op="clear", robot=victim, then="rerun")  # refused, nothing changed
        assert run.distributor.book.holds[victim]
        reply = await _order(run, op="clear", robot=victim, then="fail", by="test")
        assert "its job failed" in reply["applied"] and reply["released"] == ["psi2"]
        assert await run.log.wait_finished({j.id for j in site.jobs}, timeout=30)
        await run.log.settle()
        recs = list(run.log.records)
    (failed,) = kinds(recs, "job_failed")
    assert failed["job"] == start["job"] and "chose to fail" in failed["reason"]
    assert len(kinds(recs, "job_done")) == len(site.jobs) - 1
    (cleared,) = kinds(recs, "resources_cleared")
    assert cleared["then"] == "fail" and cleared["by"] == "test"
    report = check_records(recs)
    assert report.ok, report.violations


async def test_clear_then_rerun_runs_an_idempotent_task_again_on_another_robot():
    site = _site(idempotent=True)
    async with SiteRun(site, events_path=None) as run:
        start, held = await _lost_mid_t2(run, site)
        victim = start["robot"]
        await asyncio.sleep(0.5)  # the behaviour under test: no re-run meanwhile
        assert not [r for r in run.log.records if r["kind"] == "task_start" and r.get("rerun")], \
            "re-run before the operator cleared the zone"
        await _order(run, op="clear", robot=victim, then="rerun")
        assert await run.log.wait_finished({j.id for j in site.jobs}, timeout=30)
        await run.log.settle()
        recs = list(run.log.records)
    assert {r["job"] for r in kinds(recs, "job_done")} == {j.id for j in site.jobs}
    (rerun,) = [r for r in kinds(recs, "task_start") if r.get("rerun")]
    assert rerun["robot"] != victim and rerun["job"] == start["job"] and rerun["task"] == "T2"
    cleared = next(r for r in recs if r["kind"] == "resources_cleared")
    assert rerun["ts"] > cleared["ts"]
    report = check_records(recs)
    assert report.ok, report.violations


async def test_a_robot_cut_off_past_its_lease_comes_back_and_carries_on():
    """The host stops renewing its lease (cut off) mid-task for longer than lease + safety:
    J_Dist declares it lost and holds its zone; when the renewals come again, before anyone
    cleared it, it resumes the same task: nothing re-run, no job failed, the checker clean."""
    site = _site(idempotent=False, seconds=1.5)
    async with SiteRun(site, events_path=None) as run:
        run.distributor.submit(site.jobs)
        start = await _first(run, lambda r: r["kind"] == "task_start" and r["task"] == "T2")
        host = run.host(start["robot"])
        host.cut_lease()
        held = await _first(run, lambda r: r["kind"] == "resources_held" and r.get("cause") == "lost", timeout=10)
        await asyncio.sleep(1.0)  # the fault's length: a second without leases
        host.resume_lease()  # the link is back
        back = await _first(run, lambda r: r["kind"] == "robot_resumed", timeout=10)
        assert back["robot"] == start["robot"] and back["agent"] == held["agent"]
        assert await run.log.wait_finished({j.id for j in site.jobs}, timeout=40)
        await run.log.settle()
        recs = list(run.log.records)
    assert {r["job"] for r in kinds(recs, "job_done")} == {j.id for j in site.jobs}
    assert not [r for r in kinds(recs, "task_start") if r.get("rerun")]
    assert not _intruders(recs, start["robot"], set(held["resources"]), start["ts"], back["ts"])
    assert kinds(recs, "lease_expired"), "the robot must have stopped once its lease ran out"
    report = check_records(recs)
    assert report.ok, report.violations


async def test_a_robot_lost_with_its_next_agent_booked_holds_what_that_agent_holds():
    """Between tasks, with T2's agent booked for it (it may have started it unclaimed): the
    booked copy's zone is held, marked as perhaps not started."""
    site = chain_site(robots=2, jobs=1, tasks=2, seconds=2.0)
    async with SiteRun(site, events_path=None) as run:
        jd = run.distributor
        jd.submit(site.jobs)
        start = await _first(run, lambda r: r["kind"] == "task_start")
        robot = start["robot"]
        t2 = next(a for a in jd.book.jobs["J1"].agents.values() if a.task_ids == ["T2"])
        assert t2.id in jd.book.jobs["J1"].out and jd.book.ledger.holder("psi2") == t2.id  # released ahead
        jd.recovery.resident.pop(robot, None)  # as if T1 had come home and T2 not yet claimed
        jd.recovery.book_for(t2, robot)
        jd.recovery.robot_lost(robot, "test")
        held = await _first(run, lambda r: r["kind"] == "resources_held")
        lost = await _first(run, lambda r: r["kind"] == "robot_lost")
    assert held["agent"] == "J1:0:T2" and held["started"] is False and held["resources"] == ["psi2"]
    assert "may have started it, or not" in held["reason"]
    assert lost["started"] is False
    assert not kinds(list(run.log.records), "job_failed")


async def test_agents_of_a_robot_whose_host_is_gone_do_not_walk():
    """kill -9 of a robot's host between tasks (seam: its transport closes): until the loss is
    decided the agents booked for its sequence wait at J_Dist or dwell, never walk to it and
    back (the issue saw up to 980 hops a second by one agent)."""
    site = chain_site(robots=3, jobs=3, tasks=4, seconds=0.3, extra=FAST | {"migration": {
        "ack_timeout_s": 0.5, "lease_s": 2.0, "safety_delay_s": 1.0, "policy": "guided"}})
    async with SiteRun(site, events_path=None) as run:
        run.distributor.submit(site.jobs)
        end = await _first(run, lambda r: r["kind"] == "task_end" and r["task"] == "T1" and r["robot"] != "R1")
        await _crash(run, end["robot"])
        t_kill = asyncio.get_running_loop().time()
        lost = await _first(run, lambda r: r["kind"] == "robot_lost", timeout=10)
        assert asyncio.get_running_loop().time() - t_kill < 5
        recs = [r for r in run.log.records if r["kind"] == "agent_hop" and end["ts"] < r["ts"] < lost["ts"]]
    per_agent: dict[str, int] = {}
    for r in recs:
        if r["agent"].startswith(end["job"] + ":"):
            per_agent[r["agent"]] = per_agent.get(r["agent"], 0) + 1
    span = lost["ts"] - end["ts"]
    worst = max(per_agent.values(), default=0) / span
    assert worst <= 3.0, f"agents of {end['job']} walked while its robot was down: {per_agent} in {span:.1f} s"


# -- the checker's invariant 9 ---------------------------------------------------------------------

def _lost_mid_task_log(*, data_locks: list[str] | None = None, cleared: bool = False,
                       own_end: bool = False) -> list[dict]:
    log = Log()
    log.job("J1", ["T1"])
    log.job("J2", ["T1"])
    log.release("J1:0:T1", ["zone"], ts=0.9)
    log.add("task_start", ts=1.0, robot="R1", job="J1", task="T1", agent="J1:0:T1", resources=["zone"],
            seq=0, epoch=0)
    extra = {"data_locks": data_locks} if data_locks is not None else {}
    log.add("robot_lost", ts=5.0, robot="R1", reason="no lease renewal", agent="J1:0:T1", **extra)
    if own_end:
        log.add("task_end", ts=5.5, robot="R1", job="J1", task="T1", agent="J1:0:T1", resources=["zone"],
                seq=0, epoch=0, ok=True)
    if cleared:
        log.add("resources_cleared", ts=5.5, robot="R1", resources=["zone"], by="op")
    log.add("agent_fenced", ts=5.6, agent="J1:0:T1", job="J1", epoch=0, resources=["zone"], reason="lost")
    log.release("J2:0:T1", ["zone"], ts=5.7)
    log.add("task_start", ts=5.8, robot="R2", job="J2", task="T1", agent="J2:0:T1", resources=["zone"],
            seq=0, epoch=0)
    log.add("task_end", ts=6.0, robot="R2", job="J2", task="T1", agent="J2:0:T1", resources=["zone"],
            seq=0, epoch=0, ok=True)
    log.ret("J2:0:T1", ["zone"], ts=6.01)
    log.add("job_done", ts=6.1, job="J2")
    log.add("job_failed", ts=6.1, job="J1", reason="lost")
    return log.recs


def test_the_checker_refuses_a_zone_entered_while_a_lost_robot_may_stand_in_it():
    v = [x for x in _violations(_lost_mid_task_log()) if x.startswith("invariant 9")]
    assert len(v) == 1 and "R2 starts T1 of J2 in zone, where R1" in v[0], v


def test_the_checker_accepts_the_zone_once_cleared_ended_or_a_data_lock():
    for log in (_lost_mid_task_log(cleared=True), _lost_mid_task_log(own_end=True),
                _lost_mid_task_log(data_locks=["zone"])):
        assert not [x for x in _violations(log) if x.startswith("invariant 9")]


def test_the_checker_holds_a_booked_copys_zone_after_resources_held_lost():
    log = Log()
    log.job("J1", ["T1", "T2"])
    log.job("J2", ["T2"])
    log.release("J1:0:T2", ["zone"], ts=1.0)
    log.add("robot_lost", ts=4.0, robot="R1", reason="no lease renewal", agent="J1:0:T2")
    log.add("resources_held", ts=4.0, robot="R1", job="J1", agent="J1:0:T2", resources=["zone"],
            reason="lost with T2 booked", cause="lost", started=False)
    log.add("task_start", ts=5.0, robot="R2", job="J2", task="T2", agent="J2:0:T2", resources=["zone"],
            seq=0, epoch=0)
    assert [x for x in _violations(log.recs) if x.startswith("invariant 9")]


def test_the_checker_ends_the_ground_when_the_lost_robots_agent_comes_home():
    """The robot ended its task while cut off (its task_end is dated before the loss): its
    agent's return, after it came back, gives the zone back."""
    log = Log()
    log.job("J1", ["T1"])
    log.job("J2", ["T1"])
    log.release("J1:0:T1", ["zone"], ts=0.9)
    log.add("task_start", ts=1.0, robot="R1", job="J1", task="T1", agent="J1:0:T1", resources=["zone"],
            seq=0, epoch=0)
    log.add("task_end", ts=1.5, robot="R1", job="J1", task="T1", agent="J1:0:T1", resources=["zone"],
            seq=0, epoch=0, ok=True)
    log.add("robot_lost", ts=5.0, robot="R1", reason="no lease renewal", agent="J1:0:T1")
    log.add("resources_held", ts=5.0, robot="R1", job="J1", agent="J1:0:T1", resources=["zone"],
            reason="lost", cause="lost")
    log.add("robot_resumed", ts=8.0, robot="R1", job="J1", agent="J1:0:T1")
    early = [dict(r) for r in log.recs]
    log.ret("J1:0:T1", ["zone"], ts=8.1)
    log.add("job_done", ts=8.2, job="J1")
    for recs, t in ((log.recs, 8.3), (early, 7.0)):
        recs = [dict(r) for r in recs]
        recs.append({"ts": t - 0.1, "kind": "agent_released", "agent": "J2:0:T1", "job": "J2", "tasks": [],
                     "resources": ["zone"], "epoch": 0})
        recs.append({"ts": t, "kind": "task_start", "robot": "R2", "job": "J2", "task": "T1", "agent": "J2:0:T1",
                     "resources": ["zone"], "seq": 0, "epoch": 0})
        nine = [x for x in _violations(recs) if x.startswith("invariant 9")]
        assert bool(nine) == (t < 8.1), (t, nine)


def test_a_lost_robot_that_says_it_left_a_hand_off_spot_lets_it_go():
    """Seen in the drills (cut:6 at T5): a robot cut off right after it drove past a release
    mark; its release reaches J_Dist once the link is back, before its lease renewal. The spot
    goes to the next robot; the zones it still stands in stay held."""
    log = Log()
    log.job("J1", ["T5"])
    log.job("J2", ["T4"])
    log.release("J1:0:T5", ["lane", "corner"], ts=0.9)
    log.add("robot_lost", ts=5.0, robot="R1", reason="no lease renewal", agent="J1:0:T5", started=False)
    log.add("resources_held", ts=5.0, robot="R1", job="J1", agent="J1:0:T5", resources=["lane", "corner"],
            reason="lost", cause="lost", started=False)
    log.add("resource_released", ts=6.0, agent="J1:0:T5", job="J1", robot="R1", resources=["lane"])
    for zone, bad in (("lane", False), ("corner", True)):
        recs = [dict(r) for r in log.recs] + [
            {"ts": 6.1, "kind": "agent_released", "agent": "J2:0:T4", "job": "J2", "tasks": [], "resources": [zone],
             "epoch": 0},
            {"ts": 6.2, "kind": "task_start", "robot": "R2", "job": "J2", "task": "T4", "agent": "J2:0:T4",
             "resources": [zone], "seq": 0, "epoch": 0}]
        held = [x for x in _violations(recs) if x.startswith(("invariant 8", "invariant 9"))]
        assert bool(held) == bad, (zone, held)
