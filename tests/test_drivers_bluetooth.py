"""``backend = "bluetooth"``: the stdlib's RFCOMM socket instead of PyBluez, against the emulated
brick (the socket's far end is bridged to the brick's pty: the seam is only the socket's creation)."""

from __future__ import annotations

import asyncio
import os
import socket
from pathlib import Path

import pytest

import drivers.nxt_rfcomm as rfcomm
from drivers import check_options, make_driver
from sim_backend.backing import BenchBacking
from sim_backend.nxt_brick import EmulatedNxtBrick
from teop_hw.errors import DriverError


class _Bridge:
    """The radio: bytes between one end of a socket pair and the brick's serial device."""

    def __init__(self, device: str, loop: asyncio.AbstractEventLoop) -> None:
        self.device, self.loop = device, loop
        self.ends: list[tuple[socket.socket, int]] = []
        self.hosts: list[str] = []

    def open(self, host: str, timeout_s: float) -> socket.socket:
        self.hosts.append(host)
        ours, theirs = socket.socketpair()
        ours.setblocking(False)
        fd = os.open(self.device, os.O_RDWR | os.O_NOCTTY | os.O_NONBLOCK)
        self.loop.call_soon_threadsafe(self._pump, ours, fd)  # open() runs on the robot's worker thread
        theirs.settimeout(timeout_s)
        self.ends.append((ours, fd))
        return theirs

    def _pump(self, ours: socket.socket, fd: int) -> None:
        def up() -> None:
            try:
                data = ours.recv(4096)
            except BlockingIOError:
                return
            if data:
                os.write(fd, data)

        def down() -> None:
            try:
                data = os.read(fd, 4096)
            except (BlockingIOError, OSError):
                return
            if data:
                ours.sendall(data)

        self.loop.add_reader(ours.fileno(), up)
        self.loop.add_reader(fd, down)

    def close(self) -> None:
        for ours, fd in self.ends:
            self.loop.remove_reader(ours.fileno())
            self.loop.remove_reader(fd)
            ours.close()
            os.close(fd)


async def test_bluetooth_backend_talks_to_the_brick_without_pybluez(tmp_path: Path, monkeypatch) -> None:
    brick = EmulatedNxtBrick(BenchBacking(distance_cm=33.0), name="NXT-B1", link=str(tmp_path / "nxt"),
                             latency_ms=2.0)
    await brick.start()
    bridge = _Bridge(brick.device, asyncio.get_running_loop())
    monkeypatch.setattr(rfcomm, "open_rfcomm", bridge.open)
    robot = make_driver("nxt", "B1", {"backend": "bluetooth", "host": "00:16:53:0E:40:01", "name": "NXT-B1",
                                      "call_timeout_s": 0.5})
    await robot.connect()
    try:
        info = await robot.info()
        assert info["name"] == "NXT-B1" and info["firmware"] == "1.29"
        assert await robot.distance_cm() == 33.0  # the I2C exchanges, telegram by telegram
        assert bridge.hosts == ["00:16:53:0E:40:01"]
    finally:
        await robot.close()
        bridge.close()
        await brick.stop()


async def test_without_af_bluetooth_the_reason_is_one_line(monkeypatch) -> None:
    monkeypatch.delattr(socket, "AF_BLUETOOTH", raising=False)
    assert "no AF_BLUETOOTH sockets" in (rfcomm.unavailable() or "")
    robot = make_driver("nxt", "B1", {"backend": "bluetooth", "host": "00:16:53:0E:40:01", "call_timeout_s": 0.3})
    with pytest.raises(DriverError, match="robot B1: cannot connect: this Python has no AF_BLUETOOTH sockets"):
        await robot.connect()


def test_bluetooth_without_the_bricks_address_is_refused_at_load() -> None:
    field, reason = check_options("nxt", {"backend": "bluetooth", "name": "NXT-R1"}) or ("", "")
    assert field == "host" and "inquiry" in reason
