"""An emulated LEGO NXT brick speaking the Direct Command protocol on a pseudo-terminal.

Written from the LEGO firmware's source (v1.29, as imported in the ``dlech/nxt-firmware``
repository, tag ``lego-1.29``, ``AT91SAM7S256/Source``), not from what our driver sends.
Every behaviour names the file and function it follows. Split as the firmware is: this
module is the command interpreter and the UI module (sleep timer, battery); the output and
input modules (motors, sensors, the I2C ports) are in :mod:`sim_backend.nxt_firmware`. What
it models:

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
from typing import Any, Callable

from drivers.options import NxtOptions, parse

from .backing import Backing, BenchBacking, WorldBacking
from .nxt_firmware import (
    BAD_PACKET,
    DIRECT,
    ILLEGAL_VAL,
    NO_PROGRAM,
    NO_REPLY,
    OK,
    REPLY,
    SYSTEM,
    UNKNOWN,
    InputModule,
    InputPort,
    Motor,
    OutputModule,
)
from .pty_link import PtyLink

# c_cmd.iom: the direct-command opcodes; 0x21 since firmware 1.28 (the 1.05 import lacks it).
UPDATE_RESET_COUNT, FIRST_WITH_RESET_COUNT = 0x21, (1, 28)
BATTERY_COUNT_TO_MV, BATTERY_UPDATE_MS = 13.848, 167  # c_ui.h
SAG_MV_AT_FULL_POWER = 350.0
"""Assumed drop of the battery reading per motor at 100 % (6 AA cells' resistance x motor
current under a robot's load): not from the firmware, which only reports what it measures."""
MAX_FRAME = 64  # the NXT's Bluetooth command buffer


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
        self.output = OutputModule(backing, self.build)
        self.input = InputModule(backing, self.build)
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
        backing.on_step(self._step)

    @property
    def motors(self) -> list[Motor]:
        """The outputs A, B, C (the output module's IOMap)."""
        return self.output.motors

    @property
    def inputs(self) -> list[InputPort]:
        """The inputs 1 to 4 (the input module's IOMap)."""
        return self.input.inputs

    # -- set-up ----------------------------------------------------------------------------------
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
        self.output.boot()
        self.input.boot()
        self.asleep = False
        self.boots += 1
        self.press_button()
        self.output.drive_wheels()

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
        self.input.ctrl()
        self.input.lowspeed_ctrl(self._now)

    # -- the firmware's 1 ms loop, once per physics step -----------------------------------------
    def _step(self) -> None:
        self._now = self._fw_clock.now()
        ms = self.backing.dt * 1000.0
        self.output.ctrl(ms)
        self._catch_up()
        self.input.timers(ms)
        self._sleep_ctrl()

    def _sleep_ctrl(self) -> None:
        """c_ui.c cUiCtrl: the brick switches itself off when the sleep timer runs out."""
        if self.sleep_after_s and not self.asleep and self._now - self._sleep_reset_at >= self.sleep_after_s:
            self.asleep = True
            self.output.power_off()
            self.pull()

    # -- the UI module (c_ui.c): the battery reading -----------------------------------------------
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

    def get_battery_level(self, body: bytes) -> tuple[int, bytes]:
        return OK, struct.pack("<H", max(0, min(65535, self._battery())))

    def stop_sound(self, body: bytes) -> tuple[int, bytes]:
        return OK, b""

    def keep_alive(self, body: bytes) -> tuple[int, bytes]:
        self._sleep_reset_at = self._now  # UI_RESET_SLEEP_TIMER
        return OK, struct.pack("<I", round(self.sleep_after_s * 1000))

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
    0x04: lambda brick, body: brick.output.set_output_state(body),
    0x05: lambda brick, body: brick.input.set_input_mode(body),
    0x06: lambda brick, body: brick.output.get_output_state(body),
    0x07: lambda brick, body: brick.input.get_input_values(body),
    0x08: lambda brick, body: brick.input.reset_input_scaled_value(body),
    0x0A: lambda brick, body: brick.output.reset_position(body),
    0x0B: EmulatedNxtBrick.get_battery_level,
    0x0C: EmulatedNxtBrick.stop_sound,
    0x0D: EmulatedNxtBrick.keep_alive,
    0x0E: lambda brick, body: brick.input.ls_get_status(body),
    0x0F: lambda brick, body: brick.input.ls_write(body, brick._now),
    0x10: lambda brick, body: brick.input.ls_read(body),
    0x11: EmulatedNxtBrick.get_current_program,
    0x1F: EmulatedNxtBrick.set_property,
    0x20: EmulatedNxtBrick.get_property,
    0x21: lambda brick, body: brick.output.update_reset_count(body),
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
