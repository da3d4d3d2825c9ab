"""What an operator is told, tried as a lab user would (issue 17, item 3): every robot's pool
state and why (a battery-drained robot included), link and battery in `teop fleet status`
(text and `--json`); a robot's link lost and restored in the `teop host` window and in the
event log; a host started before its router waits for it and says so; `teop jdist` says
again which nodes nobody hosts when that changes, and when all are hosted.

The link and start-up drills run real processes: an emulated NXT brick
(``python -m sim_backend.nxt_brick``) on a pty, ``teop router``, ``teop jdist`` and
``teop host`` (see tests/faults/harness.py)."""

from __future__ import annotations

import asyncio
import json
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

import pytest

from teop_hw.checker import check_records
from teop_hw.config import load_site
from teop_hw.fleet import clear_command, hold_text, robot_line, status_lines
from teop_hw.runner import SiteRun
from teop_hw.site_api import open_replay
from tests.faults.harness import Proc, free_port, read_jsonl, teop_argv
from tests.test_hold import BAD, _site_file
from tui.app import TeopApp
from tui.widgets import HoldsNote, ResourcesTable, RobotsTable

from .conftest import ROOT, chain_site
from .waits import until, until_sync

SITE = """\
[site]
name = "ops"

[distributor]
neighbours = ["R1"]

[migration]
ack_timeout_s = 0.5
lease_s = 1.0
safety_delay_s = 0.5

[[resources]]
id = "a"

[[tasks]]
id = "T1"
resources = ["a"]
duration_s = 0.05
program = [{ op = "sort" }]

[[nodes]]
id = "R1"
kind = "robot"
driver = "timed"
neighbours = ["R2"]

[[nodes]]
id = "R2"
kind = "robot"
driver = "timed"
options = { battery_mv = 6900 }
neighbours = ["R3"]

[[nodes]]
id = "R3"
kind = "robot"
driver = "timed"
neighbours = ["R1"]
"""


async def _teop(*args: str) -> tuple[int, str, str]:
    proc = await asyncio.create_subprocess_exec(sys.executable, "-m", "teop_hw", *args, cwd=ROOT,
                                                stdout=asyncio.subprocess.PIPE, stderr=asyncio.subprocess.PIPE)
    out, err = await asyncio.wait_for(proc.communicate(), 90)
    assert proc.returncode is not None
    return proc.returncode, out.decode(), err.decode()


