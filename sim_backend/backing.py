"""The physical robot behind an emulated device: a pymunk world body, or wheels on blocks.

An emulated NXT brick, serial robot or BLE robot answers its protocol from a
:class:`Backing`: :class:`WorldBacking` drives a robot of the site's pymunk world (so a
whole warehouse job runs through nxt-python, pyserial or bleak against the physics) and
keeps time on the world's clock; :class:`BenchBacking` is a robot on a test bench, wheels
in the air, fixed sensor readings and a draining battery, on the wall clock, for
``teop robot check`` and the driver tests.
"""

from __future__ import annotations

import asyncio
import math
import time
from typing import Callable

from drivers.base import Colour

from .layout import REFLECT
from .world import MAX_SPEED_CM_S, NOMINAL_MV, WHEEL_DIAMETER_CM, World

WHEEL_DPS_AT_100 = MAX_SPEED_CM_S / (math.pi * WHEEL_DIAMETER_CM) * 360.0
"""Wheel motor speed at 100 % power and a nominal battery (deg/s), as the world drives it."""


class WorldClock:
    """The world's simulated time (the clock of a robot living in it)."""

    def __init__(self, world: World) -> None:
        self.world = world

    def now(self) -> float:
        return self.world.sim_time_s

    async def sleep(self, seconds: float) -> None:
        ticks = math.ceil(seconds / self.world.dt - 1e-9)
        if ticks > 0:
            await self.world.wait_ticks(ticks)

    @property
    def real_per_clock_s(self) -> float:
        return self.world.time_scale


class HostClock(WorldClock):
    """The world's clock as a driver sees it: going to sleep on it tells the device that its
    host has finished working out the next command, and waking from it that the host's turn
    has come again (the world then waits for its next request as it does after a reply)."""

    def __init__(self, world: World, on_sleep: Callable[[], None],
                 on_wake: Callable[[], None] | None = None) -> None:
        super().__init__(world)
        self.on_sleep = on_sleep
        self.on_wake = on_wake

    async def sleep(self, seconds: float) -> None:
        self.on_sleep()
        await super().sleep(seconds)
        if self.on_wake is not None:
            self.on_wake()


class HostWait:
    """Tracks whether a device's host is between a reply and its next request.

    The world waits (in real time) up to ``cap_s`` for that request, and up to ``moving_cap_s``
    while ``moving()`` says the robot's wheels turn: a host starved of CPU (a loaded test
    machine) then costs its robot no world time, instead of the robot driving on blind and
    losing its line; a host that stopped for good stalls the world that long once."""

    def __init__(self, cap_s: float = 0.02, *, moving: Callable[[], bool] | None = None,
                 moving_cap_s: float = 0.25) -> None:
        self.cap_s = cap_s
        self.moving = moving
        self.moving_cap_s = moving_cap_s
        self._since: float | None = None

    def replied(self) -> None:
        self._since = time.monotonic()

    def heard(self) -> None:
        self._since = None

    def __call__(self) -> bool:
        if self._since is None:
            return False
        waited = time.monotonic() - self._since
        return waited < self.cap_s or (self.moving is not None and waited < self.moving_cap_s and self.moving())


class BenchClock:
    real_per_clock_s = 1.0

    def now(self) -> float:
        return time.monotonic()

    async def sleep(self, seconds: float) -> None:
        if seconds > 0:
            await asyncio.sleep(seconds)


class Backing:
    """What an emulated device's firmware can sense and move."""

    clock: WorldClock | BenchClock
    dt: float

    def set_wheels(self, left_pct: float, right_pct: float) -> None:
        raise NotImplementedError

    def wheel_tacho_deg(self) -> tuple[float, float]:
        raise NotImplementedError

    def set_claw(self, open_claw: bool) -> None:
        raise NotImplementedError

    def distance_cm(self) -> float:
        raise NotImplementedError

    def side_distance_cm(self, side: str) -> float:
        raise NotImplementedError

    def floor_colour(self) -> Colour:
        raise NotImplementedError

    def reflect_pct(self) -> tuple[float, float]:
        raise NotImplementedError

    def touching(self) -> bool:
        raise NotImplementedError

    def battery_mv(self) -> float:
        raise NotImplementedError

    def on_step(self, hook: Callable[[], None]) -> None:
        """Call ``hook`` after every physics step (``dt`` seconds of the clock)."""
        raise NotImplementedError

    def close(self) -> None:
        """Stop the wheels and detach the hooks (the body stays where it is)."""

    def replied(self) -> None:
        """A reply went to the host (the world may wait for its next request)."""

    def heard(self) -> None:
        """A request came from the host."""


