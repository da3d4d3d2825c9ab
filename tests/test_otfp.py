"""On-the-fly programming and a changing fleet, over real Zenoh sessions on timed robots."""

from __future__ import annotations

import json
import subprocess

import pytest

from teop_hw.checker import check_records
from teop_hw.config import site_from_dict
from teop_hw.distributor import JobDistributor
from teop_hw.errors import ConfigError, MigrationError
from teop_hw.model import Job
from teop_hw.sequence import Edit, EditError, apply_edits, successor

from . import waits
from .conftest import ROOT, chain_site, kinds, memory_run

X = dict(program=({"op": "merge"},), resources=("psiX",), duration_s=0.1)


def _site(robots=1, tasks=3, seconds=0.25, **kw):
    site = chain_site(robots=robots, jobs=0, tasks=tasks, seconds=seconds, **kw)
    data = {"site": {"name": "otfp"}, "distributor": {"neighbours": ["R1"]},
            "resources": [{"id": f"psi{i}"} for i in range(1, tasks + 1)] + [{"id": "psiX"}],
            "tasks": [{"id": t.id, "resources": sorted(t.resources), "duration_s": t.duration_s,
                       "program": [s.to_json() for s in t.program]} for t in site.tasks.values()],
            "nodes": [{"id": n.id, "kind": n.kind.value, "neighbours": list(n.neighbours),
                       **({"driver": "timed"} if n.robot else {})} for n in site.nodes.values()]}
    return site_from_dict(data, "<otfp site>")


def _plan(n=3):
    return tuple(f"T{i}" for i in range(1, n + 1))


async def _wait(run, kind, timeout=10.0, **match):
    def first():
        return next((r for r in run.log.records if r["kind"] == kind and all(r.get(k) == v for k, v in match.items())),
                    None)

    return await waits.until(first, timeout, f"{kind} {match}", every=0.005)


def _ran(records, job):
    return [r["task"] for r in sorted(kinds(records, "task_start"), key=lambda r: r["ts"]) if r["job"] == job]


async def _finish(run, jobs):
    assert await run.log.wait_finished(set(jobs), timeout=30)
    await run.log.settle()
    records = list(run.log.records)
    report = check_records(records)
    assert report.ok, report.violations
    assert all(run.log.finished[j]["kind"] == "job_done" for j in jobs)
    return records


def test_successor_follows_the_database_and_never_goes_back():
    plan = ["T1", "T2", "T3"]
    ins = Edit("insert", "X", after="T1")
    assert successor(plan, {"T1"}, "T1", [ins]) == "X"          # insert right after the task just done
    assert successor(plan, {"T1", "T2"}, "T2", [ins]) == "T3"   # the robot had passed T1: not for this job
    assert successor(plan, {"T1"}, "T1", [Edit("delete", "T2")]) == "T3"
    assert successor(plan, {"T1"}, "T1", [Edit("move", "T3", after="T1")]) == "T3"
    assert successor(plan, {"T1", "T2"}, "T2", [Edit("delete", "T2")]) == "T3"  # deleted while it ran
    assert successor(plan, {"T1", "T2", "T3"}, "T3", [ins]) is None
    assert apply_edits(plan, [ins, Edit("delete", "X")]) == plan


async def test_a_task_deleted_before_the_robot_reaches_it_is_skipped():
    site = _site()
    async with memory_run(site, events_path=None) as run:
        run.distributor.submit([Job("J1", (_plan(),))])
        await _wait(run, "task_start", job="J1", task="T1")
        run.distributor.edit(Edit("delete", "T2"))
        records = await _finish(run, ["J1"])
    assert _ran(records, "J1") == ["T1", "T3"]
    assert any(r["task"] == "T2" for r in kinds(records, "task_skipped"))
    assert "J1:0:T2" in {r["agent"] for r in kinds(records, "agent_returned")}  # resources given back


async def test_an_insert_runs_next_if_the_robot_has_not_passed_it_and_not_otherwise():
    site = _site(robots=2)
    async with memory_run(site, events_path=None) as run:
        run.distributor.submit([Job("J1", (_plan(),))])
        await _wait(run, "task_start", job="J1", task="T2")   # J1 has passed T1
        run.distributor.submit([Job("J2", (_plan(),))])       # J2 has not started
        run.distributor.edit(Edit("insert", "X", after="T1", **X))
        records = await _finish(run, ["J1", "J2"])
    assert _ran(records, "J1") == ["T1", "T2", "T3"]
    assert _ran(records, "J2") == ["T1", "X", "T2", "T3"]


