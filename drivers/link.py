"""What every driver over a real link shares: the link state, timeouts, reconnection.

A :class:`LinkedDriver` runs its library's blocking calls on its robot's own
:class:`~drivers.worker.Worker` with a timeout around each. A timeout or an I/O error marks
the link ``lost``: a reconnect loop with back-off (0.1 s doubling up to
``reconnect_max_s``) reopens the device and stops the motors first thing; meanwhile a
call waits up to ``link_timeout_s`` for the link and then fails with a
:class:`~teop_hw.errors.DriverError` naming the robot and the reason. Motors never keep
running unattended: each wheel command carries a self-stop (the NXT's tacho limit, the
line protocol's deadman time), so a robot whose link drops stops within ``deadman_s``.

A driver against an emulated device backed by the pymunk world (``emulate = true``)
keeps time on the world's clock, like the ``sim`` driver does.
"""

from __future__ import annotations

import abc
import asyncio
import collections
import itertools
import math
import statistics
import time
from typing import Any, Awaitable, Callable, Protocol, TypeVar

from teop_hw.errors import DriverError

from .base import LinkState, RobotDriver
from .options import LinkOptions
from .worker import Worker

T = TypeVar("T")


class Clock(Protocol):
    """The time a robot lives in: wall-clock time, or a simulated world's."""

    def now(self) -> float: ...

    async def sleep(self, seconds: float) -> None: ...

    @property
    def real_per_clock_s(self) -> float:
        """Real seconds per clock second (1 for wall-clock time, the time scale in a world)."""
        ...


class RealClock:
    real_per_clock_s = 1.0

    def now(self) -> float:
        return time.monotonic()

    async def sleep(self, seconds: float) -> None:
        if seconds > 0:
            await asyncio.sleep(seconds)


class Emulation(Protocol):
    """An emulated device a driver started for itself (see ``sim_backend``)."""

    @property
    def device(self) -> str: ...

    @property
    def clock(self) -> Clock: ...

    async def stop(self) -> None: ...


Emulator = Callable[[Any, str, Any], Awaitable[Emulation]]
"""Starts a driver's emulated device: ``(world, robot_id, opts)``; injected by the layer that
builds drivers (``teop_hw.robotfactory``), as bleak takes a backend, so drivers never import
their emulators."""


AUTO_PERIODS = 16
"""How many of the latest control periods an "auto" speed is read from."""
AUTO_FIRST = 0.3
"""An "auto" speed before three periods were measured (a behaviour's first looks)."""


