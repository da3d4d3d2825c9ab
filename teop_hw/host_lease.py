"""The lease: a robot moves only while the distributor hears it.

:class:`LeaseKeeper` renews the robot's lease with the distributor, remembers the booking
token it granted, and holds the robot still (:meth:`LeaseKeeper.hold`) while the lease has
run out. :class:`LeaseGatedDriver` is the driver as programs see it: every call waits for a
valid lease first and counts only if the lease still held when it returned.
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
import time
from typing import Any, Awaitable, Callable, Mapping, ParamSpec, TypeVar

from drivers.base import Colour, LinkState, RobotDriver

from . import protocol as wire
from .errors import Fenced, TransportError
from .events import EventSink
from .model import MigrationSpec
from .transport import Transport

log = logging.getLogger(__name__)

T = TypeVar("T")
P = ParamSpec("P")

HOLD_POLL_S = 0.05  # how often a held robot looks whether its lease is back


class LeaseKeeper:
    """One robot's lease: valid until :attr:`until` (monotonic), renewed by :meth:`renew`."""

    def __init__(self, transport: Transport, robot: str, spec: MigrationSpec, events: EventSink, *,
                 stop_robot: Callable[[], Awaitable[None]], resident: Callable[[], str | None]) -> None:
        self.transport = transport
        self.robot = robot
        self.spec = spec
        self.events = events
        self._stop_robot = stop_robot
        self._resident = resident
        self.until = 0.0
        self.token = ""  # from the last lease granted; a booking under another is claimed
        self.inc = ""  # and the distributor incarnation that granted it
        self.held_reason = ""  # J_Dist holds this robot's ground after it was lost: why
        self.fenced_reason: str | None = None  # the resident agent must not move the robot again
        self.held_since: float | None = None  # wall clock when the robot stopped

    def valid(self) -> bool:
        return time.monotonic() < self.until

    def fence(self, reason: str) -> None:
        self.fenced_reason = reason

    def unfence(self) -> None:
        self.fenced_reason = None

    def booked(self, booked_for: str, inc: str) -> bool:
        """A booking J_Dist made for this robot under the lease it holds now."""
        return (bool(self.token) and booked_for == f"{self.robot}@{self.token}"
                and inc == self.inc and self.valid())

    async def renew(self, lease: wire.Lease) -> wire.LeaseGrant | None:
        """Ask for the lease; the grant (recorded) or None when the distributor did not give one."""
        sent = time.monotonic()
        answer = await self.transport.ask(self.transport.key(wire.JDIST_LEASE), wire.encode(lease),
                                          timeout=min(self.spec.ack_timeout_s, self.spec.lease_s / 2))
        if not answer.ok:
            self.token = ""  # the distributor may be restarting: claim until it answers
            return None
        try:
            grant = wire.decode_reply(answer.payload, wire.LeaseGrant, what="lease grant")
        except TransportError as exc:
            log.warning("robot %s: %s", self.robot, exc)
            self.token = ""
            return None
        self.token, self.inc = grant.token, grant.inc
        if grant.resumed:
            log.warning("robot %s: back after J_Dist declared it lost; nobody had cleared it, so it "
                        "carries on with %s", self.robot, self._resident() or "its job")
        if grant.held and grant.held != self.held_reason:
            log.warning("robot %s stays out of service: %s; make it safe, then `teop fleet clear %s`",
                        self.robot, grant.held, self.robot)
        self.held_reason = grant.held
        if grant.lost and self._resident() is not None:
            # J_Dist gave up on this robot while it was cut off: what it ran was re-issued.
            self.fence("the distributor declared this robot lost")
        self.until = sent + self.spec.lease_s
        return grant

    async def keep(self, renew: Callable[[], Awaitable[bool]], *, renewed: Callable[[], None]) -> None:
        """Renew every quarter lease while the host runs; ``renewed()`` after a renewal that
        ended a lapse (the robot takes work again)."""
        period = self.spec.lease_s / 4
        while True:
            await asyncio.sleep(period)
            was_valid = self.valid()
            if await renew() and not was_valid:
                renewed()

    async def hold(self) -> None:
        """Return at once while the lease holds; else stop the robot and hold until renewed.

        Raises :class:`Fenced` when the resident agent was re-issued meanwhile."""
        if self.fenced_reason:
            raise Fenced(self.fenced_reason)
        if self.valid():
            return
        held = time.time() - max(0.0, time.monotonic() - self.until)
        self.held_since = held
        self.events.emit("lease_expired", robot=self.robot, ts=held, agent=self._resident())
        with contextlib.suppress(Exception):
            await self._stop_robot()
        while not self.valid():
            if self.fenced_reason:
                raise Fenced(self.fenced_reason)
            await asyncio.sleep(HOLD_POLL_S)
        if self.fenced_reason:
            raise Fenced(self.fenced_reason)
        self.held_since = None
        self.events.emit("lease_renewed", robot=self.robot)