async def test_fleet_status_names_every_robot_with_why_link_and_battery(tmp_path: Path) -> None:
    path = tmp_path / "site.toml"
    path.write_text(SITE)
    site = load_site(path)
    async with SiteRun(site, events_path=tmp_path / "e.jsonl") as run:
        jd = run.distributor
        assert jd is not None
        # R2's battery (6900 mV) is below the threshold an operator sets: it leaves the pool by itself
        await until(lambda: "R2" in jd.book.robots, 15.0)
        await jd.order({"op": "threshold", "robot": "R2", "mv": 7000})
        await until(lambda: "R2" not in jd.book.robots and "battery" in jd.fleet()["R2"]["why"], 15.0)
        await jd.order({"op": "drain", "robot": "R3"})
        await until(lambda: "R3" not in jd.book.robots and jd.fleet()["R3"]["why"].startswith("drained"), 15.0)
        code, out, err = await _teop("fleet", "status", "--site", str(path), "--connect", run.endpoint)
        assert code == 0, err
        lines = out.splitlines()
        assert lines[0] == "pool: R1"
        assert "robot R1: in the pool; link ok; battery 8000 mV" in lines
        assert ("robot R2: out of the pool (battery low: 6900 mV, below its threshold 7000 mV; rejoins once "
                "charged); link ok; battery 6900 mV") in lines
        assert any(line.startswith("robot R3: out of the pool (drained by the operator") for line in lines), out

        code, out, err = await _teop("fleet", "status", "--json", "--site", str(path), "--connect", run.endpoint)
        assert code == 0, err
        status = json.loads(out)
        assert status["robots"] == ["R1"]
        fleet = status["fleet"]
        assert set(fleet) == {"R1", "R2", "R3"}
        assert fleet["R2"]["pool"] is False and fleet["R2"]["battery_mv"] == 6900
        assert fleet["R2"]["threshold_mv"] == 7000 and fleet["R2"]["link"] == "ok" and fleet["R2"]["host"]
        assert fleet["R1"]["pool"] is True and fleet["R1"]["why"] == ""
    # the hold lines the text and the console share (a lost robot, as the distributor will say it)
    hold = {"robot": "R2", "job": "c-2", "agent": "c-2:0:T2", "resources": ["line_zone", "rack"],
            "reason": "no lease renewal for 4.0 s", "cause": "lost", "task": "T2", "since": 1_800_000_000.0}
    cmd = clear_command("R2", path, ["tcp/10.0.0.5:7447"])
    text = hold_text("R2", hold, lambda r: clear_command(r, path, ["tcp/10.0.0.5:7447"]), now=1_800_000_035.0)
    assert text.startswith("R2 holds line_zone, rack since it was lost during task T2 of job c-2 (")
    assert "35 s ago): no lease renewal for 4.0 s; make it safe, then clear it: " + cmd in text
    # plain TCP beyond loopback: the pasted command says --insecure, as the daemons were started
    assert cmd == f"teop fleet clear R2 --site {path} --connect tcp/10.0.0.5:7447 --insecure"
    assert clear_command("R2", path, ["tls/10.0.0.5:7447"]) == f"teop fleet clear R2 --site {path} --connect tls/10.0.0.5:7447"
    shown = status_lines({"robots": ["R1"], "on_hold": {"R2": [hold]}, "held": {"line_zone": "c-2:0:T2"},
                          "fleet": {"R2": {"pool": False, "why": "lost during task T2", "host": False}}},
                         lambda r: clear_command(r, path, ["tcp/10.0.0.5:7447"]))
    assert "robot R2: out of the pool (lost during task T2); no host" in shown
    assert any(line.startswith("out of service: R2 holds line_zone, rack") and cmd in line for line in shown)
    assert not any(line.startswith("held by agents out") for line in shown)  # the hold says it already
    assert robot_line("R4", {"pool": True, "link": "degraded", "battery_mv": 7512.4}) == \
        "R4: in the pool; link degraded; battery 7512 mV"
    assert robot_line("R5", {"pool": False, "why": "its host is not running", "host": False, "link": "ok",
                             "battery_mv": 7000, "report_age_s": 12.3}) == \
        "R5: out of the pool (its host is not running); no host; last heard 12 s ago (link ok, battery 7000 mV)"


# -- real processes: a brick that goes away and comes back, a host started before its router ---------
LINK_SITE = """\
[site]
name = "ops-link"

[distributor]
neighbours = ["R1"]

[migration]
ack_timeout_s = 0.5
lease_s = 1.0
safety_delay_s = 0.5

[[resources]]
id = "a"

[[tasks]]
id = "T1"
resources = ["a"]
duration_s = 0.5
program = [{ op = "claw", open = true }]

[[nodes]]
id = "R1"
kind = "robot"
driver = "nxt"
options = { device = "DEVICE", call_timeout_s = 0.5, link_timeout_s = 1.0, reconnect_max_s = 0.2 }
neighbours = ["X1"]

[[nodes]]
id = "X1"
kind = "relay"
neighbours = ["R1"]
"""


def _wait(proc: Proc, text: str, timeout: float, what: str = "") -> str:
    def said() -> bool:
        assert proc.alive, f"{proc.name} exited ({proc.returncode}):\n{proc.stderr}"
        return text in proc.stderr

    until_sync(said, timeout, f"{text!r} from {proc.name} {what}")
    return proc.stderr


def _event(path: Path, kind: str, timeout: float) -> dict[str, Any]:
    found = until_sync(lambda: [r for r in read_jsonl(path) if r.get("kind") == kind], timeout, f"{kind} in {path}",
                       every=0.1)
    return found[-1]


