"""Robot drivers behind one interface (:class:`drivers.base.RobotDriver`).

:data:`REGISTRY` is the one place that knows the drivers: each entry names the module and
class (imported only when that driver is picked, so a missing optional package such as
nxt-python or bleak only matters to whoever picks it) and the typed options model that
:func:`check_options` validates at site load. Adding a driver touches this file only (and,
for one with an emulated device, ``teop_hw.robotfactory``, which injects the emulator:
drivers never import ``sim_backend``).
"""

from __future__ import annotations

import importlib
from dataclasses import dataclass
from typing import Any, Mapping

from teop_hw.errors import DriverError

from .base import Colour, LinkState, RobotDriver
from .link import Emulator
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
    # where the sim robot's class is (for config's capability check); teop_hw.robotfactory builds it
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
                world: Any = None, strict: bool = True, emulator: Emulator | None = None,
                **backends: Any) -> RobotDriver:
    """Build the driver called ``name`` for robot ``robot_id``.

    ``emulator`` starts the emulated device of an ``emulate = true`` robot and ``backends``
    are the driver's library back ends (bleak's ``backend``/``scanner_backend``): both are
    injected by ``teop_hw.robotfactory``, which also builds the in-world ``sim`` robots.
    Raises ValueError for an unknown driver or a bad option (``strict=False`` converts
    option strings from a command line); DriverError if the driver's library is missing."""
    entry = REGISTRY.get(name)
    if entry is None:
        raise ValueError(f"unknown driver {name!r} (known: {', '.join(DRIVERS)})")
    opts = parse(entry.options, options, strict=strict)
    if needs_world(name, options) and world is None:
        raise ValueError(f"{name} robots with these options live in a simulated world: the site needs a [world]")
    if entry.in_world:
        raise ValueError(f"{name} robots are built by teop_hw.robotfactory.make_driver (they live in its world)")
    try:
        module = importlib.import_module(entry.module)
    except ImportError as exc:
        hint = f": pip install 'teop-hw[{entry.extra}]'" if entry.extra else ""
        raise DriverError(robot_id, f"the {name} driver needs {exc.name}{hint}") from exc
    cls = getattr(module, entry.cls)
    if name == "timed":
        return cls(robot_id, options)
    if emulator is not None:
        return cls(robot_id, opts, world=world, emulator=emulator, **backends)
    return cls(robot_id, opts, world=world, **backends)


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
