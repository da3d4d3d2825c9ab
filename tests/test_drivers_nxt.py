"""The NXT driver through nxt-python's devfile backend against the emulated brick on a pty."""

from __future__ import annotations

import asyncio
import contextlib
import os
import re
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from drivers import LinkState, make_driver
from drivers.base import Colour
from drivers.options import NxtOptions
from sim_backend.backing import BenchBacking
from sim_backend.nxt_brick import BATTERY_COUNT_TO_MV, NO_REPLY, EmulatedNxtBrick
from teop_hw.errors import DriverError, UnsupportedError
from tests.waits import until

ROOT = Path(__file__).resolve().parent.parent

FAST = {"call_timeout_s": 0.5, "link_timeout_s": 1.0, "reconnect_max_s": 0.2}


WAREHOUSE = {"side_ultrasonic_port": 2}
"""The warehouse build: the NXT 2.0 set plus a second ultrasonic on port 2 (docs/nxt-build.md)."""


def _mv(mv: float) -> int:
    """What the brick reports for ``mv``: its AD steps of 13.848 mV (c_ui.c)."""
    return round(round(mv / BATTERY_COUNT_TO_MV) * BATTERY_COUNT_TO_MV)


async def _brick(tmp_path: Path, **kw) -> tuple[EmulatedNxtBrick, BenchBacking]:
    backing = BenchBacking(distance_cm=kw.pop("distance_cm", 42.0), colour=kw.pop("colour", Colour.WHITE))
    build = NxtOptions(device="-", **kw.pop("build", {}))
    brick = EmulatedNxtBrick(backing, link=str(tmp_path / "rfcomm0"), latency_ms=kw.pop("latency_ms", 5.0),
                             build=build, **kw)
    await brick.start()
    return brick, backing


async def test_info_battery_and_every_sensor_of_the_warehouse_build(tmp_path):
    brick, backing = await _brick(tmp_path, distance_cm=37.0, colour=Colour.GREEN, build=WAREHOUSE)
    robot = make_driver("nxt", "R1", {"device": brick.device, **WAREHOUSE, **FAST})
    await robot.connect()
    try:
        info = await robot.info()
        assert info["firmware"] == "1.29" and info["name"] == "NXT" and info["address"].startswith("00:16:53")
        assert await robot.battery_mv() == _mv(8000)
        assert await robot.distance_cm() == 37.0
        assert await robot.side_distance_cm("left") == 30.0
        with pytest.raises(UnsupportedError):
            await robot.side_distance_cm("right")
        assert await robot.floor_colour() is Colour.GREEN
        with pytest.raises(UnsupportedError):
            await robot.line_reflect_pct()  # no light sensors in the NXT 2.0 set
        assert await robot.touch_pressed() is False
        backing.touch = True
        assert await robot.touch_pressed() is True
        assert robot.link_state() is LinkState.OK
        # The ultrasonics went over low-speed I2C: write, status poll, read.
        assert {0x0F, 0x0E, 0x10} <= set(brick.opcodes)
    finally:
        await robot.close()
        await brick.stop()
    assert robot.link_state() is LinkState.DISCONNECTED


async def test_a_build_with_two_light_sensors_reads_the_line(tmp_path):
    backing = BenchBacking()
    opts = {"touch_port": None, "light_left_port": 1, "light_right_port": 2}
    brick = EmulatedNxtBrick(backing, build=NxtOptions(device="-", **opts), latency_ms=2.0)
    await brick.start()
    robot = make_driver("nxt", "R1", {"device": brick.device, **opts, **FAST})
    await robot.connect()
    try:
        left, right = await robot.line_reflect_pct()
        assert left == pytest.approx(72.0, abs=3.0) and right == pytest.approx(72.0, abs=3.0)  # white floor
        backing.colour = Colour.BLACK
        left, right = await robot.line_reflect_pct()
        assert left < 12 and right < 12
        with pytest.raises(UnsupportedError):
            await robot.touch_pressed()
    finally:
        await robot.close()
        await brick.stop()


