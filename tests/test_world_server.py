"""The world server (teop world) and the world driver: the physics in a process of its own.

Real pymunk world, real Unix socket, the real driver (drivers/world_robot.py) and, for the
records, a real Zenoh router with the site's event log: no mocks.
"""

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

from drivers import make_driver
from drivers.base import LinkState
from sim_backend.world_server import FLAT_MV, WorldClient, WorldServer
from teop_hw.cli import _run_daemon
from teop_hw.config import load_site, world_robots
from teop_hw.errors import ConfigError, DriverError, RunError
from teop_hw.events import EventLog
from teop_hw.runner import free_port
from teop_hw.transport import Transport, open_session
from tests import waits

ROOT = Path(__file__).resolve().parents[1]
SITE = ROOT / "configs" / "paper-warehouse.toml"
SCALE = 0.05


@pytest.fixture
def sock(tmp_path: Path) -> Path:
    return tmp_path / "world.sock"


async def _server(sock: Path, **kw) -> WorldServer:
    srv = WorldServer(load_site(SITE), sock, time_scale=SCALE, poses_every_s=0, **kw)
    await srv.start()
    return srv


def _robot(sock: Path, name: str, slot: int, **opts):
    return make_driver("world", name, {"socket": str(sock), "slot": slot, **opts})


async def _ticks(driver, n: int) -> None:
    for _ in range(n):
        await driver.control_tick()


def test_a_robot_drives_over_the_socket_and_senses_the_world(sock: Path) -> None:
    async def main() -> None:
        srv = await _server(sock)
        r1 = _robot(sock, "R1", 1)
        try:
            await r1.connect()
            assert r1.link_state() is LinkState.OK
            y0 = srv.world.robots["R1"].pose[1]
            t0 = r1.clock_s()
            for _ in range(40):
                await r1.set_wheel_speeds(60, 60)
                await r1.control_tick()
            body = srv.world.robots["R1"]
            assert body.pose[1] > y0 + 5, "the robot did not drive forward in the world"
            assert r1.clock_s() - t0 >= 40 * r1.control_period_s - 1e-9  # world time, tick by tick
            left, right = await r1.wheel_odometry_deg()
            assert left > 0 and right > 0 and abs(left - right) < 1
            assert await r1.distance_cm() == pytest.approx(srv.world.distance_cm("R1"), abs=1.0)
            assert (await r1.floor_colour()).value == srv.world.floor_colour("R1").value
            assert 7000 < await r1.battery_mv() <= 8000
            info = await r1.info()
            assert info["driver"] == "world" and info["slot"] == 1
        finally:
            await r1.close()
            await srv.close()

    asyncio.run(main())


def test_the_world_stops_a_robot_whose_command_stream_stops(sock: Path) -> None:
    async def main() -> None:
        srv = await _server(sock)
        r1 = _robot(sock, "R1", 1, deadman_s=0.1)
        try:
            await r1.connect()
            await r1.set_wheel_speeds(80, 80)
            await r1.control_tick()
            body = srv.world.robots["R1"]
            assert body.left_pct == 80
            start = srv.world.sim_time_s
            await srv.world.wait_ticks(round(0.25 / srv.world.dt))  # no command for 0.25 s of world time
            assert body.left_pct == 0 and body.right_pct == 0, "no self-stop after the deadman time"
            y = body.pose[1]
            await srv.world.wait_ticks(20)
            assert body.pose[1] == pytest.approx(y, abs=0.5)
            assert srv.world.sim_time_s - start < 1.0
        finally:
            await r1.close()
            await srv.close()

    asyncio.run(main())


def test_a_dead_host_leaves_its_robot_standing_and_a_restarted_one_finds_it_there(sock: Path) -> None:
    async def main() -> None:
        srv = await _server(sock)
        r1, r2 = _robot(sock, "R1", 1), _robot(sock, "R2", 2)
        try:
            await r1.connect()
            await r2.connect()
            for _ in range(20):
                await r1.set_wheel_speeds(60, 60)
                await r1.control_tick()
            # R1's host dies: its socket closes without a word (kill -9)
            assert r1._writer is not None
            r1._closing = True
            r1._writer.transport.abort()
            await srv.world.wait_ticks(50)
            stopped = srv.world.robots["R1"].pose
            assert srv.world.robots["R1"].left_pct == 0  # the deadman, not the hang-up, stopped it
            t = r2.clock_s()
            await _ticks(r2, 10)  # the world and the other robot go on
            assert r2.clock_s() > t
            again = _robot(sock, "R1", 1)  # the host restarted from scratch
            await again.connect()
            info = await again.info()
            x, y, _ = stopped
            assert info["pose"].startswith(f"({x:.1f}, {y:.1f})"), "the restarted host's robot was moved"
            await again.close()
        finally:
            await r2.close()
            await srv.close()

    asyncio.run(main())