async def test_an_insert_after_the_running_task_is_picked_up_by_that_robot():
    site = _site()
    async with memory_run(site, events_path=None) as run:
        run.distributor.submit([Job("J1", (_plan(),))])
        await _wait(run, "task_start", job="J1", task="T1")
        run.distributor.edit(Edit("insert", "X", after="T1", **X))
        await _wait(run, "sequence_updated", robot="R1", version=1)
        records = await _finish(run, ["J1"])
    assert _ran(records, "J1") == ["T1", "X", "T2", "T3"]


async def test_a_reorder_takes_effect_for_the_next_task():
    site = _site()
    async with memory_run(site, events_path=None) as run:
        run.distributor.submit([Job("J1", (_plan(),))])
        await _wait(run, "task_start", job="J1", task="T1")
        run.distributor.edit(Edit("move", "T3", after="T1"))
        records = await _finish(run, ["J1"])
    assert _ran(records, "J1") == ["T1", "T3", "T2"]


async def test_bad_edits_are_refused_and_change_nothing():
    site = _site()
    async with memory_run(site, events_path=None) as run:
        run.distributor.submit([Job("J1", (_plan(),))])
        await _wait(run, "task_start", job="J1", task="T1")
        bad = [(Edit("insert", "T1", after="T3"), "cyclic"),
               (Edit("insert", "Y", after="T1", program=({"op": "sort"},), resources=("nowhere",)),
                "unknown resource 'nowhere'"),
               (Edit("insert", "Y", after="T1"), "not defined"),
               (Edit("insert", "Y", after="T9", **X), "unknown task 'T9'"),
               (Edit("delete", "T7"), "unknown task"),
               (Edit("replace", "T2", program=({"op": "explode"},)), "unknown op")]
        for edit, reason in bad:
            with pytest.raises(EditError, match=reason):
                run.distributor.edit(edit)
            assert "\n" not in str(reason)
        assert run.distributor.book.db.version == 0
        records = await _finish(run, ["J1"])
    assert _ran(records, "J1") == ["T1", "T2", "T3"]
    assert not kinds(records, "sequence_updated")


async def test_the_sequence_agent_reaches_every_robot():
    site = chain_site(robots=4, relays=4, jobs=0)
    async with memory_run(site, events_path=None) as run:
        version = run.distributor.edit(Edit("delete", "T2"))
        await _wait(run, "sequence_done", version=version)
        await run.log.settle()
        updated = {r["robot"]: r for r in kinds(run.log.records, "sequence_updated")}
        assert set(updated) == {"R1", "R2", "R3", "R4"}
        assert all(r["version"] == version for r in updated.values())
        for h in ("R1", "R2", "R3", "R4"):
            assert run.host(h).stdb.version == version


async def test_a_robot_joining_mid_run_takes_work_at_once():
    site = _site(robots=2)
    site = site.__class__(**{**site.__dict__, "deferred": ("R2",)})
    async with memory_run(site, events_path=None) as run:
        assert run.distributor.book.robots == {"R1"}
        run.distributor.submit([Job(f"J{i}", (_plan(),)) for i in range(1, 4)])
        await _wait(run, "task_start", job="J1", task="T1")
        await run.start_host("R2")
        records = await _finish(run, ["J1", "J2", "J3"])
    joined = [r for r in kinds(records, "robot_joined") if r["robot"] == "R2"]
    assert joined
    r2 = [r for r in kinds(records, "task_start") if r["robot"] == "R2"]
    assert r2 and r2[0]["ts"] > joined[0]["ts"]


async def test_an_operator_drain_takes_the_robot_out_after_its_job():
    site = _site(robots=2)
    async with memory_run(site, events_path=None) as run:
        run.distributor.submit([Job(f"J{i}", (_plan(),)) for i in range(1, 5)])
        start = await _wait(run, "task_start", task="T1")
        robot = start["robot"]
        t = run.distributor.transport
        # over the acknowledged control plane, as `teop fleet drain` sends it
        reply = json.loads(await t.request(t.key("jdist", "control"),
                                           json.dumps({"op": "drain", "robot": robot}).encode(), timeout=5.0))
        assert reply["applied"].startswith(f"{robot} leaves the pool after its job")
        left = await _wait(run, "robot_left", robot=robot)
        records = await _finish(run, ["J1", "J2", "J3", "J4"])
        assert run.distributor.book.robots == {"R1", "R2"} - {robot}
    assert left["reason"] == "operator"
    mine = [r for r in kinds(records, "task_start") if r["robot"] == robot]
    assert [r["job"] for r in mine] == [start["job"]] * 3  # it finished its job, then took none


