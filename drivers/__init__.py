"""Robot drivers behind one interface (:class:`drivers.base.RobotDriver`).

:func:`make_driver` is the one place that picks a driver by name; each backend is imported
inside its own branch, so a missing optional package only matters to whoever picks it.
"""

from __future__ import annotations

from typing import Any, Mapping

from .base import Colour, LinkState, RobotDriver

DRIVERS = ("timed",)


def make_driver(name: str, robot_id: str, options: Mapping[str, Any] | None = None) -> RobotDriver:
    """Build the driver called ``name`` for robot ``robot_id``."""
    match name:
        case "timed":
            from .timed import TimedRobot

            return TimedRobot(robot_id, options)
        case _:
            raise ValueError(f"unknown driver {name!r} (known: {', '.join(DRIVERS)})")


__all__ = ["Colour", "DRIVERS", "LinkState", "RobotDriver", "make_driver"]
