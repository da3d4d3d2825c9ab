"""A task that fails on a live robot: its zone stays held and the robot out of service until
an operator clears it (``[distributor] on_task_failure = "hold"``, ``teop fleet clear``), over
a real site run; the "release" option keeps the old behaviour; the held state survives a
J_Dist restart with --state; the checker refuses a log where someone else gets a held zone."""

from __future__ import annotations

import asyncio
import sys
from pathlib import Path
from typing import Any

import pytest

from teop_hw import protocol as wire
from teop_hw.checker import check_file, check_records
from teop_hw.config import load_site, site_from_dict
from teop_hw.distributor import STATUS_WAITING, JobDistributor
from teop_hw.errors import ConfigError
from teop_hw.fleet import clear_command
from teop_hw.model import Job
from teop_hw.runner import SiteRun
from teop_hw.sequence import Edit
from teop_hw.state_store import StateStore

from .conftest import ROOT, kinds
from .waits import until

# Three robots that all fail T2 (its program divides, and their driver injects a fault in
# "div"); T4 needs T2's zone b, T5 needs none of it.
SITE = """\
[site]
name = "hold"

[distributor]
neighbours = ["R1"]
on_task_failure = "hold"

[migration]
ack_timeout_s = 0.5
lease_s = 1.0
safety_delay_s = 0.5

[[resources]]
id = "a"
[[resources]]
id = "b"
[[resources]]
id = "c"
[[resources]]
id = "d"

[[tasks]]
id = "T1"
resources = ["a"]
duration_s = 0.05
program = [{ op = "sort" }]
[[tasks]]
id = "T2"
resources = ["b"]
duration_s = 0.05
program = [{ op = "div" }]
[[tasks]]
id = "T3"
resources = ["c"]
duration_s = 0.05
program = [{ op = "sort" }]
[[tasks]]
id = "T4"
resources = ["b"]
duration_s = 0.05
program = [{ op = "sort" }]
[[tasks]]
id = "T5"
resources = ["d"]
duration_s = 0.05
program = [{ op = "sort" }]

[[nodes]]
id = "R1"
kind = "robot"
driver = "timed"
options = { fail_op = "div", data_size = 200 }
neighbours = ["R2"]
[[nodes]]
id = "R2"
kind = "robot"
driver = "timed"
options = { fail_op = "div", data_size = 200 }
neighbours = ["R3"]
[[nodes]]
id = "R3"
kind = "robot"
driver = "timed"
options = { fail_op = "div", data_size = 200 }
neighbours = ["R1"]
"""

BAD = Job("bad", (("T1", "T2", "T3"),))


def _site_file(tmp_path: Path, on_failure: str = "hold") -> Path:
    path = tmp_path / "site.toml"
    path.write_text(SITE.replace('on_task_failure = "hold"', f'on_task_failure = "{on_failure}"'))
    return path


async def _first(run: SiteRun, kind: str, timeout: float = 15.0, **match: Any) -> dict[str, Any]:
    assert run.log is not None
    return await until(lambda: next((r for r in run.log.records
                                     if r["kind"] == kind and all(r.get(k) == v for k, v in match.items())), None),
                       timeout, f"a {kind} record matching {match}", every=0.01)


async def _home(run: SiteRun, timeout: float = 15.0) -> None:
    """Every agent is back (a failed job's recalled agents come home after its job_failed)."""
    assert run.distributor is not None and run.log is not None
    jd = run.distributor
    await until(lambda: not jd.book.agents_out(), timeout, "every agent home", every=0.01)
    await run.log.settle()


async def _teop(*args: str) -> tuple[int, str, str]:
    """The CLI as an operator runs it (its own process and Zenoh session)."""
    proc = await asyncio.create_subprocess_exec(sys.executable, "-m", "teop_hw", *args, cwd=ROOT,
                                                stdout=asyncio.subprocess.PIPE, stderr=asyncio.subprocess.PIPE)
    out, err = await asyncio.wait_for(proc.communicate(), 90)
    assert proc.returncode is not None
    return proc.returncode, out.decode(), err.decode()