async def test_the_default_build_is_refused_nothing_and_a_chained_lego_ultrasonic_is(tmp_path):
    """The LEGO ultrasonic answers at 0x02 only (one connector, a fixed address): a second one
    "chained" at another address is absent, and connecting says so in one line."""
    brick, _ = await _brick(tmp_path)
    robot = make_driver("nxt", "R1", {"device": brick.device, **FAST})
    await robot.connect()  # the defaults: what one NXT 2.0 set builds
    await robot.close()
    chained = make_driver("nxt", "R1", {"device": brick.device, "side_ultrasonic_port": 4,
                                        "side_ultrasonic_address": 4, **FAST})
    with pytest.raises(DriverError, match="robot R1: cannot connect: .*timeout"):
        await chained.connect()
    await brick.stop()


async def test_motors_count_tacho_without_replies_and_the_claw_moves(tmp_path):
    brick, backing = await _brick(tmp_path)
    robot = make_driver("nxt", "R1", {"device": brick.device, **FAST})
    await robot.connect()
    try:
        t0 = await robot.wheel_odometry_deg()
        await robot.set_wheel_speeds(50, -50)
        await until(lambda: backing.tacho[0] - t0[0] > 40 and backing.tacho[1] - t0[1] < -40, 5.0, "the wheels turning")
        await robot.stop()
        t1 = await robot.wheel_odometry_deg()
        assert t1[0] - t0[0] > 40 and t1[1] - t0[1] < -40
        # Wheel commands ask for no reply: a SET_OUTPUT_STATE telegram of type 0x80.
        replies_before = brick.pty.bytes_out
        await robot.set_wheel_speeds(20, 20)
        await until(lambda: backing.left_pct == 20 and backing.right_pct == 20, 2.0, "the wheel command taken")
        assert brick.pty.bytes_out == replies_before
        await robot.stop()
        await robot.set_claw(open_claw=True)
        assert backing.claw_open
        await robot.set_claw(open_claw=False)
        assert not backing.claw_open
        await robot.close()
        await robot.connect()  # a new session resets the rotation counts
        assert await robot.wheel_odometry_deg() == (0.0, 0.0)
        assert backing.tacho[0] > 40
    finally:
        await robot.close()
        await brick.stop()
    assert NO_REPLY == 0x80


async def test_the_brick_stops_the_wheels_itself_when_commands_stop(tmp_path):
    brick, backing = await _brick(tmp_path)
    robot = make_driver("nxt", "R1", {"device": brick.device, "deadman_s": 0.2, **FAST})
    await robot.connect()
    try:
        await robot.set_wheel_speeds(60, 60)
        await until(lambda: backing.left_pct == 60, 2.0, "the wheels driven")
        brick.pull()  # the link drops right after a motor command
        await until(lambda: backing.left_pct == 0 and backing.right_pct == 0, timeout=2.0)
        moved = backing.tacho[0]
        assert moved < 60 / 100 * 614 * 0.2 + 15  # no more than the tacho limit (plus a step)
    finally:
        await robot.close()
        await brick.stop()


async def test_pulled_link_is_lost_then_reconnects_and_stops_the_motors(tmp_path):
    brick, backing = await _brick(tmp_path)
    robot = make_driver("nxt", "R1", {"device": brick.device, "deadman_s": 5.0, **FAST})
    await robot.connect()
    try:
        await robot.set_wheel_speeds(30, 30)
        brick.pull()
        with pytest.raises(DriverError) as err:
            await robot.distance_cm()
        assert err.value.robot == "R1" and "link lost" in err.value.reason
        assert robot.link_state() is LinkState.LOST
        backing.set_wheels(30, 30)  # whatever the brick did meanwhile ...
        brick.restore()
        await until(lambda: robot.link_state() is LinkState.OK)
        assert robot.reconnects == 1
        await until(lambda: backing.left_pct == 0)  # ... the reconnect stopped it first
        assert await robot.distance_cm() == 42.0
    finally:
        await robot.close()
        await brick.stop()


