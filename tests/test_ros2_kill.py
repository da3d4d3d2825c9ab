"""A ROS 2 robot whose host is killed (kill -9) mid-task stops by its base's cmd_vel timeout;
one whose host loses its lease (J_Dist frozen) is stopped by its host with a zero Twist.

Real processes: ``teop jdist``, ``teop host`` for the robot (the ros2 driver), the emulated
robot (``python -m sim_backend.ros2_robot``), and this test's own rclpy node hearing
``odom`` and ``cmd_vel``. Nothing tells the robot to stop: its host is gone, so the zero it
would publish never comes; the emulated base brakes 0.5 s after the last ``cmd_vel`` (as
diff_drive_controller's ``cmd_vel_timeout``).
"""

from __future__ import annotations

import signal
import time
from pathlib import Path

import pytest

from teop_hw.checker import check_records

from .faults.harness import FaultSite
from .ros2_support import Emulator, fresh_domain, listening, needs_ros2

pytestmark = [needs_ros2, pytest.mark.timeout(180)]

SITE = """
[site]
name = "ros2-kill-{domain}"

[distributor]
neighbours = ["gateway"]

[[resources]]
id = "lane"

[[tasks]]
id = "K1"
resources = ["lane"]
duration_s = 10.0
program = [{{ op = "drive", until = "cm", cm = 100, speed_pct = 50, timeout_s = 60 }}]

[[nodes]]
id = "gateway"
kind = "relay"
neighbours = ["R1"]

[[nodes]]
id = "R1"
kind = "robot"
driver = "ros2"
options = {{ namespace = "/R1", domain_id = {domain}, home_x = 75, home_y = 94, home_heading = 0 }}
neighbours = ["gateway"]
"""


def test_host_killed_mid_task_robot_stops_within_the_base_timeout(tmp_path: Path) -> None:
    domain = fresh_domain()
    site = tmp_path / "site.toml"
    site.write_text(SITE.format(domain=domain))
    emu = Emulator(site, "R1", domain, tmp_path)
    fs = FaultSite(site, tmp_path / "run")
    try:
        with listening(domain, "/R1") as lis:
            fs.start(own=["R1"], timeout=60)
            fs.submit(fs.jobs_file(1, ("K1",)), timeout_s=60)
            fs.wait_event(lambda r: r.get("kind") == "task_start" and r.get("robot") == "R1", 60,
                          what="R1 starting K1")
            lis.wait(lambda v: v > 0.1, 10, "R1 driving")  # 50 % of 0.22 m/s
            time.sleep(1.0)  # the fault's moment: well into the drive (100 cm take 9 s)
            killed, killed_wall = time.monotonic(), time.time()
            fs.hosts["R1"].kill9()
            stopped = lis.wait(lambda v: abs(v) < 1e-3, 5, "R1 stopped")
            last_cmd = max(t for t, _v, _w in lis.cmd)
            moved_at_stop = lis.odom[-1][2]
            time.sleep(1.0)  # the behaviour under test: a second later it still stands
            still = lis.odom[-1][2]
            late = [c for c in lis.cmd if c[0] > stopped]
        after_kill = stopped - killed
        print(f"R1 stopped {after_kill:.3f} s after its host was killed, "
              f"{stopped - last_cmd:.3f} s after the last cmd_vel")
        in_flight = [c for c in lis.cmd if c[0] > killed]  # sent before the kill, heard after it
        assert not late and all(v for _t, v, _w in in_flight)  # the dead host sent nothing more, not even a zero
        # 0.5 s of the base's clock after the last command (sent before the kill), heard on a
        # 20 Hz odometry; a loaded 2-core machine adds its lag (measured quiet: README)
        assert after_kill <= 1.0
        assert abs(still - moved_at_stop) < 0.005  # and it stays stopped
        timeouts = [r for r in emu.lines() if r.get("kind") == "cmd_vel_timeout"]
        assert [r["robot"] for r in timeouts] == ["R1"]  # the base's own timeout stopped it
        braked = timeouts[0]["ts"] - killed_wall
        print(f"the emulated base braked {braked:.3f} s after the kill (its cmd_vel timeout)")
        assert braked <= 1.0
    finally:
        fs.close()
        emu.stop()


def test_lease_lost_mid_task_host_publishes_zero_and_the_job_still_ends(tmp_path: Path) -> None:
    """J_Dist frozen (SIGSTOP) mid-drive: the lease (1.5 s) runs out, the host's next call stops
    the robot with a zero Twist; J_Dist back (SIGCONT): the lease renews, the drive carries on
    and the job ends, the check clean."""
    domain = fresh_domain()
    site = tmp_path / "site.toml"
    site.write_text(SITE.format(domain=domain).replace("[distributor]", "[migration]\nlease_s = 1.5\n\n[distributor]"))
    emu = Emulator(site, "R1", domain, tmp_path)
    fs = FaultSite(site, tmp_path / "run")
    try:
        with listening(domain, "/R1") as lis:
            fs.start(own=["R1"], timeout=60)
            sub = fs.submit(fs.jobs_file(1, ("K1",)), timeout_s=120)
            fs.wait_event(lambda r: r.get("kind") == "task_start" and r.get("robot") == "R1", 60,
                          what="R1 starting K1")
            lis.wait(lambda v: v > 0.1, 10, "R1 driving")
            frozen = time.monotonic()
            fs.procs["jdist"].send(signal.SIGSTOP)
            stopped = lis.wait(lambda v: abs(v) < 1e-3, 10, "R1 stopped by its host")
            zeros = [c for c in lis.cmd if c[0] > frozen and c[1] == 0 and c[2] == 0]
            time.sleep(0.5)  # the fault's length: J_Dist frozen half a second more
            fs.procs["jdist"].send(signal.SIGCONT)
            result = fs.submit_result(sub, 90)
        print(f"R1 stopped {stopped - frozen:.2f} s after J_Dist froze (lease 1.5 s)")
        assert zeros, "the host published no zero Twist"
        assert zeros[0][0] < stopped + 0.2  # the zero stopped it ...
        assert not [r for r in emu.lines() if r.get("kind") == "cmd_vel_timeout"]  # ... not the base's timeout
        assert stopped - frozen <= 1.5 + 1.5
        assert result.rc == 0, result.stderr
        records = fs.records()
        assert any(r["kind"] == "lease_expired" and r.get("robot") == "R1" for r in records + fs.watched())
        assert any(r["kind"] == "job_done" for r in records)
        report = check_records(records)
        assert report.ok, report.violations
    finally:
        fs.close()
        emu.stop()
