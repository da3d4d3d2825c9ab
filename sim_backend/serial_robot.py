"""An emulated Arduino robot speaking the teop line protocol on a pseudo-terminal.

pyserial opens the pty's slave side exactly as it would ``/dev/ttyACM0``. For the tests
and drills: :meth:`EmulatedSerialRobot.inject` puts garbage on the wire,
:meth:`EmulatedSerialRobot.reset` reboots the board (HELLO, wheels stopped), and
:meth:`EmulatedSerialRobot.pull` / :meth:`EmulatedSerialRobot.restore` pull and replug
the cable::

    python -m sim_backend.serial_robot --link /tmp/ardu0
    teop robot check --driver serial --device /tmp/ardu0
"""

from __future__ import annotations

import argparse
import asyncio
import signal

from drivers.options import SerialOptions

from .backing import Backing, BenchBacking, WorldBacking
from .line_firmware import LineFirmware
from .pty_link import PtyLink


class EmulatedSerialRobot:
    def __init__(self, backing: Backing, *, name: str = "ardu", latency_ms: float = 10.0,
                 link: str | None = None) -> None:
        self.backing = backing
        # what the driver keeps time by (the world's, which waits for a host's turn); the firmware keeps backing.clock
        self.clock = getattr(backing, "host_clock", backing.clock)
        self.pty = PtyLink(self._on_bytes, link=link)
        self.firmware = LineFirmware(backing, self.pty.write, name=name, latency_ms=latency_ms)

    @property
    def device(self) -> str:
        return self.pty.device

    def _on_bytes(self, data: bytes) -> None:
        self.firmware.feed(data)

    async def start(self) -> str:
        self.pty.open()
        self.firmware.hello()
        return self.device

    async def stop(self) -> None:
        self.firmware.cancel()
        self.pty.close()
        self.backing.close()

    def inject(self, data: bytes) -> None:
        """Garbage from the robot's side of the wire (noise, a half-sent line)."""
        self.pty.write(data)

    def reset(self) -> None:
        """The board reboots: wheels stop, odometry restarts, HELLO."""
        self.firmware.cancel()
        self.firmware.hello()

    def pull(self) -> None:
        self.firmware.backing.set_wheels(0.0, 0.0)  # power gone with the USB cable
        self.pty.pull()

    def restore(self) -> str:
        self.pty.open()
        self.firmware.hello()
        return self.device


async def start_world_serial_robot(world, robot_id: str, opts: SerialOptions) -> EmulatedSerialRobot:
    """An emulated serial robot driving ``robot_id`` of the pymunk ``world``."""
    backing = WorldBacking(world, robot_id, slot=int(opts.slot or 1), battery_mv=opts.battery_mv,
                           drain_mv_per_s=opts.drain_mv_per_s)
    robot = EmulatedSerialRobot(backing, name=f"ardu-{robot_id}", latency_ms=opts.latency_ms)
    await robot.start()
    return robot


async def _main(args: argparse.Namespace) -> None:
    robot = EmulatedSerialRobot(BenchBacking(), name=args.name, latency_ms=args.latency_ms, link=args.link)
    print(await robot.start(), flush=True)
    stop = asyncio.Event()
    loop = asyncio.get_running_loop()
    for sig in (signal.SIGINT, signal.SIGTERM):
        loop.add_signal_handler(sig, stop.set)
    await stop.wait()
    await robot.stop()


def main() -> None:
    p = argparse.ArgumentParser(prog="python -m sim_backend.serial_robot",
                                description="an emulated line-protocol robot on a pseudo-terminal")
    p.add_argument("--link", help="a stable path to symlink to the pty (like /dev/ttyACM0)")
    p.add_argument("--name", default="ardu")
    p.add_argument("--latency-ms", type=float, default=10.0)
    asyncio.run(_main(p.parse_args()))


if __name__ == "__main__":
    main()
