"""Whole sites over real Zenoh sessions (one process and several), checked by the checker."""

from __future__ import annotations

import asyncio
import subprocess
import sys

import pytest

from teop_hw.bench import bench_idle, bench_pipeline
from teop_hw.checker import check_file
from teop_hw.config import load_site, site_from_dict
from teop_hw.model import Job
from teop_hw.runner import SiteRun, run_site

from .conftest import CONFIGS, ROOT, chain_site, kinds
from .waits import until


def _ends(records):
    return {(r["job"], r["task"]): r for r in kinds(records, "task_end")}


async def test_two_robots_pipeline_three_jobs(tmp_path):
    site = chain_site(robots=2, jobs=3, tasks=3, seconds=0.1)
    res = await run_site(site, events_path=tmp_path / "ev.jsonl")
    assert res.done == ["J1", "J2", "J3"] and not res.failed
    assert res.report.ok, res.report.violations
    assert check_file(tmp_path / "ev.jsonl").ok
    starts = {(r["job"], r["task"]): r for r in kinds(res.records, "task_start")}
    ends = _ends(res.records)
    # pipelining: T1 of J2 runs while J1 is still going on the other robot
    assert starts[("J2", "T1")]["ts"] < ends[("J1", "T3")]["ts"]
    assert starts[("J2", "T1")]["robot"] != starts[("J1", "T1")]["robot"]
    # a sequence stays on one robot
    for job in ("J1", "J2", "J3"):
        assert len({starts[(job, t)]["robot"] for t in ("T1", "T2", "T3")}) == 1


async def test_distributor_waits_for_the_holder_to_relinquish(tmp_path):
    site = chain_site(robots=1, jobs=2, tasks=2, seconds=0.05)
    res = await run_site(site, events_path=None)
    assert res.report.ok and len(res.done) == 2
    rec = res.records
    released = {r["agent"]: r["ts"] for r in kinds(rec, "agent_released")}
    returned = {r["agent"]: r["ts"] for r in kinds(rec, "agent_returned")}
    # psi2's agent of J2 is released only after J1's psi2 agent came back
    assert released["J2:0:T2"] >= returned["J1:0:T2"]
    # one robot: J2's first agent is admitted only once J1's sequence has ended
    assert released["J2:0:T1"] >= returned["J1:0:T2"]


async def test_a_job_arriving_while_others_run(tmp_path):
    site = chain_site(robots=2, jobs=1, tasks=3, seconds=0.1)
    async with SiteRun(site, events_path=tmp_path / "ev.jsonl") as run:
        run.distributor.submit(site.jobs)
        await until(lambda: kinds(run.log.records, "task_end"), 60.0, "a task end", every=0.01)
        run.distributor.submit([Job("late", site.jobs[0].sequences)])
        assert await run.log.wait_finished({"J1", "late"}, timeout=20)
        await run.log.settle()
        records = list(run.log.records)
    starts = {(r["job"], r["task"]): r["ts"] for r in kinds(records, "task_start")}
    ends = _ends(records)
    assert starts[("late", "T1")] < ends[("J1", "T3")]["ts"]  # started while J1 still ran
    assert check_file(tmp_path / "ev.jsonl").ok


async def test_failed_task_fails_its_job_with_a_reason_and_recalls_its_agents():
    site = chain_site(robots=2, jobs=0, tasks=3, seconds=0.05)
    data = {
        "site": {"name": "f"}, "distributor": {"neighbours": ["R1"]},
        "resources": [{"id": r} for r in ("a", "b", "c", "d")],
        "tasks": [{"id": "T1", "resources": ["a"], "duration_s": 0.05, "program": [{"op": "sort"}]},
                  {"id": "T2", "resources": ["b"], "duration_s": 0.05, "program": [{"op": "div"}]},
                  {"id": "T3", "resources": ["c"], "duration_s": 0.05, "program": [{"op": "sort"}]},
                  {"id": "T4", "resources": ["d"], "duration_s": 0.05, "program": [{"op": "add"}]}],
        "nodes": [{"id": "R1", "kind": "robot", "driver": "timed", "options": {"fail_op": "div"},
                   "neighbours": ["R2"]},
                  {"id": "R2", "kind": "robot", "driver": "timed", "options": {"fail_op": "div"},
                   "neighbours": ["R1"]}],
        "jobs": [{"id": "bad", "sequences": [["T1", "T2", "T3"]]},
                 {"id": "good", "sequences": [["T1", "T4", "T3"]]}],
    }
    site = site_from_dict(data)
    res = await run_site(site, events_path=None)
    assert res.done == ["good"]
    assert "injected fault" in res.failed["bad"] and "R" in res.failed["bad"]
    assert res.report.ok, res.report.violations
    returned = {r["agent"] for r in kinds(res.records, "agent_returned")}
    assert "bad:0:T3" in returned  # recalled, its resource relinquished
    assert ("bad", "T3") not in _ends(res.records)