@pytest.mark.slow
def test_a_host_waits_for_its_router_and_tells_of_its_brick_and_link(tmp_path: Path) -> None:
    link = tmp_path / "nxt1"
    site = tmp_path / "site.toml"
    site.write_text(LINK_SITE.replace("DEVICE", str(link)))
    events = tmp_path / "events.jsonl"
    ep = f"tcp/127.0.0.1:{free_port()}"
    brick_argv = [sys.executable, "-m", "sim_backend.nxt_brick", "--link", str(link), "--name", "NXT-R1",
                  "--latency-ms", "5", "--sleep-after-s", "0"]
    brick = Proc("brick", brick_argv, tmp_path)
    host = Proc("host-R1", teop_argv("host", str(site), "--node", "R1", "--connect", ep), tmp_path)
    relay = Proc("host-X1", teop_argv("host", str(site), "--node", "X1", "--connect", ep), tmp_path)
    router = Proc("router", teop_argv("router", str(site), "--listen", ep), tmp_path)
    jdist = Proc("jdist", teop_argv("jdist", str(site), "--connect", ep, "--events", str(events)), tmp_path)
    procs = [brick, host, relay, router, jdist]
    try:
        brick.start()
        _until_file(link)
        # the host comes first: nothing listens yet; it says so and tries again, with back-off
        host.start()
        _wait(host, f"teop host: no router answers on {ep} yet", 20)
        _wait(host, "trying again in 1 s", 20)
        router.start()
        # connected: it names its brick (device, name, firmware, battery), then waits for J_Dist
        err = _wait(host, "teop host: R1: nxt robot on ", 30, "(the device line)")
        line = next(x for x in err.splitlines() if "teop host: R1: nxt robot on " in x)
        assert str(link) in line and "name NXT-R1" in line and "firmware " in line and " mV" in line, line
        _wait(host, "waiting for the Job Distributor of site ops-link", 15)
        jdist.start()
        _wait(host, "the Job Distributor answers", 30)
        # J_Dist names the node nobody hosts, then says so again once it is hosted
        _wait(jdist, "jdist: 1 of 2 nodes hosted; nobody hosts X1", 30)
        relay.start()
        _wait(jdist, "jdist: all 2 nodes hosted", 30)
        assert "Traceback" not in host.stderr + jdist.stderr

        # the brick goes away (killed): the host window, the log and the fleet status say so
        t_kill = time.time()
        brick.kill9()
        _wait(host, "R1: link to the robot lost", 15)
        lost = _event(events, "link_lost", 15)
        assert lost["robot"] == "R1" and lost["reason"]
        # the battery poll (every 0.25 s) hits the dead link; a reply is awaited call_timeout_s = 0.5 s
        print(f"link_lost logged {lost['ts'] - t_kill:.2f} s after the brick was killed")
        assert lost["ts"] - t_kill < 5.0  # about 1 s here; four processes on two loaded cores take longer
        out = _fleet_status(site, ep)
        assert "robot R1:" in out and "link lost" in out, out
        # back at the same device path: the driver reconnects, and that is said and logged too
        t_back = time.time()
        brick.start()
        _wait(host, "R1: link to the robot restored after ", 20)
        restored = _event(events, "link_restored", 15)
        assert restored["robot"] == "R1" and restored["down_s"] > 0 and restored["ts"] > lost["ts"]
        print(f"link_restored logged {restored['ts'] - t_back:.2f} s after the brick was started again")
        assert restored["ts"] - t_back < 5.0  # the emulator's start-up, then a reconnect every 0.2 s
        out = until_sync(lambda: next((o for o in [_fleet_status(site, ep)] if "link ok" in o), ""), 10.0,
                         "link ok in the fleet status", every=0.3)
        assert "robot R1: in the pool; link ok; battery " in out, out
        assert "Traceback" not in host.stderr + jdist.stderr
    except AssertionError:
        for p in procs:
            print(p.diagnostics())
        raise
    finally:
        for p in (relay, host, jdist, router, brick):
            p.stop(grace_s=5.0)
            if p.alive:
                p.stop(grace_s=5.0)  # a host drains on the first signal, stops on the second


