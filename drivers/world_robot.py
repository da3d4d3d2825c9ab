"""A robot of a world server (``teop world``), over its Unix socket: ``driver = "world"``.

The host drives it as it drives a real robot over a link: every wheel command carries a
deadman time after which the world stops the robot on its own; a link that drops or stops
answering (``call_timeout_s``) is ``lost`` and reconnected with back-off (0.1 s doubling up
to ``reconnect_max_s``), the wheels stopped first thing; a call waits ``link_timeout_s`` for
the link and then fails naming the robot. Time is the world's (``own_clock``): a control
tick waits for the world's steps, so the host's closed loops see one sensor sample a tick.
The wire is in :mod:`sim_backend.world_server`.
"""

from __future__ import annotations

import asyncio
import contextlib
import json
import math
import time
from typing import Any, Mapping

from teop_hw.errors import DriverError

from .base import Colour, LinkState, RobotDriver
from .options import WorldOptions

MAX_LINE = 1 << 16
HOLD_CHUNK_S = 0.5  # a long hold is waited for in pieces, each under the call timeout


async def _within(fut: "asyncio.Future[dict[str, Any]]", timeout: float) -> dict[str, Any]:
    """``fut``'s result within ``timeout`` seconds of this process running: time this process
    stood frozen (SIGSTOP, a swapping PC) is not counted, so a host that wakes up reads the
    answer waiting in its socket instead of calling its link lost."""
    step = 0.1
    spent = 0.0
    while True:
        t0 = time.monotonic()
        try:
            return await asyncio.wait_for(asyncio.shield(fut), max(0.001, min(step, timeout - spent)))
        except asyncio.TimeoutError:
            spent += min(time.monotonic() - t0, 2 * step)
            if spent >= timeout:
                fut.cancel()
                raise


class _LinkDown(Exception):
    """The socket closed, failed or did not answer in time."""


