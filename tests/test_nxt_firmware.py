"""The emulated NXT brick against the LEGO firmware's behaviour (v1.29 source, see
sim_backend/nxt_brick.py), through nxt-python's devfile backend and raw telegrams; and the
driver's side of it: the firmware check, the battery filter."""

from __future__ import annotations

import asyncio
import statistics
import struct
import time
from pathlib import Path

import nxt.error
import pytest
from nxt.backend.devfile import DevFileSock
from nxt.motor import Mode as MotorMode
from nxt.motor import Port as MotorPort
from nxt.motor import RegulationMode, RunState
from nxt.sensor import Mode, Port, Type

from drivers.base import Colour
from drivers.nxt import BATTERY_POLL_S
from sim_backend.backing import BenchBacking
from sim_backend.layout import paper_testbed
from sim_backend.nxt_brick import BATTERY_COUNT_TO_MV, SAG_MV_AT_FULL_POWER, EmulatedNxtBrick
from sim_backend.world import World
from teop_hw.errors import DriverError
from teop_hw.robotfactory import make_driver
from tests.waits import until

FAST = {"call_timeout_s": 0.5, "link_timeout_s": 1.0, "reconnect_max_s": 0.2}


async def _brick(tmp_path: Path, **kw) -> tuple[EmulatedNxtBrick, BenchBacking, DevFileSock, object]:
    backing = BenchBacking(colour=kw.pop("colour", Colour.GREEN))
    brick = EmulatedNxtBrick(backing, link=str(tmp_path / "nxt0"), latency_ms=kw.pop("latency_ms", 2.0), **kw)
    await brick.start()
    sock = DevFileSock(brick.device)
    lib = await asyncio.to_thread(sock.connect)
    return brick, backing, sock, lib


async def _raw(sock: DevFileSock, frame: bytes) -> bytes:
    await asyncio.to_thread(sock.send, frame)
    return await asyncio.to_thread(sock.recv)


async def test_error_replies_carry_the_firmwares_codes_and_padding(tmp_path):
    """c_cmd.c cCmdHandleRemoteCommands: a bad port is ERR_RC_ILLEGAL_VAL (0xC0), GET_OUT_STATE
    and GET_IN_VALS pad with zeros, an opcode it does not handle is 0xBE, no program 0xEC."""
    brick, _, sock, _ = await _brick(tmp_path)
    try:
        assert await _raw(sock, bytes((0x00, 0x06, 5))) == bytes((0x02, 0x06, 0xC0)) + bytes(22)
        assert await _raw(sock, bytes((0x00, 0x07, 9))) == bytes((0x02, 0x07, 0xC0)) + bytes(13)
        assert await _raw(sock, bytes((0x00, 0x04, 7, 50, 1, 0, 0, 0x20, 0, 0, 0, 0))) == bytes((0x02, 0x04, 0xC0))
        assert await _raw(sock, bytes((0x00, 0x10, 4))) == bytes((0x02, 0x10, 0xC0))
        assert await _raw(sock, bytes((0x00, 0x21, 3))) == bytes((0x02, 0x21, 0xC0))
        assert await _raw(sock, bytes((0x00, 0x12))) == bytes((0x02, 0x12, 0xBE))  # GET_BUTTON_STATE: in the enum only
        assert await _raw(sock, bytes((0x00, 0x01))) == bytes((0x02, 0x01, 0xEC))
        assert await _raw(sock, bytes((0x00, 0x11))) == bytes((0x02, 0x11, 0xEC)) + bytes(20)
        # A telegram with the no-reply bit gets none: the next reply is the battery's.
        await asyncio.to_thread(sock.send, bytes((0x80, 0x06, 5)))
        reply = await _raw(sock, bytes((0x00, 0x0B)))
        assert reply[:3] == bytes((0x02, 0x0B, 0x00)) and len(reply) == 5
        keep = await _raw(sock, bytes((0x00, 0x0D)))
        assert keep == bytes((0x02, 0x0D, 0x00)) + struct.pack("<I", 600_000)
    finally:
        sock.close()
        await brick.stop()