class LinkedDriver(RobotDriver, abc.ABC):
    """Base of the nxt, serial and ble drivers."""

    clock_s: Callable[[], float] | None = None
    """Set for an emulated robot: simulated seconds, logged with its task events."""

    def __init__(self, robot_id: str, opts: LinkOptions, *, world: Any = None,
                 emulator: Emulator | None = None) -> None:
        super().__init__(robot_id)
        self.opts = opts
        self.world = world
        self.emulator = emulator
        self.clock: Clock = RealClock()
        self.emulation: Emulation | None = None
        self._link = LinkState.DISCONNECTED
        self._reason = ""
        self._worker: Worker | None = None
        self._up: asyncio.Event | None = None
        self._reconnect: asyncio.Task[None] | None = None
        self._recent_ms: collections.deque[float] = collections.deque(maxlen=8)
        self.latencies_ms: collections.deque[float] = collections.deque(maxlen=20000)
        """Every reply's round trip (ms), for ``teop robot check`` and measurements."""
        self.loop_periods_s: collections.deque[float] = collections.deque(maxlen=20000)
        """Every control period the closed loops actually ran at (clock seconds)."""
        self.reconnects = 0
        self.last_battery_mv: float | None = None
        """The last battery reading (kept by every call that reads it)."""
        self._last_tick: float | None = None
        self._closing = False
        self.control_period_s = opts.control_period_s
        self.wheel_diameter_cm = opts.wheel_diameter_cm  # per robot, for the behaviours' odometry
        self.track_cm = opts.track_cm

    # -- what a concrete driver supplies ---------------------------------------------------------
    @abc.abstractmethod
    def _open_blocking(self) -> None:
        """Open the device and check it answers (on the worker thread)."""

    @abc.abstractmethod
    def _close_blocking(self) -> None:
        """Close the device; never raises (on the worker thread)."""

    @abc.abstractmethod
    def _stop_blocking(self) -> None:
        """Stop every motor (on the worker thread)."""

    # The async face of the hooks: on the worker thread by default; an asyncio library
    # (bleak) overrides these four and needs no thread.
    def _new_worker(self) -> Worker | None:
        return Worker(f"{type(self).__name__}-{self.robot_id}")

    async def _run(self, worker: Worker | None, fn: Callable[..., T], *args: Any, timeout: float) -> T:
        if worker is None:  # a reconnect is replacing it
            raise ConnectionError("the link is being re-established")
        return await worker.call(fn, *args, timeout=timeout)

    async def _open(self, worker: Worker | None) -> None:
        await self._run(worker, self._open_blocking, timeout=self._open_timeout())

    async def _close(self, worker: Worker | None) -> None:
        await self._run(worker, self._close_blocking, timeout=self.opts.call_timeout_s)

    async def _stop_now(self, worker: Worker | None) -> None:
        await self._run(worker, self._stop_blocking, timeout=self.opts.call_timeout_s)

    def _is_link_error(self, exc: BaseException) -> bool:
        """True if ``exc`` means the link is gone (not a refused command)."""
        return isinstance(exc, (OSError, EOFError, TimeoutError))

    async def _start_emulation(self) -> Emulation:
        if self.emulator is None:
            raise DriverError(self.robot_id, f"the {type(self).__name__} driver has no emulated device")
        return await self.emulator(self.world, self.robot_id, self.opts)

    # -- connection ----------------------------------------------------------------------------
    def link_state(self) -> LinkState:
        return self._link

    def battery_reading_mv(self) -> float | None:
        return self.last_battery_mv if self._link in (LinkState.OK, LinkState.DEGRADED) else None

    @property
    def link_reason(self) -> str:
        """Why the link was last lost ("" if it never was)."""
        return self._reason

    async def connect(self) -> None:
        if self._link is not LinkState.DISCONNECTED:
            return
        self._closing = False
        self._up = asyncio.Event()
        if self.opts.emulate and self.emulation is None:
            self.emulation = await self._start_emulation()
            self.clock = self.emulation.clock
            self.own_clock = True
            clock = self.clock
            self.clock_s = clock.now
        self._worker = self._new_worker()
        try:
            await self._open(self._worker)
        except DriverError:
            await self._drop_worker()
            raise
        except Exception as exc:
            await self._drop_worker()
            raise DriverError(self.robot_id, f"cannot connect: {self._describe(exc)}") from exc
        self._link = LinkState.OK
        self._up.set()

    def _open_timeout(self) -> float:
        return self.opts.call_timeout_s * 3

    async def close(self) -> None:
        self._closing = True
        if self._reconnect is not None:
            self._reconnect.cancel()
            self._reconnect = None
        if self._link in (LinkState.OK, LinkState.DEGRADED):
            try:
                await self._stop_now(self._worker)
            except Exception:  # closing anyway: the self-stop halts the motors
                pass
        await self._drop_worker()
        if self.emulation is not None:
            await self.emulation.stop()
            self.emulation = None
        self._link = LinkState.DISCONNECTED

    async def _drop_worker(self) -> None:
        worker, self._worker = self._worker, None
        try:
            await self._close(worker)
        except Exception:  # the thread is stuck in a read bounded by the device timeout
            pass
        if worker is not None:
            worker.stop()

    # -- calls ---------------------------------------------------------------------------------
    async def _call(self, what: str, fn: Callable[..., T], *args: Any) -> T:
        """Run a library call; a lost link is waited for (``link_timeout_s``) and retried once."""
        for attempt in (1, 2):
            await self._wait_up(what)
            t0 = time.perf_counter()
            try:
                value = await self._run(self._worker, fn, *args, timeout=self.opts.call_timeout_s)
            except TimeoutError:
                self._lost(f"{what}: no reply within {self.opts.call_timeout_s:g} s")
            except DriverError:
                raise
            except Exception as exc:
                if not self._is_link_error(exc):
                    raise DriverError(self.robot_id, f"{what}: {self._describe(exc)}") from exc
                self._lost(f"{what}: {self._describe(exc)}")
            else:
                self._replied((time.perf_counter() - t0) * 1000.0)
                return value
            if attempt == 2:
                break
        raise DriverError(self.robot_id, f"link lost: {self._reason}")

    def _replied(self, ms: float) -> None:
        self.latencies_ms.append(ms)
        self._recent_ms.append(ms)
        if self._link in (LinkState.OK, LinkState.DEGRADED):
            slow = statistics.median(self._recent_ms) > self.opts.degraded_ms
            self._link = LinkState.DEGRADED if slow else LinkState.OK

    async def _wait_up(self, what: str) -> None:
        if self._link is LinkState.DISCONNECTED or self._up is None:
            raise DriverError(self.robot_id, f"{what}: not connected")
        if self._up.is_set():
            return
        try:
            await asyncio.wait_for(self._up.wait(), self.opts.link_timeout_s)
        except TimeoutError:
            raise DriverError(self.robot_id, f"{what}: link lost and not back within "
                                             f"{self.opts.link_timeout_s:g} s ({self._reason})") from None

    def _lost(self, reason: str) -> None:
        if self._link in (LinkState.DISCONNECTED, LinkState.LOST) or self._closing:
            return
        self._link = LinkState.LOST
        self._reason = reason
        assert self._up is not None
        self._up.clear()
        self._reconnect = asyncio.ensure_future(self._reconnect_loop())

    async def _reconnect_loop(self) -> None:
        delay = 0.1
        await self._drop_worker()
        while not self._closing:
            worker = self._new_worker()
            try:
                await self._open(worker)
                # Stop first: a robot coming back must not resume an old command.
                await self._stop_now(worker)
            except Exception:
                try:
                    await self._close(worker)
                except Exception:  # the device is gone; the thread ends with its read
                    pass
                if worker is not None:
                    worker.stop()
                await asyncio.sleep(delay)
                delay = min(delay * 2, self.opts.reconnect_max_s)
                continue
            self._worker = worker
            self._link = LinkState.OK
            self._recent_ms.clear()
            self.reconnects += 1
            assert self._up is not None
            self._up.set()
            return

    def _describe(self, exc: BaseException) -> str:
        text = str(exc) or type(exc).__name__
        return text if len(text) < 200 else text[:200] + "..."

    # -- time ----------------------------------------------------------------------------------
    async def control_tick(self) -> None:
        """Wait out the rest of the control period; a loop slower than it runs flat out."""
        now = self.clock.now()
        if self._last_tick is not None:
            due = self._last_tick + self.opts.control_period_s
            if now < due:
                await self.clock.sleep(due - now)
                now = self.clock.now()
            period = now - self._last_tick
            if period < 1.0:  # a gap between two behaviours is no control period
                self.loop_periods_s.append(period)
                self.control_period_s = period
        self._last_tick = now

    async def hold(self, seconds: float) -> None:
        await self.stop()
        self._last_tick = None
        await self.clock.sleep(seconds)

    def speed_factor(self) -> float:
        """What a program's 100 % is multiplied by: ``speed_scale``, or for "auto" the recent
        loop rate over ``full_speed_hz``. A slow quarter of the last periods is what the rate is read
        from (their 75th percentile): one late look lets the robot drift as far as a slow loop."""
        scale = self.opts.speed_scale
        if scale != "auto":
            return scale
        recent = sorted(itertools.islice(reversed(self.loop_periods_s), AUTO_PERIODS))
        if len(recent) < 3:
            return AUTO_FIRST  # no loop measured yet: start slow, the next periods tell
        period = recent[(3 * len(recent)) // 4]
        return max(0.1, min(1.0, 1.0 / (period * self.opts.full_speed_hz))) if period > 0 else 1.0

    def loop_rate_hz(self) -> float:
        """Median control-loop rate of the closed loops run so far (0 if none ran)."""
        if not self.loop_periods_s:
            return 0.0
        median = statistics.median(self.loop_periods_s)
        return 1.0 / median if median > 0 else math.inf
