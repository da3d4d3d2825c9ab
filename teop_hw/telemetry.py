"""Robot telemetry for attached consoles: battery, threshold, driver, link and pose of the robots
this process hosts, put on ``telemetry/robots`` (never logged; a console shows it live)."""

from __future__ import annotations

import asyncio
import contextlib
from typing import Any, Callable, Iterable

from . import protocol as wire
from .errors import TeopError

Record = dict[str, Any]
TELEMETRY_PERIOD_S = 0.2


def robot_telemetry(hosts: Iterable[Any], world: Any = None) -> Record:
    """Battery, threshold, driver, link and pose of the robots of in-process hosts."""
    robots: dict[str, Record] = {}
    for host in hosts:
        driver = getattr(host, "driver", None)
        if driver is None:
            continue
        t: Record = {"driver": type(driver).__name__}
        with contextlib.suppress(Exception):
            mv = driver.battery_reading_mv()
            t["battery_mv"] = None if mv is None else round(float(mv))
        with contextlib.suppress(Exception):
            t["threshold_mv"] = round(float(host.threshold_mv())) or None
        with contextlib.suppress(Exception):
            t["link"] = str(getattr(driver.link_state(), "value", driver.link_state()))
        robots[host.node_id] = t
    out: Record = {"robots": robots}
    if world is not None:
        for rid, body in world.robots.items():
            t = robots.setdefault(rid, {})
            x, y, h = body.pose
            t["pose"] = [round(x, 1), round(y, 1), round(h, 1)]
            t["battery_mv"] = round(body.battery_mv)
            t["carrying"] = body.item is not None
        out["sim_time_s"] = round(world.sim_time_s, 2)
        out["items_packed"] = world.items_in_packaging()
    return out


async def publish_telemetry(transport: Any, hosts: Callable[[], Iterable[Any]], world: Any = None,
                            period_s: float = TELEMETRY_PERIOD_S) -> None:
    """Put :func:`robot_telemetry` on ``telemetry/robots`` every ``period_s`` until cancelled."""
    key = transport.key(wire.TELEMETRY_ROBOTS)
    while True:
        with contextlib.suppress(TeopError):
            transport.publish(key, wire.encode(robot_telemetry(hosts(), world)))
        await asyncio.sleep(period_s)
