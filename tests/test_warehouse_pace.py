"""The paper's physical warehouse (Section 7.2) on the pymunk test bed: pipelining K robots
beats the speedups the paper measured on its NXT robots, with no physical breach and a
clean check of the event log."""

from __future__ import annotations

from teop_hw.config import load_site, restrict_robots
from teop_hw.gantt import PAPER_SPEEDUP
from teop_hw.report import makespan
from teop_hw.runner import run_site

from .conftest import CONFIGS

# Makespans are in simulated seconds; at this scale the three runs take about 30 s.
TIME_SCALE = 0.1


async def _makespan(site, k: int, tmp_path) -> float:
    res = await run_site(restrict_robots(site, k), events_path=tmp_path / f"robots-{k}.jsonl",
                         time_scale=TIME_SCALE, timeout_s=120)
    assert sorted(res.done) == sorted(res.jobs) and not res.failed, res.failed
    assert res.report.ok, res.report.violations
    assert res.world is not None and res.world["breaches"] == [], res.world["breaches"]
    assert res.world["items_packed"] == len(res.jobs)
    return makespan(res.records)


async def test_two_and_four_robots_beat_the_papers_speedups(tmp_path):
    site = load_site(CONFIGS / "paper-warehouse.toml")
    one = await _makespan(site, 1, tmp_path)
    speedups = {k: round(one / await _makespan(site, k, tmp_path), 3) for k in (2, 4)}
    assert all(s >= PAPER_SPEEDUP[k] for k, s in speedups.items()), (speedups, PAPER_SPEEDUP)