class LeaseGatedDriver:
    """The driver as programs see it (the interface of :class:`RobotDriver`): every call that
    moves or senses waits for a valid lease first, and again after it returned (a call that
    outlived the lease, a frozen PC, counts not). When the distributor has fenced the agent
    meanwhile, the call raises :class:`Fenced` and the task ends without moving again. Cheap
    reads (no I/O) and the driver's constants pass straight through."""

    def __init__(self, driver: RobotDriver, lease: LeaseKeeper) -> None:
        self.inner = driver
        self.lease = lease

    async def _gated(self, call: Callable[P, Awaitable[T]], *args: P.args, **kwargs: P.kwargs) -> T:
        await self.lease.hold()
        result = await call(*args, **kwargs)
        await self.lease.hold()
        return result

    @property
    def robot_id(self) -> str:
        return self.inner.robot_id

    @property
    def own_clock(self) -> bool:  # read at each use: a driver sets it when it connects
        return self.inner.own_clock

    @property
    def control_period_s(self) -> float:
        return self.inner.control_period_s

    @property
    def wheel_diameter_cm(self) -> float:
        return self.inner.wheel_diameter_cm

    @property
    def track_cm(self) -> float:
        return self.inner.track_cm

    @property
    def bumper_cm(self) -> float:
        return self.inner.bumper_cm

    async def connect(self) -> None:
        await self._gated(self.inner.connect)

    async def close(self) -> None:
        await self._gated(self.inner.close)

    async def battery_mv(self) -> int:
        return await self._gated(self.inner.battery_mv)

    def battery_reading_mv(self) -> float | None:
        return self.inner.battery_reading_mv()

    def link_state(self) -> LinkState:
        return self.inner.link_state()

    async def info(self) -> Mapping[str, Any]:
        return await self._gated(self.inner.info)

    async def set_wheel_speeds(self, left_pct: float, right_pct: float) -> None:
        await self._gated(self.inner.set_wheel_speeds, left_pct, right_pct)

    async def stop(self) -> None:
        await self._gated(self.inner.stop)

    async def set_claw(self, *, open_claw: bool) -> None:
        await self._gated(self.inner.set_claw, open_claw=open_claw)

    async def distance_cm(self) -> float:
        return await self._gated(self.inner.distance_cm)

    async def side_distance_cm(self, side: str) -> float:
        return await self._gated(self.inner.side_distance_cm, side)

    async def wheel_odometry_deg(self) -> tuple[float, float]:
        return await self._gated(self.inner.wheel_odometry_deg)

    async def floor_pose(self) -> tuple[float, float, float]:
        return await self._gated(self.inner.floor_pose)

    async def control_tick(self) -> None:
        await self._gated(self.inner.control_tick)

    def speed_factor(self) -> float:
        return self.inner.speed_factor()

    def loop_rate_hz(self) -> float:
        return self.inner.loop_rate_hz()

    async def floor_colour(self) -> Colour:
        return await self._gated(self.inner.floor_colour)

    async def line_reflect_pct(self) -> tuple[float, float]:
        return await self._gated(self.inner.line_reflect_pct)

    async def touch_pressed(self) -> bool:
        return await self._gated(self.inner.touch_pressed)

    async def compute(self, op: str, args: Mapping[str, Any], seconds: float) -> None:
        await self._gated(self.inner.compute, op, args, seconds)

    async def hold(self, seconds: float) -> None:
        await self._gated(self.inner.hold, seconds)


__all__ = ["LeaseGatedDriver", "LeaseKeeper"]
