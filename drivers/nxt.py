"""The LEGO NXT driver (nxt-python): a brick over USB, Bluetooth or its serial device file.

Options (typed in :class:`drivers.options.NxtOptions`): ``backend`` = devfile (``device =
"/dev/rfcomm0"``, the Bluetooth serial port bound with ``rfcomm``), usb or bluetooth;
``name`` / ``host`` pick one brick. The default port map is what one LEGO NXT 2.0 retail
set (8547) builds (docs/nxt-build.md): wheel motors B and C, the claw on A; the colour
sensor on port 3 for the line's edge and the floor markers; the ultrasonic (I2C address
0x02) on port 4 ahead; a touch sensor on port 1. A second ultrasonic for the side, or two
light sensors for the line, are options on ports of their own; ``None`` leaves a
capability out.

Every call runs on the robot's own worker thread with a timeout. Motor commands go
without a reply request (a fire-and-forget telegram: no round trip). The self-stop: each
wheel command first resets the motor's tacho count and target (UPDATE_RESET_COUNT, 0x21,
firmware 1.28+), then sets its power with a tacho limit worth ``deadman_s`` of travel;
the firmware *adds* a limit to the motor's target (``d_output.c`` dOutputSetTachoLimit),
so without the reset the targets of a long drive pile up and a lost link drives on for
minutes. A firmware without 0x21 is refused at connect. The brick switches itself off
after its sleep setting unless it hears KEEP_ALIVE (``c_ui.c``): the keep-alive loop sends
it at a quarter of that setting. The battery is read at most every ``BATTERY_POLL_S``,
with the wheels idle where possible, and reported as the median of the last readings.
A reply costs one Bluetooth round trip (tens of ms); ``teop robot check`` measures the
control loops' rates on the link.
"""

from __future__ import annotations

import asyncio
import os
import statistics
import struct
import termios
import tty
from collections import deque
from typing import Any, Mapping

import nxt.backend.devfile
import nxt.brick
import nxt.error
import nxt.locator
import nxt.motor
import nxt.sensor
import nxt.sensor.analog
import nxt.sensor.generic
import nxt.telegram
from nxt.motor import Mode, RegulationMode, RunState
from nxt.sensor import Type
from nxt.telegram import Opcode

from teop_hw.errors import DriverError

from . import nxt_rfcomm
from .base import Colour, LinkState
from .link import Emulator, LinkedDriver
from .options import NxtOptions

BATTERY_POLL_S = 3.0
"""Shortest time between two battery readings (clock seconds)."""
BATTERY_MAX_AGE_S = 10.0
"""A reading older than this is taken even with the wheels turning (under load it reads low)."""
BATTERY_WINDOW = 5
"""The median of this many readings is what :meth:`NxtRobot.battery_mv` reports."""
KEEP_ALIVE_MAX_S = 60.0
FIRST_FIRMWARE = (1, 28)
"""UPDATE_RESET_COUNT (0x21), which the self-stop needs, came with firmware 1.28."""
COLOURS = {1: Colour.BLACK, 2: Colour.BLUE, 3: Colour.GREEN, 4: Colour.YELLOW, 5: Colour.RED,
           6: Colour.WHITE}
_MOTOR = {"A": nxt.motor.Port.A, "B": nxt.motor.Port.B, "C": nxt.motor.Port.C}
_INPUT = {1: nxt.sensor.Port.S1, 2: nxt.sensor.Port.S2, 3: nxt.sensor.Port.S3, 4: nxt.sensor.Port.S4}


# -- the no-reply telegrams of the wheel commands (the self-stop's wire format) ---------------------
def set_output_telegram(port: nxt.motor.Port, power: int, mode: Mode, regulation: RegulationMode, limit: int) -> bytes:
    """SET_OUTPUT_STATE without a reply, as nxt-python's Brick.set_output_state builds it."""
    tgram = nxt.telegram.Telegram(Opcode.DIRECT_SET_OUT_STATE, reply_req=False)
    for add, value in ((tgram.add_u8, port.value), (tgram.add_s8, power), (tgram.add_u8, mode.value),
                       (tgram.add_u8, regulation.value), (tgram.add_s8, 0), (tgram.add_u8, RunState.RUNNING.value)):
        add(value)
    tgram.add_u32(limit)
    return tgram.to_bytes()


