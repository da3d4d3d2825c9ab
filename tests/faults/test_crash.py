"""Hosts and the distributor killed with ``kill -9`` (and restarted), links cut for good.

A robot host killed mid-task: the other jobs finish; the interrupted job is re-run at once
(its tasks are idempotent and hold only data locks) or its robot holds its ground until the
operator clears it and chooses (here: fail the job); the time from the kill to that decision
is measured against the goal: lease + safety delay + under 1 s.
"""

from __future__ import annotations

import time

import pytest

from .harness import CONFIGS, FaultSite, Nemesis, Record, decision_after, held_then_cleared, judge

JOBS = [f"J-{i}" for i in range(1, 9)]
BOUND_S = 20.0  # 8 jobs of 1.2 s on 4 robots take ~3 s; the rest is room for recovery


def _nth_start(fs: FaultSite, n: int, *, task: str | None = None, robots: set[str] | None = None) -> Record:
    seen: list[Record] = []

    def pred(r: Record) -> bool:
        if r.get("kind") != "task_start" or (task and r.get("task") != task) \
                or (robots and r.get("robot") not in robots):
            return False
        if r not in seen:
            seen.append(r)
        return len(seen) >= n

    return fs.wait_event(pred, 20, what=f"task_start #{n}" + (f" of {task}" if task else ""))


def _mid_task(fs: FaultSite, **kw) -> Record:
    """A task that has just started (and not ended): the moment to hurt its robot."""
    start = _nth_start(fs, 1, **kw)
    time.sleep(0.1)  # the fault's moment: a task lasts 0.4 s, well inside it
    ended = [r for r in fs.tail.poll() + fs.tail.records if r.get("kind") == "task_end"
             and (r.get("job"), r.get("task"), r.get("robot")) == (start["job"], start["task"], start["robot"])]
    assert not ended, f"the task ended before the fault could hit it: {start}"
    return start


def _decision(what: str, fs: FaultSite, t_fault: float, job: str) -> tuple[Record | None, float]:
    """The first decision about ``job`` after the fault, printed (before any other check can fail)."""
    rec = decision_after(fs.records() + fs.watched(), t_fault, job)
    m = fs.site.migration
    goal = m.lease_s + m.safety_delay_s + 1.0
    took = float(rec["ts"]) - t_fault if rec is not None else float("inf")
    print(f"\n{what}: {took:.2f} s from the fault to the decision ({rec['kind'] if rec else 'none'}); "
          f"goal lease {m.lease_s:g} + safety {m.safety_delay_s:g} + 1 = {goal:g} s")
    return rec, goal


def _assert_decided(what: str, decision: tuple[Record | None, float], t_fault: float, job: str) -> None:
    rec, goal = decision
    assert rec is not None, f"{what}: no decision about {job} (job_failed, a re-run or agent_fenced) in the log"
    took = float(rec["ts"]) - t_fault
    assert took < goal + 0.5, f"{what}: the decision took {took:.2f} s (goal {goal:g} s): {rec}"


@pytest.mark.parametrize("site_file", ["fault-chain4.toml", "fault-chain4-idempotent.toml"],
                         ids=["fails-its-job", "idempotent-rerun"])
def test_robot_host_killed_mid_task(make_site, where, site_file):
    if where == "netns" and site_file == "fault-chain4.toml":
        pytest.skip("one namespace variant (the re-run) is enough")
    fs = make_site(CONFIGS / site_file, where=where).start(own=["X1", "R1"])
    idempotent = all(getattr(t, "idempotent", False) for t in fs.site.tasks.values())
    sub = fs.submit(fs.jobs_file(len(JOBS)), timeout_s=BOUND_S)
    hit = _mid_task(fs, task="T2", robots={"R1"})  # R1 takes the first job
    t_kill = Nemesis(fs).kill9(fs.hosts[hit["robot"]])
    if not idempotent:
        held_then_cleared(fs, hit["robot"], hit["job"], t_kill, "fail")
    res = fs.submit_result(sub, BOUND_S + 5)
    job = hit["job"]
    what = f"kill -9 {hit['robot']} during {hit['task']} of {job}"
    decision = _decision(what, fs, t_kill, job)
    v = judge(fs, JOBS, res)
    others = [j for j in JOBS if j != job]
    assert [j for j in others if j not in v.done] == [], f"jobs not on the killed robot failed: {v.failed}"
    _assert_decided(what, decision, t_kill, job)
    if idempotent:
        reruns = [r for r in v.records if r["kind"] == "task_start" and r["job"] == job and r.get("rerun")]
        assert job in v.done and reruns, f"{job}'s tasks are idempotent: it must be re-run and done ({v.failed})"
        assert all(r["robot"] != hit["robot"] for r in reruns), "re-run on the dead robot"
    else:
        assert job in v.failed, f"{job} lost its robot mid-task and is not idempotent: it must fail"


