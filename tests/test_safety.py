"""The safe core at its seams, in one process on the in-memory wire: lost robots, fencing,
claims, the control plane and the distributor's saved state. The same faults on real
processes over Zenoh (kill -9, SIGSTOP, network namespaces) are in tests/faults/."""

from __future__ import annotations

import asyncio
import dataclasses
import json

import pytest

from teop_hw.agent import MobileAgent
from teop_hw.checker import check_records
from teop_hw.distributor import JobDistributor
from teop_hw.errors import MigrationError
from teop_hw.model import Site
from teop_hw.runner import SiteRun
from teop_hw.state_store import StateStore

from .conftest import chain_site, kinds, memory_run
from .waits import until

FAST = {"migration": {"ack_timeout_s": 0.5, "lease_s": 1.0, "safety_delay_s": 0.5}}


def _site(*, idempotent: bool, robots: int = 3, jobs: int = 4, physical: bool = False) -> Site:
    """Data locks by default (a lost robot's work is taken back at once); zones with ``physical``."""
    site = chain_site(robots=robots, jobs=jobs, tasks=3, seconds=0.4, extra=FAST, physical=physical)
    return dataclasses.replace(site, tasks={k: dataclasses.replace(t, idempotent=idempotent)
                                            for k, t in site.tasks.items()})


async def _first(run: SiteRun, pred, timeout: float = 10.0) -> dict:
    return await until(lambda: next((r for r in run.log.records if pred(r)), None), timeout, "such a record")


async def _crash(run: SiteRun, robot: str) -> None:
    """The robot's PC dies: its host stops mid-task without a word (no drain, no return)."""
    host = run.host(robot)
    host.abort()
    await host.transport.close()


async def _crash_mid_t2(site: Site, *, clear: str | None = None) -> tuple[list[dict], float, str]:
    async with memory_run(site, events_path=None) as run:
        run.distributor.submit(site.jobs)
        # R1 is the distributor's entry: crash another robot while it runs T2
        start = await _first(run, lambda r: r["kind"] == "task_start" and r["task"] == "T2"
                             and r["robot"] != "R1")
        await _crash(run, start["robot"])
        if clear is not None:  # the job waits for the operator: clear the robot, choose
            await _first(run, lambda r: r["kind"] == "resources_held", timeout=10)
            await run.distributor.order({"op": "clear", "robot": start["robot"], "then": clear})
        assert await run.log.wait_finished({j.id for j in site.jobs}, timeout=30)
        await run.log.settle()
        lost = next(r for r in run.log.records if r["kind"] == "robot_lost")
        return list(run.log.records), lost["ts"] - start["ts"], start["robot"]


async def test_a_robot_lost_mid_task_reruns_an_idempotent_task_on_another_robot():
    site = _site(idempotent=True)
    records, decided_after, victim = await _crash_mid_t2(site)
    done = {r["job"] for r in kinds(records, "job_done")}
    assert done == {j.id for j in site.jobs}
    fenced = kinds(records, "agent_fenced")[0]
    reruns = [r for r in kinds(records, "task_start") if r.get("rerun")]
    assert len(reruns) == 1 and reruns[0]["agent"] == fenced["agent"] and reruns[0]["robot"] != victim
    assert reruns[0]["epoch"] == fenced["epoch"] + 1
    # decided once the lease and the safety delay have passed, not before
    spec = site.migration
    assert spec.lease_s + spec.safety_delay_s - 0.1 < decided_after < spec.lease_s + spec.safety_delay_s + 1.5
    report = check_records(records)
    assert report.ok, report.violations


async def test_a_robot_lost_mid_task_fails_only_its_job_when_the_task_is_not_idempotent():
    """Data locks, but a task that must not run twice: it is held for the robot (it may come
    back) until the operator clears it; --then fail fails only that job."""
    site = _site(idempotent=False)
    records, _, victim = await _crash_mid_t2(site, clear="fail")
    failed = kinds(records, "job_failed")
    assert len(failed) == 1 and f"robot {victim} was lost during task T2" in failed[0]["reason"]
    assert len(kinds(records, "job_done")) == len(site.jobs) - 1
    assert not [r for r in kinds(records, "task_start") if r.get("rerun")]
    report = check_records(records)
    assert report.ok, report.violations


async def test_a_stale_copy_is_refused_by_hosts_and_by_the_claim_before_a_task():
    site = _site(idempotent=True, robots=2, jobs=1)
    async with memory_run(site, events_path=None) as run:
        jd = run.distributor
        jd.book.pause(True)  # nothing is released: the agent below is the only one about
        jd.submit(site.jobs)
        agent = next(iter(jd.book.jobs["J1"].agents.values()))
        stale = MobileAgent.from_bytes(agent.to_bytes(), site=site.prefix)
        jd.book.fence(agent.id, 1)  # as if re-issued with epoch 1
        await until(lambda: run.host("R2").fenced(stale), 5.0, "the standing orders reaching R2")
        t = jd.transport
        with pytest.raises(MigrationError, match="stale"):
            await t.request(t.key("node", "R2", "inbox"), stale.to_bytes(), timeout=2.0)
        # A host that never heard of the fence still cannot start it: the claim says stale.
        host = run.host("R2")
        host.orders.clear()  # forgotten, as by a host started from scratch
        assert not await host.try_book(stale)
        assert host.resident is None and host.fenced(stale)