def reset_count_telegram(port: nxt.motor.Port) -> bytes:
    """UPDATE_RESET_COUNT without a reply (nxt-python has the opcode, not the call)."""
    tgram = nxt.telegram.Telegram(Opcode.DIRECT_UPDATE_RESET_COUNT, reply_req=False)
    tgram.add_u8(port.value)
    return tgram.to_bytes()


def send_no_reply(brick: nxt.brick.Brick, telegrams: list[bytes]) -> None:
    """No-reply telegrams in one write where the link allows (the brick gets them together:
    a wheel is never left between its reset and its new command)."""
    sock = brick._sock
    if isinstance(sock, nxt.backend.devfile.DevFileSock) and sock._device is not None:
        with brick._lock:
            sock._device.write(b"".join(struct.pack("<H", len(t)) + t for t in telegrams))
        return
    for t in telegrams:
        with brick._lock:
            sock.send(t)


class _SideUltrasonic(nxt.sensor.generic.Ultrasonic):
    """An ultrasonic answering at another I2C address (chained on a shared port)."""


class _DevFileSock(nxt.backend.devfile.DevFileSock):
    """nxt-python's device-file socket (``DevFileSock.connect``), opened with ``O_NOCTTY``: a
    host with no controlling terminal (a service, ``setsid``) would otherwise take the rfcomm
    tty as its own and be killed by SIGHUP when the Bluetooth link drops."""

    def connect(self) -> nxt.brick.Brick:
        fd = os.open(self._filename, os.O_RDWR | os.O_NOCTTY)
        self._device = os.fdopen(fd, "r+b", buffering=0)
        tty.setraw(fd)
        return nxt.brick.Brick(self)