async def test_a_failed_task_holds_its_zone_and_robot_until_the_operator_clears_it(tmp_path):
    path = _site_file(tmp_path)
    site = load_site(path)
    events = tmp_path / "ev.jsonl"
    async with SiteRun(site, events_path=events) as run:
        jd = run.distributor
        assert jd is not None and run.log is not None
        jd.submit([BAD])
        held = await _first(run, "resources_held")
        robot = held["robot"]
        assert held["job"] == "bad" and held["agent"] == "bad:0:T2" and held["resources"] == ["b"]
        assert "task T2 of bad failed" in held["reason"] and "injected fault" in held["reason"]
        left = await _first(run, "robot_left", robot=robot)
        assert left["reason"].startswith("task T2 failed")
        # the job fails as before; its zone does not come back with its agent
        assert await run.log.wait_finished({"bad"}, timeout=15)
        assert "injected fault" in run.log.finished["bad"]["reason"]
        returned = await _first(run, "agent_returned", agent="bad:0:T2")
        assert returned["resources"] == [] and returned["ok"] is False

        jd.submit([Job("next", (("T4",),)), Job("free", (("T5",),))])
        assert await run.log.wait_finished({"free"}, timeout=15)  # other jobs go on
        free = await _first(run, "task_start", job="free")
        assert free["robot"] != robot  # the robot out of service takes no new job
        await until(lambda: "next:0:T4" in jd.status()["waiting"], 5.0, "next waiting for b")
        status = jd.status()
        assert status["held"]["b"] == "bad:0:T2" and "next:0:T4" in status["waiting"]
        assert status["on_hold"][robot][0]["resources"] == ["b"]
        assert robot not in jd.book.robots
        assert not [r for r in run.log.records if r["kind"] == "task_start" and r["job"] == "next"]

        # a claim from the held robot (a host that did not drain) is refused, not stale: the
        # agent moves on; the same claim from another robot is only stale
        t = jd.transport
        for who, stale in ((robot, False), (free["robot"], True)):
            claim = wire.Claim(who, ("next:0:T4", jd.book.inc, 0), "next", 0)
            verdict = wire.decode_reply(await t.request(t.key(wire.JDIST_CLAIM), wire.encode(claim), timeout=5.0),
                                        wire.ClaimVerdict, what="claim verdict")
            assert not verdict.ok and verdict.stale is stale and not verdict.lost

        code, out, err = await _teop("fleet", "status", "--site", str(path), "--connect", run.endpoint)
        assert code == 0, err
        assert f"out of service: {robot} holds b since task T2 of bad failed" in out
        assert f"teop fleet clear {robot}" in out and "waiting: 1 agent(s), first next:0:T4" in out
        # the command as printed runs: the site file and the endpoint are filled in
        assert f"clear it: {clear_command(robot, path, [run.endpoint])}" in out
        assert f"robot {robot}: out of the pool (held: task T2 of bad failed" in out
        assert all(f"robot {r}: in the pool; link ok; battery " in out for r in ("R1", "R2", "R3") if r != robot)

        code, out, err = await _teop("fleet", "clear", robot, "--site", str(path), "--connect", run.endpoint)
        assert code == 0, err
        assert out.startswith(f"{robot} cleared: released b; {robot} is in the pool")
        cleared = await _first(run, "resources_cleared", robot=robot)
        assert cleared["resources"] == ["b"] and cleared["by"] and cleared["jobs"] == ["bad"]
        assert await run.log.wait_finished({"next"}, timeout=15)
        rejoined = await _first(run, "robot_joined", robot=robot, reason="operator")
        assert rejoined["ts"] >= cleared["ts"] and robot in jd.book.robots and not jd.status()["on_hold"]

        # cleared already, or never held; an unknown robot: one line, as other fleet orders fail
        code, out, err = await _teop("fleet", "clear", robot, "--site", str(path), "--connect", run.endpoint)
        assert code == 1 and f"clear: {robot} holds nothing" in err and len(err.strip().splitlines()) == 1
        code, out, err = await _teop("fleet", "clear", "R9", "--site", str(path), "--connect", run.endpoint)
        assert code == 2 and "no robot node 'R9'" in err and len(err.strip().splitlines()) == 1
        await _home(run)
        records = list(run.log.records)
    assert run.log.finished["next"]["kind"] == "job_done"
    start = next(r for r in records if r["kind"] == "task_start" and r["job"] == "next")
    assert start["ts"] >= cleared["ts"]  # nobody entered b before the operator cleared it
    report = check_file(events)
    assert report.ok, report.violations
    assert not report.notes


async def test_release_gives_the_zone_back_at_once(tmp_path):
    site = load_site(_site_file(tmp_path, "release"))
    async with SiteRun(site, events_path=None) as run:
        jd = run.distributor
        assert jd is not None and run.log is not None
        jd.submit([BAD])
        assert await run.log.wait_finished({"bad"}, timeout=15)
        jd.submit([Job("next", (("T4",),))])
        assert await run.log.wait_finished({"next"}, timeout=15)
        await _home(run)
        records = list(run.log.records)
    assert run.log.finished["next"]["kind"] == "job_done" and run.log.finished["bad"]["kind"] == "job_failed"
    assert not kinds(records, "resources_held") and not kinds(records, "robot_left")
    returned = next(r for r in kinds(records, "agent_returned") if r["agent"] == "bad:0:T2")
    assert returned["resources"] == ["b"] and returned["ok"] is False
    report = check_records(records)
    assert report.ok, report.violations


