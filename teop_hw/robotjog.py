"""``teop robot jog``: drive one robot by hand with the arrow keys, to test it on the floor.

Up and down drive, left and right turn on the spot, space stops, + and - change the speed,
q quits (w/a/s/d work too). A key drives for as long as it is held: the terminal repeats a
held key (after a delay of 250-500 ms), and the robot stops ``HOLD_S`` after the last one.
Every wheel command is the driver's own, so it carries the robot's self-stop: if this
program, the PC or the link dies, the robot stops within ``deadman_s`` on its own.

The status line shows the speed, both wheel tachos, the range ahead, the battery and the link.
"""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import os
import sys
import termios
import time
import tty
from typing import Any, TextIO

from .errors import ConfigError, DriverError, UnsupportedError
from .robotcheck import connected, target

HOLD_S = 0.6
"""How long a key keeps driving: longer than a terminal's key-repeat delay."""
TURN_SHARE = 0.6
KEYS = {b"\x1b[A": "up", b"\x1bOA": "up", b"w": "up", b"\x1b[B": "down", b"\x1bOB": "down", b"s": "down",
        b"\x1b[D": "left", b"\x1bOD": "left", b"a": "left", b"\x1b[C": "right", b"\x1bOC": "right",
        b"d": "right", b" ": "stop", b"+": "faster", b"=": "faster", b"-": "slower", b"q": "quit",
        b"\x03": "quit"}
MOVES = {"up": (1.0, 1.0), "down": (-1.0, -1.0), "left": (-TURN_SHARE, TURN_SHARE), "right": (TURN_SHARE, -TURN_SHARE)}
ARROWS = {"up": "↑ forward", "down": "↓ back", "left": "← left", "right": "→ right"}


def parse_keys(data: bytes) -> list[str]:
    """Key names in ``data`` (escape sequences of arrow keys included); unknown bytes dropped."""
    out = []
    i = 0
    while i < len(data):
        for seq, name in KEYS.items():
            if data.startswith(seq, i):
                out.append(name)
                i += len(seq)
                break
        else:
            i += 3 if data[i:i + 1] == b"\x1b" and len(data) - i >= 3 else 1
    return out


class Jog:
    def __init__(self, driver: Any, out: TextIO, *, speed: float, period_s: float) -> None:
        self.driver, self.out = driver, out
        self.speed = speed
        self.period_s = period_s
        self.move: str | None = None
        self.last_key = -1e9
        self.moving = False
        self.quit = asyncio.Event()
        self.start_tacho: tuple[float, float] | None = None
        self.status: dict[str, str] = {}

    def key(self, name: str) -> None:
        if name == "quit":
            self.quit.set()
        elif name == "stop":
            self.move = None
        elif name == "faster":
            self.speed = min(100.0, self.speed + 10)
        elif name == "slower":
            self.speed = max(10.0, self.speed - 10)
        else:
            self.move = name
            self.last_key = time.monotonic()

    async def _sense(self, what: str, fn: Any, fmt: str) -> None:
        try:
            value = await fn()
        except UnsupportedError:
            return
        except DriverError as exc:
            self.status[what] = f"{what} ? ({exc.reason[:40]})"
            return
        self.status[what] = fmt.format(value)

    async def tick(self, n: int) -> None:
        if self.move is not None and time.monotonic() - self.last_key > HOLD_S:
            self.move = None  # the key was let go
        if self.move is not None:
            left, right = MOVES[self.move]
            await self.driver.set_wheel_speeds(left * self.speed, right * self.speed)
            self.moving = True
        elif self.moving:
            await self.driver.stop()
            self.moving = False
        try:
            tacho = await self.driver.wheel_odometry_deg()
        except UnsupportedError:
            tacho = None
        if tacho is not None:
            self.start_tacho = self.start_tacho or tacho
            self.status["tacho"] = f"tacho L {tacho[0] - self.start_tacho[0]:+.0f} R {tacho[1] - self.start_tacho[1]:+.0f} deg"
        if n % 5 == 0:
            await self._sense("ahead", self.driver.distance_cm, "ahead {:.0f} cm")
        if n % 20 == 0:
            await self._sense("battery", self.driver.battery_mv, "battery {} mV")
        self.show()

    def show(self) -> None:
        what = ARROWS.get(self.move or "", "stopped")
        parts = [f"{what} at {self.speed:.0f} %", *self.status.values(), f"link {self.driver.link_state()}"]
        self.out.write("\r\x1b[K" + "  ".join(parts))
        self.out.flush()

    async def run(self) -> None:
        n = 0
        while not self.quit.is_set():
            t0 = time.monotonic()
            await self.tick(n)
            n += 1
            with contextlib.suppress(asyncio.TimeoutError):
                await asyncio.wait_for(self.quit.wait(), max(0.0, self.period_s - (time.monotonic() - t0)))


async def robot_jog(args: argparse.Namespace, out: TextIO = sys.stdout) -> int:
    """``teop robot jog``: 0 after q, 1 if the robot cannot be reached."""
    if not 10 <= args.speed <= 100:
        raise ConfigError("<command line>", "--speed", f"{args.speed:g}: 10 to 100 %")
    if not os.isatty(sys.stdin.fileno()):
        raise ConfigError("<command line>", "jog", "needs a terminal (it reads the arrow keys)")
    t = target(args)
    print(f"connecting ({t.label}) ...", file=out, flush=True)
    fd = sys.stdin.fileno()
    saved = termios.tcgetattr(fd)
    loop = asyncio.get_running_loop()
    try:
        async with connected(t, "jog", time_scale=1.0) as driver:  # a simulated robot in real time
            deadman = float(getattr(getattr(driver, "opts", None), "deadman_s", 0.5))
            # Each command renews the robot's self-stop: send them faster than it runs out.
            jog = Jog(driver, out, speed=args.speed, period_s=min(0.2, deadman / 2))
            print("arrows (or w a s d): drive while held, space: stop, + / -: speed, q: quit", file=out, flush=True)
            def on_keys() -> None:
                for k in parse_keys(os.read(fd, 64)):
                    jog.key(k)

            tty.setcbreak(fd)
            loop.add_reader(fd, on_keys)
            try:
                await jog.run()
            finally:
                loop.remove_reader(fd)
                termios.tcsetattr(fd, termios.TCSADRAIN, saved)
                await driver.stop()
                print(f"\nstopped. {jog.status.get('tacho', '')}".rstrip(), file=out, flush=True)
    except DriverError as exc:
        termios.tcsetattr(fd, termios.TCSADRAIN, saved)
        print(f"\nFAILED: {exc.reason}", file=out)
        return 1
    return 0