async def test_a_task_deleted_while_it_runs_and_inserted_again_runs_once():
    site = _site()
    async with memory_run(site, events_path=None) as run:
        run.distributor.submit([Job("J1", (_plan(),))])
        await _wait(run, "task_start", job="J1", task="T2")
        run.distributor.edit(Edit("delete", "T2"))         # too late: T2 is running
        run.distributor.edit(Edit("insert", "T2", after="T3"))  # and the operator undoes it
        records = await _finish(run, ["J1"])
    assert sorted(_ran(records, "J1")) == ["T1", "T2", "T3"]  # T2 ran once, the copy is dropped


async def test_deleting_the_first_task_of_a_queued_job_still_books_a_robot():
    site = _site()
    async with memory_run(site, events_path=None) as run:
        run.distributor.submit([Job("J1", (_plan(),)), Job("J2", (_plan(),))])  # one robot: J2 waits
        await _wait(run, "task_start", job="J1", task="T1")
        run.distributor.edit(Edit("delete", "T1"))
        records = await _finish(run, ["J1", "J2"])
    assert _ran(records, "J2") == ["T2", "T3"]


async def test_a_batch_with_a_bad_edit_still_carries_the_good_ones_to_the_robots():
    site = _site()
    async with memory_run(site, events_path=None) as run:
        run.distributor.submit([Job("J1", (_plan(),))])
        await _wait(run, "task_start", job="J1", task="T1")
        with pytest.raises(EditError):
            run.distributor.edit(Edit("delete", "T2"), Edit("delete", "nope"))
        await _wait(run, "sequence_updated", robot="R1", version=1)
        records = await _finish(run, ["J1"])
    assert _ran(records, "J1") == ["T1", "T3"]


def _handoff_site(release: bool, robots: int = 1):
    """T1 ends at a hand-off spot where T2 begins (T2 ``release``s it once off it, if asked)."""
    return site_from_dict({
        "site": {"name": "handoff"}, "distributor": {"neighbours": ["R1"]},
        "resources": [{"id": "psi1"}, {"id": "psi2"}, {"id": "psi3"}, {"id": "spot", "handoff": True}],
        "tasks": [{"id": "T1", "resources": ["psi1", "spot"], "duration_s": 0.15, "program": [{"op": "sort"}]},
                  {"id": "T2", "resources": ["spot", "psi2"], "duration_s": 0.15,
                   "program": ([{"op": "release", "resources": ["spot"]}] if release else []) + [{"op": "sort"}]},
                  {"id": "T3", "resources": ["psi3"], "duration_s": 0.15, "program": [{"op": "sort"}]}],
        "nodes": [{"id": f"R{i}", "kind": "robot", "driver": "timed", "neighbours": ["X1"]}
                  for i in range(1, robots + 1)] + [{"id": "X1", "kind": "relay", "neighbours": ["R1"]}],
    }, "<handoff site>")


async def test_an_edit_that_would_start_a_task_away_from_its_hand_off_spot_is_refused():
    # issue 8: `teop edit move T1 --after T4` on the warehouse made queued jobs start with T2,
    # which begins where T1 ends; their agents waited for a state no robot could be in.
    site = _handoff_site(release=True)
    async with memory_run(site, events_path=None) as run:
        run.distributor.submit([Job("J1", (_plan(),)), Job("J2", (_plan(),))])
        await _wait(run, "task_start", job="J1", task="T1")
        with pytest.raises(EditError, match="would make job J1 run T2 first .* begins at hand-off spot spot"):
            run.distributor.edit(Edit("move", "T1", after="T3"))
        t = run.distributor.transport  # the same refusal over the wire, as `teop edit` gets it
        with pytest.raises(MigrationError, match="hand-off spot spot") as exc:
            await t.request(t.key("jdist", "edit"), json.dumps({"kind": "move", "task": "T1", "after": "T3"}).encode(),
                            timeout=5.0)
        assert "\n" not in str(exc.value)
        assert run.distributor.book.db.version == 0
        records = await _finish(run, ["J1", "J2"])
    assert _ran(records, "J1") == _ran(records, "J2") == ["T1", "T2", "T3"]