class WorldRobot(RobotDriver):
    own_clock = True

    def __init__(self, robot_id: str, opts: WorldOptions, *, world: Any = None) -> None:
        super().__init__(robot_id)
        self.opts = opts
        self._link = LinkState.DISCONNECTED
        self._reason = ""
        self._reader: asyncio.StreamReader | None = None
        self._writer: asyncio.StreamWriter | None = None
        self._pump: asyncio.Task[None] | None = None
        self._waiting: dict[int, asyncio.Future[dict[str, Any]]] = {}
        self._next = 0
        self._up: asyncio.Event | None = None
        self._reconnect: asyncio.Task[None] | None = None
        self._closing = False
        self._snap: dict[str, Any] | None = None  # the sensors of the current control tick
        self._t = 0.0
        self.dt = 0.01
        self.control_every = 2
        self.time_scale = 1.0
        self.reconnects = 0
        self.last_battery_mv: float | None = None

    # -- time -------------------------------------------------------------------------------
    def clock_s(self) -> float:
        """World seconds at the last answer (logged with task events)."""
        return self._t

    @property
    def link_reason(self) -> str:
        return self._reason

    # -- the link ------------------------------------------------------------------------------
    async def _open(self) -> None:
        try:
            reader, writer = await asyncio.wait_for(
                asyncio.open_unix_connection(self.opts.socket, limit=MAX_LINE), self.opts.call_timeout_s)
        except (OSError, asyncio.TimeoutError) as exc:
            raise _LinkDown(f"no world server on {self.opts.socket}: {getattr(exc, 'strerror', None) or exc or 'timeout'}") from None
        self._reader, self._writer = reader, writer
        self._pump = asyncio.ensure_future(self._read(reader))
        try:
            hello = await self._ask("attach", robot=self.robot_id, slot=self.opts.slot,
                                    battery_mv=self.opts.battery_mv, drain_mv_per_s=self.opts.drain_mv_per_s)
        except BaseException:
            self._hang_up()
            raise
        self.dt = float(hello["dt"])
        self.control_every = int(hello["control_every"])
        self.time_scale = float(hello["time_scale"])
        self.control_period_s = self.dt * self.control_every
        self._t = float(hello["t"])

    async def _read(self, reader: asyncio.StreamReader) -> None:
        try:
            while True:
                line = await reader.readline()
                if not line:
                    break
                with contextlib.suppress(ValueError):
                    reply = json.loads(line)
                    fut = self._waiting.pop(int(reply.get("id") or 0), None)
                    if fut is not None and not fut.done():
                        fut.set_result(reply)
        except (ConnectionError, ValueError, OSError):
            pass
        finally:
            for fut in self._waiting.values():
                if not fut.done():
                    fut.set_exception(_LinkDown("the world server closed the link"))
            self._waiting.clear()
            if reader is self._reader:
                self._lost("the world server closed the link")

    def _hang_up(self) -> None:
        if self._pump is not None:
            self._pump.cancel()
            self._pump = None
        if self._writer is not None:
            self._writer.close()
        self._reader = self._writer = None

    def _send(self, obj: Mapping[str, Any]) -> None:
        if self._writer is None or self._writer.is_closing():
            raise _LinkDown("not connected to the world server")
        self._writer.write(json.dumps(obj, separators=(",", ":")).encode() + b"\n")

    async def _ask(self, op: str, *, timeout: float | None = None, **fields: Any) -> dict[str, Any]:
        self._next += 1
        rid = self._next
        fut: asyncio.Future[dict[str, Any]] = asyncio.get_running_loop().create_future()
        self._waiting[rid] = fut
        try:
            self._send({"id": rid, "op": op, **fields})
            reply = await _within(fut, timeout or self.opts.call_timeout_s)
        except asyncio.TimeoutError:
            raise _LinkDown(f"{op}: no answer within {timeout or self.opts.call_timeout_s:g} s") from None
        finally:
            self._waiting.pop(rid, None)
        if not reply.get("ok"):
            raise DriverError(self.robot_id, f"world server: {reply.get('error')}")
        if "t" in reply:
            self._t = float(reply["t"])
        if "battery_mv" in reply:
            self.last_battery_mv = float(reply["battery_mv"])
        return reply

    def _lost(self, reason: str) -> None:
        if self._link in (LinkState.DISCONNECTED, LinkState.LOST) or self._closing:
            return
        self._link = LinkState.LOST
        self._reason = reason
        self._snap = None
        self._hang_up()
        assert self._up is not None
        self._up.clear()
        self._reconnect = asyncio.ensure_future(self._reconnect_loop())

    async def _reconnect_loop(self) -> None:
        delay = 0.1
        while not self._closing:
            try:
                await self._open()
                await self._ask("stop")  # a robot coming back must not resume an old command
            except (_LinkDown, DriverError):
                self._hang_up()
                await asyncio.sleep(delay)
                delay = min(delay * 2, self.opts.reconnect_max_s)
                continue
            self._link = LinkState.OK
            self.reconnects += 1
            assert self._up is not None
            self._up.set()
            return

    async def _call(self, op: str, *, timeout: float | None = None, **fields: Any) -> dict[str, Any]:
        """One request; a lost link is waited for (``link_timeout_s``) and the call tried once more."""
        for _attempt in (1, 2):
            await self._wait_up(op)
            try:
                return await self._ask(op, timeout=timeout, **fields)
            except _LinkDown as exc:
                self._lost(f"{op}: {exc}")
        raise DriverError(self.robot_id, f"link lost: {self._reason}")

    async def _wait_up(self, what: str) -> None:
        if self._link is LinkState.DISCONNECTED or self._up is None:
            raise DriverError(self.robot_id, f"{what}: not connected")
        if self._up.is_set():
            return
        try:
            await asyncio.wait_for(self._up.wait(), self.opts.link_timeout_s)
        except asyncio.TimeoutError:
            raise DriverError(self.robot_id, f"{what}: link lost and not back within "
                                             f"{self.opts.link_timeout_s:g} s ({self._reason})") from None

    # -- required ------------------------------------------------------------------------------
    async def connect(self) -> None:
        if self._link is not LinkState.DISCONNECTED:
            return
        self._closing = False
        self._up = asyncio.Event()
        try:
            await self._open()
        except _LinkDown as exc:
            raise DriverError(self.robot_id, f"cannot connect: {exc}") from None
        self._link = LinkState.OK
        self._up.set()

    async def close(self) -> None:
        self._closing = True
        if self._reconnect is not None:
            self._reconnect.cancel()
            self._reconnect = None
        if self._link in (LinkState.OK, LinkState.DEGRADED):
            with contextlib.suppress(_LinkDown, DriverError):  # closing anyway: the deadman stops it
                await self._ask("stop", timeout=0.5)
        self._hang_up()
        self._link = LinkState.DISCONNECTED

    def link_state(self) -> LinkState:
        return self._link

    async def battery_mv(self) -> int:
        return int((await self._call("sense"))["battery_mv"])

    def battery_reading_mv(self) -> float | None:
        return self.last_battery_mv if self._link in (LinkState.OK, LinkState.DEGRADED) else None

    # -- capabilities ------------------------------------------------------------------------------
    async def info(self) -> Mapping[str, Any]:
        r = await self._call("info")
        x, y, h = r["pose"]
        return {"driver": "world", "firmware": "pymunk world server", "device": self.opts.socket,
                "slot": r.get("slot"), "pose": f"({x:.1f}, {y:.1f}) cm, {h:.0f} deg",
                "zones": ", ".join(r.get("zones") or []) or "none"}

    async def set_wheel_speeds(self, left_pct: float, right_pct: float) -> None:
        await self._wait_up("set wheel speeds")
        try:  # no answer asked, like the line protocol's M: the next tick's answer says the link is up
            self._send({"id": 0, "op": "wheels", "l": max(-100.0, min(100.0, float(left_pct))),
                        "r": max(-100.0, min(100.0, float(right_pct))),
                        "deadman_ms": round(self.opts.deadman_s * 1000)})
        except _LinkDown as exc:
            self._lost(f"set wheel speeds: {exc}")
            raise DriverError(self.robot_id, f"link lost: {self._reason}") from None
        self._snap = None

    async def stop(self) -> None:
        if self._link is LinkState.LOST:
            return  # the deadman stops the wheels; the reconnect stops them again first
        await self._call("stop")
        self._snap = None

    async def set_claw(self, *, open_claw: bool) -> None:
        await self._call("claw", open=bool(open_claw))
        self._snap = None

    async def _sensors(self) -> dict[str, Any]:
        if self._snap is None:
            self._snap = await self._call("sense")
        return self._snap

    async def distance_cm(self) -> float:
        return float((await self._sensors())["distance"])

    async def side_distance_cm(self, side: str) -> float:
        return float((await self._sensors())["left" if side == "left" else "right"])

    async def floor_colour(self) -> Colour:
        return Colour((await self._sensors())["colour"])

    async def line_reflect_pct(self) -> tuple[float, float]:
        left, right = (await self._sensors())["reflect"]
        return float(left), float(right)

    async def touch_pressed(self) -> bool:
        return bool((await self._sensors())["touch"])

    async def wheel_odometry_deg(self) -> tuple[float, float]:
        left, right = (await self._sensors())["tacho"]
        return float(left), float(right)

    def _ticks_timeout(self, n: int) -> float:
        # the world steps at time_scale real s per world s, slower while hosts hold it
        return self.opts.call_timeout_s + 3.0 * n * self.dt * self.time_scale

    async def control_tick(self) -> None:
        n = self.control_every
        self._snap = await self._call("ticks", n=n, timeout=self._ticks_timeout(n))

    async def hold(self, seconds: float) -> None:
        await self.stop()
        ticks = math.ceil(seconds / self.dt - 1e-9)
        chunk = max(1, round(HOLD_CHUNK_S / self.dt))
        while ticks > 0:
            n = min(ticks, chunk)
            await self._call("ticks", n=n, timeout=self._ticks_timeout(n))
            ticks -= n
        self._snap = None


__all__ = ["WorldRobot"]
