"""The paper's scenarios (Fig. 7, 8, 4) and battery-based removal on the pymunk warehouse."""

from __future__ import annotations

import json
import subprocess
import sys

from sim_backend.layout import LAYOUTS, inside
from teop_hw.config import load_site, read_toml, site_from_dict
from teop_hw.runner import run_site

from . import waits
from .conftest import CONFIGS, ROOT, kinds


def _ran(records, task):
    return sorted({r["job"] for r in kinds(records, "task_end") if r["task"] == task and r["ok"]})


async def test_fig7_t2a_runs_in_jobs_2_and_4_only(tmp_path):
    res = await run_site(load_site(CONFIGS / "scenario-fig7.toml"), events_path=tmp_path / "f7.jsonl",
                         time_scale=0.01)
    assert res.report.ok, res.report.violations
    assert len(res.done) == 4 and not res.world["breaches"]
    assert _ran(res.records, "T2A") == ["order-2", "order-4"]
    versions = {r["robot"] for r in kinds(res.records, "sequence_updated")}
    assert versions == {"R1", "R2", "R3"}


async def test_fig8_r2_leaves_for_battery_and_the_pipeline_goes_on(tmp_path):
    site = load_site(CONFIGS / "scenario-fig8.toml")
    res = await run_site(site, events_path=tmp_path / "f8.jsonl", time_scale=0.01)
    assert res.report.ok, res.report.violations
    assert len(res.done) == 6 and not res.failed and not res.world["breaches"]
    left = [r for r in kinds(res.records, "robot_left") if r["robot"] == "R2"]
    assert len(left) == 1 and left[0]["reason"] == "battery"
    r2 = [r for r in kinds(res.records, "task_start") if r["robot"] == "R2"]
    assert len({r["job"] for r in r2}) == 1  # its one job, then none
    assert all(r["ts"] < left[0]["ts"] for r in r2)
    layout = LAYOUTS[site.world.layout]()
    slot = layout.slots[site.nodes["R2"].robot.options["slot"] - 1]
    x, y, _ = res.world["robots"]["R2"]["pose"]
    assert inside(layout.bay, x, y) and abs(x - slot[0]) < 4 and abs(y - slot[1]) < 4  # parked in its slot
    assert {r["robot"] for r in kinds(res.records, "task_start") if r["ts"] > left[0]["ts"]} == {"R1", "R3"}


async def test_fig4_job_lengths_follow_the_edits(tmp_path):
    # Edits fire on job ends and must reach later jobs in time: the last inserts land about three
    # task slots before job-8 passes E2, so a slot must outlast an edit's way on a busy machine.
    res = await run_site(load_site(CONFIGS / "scenario-fig4.toml"), events_path=tmp_path / "f4.jsonl",
                         time_scale=0.3)
    assert res.report.ok, res.report.violations
    lengths = {}
    for r in kinds(res.records, "task_end"):
        lengths[r["job"]] = lengths.get(r["job"], 0) + 1
    # Which later job an edit reaches first depends on timing; what may not: every job ran its
    # last plan, each plan is one of the script's sequence versions (each script step is a
    # version of its own: 10, 11, 12, 13 .. 15, 14 .. 12, 13 .. 20), and the versions show up.
    plans = {r["job"]: sum(len(q) for q in r["sequences"]) for r in res.records
             if r["kind"] in ("job_submitted", "job_replanned") and r.get("sequences")}
    assert lengths == {j: plans[j] for j in lengths}, (lengths, plans)
    assert lengths["job-1"] == 10 and set(lengths.values()) <= set(range(10, 21)), lengths
    # The script's triggers are job ends of jobs whose own length the edits change, so which job
    # (if any) is still early enough for the 15- and 20-task versions is a race; the first edits
    # always reach a later job.
    assert max(lengths.values()) >= 12, lengths
    assert len(kinds(res.records, "sequence_updated")) >= 10 * 5  # 5 versions x 10 robots


async def test_a_robot_low_on_battery_leaves_charges_and_comes_back(tmp_path):
    data = read_toml(CONFIGS / "paper-warehouse.toml")
    data["nodes"] = [n for n in data["nodes"] if n["id"] not in ("R2", "R3", "R4")]
    for n in data["nodes"]:
        n["neighbours"] = [x for x in n["neighbours"] if x not in ("R2", "R3", "R4")]
        if n["id"] == "R1":
            n["options"] = {**n["options"], "battery_mv": 7400, "drain_mv_per_s": 40}
            n["battery_threshold_mv"] = 6800
            n["rejoin_mv"] = 6900
    data["jobs"] = [{"id": "order", "count": 2, "sequences": [["T1", "T2", "T3", "T4", "T5"]]}]
    site = site_from_dict(data, "<battery site>")
    res = await run_site(site, events_path=tmp_path / "b.jsonl", time_scale=0.01)
    assert res.report.ok, res.report.violations
    assert len(res.done) == 2 and not res.failed  # no job left unfinished
    pool = [(r["kind"], r["reason"]) for r in res.records if r["kind"] in ("robot_left", "robot_joined")]
    assert pool[:3] == [("robot_joined", "started"), ("robot_left", "battery"), ("robot_joined", "charged")]
    left_ts = next(r["ts"] for r in res.records if r["kind"] == "robot_left")
    second = [r for r in kinds(res.records, "task_start") if r["job"] == "order-2"]
    assert second and second[0]["ts"] > left_ts  # the second job waited for the charge
    assert inside(LAYOUTS[site.world.layout]().bay, *res.world["robots"]["R1"]["pose"][:2])


def test_teop_edit_against_a_running_site(tmp_path):
    port = __import__("teop_hw.runner", fromlist=["free_port"]).free_port()
    site = CONFIGS / "paper-warehouse-timed.toml"
    events = tmp_path / "ev.jsonl"
    run = subprocess.Popen([sys.executable, "-m", "teop_hw", "run", str(site), "--headless",
                            "--time-scale", "0.05", "--port", str(port), "--events", str(events)],
                           cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        ep = f"tcp/127.0.0.1:{port}"
        waits.until_sync(lambda: events.exists() and '"task_start"' in events.read_text(), 60.0, "a task start",
                         every=0.1)
        bad = subprocess.run([sys.executable, "-m", "teop_hw", "edit", "insert", "T1", "--after", "T4",
                              "--site", str(site), "--connect", ep], capture_output=True, text=True, timeout=30)
        assert bad.returncode == 2 and "cyclic" in bad.stderr and bad.stderr.count("\n") == 1
        ok = subprocess.run([sys.executable, "-m", "teop_hw", "edit", "insert", "T5", "--after", "T4",
                             "--program", '[{op = "sort"}]', "--resources", "bay_exit", "--duration", "1",
                             "--site", str(site), "--connect", ep], capture_output=True, text=True, timeout=30)
        assert ok.returncode == 0, ok.stderr
        assert "sequence version 1" in ok.stdout
        out, err = run.communicate(timeout=120)
    finally:
        if run.poll() is None:
            run.kill()
    assert run.returncode == 0, err
    assert "check: ok" in out
    records = [json.loads(line) for line in events.read_text().splitlines()]
    assert [r for r in records if r["kind"] == "task_end" and r["task"] == "T5"]
    assert {r["robot"] for r in records if r["kind"] == "sequence_updated"} == {"R1", "R2", "R3", "R4"}
