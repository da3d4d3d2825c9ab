"""The BLE driver through bleak's own client, with the emulated robot behind its backend seam."""

from __future__ import annotations

import pytest
from bleak import BleakClient

from drivers import LinkState
from drivers.base import Colour
from drivers.ble_robot import NUS_RX, NUS_TX, BleRobot
from drivers.options import BleOptions
from sim_backend.backing import BenchBacking
from sim_backend.ble_robot import EmulatedBleakClient, EmulatedBleakScanner, EmulatedBleRobot
from teop_hw.errors import DriverError
from tests.waits import until

FAST = {"call_timeout_s": 0.5, "link_timeout_s": 1.5, "reconnect_max_s": 0.2, "scan_timeout_s": 1.0}


async def _peripheral(address: str = "C0:FF:EE:00:01:01", name: str = "teop-t1", **kw):
    backing = BenchBacking(colour=kw.pop("colour", Colour.WHITE))
    emu = EmulatedBleRobot(backing, address=address, name=name, **kw)
    await emu.start()
    return emu, backing


def _driver(**opts) -> BleRobot:
    return BleRobot("B1", BleOptions(**{**FAST, **opts}), backend=EmulatedBleakClient,
                    scanner_backend=EmulatedBleakScanner)


async def test_the_backend_seam_is_bleaks_own_client():
    emu, _ = await _peripheral()
    client = BleakClient(emu.address, backend=EmulatedBleakClient)
    await client.connect()
    try:
        assert client.services.get_characteristic(NUS_RX) is not None
        assert client.services.get_characteristic(NUS_TX) is not None
        with pytest.raises(Exception, match="exceeds the MTU"):
            await client.write_gatt_char(NUS_RX, b"x" * 40, response=False)
    finally:
        await client.disconnect()
        await emu.stop()


async def test_scan_by_name_handshake_and_sensors_over_small_mtu():
    emu, backing = await _peripheral(colour=Colour.RED, mtu=23)
    robot = _driver(name="teop-t1")
    await robot.connect()
    try:
        info = await robot.info()
        assert info["name"] == "teop-t1" and info["protocol"] == "1"
        backing.battery = 7100
        assert await robot.battery_mv() == 7100
        assert await robot.floor_colour() is Colour.RED
        assert await robot.line_reflect_pct() == (45.0, 45.0)
        # An S reply is ~40 bytes: the 20-byte notifications split it, the driver joined it.
        assert emu.notifications >= 6
        await robot.set_wheel_speeds(100, -100)  # "@0 M 100 -100 500*CC" is over 20 bytes: chunked
        await until(lambda: backing.left_pct == 100 and backing.right_pct == -100, 2.0, "the chunked command taken")
        await robot.stop()
    finally:
        await robot.close()
        await emu.stop()


async def test_unknown_name_is_a_one_line_error():
    robot = _driver(name="nobody-here")
    with pytest.raises(DriverError, match="robot B1: cannot connect: no BLE robot advertising 'nobody-here'"):
        await robot.connect()


async def test_out_of_range_then_back():
    emu, backing = await _peripheral(address="C0:FF:EE:00:01:02")
    robot = _driver(address=emu.address, link_timeout_s=0.5)
    await robot.connect()
    try:
        await robot.set_wheel_speeds(30, 30)
        emu.drop()
        assert robot.link_state() is LinkState.LOST
        assert backing.left_pct == 0
        with pytest.raises(DriverError, match="link lost"):
            await robot.distance_cm()
        emu.restore()
        await until(lambda: robot.link_state() is LinkState.OK)
        assert robot.reconnects == 1
        assert await robot.distance_cm() == 42.0
    finally:
        await robot.close()
        await emu.stop()


async def test_reset_mid_session_reconnects():
    emu, _ = await _peripheral(address="C0:FF:EE:00:01:03")
    robot = _driver(address=emu.address)
    await robot.connect()
    try:
        emu.reset()
        await until(lambda: robot.resets == 1)
        assert await robot.battery_mv() == 8000
        assert robot.link_state() is LinkState.OK
    finally:
        await robot.close()
        await emu.stop()


async def test_writes_use_the_characteristics_size_not_bluezs_mtu_size():
    """BlueZ says mtu_size 23 whatever was negotiated; max_write_without_response_size knows."""
    emu, backing = await _peripheral(address="C0:FF:EE:00:01:04", mtu=185)
    robot = _driver(address=emu.address)
    writes: list[int] = []
    feed = emu.firmware.feed
    emu.firmware.feed = lambda data: (writes.append(len(data)), feed(data))[1]  # type: ignore[method-assign]
    await robot.connect()
    try:
        assert robot._client is not None and robot._client.mtu_size == 23
        assert robot.write_size == 182
        writes.clear()
        await robot.set_wheel_speeds(100, -100)  # 21 bytes: one write, not two
        await until(lambda: backing.left_pct == 100 and backing.right_pct == -100, 2.0, "the command taken")
        assert writes == [len(b"@0 M 100 -100 500*CC\n")]
    finally:
        await robot.close()
        await emu.stop()


async def test_connect_waits_for_a_slow_bluez_connection_up_to_connect_timeout():
    emu, _ = await _peripheral(address="C0:FF:EE:00:01:05", connect_s=0.6)
    slow = _driver(address=emu.address, connect_timeout_s=0.3)
    with pytest.raises(DriverError, match="robot B1: cannot connect: .*longer than 0.3 s"):
        await slow.connect()
    robot = _driver(address=emu.address, connect_timeout_s=2.0)
    await robot.connect()
    try:
        assert (await robot.info())["name"] == "teop-t1"
    finally:
        await robot.close()
        await emu.stop()


async def test_odometry_survives_a_board_reset():
    """The board counts from 0 after a reboot; the host adds what it had counted."""
    emu, backing = await _peripheral(address="C0:FF:EE:00:01:06")
    robot = _driver(address=emu.address)
    await robot.connect()
    try:
        backing.tacho = [400.0, 380.0]
        robot._snap = None
        assert await robot.wheel_odometry_deg() == (400.0, 380.0)
        emu.reset()  # boots: its counts restart at 0
        await until(lambda: robot.link_state() is LinkState.OK and robot.resets == 1)
        backing.tacho = [450.0, 420.0]  # then the wheels turn 50 / 40 degrees more
        robot._snap = None
        assert await robot.wheel_odometry_deg() == (450.0, 420.0)
        assert (await robot.info())["board_restarts"] == 1
    finally:
        await robot.close()
        await emu.stop()
