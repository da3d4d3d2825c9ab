"""The ros2 driver against the emulated ROS 2 robot, over real DDS on loopback.

The emulator (``python -m sim_backend.ros2_robot``) is its own process with its own rclpy
context; the driver under test has another; a third rclpy node (the Listener) hears the
topics as ``ros2 topic echo`` would. Every test has a DDS domain of its own.
"""

from __future__ import annotations

import asyncio
import contextlib
import math
import os
import random
import statistics
import time
from pathlib import Path

import pytest

from drivers import LinkState, make_driver
from teop_hw import behaviours
from teop_hw.checker import check_records
from teop_hw.config import load_site, read_toml, restrict_robots, site_from_dict
from teop_hw.errors import DriverError
from teop_hw.runner import run_site

from . import waits
from .ros2_support import LAB, Emulator, fresh_domain, listening, needs_ros2

pytestmark = [needs_ros2, pytest.mark.timeout(240)]

HOME = {"namespace": "/R1", "home_x": 75, "home_y": 94, "home_heading": 90}
"""R1 of configs/lab-ros2.toml: bay slot 1 of the drive-through floor."""


@pytest.fixture
def domain() -> int:
    return fresh_domain()


@pytest.fixture
def emulator(tmp_path: Path, domain: int):
    emu = Emulator(LAB, "R1", domain, tmp_path)
    try:
        yield emu
    finally:
        emu.stop()


def _driver(domain: int, **extra: object):
    return make_driver("ros2", "R1", {**HOME, "domain_id": domain, **extra})


def test_driver_reads_the_robot_and_drives_by_scan_and_odometry(emulator: Emulator, domain: int) -> None:
    async def go() -> None:
        d = _driver(domain)
        await d.connect()
        try:
            assert d.link_state() is LinkState.OK
            x, y, h = await d.floor_pose()
            assert (round(x, 1), round(y, 1), round(h)) == (75.0, 94.0, 90)  # the odom frame's origin: home
            assert 7900 <= await d.battery_mv() <= 8000  # BatteryState volts as mV (8 V, a little drained)
            ahead = await d.distance_cm()
            assert abs(ahead - (139 - 94)) < 0.5  # the wall ahead of the bay (y = 140, 1 cm thick), from the scan
            await behaviours.drive(d, until="distance", distance_cm=20, speed_pct=100)
            _, y, _ = await d.floor_pose()
            assert 115.0 <= y <= 127.0, y  # stopped near 20 cm from the wall (a 5 Hz scan at 22 cm/s, latency)
            await behaviours.turn(d, direction="right", angle_deg=90, speed_pct=60)
            _, _, h = await d.floor_pose()
            assert min(abs(h - 0), abs(h - 360)) < 4.0, h  # turned by the odometry
            x0, _, _ = await d.floor_pose()
            await behaviours.drive(d, until="cm", cm=30, speed_pct=60)
            x1, _, _ = await d.floor_pose()
            assert abs((x1 - x0) - 30) < 1.5, x1 - x0
        finally:
            await d.close()

    asyncio.run(go())


def test_goto_reaches_poses_on_the_floor(emulator: Emulator, domain: int) -> None:
    """The goto accuracy: final position error over poses in the open floor east of the bay
    (x 160..200, y 110..190: nothing in the way; goto has a bumper, not a path planner)."""
    rng = random.Random(5)
    n = int(os.environ.get("TEOP_GOTO_POSES", "8"))  # more for a measurement
    targets = [(150.0, 120.0, 0.0)] + [(rng.uniform(160, 200), rng.uniform(110, 190), rng.choice([0.0, 90.0, 180.0, 270.0]))
                                       for _ in range(n - 1)]

    async def go() -> list[tuple[float, float]]:
        d = _driver(domain)
        await d.connect()
        errors = []
        try:
            await behaviours.goto(d, x_cm=75, y_cm=118, speed_pct=100)
            for x, y, h in targets:
                await behaviours.goto(d, x_cm=x, y_cm=y, heading_deg=h, speed_pct=100)
                await asyncio.sleep(0.3)  # the behaviour under test: settled, the robot stands still
                px, py, ph = await d.floor_pose()
                dh = abs((ph - h + 180) % 360 - 180)
                errors.append((math.hypot(px - x, py - y), dh))
        finally:
            await d.close()
        return errors

    errors = asyncio.run(go())
    pos = sorted(e for e, _ in errors)
    p50 = statistics.median(pos)
    p99 = pos[min(len(pos) - 1, math.ceil(0.99 * len(pos)) - 1)]
    print(f"goto final position error over {len(pos)} poses: p50 {p50:.2f} cm, p99 {p99:.2f} cm; "
          f"heading error max {max(h for _, h in errors):.2f} deg")
    assert p50 <= 1.0 and p99 <= 2.0, pos
    assert max(h for _, h in errors) <= 6.0
    # the emulator's ground truth agrees: where the world has the robot at the end
    emulator.stop()
    summary = [r for r in emulator.records() if r["kind"] == "world_summary"][-1]
    x, y, h = summary["robots"]["R1"]["pose"]
    tx, ty, _ = targets[-1]
    assert math.hypot(x - tx, y - ty) <= 2.6