async def test_the_hold_survives_a_restart_with_state_and_the_status_stays_bounded(tmp_path):
    site = load_site(_site_file(tmp_path))
    state = tmp_path / "jdist.sqlite"
    async with SiteRun(site, events_path=None) as run:
        jd = run.distributor
        assert jd is not None and run.log is not None
        jd.store = StateStore(state)
        jd.submit([BAD])
        held = await _first(run, "resources_held")
        assert await run.log.wait_finished({"bad"}, timeout=15)
        await _home(run)
        jd.book.pause(True)
        jd.submit([Job(f"w{i}", (("T4",),)) for i in range(STATUS_WAITING + 20)])
        status = jd.status()
        assert status["waiting"] == jd.book.waiting()[:STATUS_WAITING]
        assert status["waiting_count"] == STATUS_WAITING + 20 and status["waiting"][0] == "w0:0:T4"
        jd.store.close()
        jd.store = None
        again = JobDistributor(site, jd.transport)  # as after kill -9 and a restart
        assert StateStore(state).load(again)
    robot = held["robot"]
    assert again.status()["on_hold"] == status["on_hold"] == {robot: [
        {"robot": robot, "job": "bad", "agent": "bad:0:T2", "resources": ["b"], "reason": held["reason"],
         "cause": "failed", "task": "T2", "since": status["on_hold"][robot][0]["since"], "started": True}]}
    assert again.book.ledger.holder("b") == "bad:0:T2"
    again.book.robots = {"R1", "R2", "R3"}
    assert again.book.in_service() == 2  # the held robot does not count for admission
    again.book.pause(False)
    assert not [a for a in again.book.agents_out() if a.startswith("w")]  # T4 waits: b is held
    assert again.book.clear(robot, "test") == ["b"]
    assert again.book.agents_out() == {"w0:0:T4"}  # the first in line gets b, nobody else


async def test_standing_orders_of_an_ended_job_are_pruned_but_fences_stay(tmp_path):
    site = load_site(_site_file(tmp_path, "release"))
    async with SiteRun(site, events_path=None) as run:
        jd = run.distributor
        assert jd is not None and run.log is not None
        jd.submit([Job("long", (("T1", "T3", "T5"),))])
        await _first(run, "task_start", job="long", task="T1")
        jd.edit(Edit("delete", "T5"))  # its agent is out already (roaming): recalled
        assert "long:0:T5" in jd.book.orders.recalled
        jd.book.fence("long:0:T9", 1)  # a stale copy of an agent of this job (epoch 0) must stay refused
        jd.submit([BAD])
        assert await run.log.wait_finished({"long", "bad"}, timeout=15)
        # the failed job's robot renews its lease as free: nothing can carry the cancel any more
        await until(lambda: "bad" not in jd.book.orders.cancelled and not jd.book.orders.recalled, 3.0,
                    "the cancel dropped", every=0.01)
        assert "bad" not in jd.book.control_state().cancelled and not jd.book.orders.cancelled
        assert not jd.book.orders.recalled
        assert ("long:0:T9", jd.book.inc, 1) in jd.book.control_state().fenced  # safety: a stale copy stays refused
        assert not jd.book.jobs and set(jd.book.ended) == {"long", "bad"}


def test_on_task_failure_must_be_hold_or_release():
    data = {
        "site": {"name": "t"}, "distributor": {"neighbours": ["R1"], "on_task_failure": "keep"},
        "resources": [{"id": "a"}],
        "tasks": [{"id": "T1", "resources": ["a"], "duration_s": 1, "program": [{"op": "sort"}]}],
        "nodes": [{"id": "R1", "kind": "robot", "driver": "timed", "neighbours": ["X1"]},
                  {"id": "X1", "kind": "relay", "neighbours": ["R1"]}],
    }
    with pytest.raises(ConfigError) as err:
        site_from_dict(data, "site.toml")
    assert str(err.value) == "site.toml: distributor.on_task_failure: unknown choice 'keep' (hold or release)"
    data["distributor"] = {"neighbours": ["R1"]}
    assert site_from_dict(data, "site.toml").on_task_failure == "hold"  # the safe one by default


