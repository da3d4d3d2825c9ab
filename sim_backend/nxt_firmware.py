"""The NXT firmware's output and input modules, as the emulated brick runs them.

Written from the LEGO firmware's source (v1.29, ``dlech/nxt-firmware`` tag ``lego-1.29``,
``AT91SAM7S256/Source``), each behaviour naming the file and function it follows: the
output module (``c_output.c``, ``d_output.c``: motors, tachos, run states) and the input
module (``c_input.c``: sensor types, modes and values; ``c_lowspeed.c`` and ``c_cmd.c``'s
low-speed commands: the I2C ports and the LEGO ultrasonic). The brick
(:mod:`sim_backend.nxt_brick`) is the command interpreter (``c_cmd.c``, ``c_comm.c``) and
the UI module (``c_ui.c``: sleep timer, battery) around them, as the firmware's modules
share their IOMaps.
"""

from __future__ import annotations

import struct
from collections import deque
from dataclasses import dataclass, field

from drivers.base import Colour
from drivers.options import NxtOptions

from .backing import Backing
from .layout import REFLECT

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

COLOUR_CODE = {Colour.BLACK: 1, Colour.BLUE: 2, Colour.GREEN: 3, Colour.YELLOW: 4, Colour.RED: 5,
               Colour.WHITE: 6, Colour.NONE: 6}  # c_input.iom BLACKCOLOR .. WHITECOLOR
LIGHT_BLACK_PCT, LIGHT_WHITE_PCT = 20.0, 60.0
"""What the emulated light sensors read on 0 and 100 % reflect (the driver's defaults)."""
CLAW_DPS = 300.0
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


class OutputModule:
    """``c_output.c`` / ``d_output.c``: the three outputs (A, B, C), the wheels and the claw."""

    def __init__(self, backing: Backing, build: NxtOptions) -> None:
        self.backing, self.build = backing, build
        self.motors = [Motor() for _ in range(3)]
        self._wheel = {"ABC".index(build.left_motor): 0, "ABC".index(build.right_motor): 1}
        self._claw = "ABC".index(build.claw_motor) if build.claw_motor else None
        self.claw_open = False

    def boot(self) -> None:
        """c_output.c cOutputInit (and dOutputInit): every output from zero (Mode, Speed,
        TachoCnt, RunState, TachoLimit and the counts, as RAM is at power-up); the tachos count
        on from where the wheels (and the claw) stand."""
        for port, old in enumerate(self.motors):
            self.motors[port] = Motor(pos=old.pos)
            self.motors[port].last_pos = self.pos(port)

    def power_off(self) -> None:
        """The brick switched itself off: the motors stop."""
        for m in self.motors:
            m.run_state, m.speed, m.set_speed, m.target_speed, m.actual_speed = RUN_IDLE, 0, 0, 0, 0.0
        self.drive_wheels()

    def pos(self, port: int) -> float:
        if port in self._wheel:
            return self.backing.wheel_tacho_deg()[self._wheel[port]]
        return self.motors[port].pos

    def ctrl(self, ms: float) -> None:
        """d_output.c dOutputCtrl: count the tacho, run each motor's state, drive the motors."""
        dt = self.backing.dt
        for port, m in enumerate(self.motors):
            pos = self.pos(port)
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
        self.drive_wheels()

    def drive_wheels(self) -> None:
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
        self.ctrl(0.0)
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

    def update_reset_count(self, body: bytes) -> tuple[int, bytes]:
        if body[0] > 2:
            return ILLEGAL_VAL, b""
        self._reset_tacho_limit(self.motors[body[0]])  # UPDATE_RESET_COUNT
        self.ctrl(0.0)
        return OK, b""


class InputModule:
    """``c_input.c`` and ``c_lowspeed.c``: the four inputs, as ``build`` plugs its sensors in."""

    def __init__(self, backing: Backing, build: NxtOptions) -> None:
        self.backing, self.build = backing, build
        self.inputs = [InputPort() for _ in range(4)]
        self._plug_sensors()

    def boot(self) -> None:
        """c_input.c cInputInit: every input as NO_SENSOR with InvalidData set (the sensors stay plugged in)."""
        self.inputs = [InputPort(kind=inp.kind, i2c=inp.i2c) for inp in self.inputs]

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

    def ctrl(self) -> None:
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

    def timers(self, ms: float) -> None:
        for inp in self.inputs:
            if inp.invalid_timer_ms > 0:
                inp.invalid_timer_ms -= ms
                if inp.invalid_timer_ms <= 0 and inp.type == inp.old_type:
                    inp.invalid = False

    def lowspeed_ctrl(self, now: float) -> None:
        """c_lowspeed.c cLowSpeedCtrl: a transaction ends after its bus time."""
        for inp in self.inputs:
            if inp.ls_state == LS_BUSY and now >= inp.ls_done_at:
                if inp.type not in (T_LOW_SPEED, T_LOW_SPEED_9V):
                    inp.ls_state = LS_ERROR  # LOWSPEED_CH_NOT_READY
                elif inp.ls_reply is None:
                    inp.ls_state = LS_ERROR  # LOWSPEED_TX_ERROR
                else:
                    inp.ls_in.extend(inp.ls_reply)  # the circular InBuf of 16 bytes
                    inp.ls_state = LS_IDLE  # LOWSPEED_DONE, then IDLE on the next pass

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

    def _ls_status(self, inp: InputPort) -> int:
        """c_cmd.c cCmdLSCheckStatus."""
        if inp.type not in (T_LOW_SPEED, T_LOW_SPEED_9V) or inp.invalid:
            return NOT_READY
        return {LS_IDLE: OK, LS_BUSY: PENDING, LS_ERROR: BUS_ERROR}[inp.ls_state]

    def set_input_mode(self, body: bytes) -> tuple[int, bytes]:
        port, typ, mode = body[0], body[1], body[2]
        if port > 3:
            return ILLEGAL_VAL, b""
        inp = self.inputs[port]
        inp.type, inp.mode = typ, mode
        inp.invalid = True  # "Set InvalidData flag automatically since type may have changed"
        return OK, b""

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

    def ls_get_status(self, body: bytes) -> tuple[int, bytes]:
        port = body[0]
        if port > 3:
            return ILLEGAL_VAL, b""
        inp = self.inputs[port]
        return self._ls_status(inp), bytes((len(inp.ls_in),))

    def ls_write(self, body: bytes, now: float) -> tuple[int, bytes]:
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
        inp.ls_state, inp.ls_done_at = LS_BUSY, now + bus_ms / 1000.0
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
