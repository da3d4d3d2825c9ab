"""The robot side of the teop line protocol, shared by the serial and BLE drivers.

One ``S`` request returns every sensor at once, so a control period costs one round
trip: the snapshot is reused for half a control period. Motor commands go with sequence
number 0 (no reply) and carry the deadman time: the firmware stops the wheels when no
command came for that long. A ``!HELLO`` in the middle of a session is a board reset: the
link counts as lost, and the reconnect handshakes again and stops the motors.

The board counts its wheels from zero at boot (an Arduino also reboots when its USB port is
reopened), so the host keeps the odometry: when the handshake says the board restarted (its
uptime went back, or a HELLO came), the last counts seen are added to an offset and the
robot's odometry carries on where it was, not from 0 in the middle of a task.
"""

from __future__ import annotations

import itertools
from typing import Any, Mapping

from teop_hw.errors import DriverError

from .base import Colour, LinkState
from .lineproto import PROTOCOL_MAJOR, Snapshot
from .link import Emulator, LinkedDriver
from .options import LineOptions


class BoardReset(ConnectionError):
    """The robot sent HELLO mid-session: it rebooted (an Arduino resets on a brown-out)."""


class Refused(Exception):
    """The robot answered ER: it understood the request and refused it."""


CAPABILITIES = {"W": "drive its wheels", "C": "move a claw", "D": "measure distance",
                "L": "measure distance to the left", "R": "measure distance to the right",
                "F": "see colours", "I": "see lines", "T": "feel touch", "O": "count wheel rotations"}