async def test_a_short_drop_is_ridden_out(tmp_path):
    brick, _ = await _brick(tmp_path)
    robot = make_driver("nxt", "R1", {"device": brick.device, "call_timeout_s": 0.5, "link_timeout_s": 3.0,
                                      "reconnect_max_s": 0.2})
    await robot.connect()
    try:
        brick.pull()
        asyncio.get_running_loop().call_later(0.3, brick.restore)
        assert await robot.distance_cm() == 42.0  # waited for the link, then retried
        assert robot.reconnects == 1
    finally:
        await robot.close()
        await brick.stop()


async def test_silent_brick_times_out_with_the_robot_named(tmp_path):
    brick, _ = await _brick(tmp_path)
    robot = make_driver("nxt", "R7", {"device": brick.device, **FAST})
    await robot.connect()
    try:
        brick.muted = True
        t0 = time.monotonic()
        with pytest.raises(DriverError) as err:
            await robot.distance_cm()
        assert time.monotonic() - t0 < 4.0
        assert err.value.robot == "R7"
        assert robot.link_state() is LinkState.LOST
        brick.muted = False
        await until(lambda: robot.link_state() is LinkState.OK)
    finally:
        await robot.close()
        await brick.stop()


async def test_garbage_on_the_wire_resynchronises(tmp_path):
    brick, _ = await _brick(tmp_path)
    robot = make_driver("nxt", "R1", {"device": brick.device, **FAST, "link_timeout_s": 3.0})
    await robot.connect()
    try:
        brick.pty.write(b"\x05\x00\xff\xee\x01\x02\x03")  # a bogus frame from the brick's side
        assert await robot.distance_cm() == 42.0
        assert await robot.motor_tacho_deg("left") == 0.0
        # And garbage towards the brick is skipped by its framing.
        assert brick.garbage_bytes == 0
        brick._on_bytes(b"\xff\xff\x00\x01")
        assert brick.garbage_bytes > 0
        assert await robot.distance_cm() == 42.0
    finally:
        await robot.close()
        await brick.stop()


async def _idle_host_keeps_the_brick_awake(tmp_path: Path, sleep_s: float, idle_s: float) -> None:
    brick, _ = await _brick(tmp_path, sleep_after_s=sleep_s)
    robot = make_driver("nxt", "R1", {"device": brick.device, **FAST})
    await robot.connect()
    try:
        assert (await robot.info())["sleep_timeout_s"] == sleep_s
        await asyncio.sleep(idle_s)  # the behaviour under test: an idle host, for idle_s
        assert not brick.asleep and robot.link_state() is LinkState.OK
        # KEEP_ALIVE (0x0D) at a quarter of the setting kept it up, nothing else did.
        assert list(brick.opcodes).count(0x0D) >= idle_s / sleep_s * 4 - 2
        assert robot.battery_reading_mv() == _mv(8000)
    finally:
        await robot.close()
        await brick.stop()


async def test_keep_alive_keeps_an_idle_brick_awake(tmp_path):
    """Six sleep periods of a 2 s setting (a short setting: the brick's timer is the same)."""
    await _idle_host_keeps_the_brick_awake(tmp_path, sleep_s=2.0, idle_s=12.0)


@pytest.mark.slow
@pytest.mark.timeout(200)
@pytest.mark.full_length  # two minutes of real time; the 2 s / 12 s one below always runs
async def test_an_idle_host_keeps_a_brick_with_a_20s_sleep_setting_awake_for_two_minutes(tmp_path):
    await _idle_host_keeps_the_brick_awake(tmp_path, sleep_s=20.0, idle_s=120.0)


async def test_wrong_brick_name_is_refused(tmp_path):
    brick, _ = await _brick(tmp_path)
    robot = make_driver("nxt", "R1", {"device": brick.device, "name": "LAB-3", **FAST})
    with pytest.raises(DriverError, match="is 'NXT', not 'LAB-3'"):
        await robot.connect()
    await brick.stop()


async def test_missing_device_is_one_line(tmp_path):
    robot = make_driver("nxt", "R1", {"device": str(tmp_path / "nope"), **FAST})
    with pytest.raises(DriverError, match="robot R1: cannot connect: .*No such file"):
        await robot.connect()