def test_one_robot_one_driver_and_a_frozen_host_does_not_stop_the_world(sock: Path) -> None:
    async def main() -> None:
        srv = await _server(sock)
        r1, r2 = _robot(sock, "R1", 1), _robot(sock, "R2", 2)
        try:
            await r1.connect()
            with pytest.raises(DriverError, match="driven by another connection"):
                await _robot(sock, "R1", 1).connect()
            await r2.connect()
            # R1's host freezes right after a control tick was answered: it sends nothing more
            await r1.set_wheel_speeds(50, 50)
            await r1.control_tick()
            t0, wall0 = r2.clock_s(), time.monotonic()
            await _ticks(r2, 50)
            world_s, wall_s = r2.clock_s() - t0, time.monotonic() - wall0
            assert world_s >= 50 * r2.control_period_s - 1e-9
            # the world waited for the frozen host once (at most HOST_TURN_S), not at every step
            assert wall_s < 1.0 + 3 * world_s * SCALE + 1.0
            assert srv.world.robots["R1"].left_pct == 0  # its deadman stopped it meanwhile
        finally:
            await r1.close()
            await r2.close()
            await srv.close()

    asyncio.run(main())


def test_a_host_frozen_past_its_call_timeout_reads_the_answer_waiting_for_it(sock: Path, tmp_path: Path) -> None:
    """The world server in a process of its own; this process (the host) stands frozen for
    longer than the call timeout with a control tick outstanding: on waking it takes the
    answer from its socket, its link never counted as lost."""
    env = dict(os.environ, PYTHONPATH=str(ROOT))
    proc = subprocess.Popen([sys.executable, "-m", "teop_hw", "world", str(SITE), "--socket", str(sock),
                             "--time-scale", "0.1"], cwd=ROOT, env=env, stderr=subprocess.DEVNULL)

    async def main() -> None:
        def listening() -> bool:
            assert proc.poll() is None, "teop world exited"
            return sock.exists()

        await waits.until(listening, 30.0, "teop world listening", every=0.05)
        r1 = _robot(sock, "R1", 1, call_timeout_s=0.5)
        await r1.connect()
        try:
            asyncio.get_running_loop().call_later(0.01, time.sleep, 1.5)  # SIGSTOP-like: the loop stands
            t = r1.clock_s()
            await r1.control_tick()
            await _ticks(r1, 5)
            assert r1.clock_s() > t
            assert r1.link_state() is LinkState.OK and r1.reconnects == 0, r1.link_reason
        finally:
            await r1.close()

    try:
        _run_daemon(main())  # on uvloop, as teop host runs
    finally:
        proc.send_signal(signal.SIGINT)
        proc.wait(15)


def test_the_device_link_pulled_and_plugged_back(sock: Path) -> None:
    async def main() -> None:
        srv = await _server(sock)
        r1 = _robot(sock, "R1", 1, link_timeout_s=0.5, reconnect_max_s=0.2)
        try:
            await r1.connect()
            async with WorldClient(sock) as op:
                await op.call("unplug", robot="R1", seconds=1.5)
                await waits.until(lambda: r1.link_state() is LinkState.LOST, 1.0, "R1's link lost")
                with pytest.raises(DriverError, match="link lost"):
                    await r1.distance_cm()  # waits link_timeout_s, then fails naming the robot
                await waits.until(lambda: r1.link_state() is LinkState.OK, 5.0, "R1's link back")
                assert r1.reconnects == 1
                assert await r1.distance_cm() > 0
                await op.call("battery", robot="R1", mv=FLAT_MV)
                y = srv.world.robots["R1"].pose[1]
                for _ in range(20):
                    await r1.set_wheel_speeds(100, 100)
                    await r1.control_tick()
                assert srv.world.robots["R1"].pose[1] == pytest.approx(y, abs=0.2), "a flat battery still drives"
                with pytest.raises(RunError, match="no robot 'R9'"):
                    await op.call("carry", robot="R9")
        finally:
            await r1.close()
            await srv.close()

    asyncio.run(main())


