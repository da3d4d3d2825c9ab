"""Bookings: an agent J_Dist releases to the robot already booked for its sequence starts
there without a claim round trip, and never where J_Dist could not account for it."""

from __future__ import annotations

import asyncio
import dataclasses

from teop_hw.agent import AgentTask, MobileAgent
from teop_hw.checker import check_records
from teop_hw.model import RobotState, Step
from teop_hw.runner import SiteRun
from teop_hw.security import SiteSecurity

from .conftest import chain_site, kinds
from .waits import until


def _pipeline(**kw):
    return chain_site(robots=2, jobs=4, tasks=4, seconds=0.05, extra={"migration": {"policy": "guided"}}, **kw)


def test_a_pipeline_s_later_tasks_start_unclaimed_and_the_run_stays_clean() -> None:
    site = _pipeline()

    async def run():
        async with SiteRun(site, events_path=None, time_scale=1.0) as r:
            ids = set(r.distributor.submit(site.jobs))
            assert await r.log.wait_finished(ids, timeout=60)
            await r.log.settle(quiet_s=0.1, max_s=1.0)
            return list(r.log.records), r.distributor.recovery.claims

    recs, claims = asyncio.run(run())
    tasks = len(kinds(recs, "task_end"))
    assert tasks == 16 and check_records(recs).ok
    # J1's agents go out together before any robot is booked; later jobs' agents leave J_Dist
    # once their robot is known, and most of them start without asking.
    assert claims <= tasks - 6, claims


def test_a_signed_site_claims_every_task() -> None:
    site = _pipeline()
    sec = SiteSecurity.ephemeral(site)

    async def run():
        async with SiteRun(site, events_path=None, time_scale=1.0, security=sec) as r:
            ids = set(r.distributor.submit(site.jobs))
            assert await r.log.wait_finished(ids, timeout=60)
            return r.distributor.recovery.claims

    assert asyncio.run(run()) == 16


def test_a_booking_holds_only_under_the_robot_s_current_token_and_a_revoke_fences_the_copy() -> None:
    site = chain_site(robots=2, jobs=1, tasks=2, seconds=0.05)

    async def run() -> None:
        async with SiteRun(site, events_path=None, time_scale=1.0) as r:
            jd, host = r.distributor, r.host("R1")
            await host.renew_lease()
            agent = MobileAgent(id="J9:0:T2", site=site.prefix, job="J9", seq=0,
                                tasks=[AgentTask("T2", ("psi2",), (Step("sort"),), 0.05)],
                                serves=RobotState("J9", 0, "T2"), sets=RobotState(), inc=jd.book.inc)
            jd.recovery.book_for(agent, "R1")
            assert host.booked_here(agent)
            stale = dataclasses.replace(agent, booked_for="R1@" + "0" * 12)
            assert not host.booked_here(stale)  # another lease's booking: claimed as usual
            other = dataclasses.replace(agent, booked_for=agent.booked_for.replace("R1@", "R2@"))
            assert not host.booked_here(other)
            jd.recovery.robot_lost("R1", "test")  # the token dies with the lease
            await host.renew_lease()
            assert not host.booked_here(agent)
            # revoke: R1 does not hold the copy, so it fences it and says so
            reply = await jd.robot_order("R1", {"op": "revoke", "robot": "R1", "agent": list(agent.key)})
            assert reply == {"present": False, "fenced": True}
            assert host.fenced(agent)

    asyncio.run(run())


def test_a_robot_lost_between_tasks_counts_its_first_booked_copy_as_running() -> None:
    """Seam: R is between tasks (nothing claimed) with the next agent booked for it. It may
    have started that agent unclaimed, so losing R counts it as running: T2 is not idempotent,
    so what it holds stays held until the operator clears R and fails the job."""
    site = chain_site(robots=2, jobs=1, tasks=2, seconds=2.0, physical=False)

    async def run() -> list[dict]:
        async with SiteRun(site, events_path=None, time_scale=1.0) as r:
            jd = r.distributor
            jd.submit(site.jobs)
            starts = await until(lambda: kinds(list(r.log.records), "task_start"), 4.0, "a task start")
            robot = starts[0]["robot"]
            js = jd.book.jobs["J1"]
            t2 = next(a for a in js.agents.values() if a.task_ids == ["T2"])
            jd.recovery.resident.pop(robot, None)  # as if T1 had come home and T2 not yet claimed
            jd.recovery.book_for(t2, robot)
            jd.recovery.robot_lost(robot, "test")
            assert robot in jd.book.holds and not js.failed
            await jd.order({"op": "clear", "robot": robot, "then": "fail"})
            assert await r.log.wait_finished({"J1"}, timeout=10)
            return list(r.log.records)

    recs = asyncio.run(run())
    (failed,) = kinds(recs, "job_failed")
    assert "during task T2" in failed["reason"] and "chose to fail" in failed["reason"]
    (held,) = kinds(recs, "resources_held")
    assert held["agent"] == "J1:0:T2" and held["started"] is False
    (lost,) = kinds(recs, "robot_lost")
    assert lost["agent"] == "J1:0:T2"
