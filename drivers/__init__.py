"""Robot drivers behind one interface (:class:`drivers.base.RobotDriver`).

:func:`make_driver` is the one place that picks a driver by name; each backend is imported
inside its own branch, so a missing optional package only matters to whoever picks it.
:func:`check_options` and :func:`check_fleet` validate a driver's options at site load.
"""

from __future__ import annotations

from typing import Any, Mapping

from .base import Colour, LinkState, RobotDriver

DRIVERS = ("timed", "sim")
NEEDS_WORLD = frozenset({"sim"})
"""Drivers whose robots live in the site's simulated world."""


def make_driver(name: str, robot_id: str, options: Mapping[str, Any] | None = None, *,
                world: Any = None) -> RobotDriver:
    """Build the driver called ``name`` for robot ``robot_id``."""
    match name:
        case "timed":
            from .timed import TimedRobot

            return TimedRobot(robot_id, options)
        case "sim":
            from sim_backend.robot import SimRobot

            if world is None:
                raise ValueError("sim robots need a world")
            return SimRobot(robot_id, options or {}, world)
        case _:
            raise ValueError(f"unknown driver {name!r} (known: {', '.join(DRIVERS)})")


def _number(options: Mapping[str, Any], key: str, lo: float, hi: float) -> tuple[str, str] | None:
    if key in options:
        v = options[key]
        if isinstance(v, bool) or not isinstance(v, (int, float)) or not lo <= v <= hi:
            return key, f"must be a number from {lo:g} to {hi:g}"
    return None


def check_options(name: str, options: Mapping[str, Any]) -> tuple[str, str] | None:
    """(field, reason) of the first bad option of driver ``name``, or None."""
    match name:
        case "timed":
            allowed = {"data_size", "seed", "battery_mv", "fail_op"}
            checks = [_number(options, "data_size", 1, 10_000_000), _number(options, "battery_mv", 0, 20000)]
        case "sim":
            allowed = {"slot", "battery_mv", "drain_mv_per_s", "bay_count"}
            if "slot" not in options:
                return "slot", "a sim robot needs its bay slot (1, 2, ...)"
            slot = options["slot"]
            if isinstance(slot, bool) or not isinstance(slot, int) or not 1 <= slot <= 64:
                return "slot", "must be a whole number from 1"
            checks = [_number(options, "battery_mv", 0, 20000),
                      _number(options, "drain_mv_per_s", 0, 10000),
                      _number(options, "bay_count", 1, 64)]
        case _:
            return None
    for key in options:
        if key not in allowed:
            return key, f"unknown option of the {name} driver (options: {', '.join(sorted(allowed))})"
    return next((c for c in checks if c), None)


def check_fleet(name: str, robots: Mapping[str, Mapping[str, Any]], slots: int | None = None
                ) -> tuple[str, str, str] | None:
    """(robot, field, reason) if robots of driver ``name`` conflict (two in one slot), or None."""
    if name != "sim":
        return None
    seen: dict[int, str] = {}
    for robot, options in robots.items():
        slot = options["slot"]
        if slots is not None and slot > slots:
            return robot, "slot", f"the world has {slots} bay slots"
        if slot in seen:
            return robot, "slot", f"slot {slot} is already {seen[slot]}'s"
        seen[slot] = robot
    return None


__all__ = ["Colour", "DRIVERS", "LinkState", "NEEDS_WORLD", "RobotDriver", "check_fleet",
           "check_options", "make_driver"]