class WorldBacking(Backing):
    """A robot of the pymunk world (placed in its bay ``slot`` when first used)."""

    def __init__(self, world: World, name: str, *, slot: int, battery_mv: float = NOMINAL_MV,
                 drain_mv_per_s: float = 4.0) -> None:
        self.world, self.name = world, name
        if name not in world.robots:
            world.add_robot(name, slot=slot, battery_mv=battery_mv, drain_mv_per_s=drain_mv_per_s)
        self.body = world.robots[name]
        self.clock = WorldClock(world)
        self.dt = world.dt
        self._hooks: list[Callable[[], None]] = []
        self.host_wait = HostWait(moving=lambda: bool(self.body.left_pct or self.body.right_pct))
        world.holds.append(self.host_wait)
        self.host_clock = HostClock(world, self.host_wait.heard, self.host_wait.replied)
        """The clock to give the driver of this robot."""

    def replied(self) -> None:
        self.host_wait.replied()

    def heard(self) -> None:
        self.host_wait.heard()

    def set_wheels(self, left_pct: float, right_pct: float) -> None:
        self.body.left_pct = max(-100.0, min(100.0, left_pct))
        self.body.right_pct = max(-100.0, min(100.0, right_pct))

    def wheel_tacho_deg(self) -> tuple[float, float]:
        return self.body.tacho_deg[0], self.body.tacho_deg[1]

    def set_claw(self, open_claw: bool) -> None:
        self.world.set_claw(self.name, open_claw)

    def distance_cm(self) -> float:
        return self.world.distance_cm(self.name)

    def side_distance_cm(self, side: str) -> float:
        return self.world.side_distance_cm(self.name, side)

    def floor_colour(self) -> Colour:
        return self.world.floor_colour(self.name)

    def reflect_pct(self) -> tuple[float, float]:
        return self.world.line_reflect_pct(self.name)

    def touching(self) -> bool:
        return self.body.touching

    def battery_mv(self) -> float:
        return self.body.battery_mv

    def on_step(self, hook: Callable[[], None]) -> None:
        self._hooks.append(hook)
        self.world.step_hooks.append(hook)

    def close(self) -> None:
        self.set_wheels(0.0, 0.0)
        for hook in self._hooks:
            if hook in self.world.step_hooks:
                self.world.step_hooks.remove(hook)
        self._hooks.clear()
        if self.host_wait in self.world.holds:
            self.world.holds.remove(self.host_wait)


class BenchBacking(Backing):
    """A robot on the bench: wheels turn freely, sensors read what they are set to."""

    def __init__(self, *, battery_mv: float = NOMINAL_MV, drain_mv_per_s: float = 40.0,
                 distance_cm: float = 42.0, side_cm: float = 30.0,
                 colour: Colour = Colour.WHITE, hz: float = 100.0) -> None:
        self.clock = BenchClock()
        self.dt = 1.0 / hz
        self.battery = float(battery_mv)
        self.drain = float(drain_mv_per_s)
        self.distance, self.side, self.colour = distance_cm, side_cm, colour
        self.touch = False
        self.claw_open = False
        self.left_pct = self.right_pct = 0.0
        self.tacho = [0.0, 0.0]
        self.stalled = [False, False]
        """A wheel held still (blocked by an obstacle): its motor is powered, its tacho stays."""
        self._hooks: list[Callable[[], None]] = []
        self._task: asyncio.Task[None] | None = None

    def start(self) -> None:
        if self._task is None:
            self._task = asyncio.ensure_future(self._run())

    async def _run(self) -> None:
        last = time.monotonic()
        while True:
            await asyncio.sleep(self.dt)
            now = time.monotonic()
            for _ in range(min(10, max(1, round((now - last) / self.dt)))):
                self._step()
            last = now

    def _step(self) -> None:
        f = max(0.0, min(1.1, self.battery / NOMINAL_MV)) if self.battery > 5500 else 0.0
        for i, pct in enumerate((self.left_pct, self.right_pct)):
            if not self.stalled[i]:
                self.tacho[i] += pct / 100.0 * WHEEL_DPS_AT_100 * f * self.dt
        load = (abs(self.left_pct) + abs(self.right_pct)) / 200.0
        self.battery = max(0.0, self.battery - (self.drain * load + 0.05) * self.dt)
        for hook in list(self._hooks):
            hook()

    def set_wheels(self, left_pct: float, right_pct: float) -> None:
        self.left_pct = max(-100.0, min(100.0, left_pct))
        self.right_pct = max(-100.0, min(100.0, right_pct))

    def wheel_tacho_deg(self) -> tuple[float, float]:
        return self.tacho[0], self.tacho[1]

    def set_claw(self, open_claw: bool) -> None:
        self.claw_open = open_claw

    def distance_cm(self) -> float:
        return self.distance

    def side_distance_cm(self, side: str) -> float:
        return self.side

    def floor_colour(self) -> Colour:
        return self.colour

    def reflect_pct(self) -> tuple[float, float]:
        r = REFLECT[self.colour]
        return r, r

    def touching(self) -> bool:
        return self.touch

    def battery_mv(self) -> float:
        return self.battery

    def on_step(self, hook: Callable[[], None]) -> None:
        self._hooks.append(hook)
        self.start()

    def close(self) -> None:
        self.set_wheels(0.0, 0.0)
        self._hooks.clear()
        if self._task is not None:
            self._task.cancel()
            self._task = None