async def test_a_move_that_changes_the_first_task_of_queued_jobs_is_applied_and_every_job_finishes():
    # Without a hand-off chain to break the move is applied: the queued jobs are packed again
    # from their new first task (before, their T2 agent went out first, held the spot the
    # T1 agent needed and waited for a state no robot reached: every job stalled).
    site = _handoff_site(release=False)
    async with memory_run(site, events_path=None) as run:
        run.distributor.submit([Job(f"J{i}", (_plan(),)) for i in (1, 2, 3)])
        await _wait(run, "task_start", job="J1", task="T1")
        assert run.distributor.edit(Edit("move", "T1", after="T3")) == 1
        records = await _finish(run, ["J1", "J2", "J3"])
    assert _ran(records, "J1") in (["T1", "T2", "T3"], ["T1", "T3", "T2"])  # T1 had started: it stays first
    assert _ran(records, "J2") == _ran(records, "J3") == ["T2", "T3", "T1"]


async def test_a_jobs_file_naming_a_deleted_task_is_refused_with_its_field():
    site = _site()
    async with memory_run(site, events_path=None) as run:
        run.distributor.edit(Edit("delete", "T2"))
        t = run.distributor.transport
        with pytest.raises(MigrationError, match=r"jobs\.J1\.sequences\[0\]\[1\]: task T2 was deleted by an edit"):
            await t.request(t.key("jdist", "submit"), json.dumps(
                {"source": "jobs.toml", "jobs": [{"id": "J1", "sequences": [["T1", "T2", "T3"]]}]}).encode(),
                timeout=5.0)
        assert run.distributor.book.unfinished() == []
        assert run.distributor.submit([Job("J2", (("T1", "T3"),))]) == ["J2"]
        records = await _finish(run, ["J2"])
    assert _ran(records, "J2") == ["T1", "T3"]


async def test_a_new_distributor_learns_the_edits_from_the_robots():
    # issue 8: a J_Dist restarted without --state started again at version 0 while the robots
    # kept the edited sequence; a new job's agents then waited for states no robot set.
    site = _site()
    async with memory_run(site, events_path=None) as run:
        run.distributor.edit(Edit("insert", "X", after="T1", **X))
        await _wait(run, "sequence_updated", robot="R1", version=1)
        fresh = JobDistributor(site, run.distributor.transport)  # knows nothing, as after a restart
        assert fresh.book.db.version == 0 and "X" not in fresh.book.tasks
        assert await fresh.learn_edits("R1") == 1
        assert fresh.book.tasks["X"].resources == frozenset({"psiX"})
        assert fresh.submit([Job("K", (_plan(),))]) == ["K"]
        assert sorted(t for a in fresh.book.jobs["K"].agents.values() for t in a.task_ids) == ["T1", "T2", "T3", "X"]
        assert fresh.book.jobs["K"].plans() == [["T1", "X", "T2", "T3"]]
        assert await fresh.learn_edits("R1") == 1  # as new as the robot: nothing changes


def test_teop_jdist_restarted_without_state_runs_new_jobs_with_the_sites_edits(tmp_path):
    from .faults.harness import FaultSite, teop_argv

    fs = FaultSite(ROOT / "configs" / "fault-chain4.toml", tmp_path / "site").start(own=[])
    try:
        ep = ["--site", str(fs.site_file), "--connect", fs.endpoint]
        ins = subprocess.run(teop_argv("edit", "insert", "X", "--after", "T1", "--program", '[{op = "sort"}]',
                                       "--resources", "psi2", "--duration", "0.2", *ep),
                             capture_output=True, text=True, timeout=30, cwd=ROOT)
        assert ins.returncode == 0, ins.stderr
        for robot in ("R1", "R2", "R3", "R4"):
            fs.wait_event(lambda r, robot=robot: r["kind"] == "sequence_updated" and r.get("robot") == robot
                          and r.get("version") == 1, 20, what=f"version 1 on {robot}")
        assert fs.stop_jdist() == 0
        fs.procs["jdist"].start()  # the same command: no --state
        fs.wait_listening(fs.procs["jdist"], 30)
        fs.wait_event(lambda r: r["kind"] == "sequence_adopted" and r.get("version") == 1, 30,
                      what="the new J_Dist adopting version 1")
        res = fs.submit_result(fs.submit(fs.jobs_file(2, name="K"), timeout_s=40), 45)
        assert res.rc == 0, res.stdout + res.stderr
        records = fs.records()
        ran = {j: [r["task"] for r in records if r["kind"] == "task_start" and r.get("job") == j]
               for j in ("K-1", "K-2")}
        assert ran == {"K-1": ["T1", "X", "T2", "T3"], "K-2": ["T1", "X", "T2", "T3"]}, ran
        assert check_records(records).ok
    finally:
        fs.close()


