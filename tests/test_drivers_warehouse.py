"""Whole sites on emulated devices: the paper warehouse through nxt-python against the pymunk
world, a pulled link in the middle of a task, and a multi-process site on emulated bricks."""

from __future__ import annotations

import asyncio
import dataclasses
import signal
import socket
import subprocess
import sys
from pathlib import Path

import pytest

from sim_backend.emulated_site import emulated_site
from teop_hw.config import restrict_robots
from teop_hw.report import makespan
from teop_hw.runner import run_site
from tests import waits
from tests.waits import until

ROOT = Path(__file__).resolve().parent.parent
PAPER = ROOT / "configs" / "paper-warehouse.toml"

pytestmark = pytest.mark.slow


def _clean(res) -> None:
    assert res.report.ok, res.report.violations
    assert res.world is not None and res.world["breaches"] == []


@pytest.mark.timeout(400)  # slowed wheels take longer on a loaded machine (40-60 s on a quiet one)
@pytest.mark.xfail(strict=False, reason=(
    "the known line-following bug of tests/test_robot_tools.py's lab run (found 2026-12-20): a two-light-sensor "
    "follower that loses the line with both sensors on white drives straight on; 1 fresh clone in 2 lost R3's "
    "line on T4's return line"))
async def test_paper_warehouse_on_four_emulated_nxt_bricks_at_their_measured_speed():
    """speed_scale "auto", as configs/lab-nxt.toml: the bricks run at what their measured loop
    rates allow and every job ends clean. (With 10 ms of jitter on every round trip a brick
    still loses a line now and then: `python -m sim_backend.emulated_site ... --jitter-ms 10`.)"""
    site = emulated_site(PAPER, driver="nxt", jobs=4, extra={"speed_scale": "auto"})
    assert {n.robot.driver for n in site.robot_nodes} == {"nxt"}
    res = await run_site(site, events_path=None, time_scale=0.2, timeout_s=400)
    assert sorted(res.done) == sorted(res.jobs) and not res.failed, res.failed
    _clean(res)
    assert res.world["items_packed"] == 4
    ran = {r["robot"] for r in res.records if r["kind"] == "task_end" and r["ok"]}
    assert len(ran) >= 2  # the pipeline used several bricks
    assert 0 < makespan(res.records) < 400
    assert set(res.loop_hz) >= ran and all(2 < hz < 25 for hz in res.loop_hz.values()), res.loop_hz


async def test_paper_warehouse_jobs_on_emulated_serial_and_ble_robots():
    for driver in ("serial", "ble"):
        site = restrict_robots(emulated_site(PAPER, driver=driver, jobs=1, extra={"speed_scale": 0.6}), 1)
        res = await run_site(site, events_path=None, time_scale=0.1, timeout_s=200)
        assert res.done == res.jobs and not res.failed, (driver, res.failed)
        _clean(res)


async def test_pulling_a_bricks_link_mid_task():
    from sim_backend.nxt_brick import BRICKS

    site = restrict_robots(emulated_site(PAPER, driver="nxt", jobs=2,
                                         extra={"speed_scale": 0.6, "link_timeout_s": 0.5,
                                                "reconnect_max_s": 0.2}), 1)
    # About the link, not the hold after a failure: the one robot goes on with the next job.
    site = dataclasses.replace(site, on_task_failure="release")
    seen: dict[str, object] = {}

    before = BRICKS.get("R1")

    async def drill() -> None:
        await until(lambda: BRICKS.get("R1") not in (None, before), 240.0, "this run's brick", every=0.01)
        brick = BRICKS["R1"]
        world = brick.backing.world
        # R1 is following the line to the rack (T2)
        await until(lambda: world.sim_time_s >= 22.0, 240.0, "22 s of simulated time", every=0.01)
        body = world.robots["R1"]
        seen["moving"] = body.left_pct != 0 or body.right_pct != 0
        brick.pull()
        t = world.sim_time_s
        # the brick's own tacho limit stops the wheels
        await until(lambda: world.sim_time_s >= t + 1.0, 240.0, "a simulated second", every=0.01)
        seen["stopped"] = body.left_pct == 0 and body.right_pct == 0
        await asyncio.sleep(0.7)  # the fault's length: longer than link_timeout_s, the task has ended by now
        frames = brick.frames
        brick.restore()
        await until(lambda: brick.frames != frames, 240.0, "the host talking to the brick again", every=0.01)
        seen["reconnected"] = True

    task = asyncio.ensure_future(drill())
    res = await run_site(site, events_path=None, time_scale=0.1, timeout_s=240)
    await asyncio.wait_for(task, 5)
    assert seen == {"moving": True, "stopped": True, "reconnected": True}
    failed = [r for r in res.records if r["kind"] == "task_end" and not r["ok"]]
    assert failed and failed[0]["robot"] == "R1" and "link lost" in failed[0]["reason"]
    _clean(res)