# -- the checker ------------------------------------------------------------------------------------


def _log(*records: dict[str, Any]) -> list[dict[str, Any]]:
    return [{"ts": 100.0 + i, "id": f"t/0/{i}", "_line": i + 1, **r} for i, r in enumerate(records)]


FAILED = (
    {"kind": "job_submitted", "job": "bad", "sequences": [["T2"]]},
    {"kind": "agent_released", "agent": "bad:0:T2", "job": "bad", "resources": ["b"], "epoch": 0},
    {"kind": "task_start", "robot": "R1", "job": "bad", "task": "T2", "agent": "bad:0:T2",
     "resources": ["b"], "seq": 0, "epoch": 0},
    {"kind": "task_end", "robot": "R1", "job": "bad", "task": "T2", "agent": "bad:0:T2",
     "resources": ["b"], "seq": 0, "epoch": 0, "ok": False, "reason": "driver error"},
    {"kind": "resources_held", "robot": "R1", "job": "bad", "agent": "bad:0:T2", "resources": ["b"],
     "reason": "task T2 of bad failed: driver error"},
    {"kind": "agent_returned", "agent": "bad:0:T2", "job": "bad", "resources": [], "ok": False},
    {"kind": "job_failed", "job": "bad", "reason": "driver error"},
)


def _job(job: str, task: str, robot: str, resource: str) -> tuple[dict[str, Any], ...]:
    agent = f"{job}:0:{task}"
    fields = {"robot": robot, "job": job, "task": task, "agent": agent, "resources": [resource], "seq": 0,
              "epoch": 0}
    return ({"kind": "job_submitted", "job": job, "sequences": [[task]]},
            {"kind": "agent_released", "agent": agent, "job": job, "resources": [resource], "epoch": 0},
            {"kind": "task_start", **fields}, {"kind": "task_end", **fields, "ok": True},
            {"kind": "agent_returned", "agent": agent, "job": job, "resources": [resource], "ok": True},
            {"kind": "job_done", "job": job})


CLEARED = {"kind": "resources_cleared", "robot": "R1", "resources": ["b"], "by": "operator"}


def test_the_checker_refuses_a_held_zone_given_to_another_agent():
    report = check_records(_log(*FAILED, *_job("next", "T4", "R2", "b")))
    assert not report.ok
    assert any("invariant 8" in v and "b released to next:0:T4 while R1 holds it since its task failed" in v
               for v in report.violations), report.violations
    assert any("R2 starts T4 of next using b, which R1 holds" in v for v in report.violations)


def test_the_checker_accepts_the_zone_once_cleared_and_notes_one_never_cleared():
    report = check_records(_log(*FAILED, CLEARED, *_job("next", "T4", "R2", "b")))
    assert report.ok, report.violations
    report = check_records(_log(*FAILED, *_job("free", "T5", "R2", "d")))
    assert report.ok, report.violations
    assert report.notes == ["line 5: b is still held for R1 after its task failed (bad:0:T2); "
                            "an operator clears it with `teop fleet clear R1`"]


def test_the_checker_refuses_a_task_on_a_robot_out_of_service_and_a_clear_of_nothing():
    report = check_records(_log(*FAILED, *_job("free", "T5", "R1", "d")))
    assert any("R1 starts T5 of free while out of service after its task failed (line 5)" in v
               for v in report.violations), report.violations
    report = check_records(_log(*FAILED, CLEARED, {**CLEARED, "robot": "R2"}))
    assert any("R2 cleared, but no failed task held it out of service" in v for v in report.violations)
    assert any("b cleared for R2, which did not hold it" in v for v in report.violations)
    # a hold of a resource the ledger never released to that agent is no evidence
    forged = check_records(_log(*FAILED[:4], {**FAILED[4], "resources": ["c"]}, *FAILED[5:]))
    assert any("R1 keeps c for bad:0:T2 after its task failed, but the ledger had not released it" in v
               for v in forged.violations), forged.violations


# -- the pymunk warehouse: the breach this prevents ---------------------------------------------------

PAPER = ROOT / "configs" / "paper-warehouse.toml"
TO_GREEN = '{ op = "follow_line", until = "green", speed_pct = 100 }'


