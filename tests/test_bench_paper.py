"""``teop bench fig9`` and ``teop bench pipelines``: shapes, and what a broken scheduler would break."""

from __future__ import annotations

from collections import Counter
from typing import Any

import pytest

from teop_hw.bench_central import emulation_site_dict
from teop_hw.bench_paper import (
    bench_fig9,
    bench_pipelines,
    fig9_jobs,
    parallel_jobs,
    parallel_specs,
    shared_jobs,
    shared_specs,
)
from teop_hw.central import simulate
from teop_hw.config import site_from_dict

T = 2.0  # every generated task lasts 2 site seconds


class _Null:
    def write(self, _s: str) -> int:
        return 0

    def flush(self) -> None:
        pass


def test_the_zero_overhead_schedules_match_the_paper() -> None:
    # Section 5.5: n tasks with a resource each and n robots: m jobs take m * t
    site = site_from_dict(emulation_site_dict(20, 0, robots=4, task_specs=parallel_specs(4, T)), "<par>")
    recs = simulate(site, parallel_jobs(4, 3), [n.id for n in site.robot_nodes])
    assert max(r["ts"] for r in recs) == pytest.approx(3 * T)
    # Fig. 9: the two sequences of a mixed job run at once on two robots when nothing holds them up
    site = site_from_dict(emulation_site_dict(30, 5, robots=3), "<fig9>")
    recs = simulate(site, fig9_jobs()[:2], [n.id for n in site.robot_nodes])
    j2 = [r for r in recs if r.get("job") == "J2" and r["kind"] == "task_start"]
    assert len({r["robot"] for r in j2}) == 2


async def test_fig9_runs_every_task_once_on_both_and_respects_the_resources() -> None:
    data = await bench_fig9(nodes=20, robots=3, time_scale=0.02, policy="guided", out=_Null())
    assert data["bench"] == "fig9" and [j["job"] for j in data["jobs"]] == [f"J{i}" for i in range(1, 7)]
    assert data["tasks_run"] == {"agents": 30, "central": 30}
    assert data["agents_check"] == "ok" and data["central_check"] == "ok" and data["central_overlaps"] == []
    # psi1 serves T1 of all six jobs one after another, and the last of them still has at least
    # two tasks to run (four if it is J6, as FIFO admission makes it): a makespan below that
    # would prove two robots held one resource at once
    assert data["makespan_s"]["agents"] >= (6 + 2) * T * 0.98
    assert data["makespan_s"]["central"] >= (6 + 4) * T * 0.98
    assert data["makespan_s"]["ideal"] >= (6 + 4) * T
    for job in data["jobs"]:
        assert job["agents_span_s"] >= job["tasks"] / job["sequences"] * T * 0.98


async def test_pipelines_parallel_and_shared() -> None:
    data = await bench_pipelines(nodes=20, parallel_tasks=3, parallel_jobs_n=2, pipes=2, stages=3, shared=2,
                                 per_pipe=2, robots=3, time_scale=0.02, policy="guided", out=_Null())
    a, b = data["parallel"], data["shared"]
    for s in (a, b):
        assert s["agents_check"] == "ok" and s["central_check"] == "ok" and s["central_overlaps"] == []
    assert a["tasks_run"] == {"agents": 6, "central": 6}
    assert b["tasks_run"] == {"agents": 12, "central": 12}
    # (a) each resource serves one task of each job: at least m * t, and the ideal is exactly that
    assert a["makespan_s"]["ideal"] == pytest.approx(a["paper_m_times_t_s"]) == 2 * T
    assert a["makespan_s"]["agents"] >= 2 * T * 0.98 and a["makespan_s"]["central"] >= 2 * T * 0.98
    # (b) the shared stage serves all four jobs one at a time
    for side in ("agents", "central", "ideal"):
        assert b["makespan_s"][side] >= b["shared_resource_bound_s"] * 0.98, side
    assert set(b["per_pipeline_makespan_s"]["agents"]) == {"A", "B"}


def test_shared_pipelines_use_one_common_resource() -> None:
    specs = shared_specs(3, 4, 2, T)
    uses: Counter[str] = Counter(r for s in specs for r in s["resources"])
    assert uses["shared"] == 3 and all(v == 1 for k, v in uses.items() if k != "shared")
    jobs = shared_jobs(3, 4, 2)
    assert [j.id for j in jobs] == ["A.1", "B.1", "C.1", "A.2", "B.2", "C.2"]
    site = site_from_dict(emulation_site_dict(30, 0, robots=6, task_specs=specs), "<shared>")
    recs: list[dict[str, Any]] = simulate(site, jobs, [n.id for n in site.robot_nodes])
    shared = sorted((r["ts"], r["kind"]) for r in recs if "shared" in r.get("resources", ())
                    and r["kind"] in ("task_start", "task_end"))
    depth = 0
    for _, kind in sorted(shared, key=lambda x: (x[0], x[1] == "task_start")):
        depth += 1 if kind == "task_start" else -1
        assert depth <= 1  # never two tasks on the shared resource at once


async def test_bench_all_writes_a_report_with_the_papers_figures(tmp_path) -> None:
    from teop_hw.bench_paper import bench_all

    rc = await bench_all(tmp_path, nodes=20, time_scale=0.02, policy="guided", quick=True, out=_Null(),
                         pipeline_task_s=0.05, pipeline_robots=[1, 2], central_tasks=[2, 4], central_jobs=3)
    assert rc == 0
    report = (tmp_path / "report.md").read_text()
    for png in ("pipeline.png", "central.png", "fig9.png", "pipelines.png"):
        assert (tmp_path / png).stat().st_size > 1000 and f"]({png})" in report
    assert "| 2 | " in report and "| 1.75 |" in report  # the paper's 1.75 speedup next to ours
    assert "sub-optimal parallel" in report and "m * t" in report
    import json

    rows = json.loads((tmp_path / "central.json").read_text())
    assert [r["tasks_per_job"] for r in rows] == [2, 4]