class LineRobot(LinkedDriver):
    opts: LineOptions
    driver_name = "line"

    def __init__(self, robot_id: str, opts: LineOptions, *, world: Any = None,
                 emulator: Emulator | None = None) -> None:
        super().__init__(robot_id, opts, world=world, emulator=emulator)
        self._seq = itertools.cycle(range(1, 256))
        self._snap: Snapshot | None = None
        self._snap_at = -1e9
        self._caps = ""
        self._info: dict[str, Any] = {}
        self.garbage_lines = self.stale_replies = self.resets = 0
        self.board_restarts = 0
        """Handshakes that found the board rebooted since the one before (odometry kept)."""
        self._odo_offset = (0.0, 0.0)
        self._odo_last = (0.0, 0.0)
        self._uptime_ref: tuple[float, float] | None = None  # (board uptime s, our clock) at a handshake
        self._hello_heard = False
        self._handshaken = False

    def _heard_hello(self) -> None:
        """A HELLO came: the board booted (at an open, or a reset mid-session)."""
        self._hello_heard = True

    def _next_seq(self) -> int:
        return next(self._seq)

    def _hello(self, words: tuple[str, ...]) -> None:
        """Check a V reply / HELLO: ``teop <major> <firmware> <name> <capabilities>``."""
        if len(words) < 5 or words[0] != "teop":
            raise ConnectionError(f"not a teop robot: {' '.join(words)!r}")
        if not words[1].isdigit() or int(words[1]) != PROTOCOL_MAJOR:
            raise DriverError(self.robot_id, f"robot speaks protocol {words[1]}, this host {PROTOCOL_MAJOR}")
        self._caps = words[4]
        uptime_s = int(words[5]) / 1000.0 if len(words) > 5 and words[5].isdigit() else None
        if self._handshaken and self._restarted(uptime_s):
            # The board counts from 0 again: what it had counted so far goes into the offset.
            self._odo_offset = (self._odo_offset[0] + self._odo_last[0], self._odo_offset[1] + self._odo_last[1])
            self._odo_last = (0.0, 0.0)
            self._snap = None
            self.board_restarts += 1
        self._hello_heard = False
        self._handshaken = True
        self._uptime_ref = (uptime_s, self.clock.now()) if uptime_s is not None else None
        self._info = {"driver": self.driver_name, "protocol": words[1], "firmware": words[2],
                      "name": words[3], "capabilities": words[4],
                      **({"uptime_s": round(uptime_s, 1)} if uptime_s is not None else {}),
                      "board_restarts": self.board_restarts}

    def _restarted(self, uptime_s: float | None) -> bool:
        """Whether the board rebooted since the last handshake: a HELLO came, or its uptime is
        less than the last one plus the time since (2 % and 1 s of slack for its clock)."""
        if self._hello_heard:
            return True
        if uptime_s is None or self._uptime_ref is None:
            return False
        then, at = self._uptime_ref
        elapsed = max(0.0, self.clock.now() - at)
        return uptime_s + 1.0 + 0.02 * elapsed < then + elapsed

    async def _request(self, what: str, cmd: str, *args: str, reply: bool = True) -> tuple[str, ...]:
        raise NotImplementedError

    def _need(self, cap: str) -> None:
        if self._caps and cap not in self._caps:
            raise self._unsupported(CAPABILITIES[cap])

    async def _snapshot(self) -> Snapshot:
        now = self.clock.now()
        if self._snap is not None and now - self._snap_at < self.opts.control_period_s / 2:
            return self._snap
        words = await self._request("sensors", "S")
        try:
            self._snap = Snapshot.from_words(words)
        except ValueError as exc:
            raise DriverError(self.robot_id, str(exc)) from None
        self._snap_at = now
        self._odo_last = (self._snap.tacho_left, self._snap.tacho_right)
        self.last_battery_mv = float(self._snap.battery_mv)
        return self._snap

    # -- the interface ---------------------------------------------------------------------------
    async def info(self) -> Mapping[str, Any]:
        words = await self._request("version", "V")
        self._hello(words)
        return dict(self._info)

    async def battery_mv(self) -> int:
        words = await self._request("battery", "B")
        self.last_battery_mv = float(words[0])
        return int(words[0])

    async def set_wheel_speeds(self, left_pct: float, right_pct: float) -> None:
        self._need("W")
        sl, sr = self.opts.wheel_signs()
        k = self.speed_factor()
        left = round(max(-100.0, min(100.0, left_pct)) * k) * sl
        right = round(max(-100.0, min(100.0, right_pct)) * k) * sr
        deadman_ms = round(self.opts.deadman_s * 1000)  # on the robot's own clock
        await self._request("set wheel speeds", "M", str(left), str(right), str(deadman_ms), reply=False)
        self._snap = None

    async def stop(self) -> None:
        if self.link_state() is LinkState.LOST:
            return  # the robot's deadman stops the wheels; the reconnect stops them again first
        await self._request("stop", "X")
        self._snap = None

    async def set_claw(self, *, open_claw: bool) -> None:
        self._need("C")
        await self._request("claw", "C", "1" if open_claw else "0")

    async def distance_cm(self) -> float:
        self._need("D")
        return (await self._snapshot()).distance_cm

    async def side_distance_cm(self, side: str) -> float:
        self._need("L" if side == "left" else "R")
        snap = await self._snapshot()
        return snap.left_cm if side == "left" else snap.right_cm

    async def floor_colour(self) -> Colour:
        self._need("F")
        return (await self._snapshot()).colour

    async def line_reflect_pct(self) -> tuple[float, float]:
        self._need("I")
        snap = await self._snapshot()
        return snap.reflect_left, snap.reflect_right

    async def touch_pressed(self) -> bool:
        self._need("T")
        return (await self._snapshot()).touch

    async def wheel_odometry_deg(self) -> tuple[float, float]:
        self._need("O")
        snap = await self._snapshot()
        sl, sr = self.opts.wheel_signs()
        return sl * (snap.tacho_left + self._odo_offset[0]), sr * (snap.tacho_right + self._odo_offset[1])

    def motor_roles(self) -> list[str]:
        return ["left", "right"] if "W" in self._caps else []

    async def motor_tacho_deg(self, role: str) -> float:
        self._snap = None
        left, right = await self.wheel_odometry_deg()
        return left if role == "left" else right

    async def pulse_motor(self, role: str, power_pct: float, seconds: float) -> None:
        p = str(round(power_pct))
        await self._request("pulse", "M", p if role == "left" else "0", p if role == "right" else "0",
                            str(round(seconds * 1000)), reply=False)
        await self.clock.sleep(seconds + 0.05)
        await self.stop()
