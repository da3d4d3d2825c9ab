"""The serial driver through pyserial against the emulated line-protocol robot on a pty."""

from __future__ import annotations

import asyncio
import signal
import subprocess
import sys
from pathlib import Path

import pytest

from drivers import LinkState, make_driver
from drivers.base import Colour
from drivers.lineproto import LineAssembler, Snapshot, crc8, frame, parse
from sim_backend.backing import BenchBacking
from sim_backend.serial_robot import EmulatedSerialRobot
from teop_hw.errors import DriverError
from tests.waits import until

ROOT = Path(__file__).resolve().parent.parent
FAST = {"call_timeout_s": 0.4, "link_timeout_s": 1.5, "reconnect_max_s": 0.2, "reset_wait_s": 0.1}


async def _robot(tmp_path: Path, **kw) -> tuple[EmulatedSerialRobot, BenchBacking]:
    backing = BenchBacking(distance_cm=kw.pop("distance_cm", 42.0), colour=kw.pop("colour", Colour.WHITE))
    robot = EmulatedSerialRobot(backing, link=str(tmp_path / "ttyACM0"), latency_ms=kw.pop("latency_ms", 4.0))
    await robot.start()
    return robot, backing


async def _link_lost(robot) -> DriverError:
    """Until a reading fails: the driver has noticed the link is gone."""
    async def failed() -> DriverError | None:
        try:
            await robot.distance_cm()
        except DriverError as exc:
            return exc
        return None

    return await until(failed, 5.0, "the link lost", every=0.05)


def test_frames_carry_a_crc_and_garbage_is_refused():
    line = frame("@", 17, ["S"])
    assert line.endswith(b"\n") and parse(line[:-1]) is not None
    body = line[:-1]
    assert parse(body[:-1] + (b"0" if body[-1:] != b"0" else b"1")) is None  # a flipped CRC digit
    assert parse(b"@17 S*" + b"%02X" % crc8(b"@17 X")) is None
    assert parse(b"\xff\xfe*00") is None and parse(b"no star") is None
    asm = LineAssembler()
    assert asm.feed(b"=3 OK") == [] and asm.feed(b" 1*") == [] and asm.feed(b"00\n") == [b"=3 OK 1*00"]
    assert asm.feed(b"x" * 200 + b"\n") == [] and asm.garbage == 1
    snap = Snapshot(42, 30, 255, Colour.RED, 45, 46, True, 10, -12, 7900)
    assert Snapshot.from_words(tuple(snap.to_words())) == snap


async def test_handshake_sensors_motors_claw(tmp_path):
    emu, backing = await _robot(tmp_path, distance_cm=25.0, colour=Colour.YELLOW)
    robot = make_driver("serial", "A1", {"device": emu.device, **FAST})
    await robot.connect()
    try:
        info = await robot.info()
        assert info["protocol"] == "1" and info["firmware"] == "0.4" and "W" in info["capabilities"]
        backing.battery = 7654
        assert await robot.battery_mv() == 7654
        assert await robot.distance_cm() == 25.0
        assert await robot.side_distance_cm("left") == 30.0
        assert await robot.floor_colour() is Colour.YELLOW
        assert await robot.line_reflect_pct() == (62.0, 62.0)
        requests = emu.firmware.requests
        await robot.distance_cm()
        await robot.floor_colour()
        assert emu.firmware.requests == requests  # one S request serves a control period
        t0 = await robot.wheel_odometry_deg()
        await robot.set_wheel_speeds(50, 50)
        await until(lambda: backing.wheel_tacho_deg()[0] - t0[0] > 40, 5.0, "the wheels turning")
        await robot.stop()
        t1 = await robot.wheel_odometry_deg()
        assert t1[0] - t0[0] > 40
        await robot.set_claw(open_claw=True)
        assert backing.claw_open
    finally:
        await robot.close()
        await emu.stop()


