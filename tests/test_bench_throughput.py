"""``teop bench throughput``: its figures from a log with known answers, and a small real run."""

from __future__ import annotations

import asyncio
import io

import pytest

from teop_hw.bench_throughput import bench_throughput, stage_chain, utilisation, window


def _log() -> list[dict]:
    # psi1 goes from job A to job B: A ends at 1.000, is back at 1.004, B is released at
    # 1.005, leaves J_Dist at 1.007 and starts at 1.010.
    return [
        {"ts": 0.990, "kind": "agent_released", "agent": "A:0:T1", "resources": ["psi1"]},
        {"ts": 0.991, "kind": "agent_hop", "agent": "A:0:T1", "src": "jdist", "dst": "R1"},
        {"ts": 0.995, "kind": "task_start", "agent": "A:0:T1", "robot": "R1"},
        {"ts": 1.000, "kind": "task_end", "agent": "A:0:T1", "robot": "R1", "ok": True},
        {"ts": 1.004, "kind": "agent_returned", "agent": "A:0:T1", "resources": ["psi1"]},
        {"ts": 1.005, "kind": "agent_released", "agent": "B:0:T1", "resources": ["psi1"]},
        {"ts": 1.007, "kind": "agent_hop", "agent": "B:0:T1", "src": "jdist", "dst": "N1"},
        {"ts": 1.010, "kind": "task_start", "agent": "B:0:T1", "robot": "R2"},
        {"ts": 1.015, "kind": "task_end", "agent": "B:0:T1", "robot": "R2", "ok": True},
        {"ts": 1.016, "kind": "agent_returned", "agent": "B:0:T1", "resources": ["psi1"]},
    ]


def test_the_stage_chain_and_the_utilisation_of_a_known_log() -> None:
    chain = stage_chain(_log())
    assert chain == {"end_to_returned": 4.0, "returned_to_released": 1.0, "released_to_first_hop": 2.0,
                     "first_hop_to_start": 3.0, "gap": 10.0}
    held, busy = utilisation(_log(), 0.990, 1.016)
    assert held == {"psi1": pytest.approx(25 / 26, abs=1e-3)}  # out but for 1.004..1.005
    assert busy == {"R1": pytest.approx(5 / 26, abs=1e-3), "R2": pytest.approx(5 / 26, abs=1e-3)}
    done = [{"ts": float(i), "kind": "job_done"} for i in range(10)]
    assert window(done) == (1.0, 9.0)


def test_a_small_real_run_reports_every_figure_and_a_clean_check() -> None:
    out = io.StringIO()
    data = asyncio.run(bench_throughput(nodes=20, jobs=8, tasks=3, task_s=0.005, processes=1, repeats=1, out=out))
    (row,) = data["rows"]
    assert row["check"] == "ok" and row["jobs_done"] == 8 and row["jobs_failed"] == 0
    assert row["jobs_per_s"] > 0 and 0 < row["resource_held"] <= 1 and 0 < row["robot_busy"] <= 1
    assert all(v is not None and v >= 0 for v in row["chain_ms"].values())
    assert "jobs/s over the middle 80% of completions" in out.getvalue()
