"""A lost robot holds its ground, on the paper warehouse (4 timed robots, 8 jobs of T1..T4,
the robot under attack in a process of its own; time scale 0.1, so tasks last 0.9-1.4 s).

kill -9 of a robot's host during a task and between two tasks: no robot starts a task on a
zone the lost robot's agent held until the operator cleared it; then every job ends and the
checker is clean. A host restarted from scratch learns that its robot is held and stays out
of service; ``clear --then restart`` has the robot run the task again from its start. Agents
booked for the lost robot do not walk while it is down (hops per agent per second printed).
"""

from __future__ import annotations

import time
from collections import Counter

from .harness import CONFIGS, FaultSite, Nemesis, Record, held_then_cleared, judge

WAREHOUSE = CONFIGS / "paper-warehouse-timed.toml"
JOBS = [f"J-{i}" for i in range(1, 9)]
BOUND_S = 60.0


def _site(make_site) -> FaultSite:
    return make_site(WAREHOUSE, time_scale=0.1).start(own=["R2"])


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
    hit = fs.wait_event(lambda r: r.get("kind") == "task_start" and r.get("robot") == "R2"
                        and r.get("task") == "T2", 40, what="T2 starting on R2")
    time.sleep(0.2)
    t_kill = Nemesis(fs).kill9(fs.hosts["R2"])
    held = held_then_cleared(fs, "R2", hit["job"], t_kill, "fail")
    m = fs.site.migration
    decided = float(held["ts"]) - t_kill
    print(f"\nkill -9 R2 during T2 of {hit['job']}: ground held after {decided:.2f} s "
          f"(goal lease {m.lease_s:g} + safety {m.safety_delay_s:g} + 1 s) on {held['resources']}")
    assert decided < m.lease_s + m.safety_delay_s + 1.0
    assert set(held["resources"]) == {"line_zone", "rack"}
    v = judge(fs, JOBS, fs.submit_result(sub, BOUND_S + 5))
    assert list(v.failed) == [hit["job"]] and "chose to fail" in v.failed[hit["job"]], v.failed
    assert len(v.done) == len(JOBS) - 1


def test_kill_9_between_two_tasks_holds_what_its_booked_agent_holds_and_no_agent_walks(make_site):
    fs = _site(make_site)
    sub = _submit(fs)
    end = fs.wait_event(lambda r: r.get("kind") == "task_end" and r.get("robot") == "R2"
                        and r.get("task") == "T1", 40, what="T1 ending on R2")
    t_kill = Nemesis(fs).kill9(fs.hosts["R2"])
    job = end["job"]
    lost = fs.wait_event(lambda r: r.get("kind") == "robot_lost" and r.get("robot") == "R2", 30,
                         what="R2 declared lost")
    time.sleep(0.5)
    held = [r for r in fs.records() if r.get("kind") == "resources_held" and r.get("robot") == "R2"
            and r.get("cause") == "lost"]
    if held:  # its T2 agent was booked for it: it may have started it unclaimed
        assert held[0]["job"] == job and held[0]["started"] is False
        held_then_cleared(fs, "R2", job, t_kill, "fail")
    rates = _hop_rates(fs.records() + fs.watched(), job, t_kill, float(lost["ts"]))
    print(f"\nkill -9 R2 after T1 of {job}: lost after {float(lost['ts']) - t_kill:.2f} s; "
          f"{'ground held' if held else 'nothing held (its next agent waited at J_Dist)'}; "
          f"most hops in one second per agent of {job} until then: {rates or 'none'}")
    assert max(rates.values(), default=0) <= 3, f"agents of {job} walked while R2 was down: {rates}"
    v = judge(fs, JOBS, fs.submit_result(sub, BOUND_S + 5))
    assert len(v.done) + len(v.failed) == len(JOBS)
    assert [j for j in v.failed if j != job] == [], v.failed


def test_a_host_restarted_from_scratch_stays_held_and_restart_runs_the_task_again(make_site):
    fs = _site(make_site)
    sub = _submit(fs)
    hit = fs.wait_event(lambda r: r.get("kind") == "task_start" and r.get("robot") == "R2"
                        and r.get("task") == "T2", 40, what="T2 starting on R2")
    time.sleep(0.2)
    nem = Nemesis(fs)
    nem.kill9(fs.hosts["R2"])
    fs.wait_event(lambda r: r.get("kind") == "resources_held" and r.get("robot") == "R2"
                  and r.get("cause") == "lost", 30, what="R2's ground held")
    nem.restart(fs.hosts["R2"])  # memory gone: it cannot say where the robot stands
    back = fs.wait_event(lambda r: r.get("kind") == "robot_reconnected" and r.get("robot") == "R2", 30,
                         what="R2 back")
    assert back["held"] is True
    time.sleep(1.0)
    assert not [r for r in fs.records() if r.get("kind") == "task_start" and r.get("robot") == "R2"
                and float(r["ts"]) > float(back["ts"])], "a held robot took work before it was cleared"
    assert "stays out of service" in fs.hosts["R2"].stderr
    out = fs.clear("R2", "restart")  # the operator put R2 back at the start of the line zone
    assert out.returncode == 0 and "runs its task again from the start" in out.stdout, out.stdout + out.stderr
    v = judge(fs, JOBS, fs.submit_result(sub, BOUND_S + 5))
    assert v.done == JOBS, v.failed
    again = [r for r in v.records if r["kind"] == "task_start" and r["job"] == hit["job"] and r["task"] == "T2"]
    assert [r["robot"] for r in again] == ["R2", "R2"] and again[1].get("rerun") is True
