"""The robot's link as the operator sees it: one line describing the robot reached, and
news of each loss and recovery of the link (logged, and said by ``teop host``)."""

from __future__ import annotations

import asyncio
import contextlib
import time
from typing import Any, Callable

from drivers.base import LinkState, RobotDriver

from .agent import MobileAgent
from .events import EventSink

LINK_POLL_S = 0.2  # how often a host looks at its driver's link (a cheap read, no I/O)


class RobotLink:
    """Watches one robot's link. ``resident()`` names the agent on the robot (the news says
    which job and task the loss hit); ``changed()`` after every change (the host beacons)."""

    def __init__(self, driver: RobotDriver, robot: str, events: EventSink, *,
                 resident: Callable[[], MobileAgent | None], changed: Callable[[], None]) -> None:
        self.driver = driver
        self.robot = robot
        self.events = events
        self._resident = resident
        self._changed = changed
        self.say: Callable[[str], None] | None = None  # `teop host` prints link news with it

    def up(self) -> bool:
        """The robot answers (a lost or closed link takes no task until it is back)."""
        try:
            return self.driver.link_state() in (LinkState.OK, LinkState.DEGRADED)
        except Exception:
            return False

    async def describe(self) -> str:
        """One line for the operator: the device this robot's driver reached, its name,
        firmware and battery."""
        info: dict[str, Any] = {}
        with contextlib.suppress(Exception):  # a robot that cannot say is still hosted
            info = dict(await self.driver.info())
        device = str(info.get("link") or "")
        find = getattr(self.driver, "_device", None)
        if not device and callable(find):
            device = str(find())
        mv = self.driver.battery_reading_mv()
        if mv is None:
            with contextlib.suppress(Exception):
                mv = float(await self.driver.battery_mv())
        parts = [f"{k} {info[k]}" for k in ("name", "firmware", "address") if info.get(k) not in (None, "")]
        parts.append(f"battery {mv:.0f} mV" if mv is not None else "battery unknown")
        return (f"{self.robot}: {info.get('driver') or type(self.driver).__name__} robot"
                + (f" on {device}" if device else "") + ": " + ", ".join(parts))

    async def watch(self) -> None:
        """Log (``link_lost`` / ``link_restored``) and say each loss and recovery of the
        robot's link; the driver reconnects by itself, this only tells."""
        seen, lost_at = self.driver.link_state(), time.monotonic()
        while True:
            await asyncio.sleep(LINK_POLL_S)
            now = self.driver.link_state()
            if now == seen or now == LinkState.DISCONNECTED:  # disconnected: closing, not a fault
                seen = now
                continue
            res = self._resident()
            where = {"job": res.job, "task": res.tasks[0].task} if res is not None and res.tasks else {}
            if now == LinkState.LOST:
                lost_at = time.monotonic()
                reason = str(getattr(self.driver, "link_reason", "") or "the robot stopped answering")
                self.events.emit("link_lost", robot=self.robot, reason=reason, **where)
                wait = getattr(getattr(self.driver, "opts", None), "link_timeout_s", None)
                self._tell(f"{self.robot}: link to the robot lost ({reason}); reconnecting"
                           + (f"; a task under way fails if it is not back within {wait:g} s" if wait else ""))
            elif seen == LinkState.LOST:
                down = time.monotonic() - lost_at
                mv = self.driver.battery_reading_mv()
                self.events.emit("link_restored", robot=self.robot, down_s=round(down, 3), **where)
                self._tell(f"{self.robot}: link to the robot restored after {down:.1f} s"
                           + (f" (battery {mv:.0f} mV)" if mv is not None else ""))
            seen = now
            self._changed()  # whether it takes work changed with its link

    def _tell(self, text: str) -> None:
        if self.say is not None:
            self.say(text)


__all__ = ["LINK_POLL_S", "RobotLink"]