async def test_readings_are_invalid_after_setinputmode_until_the_sensor_settles(tmp_path):
    """c_input.c cInputCtrl: a new type is invalid for INVALID_RELOAD_COLOR (400 ms) on the
    colour sensor; setting the same type again is invalid until the next pass."""
    brick, _, sock, lib = await _brick(tmp_path)
    try:
        await asyncio.to_thread(lib.set_input_mode, Port.S3, Type.COLOR_FULL, Mode.RAW)
        first = await asyncio.to_thread(lib.get_input_values, Port.S3)
        assert first[1] is False  # valid?
        await asyncio.sleep(0.2)  # the behaviour under test: still invalid 0.2 s later
        assert (await asyncio.to_thread(lib.get_input_values, Port.S3))[1] is False

        async def valid() -> tuple | None:
            values = await asyncio.to_thread(lib.get_input_values, Port.S3)
            return values if values[1] else None

        settled = await until(valid, 5.0, "the colour sensor settled")
        assert settled[1] is True and settled[7] == 3  # GREENCOLOR
        await asyncio.to_thread(lib.set_input_mode, Port.S3, Type.COLOR_FULL, Mode.RAW)
        await asyncio.sleep(0.03)  # the behaviour under test: the same type again, a moment later
        assert (await asyncio.to_thread(lib.get_input_values, Port.S3))[1] is True
    finally:
        sock.close()
        await brick.stop()


async def test_i2c_is_pending_for_its_bus_time_and_an_absent_device_is_a_bus_error(tmp_path):
    """c_cmd.c cCmdLSCheckStatus / c_lowspeed.c: STAT_COMM_PENDING while the transfer runs;
    no ACK for the address ends in ERR_COMM_BUS_ERR; a port not set up for I2C is
    ERR_COMM_CHAN_NOT_READY. The LEGO ultrasonic (port 4) answers at 0x02 only."""
    brick, _, sock, lib = await _brick(tmp_path, latency_ms=0.0)
    try:
        with pytest.raises(nxt.error.I2CError, match="not configured"):
            await asyncio.to_thread(lib.ls_write, Port.S4, bytes((0x02, 0x00)), 8)
        await asyncio.to_thread(lib.set_input_mode, Port.S4, Type.LOW_SPEED_9V, Mode.RAW)
        await asyncio.sleep(0.05)  # the sensor's power-up after SETINPUTMODE (the firmware's, emulated)
        await asyncio.to_thread(lib.ls_write, Port.S4, bytes((0x02, 0x00)), 16)
        with pytest.raises(nxt.error.I2CPendingError):
            await asyncio.to_thread(lib.ls_get_status, Port.S4)

        async def status() -> int | None:
            try:
                return await asyncio.to_thread(lib.ls_get_status, Port.S4)
            except nxt.error.I2CPendingError:
                return None

        assert await until(status, 5.0, "the I2C transfer done") == 16
        assert (await asyncio.to_thread(lib.ls_read, Port.S4))[:4] == b"V1.0"
        await asyncio.to_thread(lib.ls_write, Port.S4, bytes((0x04, 0x42)), 1)  # nobody at 0x04

        async def bus_error() -> str | None:
            try:
                await asyncio.to_thread(lib.ls_get_status, Port.S4)
            except nxt.error.I2CPendingError:
                return None
            except nxt.error.DirectProtocolError as exc:
                return str(exc)
            return None

        assert "communication bus error" in await until(bus_error, 5.0, "the bus error")
    finally:
        sock.close()
        await brick.stop()


async def test_only_keep_alive_resets_the_sleep_timer(tmp_path):
    """c_ui.c cUiCtrl: commands other than KEEP_ALIVE leave the sleep timer running."""
    brick, backing, sock, lib = await _brick(tmp_path, sleep_after_s=1.0)
    try:
        async def off() -> bool:  # switched off: no link
            try:
                await asyncio.to_thread(lib.get_battery_level)
                await asyncio.to_thread(lib.get_output_state, MotorPort.B)
            except (OSError, EOFError, ValueError, nxt.error.ProtocolError):
                return True
            return False

        await until(off, 5.0, "the brick switched off", every=0.1)
        assert brick.asleep and backing.left_pct == 0
    finally:
        sock.close()
        await brick.stop()
    awake, _, sock, lib = await _brick(tmp_path, sleep_after_s=1.0)
    try:
        for _ in range(20):
            assert await asyncio.to_thread(lib.keep_alive) == 1000
            await asyncio.sleep(0.1)  # the behaviour under test: 2 s of KEEP_ALIVEs alone
        assert not awake.asleep
    finally:
        sock.close()
        await awake.stop()