async def test_deadman_stops_the_wheels(tmp_path):
    emu, backing = await _robot(tmp_path)
    robot = make_driver("serial", "A1", {"device": emu.device, "deadman_s": 0.2, **FAST})
    await robot.connect()
    try:
        await robot.set_wheel_speeds(40, 40)
        await until(lambda: backing.left_pct == 40, 1.0, "the wheels driven")
        await until(lambda: backing.left_pct == 0, timeout=1.0)
        assert emu.firmware.deadman_stops == 1
    finally:
        await robot.close()
        await emu.stop()


async def test_garbage_partial_lines_and_stale_replies_are_survived(tmp_path):
    emu, _ = await _robot(tmp_path)
    robot = make_driver("serial", "A1", {"device": emu.device, **FAST})
    await robot.connect()
    try:
        emu.inject(b"\x00\xff\xfe garbage\n=9 OK*00\n=200 OK 1 2 3")  # noise, a bad CRC, half a line
        emu.inject(b"*00\n" + frame("=", 201, ["OK", "5"]))  # the rest of it, then a stale reply
        assert await robot.battery_mv() == 8000
        assert robot.garbage >= 2 and robot.stale_replies >= 1
        assert robot.link_state() is LinkState.OK
    finally:
        await robot.close()
        await emu.stop()


async def test_board_reset_mid_session(tmp_path):
    emu, backing = await _robot(tmp_path)
    robot = make_driver("serial", "A1", {"device": emu.device, **FAST})
    await robot.connect()
    try:
        await robot.set_wheel_speeds(30, 30)
        emu.reset()
        assert 7000 < await robot.battery_mv() <= 8000  # lost, reconnected (handshake again), retried
        assert robot.resets == 1 and robot.reconnects == 1
        assert backing.left_pct == 0
    finally:
        await robot.close()
        await emu.stop()


async def test_cable_pulled_mid_task_then_replugged(tmp_path):
    emu, backing = await _robot(tmp_path)
    robot = make_driver("serial", "A1", {"device": emu.device, **FAST, "link_timeout_s": 0.5})
    await robot.connect()
    try:
        await robot.set_wheel_speeds(30, 30)
        emu.pull()
        assert backing.left_pct == 0
        err = await _link_lost(robot)
        assert err.robot == "A1" and "link lost" in err.reason
        emu.restore()
        await until(lambda: robot.link_state() is LinkState.OK)
        assert await robot.distance_cm() == 42.0
    finally:
        await robot.close()
        await emu.stop()


async def test_odometry_carries_on_after_the_replug_reset_the_board(tmp_path):
    """Reopening an Arduino's port reboots it (counts from 0); the host keeps the offset. Its
    HELLO comes before pyserial's open flushes the input, so the handshake's uptime tells."""
    emu, backing = await _robot(tmp_path)
    robot = make_driver("serial", "A1", {"device": emu.device, **FAST, "link_timeout_s": 0.5})
    await asyncio.sleep(1.3)  # the behaviour under test: the board has been up a while (beyond the 1 s slack)
    await robot.connect()
    try:
        backing.tacho = [720.0, 700.0]
        assert await robot.wheel_odometry_deg() == (720.0, 700.0)
        emu.pull()
        await _link_lost(robot)
        emu.restore()  # the board boots: HELLO, its counts from 0
        await until(lambda: robot.link_state() is LinkState.OK)
        backing.tacho = [760.0, 730.0]  # 40 / 30 degrees more since the reboot
        robot._snap = None
        assert await robot.wheel_odometry_deg() == (760.0, 730.0)
        assert robot.board_restarts == 1
    finally:
        await robot.close()
        await emu.stop()


async def test_a_reboot_whose_hello_was_lost_is_told_by_the_uptime(tmp_path):
    """An HC-05 link: the board rebooted while the link was down, its HELLO went nowhere, and
    reopening the port does not reset it; the handshake's uptime says it restarted."""
    emu, backing = await _robot(tmp_path)
    robot = make_driver("serial", "A1", {"device": emu.device, **FAST, "link_timeout_s": 0.5})
    await asyncio.sleep(1.3)  # the behaviour under test: the board has been up a while (beyond the 1 s slack)
    await robot.connect()
    try:
        backing.tacho = [300.0, 300.0]
        assert await robot.wheel_odometry_deg() == (300.0, 300.0)
        emu.pty.pull()
        emu.firmware.hello()  # reboots into the void
        await _link_lost(robot)
        emu.pty.open()  # no HELLO on this open
        await until(lambda: robot.link_state() is LinkState.OK)
        backing.tacho = [310.0, 320.0]
        robot._snap = None
        assert await robot.wheel_odometry_deg() == (310.0, 320.0)
        assert robot.board_restarts == 1
    finally:
        await robot.close()
        await emu.stop()