def _warehouse(tmp_path: Path, on_failure: str):
    """The paper warehouse on 2 robots, where T2 gives up 2 s into its way along the line to
    the rack (a motion that could not finish): the robot stops inside line_zone."""
    from teop_hw.config import restrict_robots

    text = PAPER.read_text()
    assert text.count(TO_GREEN) == 1 and text.count('neighbours = ["gateway"]') == 1
    text = text.replace(TO_GREEN, TO_GREEN[:-2] + ", timeout_s = 2 }")
    text = text.replace('neighbours = ["gateway"]', f'neighbours = ["gateway"]\non_task_failure = "{on_failure}"')
    path = tmp_path / "warehouse.toml"
    path.write_text(text)
    return restrict_robots(load_site(path), 2)


@pytest.mark.slow
async def test_in_the_warehouse_the_next_robot_waits_for_the_failed_one_to_be_cleared(tmp_path):
    site = _warehouse(tmp_path, "hold")
    async with SiteRun(site, events_path=None, time_scale=0.2) as run:
        jd, world = run.distributor, run.world
        assert jd is not None and run.log is not None and world is not None
        jd.submit(site.jobs[:2])
        held = await _first(run, "resources_held", timeout=60)
        robot = held["robot"]
        other = next(r for r in ("R1", "R2") if r != robot)
        assert set(held["resources"]) == {"line_zone", "rack"}  # spot_line was left behind mid-task
        assert "line_zone" in world.zone_of(robot)  # it stopped inside the zone it keeps
        await _first(run, "task_end", robot=other, task="T1", ok=True, timeout=60)
        t = world.sim_time_s  # unheld, the next robot would be in line_zone in 0.5 s
        await until(lambda: world.sim_time_s >= t + 5.0, 240.0, "5 s of simulated time", every=0.05)
        assert not [r for r in run.log.records if r["kind"] == "task_start" and r["task"] == "T2"
                    and r["robot"] == other]
        assert world.breaches == []
        # The operator fixes T2's program (the agent waiting for it takes the new one), carries
        # the robot back to its bay slot and clears it.
        program = [s.to_json() for s in site.tasks["T2"].program]
        program[-1].pop("timeout_s")
        jd.edit(Edit("replace", "T2", program=tuple(program)))
        slot = int(site.nodes[robot].robot.options["slot"])  # type: ignore[union-attr]
        world.place(robot, *world.layout.slots[slot - 1])
        reply = await jd.order({"op": "clear", "robot": robot, "by": "test"})
        assert sorted(reply["released"]) == ["line_zone", "rack"]
        assert await run.log.wait_finished({site.jobs[1].id}, timeout=120)
        await _home(run)
        records = list(run.log.records)
        breaches = list(world.breaches)
    assert run.log.finished[site.jobs[1].id]["kind"] == "job_done"
    assert breaches == []
    report = check_records(records)
    assert report.ok, report.violations


@pytest.mark.slow
async def test_in_the_warehouse_release_sends_the_next_robot_into_the_failed_one(tmp_path):
    """What the hold prevents (the breach seen before it existed): the zone goes back with the
    failed task and the next robot drives into the one standing there."""
    site = _warehouse(tmp_path, "release")
    async with SiteRun(site, events_path=None, time_scale=0.2) as run:
        assert run.log is not None and run.world is not None
        run.distributor.submit(site.jobs[:2])  # type: ignore[union-attr]
        assert await run.log.wait_finished({j.id for j in site.jobs[:2]}, timeout=120)
        breaches = list(run.world.breaches)
    assert any(b["kind"] == "zone_shared" and b["zone"] == "line_zone" for b in breaches), breaches


def test_teop_run_and_submit_wait_tell_the_operator_what_is_held_and_how_to_clear_it():
    from teop_hw.runner import news

    held = news({"kind": "resources_held", "robot": "R2", "job": "J1", "agent": "J1:0:T2",
                 "resources": ["zone_a"], "reason": "task T2 failed: stalled"})
    assert held is not None and "R2 holds zone_a" in held and "teop fleet clear R2" in held
    full = news({"kind": "resources_held", "robot": "R2", "job": "J1", "agent": "J1:0:T2", "resources": ["zone_a"],
                 "reason": "no lease renewal for 4.0 s", "cause": "lost", "task": "T2", "ts": 1.8e9},
                clear=lambda r: clear_command(r, "configs/x.toml", ["tcp/10.0.0.1:7447"]))
    assert full is not None and "R2 holds zone_a since it was lost during task T2 of job J1" in full
    assert "clear it: teop fleet clear R2 --site configs/x.toml --connect tcp/10.0.0.1:7447" in full
    assert "--then restart" in full and "--then rerun" in full
    cleared = news({"kind": "resources_cleared", "robot": "R2", "resources": ["zone_a"], "by": "ann@lab1"})
    assert cleared == "robot R2 cleared by ann@lab1: zone_a free again"
