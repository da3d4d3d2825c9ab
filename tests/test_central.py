"""The centralized baseline of Fig. 3 (teop_hw.central) and ``teop bench central``."""

from __future__ import annotations

import random
from collections import Counter
from typing import Any

import pytest

from teop_hw.bench import ideal_makespan_slots
from teop_hw.bench_central import bench_central, emulation_site_dict, grant_overlaps, pipeline_jobs, to_toml
from teop_hw.central import Scheduler, simulate
from teop_hw.checker import check_records
from teop_hw.config import site_from_dict
from teop_hw.model import Job, Site
from teop_hw.transport import Transport

ROWS = {"tasks_per_job", "agents_s_per_task", "central_s_per_task", "agents_msgs_per_task",
        "central_msgs_per_task"}


def multi_site(resources: int, tasks: int, robots: int, seed: int) -> Site:
    """Tasks holding one to three of a few resources: a contended, multi-resource site."""
    rng = random.Random(seed)
    specs = [{"id": f"T{i}", "resources": rng.sample([f"r{k}" for k in range(resources)], rng.randint(1, 3)),
              "duration_s": rng.choice([1.0, 2.0, 3.5]), "program": [{"op": "sort"}]} for i in range(tasks)]
    return site_from_dict(emulation_site_dict(robots * 3, 0, robots=robots, task_specs=specs), "<multi>")


def random_jobs(site: Site, n: int, seed: int) -> list[Job]:
    rng = random.Random(seed)
    ids = list(site.tasks)
    jobs = []
    for j in range(n):
        seqs = tuple(tuple(rng.sample(ids, rng.randint(1, 4))) for _ in range(rng.randint(1, 2)))
        jobs.append(Job(f"J{j}", seqs))
    return jobs


@pytest.mark.parametrize("seed", range(6))
def test_the_scheduler_never_grants_a_resource_twice_and_runs_every_task_once(seed: int) -> None:
    site = multi_site(resources=4, tasks=8, robots=4, seed=seed)
    jobs = random_jobs(site, 12, seed)
    records = simulate(site, jobs, [n.id for n in site.robot_nodes])
    report = check_records(records)  # the independent checker: exclusion, order, exactly once, binding
    assert report.ok, report.violations[:5]
    ran = Counter((r["job"], r["seq"], r["task"]) for r in records if r["kind"] == "task_end")
    want = Counter((j.id, i, t) for j in jobs for i, s in enumerate(j.sequences) for t in s)
    assert ran == want
    assert {r["job"] for r in records if r["kind"] == "job_done"} == {j.id for j in jobs}


def test_grants_follow_releases_in_the_grant_log() -> None:
    site = multi_site(resources=3, tasks=6, robots=5, seed=11)
    sched = Scheduler(site, clock=iter(range(10**6)).__next__)
    jobs = random_jobs(site, 10, 3)
    grants = sched.submit(jobs)[1]
    for robot in [n.id for n in site.robot_nodes]:
        grants += sched.ready(robot)
    while grants:  # finish the oldest grant first, like robots of equal speed
        robot, order = grants.pop(0)
        grants += sched.done(robot, order["job"], order["task"])
    assert sched.grant_log and grant_overlaps(sched.grant_log) == []
    assert len(sched.finished) == len(jobs) and not sched.holder and not sched.bound


def test_grant_overlaps_finds_a_double_grant() -> None:
    log = [(0.0, "grant", "psi1", "R1"), (1.0, "grant", "psi1", "R2"), (2.0, "release", "psi1", "R1")]
    assert grant_overlaps(log) == ["psi1 granted to R2 at 1.000 while R1 held it"]


def test_the_zero_overhead_schedule_is_the_ideal_pipeline() -> None:
    # bench.ideal_makespan_slots is an independent formula for K robots, J jobs of N tasks
    for k, j, n in [(1, 3, 4), (2, 4, 4), (3, 4, 4), (4, 4, 4), (10, 10, 5), (4, 6, 3)]:
        site = site_from_dict(emulation_site_dict(max(20, 3 * k), n, robots=k), "<pipe>")
        records = simulate(site, pipeline_jobs(n, j, "x"), [r.id for r in site.robot_nodes])
        end = max(r["ts"] for r in records if r["kind"] == "task_end")
        assert end == pytest.approx(ideal_makespan_slots(k, j, n) * 2.0), (k, j, n)


