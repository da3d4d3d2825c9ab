"""The driver interface: the one way a host talks to a robot, real or simulated.

Every method is async. Blocking libraries (nxt-python, pyserial) must keep their calls off
the event loop (a worker thread per robot); that is the driver's job, not the caller's.

Required of every driver: :meth:`connect`, :meth:`close`, :meth:`battery_mv`,
:meth:`link_state`. Everything else is an optional capability: the default raises
:class:`~teop_hw.errors.UnsupportedError`, so a new backend is not broken by features it
lacks, and a program that needs a missing capability fails with the robot's id.
"""

from __future__ import annotations

import abc
import asyncio
import enum
from typing import Any, Mapping

from teop_hw.errors import UnsupportedError


class LinkState(enum.StrEnum):
    """Health of the link between the host and its robot."""

    DISCONNECTED = "disconnected"
    """Not connected (before :meth:`RobotDriver.connect` or after :meth:`close`)."""
    OK = "ok"
    """Connected and answering."""
    DEGRADED = "degraded"
    """Connected, but answers are slow or some sensors fail."""
    LOST = "lost"
    """Was connected; the robot stopped answering."""


class Colour(enum.StrEnum):
    """What the floor-facing colour sensor reports (the markers of the paper's test bed)."""

    NONE = "none"
    BLACK = "black"
    WHITE = "white"
    RED = "red"
    GREEN = "green"
    BLUE = "blue"
    YELLOW = "yellow"


class RobotDriver(abc.ABC):
    """A robot as the host sees it. ``robot_id`` names it in errors and events."""

    own_clock = False
    """True when the robot lives on a simulated clock: program durations are then given to
    it unscaled (the simulation applies the time scale itself)."""

    control_period_s = 0.05
    """Period of the host's closed-loop behaviours (line and wall following)."""

    wheel_diameter_cm = 5.6
    track_cm = 11.0
    bumper_cm = 0.0
    """``goto`` waits while the range ahead is under this (0: no bumper)."""

    def __init__(self, robot_id: str) -> None:
        self.robot_id = robot_id

    # -- required ------------------------------------------------------------------------
    @abc.abstractmethod
    async def connect(self) -> None:
        """Open the link; raise DriverError if the robot does not answer."""

    @abc.abstractmethod
    async def close(self) -> None:
        """Stop the motors and close the link. Safe to call twice."""

    @abc.abstractmethod
    async def battery_mv(self) -> int:
        """Battery voltage in millivolts."""

    def battery_reading_mv(self) -> float | None:
        """The last battery reading without I/O (None where only :meth:`battery_mv` knows)."""
        return None

    @abc.abstractmethod
    def link_state(self) -> LinkState:
        """Current link health (cheap, no I/O)."""

    # -- optional capabilities -----------------------------------------------------------
    def _unsupported(self, what: str) -> UnsupportedError:
        return UnsupportedError(self.robot_id, f"driver {type(self).__name__} cannot {what}")

    async def info(self) -> Mapping[str, Any]:
        """Name, firmware and the like, for ``teop robot check``."""
        return {"driver": type(self).__name__}

    async def set_wheel_speeds(self, left_pct: float, right_pct: float) -> None:
        """Differential drive: each wheel's speed in percent of full speed (-100..100)."""
        raise self._unsupported("drive its wheels")

    async def stop(self) -> None:
        """Stop every motor."""
        await self.set_wheel_speeds(0.0, 0.0)

    async def set_claw(self, *, open_claw: bool) -> None:
        """Open or close the claw."""
        raise self._unsupported("move a claw")

    async def distance_cm(self) -> float:
        """Ultrasonic range ahead, in centimetres (255 when nothing is in range)."""
        raise self._unsupported("measure distance")

    async def side_distance_cm(self, side: str) -> float:
        """Range to the ``"left"`` or ``"right"`` (a side-mounted ultrasonic, for wall following)."""
        raise self._unsupported(f"measure distance to the {side}")

    async def wheel_odometry_deg(self) -> tuple[float, float]:
        """Accumulated rotation of the left and right wheel motors (tachometers), in degrees."""
        raise self._unsupported("count wheel rotations")

    async def floor_pose(self) -> tuple[float, float, float]:
        """Where the robot is on the site's floor: x, y (cm) and heading (deg, 0 = +x, anticlockwise)."""
        raise self._unsupported("know its pose on the floor")

    async def control_tick(self) -> None:
        """Wait for the next control period (a simulated robot waits for its world's tick)."""
        await asyncio.sleep(self.control_period_s)

    def speed_factor(self) -> float:
        """What a program's 100 % is multiplied by on this robot right now (1: as written)."""
        return 1.0

    def loop_rate_hz(self) -> float:
        """Median rate the closed loops ran at so far (0 where nobody measured it)."""
        return 0.0

    async def floor_colour(self) -> Colour:
        """The colour under the floor-facing colour sensor."""
        raise self._unsupported("see colours")

    async def line_reflect_pct(self) -> tuple[float, float]:
        """Reflected light of the left and right line sensors, 0 (black) .. 100 (white)."""
        raise self._unsupported("see lines")

    async def touch_pressed(self) -> bool:
        """Whether the touch sensor is pressed."""
        raise self._unsupported("feel touch")

    async def compute(self, op: str, args: Mapping[str, Any], seconds: float) -> None:
        """A soft compute task of the paper's emulation (sort, merge, ...), lasting ``seconds``."""
        raise self._unsupported(f"compute {op!r}")

    async def hold(self, seconds: float) -> None:
        """Stand still for ``seconds``."""
        if seconds > 0:
            await asyncio.sleep(seconds)
