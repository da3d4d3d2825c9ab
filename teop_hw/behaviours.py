"""Closed-loop behaviours run by the host against a robot's live sensors.

As the paper's PCs drove their NXT robots over Bluetooth, the host samples the sensors once
a control period (``driver.control_tick()``) and sets the wheel speeds. Every behaviour has
a timeout in robot time and fails with a DriverError naming the robot and what was missing.

A robot with two line sensors follows the line between them; one with only its colour
sensor (an NXT 2.0 set) follows the line's left-hand edge: on black it steers left, on the
floor right (sweeping back, further each time, when the line is not found), on a marker
straight on, one sensor reading a period. That edge follower is less sure than a pair of
sensors: in the simulated warehouse it does not yet hold every line (docs/nxt-build.md).
"""

from __future__ import annotations

import math

from drivers.base import Colour, RobotDriver

from .errors import DriverError, UnsupportedError

EDGE_TURN = 0.25
"""How hard an edge follower steers back towards the edge (a share of the speed)."""
EDGE_SIDE = 1.0
"""+1: follow the line's left-hand edge (off black to the left); -1: its right-hand edge."""
EDGE_SEARCH_S = 1.5
"""Longest spell on the floor before an edge follower searches the other way (doubling)."""


class _Clock:
    def __init__(self, driver: RobotDriver, timeout_s: float, what: str) -> None:
        self.driver, self.left, self.what = driver, timeout_s, what

    async def tick(self) -> None:
        await self.driver.control_tick()
        # a timeout counts seconds at the program's speeds: a robot slowed for its link gets longer
        self.left -= self.driver.control_period_s * self.driver.speed_factor()
        if self.left < 0:
            await self.driver.stop()
            raise DriverError(self.driver.robot_id, f"{self.what}: timed out")


class _ColourCounter:
    """Counts entries into a colour band (standing on one at the start does not count)."""

    def __init__(self, colour: Colour, count: int, first: Colour) -> None:
        self.colour, self.count, self.seen, self.prev = colour, count, 0, first

    def update(self, now: Colour) -> bool:
        if now == self.colour and self.prev != self.colour:
            self.seen += 1
        self.prev = now
        return self.seen >= self.count


async def _line_pair(driver: RobotDriver) -> bool:
    """Whether the robot has two line sensors (else its colour sensor finds the line)."""
    try:
        await driver.line_reflect_pct()
    except UnsupportedError:
        return False
    return True


async def _on_line(driver: RobotDriver, pair: bool) -> bool:
    if pair:
        return min(await driver.line_reflect_pct()) < 20.0
    return await driver.floor_colour() is Colour.BLACK


def _cm_per_deg(driver: RobotDriver) -> float:
    return math.pi * driver.wheel_diameter_cm / 360.0


async def drive(driver: RobotDriver, *, until: str, distance_cm: float | None = None,
                colour: Colour | None = None, count: int = 1, cm: float | None = None,
                speed_pct: float = 40.0, reverse: bool = False, timeout_s: float = 60.0) -> None:
    """Drive straight until the range ahead is below ``distance_cm``, a colour is seen
    (``count`` times), a line is found, or ``cm`` have been travelled."""
    needs = {"distance": ("distance_cm", distance_cm), "colour": ("colour", colour), "cm": ("cm", cm)}
    if until in needs and needs[until][1] is None:  # programs.validate requires it; a direct caller may not
        raise DriverError(driver.robot_id, f"drive until {until}: no {needs[until][0]} given")
    clock = _Clock(driver, timeout_s, f"drive until {until}")
    speed = -speed_pct if reverse else speed_pct
    counter = _ColourCounter(colour, count, await driver.floor_colour()) if colour is not None and until == "colour" else None
    start = await driver.wheel_odometry_deg() if until == "cm" else (0.0, 0.0)
    pair = await _line_pair(driver) if until == "line" else False
    try:
        while True:
            if distance_cm is not None and until == "distance" and await driver.distance_cm() <= distance_cm:
                return
            if until == "line" and await _on_line(driver, pair):
                return
            if counter and counter.update(await driver.floor_colour()):
                return
            if cm is not None and until == "cm":
                now = await driver.wheel_odometry_deg()
                done = abs((now[0] - start[0]) + (now[1] - start[1])) / 2 * _cm_per_deg(driver)
                left = cm - done
                if left <= 0.05:
                    return
                speed = math.copysign(max(8.0, min(speed_pct, left * 12.0)), -1 if reverse else 1)
            await driver.set_wheel_speeds(speed, speed)
            await clock.tick()
    finally:
        await driver.stop()


