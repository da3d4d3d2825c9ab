"""A lost robot holds its ground, on the paper warehouse (4 timed robots, 8 jobs of T1..T4,
each robot's host in a process of its own; time scale 0.1, so tasks last 0.9-1.4 s).

kill -9 of a robot's host during a task and between two tasks: no robot starts a task on a
zone the lost robot's agent held until the operator cleared it; then every job ends and the
checker is clean. A host restarted from scratch learns that its robot is held and stays out
of service; ``clear --then restart`` has the robot run the task again from its start. Agents
booked for the lost robot do not walk while it is down (hops per agent per second printed).
"""

from __future__ import annotations

import time
from collections import Counter

import pytest

from .harness import CONFIGS, FaultSite, Nemesis, Record, held_then_cleared, judge

WAREHOUSE = CONFIGS / "paper-warehouse-timed.toml"
JOBS = [f"J-{i}" for i in range(1, 9)]
BOUND_S = 60.0


def _site(make_site) -> FaultSite:
    return make_site(WAREHOUSE, time_scale=0.1).start(own=["R1", "R2", "R3", "R4"])


def _first(fs: FaultSite, kind: str, task: str) -> Record:
    """The first ``kind`` record of ``task`` on any robot (which robot takes a job is the walk's choice)."""
    return fs.wait_event(lambda r: r.get("kind") == kind and r.get("task") == task and r.get("robot"), 40,
                         what=f"{kind} of {task}")


def _submit(fs: FaultSite):
    return fs.submit(fs.jobs_file(len(JOBS), ("T1", "T2", "T3", "T4")), timeout_s=BOUND_S)


def _hop_rates(records: list[Record], job: str, t0: float, t1: float) -> dict[str, int]:
    """The most hops each agent of ``job`` made in any one second between t0 and t1."""
    hops = sorted((float(r["ts"]), r["agent"]) for r in records if r.get("kind") == "agent_hop"
                  and str(r.get("agent", "")).startswith(job + ":") and t0 <= float(r["ts"]) <= t1)
    worst: Counter[str] = Counter()
    for i, (ts, agent) in enumerate(hops):
        n = sum(1 for t, a in hops[i:] if a == agent and t < ts + 1.0)
        worst[agent] = max(worst[agent], n)
    return dict(worst)


def test_kill_9_during_a_task_holds_the_zone_until_the_operator_clears_it(make_site):
    fs = _site(make_site)
    sub = _submit(fs)
    hit = _first(fs, "task_start", "T2")
    R = hit["robot"]
    time.sleep(0.2)  # the fault's moment: 0.2 s into the task
    t_kill = Nemesis(fs).kill9(fs.hosts[R])
    held = held_then_cleared(fs, R, hit["job"], t_kill, "fail")
    m = fs.site.migration
    decided = float(held["ts"]) - t_kill
    print(f"\nkill -9 {R} during T2 of {hit['job']}: ground held after {decided:.2f} s "
          f"(goal lease {m.lease_s:g} + safety {m.safety_delay_s:g} + 1 s) on {held['resources']}")
    assert decided < m.lease_s + m.safety_delay_s + 1.0
    assert set(held["resources"]) == {"line_zone", "rack"}
    rates = _hop_rates(fs.records() + fs.watched(), hit["job"], t_kill, float(held["ts"]) + 1.0)
    print(f"most hops in one second per agent of {hit['job']} while {R} was down: {rates or 'none'}")
    assert max(rates.values(), default=0) <= 3, f"agents walked while {R} was down: {rates}"
    v = judge(fs, JOBS, fs.submit_result(sub, BOUND_S + 5))
    assert list(v.failed) == [hit["job"]] and "chose to fail" in v.failed[hit["job"]], v.failed
    assert len(v.done) == len(JOBS) - 1


def test_kill_9_between_two_tasks_holds_what_its_booked_agent_holds_and_no_agent_walks(make_site):
    fs = _site(make_site)
    sub = _submit(fs)
    end = _first(fs, "task_end", "T1")
    R = end["robot"]
    job = end["job"]
    # The moment: T1's agent is home, T2's may be waiting for the line zone.
    fs.wait_event(lambda r: r.get("kind") == "agent_returned" and r.get("agent") == f"{job}:0:T1", 20,
                  what="T1's agent home")
    t_kill = Nemesis(fs).kill9(fs.hosts[R])
    lost = fs.wait_event(lambda r: r.get("kind") == "robot_lost" and r.get("robot") == R, 30,
                         what="the robot declared lost")
    time.sleep(0.5)  # the decision after the loss has its moment to be logged (held or not: both are right)
    held = [r for r in fs.records() if r.get("kind") == "resources_held" and r.get("robot") == R
            and r.get("cause") == "lost"]
    if held:  # its T2 agent was out for it: started (its lease said so) or booked, maybe started unclaimed
        assert held[0]["job"] == job and held[0]["task"] == "T2"
        held_then_cleared(fs, R, job, t_kill, "fail")
    rates = _hop_rates(fs.records() + fs.watched(), job, t_kill, float(lost["ts"]))
    print(f"\nkill -9 {R} after T1 of {job}: lost after {float(lost['ts']) - t_kill:.2f} s; "
          f"{'ground held' if held else 'nothing held (its next agent waited at J_Dist)'}; "
          f"most hops in one second per agent of {job} until then: {rates or 'none'}")
    assert max(rates.values(), default=0) <= 3, f"agents of {job} walked while {R} was down: {rates}"
    v = judge(fs, JOBS, fs.submit_result(sub, BOUND_S + 5))
    assert len(v.done) + len(v.failed) == len(JOBS)
    assert [j for j in v.failed if j != job] == [], v.failed


