"""The simulated robot: a real driver (the full driver interface) over a pymunk world body."""

from __future__ import annotations

import math
from typing import Any, Mapping

from drivers.base import Colour, LinkState, RobotDriver
from teop_hw.errors import DriverError

from .world import TRACK_CM, WHEEL_DIAMETER_CM, World


class SimRobot(RobotDriver):
    """Options: ``slot`` (bay slot, required), ``battery_mv`` (start charge, default 8000),
    ``drain_mv_per_s`` (drain at full power, default 4)."""

    own_clock = True
    wheel_diameter_cm = WHEEL_DIAMETER_CM
    track_cm = TRACK_CM

    def __init__(self, robot_id: str, options: Mapping[str, Any], world: World) -> None:
        super().__init__(robot_id)
        self.world = world
        self.options = dict(options)
        self._link = LinkState.DISCONNECTED
        self.control_period_s = world.control_period_s

    def clock_s(self) -> float:
        """Simulated seconds since the world began (logged with task events)."""
        return self.world.sim_time_s

    def _body(self):
        if self._link is not LinkState.OK or self.robot_id not in self.world.robots:
            raise DriverError(self.robot_id, "not connected")
        return self.world.robots[self.robot_id]

    async def connect(self) -> None:
        if self.robot_id not in self.world.robots:
            try:
                self.world.add_robot(self.robot_id, slot=int(self.options["slot"]),
                                     battery_mv=float(self.options.get("battery_mv", 8000)),
                                     drain_mv_per_s=float(self.options.get("drain_mv_per_s", 4.0)))
            except (KeyError, ValueError) as exc:
                raise DriverError(self.robot_id, f"cannot place the robot: {exc}") from None
        self._link = LinkState.OK

    async def close(self) -> None:
        if self._link is LinkState.OK and self.robot_id in self.world.robots:
            body = self.world.robots[self.robot_id]
            body.left_pct = body.right_pct = 0.0
        self._link = LinkState.DISCONNECTED

    async def battery_mv(self) -> int:
        return int(self._body().battery_mv)

    def battery_reading_mv(self) -> float | None:
        body = self.world.robots.get(self.robot_id)
        return float(body.battery_mv) if body is not None and self._link is LinkState.OK else None

    def link_state(self) -> LinkState:
        return self._link

    async def info(self) -> Mapping[str, Any]:
        x, y, h = self._body().pose
        return {"driver": "sim", "firmware": "pymunk", "slot": self.options.get("slot"),
                "pose": f"({x:.1f}, {y:.1f}) cm, {h:.0f} deg"}

    async def set_wheel_speeds(self, left_pct: float, right_pct: float) -> None:
        body = self._body()
        body.left_pct = max(-100.0, min(100.0, float(left_pct)))
        body.right_pct = max(-100.0, min(100.0, float(right_pct)))

    async def set_claw(self, *, open_claw: bool) -> None:
        self._body()
        self.world.set_claw(self.robot_id, open_claw)

    async def distance_cm(self) -> float:
        self._body()
        return self.world.distance_cm(self.robot_id)

    async def side_distance_cm(self, side: str) -> float:
        self._body()
        return self.world.side_distance_cm(self.robot_id, side)

    async def floor_colour(self) -> Colour:
        self._body()
        return self.world.floor_colour(self.robot_id)

    async def line_reflect_pct(self) -> tuple[float, float]:
        self._body()
        return self.world.line_reflect_pct(self.robot_id)

    async def touch_pressed(self) -> bool:
        return self._body().touching

    async def wheel_odometry_deg(self) -> tuple[float, float]:
        t = self._body().tacho_deg
        return t[0], t[1]

    async def control_tick(self) -> None:
        await self.world.wait_ticks(self.world.control_every)

    async def hold(self, seconds: float) -> None:
        body = self._body()
        body.left_pct = body.right_pct = 0.0
        ticks = math.ceil(seconds / self.world.dt)
        if ticks > 0:
            await self.world.wait_ticks(ticks)
