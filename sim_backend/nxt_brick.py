"""An emulated LEGO NXT brick speaking the Direct Command protocol on a pseudo-terminal.

Written from the LEGO firmware's source (v1.29, as imported in the ``dlech/nxt-firmware``
repository, tag ``lego-1.29``, ``AT91SAM7S256/Source``), not from what our driver sends.
Every behaviour below names the file and function it follows. What it models:

- the direct-command interpreter (``c_cmd.c`` ``cCmdHandleRemoteCommands``): its status
  codes (``c_cmd.iom``: 0xC0 for a bad port, 0xBE for an unknown opcode, 0xEC without a
  program), its reply lengths and zero padding on errors, no reply for a 0x80 telegram;
- the motors (``c_output.c`` ``cOutputCtrl``, ``d_output.c``): a tacho limit *adds* to the
  motor's target (``dOutputSetTachoLimit``), counted on a count only UPDATE_RESET_COUNT
  (0x21, ``dOutputResetTachoLimit``) resets, a limit of 0 runs forever; at the target the
  motor goes idle and coasts down 1 % a millisecond (``dOutputMotorIdleControl``);
- the sleep timer (``c_ui.c`` ``cUiCtrl``): reset by KEEP_ALIVE, a button press or a
  program start, nothing else; the brick switches itself off when it runs out;
- the inputs (``c_input.c`` ``cInputCtrl``): readings invalid after SETINPUTMODE, for 20 ms
  (400 ms for the colour sensor) when the type changed;
- the low-speed (I2C) ports (``c_cmd.c`` ``cCmdLSWrite``/``cCmdLSCheckStatus``,
  ``c_lowspeed.c`` ``cLowSpeedCtrl``): a write starts a transaction that is pending for
  the bus time; an address nobody answers ends in a bus error after the retries; the
  LEGO ultrasonic answers at its fixed address 0x02 only;
- the battery reading (``c_ui.c`` ``cUiUpdateStatus``): refreshed every 167 ms in steps of
  13.848 mV, and sagging under motor load (physics, not firmware: an assumed resistance).

Frames carry a 2-byte little-endian length, as over Bluetooth (nxt-python's ``devfile``
backend opens the pty as it would ``/dev/rfcomm0``); a reply comes one round trip
(``latency_ms`` plus a random ``jitter_ms``) after its request, in order. Its robot is a
:class:`~sim_backend.backing.Backing`: a body of the pymunk world, or wheels on the bench.

Run one for ``teop robot check`` (Ctrl-C stops it)::

    python -m sim_backend.nxt_brick --link /tmp/nxt0
    teop robot check --driver nxt --device /tmp/nxt0
"""

from __future__ import annotations

import argparse
import asyncio
import json
import random
import signal
import struct
import weakref
from collections import deque
from dataclasses import dataclass, field
from typing import Any, Callable

from drivers.base import Colour
from drivers.options import NxtOptions, parse

from .backing import Backing, BenchBacking, WorldBacking
from .layout import REFLECT
from .pty_link import PtyLink

# Telegram types (c_comm.c cCommInterprete) and status codes (c_cmd.iom).
DIRECT, SYSTEM, REPLY, NO_REPLY = 0x00, 0x01, 0x02, 0x80
OK, PENDING = 0x00, 0x20                       # NO_ERR, STAT_COMM_PENDING
NOT_READY, CHAN_INVALID, BUS_ERROR = 0xE0, 0xDF, 0xDD  # ERR_COMM_CHAN_NOT_READY, _INVALID, _BUS_ERR
INVALID_SIZE, NO_PROGRAM = 0xED, 0xEC          # ERR_INVALID_SIZE, ERR_NO_PROG
ILLEGAL_VAL, BAD_PACKET, UNKNOWN = 0xC0, 0xBF, 0xBE  # ERR_RC_ILLEGAL_VAL, _BAD_PACKET, _UNKNOWN_CMD
# Output modes and run states (c_output.iom).
MOTORON, BRAKE, REGULATED = 0x01, 0x02, 0x04
RUN_IDLE, RUN_RAMPUP, RUN_RUNNING, RUN_RAMPDOWN, RUN_HOLD = 0x00, 0x10, 0x20, 0x40, 0x60
REG_IDLE = 0x00
MAX_COUNT_TO_RUN = 10_000_000  # d_output.c
# Sensor types and modes (c_input.iom).
T_NONE, T_SWITCH, T_LIGHT_ACTIVE, T_LIGHT_INACTIVE = 0x00, 0x01, 0x05, 0x06
T_SOUND_DB, T_SOUND_DBA, T_LOW_SPEED, T_LOW_SPEED_9V = 0x07, 0x08, 0x0A, 0x0B
T_COLOR_FULL, T_COLOR_RED, T_COLOR_GREEN, T_COLOR_BLUE, T_COLOR_NONE = 0x0D, 0x0E, 0x0F, 0x10, 0x11
COLOR_TYPES = (T_COLOR_FULL, T_COLOR_RED, T_COLOR_GREEN, T_COLOR_BLUE, T_COLOR_NONE)
M_RAW, M_BOOL, M_PCT = 0x00, 0x20, 0x80
INVALID_RELOAD_NORMAL_MS, INVALID_RELOAD_SOUND_MS, INVALID_RELOAD_COLOR_MS = 20, 300, 400  # c_input.c
# Low-speed channel states (c_lowspeed.iom) and the bus (d_lowspeed.r: a 52 us timer, 2 per bit).
LS_IDLE, LS_BUSY, LS_ERROR = 0, 1, 4
SIZE_OF_LSBUF = 16
MAX_RETRY_TX_COUNT = 3
LS_BYTE_MS = 9 * 2 * 0.052
LS_SETUP_MS = 2.0  # LOWSPEED_INIT and LOWSPEED_LOAD_BUFFER: one 1 ms pass each
# c_cmd.iom: the direct-command opcodes; 0x21 since firmware 1.28 (the 1.05 import lacks it).
UPDATE_RESET_COUNT, FIRST_WITH_RESET_COUNT = 0x21, (1, 28)
BATTERY_COUNT_TO_MV, BATTERY_UPDATE_MS = 13.848, 167  # c_ui.h
SAG_MV_AT_FULL_POWER = 350.0
"""Assumed drop of the battery reading per motor at 100 % (6 AA cells' resistance x motor
current under a robot's load): not from the firmware, which only reports what it measures."""

