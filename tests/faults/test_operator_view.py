"""What the operator is told when a robot's host is killed mid-task (real processes): the
fleet status names the lost robot, out of the pool, with no host; `teop submit --wait`
printed the loss as it happened; a hold (when the site keeps the lost robot's zones) comes
with the complete command that clears it."""

from __future__ import annotations

import subprocess

from teop_hw.fleet import clear_command

from .harness import CONFIGS, ROOT, Nemesis, teop_argv
from .test_crash import BOUND_S, JOBS, _mid_task


def _status(fs) -> str:
    out = subprocess.run(teop_argv("fleet", "status", "--site", str(fs.site_file), "--connect", fs.endpoint),
                         cwd=ROOT, capture_output=True, text=True, timeout=60)
    assert out.returncode == 0, out.stdout + out.stderr
    return out.stdout


def test_a_robot_killed_mid_task_is_named_lost_in_the_status(make_site) -> None:
    fs = make_site(CONFIGS / "fault-chain4.toml").start(own=["X1", "R1"])
    sub = fs.submit(fs.jobs_file(len(JOBS)), timeout_s=BOUND_S)
    hit = _mid_task(fs, task="T2", robots={"R1"})
    Nemesis(fs).kill9(fs.hosts["R1"])
    fs.wait_event(lambda r: r.get("kind") == "robot_lost" and r.get("robot") == "R1", 20, what="R1 lost")
    out = _status(fs)
    line = next((x for x in out.splitlines() if x.startswith("robot R1: ")), "")
    assert line.startswith("robot R1: out of the pool (") and "lost" in line and "; no host; last heard " in line, out
    for other in ("R2", "R3", "R4"):  # the others are there, each with its link and battery
        assert f"robot {other}: " in out and (f"robot {other}: in the pool; link ok; battery " in out
                                              or f"robot {other}: out of the pool" in out), out
    held = [x for x in out.splitlines() if x.startswith("out of service: R1 holds ")]
    for x in held:  # a site that keeps the lost robot's zones says how to clear them, in full
        assert x.endswith(clear_command("R1", fs.site_file, [fs.endpoint])) or "--then restart" in x, x
    res = fs.submit_result(sub, BOUND_S + 5)
    assert "robot lost: R1" in res.stdout, res.stdout
    assert hit["job"] in res.stdout
