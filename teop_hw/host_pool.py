"""The robot pool and the battery: whether this robot takes new work.

A robot is in the pool while its pool token stands; it leaves once free when an operator
drains it, a task failed on it (``hold``), or its battery is below the threshold (paper
7.2.4: enough for the rest of a job plus the way back, learnt from the largest drain of a
job so far), and rejoins when charged or resumed.
"""

from __future__ import annotations

import asyncio
import contextlib
from typing import Any, Callable

from drivers.base import RobotDriver

from . import protocol as wire
from .events import EventSink
from .model import NodeSpec
from .transport import Transport

FLOOR_MV = 5500.0  # below this a robot cannot drive (the sim's motors stop there too)
BATTERY_POLL_S = 0.25  # how often the battery is read while the host runs
REJOIN_MARGIN_MV = 200.0  # a robot drained for its battery rejoins this far above its threshold


class RobotPool:
    """The pool membership and battery of one robot.

    ``idle()`` says whether the robot is free (no job, no resident agent): only then does it
    leave; ``changed()`` is called after every join or leave (the host beacons)."""

    def __init__(self, transport: Transport, node: NodeSpec, events: EventSink, driver: RobotDriver, *,
                 idle: Callable[[], bool], changed: Callable[[], None]) -> None:
        self.transport = transport
        self.robot = node.id
        self.events = events
        self.driver = driver
        self._idle = idle
        self._changed = changed
        self.in_pool = False
        self.draining: str | None = None  # why the robot leaves the pool after this job
        self.battery_threshold_mv = float(node.battery_threshold_mv or 0.0)
        self.rejoin_mv = float(node.rejoin_mv or 0.0)
        self.max_job_drain_mv = 0.0
        self.last_mv: float | None = None
        self._job_start_mv: float | None = None
        self._token = transport.key(wire.alive_robot(node.id))

    def join(self, reason: str) -> bool:
        """Into the pool (its token declared); False if it was in already."""
        if self.in_pool:
            return False
        self.in_pool = True
        self.transport.declare_token(self._token)
        self.events.emit("robot_joined", robot=self.robot, reason=reason)
        self._changed()  # accepting now: agents stop passing this robot by
        return True

    def leave(self, reason: str) -> None:
        if not self.in_pool:
            return
        self.in_pool = False
        self.transport.undeclare_token(self._token)
        self.events.emit("robot_left", robot=self.robot, reason=reason)
        self._changed()

    def threshold_mv(self) -> float:
        """Below this a robot does not start a job: the configured threshold, or the floor
        plus the largest drain of a job so far with a margin, whichever is higher."""
        learnt = FLOOR_MV + 1.25 * self.max_job_drain_mv if self.max_job_drain_mv else 0.0
        return max(self.battery_threshold_mv, learnt)

    def battery_low(self) -> bool:
        mv = self.driver.battery_reading_mv()
        if mv is None:
            mv = self.last_mv
        return mv is not None and bool(self.threshold_mv()) and mv < self.threshold_mv()

    def maybe_leave(self) -> None:
        """Leave the pool once the robot is free (its job finished, back in the bay)."""
        if not (self.in_pool and self._idle()):
            return
        if self.draining is None and self.battery_low():
            self.draining = "battery"
        if self.draining:
            self.leave(self.draining)

    def job_started(self, mv: float) -> None:
        self._job_start_mv = mv

    def job_ended(self) -> None:
        """A job ended here: its drain teaches the threshold."""
        if self._job_start_mv is None:
            return
        mv = self.driver.battery_reading_mv()
        if mv is not None:
            self.max_job_drain_mv = max(self.max_job_drain_mv, self._job_start_mv - mv)
        self._job_start_mv = None

    def condition(self) -> dict[str, Any]:
        """How the robot is, as its lease tells the distributor (for the operator's status)."""
        mv = self.driver.battery_reading_mv()
        link = ""
        with contextlib.suppress(Exception):  # a driver bug must not stop the lease
            link = str(self.driver.link_state())
        return {"out": self.draining or ("" if self.in_pool else "not in the pool"), "link": link,
                "battery_mv": self.last_mv if mv is None else float(mv),
                "threshold_mv": self.threshold_mv() or None}

    async def watch(self, rejoin: Callable[[], None], tick: Callable[[], None]) -> None:
        """Read the battery while the host runs: ``tick()`` after each reading that came,
        ``rejoin()`` once a robot drained for its battery is charged."""
        while True:
            await asyncio.sleep(BATTERY_POLL_S)
            try:
                self.last_mv = float(await self.driver.battery_mv())
            except Exception:  # a flaky reading is retried; the task path reports real failures
                continue
            tick()
            if self.in_pool:
                self.maybe_leave()
            elif self.draining == "battery":
                if self.last_mv >= max(self.rejoin_mv, self.threshold_mv() + REJOIN_MARGIN_MV):
                    self.draining = None
                    rejoin()


__all__ = ["FLOOR_MV", "RobotPool"]
