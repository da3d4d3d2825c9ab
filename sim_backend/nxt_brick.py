"""An emulated LEGO NXT brick speaking the Direct Command protocol on a pseudo-terminal.

Frames carry a 2-byte little-endian length, as over Bluetooth (nxt-python's ``devfile``
backend opens the pty as it would ``/dev/rfcomm0``). The brick has three motors that
count tacho (and stop at their tacho limit), sensors that answer per their type and mode
(an ultrasonic over the low-speed I2C commands, the NXT 2.0 colour sensor, light sensors,
touch), a battery that drains, a sleep timer that keep-alives reset, and a reply latency
(default 30 ms round trip, like Bluetooth). Its robot is a :class:`~sim_backend.backing.Backing`:
a body of the pymunk world, or wheels on the bench.

Run one for ``teop robot check`` (Ctrl-C stops it)::

    python -m sim_backend.nxt_brick --link /tmp/nxt0
    teop robot check --driver nxt --device /tmp/nxt0
"""

from __future__ import annotations

import argparse
import asyncio
import signal
import struct
import weakref
from collections import deque
from dataclasses import dataclass, field
from typing import Any, Callable

from drivers.base import Colour
from drivers.options import NxtOptions

from .backing import Backing, BenchBacking, WorldBacking
from .pty_link import PtyLink

# Telegram types and the opcodes the brick implements (nxt.telegram.Opcode has them all).
DIRECT, SYSTEM, REPLY, NO_REPLY = 0x00, 0x01, 0x02, 0x80
OK, PENDING, BUS_ERROR, NOT_CONFIGURED, NO_PROGRAM, UNKNOWN = 0x00, 0x20, 0xDD, 0xE0, 0xEC, 0xBE
BAD_PORT = 0xF0
MODE_ON, MODE_BRAKE = 0x01, 0x02
RUN_IDLE, RUN_RUNNING = 0x00, 0x20
T_SWITCH, T_LIGHT_ACTIVE, T_LIGHT_INACTIVE, T_LOW_SPEED, T_LOW_SPEED_9V = 0x01, 0x05, 0x06, 0x0A, 0x0B
T_COLOR_FULL, T_COLOR_NONE = 0x0D, 0x11
M_RAW, M_BOOL, M_PCT = 0x00, 0x20, 0x80
COLOUR_CODE = {Colour.BLACK: 1, Colour.BLUE: 2, Colour.GREEN: 3, Colour.YELLOW: 4, Colour.RED: 5,
               Colour.WHITE: 6, Colour.NONE: 6}
LIGHT_BLACK_PCT, LIGHT_WHITE_PCT = 20.0, 60.0
"""What the emulated light sensors read on 0 and 100 % reflect (the driver's defaults)."""
CLAW_DPS = 300.0
MAX_FRAME = 64  # the NXT's Bluetooth command buffer


@dataclass
class MotorState:
    power: int = 0
    mode: int = 0
    regulation: int = 0
    turn_ratio: int = 0
    run_state: int = RUN_IDLE
    tacho_limit: int = 0
    pos: float = 0.0  # the claw's own position; wheels take theirs from the backing
    cmd_zero: float = 0.0
    block_zero: float = 0.0
    rot_zero: float = 0.0

    @property
    def pct(self) -> float:
        return float(self.power) if self.mode & MODE_ON and self.run_state != RUN_IDLE else 0.0


@dataclass
class InputPort:
    type: int = 0
    mode: int = 0
    kind: str = ""  # what is plugged in: colour, light_left, light_right, touch, i2c
    i2c: dict[int, str] = field(default_factory=dict)  # address -> "front" | "left" | "right"
    pending: bytes = b""
    status: int = OK
    us_command: dict[int, int] = field(default_factory=dict)