async def turn(driver: RobotDriver, *, direction: str, angle_deg: float | None = None,
               until_line: bool = False, speed_pct: float = 25.0, timeout_s: float = 30.0) -> None:
    """Turn on the spot by ``angle_deg`` (wheel odometry) or until a line sensor sees black."""
    clock = _Clock(driver, timeout_s, f"turn {direction}")
    sign = 1.0 if direction == "left" else -1.0
    start = await driver.wheel_odometry_deg()
    pair = await _line_pair(driver) if until_line else False
    target_deg = 0.0
    if angle_deg is not None:
        wheel_cm = math.radians(angle_deg) * driver.track_cm / 2
        target_deg = wheel_cm / _cm_per_deg(driver)
    try:
        while True:
            now = await driver.wheel_odometry_deg()
            turned = (abs(now[0] - start[0]) + abs(now[1] - start[1])) / 2
            if angle_deg is not None:
                left = target_deg - turned
                if left <= 0.5:
                    return
                speed = max(6.0, min(speed_pct, left * 0.35))
            else:
                if turned > 20 and await _on_line(driver, pair):
                    return
                speed = speed_pct
            await driver.set_wheel_speeds(-sign * speed, sign * speed)
            await clock.tick()
    finally:
        await driver.stop()


async def follow_line(driver: RobotDriver, *, colour: Colour, count: int = 1, speed_pct: float = 30.0,
                      gain: float = 0.9, timeout_s: float = 120.0) -> None:
    """Follow a black line between the two line sensors until ``colour`` is seen ``count`` times."""
    clock = _Clock(driver, timeout_s, f"follow line until {colour}")
    counter = _ColourCounter(colour, count, await driver.floor_colour())
    pair = await _line_pair(driver)
    off_s, budget_s, way = 0.0, EDGE_SEARCH_S, 1.0
    try:
        while not counter.update(seen := await driver.floor_colour()):
            if pair:
                left, right = await driver.line_reflect_pct()
                err = (right - left) / 64.0  # > 0: the line is under the left sensor
                turn_ = max(-1.0, min(1.0, gain * err))
            elif seen is Colour.BLACK:  # the edge: off black one way ...
                turn_, off_s, budget_s, way = EDGE_SIDE * EDGE_TURN, 0.0, EDGE_SEARCH_S, 1.0
            elif seen is Colour.WHITE:  # ... off the floor the other, unless the line is not there
                off_s += driver.control_period_s
                if off_s > budget_s:  # on the line's other side: sweep back, further each time
                    off_s, budget_s, way = 0.0, budget_s * 2, -way
                turn_ = -EDGE_SIDE * EDGE_TURN * way
            else:
                turn_ = 0.0  # a marker: straight on
            await driver.set_wheel_speeds(speed_pct * (1 - turn_), speed_pct * (1 + turn_))
            await clock.tick()
    finally:
        await driver.stop()