async def test_a_neighbour_that_is_gone_makes_agents_pick_another():
    # ring R1 - X1 - R2 - X2 - R1; X1 dies before any job is submitted
    site = chain_site(robots=2, relays=2, jobs=3, tasks=2, seconds=0.05,
                      extra={"nodes": [
                          {"id": "R1", "kind": "robot", "driver": "timed", "neighbours": ["X1", "X2"]},
                          {"id": "X1", "kind": "relay", "neighbours": ["R2"]},
                          {"id": "R2", "kind": "robot", "driver": "timed", "neighbours": ["X2"]},
                          {"id": "X2", "kind": "relay", "neighbours": ["R1"]}]})
    async with SiteRun(site, events_path=None) as run:
        await run.stop_host("X1")
        ids = set(run.distributor.submit(site.jobs))
        assert await run.log.wait_finished(ids, timeout=30)
        await run.log.settle()
        records = list(run.log.records)
    assert not [r for r in kinds(records, "agent_hop") if r["dst"] == "X1"]
    from teop_hw.checker import check_records
    assert check_records(records).ok


@pytest.mark.parametrize("config,scale", [("demo.toml", 0.04), ("paper-warehouse-timed.toml", 0.01),
                                          ("emulation-100.toml", 0.02)])
async def test_shipped_sites_run_clean(config, scale, tmp_path):
    site = load_site(CONFIGS / config)
    res = await run_site(site, events_path=tmp_path / "ev.jsonl", time_scale=scale)
    assert len(res.done) == len(site.jobs) and not res.failed
    assert res.report.ok, res.report.violations


async def test_hosts_spread_over_worker_processes(tmp_path):
    site = load_site(CONFIGS / "paper-warehouse-timed.toml")
    res = await run_site(site, events_path=tmp_path / "ev.jsonl", time_scale=0.01, processes=3)
    assert len(res.done) == len(site.jobs) and res.report.ok, res.report.violations
    robots = {r["robot"] for r in kinds(res.records, "task_start")}
    assert len(robots) >= 2
    assert len(res.worker_peak_mb) == 3


