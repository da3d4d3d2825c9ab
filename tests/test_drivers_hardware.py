"""Real robots: run only with ``pytest --run-hardware`` (never in CI).

Which robot: TEOP_NXT_DEVICE (default /dev/rfcomm0) and TEOP_NXT_BACKEND (devfile, usb or
bluetooth); TEOP_SERIAL_DEVICE (default /dev/ttyACM0); TEOP_BLE_ADDRESS or TEOP_BLE_NAME.
The robot must stand on its wheels with room to move a few centimetres.
"""

from __future__ import annotations

import io
import os
import statistics
import time

import pytest

from drivers import make_driver
from teop_hw.robotcheck import check_driver

pytestmark = pytest.mark.hardware


def _nxt():
    backend = os.environ.get("TEOP_NXT_BACKEND", "devfile")
    opts = {"backend": backend}
    if backend == "devfile":
        opts["device"] = os.environ.get("TEOP_NXT_DEVICE", "/dev/rfcomm0")
    return make_driver("nxt", "hw-nxt", opts)


def _serial():
    return make_driver("serial", "hw-serial", {"device": os.environ.get("TEOP_SERIAL_DEVICE", "/dev/ttyACM0")})


def _ble():
    if os.environ.get("TEOP_BLE_ADDRESS"):
        return make_driver("ble", "hw-ble", {"address": os.environ["TEOP_BLE_ADDRESS"]})
    return make_driver("ble", "hw-ble", {"name": os.environ.get("TEOP_BLE_NAME", "teop-robot")})


@pytest.mark.parametrize("build", [_nxt, _serial, _ble], ids=["nxt", "serial", "ble"])
async def test_self_test_passes_on_the_real_robot(build):
    robot = build()
    await robot.connect()
    out = io.StringIO()
    try:
        failed = await check_driver(robot, out)
    finally:
        await robot.close()
    assert failed == [], out.getvalue()
    assert "battery" in out.getvalue()


@pytest.mark.parametrize("build", [_nxt, _serial, _ble], ids=["nxt", "serial", "ble"])
async def test_line_sensing_loop_rate_on_the_real_robot(build):
    robot = build()
    await robot.connect()
    try:
        t0 = time.perf_counter()
        for _ in range(50):
            await robot.floor_colour()
            await robot.line_reflect_pct()
            await robot.set_wheel_speeds(0, 0)
        rate = 50 / (time.perf_counter() - t0)
        lat = sorted(robot.latencies_ms)
        print(f"loop {rate:.1f} Hz, reply p50 {statistics.median(lat):.1f} ms, p99 {lat[int(len(lat) * .99)]:.1f} ms")
        assert rate > 3.0
    finally:
        await robot.close()