def _run_and_edit(tmp_path, site_file: str, *edit: str, time_scale: str):
    """``teop run SITE --headless --port P`` and, once a task has started, ``teop edit ...``."""
    from .faults.harness import free_port, teop_argv

    port, events = free_port(), tmp_path / "ev.jsonl"
    site = ROOT / "configs" / site_file
    run = subprocess.Popen(teop_argv("run", str(site), "--headless", "--time-scale", time_scale, "--port", str(port),
                                     "--events", str(events), "--timeout", "120"),
                           cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        waits.until_sync(lambda: events.exists() and '"task_start"' in events.read_text(), 60.0, "a task start")
        ed = subprocess.run(teop_argv("edit", *edit, "--site", str(site), "--connect", f"tcp/127.0.0.1:{port}"),
                            cwd=ROOT, capture_output=True, text=True, timeout=30)
        out, err = run.communicate(timeout=180)
    finally:
        if run.poll() is None:
            run.kill()
    records = [__import__("json").loads(line) for line in events.read_text().splitlines() if line.strip()]
    return ed, run.returncode, out + err, records


def test_teop_edit_move_t1_after_t4_on_the_warehouse_is_refused_and_every_job_finishes(tmp_path):
    ed, rc, out, records = _run_and_edit(tmp_path, "paper-warehouse.toml", "move", "T1", "--after", "T4",
                                         time_scale="0.1")
    assert ed.returncode == 2 and ed.stderr.count("\n") == 1, ed.stderr
    assert "hand-off spot spot_line" in ed.stderr and "nothing changed" in ed.stderr
    assert rc == 0 and "check: ok" in out and "4/4 jobs done" in out, out[-2000:]
    assert not [r for r in records if r["kind"] == "sequence_edit"]


def test_teop_edit_move_t1_after_t4_on_the_timed_warehouse_is_applied_and_every_job_finishes(tmp_path):
    ed, rc, out, records = _run_and_edit(tmp_path, "paper-warehouse-timed.toml", "move", "T1", "--after", "T4",
                                         time_scale="0.05")
    assert ed.returncode == 0 and "sequence version 1" in ed.stdout, ed.stderr
    assert rc == 0 and "check: ok" in out and "4/4 jobs done" in out, out[-2000:]
    ran = {j: [r["task"] for r in records if r["kind"] == "task_start" and r["job"] == j]
           for j in sorted({r["job"] for r in records if r["kind"] == "task_start"})}
    assert all(sorted(t) == ["T1", "T2", "T3", "T4"] for t in ran.values()), ran  # each ran once
    assert ["T2", "T3", "T4", "T1"] in ran.values(), ran  # jobs not started yet took the new order


async def test_ended_jobs_are_compacted_and_survive_a_restart_from_the_state_file(tmp_path):
    from teop_hw.state_store import StateStore

    site = _site(robots=2)
    async with memory_run(site, events_path=None) as run:
        jd = run.distributor
        jd.store = StateStore(tmp_path / "jd.state")
        jd.submit([Job("J1", (_plan(),)), Job("J2", (_plan(),))])
        await _finish(run, ["J1", "J2"])
        jd.submit([Job("J3", (_plan(),))])
        jd.fail_job("J3", "cancelled by the operator")
        assert not jd.book.jobs or all(js.out for js in jd.book.jobs.values())  # ended, compacted
        before = jd.status()["jobs"]
        jd.store.close()
        again = JobDistributor(site, jd.transport)
        store = StateStore(tmp_path / "jd.state")
        assert store.load(again)
        store.close()
    assert again.status()["jobs"] == before and before["J1"] == "done" and before["J3"] == "failed"
    assert again.status()["reasons"]["J3"] == "cancelled by the operator"
    with pytest.raises(ConfigError, match="already submitted"):
        again.submit([Job("J1", (_plan(),))])


def _wound_site():
    """The job book's deadlock site: T3 and T5 both begin at hand-off spot c (issue 17)."""
    tasks = {"T2": (["b"], 1.0), "T5": (["e", "c"], 0.15), "T3": (["a", "c"], 0.15)}
    return site_from_dict({
        "site": {"name": "wound"}, "distributor": {"neighbours": ["R1"]},
        "resources": [{"id": r, "handoff": r == "c"} for r in ("a", "b", "c", "e")],
        "tasks": [{"id": t, "resources": rs, "duration_s": d, "program": [{"op": "sort"}]}
                  for t, (rs, d) in tasks.items()],
        "nodes": [{"id": "R1", "kind": "robot", "driver": "timed", "neighbours": ["X1"]},
                  {"id": "X1", "kind": "relay", "neighbours": ["R1"]}],
    }, "<wound site>")


async def test_moving_a_task_before_the_agent_holding_its_spot_recalls_that_agent_and_every_task_runs():
    # J1 = T2, T5, T3 on one robot: T5's agent goes out at once and holds c. "move T3 after T2"
    # while T2 runs puts T3 (a, c) before it: without wound-wait the robot waited for T3's
    # agent and T3's agent for c for ever. T5's agent is called back and queued again.
    site = _wound_site()
    async with memory_run(site, events_path=None) as run:
        run.distributor.submit([Job("J1", (("T2", "T5", "T3"),))])
        await _wait(run, "agent_released", agent="J1:0:T5")
        await _wait(run, "task_start", job="J1", task="T2")
        t = run.distributor.transport  # over the wire, as `teop edit move T3 --after T2` sends it
        reply = json.loads(await t.request(t.key("jdist", "edit"),
                                           json.dumps({"kind": "move", "task": "T3", "after": "T2"}).encode(),
                                           timeout=5.0))
        assert reply["version"] == 1, reply
        recalled = await _wait(run, "agent_recalled", agent="J1:0:T5")
        records = await _finish(run, ["J1"])
    assert "J1:0:T3" in recalled["reason"] and "c" in recalled["reason"]
    assert _ran(records, "J1") == ["T2", "T3", "T5"]
    back = next(r for r in kinds(records, "agent_returned") if r["agent"] == "J1:0:T5")
    assert not back["ok"] and sorted(back["resources"]) == ["c", "e"]  # home unstarted, c given back
    got_c = [r["agent"] for r in kinds(records, "agent_released") if "c" in r["resources"]]
    assert got_c == ["J1:0:T5", "J1:0:T3", "J1:0:T5#2"]


async def test_an_insert_into_an_older_job_recalls_the_younger_jobs_agent_holding_its_resource():
    # One robot, J0 = T1, T4 running; J1 = T2, X, T3 waits for the robot, but its X agent is out
    # already and holds psiX. Inserting X after T1 puts J0's new X agent first in line for psiX:
    # without wound-wait J0's robot waited for it, and J1's X agent for J1's turn, for ever.
    site = _site(tasks=4, seconds=0.5)
    async with memory_run(site, events_path=None) as run:
        jd = run.distributor
        jd.edit(Edit("insert", "X", after="T2", **X))
        jd.submit([Job("J0", (("T1", "T4"),)), Job("J1", (("T2", "T3"),))])
        await _wait(run, "agent_released", agent="J1:0:X")
        await _wait(run, "task_start", job="J0", task="T1")
        jd.edit(Edit("insert", "X", after="T1"))
        recalled = await _wait(run, "agent_recalled", agent="J1:0:X")
        records = await _finish(run, ["J0", "J1"])
    assert recalled["reason"] == "J0:0:X comes first and needs psiX"
    assert _ran(records, "J0") == ["T1", "X", "T4"]
    assert _ran(records, "J1") == ["T2", "X", "T3"]
    starts = {(r["job"], r["task"]): r["agent"] for r in kinds(records, "task_start")}
    assert starts[("J1", "X")] == "J1:0:X#2"  # the copy queued again ran it