def _emulator(link: Path) -> subprocess.Popen:
    proc = subprocess.Popen([sys.executable, "-m", "sim_backend.nxt_brick", "--link", str(link),
                             "--latency-ms", "30"], cwd=ROOT, stdout=subprocess.PIPE, text=True)
    assert proc.stdout is not None
    assert proc.stdout.readline().strip() == str(link)
    return proc


def test_robot_check_against_the_emulated_brick(tmp_path):
    proc = _emulator(tmp_path / "nxt0")
    try:
        out = subprocess.run([sys.executable, "-m", "teop_hw", "robot", "check", "--driver", "nxt",
                              "--device", str(tmp_path / "nxt0")], cwd=ROOT, capture_output=True,
                             text=True, timeout=60)
    finally:
        proc.send_signal(signal.SIGTERM)
        proc.wait(timeout=10)
    assert out.returncode == 0, out.stdout + out.stderr
    assert "firmware: 1.29" in out.stdout and f"battery: {_mv(8000)} mV" in out.stdout
    for motor in ("left", "right", "claw"):
        assert f"motor {motor}: pulsed, tacho moved" in out.stdout
    # The stock build's line follower reads one sensor a period: at most one per 30 ms round trip.
    rate = re.search(r"loop rate: line following ([0-9.]+) Hz, wall following not fitted", out.stdout)
    assert rate and 5.0 < float(rate[1]) < 1000 / 30, out.stdout
    assert out.stdout.rstrip().endswith("ok")


def test_robot_check_fails_when_nothing_answers(tmp_path):
    out = subprocess.run([sys.executable, "-m", "teop_hw", "robot", "check", "--driver", "nxt",
                          "--device", str(tmp_path / "none")], cwd=ROOT, capture_output=True, text=True,
                         timeout=60)
    assert out.returncode == 1
    assert "Traceback" not in out.stderr + out.stdout
    assert "FAILED" in out.stdout


async def test_killing_the_emulator_process_mid_task_and_starting_it_again(tmp_path):
    link = tmp_path / "nxt0"
    proc = _emulator(link)
    robot = make_driver("nxt", "R1", {"device": str(link), "call_timeout_s": 0.5, "link_timeout_s": 0.5,
                                      "reconnect_max_s": 0.3})
    await robot.connect()
    try:
        await robot.set_wheel_speeds(40, 40)
        os.kill(proc.pid, signal.SIGKILL)
        proc.wait(timeout=10)
        async def failed() -> DriverError | None:  # the control loop of a task: it ends with the reason
            try:
                await robot.wheel_odometry_deg()
            except DriverError as exc:
                return exc
            return None

        err = await until(failed, 5.0, "the link lost", every=0.05)
        assert re.search("robot R1: .*link lost", str(err)), err
        assert robot.link_state() is LinkState.LOST
        proc = _emulator(link)
        await until(lambda: robot.link_state() is LinkState.OK, timeout=10.0)
        assert await robot.distance_cm() == 42.0
    finally:
        await robot.close()
        proc.send_signal(signal.SIGTERM)
        proc.wait(timeout=10)


async def test_slow_replies_mark_the_link_degraded_then_ok_again(tmp_path):
    brick, _ = await _brick(tmp_path, latency_ms=60.0)
    robot = make_driver("nxt", "R1", {"device": brick.device, "degraded_ms": 40, **FAST})
    await robot.connect()
    try:
        for _ in range(5):
            await robot.distance_cm()
        assert robot.link_state() is LinkState.DEGRADED
        brick.latency_s = 0.002
        for _ in range(8):
            await robot.distance_cm()
        assert robot.link_state() is LinkState.OK
    finally:
        await robot.close()
        await brick.stop()


async def test_a_device_that_is_no_tty_is_one_line(tmp_path):
    plain = tmp_path / "plain"
    plain.write_text("not a brick")
    robot = make_driver("nxt", "R1", {"device": str(plain), **FAST})
    with pytest.raises(DriverError, match="robot R1: cannot connect: .* is not a serial device"):
        await robot.connect()


