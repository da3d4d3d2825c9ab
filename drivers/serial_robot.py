"""The serial driver (pyserial): an Arduino on USB, or any robot behind an HC-05 module.

Speaks the teop line protocol (firmware/PROTOCOL.md; the reference sketch is
firmware/teop_robot/teop_robot.ino). Opening the port resets an Arduino (DTR): the driver
waits ``reset_wait_s`` for its HELLO, then handshakes the protocol version with ``V``.
Partial lines are assembled across reads, garbage and stale replies are dropped, a
HELLO mid-session (a board reset) or an I/O error (the cable pulled) marks the link lost
and the reconnect loop takes over.
"""

from __future__ import annotations

import time
from typing import Any

import serial

from .lineproto import LineAssembler, frame, parse
from .linerobot import BoardReset, LineRobot, Refused
from .link import Emulator
from .options import SerialOptions


class SerialRobot(LineRobot):
    driver_name = "serial"
    opts: SerialOptions

    def __init__(self, robot_id: str, opts: SerialOptions, *, world: Any = None,
                 emulator: Emulator | None = None) -> None:
        super().__init__(robot_id, opts, world=world, emulator=emulator)
        self._port: serial.Serial | None = None
        self._lines = LineAssembler()

    def _device(self) -> str:
        return self.emulation.device if self.emulation is not None else (self.opts.device or "")

    def _open_timeout(self) -> float:
        return self.opts.reset_wait_s + self.opts.call_timeout_s * 4

    def _open_blocking(self) -> None:
        # exclusive: a second opener (a probe, another host) is refused instead of stealing bytes.
        port = serial.Serial(self._device(), self.opts.baud, timeout=0.05, write_timeout=self.opts.call_timeout_s,
                             exclusive=True)
        self._port = port
        self._lines = LineAssembler()
        # An Arduino reboots when the port opens: its HELLO says it is up (an HC-05 sends none).
        deadline = time.monotonic() + self.opts.reset_wait_s
        while time.monotonic() < deadline:
            msg = next((m for m in map(parse, self._lines.feed(port.read(256))) if m and m.kind == "!"), None)
            if msg is not None and msg.words[0] == "HELLO":
                self._heard_hello()
                break
        port.reset_input_buffer()
        for attempt in range(3):
            try:
                self._hello(self._xact("V", (), True))
                return
            except (TimeoutError, BoardReset):
                if attempt == 2:
                    raise

    def _close_blocking(self) -> None:
        port, self._port = self._port, None
        if port is not None:
            try:
                port.close()
            except Exception:  # already gone with the cable
                pass

    def _stop_blocking(self) -> None:
        self._xact("X", (), True)

    def _xact(self, cmd: str, args: tuple[str, ...], want_reply: bool) -> tuple[str, ...]:
        """Send one request; return the words after OK (blocking, on the worker thread)."""
        port = self._port
        if port is None:
            raise OSError("port closed")
        seq = self._next_seq() if want_reply else 0
        port.write(frame("@", seq, [cmd, *args]))
        if not want_reply:
            return ()
        deadline = time.monotonic() + self.opts.call_timeout_s
        while True:
            left = deadline - time.monotonic()
            if left <= 0:
                raise TimeoutError(f"no reply to {cmd} within {self.opts.call_timeout_s:g} s")
            port.timeout = min(left, 0.2)
            data = port.read(max(1, port.in_waiting))
            for line in self._lines.feed(data):
                msg = parse(line)
                if msg is None:
                    self.garbage_lines += 1
                elif msg.kind == "!" and msg.words[0] == "HELLO":
                    self.resets += 1
                    self._heard_hello()
                    raise BoardReset("the robot reset (HELLO mid-session)")
                elif msg.kind == "=" and msg.seq == seq:
                    if msg.words[:1] == ("OK",):
                        return msg.words[1:]
                    raise Refused(" ".join(msg.words[1:]) or "refused")
                elif msg.kind == "=":
                    self.stale_replies += 1

    @property
    def garbage(self) -> int:
        """Lines dropped as garbage (bad CRC, not ASCII, too long) so far."""
        return self.garbage_lines + self._lines.garbage

    async def _request(self, what: str, cmd: str, *args: str, reply: bool = True) -> tuple[str, ...]:
        return await self._call(what, self._xact, cmd, args, reply)