class EmulatedNxtBrick:
    """One NXT brick built as ``build`` says (the driver's port map), on a pty."""

    def __init__(self, backing: Backing, *, build: NxtOptions | None = None, name: str = "NXT",
                 latency_ms: float = 30.0, sleep_after_s: float | None = 600.0,
                 link: str | None = None, firmware: tuple[int, int] = (1, 29)) -> None:
        self.backing = backing
        self.build = build or NxtOptions(device="-")
        self.name = name
        self.latency_s = latency_ms / 1000.0
        self.sleep_after_s = sleep_after_s
        self.firmware = firmware
        self.address = bytes((0x00, 0x16, 0x53, 0x0E, 0x40, 0x01))
        self._fw_clock = backing.clock
        self.clock: Any = backing.clock
        """The clock the brick's driver keeps time by (a world robot's: the host clock)."""
        self.pty = PtyLink(self._on_bytes, link=link)
        self.motors = [MotorState() for _ in range(3)]
        self.inputs = [InputPort() for _ in range(4)]
        self._wheel = {"ABC".index(self.build.left_motor): 0, "ABC".index(self.build.right_motor): 1}
        self._claw = "ABC".index(self.build.claw_motor) if self.build.claw_motor else None
        self._plug_sensors()
        self._buf = bytearray()
        self._queue: deque[tuple[float, bytes]] = deque()
        self._wake: asyncio.Event | None = None
        self._server: asyncio.Task[None] | None = None
        self._last_command = 0.0
        self.muted = False
        self.asleep = False
        self.frames = self.garbage_bytes = 0
        self.opcodes: deque[int] = deque(maxlen=1000)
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
            self.inputs[b.ultrasonic_port - 1].i2c[0x02] = "front"
        if b.side_ultrasonic_port is not None:
            self.inputs[b.side_ultrasonic_port - 1].kind = "i2c"
            self.inputs[b.side_ultrasonic_port - 1].i2c[b.side_ultrasonic_address] = b.side

    @property
    def device(self) -> str:
        return self.pty.device

    async def start(self) -> str:
        """Open the pty and serve; returns the device path."""
        self._wake = asyncio.Event()
        self._last_command = self._fw_clock.now()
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
        """The brick is back in range at the same device path."""
        self.asleep = False
        self._last_command = self._fw_clock.now()
        return self.pty.open()

    # -- the wire ----------------------------------------------------------------------------------
    def _on_bytes(self, data: bytes) -> None:
        if self.muted or self.asleep:
            return
        self._buf += data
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
            self._queue.append((self._fw_clock.now(), frame))
            assert self._wake is not None
            self._wake.set()

    async def _serve(self) -> None:
        assert self._wake is not None
        while True:
            while not self._queue:
                self._wake.clear()
                await self._wake.wait()
            arrived, frame = self._queue.popleft()
            await self._fw_clock.sleep(arrived + self.latency_s / 2 - self._fw_clock.now())
            reply = self._handle(frame)
            if reply is not None:  # one full round trip after the request left the host
                asyncio.ensure_future(self._send_later(reply, arrived + self.latency_s))

    async def _send_later(self, reply: bytes, due: float) -> None:
        await self._fw_clock.sleep(due - self._fw_clock.now())
        if not self.muted and not self.asleep:
            self.pty.write(struct.pack("<H", len(reply)) + reply)
            self.backing.replied()

    # -- firmware ----------------------------------------------------------------------------------
    def _handle(self, frame: bytes) -> bytes | None:
        typ, op = frame[0], frame[1] if len(frame) > 1 else 0xFF
        body = frame[2:]
        self.frames += 1
        self.opcodes.append(op)
        self._last_command = self._fw_clock.now()
        handler = _HANDLERS.get(op)
        try:
            status, payload = handler(self, body) if handler else (UNKNOWN, b"")
        except (struct.error, IndexError, ValueError):
            status, payload = 0xBF, b""  # insane packet
        if typ & NO_REPLY:
            return None
        return bytes((REPLY, op, status)) + (payload if status == OK else b"")

    def _wheel_pos(self, port: int) -> float:
        if port in self._wheel:
            return self.backing.wheel_tacho_deg()[self._wheel[port]]
        return self.motors[port].pos

    def _step(self) -> None:
        dt = self.backing.dt
        for port, m in enumerate(self.motors):
            pos = self._wheel_pos(port)
            if m.tacho_limit and m.run_state != RUN_IDLE and abs(pos - m.cmd_zero) >= m.tacho_limit:
                m.run_state, m.power = RUN_IDLE, 0  # the firmware's own stop at the limit
            if port == self._claw:
                m.pos = max(-float(self.build.claw_deg), min(0.0, m.pos + m.pct / 100.0 * CLAW_DPS * dt))
                opened = m.pos <= -0.6 * self.build.claw_deg
                closed = m.pos >= -0.25 * self.build.claw_deg
                if opened and not self.claw_open or closed and self.claw_open:
                    self.claw_open = opened
                    self.backing.set_claw(opened)
        left = next((self.motors[p].pct for p, w in self._wheel.items() if w == 0), 0.0)
        right = next((self.motors[p].pct for p, w in self._wheel.items() if w == 1), 0.0)
        self.backing.set_wheels(left, right)
        if self.sleep_after_s and not self.asleep and self._fw_clock.now() - self._last_command > self.sleep_after_s:
            self.asleep = True  # the brick switched itself off
            for m in self.motors:
                m.run_state, m.power = RUN_IDLE, 0
            self.pull()

    def set_output_state(self, body: bytes) -> tuple[int, bytes]:
        port, power, mode, reg, turn, run, limit = struct.unpack_from("<BbBBbBI", body)
        ports = range(3) if port == 0xFF else [port]
        if any(p > 2 for p in ports):
            return BAD_PORT, b""
        for p in ports:
            m = self.motors[p]
            m.power, m.mode, m.regulation, m.turn_ratio = power, mode, reg, turn
            m.run_state, m.tacho_limit = run, limit
            m.cmd_zero = self._wheel_pos(p)
        self._step_wheels_now()
        return OK, b""

    def _step_wheels_now(self) -> None:
        left = next((self.motors[p].pct for p, w in self._wheel.items() if w == 0), 0.0)
        right = next((self.motors[p].pct for p, w in self._wheel.items() if w == 1), 0.0)
        self.backing.set_wheels(left, right)

    def get_output_state(self, body: bytes) -> tuple[int, bytes]:
        port = body[0]
        if port > 2:
            return BAD_PORT, b""
        m = self.motors[port]
        pos = self._wheel_pos(port)
        return OK, struct.pack("<BbBBbBIiii", port, m.power, m.mode, m.regulation, m.turn_ratio,
                               m.run_state, m.tacho_limit, round(pos - m.cmd_zero),
                               round(pos - m.block_zero), round(pos - m.rot_zero))

    def reset_position(self, body: bytes) -> tuple[int, bytes]:
        port, relative = body[0], body[1]
        if port > 2:
            return BAD_PORT, b""
        m = self.motors[port]
        if relative:
            m.block_zero = self._wheel_pos(port)
        else:
            m.rot_zero = self._wheel_pos(port)
        return OK, b""

    def set_input_mode(self, body: bytes) -> tuple[int, bytes]:
        port, typ, mode = body[0], body[1], body[2]
        if port > 3:
            return BAD_PORT, b""
        self.inputs[port].type, self.inputs[port].mode = typ, mode
        return OK, b""

    def _light_normalized(self, reflect: float) -> int:
        pct = LIGHT_BLACK_PCT + (LIGHT_WHITE_PCT - LIGHT_BLACK_PCT) * reflect / 100.0
        return max(0, min(1023, round(pct * 1023 / 100)))

    def get_input_values(self, body: bytes) -> tuple[int, bytes]:
        port = body[0]
        if port > 3:
            return BAD_PORT, b""
        inp = self.inputs[port]
        raw = norm = scaled = 0
        if inp.kind == "colour" and T_COLOR_FULL <= inp.type <= T_COLOR_NONE:
            colour = self.backing.floor_colour()
            from .layout import REFLECT

            norm = self._light_normalized(REFLECT[colour])
            raw = norm
            scaled = COLOUR_CODE[colour] if inp.type == T_COLOR_FULL else norm
        elif inp.kind in ("light_left", "light_right") and inp.type in (T_LIGHT_ACTIVE, T_LIGHT_INACTIVE):
            reflect = self.backing.reflect_pct()[0 if inp.kind == "light_left" else 1]
            norm = self._light_normalized(reflect if inp.type == T_LIGHT_ACTIVE else reflect / 4)
            raw = 1023 - norm
            scaled = round(norm * 100 / 1023) if inp.mode == M_PCT else norm
        elif inp.kind == "touch" and inp.type == T_SWITCH:
            pressed = self.backing.touching()
            raw, norm = (183, 183) if pressed else (1023, 1023)
            scaled = int(pressed)
        else:
            raw = norm = 1023
        return OK, struct.pack("<BBBBBHHhh", port, 1, 0, inp.type, inp.mode, raw, norm, scaled, scaled)

    def reset_input_scaled_value(self, body: bytes) -> tuple[int, bytes]:
        return (OK if body[0] <= 3 else BAD_PORT), b""

    def get_battery_level(self, body: bytes) -> tuple[int, bytes]:
        return OK, struct.pack("<H", max(0, min(65535, round(self.backing.battery_mv()))))

    def keep_alive(self, body: bytes) -> tuple[int, bytes]:
        return OK, struct.pack("<I", round((self.sleep_after_s or 0) * 1000))

    def _ultrasonic_registers(self, which: str) -> bytes:
        regs = bytearray(0x60)
        regs[0x00:0x08] = b"V1.0".ljust(8, b"\0")
        regs[0x08:0x10] = b"LEGO".ljust(8, b"\0")
        regs[0x10:0x18] = b"Sonar".ljust(8, b"\0")
        d = self.backing.distance_cm() if which == "front" else self.backing.side_distance_cm(which)
        regs[0x42] = max(0, min(255, round(d)))
        regs[0x43:0x4A] = bytes([255] * 7)
        return bytes(regs)

    def ls_write(self, body: bytes) -> tuple[int, bytes]:
        port, tx_len, rx_len = body[0], body[1], body[2]
        data = body[3:3 + tx_len]
        if port > 3:
            return BAD_PORT, b""
        inp = self.inputs[port]
        if inp.type not in (T_LOW_SPEED, T_LOW_SPEED_9V):
            return NOT_CONFIGURED, b""
        if len(data) < 2 or data[0] not in inp.i2c:
            inp.status, inp.pending = BUS_ERROR, b""  # nobody answers at that address
            return OK, b""
        which, reg = inp.i2c[data[0]], data[1]
        if rx_len:
            # Registers are read one by one on the sensor: 0x14 (units) is not the tail of 0x10.
            regs = b"10E-2m\0".ljust(rx_len, b"\0") if reg == 0x14 else self._ultrasonic_registers(which)[reg:]
            inp.pending, inp.status = regs[:rx_len], OK
        elif reg == 0x41 and len(data) > 2:
            inp.us_command[data[0]] = data[2]
            inp.pending, inp.status = b"", OK
        return OK, b""

    def ls_get_status(self, body: bytes) -> tuple[int, bytes]:
        port = body[0]
        if port > 3:
            return BAD_PORT, b""
        inp = self.inputs[port]
        if inp.status != OK:
            return inp.status, b""
        return OK, bytes((len(inp.pending),))

    def ls_read(self, body: bytes) -> tuple[int, bytes]:
        port = body[0]
        if port > 3:
            return BAD_PORT, b""
        inp = self.inputs[port]
        if inp.status != OK:
            return inp.status, b""
        data, inp.pending = inp.pending, b""
        return OK, bytes((len(data),)) + data.ljust(16, b"\0")

    def play_tone(self, body: bytes) -> tuple[int, bytes]:
        return OK, b""

    def no_program(self, body: bytes) -> tuple[int, bytes]:
        return NO_PROGRAM, b""

    def versions(self, body: bytes) -> tuple[int, bytes]:
        return OK, bytes((124, 1, self.firmware[1], self.firmware[0]))

    def set_brick_name(self, body: bytes) -> tuple[int, bytes]:
        # c_comm.c cCommInterprete SETBRICKNAME -> cCommInsertBtName: the bytes up to the first
        # NUL, at most SIZE_OF_BT_NAME - 1 = 15 of them; the reply (SUCCESS) goes before the
        # Bluetooth module is renamed.
        self.name = body.split(b"\0", 1)[0][:15].decode("ascii", "replace")
        return OK, b""

    def device_info(self, body: bytes) -> tuple[int, bytes]:
        name = self.name.encode()[:14].ljust(15, b"\0")
        return OK, name + self.address + b"\0" + bytes(4) + struct.pack("<I", 60000)