def test_a_host_restarted_from_scratch_stays_held_and_restart_runs_the_task_again(make_site):
    fs = _site(make_site)
    sub = _submit(fs)
    hit = _first(fs, "task_start", "T2")
    R = hit["robot"]
    time.sleep(0.2)  # the fault's moment: 0.2 s into the task
    nem = Nemesis(fs)
    nem.kill9(fs.hosts[R])
    fs.wait_event(lambda r: r.get("kind") == "resources_held" and r.get("robot") == R
                  and r.get("cause") == "lost", 30, what="the robot's ground held")
    nem.restart(fs.hosts[R])  # memory gone: it cannot say where the robot stands
    back = fs.wait_event(lambda r: r.get("kind") == "robot_reconnected" and r.get("robot") == R, 30,
                         what="the robot back")
    assert back["held"] is True
    time.sleep(1.0)  # the behaviour under test: for a second the held robot takes no work
    assert not [r for r in fs.records() if r.get("kind") == "task_start" and r.get("robot") == R
                and float(r["ts"]) > float(back["ts"])], "a held robot took work before it was cleared"
    assert "stays out of service" in fs.hosts[R].stderr
    out = fs.clear(R, "restart")  # the operator put the robot back at the start of the line zone
    assert out.returncode == 0 and "runs its task again from the start" in out.stdout, out.stdout + out.stderr
    v = judge(fs, JOBS, fs.submit_result(sub, BOUND_S + 5))
    assert v.done == JOBS, v.failed
    again = [r for r in v.records if r["kind"] == "task_start" and r["job"] == hit["job"] and r["task"] == "T2"]
    assert [r["robot"] for r in again] == [R, R] and again[1].get("rerun") is True


@pytest.mark.parametrize("frozen_s", [pytest.param(4.0, marks=pytest.mark.full_length), 8.0,
                                      pytest.param(20.0, marks=[pytest.mark.slow, pytest.mark.full_length])],
                         ids=["4s", "8s", "20s"])
def test_sigstop_mid_task_fails_no_job_and_nobody_enters_the_zone(make_site, frozen_s):
    fs = _site(make_site)
    sub = _submit(fs)
    hit = _first(fs, "task_start", "T2")
    R = hit["robot"]
    time.sleep(0.2)  # the fault's moment: 0.2 s into the task
    nem = Nemesis(fs)
    t_stop = nem.stop(fs.hosts[R])
    time.sleep(frozen_s)  # the fault's length
    t_cont = nem.cont(fs.hosts[R])
    v = judge(fs, JOBS, fs.submit_result(sub, BOUND_S + 5))
    assert v.done == JOBS, f"{R} was frozen {frozen_s:g} s and came back: no job may fail ({v.failed})"
    assert not [r for r in v.records if r["kind"] == "task_start" and r.get("rerun")]
    end = next(r for r in v.records if r["kind"] == "task_end" and r["robot"] == R
               and r["job"] == hit["job"] and r["task"] == "T2")
    intruders = [r for r in v.records if r["kind"] == "task_start" and r["robot"] != R
                 and t_stop < float(r["ts"]) < float(end["ts"]) and {"line_zone", "rack"} & set(r["resources"])]
    assert not intruders, f"a task started in {R}'s zone while it stood there: {intruders}"
    back = [r for r in v.records if r["kind"] == "robot_resumed" and r["robot"] == R]
    moved = [r for r in v.records if r["kind"] == "lease_renewed" and r["robot"] == R and float(r["ts"]) > t_cont]
    again = f"{float(moved[0]['ts']) - t_cont:.2f} s" if moved else "no lease gate call"
    print(f"\nSIGSTOP {R} {frozen_s:g} s during T2 of {hit['job']}: "
          f"{'declared lost, resumed' if back else 'not declared lost'}; moving again after SIGCONT: {again}")
    if frozen_s > fs.site.migration.lease_s + fs.site.migration.safety_delay_s + 1.0:
        assert back, "frozen past lease + safety: the robot must have been declared lost and resumed"
    if moved:
        assert float(moved[0]["ts"]) - t_cont < 1.0, "a robot that came back moves again within 1 s"