COLOUR_CODE = {Colour.BLACK: 1, Colour.BLUE: 2, Colour.GREEN: 3, Colour.YELLOW: 4, Colour.RED: 5,
               Colour.WHITE: 6, Colour.NONE: 6}  # c_input.iom BLACKCOLOR .. WHITECOLOR
LIGHT_BLACK_PCT, LIGHT_WHITE_PCT = 20.0, 60.0
"""What the emulated light sensors read on 0 and 100 % reflect (the driver's defaults)."""
CLAW_DPS = 300.0
MAX_FRAME = 64  # the NXT's Bluetooth command buffer
US_ADDRESS = 0x02  # the LEGO ultrasonic's fixed I2C address


@dataclass
class Motor:
    """One output: its IOMap fields (``c_output.iom`` OUTPUT) and ``d_output.c`` MOTORDATA."""

    # IOMapOutput.Outputs[i]: what SET_OUT_STATE wrote (GET_OUT_STATE echoes it)
    speed: int = 0
    mode: int = 0
    reg_mode: int = 0
    turn: int = 0
    run_state_set: int = RUN_IDLE
    tacho_limit: int = 0
    # MotorData[i]
    set_speed: int = 0
    target_speed: int = 0
    actual_speed: float = 0.0
    run_state: int = RUN_IDLE
    regulation: int = REG_IDLE
    run_forever: bool = True
    count_to_run: int = 0
    tacho_count: float = 0.0      # CurrentCaptureCount
    block_count: float = 0.0      # MotorBlockTachoCount
    rotation_count: float = 0.0   # RotationCaptureCount
    last_pos: float = 0.0
    pos: float = 0.0  # the claw's own position; wheels take theirs from the backing


@dataclass
class InputPort:
    """One input: ``c_input.iom`` INPUTSTRUCT plus the low-speed channel of ``c_lowspeed.iom``."""

    type: int = T_NONE
    mode: int = M_RAW
    old_type: int = T_NONE
    invalid: bool = True
    invalid_timer_ms: float = INVALID_RELOAD_NORMAL_MS
    values: tuple[int, int, int] = (0, 0, 0)  # ADRaw, SensorRaw, SensorValue
    kind: str = ""  # what is plugged in: colour, light_left, light_right, touch, i2c
    i2c: dict[int, str] = field(default_factory=dict)  # address -> "front" | "left" | "right"
    ls_state: int = LS_IDLE
    ls_done_at: float = 0.0
    ls_reply: bytes | None = b""  # None: nobody acknowledged the address
    ls_in: deque[int] = field(default_factory=lambda: deque(maxlen=SIZE_OF_LSBUF))
    us_command: dict[int, int] = field(default_factory=dict)