async def test_operator_orders_are_answered_once_applied_or_refused():
    site = _site(idempotent=True, robots=2, jobs=1)
    async with memory_run(site, events_path=None) as run:
        t = run.distributor.transport

        async def order(**d):
            return json.loads(await t.request(t.key("jdist", "control"), json.dumps(d).encode(), timeout=5.0))

        assert (await order(op="drain", robot="R2"))["applied"] == "R2 left the pool"
        await until(lambda: run.distributor.book.robots == {"R1"}, 5.0, "R2 out of the pool")
        assert (await order(op="resume", robot="R2"))["applied"] == "R2 is in the pool"
        assert (await order(op="threshold", robot="R1", mv=7000))["applied"] == "R1 battery threshold 7000 mV"
        assert run.host("R1").battery_threshold_mv == 7000
        with pytest.raises(MigrationError, match="not a robot"):
            await order(op="drain", robot="X1")
        with pytest.raises(MigrationError, match="no job"):
            await order(op="cancel", job="nope")
        with pytest.raises(MigrationError, match="unknown order"):
            await order(op="explode")
        assert "paused" in (await order(op="pause"))["applied"]
        run.distributor.submit(site.jobs)
        await asyncio.sleep(0.3)  # the behaviour under test: for a while nothing happens
        assert not kinds(run.log.records, "agent_released")  # paused: nothing goes out
        await order(op="unpause")
        assert await run.log.wait_finished({"J1"}, timeout=10)


async def test_a_late_joining_host_learns_standing_orders(tmp_path):
    site = _site(idempotent=True, robots=2, jobs=1)
    async with memory_run(site, events_path=None) as run:
        run.distributor.book.pause(True)
        run.distributor.submit(site.jobs)
        run.distributor.book.fence("J1:0:T1", 3)
        run.distributor.book.recall("J1:0:T2")
        await run.stop_host("R2")
        host = await run.start_host("R2")
        assert host.orders.lowest_epoch("J1:0:T1", run.distributor.book.inc) == 3
        assert host.recalled("J1:0:T2")


async def test_the_saved_state_restores_the_job_book_ledger_and_orders(tmp_path):
    site = _site(idempotent=True, robots=2, jobs=3)
    path = tmp_path / "jdist.sqlite"
    async with memory_run(site, events_path=None) as run:
        jd = run.distributor
        jd.store = StateStore(path)
        jd.submit(site.jobs)
        await _first(run, lambda r: r["kind"] == "task_start" and r["task"] == "T2")
        before = jd.status()
        inc = jd.book.inc
        jd.store.close()
        jd.store = None
        # a second distributor object (as after kill -9 and a restart) reads it back
        again = JobDistributor(site, jd.transport)
        assert StateStore(path).load(again)
        after = again.status()
    assert again.book.inc == inc
    for key in ("held", "jobs", "plans", "active_sequences"):
        assert after[key] == before[key], key
    assert set(after["waiting"]) == set(before["waiting"])


async def test_a_closing_host_refuses_a_retried_hand_over_too():
    """A refusal takes nothing: the same hop sent again is refused again, never acked
    (an ack would make the sender drop an agent nobody holds)."""
    site = _site(idempotent=True, robots=2, jobs=1)
    async with memory_run(site, events_path=None) as run:
        jd = run.distributor
        jd.book.pause(True)
        jd.submit(site.jobs)
        agent = next(iter(jd.book.jobs["J1"].agents.values()))
        agent.hop_seq = 5
        run.host("X1").closing = True
        t = jd.transport
        for _ in range(2):
            with pytest.raises(MigrationError, match="shutting down"):
                await t.request(t.key("node", "X1", "inbox"), agent.to_bytes(), timeout=2.0)
        assert not run.host("X1").present


async def test_standing_orders_of_a_new_distributor_replace_the_old_ones():
    site = _site(idempotent=True, robots=2, jobs=1)
    async with memory_run(site, events_path=None) as run:
        host = run.host("R1")

        def orders(inc: str, version: int, cancelled: list[str]) -> bytes:
            return json.dumps({"version": version, "inc": inc, "cancelled": cancelled,
                               "recalled": [], "fenced": []}).encode()

        host.on_control_state("", orders("old", 7, ["J1"]))
        assert host.job_cancelled("J1")
        # restarted without --state: its versions start again and J1 is a new job
        host.on_control_state("", orders("new", 0, []))
        assert not host.job_cancelled("J1")
