"""The composition root of the robot drivers: builds a site's robot from its driver name and
options, injecting the emulated device an ``emulate = true`` robot runs against.

It sits above both ``drivers`` (which never import their emulators) and ``sim_backend``
(the emulators, written from the devices' firmware): the way bleak takes a ``backend=``, a
driver here takes an ``emulator`` (and the BLE driver bleak's emulated back ends). The
emulator modules are imported by name only when an emulated robot is built, because the
BLE emulator needs bleak, an optional dependency.
"""

from __future__ import annotations

import importlib
from typing import Any, Mapping

import drivers
from drivers import RobotDriver, needs_world
from drivers.options import parse
from sim_backend.robot import SimRobot

from .errors import DriverError

EMULATORS: dict[str, tuple[str, str, dict[str, str]]] = {
    "nxt": ("sim_backend.nxt_brick", "start_world_brick", {}),
    "serial": ("sim_backend.serial_robot", "start_world_serial_robot", {}),
    "ble": ("sim_backend.ble_robot", "start_world_ble_robot",
            {"backend": "EmulatedBleakClient", "scanner_backend": "EmulatedBleakScanner"}),
}
"""Driver name -> (emulator module, its starter, the driver's library back ends it supplies)."""


def make_driver(name: str, robot_id: str, options: Mapping[str, Any] | None = None, *,
                world: Any = None, strict: bool = True) -> RobotDriver:
    """Build robot ``robot_id``'s driver ``name`` (see :func:`drivers.make_driver`): a ``sim``
    robot in ``world``, or a real driver, against its emulated device if ``emulate = true``."""
    entry = drivers.REGISTRY.get(name)
    if entry is None or not needs_world(name, options) or world is None:
        return drivers.make_driver(name, robot_id, options, world=world, strict=strict)
    if entry.in_world:
        parse(entry.options, options, strict=strict)
        return SimRobot(robot_id, dict(options or {}), world)
    where = EMULATORS.get(name)
    if where is None:  # the driver's own error: it has no emulated device
        return drivers.make_driver(name, robot_id, options, world=world, strict=strict)
    module_name, starter, backends = where
    try:
        module = importlib.import_module(module_name)
    except ImportError as exc:
        hint = f": pip install 'teop-hw[{entry.extra}]'" if entry.extra else ""
        raise DriverError(robot_id, f"the emulated {name} robot needs {exc.name}{hint}") from exc
    return drivers.make_driver(name, robot_id, options, world=world, strict=strict,
                               emulator=getattr(module, starter),
                               **{arg: getattr(module, cls) for arg, cls in backends.items()})