async def test_an_auto_speed_follows_the_loops_measured_rate(tmp_path):
    """speed_scale = "auto": the wheel power a program's 100 % becomes is the loop rate over
    full_speed_hz (16), so a slow link slows the robot; a fixed scale stays what it says."""
    powers = {}
    # fast: a 10 Hz loop over a 5 ms link, full speed from 5 Hz (room for a loaded machine)
    fast = {"control_period_s": 0.1, "full_speed_hz": 5.0}
    for name, latency_ms, opts in (("fast", 5.0, {"speed_scale": "auto", **fast}),
                                   ("slow", 150.0, {"speed_scale": "auto"}), ("fixed", 150.0, {"speed_scale": 0.6})):
        (tmp_path / name).mkdir()
        brick, backing = await _brick(tmp_path / name, latency_ms=latency_ms)
        robot = make_driver("nxt", "R1", {"device": brick.device, **opts})
        await robot.connect()
        try:
            frames = brick.frames
            await robot.set_wheel_speeds(100, 100)
            await until(lambda frames=frames, brick=brick: brick.frames > frames, 5.0, "the left wheel's telegram")
            powers[name, "first"] = backing.left_pct  # no loop measured yet
            for _ in range(12):  # a closed loop: one look at the floor a period
                await robot.control_tick()
                await robot.floor_colour()
            frames = brick.frames
            await robot.set_wheel_speeds(100, 100)
            await until(lambda frames=frames, brick=brick: brick.frames > frames, 5.0, "the left wheel's telegram")
            powers[name] = backing.left_pct
            hz = robot.loop_rate_hz()
        finally:
            await robot.close()
            await brick.stop()
        if name == "slow":  # one 150 ms round trip a period: under 6.7 Hz, so under 6.7/16 of full speed
            assert hz < 6.7 and 5 < powers[name] < 100 * 6.7 / 16 + 1, (hz, powers)
    assert powers["fast", "first"] == powers["slow", "first"] == 30  # a slow start until measured
    assert powers["fast"] == 100  # 10 Hz: above its 5 Hz, full speed
    assert powers["fixed", "first"] == powers["fixed"] == 60


async def test_odometry_carries_on_across_a_power_cycle_and_a_dropped_link(tmp_path):
    """The brick counts from 0 after it boots (c_output.c cOutputInit) and forgets its sensor
    types (c_input.c cInputInit): the driver sees the boot on reconnect and keeps the odometry;
    a link that only dropped keeps counting on the brick and is not counted twice."""
    brick, backing = await _brick(tmp_path)
    robot = make_driver("nxt", "R1", {"device": brick.device, "deadman_s": 5.0, **FAST})
    await robot.connect()
    try:
        async def drive_to(deg: float) -> tuple[float, float]:
            await robot.set_wheel_speeds(50, 50)
            await until(lambda: backing.tacho[0] >= deg, timeout=5.0)
            await robot.stop()
            await until(lambda: backing.left_pct == 0 and backing.right_pct == 0, 2.0, "the wheels stopped")
            return await robot.wheel_odometry_deg()

        first = await drive_to(200)
        assert first[0] == pytest.approx(backing.tacho[0], abs=2)
        brick.power_cycle()
        with contextlib.suppress(DriverError):  # a call finds the link gone (or rides it out)
            await robot.distance_cm()
        await until(lambda: robot.reconnects == 1 and robot.link_state() is LinkState.OK)
        assert brick.boots == 1 and robot.brick_restarts == 1
        after = await robot.wheel_odometry_deg()
        assert after[0] == pytest.approx(first[0], abs=2)  # not back at 0
        second = await drive_to(backing.tacho[0] + 150)
        assert second[0] == pytest.approx(backing.tacho[0], abs=2)
        brick.pull()  # the link only: the brick keeps its counts
        with contextlib.suppress(DriverError):
            await robot.distance_cm()
        brick.restore()
        await until(lambda: robot.reconnects == 2 and robot.link_state() is LinkState.OK)
        assert robot.brick_restarts == 1 and brick.boots == 1
        assert (await robot.wheel_odometry_deg())[0] == pytest.approx(second[0], abs=2)
        assert (await robot.info())["brick_restarts"] == 1
    finally:
        await robot.close()
        await brick.stop()