def _until_file(path: Path, timeout: float = 10.0) -> None:
    until_sync(path.exists, timeout, f"{path} appearing")


def _fleet_status(site: Path, ep: str) -> str:
    out = subprocess.run(teop_argv("fleet", "status", "--site", str(site), "--connect", ep), cwd=ROOT,
                         capture_output=True, text=True, timeout=60)
    assert out.returncode == 0, out.stdout + out.stderr
    return out.stdout


# -- a stall says who it waits for: teop submit --wait and teop run ---------------------------------
async def test_submit_wait_names_the_held_robot_and_the_command_that_clears_it(tmp_path: Path) -> None:
    path = _site_file(tmp_path)
    site = load_site(path)
    jobs = tmp_path / "next.toml"
    jobs.write_text('[[jobs]]\nid = "next"\nsequences = [["T4"]]\n')  # T4 needs b, which the failed T2 keeps
    async with SiteRun(site, events_path=tmp_path / "e.jsonl") as run:
        assert run.distributor is not None and run.log is not None
        run.distributor.submit([BAD])
        await until(lambda: [r for r in run.log.records if r["kind"] == "resources_held"], 15.0)
        robot = next(r for r in run.log.records if r["kind"] == "resources_held")["robot"]
        code, js, err = await _teop("fleet", "status", "--json", "--site", str(path), "--connect", run.endpoint)
        assert code == 0, err
        status = json.loads(js)
        assert status["on_hold"][robot][0]["clear"] == clear_command(robot, path, [run.endpoint])
        assert status["fleet"][robot]["pool"] is False and "task T2 of bad failed" in status["fleet"][robot]["why"]
        code, out, err = await _teop("submit", str(jobs), "--site", str(path), "--connect", run.endpoint,
                                     "--wait", "--timeout", "14")
    command = clear_command(robot, path, [run.endpoint])
    assert code == 1, out + err
    waiting = [line for line in out.splitlines() if line.startswith("waiting:")]
    assert waiting, out
    assert f"{robot} holds b since task T2 of bad failed" in waiting[0] and command in waiting[0], waiting
    assert "timed out after 14 s; still running: next" in out


def test_teop_run_prints_the_hold_with_the_complete_clear_command(tmp_path: Path) -> None:
    path = _site_file(tmp_path)
    path.write_text(path.read_text() + '\n[[jobs]]\nid = "bad"\nsequences = [["T1", "T2", "T3"]]\n')
    out = subprocess.run(teop_argv("run", str(path), "--headless", "--events", str(tmp_path / "e.jsonl")),
                         cwd=ROOT, capture_output=True, text=True, timeout=120)
    assert out.returncode == 1, out.stdout + out.stderr  # the job failed: T2 fails on every robot
    endpoint = out.stderr.split("zenoh endpoint ", 1)[1].split()[0]
    held = [line for line in out.stderr.splitlines() if " holds b since task T2 of bad failed" in line]
    assert held, out.stderr
    robot = held[0].split("] robot ", 1)[1].split()[0]
    assert held[0].endswith(f"make it safe, then clear it: {clear_command(robot, path, [endpoint])}"), held[0]
    assert "Traceback" not in out.stderr