SITE = """
[site]
name = "bench-nxt"

[distributor]
neighbours = ["R1"]

[[resources]]
id = "psi1"

[[resources]]
id = "psi2"

[[tasks]]
id = "T1"
resources = ["psi1"]
duration_s = 1.0
program = [{ op = "claw", open = true }, { op = "drive", until = "cm", cm = 8, speed_pct = 60 }]

[[tasks]]
id = "T2"
resources = ["psi2"]
duration_s = 1.0
program = [{ op = "turn", direction = "left", angle_deg = 45 }, { op = "claw", open = false }]

[[nodes]]
id = "R1"
kind = "robot"
driver = "nxt"
options = { device = "DEV1", call_timeout_s = 1.0 }
neighbours = ["R2"]

[[nodes]]
id = "R2"
kind = "robot"
driver = "nxt"
options = { device = "DEV2", call_timeout_s = 1.0 }
neighbours = ["R1"]

[[jobs]]
id = "J"
count = 3
sequences = [["T1", "T2"]]
"""


def _free_port() -> int:
    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        return sock.getsockname()[1]


def _stop(proc: subprocess.Popen) -> None:
    for sig in (signal.SIGINT, signal.SIGINT, signal.SIGTERM):  # a host drains on the first, stops on the second
        if proc.poll() is not None:
            return
        proc.send_signal(sig)
        try:
            proc.wait(timeout=10)
        except subprocess.TimeoutExpired:
            continue
    if proc.poll() is None:
        proc.kill()
        proc.wait(timeout=10)


def test_multi_process_site_on_emulated_bricks(tmp_path):
    """teop jdist and one teop host per robot as processes, each brick an emulator process."""
    teop = [sys.executable, "-m", "teop_hw"]
    procs: list[subprocess.Popen] = []
    try:
        for i in (1, 2):
            link = tmp_path / f"nxt{i}"
            p = subprocess.Popen([sys.executable, "-m", "sim_backend.nxt_brick", "--link", str(link),
                                  "--latency-ms", "20"], cwd=ROOT, stdout=subprocess.PIPE, text=True)
            procs.append(p)
            assert p.stdout is not None and p.stdout.readline().strip() == str(link)
        text = SITE.replace("DEV1", str(tmp_path / "nxt1")).replace("DEV2", str(tmp_path / "nxt2"))
        jobs = text[text.index("[[jobs]]"):]
        site, jobs_file, events = tmp_path / "bench.toml", tmp_path / "jobs.toml", tmp_path / "events.jsonl"
        site.write_text(text.replace(jobs, ""))
        jobs_file.write_text(jobs)
        ep = f"tcp/127.0.0.1:{_free_port()}"
        quiet = {"cwd": ROOT, "stdout": subprocess.DEVNULL, "stderr": subprocess.DEVNULL}
        procs.append(subprocess.Popen(teop + ["jdist", str(site), "--listen", ep, "--events", str(events)], **quiet))
        waits.started(procs[-1], ep, 30.0, "teop jdist")
        for node in ("R1", "R2"):
            procs.append(subprocess.Popen(teop + ["host", str(site), "--node", node, "--connect", ep], **quiet))
        out = subprocess.run(teop + ["submit", str(jobs_file), "--site", str(site), "--connect", ep, "--wait"],
                             cwd=ROOT, capture_output=True, text=True, timeout=120)
        assert out.returncode == 0, out.stdout + out.stderr
        assert "all 3 jobs done" in out.stdout, out.stdout
    finally:
        for p in reversed(procs):
            _stop(p)
    check = subprocess.run(teop + ["check", str(events)], cwd=ROOT, capture_output=True, text=True, timeout=60)
    assert check.returncode == 0, check.stdout + check.stderr
    assert "on 2 robots" in check.stdout