async def test_a_reconnect_without_a_reboot_keeps_the_counts_as_they_are(tmp_path):
    emu, backing = await _robot(tmp_path)
    robot = make_driver("serial", "A1", {"device": emu.device, **FAST, "link_timeout_s": 0.5})
    await robot.connect()
    try:
        backing.tacho = [300.0, 300.0]
        assert await robot.wheel_odometry_deg() == (300.0, 300.0)
        emu.pty.pull()  # the link drops, the board runs on (an HC-05 out of range)
        await _link_lost(robot)
        emu.pty.open()
        await until(lambda: robot.link_state() is LinkState.OK)
        robot._snap = None
        assert await robot.wheel_odometry_deg() == (300.0, 300.0)
        assert robot.board_restarts == 0
    finally:
        await robot.close()
        await emu.stop()


async def test_a_cr_before_the_newline_is_ignored_by_the_emulated_firmware():
    """PROTOCOL.md: a \\r before the \\n is ignored (the sketch's loop() keeps it only there)."""
    from drivers.lineproto import frame
    from sim_backend.line_firmware import LineFirmware

    backing = BenchBacking()
    fw = LineFirmware(backing, lambda _: None, latency_ms=1.0)
    line = frame("@", 0, ["M", "10", "10", "500"])
    fw.feed(line[:-1] + b"\r\n")
    await until(lambda: backing.left_pct == 10)
    fw.feed(line[:5] + b"\r" + line[5:])  # a CR inside a line is garbage
    assert fw.garbage == 1


async def test_a_second_opener_is_refused_and_the_first_keeps_its_link(tmp_path):
    emu, _ = await _robot(tmp_path)
    robot = make_driver("serial", "A1", {"device": emu.device, **FAST})
    probe = make_driver("serial", "scan", {"device": emu.device, **FAST})
    await robot.connect()
    try:
        with pytest.raises(DriverError, match="cannot connect: .*lock"):
            await probe.connect()
        assert await robot.distance_cm() == 42.0
    finally:
        await robot.close()
        await emu.stop()


async def test_refused_command_is_a_driver_error_not_a_lost_link(tmp_path):
    emu, _ = await _robot(tmp_path)
    robot = make_driver("serial", "A1", {"device": emu.device, **FAST})
    await robot.connect()
    try:
        with pytest.raises(DriverError, match="robot A1: version: unknown"):
            await robot._request("version", "Q")
        assert robot.link_state() is LinkState.OK
    finally:
        await robot.close()
        await emu.stop()


def test_robot_check_against_the_emulated_serial_robot(tmp_path):
    link = tmp_path / "ttyACM0"
    proc = subprocess.Popen([sys.executable, "-m", "sim_backend.serial_robot", "--link", str(link)], cwd=ROOT,
                            stdout=subprocess.PIPE, text=True)
    assert proc.stdout is not None and proc.stdout.readline().strip() == str(link)
    try:
        out = subprocess.run([sys.executable, "-m", "teop_hw", "robot", "check", "--driver", "serial",
                              "--device", str(link), "--option", "reset_wait_s=0.2"], cwd=ROOT,
                             capture_output=True, text=True, timeout=60)
    finally:
        proc.send_signal(signal.SIGTERM)
        proc.wait(timeout=10)
    assert out.returncode == 0, out.stdout + out.stderr
    assert "battery: 8000 mV" in out.stdout and "firmware: 0.4" in out.stdout
    assert "motor left: pulsed, tacho moved" in out.stdout and "motor right: pulsed" in out.stdout
