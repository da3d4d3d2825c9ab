"""Snapshots of the console's main screens, wide (160x48) and narrow (80x24).

The console runs on a replay of a fixed log (made here: the demo site's robots part-way
through a pipeline) with its clock frozen at the log's end, so every run draws the same."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from teop_hw.config import load_site
from teop_hw.site_api import open_replay
from tests.conftest import CONFIGS
from tui.app import TeopApp

T0 = 1_800_000_000.0
TASKS = ["T1", "T2", "T3", "T4", "T5"]


def demo_log() -> list[dict]:
    """Four jobs in a 4-robot pipeline: each task 10 s, one robot starting every 10 s."""
    recs: list[dict] = [{"ts": T0, "kind": "robot_joined", "robot": r, "reason": "started"}
                        for r in ("R1", "R2", "R3", "R4")]
    for j in range(1, 5):
        recs.append({"ts": T0 + 0.01 * j, "kind": "job_submitted", "job": f"order-{j}", "tasks": TASKS,
                     "sequences": [TASKS]})
    res = {"T1": ["bay_exit", "spot_line"], "T2": ["spot_line", "line_zone", "rack"],
           "T3": ["rack", "wall_zone", "packaging_zone"], "T4": ["packaging_zone", "return_line", "bay_lane"],
           "T5": ["bay_lane", "bay_corner", "bay_entry"]}
    now = T0 + 47.0
    for j in range(1, 5):
        robot = f"R{j}"
        for i, task in enumerate(TASKS):
            start = T0 + 1 + 10 * (j - 1) + 10 * i
            if start > now:
                break
            agent = f"order-{j}:0:{task}"
            recs.append({"ts": start - 0.5, "kind": "agent_released", "agent": agent, "job": f"order-{j}",
                         "tasks": [task], "resources": res[task], "epoch": 0})
            recs.append({"ts": start - 0.3, "kind": "agent_hop", "agent": agent, "src": "jdist", "dst": "gateway"})
            recs.append({"ts": start - 0.1, "kind": "agent_hop", "agent": agent, "src": "gateway", "dst": robot})
            recs.append({"ts": start, "kind": "task_start", "robot": robot, "job": f"order-{j}", "task": task,
                         "agent": agent, "resources": res[task], "seq": 0})
            end = start + 9.0
            if end > now:
                break
            recs.append({"ts": end, "kind": "task_end", "robot": robot, "job": f"order-{j}", "task": task,
                         "agent": agent, "resources": res[task], "seq": 0, "ok": True})
            recs.append({"ts": end + 0.2, "kind": "agent_returned", "agent": agent, "job": f"order-{j}",
                         "resources": res[task], "ok": True})
    recs.append({"ts": T0 + 30.0, "kind": "sequence_edit", "version": 1, "edit": {"kind": "move", "task": "T5"},
                 "text": "move T5 after T4"})
    poses = {"R1": [30.0, 150.0, 270.0], "R2": [90.0, 232.0, 180.0], "R3": [195.0, 180.0, 90.0],
             "R4": [100.0, 119.0, 0.0]}  # return line, wall zone, line zone, exit lane of the drive-through floor
    recs.append({"ts": now, "kind": "live_telemetry", "sim_time_s": 188.0, "items_packed": 1,
                 "robots": {r: {"pose": p, "battery_mv": 8100 - 120 * i, "threshold_mv": 7400, "link": "ok",
                                "carrying": r == "R2"} for i, (r, p) in enumerate(poses.items())}})
    for r in poses:
        recs.append({"ts": now, "kind": "live_node", "node": r, "alive": True})
    recs.sort(key=lambda r: r["ts"])
    return recs


@pytest.fixture()
def app(tmp_path: Path) -> TeopApp:
    log = tmp_path / "demo.jsonl"
    log.write_text("".join(json.dumps(r) + "\n" for r in demo_log()))
    site = load_site(CONFIGS / "demo.toml")
    return TeopApp(open_replay(site, log))


@pytest.mark.parametrize("size", [(160, 48), (80, 24)], ids=["wide", "narrow"])
def test_overview(snap_compare, app: TeopApp, size: tuple[int, int]) -> None:
    assert snap_compare(app, terminal_size=size, press=["_"])


@pytest.mark.parametrize("size", [(160, 48), (80, 24)], ids=["wide", "narrow"])
def test_jobs_tab(snap_compare, app: TeopApp, size: tuple[int, int]) -> None:
    assert snap_compare(app, terminal_size=size, press=["2", "_"])


def test_gantt_per_job_and_events(snap_compare, app: TeopApp) -> None:
    async def per_job(pilot) -> None:
        await pilot.press("g")
        await pilot.pause(0.3)  # the chart redraws per job before the shot is taken

    assert snap_compare(app, terminal_size=(160, 48), run_before=per_job)


def test_events_tab_filtered(snap_compare, app: TeopApp) -> None:
    async def filtered(pilot) -> None:
        await pilot.press("6")
        await pilot.pause()
        app.screen.query_one("#filter").value = "robot:R2"  # type: ignore[attr-defined]
        await pilot.pause()

    assert snap_compare(app, terminal_size=(120, 30), run_before=filtered)