def test_a_failed_task_fails_its_job_and_frees_its_resources() -> None:
    site = site_from_dict(emulation_site_dict(20, 3, robots=2), "<fail>")
    sched = Scheduler(site)
    _, grants = sched.submit([Job("J1", (("T1", "T2"), ("T3",))), Job("J2", (("T1",),))])
    grants += sched.ready("N00") + sched.ready("N10")
    assert {(r, o["task"]) for r, o in grants} == {("N00", "T1"), ("N10", "T3")}
    grants = sched.done("N00", "J1", "T1", ok=False, reason="motor stalled")
    assert grants == [("N00", {"job": "J2", "seq": 0, "task": "T1"})]  # psi1 is free again, J2 admitted
    assert "J1" not in sched.finished  # N10 still runs T3 of J1
    sched.done("N10", "J1", "T3")
    assert sched.finished["J1"].startswith("T1 failed on N00")
    with pytest.raises(ValueError):
        sched.done("N10", "J2", "T1")  # never granted to N10


def test_generated_site_round_trips_through_toml(tmp_path) -> None:
    import tomllib

    data = emulation_site_dict(100, 12, policy="guided")
    site = site_from_dict(tomllib.loads(to_toml(data)), tmp_path / "s.toml")
    kinds = Counter(n.kind.value for n in site.nodes.values())
    assert kinds == {"robot": 10, "resource": 10, "relay": 80}
    assert len(site.tasks) == 12 and site.migration.policy == "guided"


async def test_bench_central_rows_and_counts() -> None:
    ask = Transport.ask
    data = await bench_central([2, 4], nodes=12, jobs=3, robots=2, time_scale=0.02, policy="guided", out=_Null())
    assert Transport.ask is ask  # the counter put the transport back
    rows: list[dict[str, Any]] = data["rows"]
    assert [r["tasks_per_job"] for r in rows] == [2, 4]
    for r in rows:
        assert ROWS <= r.keys()
        assert r["agents_s_per_task"] >= 2.0 * 0.98 and r["central_s_per_task"] >= 2.0 * 0.98  # a task lasts 2 s
        assert r["agents_msgs_per_task"] > 0 and r["central_msgs_per_task"] > 0
        assert r["agents_hops_per_task"] > 0
    totals = [r["central_msgs_per_task"] * r["tasks_per_job"] for r in rows]
    assert totals[1] > totals[0]  # more tasks, more messages
    # Section 7.1.1: a begin and a done (each a query and a reply) for every task at the least
    assert all(r["central_msgs_per_task"] >= 3.5 for r in rows)  # (a batch's first go answers a ready)
    for r in rows:  # the batched design in the same run: the go in the reply to the end, one put per pass
        assert r["central_batched_s_per_task"] >= 2.0 * 0.98
        assert 1.5 <= r["central_batched_msgs_per_task"] < r["central_msgs_per_task"]
    assert data["agents_check"] == "ok" and data["central_check"] == "ok" and data["central_batched_check"] == "ok"
    assert data["central_overlaps"] == [] and data["central_batched_overlaps"] == []


class _Null:
    def write(self, _s: str) -> int:
        return 0

    def flush(self) -> None:
        pass


async def test_sweep_runs_the_server_and_its_robots_in_their_own_processes() -> None:
    from teop_hw.bench_central import bench_sweep

    rows = await bench_sweep([2], [0.02], nodes=12, processes=1, policy="guided", out=_Null())
    (row,) = rows
    assert row["central_finished"] and row["agents_finished"]
    assert row["offered_tasks_per_s"] == 100.0
    # 2 robots of 20 ms tasks cannot finish more than 100 tasks a second, nor none
    assert 0 < row["central_tasks_per_s"] <= 100 * 1.1 and 0 < row["agents_tasks_per_s"] <= 100 * 1.1
    assert row["central_server_requests"] >= 3 * 2 * 2  # a done report for every task at the least
    assert row["central_server_cpu_ms_per_task"] > 0
    assert row["central_robot_processes_cpu_pct"] > 0  # the robots ran in a process of their own
    assert row["agents_host_processes_cpu_pct"] == 0  # processes=1: the agents' hosts ran in this one
    assert row["central_batched_finished"] and 0 < row["central_batched_tasks_per_s"] <= 100 * 1.1
    for side in ("agents", "central", "central_batched"):  # every process of the side counted
        per_core = row[f"{side}_tasks_per_s_per_core"]
        assert per_core is not None and per_core >= row[f"{side}_tasks_per_s"] / 4  # at most 4 cores busy