def test_relay_host_killed_and_restarted(make_site, where):
    fs = make_site(CONFIGS / "fault-chain4.toml", where=where).start(own=["X1"])
    nem = Nemesis(fs)
    relay = fs.hosts["X1"]
    sub = fs.submit(fs.jobs_file(len(JOBS)), timeout_s=BOUND_S)
    _nth_start(fs, 2)
    # An agent on the relay right now: it is lost with the process.
    fs.wait_event(lambda r: r.get("kind") == "agent_hop" and r.get("dst") == "X1" and
                  float(r.get("ts", 0)) > time.time() - 0.05, 20, what="an agent entering the relay")
    nem.kill9(relay)
    time.sleep(1.0)  # the fault's length: the relay is down a second
    nem.restart(relay)
    res = fs.submit_result(sub, BOUND_S + 5)
    v = judge(fs, JOBS, res)
    assert v.done == JOBS, f"no robot was lost, yet jobs failed: {v.failed}"


def test_distributor_killed_and_restarted_with_its_state(make_site, where):
    fs = make_site(CONFIGS / "fault-chain4.toml", where=where, state=True).start(own=["X1"])
    nem = Nemesis(fs)
    jd = fs.procs["jdist"]
    sub = fs.submit(fs.jobs_file(len(JOBS)), timeout_s=BOUND_S)
    _nth_start(fs, 5)
    nem.kill9(jd)
    time.sleep(0.5)  # the fault's length: J_Dist is down half a second
    nem.restart(jd)
    res = fs.submit_result(sub, BOUND_S + 5)
    v = judge(fs, JOBS, res)
    assert v.done == JOBS, f"J_Dist came back with its state: every job must be done ({v.failed})"
    submitted = {r["job"] for r in v.records if r["kind"] == "job_submitted"}
    assert submitted == set(JOBS), f"the restart lost the log written before the crash: {sorted(submitted)}"
    for job in JOBS:
        for task in ("T1", "T2", "T3"):
            runs = [r for r in v.records if r["kind"] == "task_start" and r["job"] == job and r["task"] == task]
            unmarked = [r for r in runs[1:] if not r.get("rerun")]
            assert not unmarked, f"{task} of {job} ran {len(runs)} times, unmarked: {unmarked}"


def test_robot_link_down_for_good(make_site):
    """A robot's cable pulled mid-task and never plugged back: its job fails with a reason
    (the site's tasks are not idempotent), the others finish, the decision is timed."""
    fs = make_site(CONFIGS / "fault-chain4.toml", where="netns").start()
    sub = fs.submit(fs.jobs_file(len(JOBS)), timeout_s=BOUND_S)
    hit = _mid_task(fs, task="T2", robots={"R1"})
    t_cut = Nemesis(fs).link_down(hit["robot"])
    held_then_cleared(fs, hit["robot"], hit["job"], t_cut, "fail")  # the cable stays out: the operator decides
    res = fs.submit_result(sub, BOUND_S + 5)
    job = hit["job"]
    what = f"link of {hit['robot']} down during {hit['task']} of {job}"
    decision = _decision(what, fs, t_cut, job)
    v = judge(fs, JOBS, res)
    assert [j for j in JOBS if j != job and j not in v.done] == [], f"jobs not on the cut robot failed: {v.failed}"
    assert job in v.failed, f"{job} lost its robot mid-task for good: it must fail with a reason"
    _assert_decided(what, decision, t_cut, job)


@pytest.mark.slow
@pytest.mark.parametrize("down_s", [1.5, 6.0], ids=["within-lease", "past-lease"])
def test_robot_link_down_and_up_again(make_site, down_s):
    """A robot's cable out mid-task and back in: within the lease nothing changes; past lease
    + safety delay the robot was declared lost and held its ground, and, back on the network
    before anyone cleared it, carries on: every job done, nothing re-run, the checker clean."""
    fs = make_site(CONFIGS / "fault-chain4.toml", where="netns").start()
    nem = Nemesis(fs)
    sub = fs.submit(fs.jobs_file(len(JOBS)), timeout_s=BOUND_S)
    _mid_task(fs, task="T2", robots={"R1"})
    nem.link_down("R1")
    time.sleep(down_s)  # the fault's length
    nem.link_up("R1")
    v = judge(fs, JOBS, fs.submit_result(sub, BOUND_S + 5))
    assert v.done == JOBS, f"R1 came back after {down_s} s; no job may fail: {v.failed}"
    reruns = [r for r in v.records if r["kind"] == "task_start" and r.get("rerun")]
    assert not reruns, f"R1 came back and carried on, yet tasks were re-run: {reruns}"
    m = fs.site.migration
    if down_s > m.lease_s + m.safety_delay_s:
        assert [r for r in v.records if r["kind"] == "robot_resumed" and r["robot"] == "R1"], \
            "R1 was away past lease + safety: it must have been declared lost and resumed"