def test_the_command_stream_has_a_deadline(emulator: Emulator, domain: int) -> None:
    """One wheel command and no more (a stalled host): the driver repeats it until its
    deadline, then publishes zero, and the robot stops; nothing is published after."""
    async def go(lis) -> None:
        d = _driver(domain, deadman_s=0.4, stream_hz=20)
        await d.connect()
        try:
            await asyncio.sleep(0.3)  # a quiet stretch before the one command (what came before is not counted)
            t0 = time.monotonic()
            await d.set_wheel_speeds(50, 50)
            await asyncio.sleep(1.5)  # the behaviour under test: the host says nothing more
            sent = [c for c in lis.cmd if c[0] >= t0 - 0.01]
            moving = [c for c in sent if c[1] != 0]
            assert len(moving) >= 3, sent  # repeated (20 Hz, fewer on a loaded machine) until the deadline
            assert moving[-1][0] - moving[0][0] <= 0.4 + 0.3
            zero_after = [c for c in sent if c[1] == 0 and c[0] > moving[-1][0]]
            assert zero_after and zero_after[0][0] - moving[-1][0] < 0.2  # then a zero, once
            assert len(zero_after) == 1
            assert abs(lis.odom[-1][1]) < 1e-3  # the robot stands
        finally:
            await d.close()

    with listening(domain, "/R1") as lis:
        asyncio.run(go(lis))


def test_the_emulated_base_stops_itself_when_cmd_vel_goes_quiet(emulator: Emulator, domain: int) -> None:
    """As diff_drive_controller's cmd_vel_timeout (0.5 s): a last Twist, then silence."""
    with listening(domain, "/R1") as lis:
        time.sleep(1.0)  # DDS discovery has no event to wait on here: the first Twists would go nowhere
        end = time.monotonic() + 1.0
        while time.monotonic() < end:
            lis.send(0.1)
            time.sleep(0.05)  # the behaviour under test: a stream of Twists for a second
        last = time.monotonic()  # the last Twist was sent just now
        assert any(v > 0.09 for _, v, _, _ in lis.odom[-5:]), lis.odom[-5:]  # the robot moves
        stopped = lis.wait(lambda v: abs(v) < 1e-3, 3.0, "the robot stopped")
        gap = stopped - last
        print(f"stopped {gap:.3f} s after the last cmd_vel")
        # 0.5 s of the emulated base's clock, which a loaded machine may stretch or catch up
        assert 0.3 <= gap <= 1.0, gap
    lines = [r for r in emulator.lines() if r.get("kind") == "cmd_vel_timeout"]
    assert lines and lines[0]["robot"] == "R1"


def test_link_lost_when_the_robot_goes_silent(tmp_path: Path, domain: int) -> None:
    emu = Emulator(LAB, "R1", domain, tmp_path)

    async def go() -> None:
        d = _driver(domain, stale_s=0.3)
        await d.connect()
        try:
            assert d.link_state() is LinkState.OK
            emu.proc.kill()  # the robot's PC is gone: no more odometry
            t0 = time.monotonic()
            seen = []

            def lost() -> bool:
                seen.append(d.link_state())
                return d.link_state() is LinkState.LOST

            with contextlib.suppress(AssertionError):
                await waits.until(lost, 3.0, "the link lost")
            assert d.link_state() is LinkState.LOST and LinkState.DEGRADED in seen
            assert time.monotonic() - t0 <= 3 * 0.3 + 0.2  # three stale periods
            with pytest.raises(DriverError, match="robot R1: set wheel speeds: link lost"):
                await d.set_wheel_speeds(30, 30)
        finally:
            await d.close()

    try:
        asyncio.run(go())
    finally:
        emu.stop()


def test_connect_without_a_robot_fails_naming_the_topic(domain: int) -> None:
    async def go() -> None:
        d = _driver(domain, connect_timeout_s=1.0)
        with pytest.raises(DriverError, match=r"robot R1: no odometry on /R1/odom within 1 s"):
            await d.connect()

    asyncio.run(go())


def _lab(domain: int, robots: int, jobs: int) -> object:
    data = read_toml(LAB)
    for node in data["nodes"]:
        if node.get("driver") == "ros2":
            node["options"]["domain_id"] = domain
    data["jobs"][0]["count"] = jobs
    return restrict_robots(site_from_dict(data, LAB), robots)


@pytest.mark.slow
def test_the_warehouse_runs_on_two_emulated_ros2_robots(tmp_path: Path, domain: int) -> None:
    """configs/lab-ros2.toml, 2 robots, 2 jobs: every job done, the check clean, no breach."""
    site = _lab(domain, 2, 2)
    emu = Emulator(LAB, "R1,R2", domain, tmp_path, time_scale=0.5)  # twice as fast as real time
    try:
        res = asyncio.run(run_site(site, events_path=tmp_path / "events.jsonl", time_scale=0.5))  # type: ignore[arg-type]
    finally:
        emu.stop()
    world = emu.records()
    breaches = [r for r in world if r["kind"] in ("collision", "zone_shared")]
    assert len(res.done) == 2 and not res.failed
    report = check_records(res.records + breaches)
    assert report.ok, report.violations
    assert not breaches
    summary = [r for r in world if r["kind"] == "world_summary"][-1]
    for rid, (hx, hy) in {"R1": (75, 94), "R2": (95, 74)}.items():  # both parked back in their slots
        x, y, _ = summary["robots"][rid]["pose"]
        assert math.hypot(x - hx, y - hy) < 3.0, (rid, x, y)


def test_the_lab_site_loads() -> None:
    site = load_site(LAB)
    assert [n.robot.driver for n in site.robot_nodes if n.robot] == ["ros2"] * 4
