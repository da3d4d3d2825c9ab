"""The firmware of an emulated line-protocol robot (what firmware/teop_robot.ino does).

Shared by the emulated serial robot (a pty) and the emulated BLE robot (bleak's backend
seam): it parses request lines, answers after a reply latency on its robot's clock, stops
the wheels when the deadman time passes without a motor command, and sends ``!HELLO`` when
it boots (a reset).
"""

from __future__ import annotations

import asyncio
from typing import Callable

from drivers.lineproto import LineAssembler, Message, Snapshot, frame, parse

from .backing import Backing

FIRMWARE = "0.4"
CAPABILITIES = "WCDLFIO"  # wheels, claw, distance, left range, floor colour, IR pair, odometry


class LineFirmware:
    def __init__(self, backing: Backing, send: Callable[[bytes], None], *, name: str = "teop-robot",
                 latency_ms: float = 10.0, capabilities: str = CAPABILITIES) -> None:
        self.backing, self.send, self.name = backing, send, name
        self.latency_s = latency_ms / 1000.0
        self.capabilities = capabilities
        self.clock = backing.clock
        self.lines = LineAssembler()
        self.garbage = self.requests = self.deadman_stops = 0
        self._deadman_at: float | None = None
        self._zero = (0.0, 0.0)
        self._boot = self.clock.now()
        self.muted = False
        self._tasks: set[asyncio.Task[None]] = set()
        backing.on_step(self._step)

    def hello(self) -> None:
        """Boot (the sketch's setup()): wheels stopped, odometry and millis() from zero, HELLO."""
        self.backing.set_wheels(0.0, 0.0)
        self._deadman_at = None
        self._zero = self.backing.wheel_tacho_deg()
        self._boot = self.clock.now()
        self.send(frame("!", None, ["HELLO", *self._version()]))

    def _version(self) -> list[str]:
        # teop_robot.ino versionWords(): the last word is millis() since boot.
        uptime_ms = max(0, int((self.clock.now() - self._boot) * 1000))
        return ["teop", "1", FIRMWARE, self.name, self.capabilities, str(uptime_ms)]

    def feed(self, data: bytes) -> None:
        arrived = self.clock.now()
        self.backing.heard()  # the host's request: the world need not wait for it any longer
        for line in self.lines.feed(data):
            msg = parse(line)
            if msg is None or msg.kind != "@":
                self.garbage += 1
                continue
            if self.muted:
                continue
            task = asyncio.ensure_future(self._serve(msg, arrived))
            self._tasks.add(task)
            task.add_done_callback(self._tasks.discard)

    async def _serve(self, msg: Message, arrived: float) -> None:
        await self.clock.sleep(arrived + self.latency_s / 2 - self.clock.now())
        words = self.handle(msg.words)
        if msg.seq:
            await self.clock.sleep(arrived + self.latency_s - self.clock.now())
            if not self.muted:
                self.send(frame("=", msg.seq, words))
                self.backing.replied()  # the host's turn: the world waits a moment for its next request

    def handle(self, words: tuple[str, ...]) -> list[str]:
        self.requests += 1
        cmd, args = (words[0], words[1:]) if words else ("", ())
        try:
            if cmd == "V":
                return ["OK", *self._version()]
            if cmd == "M" and len(args) == 3:
                left, right, ms = (int(a) for a in args)
                if not (-100 <= left <= 100 and -100 <= right <= 100 and 0 < ms <= 10000):
                    return ["ER", "range"]
                self.backing.set_wheels(float(left), float(right))
                self._deadman_at = self.clock.now() + ms / 1000.0 if left or right else None
                return ["OK"]
            if cmd == "X":
                self.backing.set_wheels(0.0, 0.0)
                self._deadman_at = None
                return ["OK"]
            if cmd == "C" and args in (("0",), ("1",)):
                self.backing.set_claw(args[0] == "1")
                return ["OK"]
            if cmd == "B":
                return ["OK", str(round(self.backing.battery_mv()))]
            if cmd == "S":
                return ["OK", *self.snapshot().to_words()]
        except ValueError:
            return ["ER", "args"]
        return ["ER", "unknown"]

    def snapshot(self) -> Snapshot:
        b = self.backing
        left, right = b.reflect_pct()
        tl, tr = b.wheel_tacho_deg()
        return Snapshot(b.distance_cm(), b.side_distance_cm("left"), b.side_distance_cm("right"),
                        b.floor_colour(), left, right, b.touching(), tl - self._zero[0], tr - self._zero[1],
                        round(b.battery_mv()))

    def _step(self) -> None:
        if self._deadman_at is not None and self.clock.now() >= self._deadman_at:
            self.backing.set_wheels(0.0, 0.0)  # no command for the deadman time: stop on our own
            self._deadman_at = None
            self.deadman_stops += 1

    def cancel(self) -> None:
        for task in list(self._tasks):
            task.cancel()