class EmulatedNxtBrick:
    """One NXT brick built as ``build`` says (the driver's port map), on a pty."""

    def __init__(self, backing: Backing, *, build: NxtOptions | None = None, name: str = "NXT",
                 latency_ms: float = 30.0, jitter_ms: float = 0.0, sleep_after_s: float | None = 600.0,
                 link: str | None = None, firmware: tuple[int, int] = (1, 29), seed: int = 0) -> None:
        self.backing = backing
        self.build = build or NxtOptions(device="-")
        self.name = name
        self.latency_s = latency_ms / 1000.0
        self.jitter_s = jitter_ms / 1000.0
        self.rng = random.Random(seed)
        self.sleep_after_s = sleep_after_s or 0.0
        """The sleep setting (the firmware keeps whole minutes, ``c_ui.c`` PowerOffTimeSteps;
        any length here, so a test can run several sleep periods in seconds)."""
        self.firmware = firmware
        self.address = bytes((0x00, 0x16, 0x53, 0x0E, 0x40, 0x01))
        self._fw_clock = backing.clock
        self.clock: Any = backing.clock
        """The clock the brick's driver keeps time by (a world robot's: the host clock)."""
        self.pty = PtyLink(self._on_bytes, link=link)
        self.motors = [Motor() for _ in range(3)]
        self.inputs = [InputPort() for _ in range(4)]
        self._wheel = {"ABC".index(self.build.left_motor): 0, "ABC".index(self.build.right_motor): 1}
        self._claw = "ABC".index(self.build.claw_motor) if self.build.claw_motor else None
        self._plug_sensors()
        self._buf = bytearray()
        self._queue: deque[tuple[float, float, bytes]] = deque()
        self._wake: asyncio.Event | None = None
        self._server: asyncio.Task[None] | None = None
        self._last_due = self._last_reply = 0.0
        self._sleep_reset_at = 0.0
        self._battery_at = -1.0
        self._battery_mv = 0
        self._now = 0.0
        self.muted = False
        self.asleep = False
        self.boots = 0
        """Times the brick started again after its first start (woken from sleep, power-cycled)."""
        self.frames = self.garbage_bytes = 0
        self.opcodes: deque[int] = deque(maxlen=5000)
        self.claw_open = False
        backing.on_step(self._step)

    # -- set-up ----------------------------------------------------------------------------------
    def _plug_sensors(self) -> None:
        b = self.build
        for kind, port in (("colour", b.colour_port), ("light_left", b.light_left_port),
                           ("light_right", b.light_right_port), ("touch", b.touch_port)):
            if port is not None:
                self.inputs[port - 1].kind = kind
        if b.ultrasonic_port is not None:
            self.inputs[b.ultrasonic_port - 1].kind = "i2c"
            self.inputs[b.ultrasonic_port - 1].i2c[US_ADDRESS] = "front"
        if b.side_ultrasonic_port is not None:
            # A second LEGO ultrasonic sits on its own port at 0x02; a build that declares
            # another address has a range sensor that can be set to one (not a LEGO part).
            self.inputs[b.side_ultrasonic_port - 1].kind = "i2c"
            self.inputs[b.side_ultrasonic_port - 1].i2c[b.side_ultrasonic_address] = b.side

    @property
    def device(self) -> str:
        return self.pty.device

    async def start(self) -> str:
        """Open the pty and serve; returns the device path."""
        self._wake = asyncio.Event()
        self._now = self._fw_clock.now()
        self._sleep_reset_at = self._now
        self.pty.open()
        if self._server is None:
            self._server = asyncio.ensure_future(self._serve())
        return self.device

    async def stop(self) -> None:
        for robot, brick in list(BRICKS.items()):
            if brick is self:
                del BRICKS[robot]
        if self._server is not None:
            self._server.cancel()
            self._server = None
        self.pty.close()
        self.backing.close()

    def pull(self) -> None:
        """The link drops (out of range, device killed): the driver's reads fail."""
        self.pty.pull()
        self._buf.clear()
        self._queue.clear()

    def restore(self) -> str:
        """The brick is back in range at the same device path (or a person switched it on:
        one that slept was off, and boots)."""
        if self.asleep:
            self._boot()
        return self.pty.open()

    def power_cycle(self) -> str:
        """Somebody switches the brick off and on again (or swaps its batteries): the link drops
        and the brick boots, back at the same device path (an rfcomm binding keeps it)."""
        self.pull()
        self._boot()
        return self.pty.open()

    def _boot(self) -> None:
        """The brick starts: c_output.c cOutputInit (and dOutputInit) start every output from
        zero (Mode, Speed, TachoCnt, RunState, TachoLimit and the counts, as RAM is at power-up),
        c_input.c cInputInit every input as NO_SENSOR with InvalidData set; the sleep timer
        starts again. The tachos count on from where the wheels (and the claw) stand."""
        for port, old in enumerate(self.motors):
            self.motors[port] = Motor(pos=old.pos)
            self.motors[port].last_pos = self._pos(port)
        self.inputs = [InputPort(kind=inp.kind, i2c=inp.i2c) for inp in self.inputs]
        self.asleep = False
        self.boots += 1
        self.press_button()
        self._drive_wheels()

    def press_button(self) -> None:
        """A press of a brick button (c_ui.c cUiReadButtons: it resets the sleep timer)."""
        self._sleep_reset_at = self._fw_clock.now()

    # -- the wire ----------------------------------------------------------------------------------
    def _on_bytes(self, data: bytes) -> None:
        if self.muted or self.asleep:
            return
        self._buf += data
        trip = self._round_trip_s()  # telegrams that came in one burst travelled together
        while len(self._buf) >= 2:
            (n,) = struct.unpack_from("<H", self._buf)
            if not 2 <= n <= MAX_FRAME or self._buf[2:3] and self._buf[2] & 0x7F not in (DIRECT, SYSTEM):
                del self._buf[0]  # garbage: resynchronise on the next byte
                self.garbage_bytes += 1
                continue
            if len(self._buf) < 2 + n:
                return
            frame = bytes(self._buf[2:2 + n])
            del self._buf[:2 + n]
            self.backing.heard()
            self._queue.append((self._fw_clock.now(), trip, frame))
            assert self._wake is not None
            self._wake.set()

    def _round_trip_s(self) -> float:
        """One request's round trip: the link's latency plus a random share of jitter."""
        return self.latency_s + (self.rng.expovariate(1.0 / self.jitter_s) if self.jitter_s else 0.0)

    async def _serve(self) -> None:
        assert self._wake is not None
        while True:
            while not self._queue:
                self._wake.clear()
                await self._wake.wait()
            arrived, trip, frame = self._queue.popleft()
            # The link is a FIFO: a frame is handled half a trip after it left, never before
            # the one ahead of it; its reply arrives the other half later.
            handled = max(arrived + trip / 2, self._last_due)
            await self._fw_clock.sleep(handled - self._fw_clock.now())
            self._last_due = handled
            reply = self._handle(frame)
            if reply is not None:
                self._last_reply = max(handled + trip / 2, self._last_reply)
                asyncio.ensure_future(self._send_later(reply, self._last_reply))

    async def _send_later(self, reply: bytes, due: float) -> None:
        await self._fw_clock.sleep(due - self._fw_clock.now())
        if not self.muted and not self.asleep:
            self.pty.write(struct.pack("<H", len(reply)) + reply)
            self.backing.replied()

    # -- c_comm.c cCommInterprete: telegram type, reply bit, reply header --------------------------
    def _handle(self, frame: bytes) -> bytes | None:
        typ, op = frame[0], frame[1] if len(frame) > 1 else 0xFF
        body = frame[2:]
        self.frames += 1
        self.opcodes.append(op)
        self._now = self._fw_clock.now()
        self._catch_up()
        handlers = _SYSTEM if typ & 0x7F == SYSTEM else _DIRECT
        handler = handlers.get(op)
        if op == UPDATE_RESET_COUNT and self.firmware < FIRST_WITH_RESET_COUNT:
            handler = None  # an older firmware's interpreter has no such opcode
        try:
            status, payload = handler(self, body) if handler else (UNKNOWN, b"")
        except (struct.error, IndexError, ValueError):
            status, payload = BAD_PACKET, b""
        if typ & NO_REPLY:
            return None  # the handler ran with no output buffer: no reply
        return bytes((REPLY, op, status)) + payload

    def _catch_up(self) -> None:
        """Run the firmware's 1 ms modules up to now (the physics steps run them too)."""
        self._input_ctrl()
        self._lowspeed_ctrl()

    # -- the firmware's 1 ms loop, once per physics step -----------------------------------------
    def _step(self) -> None:
        self._now = self._fw_clock.now()
        ms = self.backing.dt * 1000.0
        self._output_ctrl(ms)
        self._catch_up()
        self._input_timers(ms)
        self._sleep_ctrl()

    def _pos(self, port: int) -> float:
        if port in self._wheel:
            return self.backing.wheel_tacho_deg()[self._wheel[port]]
        return self.motors[port].pos

    def _output_ctrl(self, ms: float) -> None:
        """d_output.c dOutputCtrl: count the tacho, run each motor's state, drive the motors."""
        dt = self.backing.dt
        for port, m in enumerate(self.motors):
            pos = self._pos(port)
            delta, m.last_pos = pos - m.last_pos, pos
            m.tacho_count += delta
            m.block_count += delta
            m.rotation_count += delta
            if m.run_state in (RUN_RAMPUP, RUN_RAMPDOWN):
                # dOutputRampUpFunction / dOutputRampDownFunction: the ramp profile is not
                # modelled; the motor runs at its set speed under the same tacho limit.
                m.run_state, m.target_speed = RUN_RUNNING, m.set_speed
            if m.run_state == RUN_RUNNING:
                self._tacho_limit_control(m)
            if m.run_state == RUN_IDLE:
                self._idle_control(m, ms)
            if m.run_state == RUN_HOLD:
                m.set_speed = m.target_speed = 0
                m.actual_speed = 0.0
                m.run_state = RUN_RUNNING
            if port == self._claw:
                m.pos = max(-float(self.build.claw_deg), min(0.0, m.pos + m.actual_speed / 100.0 * CLAW_DPS * dt))
                opened = m.pos <= -0.6 * self.build.claw_deg
                closed = m.pos >= -0.25 * self.build.claw_deg
                if opened and not self.claw_open or closed and self.claw_open:
                    self.claw_open = opened
                    self.backing.set_claw(opened)
        self._drive_wheels()

    def _drive_wheels(self) -> None:
        left = next((self.motors[p].actual_speed for p, w in self._wheel.items() if w == 0), 0.0)
        right = next((self.motors[p].actual_speed for p, w in self._wheel.items() if w == 1), 0.0)
        self.backing.set_wheels(left, right)

    @staticmethod
    def _tacho_limit_control(m: Motor) -> None:
        """d_output.c dOutputTachoLimitControl (without synchronised motors)."""
        if not m.run_forever:
            if m.set_speed > 0 and m.tacho_count >= m.count_to_run or \
                    m.set_speed < 0 and m.tacho_count <= m.count_to_run:
                m.run_state, m.regulation = RUN_IDLE, REG_IDLE
        else:
            if m.tacho_count > MAX_COUNT_TO_RUN:
                m.tacho_count = 0.0
            if m.target_speed != 0:
                m.count_to_run = round(m.tacho_count)
        if m.run_state == RUN_RUNNING:
            # With regulation the PID drives ActualSpeed to the target (its dynamics are not
            # modelled); unregulated, dOutputTachoLimitControl copies the target.
            m.actual_speed = float(m.target_speed)

    @staticmethod
    def _idle_control(m: Motor, ms: float) -> None:
        """d_output.c dOutputMotorIdleControl: coast, every speed 1 % nearer 0 each ms."""
        def toward_zero(v: float) -> float:
            return max(0.0, v - ms) if v > 0 else min(0.0, v + ms)

        m.actual_speed = toward_zero(m.actual_speed)
        m.target_speed = int(toward_zero(m.target_speed))
        m.set_speed = int(toward_zero(m.set_speed))

    def _set_speed(self, m: Motor, run_state: int, speed: int, turn: int) -> None:
        """d_output.c dOutputSetSpeed."""
        if m.set_speed == speed and m.run_state == run_state and run_state != RUN_IDLE and m.turn == turn:
            return
        if run_state == RUN_IDLE:
            m.regulation = REG_IDLE
        elif run_state in (RUN_RAMPUP, RUN_RAMPDOWN):
            m.set_speed, m.turn = speed, turn
        elif run_state == RUN_RUNNING:
            m.set_speed = m.target_speed = speed
            m.turn = turn
            if speed == 0:
                run_state = RUN_HOLD
        m.run_state = run_state

    @staticmethod
    def _set_tacho_limit(m: Motor, limit: int) -> None:
        """d_output.c dOutputSetTachoLimit: the limit is *added* to the motor's target."""
        if limit == 0:
            m.run_forever = True
            return
        m.run_forever = False
        sign = m.target_speed if m.set_speed == 0 else m.set_speed
        m.count_to_run += limit if sign > 0 else -limit

    @staticmethod
    def _reset_tacho_limit(m: Motor) -> None:
        """d_output.c dOutputResetTachoLimit: the count and the target back to 0 (a running
        motor stops at once: its target is reached)."""
        m.tacho_count = 0.0
        m.count_to_run = 0
        m.run_forever = False

    def _input_ctrl(self) -> None:
        """c_input.c cInputCtrl: a new sensor type makes the readings invalid a while."""
        for inp in self.inputs:
            if inp.type != inp.old_type:
                # cInputSetupType: the settle time per type
                inp.invalid_timer_ms = (INVALID_RELOAD_COLOR_MS if inp.type in COLOR_TYPES
                                        else INVALID_RELOAD_SOUND_MS if inp.type in (T_SOUND_DB, T_SOUND_DBA)
                                        else INVALID_RELOAD_NORMAL_MS)
                inp.invalid, inp.old_type = True, inp.type
                if inp.ls_state != LS_IDLE:
                    inp.ls_state = LS_ERROR
            elif inp.invalid and inp.invalid_timer_ms <= 0:
                inp.invalid = False  # set by SETINPUTMODE with the same type: valid on the next pass

    def _input_timers(self, ms: float) -> None:
        for inp in self.inputs:
            if inp.invalid_timer_ms > 0:
                inp.invalid_timer_ms -= ms
                if inp.invalid_timer_ms <= 0 and inp.type == inp.old_type:
                    inp.invalid = False

    def _lowspeed_ctrl(self) -> None:
        """c_lowspeed.c cLowSpeedCtrl: a transaction ends after its bus time."""
        for inp in self.inputs:
            if inp.ls_state == LS_BUSY and self._now >= inp.ls_done_at:
                if inp.type not in (T_LOW_SPEED, T_LOW_SPEED_9V):
                    inp.ls_state = LS_ERROR  # LOWSPEED_CH_NOT_READY
                elif inp.ls_reply is None:
                    inp.ls_state = LS_ERROR  # LOWSPEED_TX_ERROR
                else:
                    inp.ls_in.extend(inp.ls_reply)  # the circular InBuf of 16 bytes
                    inp.ls_state = LS_IDLE  # LOWSPEED_DONE, then IDLE on the next pass

    def _sleep_ctrl(self) -> None:
        """c_ui.c cUiCtrl: the brick switches itself off when the sleep timer runs out."""
        if self.sleep_after_s and not self.asleep and self._now - self._sleep_reset_at >= self.sleep_after_s:
            self.asleep = True
            for m in self.motors:  # powered off: the motors stop
                m.run_state, m.speed, m.set_speed, m.target_speed, m.actual_speed = RUN_IDLE, 0, 0, 0, 0.0
            self._drive_wheels()
            self.pull()

    # -- sensor values (c_input.c cInputCalcSensorValues) -----------------------------------------
    @staticmethod
    def _full_scale(raw: int, zero: int, pct_dyn: int, invert: bool) -> int:
        """c_input.c cInputCalcFullScale."""
        v = max(0, raw - zero) * 100 // pct_dyn
        v = min(1023, v)
        return 1023 - v if invert else v

    @staticmethod
    def _pct(norm: int, mode: int) -> int:
        return norm * 100 // 1023 if mode & 0xE0 == M_PCT else norm  # cInputCalcSensorValue, PCTFULLSCALEMODE

    def _sensor_values(self, inp: InputPort) -> tuple[int, int, int]:
        if inp.kind == "colour" and inp.type == T_COLOR_FULL:
            # The COLORFULL branch puts the colour number in SensorValue; ADRaw and SensorRaw
            # of the input stay as they were (the per-colour values live in Colors[]).
            raw, norm, _ = inp.values
            return raw, norm, COLOUR_CODE[self.backing.floor_colour()]
        if inp.kind == "colour" and inp.type in COLOR_TYPES:
            # One lamp colour: the reflected light, cInputCalcFullScale(COLORSENSORBGMIN = 71,
            # COLORSENSORBGPCTDYN = 93, not inverted).
            raw = round(71 + REFLECT[self.backing.floor_colour()] / 100 * 93 * 1023 / 100)
            norm = self._full_scale(raw, 71, 93, False)
            return raw, norm, self._pct(norm, inp.mode)
        if inp.kind in ("light_left", "light_right") and inp.type in (T_LIGHT_ACTIVE, T_LIGHT_INACTIVE):
            reflect = self.backing.reflect_pct()[0 if inp.kind == "light_left" else 1]
            if inp.type == T_LIGHT_INACTIVE:
                reflect /= 4  # ambient light only, no lamp
            pct = LIGHT_BLACK_PCT + (LIGHT_WHITE_PCT - LIGHT_BLACK_PCT) * reflect / 100.0
            # The AD value that reads as pct: NEWLIGHTSENSORMIN = 200, NEWLIGHTSENSORPCTDYN = 68, inverted.
            raw = round(200 + (1023 - pct * 1023 / 100) * 68 / 100)
            norm = self._full_scale(raw, 200, 68, True)
            return raw, norm, self._pct(norm, inp.mode)
        if inp.kind == "touch" and inp.type == T_SWITCH:
            pressed = self.backing.touching()
            raw = 183 if pressed else 1023
            return raw, raw, int(pressed)  # BOOLEANMODE (nxt-python's Touch sets it)
        return 1023, 1023, 0  # nothing (or nothing of this type) plugged in

    def _ultrasonic_registers(self, which: str) -> bytes:
        regs = bytearray(0x60)
        regs[0x00:0x08] = b"V1.0".ljust(8, b"\0")
        regs[0x08:0x10] = b"LEGO".ljust(8, b"\0")
        regs[0x10:0x18] = b"Sonar".ljust(8, b"\0")
        d = self.backing.distance_cm() if which == "front" else self.backing.side_distance_cm(which)
        regs[0x42] = max(0, min(255, round(d)))
        regs[0x43:0x4A] = bytes([255] * 7)
        return bytes(regs)

    def _battery(self) -> int:
        """c_ui.c cUiUpdateStatus: the reading, refreshed every 167 ms, in AD steps."""
        if self._battery_at < 0 or self._now - self._battery_at >= BATTERY_UPDATE_MS / 1000:
            load = sum(abs(m.actual_speed) for m in self.motors) / 100.0
            mv = self.backing.battery_mv() - SAG_MV_AT_FULL_POWER * load
            self._battery_mv = round(round(max(0.0, mv) / BATTERY_COUNT_TO_MV) * BATTERY_COUNT_TO_MV)
            self._battery_at = self._now
        return self._battery_mv

    # -- direct commands (c_cmd.c cCmdHandleRemoteCommands) ---------------------------------------
    def start_program(self, body: bytes) -> tuple[int, bytes]:
        return ILLEGAL_VAL, b""  # no program file on the emulated brick (FINDFIRST fails)

    def stop_program(self, body: bytes) -> tuple[int, bytes]:
        return NO_PROGRAM, b""

    def play_tone(self, body: bytes) -> tuple[int, bytes]:
        return OK, b""

    def set_output_state(self, body: bytes) -> tuple[int, bytes]:
        port, power, mode, reg, turn, run, limit = struct.unpack_from("<BbBBbBI", body)
        if port > 2 and port != 0xFF:
            return ILLEGAL_VAL, b""
        for p in range(3) if port == 0xFF else [port]:
            m = self.motors[p]
            m.speed, m.mode, m.reg_mode, m.turn, m.run_state_set, m.tacho_limit = power, mode, reg, turn, run, limit
            # c_output.c cOutputCtrl: UPDATE_SPEED, then UPDATE_TACHO_LIMIT, then UPDATE_MODE
            if mode & MOTORON:
                self._set_speed(m, run, power, turn)
            self._set_tacho_limit(m, limit)
            if mode & MOTORON:
                m.regulation = reg if mode & REGULATED else REG_IDLE
            else:
                self._set_speed(m, RUN_IDLE, 0, 0)
                m.regulation = REG_IDLE
        self._output_ctrl(0.0)
        return OK, b""

    def set_input_mode(self, body: bytes) -> tuple[int, bytes]:
        port, typ, mode = body[0], body[1], body[2]
        if port > 3:
            return ILLEGAL_VAL, b""
        inp = self.inputs[port]
        inp.type, inp.mode = typ, mode
        inp.invalid = True  # "Set InvalidData flag automatically since type may have changed"
        return OK, b""

    def get_output_state(self, body: bytes) -> tuple[int, bytes]:
        port = body[0]
        if port > 2:
            return ILLEGAL_VAL, bytes(22)
        m = self.motors[port]
        run_state = RUN_RUNNING if m.run_state == RUN_HOLD else m.run_state
        return OK, struct.pack("<BbBBbBIiii", port, m.speed, m.mode, m.reg_mode, m.turn, run_state,
                               m.tacho_limit, round(m.tacho_count), round(m.block_count),
                               round(m.rotation_count))

    def get_input_values(self, body: bytes) -> tuple[int, bytes]:
        port = body[0]
        if port > 3:
            return ILLEGAL_VAL, bytes(13)
        inp = self.inputs[port]
        if not inp.invalid:  # cInputCalcSensorValues runs every pass while the data are valid
            inp.values = self._sensor_values(inp)
        raw, norm, scaled = inp.values  # while invalid: what the last valid pass left
        return OK, struct.pack("<BBBBBHHhH", port, 0 if inp.invalid else 1, 0, inp.type, inp.mode,
                               raw, norm, scaled, norm)

    def reset_input_scaled_value(self, body: bytes) -> tuple[int, bytes]:
        if body[0] > 3:
            return ILLEGAL_VAL, b""
        inp = self.inputs[body[0]]
        inp.values = (inp.values[0], inp.values[1], 0)
        return OK, b""

    def reset_position(self, body: bytes) -> tuple[int, bytes]:
        port, relative = body[0], body[1]
        if port > 2:
            return ILLEGAL_VAL, b""
        m = self.motors[port]
        if relative:
            m.block_count = 0.0  # dOutputResetBlockTachoLimit
        else:
            m.rotation_count = 0.0  # dOutputResetRotationCaptureCount
        return OK, b""

    def get_battery_level(self, body: bytes) -> tuple[int, bytes]:
        return OK, struct.pack("<H", max(0, min(65535, self._battery())))

    def stop_sound(self, body: bytes) -> tuple[int, bytes]:
        return OK, b""

    def keep_alive(self, body: bytes) -> tuple[int, bytes]:
        self._sleep_reset_at = self._now  # UI_RESET_SLEEP_TIMER
        return OK, struct.pack("<I", round(self.sleep_after_s * 1000))

    def _ls_status(self, inp: InputPort) -> int:
        """c_cmd.c cCmdLSCheckStatus."""
        if inp.type not in (T_LOW_SPEED, T_LOW_SPEED_9V) or inp.invalid:
            return NOT_READY
        return {LS_IDLE: OK, LS_BUSY: PENDING, LS_ERROR: BUS_ERROR}[inp.ls_state]

    def ls_get_status(self, body: bytes) -> tuple[int, bytes]:
        port = body[0]
        if port > 3:
            return ILLEGAL_VAL, b""
        inp = self.inputs[port]
        return self._ls_status(inp), bytes((len(inp.ls_in),))

    def ls_write(self, body: bytes) -> tuple[int, bytes]:
        port, tx_len, rx_len = body[0], body[1], body[2]
        data = body[3:3 + tx_len]
        if port > 3:
            return ILLEGAL_VAL, b""
        if tx_len > SIZE_OF_LSBUF or rx_len > SIZE_OF_LSBUF:
            return INVALID_SIZE, b""
        inp = self.inputs[port]
        ready = inp.type in (T_LOW_SPEED, T_LOW_SPEED_9V) and not inp.invalid and inp.ls_state == LS_IDLE
        if not (ready or inp.ls_state == LS_ERROR):  # cCmdLSWrite's condition, its precedence as written
            return NOT_READY, b""
        if not data or data[0] not in inp.i2c:
            # No ACK for the address: c_lowspeed.c retries MAX_RETRY_TX_COUNT times, then LOWSPEED_ERROR.
            inp.ls_reply = None
            bus_ms = LS_SETUP_MS + (MAX_RETRY_TX_COUNT + 1) * (LS_SETUP_MS + LS_BYTE_MS)
        else:
            inp.ls_reply = self._i2c_device(inp, data, rx_len)
            bus_ms = LS_SETUP_MS + (tx_len + (1 + rx_len if rx_len else 0)) * LS_BYTE_MS
        inp.ls_state, inp.ls_done_at = LS_BUSY, self._now + bus_ms / 1000.0
        return OK, b""

    def _i2c_device(self, inp: InputPort, data: bytes, rx_len: int) -> bytes:
        """The LEGO ultrasonic: registers read one by one (0x14, the units, is no tail of 0x10)."""
        which, reg = inp.i2c[data[0]], data[1] if len(data) > 1 else 0
        if rx_len:
            regs = b"10E-2m\0".ljust(rx_len, b"\0") if reg == 0x14 else self._ultrasonic_registers(which)[reg:]
            return regs[:rx_len].ljust(rx_len, b"\0")
        if reg == 0x41 and len(data) > 2:
            inp.us_command[data[0]] = data[2]
        return b""

    def ls_read(self, body: bytes) -> tuple[int, bytes]:
        port = body[0]
        if port > 3:
            return ILLEGAL_VAL, b""
        inp = self.inputs[port]
        status, count = self._ls_status(inp), len(inp.ls_in)
        data = b""
        if status < 0x80 and count:  # IS_ERR: the negative codes
            data = bytes(inp.ls_in)
            inp.ls_in.clear()
        return status, bytes((count,)) + data.ljust(SIZE_OF_LSBUF, b"\0")

    def get_current_program(self, body: bytes) -> tuple[int, bytes]:
        return NO_PROGRAM, bytes(20)  # FILENAME_LENGTH + 1 zeros

    def set_property(self, body: bytes) -> tuple[int, bytes]:
        if body[0] == 2:  # RC_PROP_SLEEP_TIMEOUT: milliseconds, kept in whole minutes
            (value,) = struct.unpack_from("<I", body, 1)
            self.sleep_after_s = float(value // 60000 * 60)
            return OK, b""
        if body[0] in (0, 1):  # Bluetooth on/off, sound level
            return OK, b""
        return UNKNOWN, b""

    def get_property(self, body: bytes) -> tuple[int, bytes]:
        if body[0] == 0:
            return OK, b"\x01"
        if body[0] == 1:
            return OK, b"\x04"
        if body[0] == 2:
            return OK, struct.pack("<I", round(self.sleep_after_s * 1000))
        return UNKNOWN, b""

    def update_reset_count(self, body: bytes) -> tuple[int, bytes]:
        if body[0] > 2:
            return ILLEGAL_VAL, b""
        self._reset_tacho_limit(self.motors[body[0]])  # UPDATE_RESET_COUNT
        self._output_ctrl(0.0)
        return OK, b""

    # -- system commands (c_comm.c cCommInterpreteCmd) -------------------------------------------
    def versions(self, body: bytes) -> tuple[int, bytes]:
        return OK, bytes((124, 1, self.firmware[1], self.firmware[0]))  # PROTOCOLVERSION 1.124

    def set_brick_name(self, body: bytes) -> tuple[int, bytes]:
        # c_comm.c cCommInterprete SETBRICKNAME -> cCommInsertBtName: the bytes up to the first
        # NUL, at most SIZE_OF_BT_NAME - 1 = 15 of them; the reply (SUCCESS) goes before the
        # Bluetooth module is renamed.
        self.name = body.split(b"\0", 1)[0][:15].decode("ascii", "replace")
        return OK, b""

    def device_info(self, body: bytes) -> tuple[int, bytes]:
        name = self.name.encode()[:14].ljust(15, b"\0")
        return OK, name + self.address + b"\0" + bytes(4) + struct.pack("<I", 60000)


_DIRECT: dict[int, Callable[[EmulatedNxtBrick, bytes], tuple[int, bytes]]] = {
    0x00: EmulatedNxtBrick.start_program,
    0x01: EmulatedNxtBrick.stop_program,
    0x03: EmulatedNxtBrick.play_tone,
    0x04: EmulatedNxtBrick.set_output_state,
    0x05: EmulatedNxtBrick.set_input_mode,
    0x06: EmulatedNxtBrick.get_output_state,
    0x07: EmulatedNxtBrick.get_input_values,
    0x08: EmulatedNxtBrick.reset_input_scaled_value,
    0x0A: EmulatedNxtBrick.reset_position,
    0x0B: EmulatedNxtBrick.get_battery_level,
    0x0C: EmulatedNxtBrick.stop_sound,
    0x0D: EmulatedNxtBrick.keep_alive,
    0x0E: EmulatedNxtBrick.ls_get_status,
    0x0F: EmulatedNxtBrick.ls_write,
    0x10: EmulatedNxtBrick.ls_read,
    0x11: EmulatedNxtBrick.get_current_program,
    0x1F: EmulatedNxtBrick.set_property,
    0x20: EmulatedNxtBrick.get_property,
    0x21: EmulatedNxtBrick.update_reset_count,
}
"""The direct commands emulated; the others (sound files, mailboxes, datalog, Bluetooth
tables) answer ``unknown command``, where a real brick would serve them."""

_SYSTEM: dict[int, Callable[[EmulatedNxtBrick, bytes], tuple[int, bytes]]] = {
    0x88: EmulatedNxtBrick.versions,
    0x98: EmulatedNxtBrick.set_brick_name,
    0x9B: EmulatedNxtBrick.device_info,
}


BRICKS: "weakref.WeakValueDictionary[str, EmulatedNxtBrick]" = weakref.WeakValueDictionary()
"""The world-backed bricks of this process by robot id (for drills: pull one's link)."""


async def start_world_brick(world, robot_id: str, opts: NxtOptions) -> EmulatedNxtBrick:
    """An emulated brick driving ``robot_id`` of the pymunk ``world`` (placed in ``opts.slot``)."""
    backing = WorldBacking(world, robot_id, slot=int(opts.slot or 1), battery_mv=opts.battery_mv,
                           drain_mv_per_s=opts.drain_mv_per_s)
    brick = EmulatedNxtBrick(backing, build=opts, name=f"NXT-{robot_id}"[:15], latency_ms=opts.latency_ms,
                             jitter_ms=opts.jitter_ms, seed=int(opts.slot or 1))
    brick.clock = backing.host_clock  # what the driver keeps time by; the firmware keeps backing.clock
    await brick.start()
    BRICKS[robot_id] = brick
    return brick


async def _trace(brick: EmulatedNxtBrick, path: str, every_s: float = 0.02) -> None:
    """Write the motors' state as JSON lines (for tests that kill the host and watch the wheels)."""
    with open(path, "a", buffering=1) as out:
        while True:
            out.write(json.dumps({"t": brick._fw_clock.now(), "asleep": brick.asleep,
                                  "tacho": [round(m.rotation_count, 1) for m in brick.motors],
                                  "pct": [m.actual_speed for m in brick.motors],
                                  "run": [m.run_state for m in brick.motors]}) + "\n")
            await asyncio.sleep(every_s)


async def _main(args: argparse.Namespace) -> None:
    backing = BenchBacking(distance_cm=args.distance_cm)
    build = parse(NxtOptions, {"device": "-", **json.loads(args.build)}) if args.build else None
    brick = EmulatedNxtBrick(backing, build=build, name=args.name, latency_ms=args.latency_ms,
                             jitter_ms=args.jitter_ms, link=args.link, sleep_after_s=args.sleep_after_s or None,
                             firmware=tuple(int(x) for x in args.firmware.split(".")))  # type: ignore[arg-type]
    print(await brick.start(), flush=True)
    tracer = asyncio.ensure_future(_trace(brick, args.trace)) if args.trace else None
    stop = asyncio.Event()
    loop = asyncio.get_running_loop()
    for sig in (signal.SIGINT, signal.SIGTERM):
        loop.add_signal_handler(sig, stop.set)
    await stop.wait()
    if tracer is not None:
        tracer.cancel()
    await brick.stop()


def main() -> None:
    p = argparse.ArgumentParser(prog="python -m sim_backend.nxt_brick",
                                description="an emulated NXT brick on a pseudo-terminal (prints its device path)")
    p.add_argument("--link", help="a stable path to symlink to the pty (like /dev/rfcomm0)")
    p.add_argument("--name", default="NXT", help="the brick's name")
    p.add_argument("--latency-ms", type=float, default=30.0, help="reply round trip (30: like Bluetooth)")
    p.add_argument("--jitter-ms", type=float, default=0.0, help="mean random extra on each round trip")
    p.add_argument("--sleep-after-s", type=float, default=600.0, help="switch off after this idle time (0: never)")
    p.add_argument("--distance-cm", type=float, default=42.0, help="what the ultrasonic sees")
    p.add_argument("--firmware", default="1.29", help="the firmware version it reports (1.29)")
    p.add_argument("--build", help="the port map as JSON NXT options, e.g. '{\"side_ultrasonic_port\": 2}'")
    p.add_argument("--trace", help="append the motors' state to this file as JSON lines, 50 a second")
    asyncio.run(_main(p.parse_args()))


if __name__ == "__main__":
    main()
