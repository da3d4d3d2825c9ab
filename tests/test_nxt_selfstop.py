"""The NXT's self-stop against the firmware-faithful emulator: a host process killed with
SIGKILL after a minute of driving, a link that dies, a stalled wheel, and what the firmware
does with tacho limits that are not reset (why the driver resets them)."""

from __future__ import annotations

import asyncio
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
from nxt.backend.devfile import DevFileSock
from nxt.motor import Mode, Port, RegulationMode, RunState

from drivers import make_driver
from drivers.nxt import reset_count_telegram, send_no_reply
from sim_backend.backing import WHEEL_DPS_AT_100, BenchBacking
from sim_backend.nxt_brick import EmulatedNxtBrick
from tests import waits

ROOT = Path(__file__).resolve().parent.parent
FAST = {"call_timeout_s": 0.5, "link_timeout_s": 1.0, "reconnect_max_s": 0.2}
SPEED_PCT = 30.0
DPS = SPEED_PCT / 100 * WHEEL_DPS_AT_100  # the wheels' speed at 30 % on the bench
HALF_SECOND_DEG = 0.5 * DPS

SITE = """
[site]
name = "selfstop"

[distributor]
neighbours = ["R1"]

[[resources]]
id = "floor"

[[tasks]]
id = "T1"
resources = ["floor"]
duration_s = 1.0
program = [{ op = "drive", until = "cm", cm = 9000, speed_pct = 30, timeout_s = 3000 }]

[[nodes]]
id = "R1"
kind = "robot"
driver = "nxt"
options = { device = "DEV", call_timeout_s = 1.0 }
neighbours = ["gw"]

[[nodes]]
id = "gw"
kind = "relay"
neighbours = ["R1"]

[[jobs]]
id = "J"
count = 1
sequences = [["T1"]]
"""


def _trace(path: Path) -> list[dict]:
    if not path.exists():
        return []
    return [json.loads(line) for line in path.read_text().splitlines() if line.endswith("}")]


DRIVE_S = 60.0 if os.environ.get("TEOP_FULL_LENGTH") else 15.0
"""How long the host drives before the kill: 15 s (some 300 wheel commands, whose tacho
limits would add up without the reset) in make test, the minute of the issue with
TEOP_FULL_LENGTH=1."""