async def test_round_trips_jitter(tmp_path):
    async def spread(jitter_ms: float) -> tuple[float, float]:
        brick, _, sock, lib = await _brick(tmp_path, latency_ms=15.0, jitter_ms=jitter_ms, seed=4)
        trips = []
        try:
            for _ in range(40):
                t0 = time.perf_counter()
                await asyncio.to_thread(lib.get_battery_level)
                trips.append((time.perf_counter() - t0) * 1000)
        finally:
            sock.close()
            await brick.stop()
        q = statistics.quantiles(trips, n=10)
        return min(trips), q[-1] - q[0]

    low, steady = await spread(0.0)
    _, jittery = await spread(15.0)
    assert low >= 14.0
    assert jittery > steady + 8.0


async def test_the_battery_reads_in_ad_steps_and_sags_under_load(tmp_path):
    brick, backing, sock, lib = await _brick(tmp_path)
    try:
        backing.battery, backing.drain = 7421.0, 0.0
        want = round(round(7421 / BATTERY_COUNT_TO_MV) * BATTERY_COUNT_TO_MV)

        async def reading(ok) -> int | None:  # the UI refreshes the reading every 167 ms
            mv = await asyncio.to_thread(lib.get_battery_level)
            return mv if ok(mv) else None

        idle = await until(lambda: reading(lambda mv: mv == want), 5.0, "the idle reading")
        for motor in (MotorPort.B, MotorPort.C):  # both wheels at 100 %
            await asyncio.to_thread(lib.set_output_state, motor, 100, MotorMode.ON, RegulationMode.IDLE, 0,
                                    RunState.RUNNING, 0)
        loaded = await until(lambda: reading(lambda mv: mv < idle - SAG_MV_AT_FULL_POWER), 5.0, "the sagging reading")
        assert loaded == pytest.approx(idle - 2 * SAG_MV_AT_FULL_POWER, abs=BATTERY_COUNT_TO_MV)
    finally:
        sock.close()
        await brick.stop()


async def test_a_firmware_without_update_reset_count_is_refused_in_one_line(tmp_path):
    backing = BenchBacking()
    old = EmulatedNxtBrick(backing, link=str(tmp_path / "nxt0"), latency_ms=2.0, firmware=(1, 5))
    await old.start()
    try:
        sock = DevFileSock(old.device)
        lib = await asyncio.to_thread(sock.connect)  # kept: a dropped Brick closes its socket
        assert await _raw(sock, bytes((0x00, 0x21, 1))) == bytes((0x02, 0x21, 0xBE))
        lib.close()
        robot = make_driver("nxt", "R1", {"device": old.device, **FAST})
        with pytest.raises(DriverError, match=r"^robot R1: the brick at .* runs firmware 1\.05, .*1\.28 or later"):
            await robot.connect()
    finally:
        await old.stop()


async def test_the_battery_is_read_every_few_seconds_with_the_wheels_idle_and_median_filtered():
    """On a world clock 20 times faster than real time: the host asks four times a second;
    the brick is read at most every BATTERY_POLL_S (idle), every 10 s while driving, and a
    single odd reading does not move what the host sees."""
    world = World(paper_testbed(), seed=1)
    runner = asyncio.ensure_future(world.run(0.05))
    robot = make_driver("nxt", "R1", {"emulate": True, "slot": 1, "drain_mv_per_s": 0.0, **FAST}, world=world)
    await robot.connect()
    try:
        brick = robot.emulation
        assert isinstance(brick, EmulatedNxtBrick)

        async def polls(sim_s: float) -> int:
            before = list(brick.opcodes).count(0x0B)
            end = world.sim_time_s + sim_s
            while world.sim_time_s < end:
                await robot.battery_mv()
                await asyncio.sleep(0.25 * world.time_scale)  # the pacing is the behaviour: a poll every 0.25 s
            return list(brick.opcodes).count(0x0B) - before

        idle = await polls(30.0)
        assert 30.0 / BATTERY_POLL_S - 2 <= idle <= 30.0 / BATTERY_POLL_S + 1
        await robot.set_wheel_speeds(5, 5)
        assert await polls(30.0) <= 4  # under load only when the last reading is 10 s old
        await robot.stop()
        steady = await robot.battery_mv()
        world.robots["R1"].battery_mv -= 2000  # one reading far off (a motor's surge)
        await polls(BATTERY_POLL_S + 0.5)
        world.robots["R1"].battery_mv += 2000
        assert await robot.battery_mv() == steady
    finally:
        await robot.close()
        runner.cancel()