def test_the_checker_knows_the_link_records() -> None:
    base = [{"ts": 1.0, "kind": "job_submitted", "job": "J", "tasks": ["T1"]},
            {"ts": 1.1, "kind": "agent_released", "agent": "J:0:T1", "job": "J", "resources": ["a"]},
            {"ts": 1.2, "kind": "task_start", "robot": "R1", "job": "J", "task": "T1", "agent": "J:0:T1",
             "resources": ["a"]},
            {"ts": 1.3, "kind": "link_lost", "robot": "R1", "job": "J", "task": "T1", "reason": "no reply"},
            {"ts": 1.5, "kind": "link_restored", "robot": "R1", "job": "J", "task": "T1", "down_s": 0.2},
            {"ts": 1.6, "kind": "task_end", "robot": "R1", "job": "J", "task": "T1", "agent": "J:0:T1",
             "resources": ["a"], "ok": True},
            {"ts": 1.7, "kind": "agent_returned", "agent": "J:0:T1", "resources": ["a"]},
            {"ts": 1.8, "kind": "job_done", "job": "J"}]
    report = check_records(base)
    assert report.ok, report.violations
    bad = [dict(r) for r in base]
    bad[3] = {"ts": 1.3, "kind": "link_lost", "robot": 7}
    report = check_records(bad)
    assert not report.ok and any("link_lost" in v and "robot" in v for v in report.violations), report.violations


async def test_the_console_shows_a_robot_lost_in_its_zone_and_its_link(tmp_path: Path) -> None:
    """A log where R2 is lost during T2 and keeps its zones (the hold the distributor keeps for a
    lost robot), its link lost and back: the robots pane and the resources tab say so; R2
    coming back (``robot_resumed``) and being cleared ends it."""
    site = chain_site(robots=3, jobs=1, tasks=3)
    t0 = 1_800_000_000.0
    log = [{"ts": t0, "kind": "job_submitted", "job": "J1", "tasks": ["T1", "T2", "T3"]},
           {"ts": t0 + 0.1, "kind": "agent_released", "agent": "J1:0:T2", "job": "J1", "tasks": ["T2"],
            "resources": ["psi2"]},
           {"ts": t0 + 0.2, "kind": "task_start", "robot": "R2", "job": "J1", "task": "T2", "agent": "J1:0:T2",
            "resources": ["psi2"]},
           {"ts": t0 + 0.3, "kind": "link_lost", "robot": "R3", "reason": "battery: no reply within 0.5 s"},
           {"ts": t0 + 4.0, "kind": "robot_lost", "robot": "R2", "agent": "J1:0:T2", "reason": "no lease renewal"},
           {"ts": t0 + 4.0, "kind": "resources_held", "robot": "R2", "job": "J1", "agent": "J1:0:T2",
            "resources": ["psi2"], "reason": "no lease renewal for 4.0 s", "cause": "lost", "task": "T2",
            "since": t0 + 4.0}]
    events = tmp_path / "e.jsonl"
    events.write_text("".join(json.dumps(r) + "\n" for r in log))
    app = TeopApp(open_replay(site, events))
    async with app.run_test(size=(160, 48)) as pilot:
        await pilot.pause(0.5)
        robots = app.screen.query_one("#robots", RobotsTable)
        assert str(robots.get_cell("R2", "pool")) == "held: lost during T2"
        assert str(robots.get_cell("R3", "link")) == "lost"
        note = app.screen.query_one("#holds", HoldsNote)
        assert note.display
        assert "R2 holds psi2 since it was lost during task T2 of job J1" in str(note.render())
        assert "zenoh" not in app.sub_title  # a replay has no endpoint to give
        await pilot.press("3")
        await pilot.pause(0.5)
        res = app.screen.query_one("#resources", ResourcesTable)
        assert str(res.get_cell("psi2", "robot")) == "R2 (lost during T2)"
    # it comes back by itself, then is cleared: the pane is back to normal
    state = app.state
    state.apply({"ts": t0 + 6.0, "kind": "robot_resumed", "robot": "R2", "agent": "J1:0:T2"})
    state.apply({"ts": t0 + 6.1, "kind": "link_restored", "robot": "R3", "down_s": 5.8})
    assert not state.robots["R2"].lost and state.robots["R3"].link == "ok"
    state.apply({"ts": t0 + 7.0, "kind": "resources_cleared", "robot": "R2", "resources": ["psi2"], "by": "ann"})
    assert state.holds == {}