_HANDLERS: dict[int, Callable[[EmulatedNxtBrick, bytes], tuple[int, bytes]]] = {
    0x01: EmulatedNxtBrick.no_program,
    0x03: EmulatedNxtBrick.play_tone,
    0x04: EmulatedNxtBrick.set_output_state,
    0x05: EmulatedNxtBrick.set_input_mode,
    0x06: EmulatedNxtBrick.get_output_state,
    0x07: EmulatedNxtBrick.get_input_values,
    0x08: EmulatedNxtBrick.reset_input_scaled_value,
    0x0A: EmulatedNxtBrick.reset_position,
    0x0B: EmulatedNxtBrick.get_battery_level,
    0x0D: EmulatedNxtBrick.keep_alive,
    0x0E: EmulatedNxtBrick.ls_get_status,
    0x0F: EmulatedNxtBrick.ls_write,
    0x10: EmulatedNxtBrick.ls_read,
    0x11: EmulatedNxtBrick.no_program,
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
    brick = EmulatedNxtBrick(backing, build=opts, name=f"NXT-{robot_id}"[:15], latency_ms=opts.latency_ms)
    brick.clock = backing.host_clock  # what the driver keeps time by; the firmware keeps backing.clock
    await brick.start()
    BRICKS[robot_id] = brick
    return brick


async def _main(args: argparse.Namespace) -> None:
    backing = BenchBacking(distance_cm=args.distance_cm)
    brick = EmulatedNxtBrick(backing, name=args.name, latency_ms=args.latency_ms, link=args.link,
                             sleep_after_s=args.sleep_after_s or None)
    print(await brick.start(), flush=True)
    stop = asyncio.Event()
    loop = asyncio.get_running_loop()
    for sig in (signal.SIGINT, signal.SIGTERM):
        loop.add_signal_handler(sig, stop.set)
    await stop.wait()
    await brick.stop()


def main() -> None:
    p = argparse.ArgumentParser(prog="python -m sim_backend.nxt_brick",
                                description="an emulated NXT brick on a pseudo-terminal (prints its device path)")
    p.add_argument("--link", help="a stable path to symlink to the pty (like /dev/rfcomm0)")
    p.add_argument("--name", default="NXT", help="the brick's name")
    p.add_argument("--latency-ms", type=float, default=30.0, help="reply round trip (30: like Bluetooth)")
    p.add_argument("--sleep-after-s", type=float, default=600.0, help="switch off after this idle time (0: never)")
    p.add_argument("--distance-cm", type=float, default=42.0, help="what the ultrasonic sees")
    asyncio.run(_main(p.parse_args()))


if __name__ == "__main__":
    main()