async def follow_wall(driver: RobotDriver, *, side: str, distance_cm: float, colour: Colour | None,
                      count: int = 1, cm: float | None = None, speed_pct: float = 35.0,
                      timeout_s: float = 120.0) -> None:
    """Keep ``distance_cm`` to the wall on ``side`` until ``colour`` is seen ``count`` times
    (or, with no colour, ``cm`` have been travelled by the wheel odometry).

    The robot starts roughly parallel to the wall. Its heading relative to that start comes
    from the wheel odometry; the side range is corrected by it (an angled ray reads long),
    and the distance error sets a heading of at most 20 degrees towards or away from the
    wall, which a proportional loop then holds."""
    if colour is None and cm is None:
        raise DriverError(driver.robot_id, "follow wall: no colour or cm given")
    clock = _Clock(driver, timeout_s, f"follow wall until {colour or f'{cm:g} cm'}")
    counter = _ColourCounter(colour, count, await driver.floor_colour()) if colour is not None else None
    sign = 1.0 if side == "left" else -1.0
    k = _cm_per_deg(driver) / driver.track_cm
    t0 = await driver.wheel_odometry_deg()
    try:
        while True:
            t = await driver.wheel_odometry_deg()
            if counter is not None and counter.update(await driver.floor_colour()):
                return
            if counter is None and cm is not None and \
                    abs((t[0] - t0[0]) + (t[1] - t0[1])) / 2 * _cm_per_deg(driver) >= cm:
                return
            heading = ((t[1] - t0[1]) - (t[0] - t0[0])) * k  # radians, + is to the left
            d = (await driver.side_distance_cm(side)) * math.cos(heading)
            want = sign * max(-0.35, min(0.35, 0.03 * (d - distance_cm)))
            turn_ = max(-0.3, min(0.3, 1.5 * (want - heading)))
            await driver.set_wheel_speeds(speed_pct * (1 - turn_), speed_pct * (1 + turn_))
            await clock.tick()
    finally:
        await driver.stop()


def _wrap(rad: float) -> float:
    return math.atan2(math.sin(rad), math.cos(rad))


async def goto(driver: RobotDriver, *, x_cm: float, y_cm: float, heading_deg: float | None = None,
               speed_pct: float = 60.0, tolerance_cm: float = 1.0, timeout_s: float = 60.0) -> None:
    """Drive to (``x_cm``, ``y_cm``) on the floor, then turn to ``heading_deg`` if given.

    A proportional controller on the robot's pose (its odometry in the floor frame): turn on
    the spot while the target is more than 45 degrees off the nose, else drive with the speed
    falling off over the last 20 cm and the heading error steered out. The range ahead is the
    bumper: while it reads under ``driver.bumper_cm`` (another robot in the way) the robot
    waits where it is, and the step's timeout still runs."""
    clock = _Clock(driver, timeout_s, f"goto ({x_cm:g}, {y_cm:g})")
    bumper = float(getattr(driver, "bumper_cm", 0.0) or 0.0)
    try:
        while True:
            x, y, h = await driver.floor_pose()
            dx, dy = x_cm - x, y_cm - y
            d = math.hypot(dx, dy)
            err = _wrap(math.atan2(dy, dx) - math.radians(h))
            if d <= tolerance_cm or (d <= 3 * tolerance_cm and abs(err) > math.pi / 2):
                break  # there, or just past it (turning back would circle)
            if abs(err) > math.pi / 4:
                w = math.copysign(max(8.0, min(speed_pct, 40.0 * abs(err))), err)
                v = 0.0
            else:
                v = max(8.0, min(speed_pct, 3.0 * d)) * math.cos(err)
                w = max(-speed_pct, min(speed_pct, 60.0 * err))
                if bumper and await driver.distance_cm() < bumper:
                    v = w = 0.0  # something ahead: wait for it to go
            if v == 0.0 and w == 0.0:
                await driver.stop()
            else:
                await driver.set_wheel_speeds(v - w, v + w)
            await clock.tick()
        if heading_deg is not None:
            settled = 0
            while settled < 3:  # judged again once stopped: a late sample may hide an overshoot
                _, _, h = await driver.floor_pose()
                err = _wrap(math.radians(heading_deg - h))
                if abs(err) <= math.radians(1.5):
                    settled += 1
                    await driver.stop()
                else:
                    settled = 0
                    w = math.copysign(max(6.0, min(speed_pct, 40.0 * abs(err))), err)
                    await driver.set_wheel_speeds(-w, w)
                await clock.tick()
    finally:
        await driver.stop()