@pytest.mark.slow
@pytest.mark.timeout(240)
def test_the_wheels_stop_within_half_a_second_of_travel_after_the_host_is_killed_after_a_minute(tmp_path):
    """`teop run` drives a brick (a separate emulator process, wheels on the bench) for
    DRIVE_S at 30 %, then is killed with SIGKILL: no stop command, no close. The brick itself
    stops the wheels within the travel of half a second (the tacho limit counted from the last
    command)."""
    link, trace = tmp_path / "nxt0", tmp_path / "trace.jsonl"
    brick = subprocess.Popen([sys.executable, "-m", "sim_backend.nxt_brick", "--link", str(link),
                              "--latency-ms", "30", "--jitter-ms", "10", "--trace", str(trace)],
                             cwd=ROOT, stdout=subprocess.PIPE, text=True)
    assert brick.stdout is not None and brick.stdout.readline().strip() == str(link)
    site = tmp_path / "site.toml"
    site.write_text(SITE.replace("DEV", str(link)))
    host = subprocess.Popen([sys.executable, "-m", "teop_hw", "run", str(site), "--headless"], cwd=ROOT,
                            stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    try:
        def driving() -> bool:
            assert host.poll() is None, host.stderr.read() if host.stderr else ""
            return any(r["pct"][1] for r in _trace(trace)[-5:])

        waits.until_sync(driving, 60.0, "the wheels started", every=0.1)
        started = time.monotonic()
        time.sleep(DRIVE_S)  # the behaviour under test: the robot drives a while
        assert host.poll() is None, "the host ended before it was killed"
        os.kill(host.pid, signal.SIGKILL)
        killed = time.monotonic()
        host.wait(timeout=10)
        time.sleep(3.0)  # the behaviour under test: what the brick does alone for 3 s
    finally:
        if host.poll() is None:
            host.kill()
        brick.send_signal(signal.SIGTERM)
        brick.wait(timeout=10)
    rows = _trace(trace)
    at_kill = max((r for r in rows if r["t"] <= killed), key=lambda r: r["t"])
    after = [r for r in rows if r["t"] > killed]
    stopped = next(r for r in after if r["pct"][1] == 0 and r["pct"][2] == 0)
    end = after[-1]
    for port in (1, 2):  # B and C, the wheels
        travel = end["tacho"][port] - at_kill["tacho"][port]
        assert at_kill["tacho"][port] > 0.75 * DPS * (killed - started)  # it did drive that minute
        assert 0 <= travel <= HALF_SECOND_DEG * 1.1, (port, travel, HALF_SECOND_DEG)
    assert stopped["t"] - killed <= 0.8  # the travel above is the bound; this says it did stop
    assert all(r["pct"][1] == 0 and r["pct"][2] == 0 for r in after if r["t"] >= stopped["t"])
    print(f"after {killed - started:.1f} s of driving: the wheels stopped {stopped['t'] - killed:.2f} s after "
          f"the kill, having turned {end['tacho'][1] - at_kill['tacho'][1]:.0f} / "
          f"{end['tacho'][2] - at_kill['tacho'][2]:.0f} deg (half a second: {HALF_SECOND_DEG:.0f} deg)")


async def _bench_brick(tmp_path: Path) -> tuple[EmulatedNxtBrick, BenchBacking]:
    backing = BenchBacking()
    brick = EmulatedNxtBrick(backing, link=str(tmp_path / "rfcomm0"), latency_ms=20.0, jitter_ms=5.0)
    await brick.start()
    return brick, backing


async def test_a_wheel_stalled_when_the_link_dies_goes_no_further_than_half_a_second_once_freed(tmp_path):
    """A wheel held still under power never reaches its tacho limit; freed after the link has
    died, it turns the rest of the last command's limit and stops."""
    brick, backing = await _bench_brick(tmp_path)
    robot = make_driver("nxt", "R1", {"device": brick.device, **FAST})
    await robot.connect()
    try:
        backing.stalled[0] = True
        for _ in range(60):  # three seconds of commands into a blocked left wheel
            await robot.set_wheel_speeds(SPEED_PCT, SPEED_PCT)
            await asyncio.sleep(0.05)  # the behaviour under test: a command every 50 ms
        brick.muted = True  # the link dies: the brick hears nothing more
        await asyncio.sleep(0.2)  # the behaviour under test: silence, the wheel still blocked
        held = backing.tacho[0]
        backing.stalled[0] = False
        await waits.until(lambda: backing.left_pct == 0 and backing.right_pct == 0, 5.0, "the brick's self-stop")
        assert 0 < backing.tacho[0] - held <= HALF_SECOND_DEG * 1.1
    finally:
        brick.muted = False
        await robot.close()
        await brick.stop()


def _drive(sock: DevFileSock, brick, *, reset: bool, seconds: float) -> None:
    limit = round(HALF_SECOND_DEG)
    end = time.monotonic() + seconds
    while time.monotonic() < end:
        if reset:
            send_no_reply(brick, [reset_count_telegram(Port.B)])
        brick.set_output_state(Port.B, int(SPEED_PCT), Mode.ON | Mode.BRAKE, RegulationMode.IDLE, 0,
                               RunState.RUNNING, limit)
        time.sleep(0.05)  # the behaviour under test: a command every 50 ms


@pytest.mark.parametrize("reset", [False, True])
async def test_the_firmware_adds_tacho_limits_up_unless_the_count_is_reset(tmp_path, reset):
    """d_output.c dOutputSetTachoLimit: each limit adds to the motor's target. Two seconds of
    commands carrying half a second of travel each, then silence: without UPDATE_RESET_COUNT
    the motor runs on for many seconds; with it, half a second."""
    brick, backing = await _bench_brick(tmp_path)
    sock = DevFileSock(brick.device)
    nxt_brick = await asyncio.to_thread(sock.connect)
    try:
        await asyncio.to_thread(_drive, sock, nxt_brick, reset=reset, seconds=2.0)
        at_silence = backing.tacho[0]
        await asyncio.sleep(1.5)  # the behaviour under test: how far the wheel runs on alone
        run_on = backing.tacho[0] - at_silence
        if reset:
            assert run_on <= HALF_SECOND_DEG * 1.1 and backing.left_pct == 0
        else:
            # still driving 1.5 s later, far past the half second a reset count allows (the bench's
            # wall-clock firmware, starved on a loaded machine, covers less than the full 1.5 s)
            assert run_on > 2.5 * HALF_SECOND_DEG and backing.left_pct == SPEED_PCT
    finally:
        sock.close()
        await brick.stop()