class NxtRobot(LinkedDriver):
    opts: NxtOptions

    def __init__(self, robot_id: str, opts: NxtOptions, *, world: Any = None,
                 emulator: Emulator | None = None) -> None:
        super().__init__(robot_id, opts, world=world, emulator=emulator)
        self._brick: nxt.brick.Brick | None = None
        self._sensors: dict[str, Any] = {}
        self._motors: dict[str, nxt.motor.Motor] = {}
        self._info: dict[str, Any] = {}
        self.sleep_timeout_s = 0.0
        self._zeroed = False
        self._rotation_last: dict[str, int] = {}
        self._rotation_offset: dict[str, int] = {}  # counts a brick had before it last booted
        self.brick_restarts = 0
        """Reconnects that found the brick booted since (its counts from 0; odometry kept)."""
        self._keepalive: Any = None
        self._battery_readings: deque[float] = deque(maxlen=BATTERY_WINDOW)
        self._battery_at: float | None = None
        self._wheels_idle = True
        self.keep_alives = 0

    # -- link ------------------------------------------------------------------------------------
    def _is_link_error(self, exc: BaseException) -> bool:
        if isinstance(exc, (nxt.error.DirectProtocolError, nxt.error.SystemProtocolError)):
            return False  # the brick answered: it refused a command
        return isinstance(exc, (OSError, EOFError, TimeoutError, ValueError, nxt.error.ProtocolError,
                                nxt.locator.BrickNotFoundError))

    def _device(self) -> str:
        if self.emulation is not None:
            return self.emulation.device
        return self.opts.device or ""

    def _open_blocking(self) -> None:
        o = self.opts
        if o.backend == "devfile" or self.emulation is not None:
            sock = _DevFileSock(self._device())
            try:
                brick = sock.connect()
            except termios.error as exc:  # nxt-python's tty.setraw on something that is no tty
                sock.close()
                raise OSError(f"{self._device()} is not a serial device ({exc.args[-1]})") from exc
            # Bound every read by the device itself, so a silent brick cannot hang the thread.
            try:
                fd = sock._device.fileno()
                attrs = termios.tcgetattr(fd)
                attrs[6][termios.VMIN] = 0
                attrs[6][termios.VTIME] = max(1, min(255, round(o.call_timeout_s * 10)))
                termios.tcsetattr(fd, termios.TCSANOW, attrs)
                termios.tcflush(fd, termios.TCIOFLUSH)  # stale bytes from before a reconnect
            except termios.error as exc:
                sock.close()
                raise OSError(f"{self._device()} is not a serial device ({exc.args[-1]})") from exc
        elif o.backend == "bluetooth":  # the stdlib's RFCOMM socket: nxt-python's own needs PyBluez
            brick = nxt_rfcomm.RfcommSock(o.host or "", o.call_timeout_s).connect()
        else:
            brick = nxt.locator.find(backends=[o.backend], name=o.name, host=o.host, config=None)
        self._brick = brick
        try:
            self._setup(brick)
        except BaseException:
            self._close_blocking()
            raise

    def _setup(self, brick: nxt.brick.Brick) -> None:
        o = self.opts
        name, address, _, flash = brick.get_device_info()
        if o.name and name != o.name:
            raise DriverError(self.robot_id, f"the brick at {self._device()} is {name!r}, not {o.name!r}")
        if o.host and address.upper() != o.host.upper():
            raise DriverError(self.robot_id, f"the brick at {self._device()} is {address}, not {o.host}")
        (pmaj, pmin), (fmaj, fmin) = brick.get_firmware_version()
        if (fmaj, fmin) < FIRST_FIRMWARE:
            raise DriverError(self.robot_id, f"the brick at {self._device()} runs firmware {fmaj}.{fmin:02d}, "
                                             f"which cannot reset a motor's tacho target (UPDATE_RESET_COUNT): "
                                             f"install LEGO firmware 1.28 or later (1.29 is the last)")
        self.sleep_timeout_s = brick.keep_alive() / 1000.0
        self._battery_reading(float(brick.get_battery_level()))
        self._info = {"driver": "nxt", "name": name, "address": address, "firmware": f"{fmaj}.{fmin:02d}",
                      "protocol": f"{pmaj}.{pmin}", "free_flash_bytes": flash,
                      "link": f"{o.backend} {self._device()}".strip(),
                      "sleep_timeout_s": self.sleep_timeout_s}
        booted = self._zeroed and self._booted_since(brick)
        if booted:  # it counts from 0 again: what it had counted goes into the offset
            self.brick_restarts += 1
            for role, last in self._rotation_last.items():
                self._rotation_offset[role] = self._rotation_offset.get(role, 0) + last
            self._rotation_last = {}
        self._info["brick_restarts"] = self.brick_restarts
        self._motors = {}
        for role, port in (("left", o.left_motor), ("right", o.right_motor), ("claw", o.claw_motor)):
            if port is not None:
                self._motors[role] = brick.get_motor(_MOTOR[port])
                if not self._zeroed:  # odometry from zero per session; a reconnect keeps counting
                    brick.reset_motor_position(_MOTOR[port], False)
        if not self._zeroed:
            self._rotation_last, self._rotation_offset = {}, {}
        self._zeroed = True
        self._sensors = {}
        if o.colour_port is not None:
            self._sensors["colour"] = nxt.sensor.generic.Color(brick, _INPUT[o.colour_port])
        for role, inport in (("light_left", o.light_left_port), ("light_right", o.light_right_port)):
            if inport is not None:
                light = nxt.sensor.generic.Light(brick, _INPUT[inport])
                light.set_input_mode(Type.LIGHT_ACTIVE, nxt.sensor.Mode.PERCENT)
                self._sensors[role] = light
        if o.touch_port is not None:
            self._sensors["touch"] = nxt.sensor.generic.Touch(brick, _INPUT[o.touch_port])
        scale = self.clock.real_per_clock_s
        if o.ultrasonic_port is not None:
            self._sensors["front"] = self._ultrasonic(brick, o.ultrasonic_port, 0x02, scale)
        if o.side_ultrasonic_port is not None:
            self._sensors["side"] = self._ultrasonic(brick, o.side_ultrasonic_port,
                                                     o.side_ultrasonic_address, scale)

    def _ultrasonic(self, brick: nxt.brick.Brick, port: int, address: int, scale: float) -> Any:
        cls = nxt.sensor.generic.Ultrasonic if address == 0x02 else \
            type(f"Ultrasonic{address:02X}", (_SideUltrasonic,), {"I2C_DEV": address})
        us = cls(brick, _INPUT[port], check_compatible=False)
        us.poll_delay *= scale  # nxt-python's pause between I2C polls, on this robot's clock
        kind = us.read_value("sensor_type")[0].split(b"\0")[0]
        if kind != b"Sonar":
            raise DriverError(self.robot_id, f"port {port} address {address:#04x}: expected an "
                                             f"ultrasonic sensor, found {kind!r}")
        return us

    def _close_blocking(self) -> None:
        brick, self._brick = self._brick, None
        if brick is not None:
            try:
                brick.close()
            except Exception:  # already gone
                pass

    def _stop_blocking(self) -> None:
        brick = self._need()
        self._wheels_idle = True
        send_no_reply(brick, [t for role in self._motors for t in self._out_telegrams(role, 0, 0, True)])

    def _need(self) -> nxt.brick.Brick:
        if self._brick is None:
            raise OSError("no brick connected")
        return self._brick

    def _has(self, role: str) -> bool:
        o = self.opts
        port = {"left": o.left_motor, "right": o.right_motor, "claw": o.claw_motor,
                "front": o.ultrasonic_port, "side": o.side_ultrasonic_port, "colour": o.colour_port,
                "light_left": o.light_left_port, "light_right": o.light_right_port,
                "touch": o.touch_port}[role]
        return port is not None

    def _port(self, role: str) -> nxt.motor.Port:
        return _MOTOR[{"left": self.opts.left_motor, "right": self.opts.right_motor,
                       "claw": self.opts.claw_motor}[role] or "A"]

    # Blocking helpers: each looks its brick and sensor up on the worker thread, so a call
    # queued before a reconnect uses the new connection.
    def _out(self, role: str, power: int, limit: int, brake_hold: bool = False) -> None:
        send_no_reply(self._need(), self._out_telegrams(role, power, limit, brake_hold))

    def _out_telegrams(self, role: str, power: int, limit: int, brake_hold: bool = False) -> list[bytes]:
        port = self._port(role)
        if brake_hold:
            return [set_output_telegram(port, 0, Mode.ON | Mode.BRAKE | Mode.REGULATED, RegulationMode.SPEED, 0)]
        # The target counts from here: the firmware adds the new limit to what is left.
        if self.opts.regulation == "speed" and role != "claw":  # the firmware holds the wheel's speed
            return [reset_count_telegram(port), set_output_telegram(port, power, Mode.ON | Mode.BRAKE | Mode.REGULATED,
                                                              RegulationMode.SPEED, limit)]
        return [reset_count_telegram(port), set_output_telegram(port, power, Mode.ON | Mode.BRAKE, RegulationMode.IDLE, limit)]

    def _booted_since(self, brick: nxt.brick.Brick) -> bool:
        """Whether the brick started again since this driver set it up: its input types are in
        RAM (c_input.c cInputInit sets every one to NO_SENSOR at boot), so a port this driver
        gave a type that reads NO_SENSOR again means a boot. A build with no sensor falls back
        on the counts: every wheel's back at exactly 0 although it had turned."""
        o = self.opts
        ports = [p for p in (o.colour_port, o.light_left_port, o.light_right_port, o.touch_port,
                             o.ultrasonic_port, o.side_ultrasonic_port) if p is not None]
        if ports:
            return brick.get_input_values(_INPUT[ports[0]])[3] == Type.NO_SENSOR
        counts = {role: int(brick.get_output_state(_MOTOR[port])[9]) for role, port in
                  (("left", o.left_motor), ("right", o.right_motor)) if port is not None}
        return any(self._rotation_last.get(r, 0) for r in counts) and not any(counts.values())

    def _out_state(self, role: str) -> tuple[Any, ...]:
        return self._need().get_output_state(self._port(role))

    def _rotation(self, role: str) -> int:
        raw = int(self._out_state(role)[9])  # RotationCount, since this session zeroed it or the brick booted
        self._rotation_last[role] = raw
        return raw + self._rotation_offset.get(role, 0)

    def _scaled(self, role: str) -> int:
        self._need()
        return int(self._sensors[role].get_valid_input_values().scaled_value)

    def _distance(self, role: str) -> int:
        self._need()
        return int(self._sensors[role].get_distance())

    def _pressed(self) -> bool:
        self._need()
        return bool(self._sensors["touch"].is_pressed())

    def _battery(self) -> int:
        return int(self._need().get_battery_level())

    def _keep_alive_blocking(self) -> int:
        return int(self._need().keep_alive())

    def _require(self, role: str, what: str) -> None:
        if not self._has(role):
            raise self._unsupported(what)

    # -- the interface ---------------------------------------------------------------------------
    async def connect(self) -> None:
        await super().connect()
        if self._keepalive is None:
            self._keepalive = asyncio.ensure_future(self._keep_alive())

    async def close(self) -> None:
        if self._keepalive is not None:
            self._keepalive.cancel()
            self._keepalive = None
        await super().close()
        self._zeroed = False

    def _keep_alive_every_s(self) -> float:
        """A quarter of the brick's sleep setting (at most a minute), on this robot's clock."""
        clock_s = min(KEEP_ALIVE_MAX_S, self.sleep_timeout_s / 4) if self.sleep_timeout_s > 0 else KEEP_ALIVE_MAX_S
        return max(0.05, clock_s * self.clock.real_per_clock_s)

    async def _keep_alive(self) -> None:
        """Send KEEP_ALIVE, the one command that resets the brick's sleep timer (``c_cmd.c``
        RC_KEEP_ALIVE; ``c_ui.c`` cUiCtrl switches the brick off when it runs out)."""
        while True:
            await asyncio.sleep(self._keep_alive_every_s())
            if self.link_state() not in (LinkState.OK, LinkState.DEGRADED):
                continue
            try:
                ms = await self._io("keep alive", self._keep_alive_blocking)
            except DriverError:  # the reconnect loop deals with the link
                continue
            self.keep_alives += 1
            self.sleep_timeout_s = ms / 1000.0  # the setting may have been changed on the brick

    async def _io(self, what: str, fn: Any, *args: Any) -> Any:
        return await self._call(what, fn, *args)

    async def info(self) -> Mapping[str, Any]:
        await self._io("device info", self._need)
        return dict(self._info)

    async def battery_mv(self) -> int:
        """The median of the last readings; a new one at most every ``BATTERY_POLL_S``,
        deferred while the wheels turn (a motor's current pulls the reading down) unless
        the last is older than ``BATTERY_MAX_AGE_S``."""
        age = None if self._battery_at is None else self.clock.now() - self._battery_at
        if age is None or age >= BATTERY_MAX_AGE_S or age >= BATTERY_POLL_S and self._wheels_idle:
            self._battery_reading(float(await self._io("battery", self._battery)))
        assert self.last_battery_mv is not None
        return round(self.last_battery_mv)

    def _battery_reading(self, mv: float) -> None:
        self._battery_readings.append(mv)
        self._battery_at = self.clock.now()
        self.last_battery_mv = float(statistics.median(self._battery_readings))

    async def set_wheel_speeds(self, left_pct: float, right_pct: float) -> None:
        self._require("left", "drive its wheels")
        self._require("right", "drive its wheels")
        k = self.speed_factor()
        left, right = (max(-100.0, min(100.0, pct)) * k for pct in (left_pct, right_pct))
        await self._io("set wheel speeds", self._wheels_blocking, left, right)

    def _wheels_blocking(self, left_pct: float, right_pct: float) -> None:
        """Both wheels at these powers (already scaled by :meth:`speed_factor`)."""
        signs = dict(zip(("left", "right"), self.opts.wheel_signs()))
        self._wheels_idle = left_pct == 0 and right_pct == 0
        telegrams: list[bytes] = []
        for role, pct in (("left", left_pct), ("right", right_pct)):
            power = int(round(pct)) * signs[role]
            if power == 0:
                telegrams += self._out_telegrams(role, 0, 0, brake_hold=True)
                continue
            # The self-stop: the brick halts the wheel after deadman_s of travel without a new command.
            limit = max(10, round(abs(power) / 100.0 * self.opts.max_wheel_dps * self.opts.deadman_s))
            telegrams += self._out_telegrams(role, power, limit)
        send_no_reply(self._need(), telegrams)  # both wheels at once

    async def stop(self) -> None:
        if self.link_state() is LinkState.LOST:
            return  # the brick's tacho limit stops the wheels; the reconnect stops them again first
        await self._io("stop", self._stop_blocking)

    async def set_claw(self, *, open_claw: bool) -> None:
        self._require("claw", "move a claw")
        power = int(round(self.opts.claw_power)) * (-1 if open_claw else 1)
        await self._io("claw", self._out, "claw", power, self.opts.claw_deg)
        start = self.clock.now()
        last = None
        while self.clock.now() - start < 1.5:  # a claw at its mechanical stop stalls short of the limit
            await self.clock.sleep(0.05)
            state = await self._io("claw", self._out_state, "claw")
            if state[5] == RunState.IDLE or state[9] == last:
                break
            last = state[9]
        await self._io("claw", self._out, "claw", 0, 0, True)

    async def distance_cm(self) -> float:
        self._require("front", "measure distance")
        return float(await self._io("ultrasonic", self._distance, "front"))

    async def side_distance_cm(self, side: str) -> float:
        if side != self.opts.side or not self._has("side"):
            raise self._unsupported(f"measure distance to the {side}")
        return float(await self._io("side ultrasonic", self._distance, "side"))

    async def floor_colour(self) -> Colour:
        self._require("colour", "see colours")
        # One round trip: the mode was set once at connect (Color.get_color would set it again).
        code = await self._io("colour sensor", self._scaled, "colour")
        return COLOURS.get(code, Colour.NONE)

    async def line_reflect_pct(self) -> tuple[float, float]:
        self._require("light_left", "see lines")
        self._require("light_right", "see lines")
        a = await self._io("line sensor", self._scaled, "light_left")
        b = await self._io("line sensor", self._scaled, "light_right")
        return self._calibrated(a), self._calibrated(b)

    def _calibrated(self, pct: float) -> float:
        lo, hi = self.opts.light_black_pct, self.opts.light_white_pct
        return max(0.0, min(100.0, (pct - lo) / (hi - lo) * 100.0))

    async def touch_pressed(self) -> bool:
        self._require("touch", "feel touch")
        return bool(await self._io("touch sensor", self._pressed))

    async def wheel_odometry_deg(self) -> tuple[float, float]:
        self._require("left", "count wheel rotations")
        self._require("right", "count wheel rotations")
        sl, sr = self.opts.wheel_signs()
        left = await self._io("tacho", self._rotation, "left")
        right = await self._io("tacho", self._rotation, "right")
        return sl * left, sr * right

    async def light_readings(self) -> dict[str, tuple[int, int, int]]:
        """(raw, normalized, scaled) of each light sensor as the brick reports them, without
        this driver's calibration (for ``teop robot calibrate``)."""
        self._require("light_left", "see lines")
        out = {}
        for role in ("light_left", "light_right"):
            if self._has(role):
                out[role.removeprefix("light_")] = await self._io("line sensor", self._reading, role)
        return out

    def _reading(self, role: str) -> tuple[int, int, int]:
        self._need()
        v = self._sensors[role].get_valid_input_values()
        return int(v.raw_value), int(v.normalized_value), int(v.scaled_value)

    async def rename(self, name: str) -> str:
        """Set the brick's name (SET_BRICK_NAME); returns the name it reports afterwards."""
        await self._io("rename", lambda: self._need().set_brick_name(name))
        # The brick answers before it renames its Bluetooth module (c_comm.c SETBRICKNAME),
        # which pauses a Bluetooth stream for a moment: ask again until it says the new name.
        got = ""
        for _ in range(10):
            await self.clock.sleep(0.2)
            try:
                got = await self._io("device info", lambda: self._need().get_device_info()[0])
            except DriverError:
                continue
            if got == name:
                break
        self._info["name"] = got
        return str(got)

    def motor_roles(self) -> list[str]:
        """The motors this robot has (``left``, ``right``, ``claw``)."""
        return [r for r in ("left", "right", "claw") if self._has(r)]

    async def motor_tacho_deg(self, role: str) -> float:
        """Rotation count of one motor (for ``teop robot check``)."""
        self._require(role, f"read the {role} motor")
        return float(await self._io("tacho", self._rotation, role))

    async def pulse_motor(self, role: str, power_pct: float, seconds: float) -> None:
        """Run one motor for ``seconds``, then brake it (for ``teop robot check``)."""
        self._require(role, f"run the {role} motor")
        limit = max(10, round(abs(power_pct) / 100 * self.opts.max_wheel_dps * (seconds + 0.2)))
        await self._io("pulse", self._out, role, int(power_pct), limit)
        await self.clock.sleep(seconds)
        await self._io("pulse", self._out, role, 0, 0, True)
