"""The ``timed`` robot: performs the paper's emulation tasks (Section 7.1) on real data.

Each compute step really sorts, merges, adds, subtracts or divides the node's data, then
pads to the share of the task's nominal duration it was given, so a task lasts what the
site says (times the time scale). Used for emulation runs, benchmarks and tests.
"""

from __future__ import annotations

import asyncio
import heapq
import random
import time
from collections import deque
from typing import Any, Mapping

from teop_hw.errors import DriverError

from .base import LinkState, RobotDriver


class TimedRobot(RobotDriver):
    """Options: ``data_size`` (elements, default 2000), ``seed``, ``battery_mv`` (fixed),
    ``fail_op`` (an op that always fails: fault injection for drills and tests)."""

    def __init__(self, robot_id: str, options: Mapping[str, Any] | None = None) -> None:
        super().__init__(robot_id)
        options = dict(options or {})
        self._size = int(options.get("data_size", 2000))
        self._seed = options.get("seed", robot_id)
        self._battery_mv = int(options.get("battery_mv", 8000))
        self._fail_op = options.get("fail_op")
        self._data: list[float] = []
        self._link = LinkState.DISCONNECTED
        self.ops_done: deque[str] = deque(maxlen=1000)  # the latest ops (a robot runs for months)

    async def connect(self) -> None:
        rng = random.Random(str(self._seed))
        self._data = [rng.uniform(-1000, 1000) for _ in range(self._size)]
        self._link = LinkState.OK

    async def close(self) -> None:
        self._link = LinkState.DISCONNECTED

    async def battery_mv(self) -> int:
        return self._battery_mv

    def link_state(self) -> LinkState:
        return self._link

    async def info(self) -> Mapping[str, Any]:
        return {"driver": "timed", "data_size": self._size, "firmware": "emulated"}

    @property
    def data(self) -> list[float]:
        return list(self._data)

    async def compute(self, op: str, args: Mapping[str, Any], seconds: float) -> None:
        if self._link is not LinkState.OK:
            raise DriverError(self.robot_id, "not connected")
        if op == self._fail_op:
            raise DriverError(self.robot_id, f"injected fault in {op!r}")
        started = time.monotonic()
        # Sorting a few thousand floats takes ~1 ms; a thread keeps even that off the loop.
        self._data = await asyncio.to_thread(_apply, op, args, self._data)
        self.ops_done.append(op)
        await self.hold(seconds - (time.monotonic() - started))


def _apply(op: str, args: Mapping[str, Any], data: list[float]) -> list[float]:
    if op == "sort":
        return sorted(data)
    if op == "merge":
        half = len(data) // 2
        return list(heapq.merge(sorted(data[:half]), sorted(data[half:])))
    if op == "add":
        v = float(args.get("value", 1))
        return [x + v for x in data]
    if op == "sub":
        v = float(args.get("value", 1))
        return [x - v for x in data]
    if op == "div":
        v = float(args.get("value", 2))
        return [x / v for x in data]
    raise ValueError(f"unknown compute op {op!r}")