def test_cli_run_then_check(tmp_path):
    events = tmp_path / "demo.jsonl"
    out = subprocess.run([sys.executable, "-m", "teop_hw", "run", str(CONFIGS / "demo.toml"),
                          "--headless", "--time-scale", "0.04", "--events", str(events)],
                         cwd=ROOT, capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr
    assert "check: ok" in out.stdout and "5/5 jobs done" in out.stdout
    assert "items packed 6, physical breaches 0" in out.stdout
    # every time says which clock it is on
    assert "s of wall clock (first submitted to last ended)" in out.stdout
    assert "simulated s at time scale 0.01" in out.stdout and "task durations (simulated s" in out.stdout
    assert "idle between two tasks of a job on one robot (simulated s)" in out.stdout
    chk = subprocess.run([sys.executable, "-m", "teop_hw", "check", str(events)],
                         capture_output=True, text=True, timeout=60)
    assert chk.returncode == 0 and "ok" in chk.stdout
    assert_demo_shows_the_three_cases([__import__("json").loads(line) for line in events.read_text().splitlines()])


def assert_demo_shows_the_three_cases(records):
    """The demo's jobs exercise Algorithm 1's three packing cases, end to end."""
    released = [r for r in records if r["kind"] == "agent_released"]
    starts = [r for r in records if r["kind"] == "task_start"]
    ends = {(r["job"], r["seq"], r["task"]): r for r in records if r["kind"] == "task_end" and r["ok"]}
    # case A: one agent per task
    assert sorted(len(r["tasks"]) for r in released if r["job"] == "order-1") == [1] * 5
    # case B: the same five task templates in two sequences, on two robots at once
    twice = [r for r in starts if r["job"] == "double-1"]
    by_seq = {s: [r for r in twice if r["seq"] == s] for s in (0, 1)}
    assert [r["task"] for r in by_seq[0]] == [r["task"] for r in by_seq[1]] == ["T1", "T2", "T3", "T4", "T5"]
    robot = {s: {r["robot"] for r in by_seq[s]} for s in (0, 1)}
    assert len(robot[0]) == len(robot[1]) == 1 and robot[0] != robot[1], robot
    span = {s: (by_seq[s][0]["ts"], ends[("double-1", s, "T5")]["ts"]) for s in (0, 1)}
    assert span[1][0] < span[0][1] and span[0][0] < span[1][1], f"the two sequences never overlapped: {span}"
    # case C: T2, scan and T3 share resources: one agent runs them back to back on one robot
    audit = [r for r in released if r["job"] == "audit-1"]
    assert [r["tasks"] for r in audit if len(r["tasks"]) > 1] == [["T2", "scan", "T3"]]
    run = [r for r in starts if r["job"] == "audit-1" and r["task"] in ("T2", "scan", "T3")]
    assert len({r["robot"] for r in run}) == 1 and len({r["agent"] for r in run}) == 1


def test_cli_run_rejects_a_bad_site_in_one_line(tmp_path):
    bad = tmp_path / "bad.toml"
    bad.write_text("[site]\nname = 3\n")
    out = subprocess.run([sys.executable, "-m", "teop_hw", "run", str(bad), "--headless"],
                         capture_output=True, text=True, timeout=60)
    assert out.returncode == 2
    assert out.stderr.strip().count("\n") == 0 and "site.name" in out.stderr
    assert "Traceback" not in out.stderr


async def test_idle_agents_do_not_spin():
    row = await bench_idle(agents=20, seconds=3.0, warmup_s=2.0)
    assert row["cpu_percent_of_one_core"] < 20.0, row
    assert row["hops_per_second"] < 200, row


async def test_pipeline_speedup_close_to_ideal(tmp_path):
    data = await bench_pipeline([1, 2], jobs=4, tasks=4, task_seconds=0.15, events_dir=tmp_path)
    two = next(r for r in data["results"] if r["robots"] == 2)
    assert two["check"] == "ok"
    assert two["ratio_to_ideal"] > 0.93, two
    assert (tmp_path / "robots-1.jsonl").is_file() and (tmp_path / "robots-2.jsonl").is_file()


def test_cli_refuses_sim_robots_across_processes(tmp_path):
    out = subprocess.run([sys.executable, "-m", "teop_hw", "run", str(CONFIGS / "demo.toml"),
                          "--headless", "--processes", "2", "--events", str(tmp_path / "ev.jsonl")],
                         capture_output=True, text=True, timeout=60)
    assert out.returncode == 1 and "--processes 1" in out.stderr and "Traceback" not in out.stderr
    assert out.stderr.strip().count("\n") == 0


def test_cli_robots_option_and_snapshot(tmp_path):
    png = tmp_path / "floor.png"
    out = subprocess.run([sys.executable, "-m", "teop_hw", "run", str(CONFIGS / "paper-warehouse.toml"),
                          "--headless", "--robots", "3", "--time-scale", "0.01", "--snapshot", str(png),
                          "--snapshot-at", "30", "--events", str(tmp_path / "ev.jsonl")],
                         cwd=ROOT, capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr
    assert "items packed 4, physical breaches 0" in out.stdout and png.stat().st_size > 10_000
    robots = {r["robot"] for r in map(__import__("json").loads, (tmp_path / "ev.jsonl").read_text().splitlines())
              if r["kind"] == "task_start"}
    assert robots == {"R1", "R2", "R3"}
    bad = subprocess.run([sys.executable, "-m", "teop_hw", "run", str(CONFIGS / "paper-warehouse.toml"),
                          "--headless", "--robots", "9"], capture_output=True, text=True, timeout=60)
    assert bad.returncode == 2 and "has 4 robots" in bad.stderr


@pytest.mark.parametrize("driver,expect", [("timed", "distance ahead: not fitted"),
                                           ("sim", "motor left: pulsed, tacho moved")])
def test_robot_self_test(driver, expect):
    out = subprocess.run([sys.executable, "-m", "teop_hw", "robot", "check", "--driver", driver],
                         capture_output=True, text=True, timeout=60)
    assert out.returncode == 0, out.stderr
    assert "battery: 8000 mV" in out.stdout and expect in out.stdout and out.stdout.rstrip().endswith("ok")
    bad = subprocess.run([sys.executable, "-m", "teop_hw", "robot", "check", "--driver", "nxt"],
                         capture_output=True, text=True, timeout=60)
    assert bad.returncode == 2 and "needs the device file" in bad.stderr and "Traceback" not in bad.stderr
    assert len(bad.stderr.strip().splitlines()) == 1


def test_progress_prints_what_an_operator_must_see():
    """Edits, robots leaving and failed jobs appear as they happen; the task total follows edits."""
    import io
    from collections import Counter
    from types import SimpleNamespace

    from teop_hw.runner import Progress

    out = io.StringIO()
    bar = Progress(1, 2, stream=out)
    log = SimpleNamespace(records=[], counts=Counter(task_end=1, agent_hop=3), finished={})
    log.records += [{"kind": "job_submitted", "job": "J1", "sequences": [["T1", "T2"]], "ts": 0},
                    {"kind": "robot_joined", "robot": "R1", "reason": "started", "ts": 0},
                    {"kind": "sequence_edit", "version": 1, "text": "insert E1 after T1", "ts": 0},
                    {"kind": "job_replanned", "job": "J1", "sequences": [["T1", "E1", "T2"]], "ts": 0},
                    {"kind": "robot_left", "robot": "R2", "reason": "battery", "ts": 0},
                    {"kind": "job_failed", "job": "J9", "reason": "robot R3 lost", "ts": 0}]
    bar.show(log, final=True)
    text = out.getvalue()
    assert "edit applied: insert E1 after T1 (sequence version 1)" in text
    assert "robot left: R2 (battery)" in text and "job J9 failed (robot R3 lost)" in text
    assert "robot joined" not in text and "tasks 1/3" in text


def test_the_daemons_and_benches_run_on_uvloop():
    import uvloop

    from teop_hw.cli import _run_daemon

    async def loop_type() -> type:
        return type(asyncio.get_running_loop())

    assert issubclass(_run_daemon(loop_type()), uvloop.Loop)
    assert not isinstance(asyncio.new_event_loop(), uvloop.Loop)  # the console's loop is asyncio's