def test_collisions_and_carries_reach_the_event_log(sock: Path, tmp_path: Path) -> None:
    """The world server writes its physical records to the log J_Dist keeps (here: the
    router's EventLog, as ``teop jdist --events`` runs it)."""
    site = load_site(SITE)
    events = tmp_path / "events.jsonl"

    async def main() -> None:
        endpoint = f"tcp/127.0.0.1:{free_port()}"
        router = await asyncio.to_thread(open_session, mode="router", listen=[endpoint])
        base = Transport(site.prefix, router, asyncio.get_running_loop())
        log = EventLog(base.share(), events)
        log.start()
        srv = await _server(sock, connect=[endpoint])
        r1, r2 = _robot(sock, "R1", 1), _robot(sock, "R2", 2)
        try:
            await r1.connect()
            await r2.connect()
            x, y, h = srv.world.robots["R2"].pose
            srv.world.place("R1", x, y - 14.0, h)  # nose to tail: the next step they touch
            for _ in range(10):
                await r1.set_wheel_speeds(60, 60)
                await r1.control_tick()
            async with WorldClient(sock) as op:
                moved = await op.call("carry", robot="R1", by="test")
            assert moved["slot"] == 1
            await r1.close()
            await r2.close()
            await srv.close()  # flushes, with the world's summary
            await log.settle()
        finally:
            await r1.close()
            await r2.close()
            await srv.close()
            log.close()
            await base.close()

    asyncio.run(main())
    records = [json.loads(line) for line in events.read_text().splitlines()]
    kinds = [r["kind"] for r in records]
    collision = next(r for r in records if r["kind"] == "collision")
    assert sorted(collision["robots"]) == ["R1", "R2"]
    carried = next(r for r in records if r["kind"] == "robot_carried")
    assert carried["robot"] == "R1" and carried["slot"] == 1 and carried["by"] == "test"
    assert kinds.count("world_link") == 4  # R1 and R2 attached, then detached
    summary = next(r for r in records if r["kind"] == "world_summary")
    assert set(summary["robots"]) == {"R1", "R2"} and summary["breaches"]


def test_teop_host_world_drives_the_sites_sim_robots_through_the_server(tmp_path: Path) -> None:
    site = world_robots(load_site(SITE), tmp_path / "w.sock")
    r1 = site.nodes["R1"].robot
    assert r1 is not None and r1.driver == "world"
    assert r1.options == {"slot": 1, "bay_count": 1, "battery_mv": 8000, "socket": str(tmp_path / "w.sock")}


def test_teop_world_cli_serves_and_carries(tmp_path: Path) -> None:
    """``teop world`` as a process: a robot host connects, ``teop world --carry`` moves it,
    SIGINT stops the server and removes its socket."""
    sock = tmp_path / "cli.sock"
    env = dict(os.environ, PYTHONPATH=str(ROOT))
    proc = subprocess.Popen([sys.executable, "-m", "teop_hw", "world", str(SITE), "--socket", str(sock),
                             "--time-scale", "0.1"], cwd=ROOT, env=env, stderr=subprocess.PIPE, text=True)
    try:
        def listening() -> bool:
            assert proc.poll() is None, proc.stderr.read() if proc.stderr else ""
            return sock.exists()

        waits.until_sync(listening, 30.0, "teop world listening")

        async def drive() -> None:
            r3 = _robot(sock, "R3", 3)
            await r3.connect()
            for _ in range(30):
                await r3.set_wheel_speeds(60, 60)
                await r3.control_tick()
            await r3.close()

        asyncio.run(drive())
        out = subprocess.run([sys.executable, "-m", "teop_hw", "world", str(SITE), "--socket", str(sock),
                              "--carry", "R3"], cwd=ROOT, env=env, capture_output=True, text=True, timeout=60)
        assert out.returncode == 0, out.stderr
        assert "R3 set down in bay slot 3" in out.stdout
        bad = subprocess.run([sys.executable, "-m", "teop_hw", "world", str(SITE), "--socket", str(sock),
                              "--carry", "R3", "--slot", "99"], cwd=ROOT, env=env, capture_output=True,
                             text=True, timeout=60)
        assert bad.returncode == 1 and "no bay slot 99" in bad.stderr and "Traceback" not in bad.stderr
    finally:
        proc.send_signal(signal.SIGINT)
        assert proc.wait(15) == 0
    assert not sock.exists()


def test_a_world_robot_without_its_socket_is_one_line_naming_the_option(tmp_path: Path) -> None:
    text = SITE.read_text().replace('driver = "sim"\noptions = { slot = 1, bay_count = 1, battery_mv = 8000 }',
                                    'driver = "world"\noptions = { slot = 1, bay_count = 1 }')
    assert 'driver = "world"' in text
    path = tmp_path / "site.toml"
    path.write_text(text)
    with pytest.raises(ConfigError) as info:
        load_site(path)
    assert str(info.value).startswith(f"{path}: nodes.R1.options.socket") and "required" in str(info.value)
