"""No fault: the harness itself runs a clean site of one process per node."""

from __future__ import annotations

from .harness import CONFIGS, judge


def test_a_site_of_processes_without_faults_runs_clean(make_site):
    fs = make_site(CONFIGS / "fault-chain4.toml").start()
    sub = fs.submit(fs.jobs_file(8), timeout_s=20)
    res = fs.submit_result(sub, 25)
    jobs = [f"J-{i}" for i in range(1, 9)]
    v = judge(fs, jobs, res)
    assert v.done == jobs and res.accepted == jobs
    robots = {r["robot"] for r in v.records if r["kind"] == "task_start"}
    assert len(robots) >= 2, f"only {robots} worked: no pipeline"
