"""Robot drivers behind one interface (:class:`drivers.base.RobotDriver`).

:data:`REGISTRY` is the one place that knows the drivers: each entry names the module and
class (imported only when that driver is picked, so a missing optional package such as
nxt-python or bleak only matters to whoever picks it) and the typed options model that
:func:`check_options` validates at site load. Adding a driver touches this file only.
"""

from __future__ import annotations

import importlib
from dataclasses import dataclass
from typing import Any, Mapping

from .base import Colour, LinkState, RobotDriver
from .options import (
    BleOptions,
    NxtOptions,
    OptionError,
    Options,
    Ros2Options,
    SerialOptions,
    SimOptions,
    TimedOptions,
    WorldOptions,
    parse,
)


@dataclass(frozen=True)
class DriverEntry:
    module: str
    cls: str
    options: type[Options]
    extra: str = ""
    """The pip extra that installs the driver's library (``pip install 'teop-hw[nxt]'``)."""
    in_world: bool = False
    """Its robots always live in the site's simulated world."""


REGISTRY: dict[str, DriverEntry] = {
    "timed": DriverEntry("drivers.timed", "TimedRobot", TimedOptions),
    "sim": DriverEntry("sim_backend.robot", "SimRobot", SimOptions, in_world=True),
    "nxt": DriverEntry("drivers.nxt", "NxtRobot", NxtOptions, extra="nxt"),
    "serial": DriverEntry("drivers.serial_robot", "SerialRobot", SerialOptions),
    "ble": DriverEntry("drivers.ble_robot", "BleRobot", BleOptions, extra="ble"),
    "world": DriverEntry("drivers.world_robot", "WorldRobot", WorldOptions),
    "ros2": DriverEntry("drivers.ros2", "Ros2Robot", Ros2Options, extra="ros2"),
}
DRIVERS = tuple(REGISTRY)
NEEDS_WORLD = frozenset(name for name, e in REGISTRY.items() if e.in_world)
"""Drivers whose robots always live in the site's simulated world."""


def needs_world(name: str, options: Mapping[str, Any] | None) -> bool:
    """Whether a robot of driver ``name`` with ``options`` lives in the simulated world
    (a ``sim`` robot, or a real driver against an emulated device: ``emulate = true``)."""
    entry = REGISTRY.get(name)
    return entry is not None and (entry.in_world or bool((options or {}).get("emulate")))


def make_driver(name: str, robot_id: str, options: Mapping[str, Any] | None = None, *,
                world: Any = None, strict: bool = True) -> RobotDriver:
    """Build the driver called ``name`` for robot ``robot_id``.

    Raises ValueError for an unknown driver or a bad option (``strict=False`` converts
    option strings from a command line); DriverError if the driver's library is missing."""
    entry = REGISTRY.get(name)
    if entry is None:
        raise ValueError(f"unknown driver {name!r} (known: {', '.join(DRIVERS)})")
    opts = parse(entry.options, options, strict=strict)
    if needs_world(name, options) and world is None:
        raise ValueError(f"{name} robots with these options live in a simulated world: the site needs a [world]")
    try:
        module = importlib.import_module(entry.module)
    except ImportError as exc:
        from teop_hw.errors import DriverError

        hint = f": pip install 'teop-hw[{entry.extra}]'" if entry.extra else ""
        raise DriverError(robot_id, f"the {name} driver needs {exc.name}{hint}") from exc
    cls = getattr(module, entry.cls)
    if entry.in_world:
        return cls(robot_id, dict(options or {}), world)
    if name == "timed":
        return cls(robot_id, options)
    return cls(robot_id, opts, world=world)


def check_options(name: str, options: Mapping[str, Any]) -> tuple[str, str] | None:
    """(field, reason) of the first bad option of driver ``name``, or None."""
    entry = REGISTRY.get(name)
    if entry is None:
        return None
    try:
        parse(entry.options, options)
    except OptionError as exc:
        return exc.field, exc.reason
    return None


def check_fleet(name: str, robots: Mapping[str, Mapping[str, Any]], slots: int | None = None
                ) -> tuple[str, str, str] | None:
    """(robot, field, reason) if robots of driver ``name`` in the world conflict (two in one
    slot, a slot the world lacks), or None."""
    seen: dict[int, str] = {}
    for robot, options in robots.items():
        if not needs_world(name, options) or "slot" not in options:
            continue
        slot = options["slot"]
        if slots is not None and slot > slots:
            return robot, "slot", f"the world has {slots} bay slots"
        if slot in seen:
            return robot, "slot", f"slot {slot} is already {seen[slot]}'s"
        seen[slot] = robot
    return None


__all__ = ["Colour", "DRIVERS", "DriverEntry", "LinkState", "NEEDS_WORLD", "REGISTRY", "RobotDriver",
           "check_fleet", "check_options", "make_driver", "needs_world"]
