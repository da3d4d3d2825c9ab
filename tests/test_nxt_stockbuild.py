"""The stock NXT 2.0 build (the driver's defaults: one colour sensor, no light sensors) on the
emulated brick in the pymunk world: it follows a line's edge with its colour sensor."""

from __future__ import annotations

import asyncio

import pytest

from drivers.base import Colour
from sim_backend.layout import paper_testbed
from sim_backend.world import World
from teop_hw import behaviours
from teop_hw.errors import UnsupportedError
from teop_hw.robotfactory import make_driver


@pytest.mark.parametrize("x, heading", [(200.0, 90.0), (198.0, 85.0)])
async def test_the_colour_sensor_alone_follows_a_straight_line_to_its_marker(x, heading):
    world = World(paper_testbed(), seed=1)
    runner = asyncio.ensure_future(world.run(0.1))
    robot = make_driver("nxt", "R1", {"emulate": True, "slot": 1, "call_timeout_s": 1.0}, world=world)
    await robot.connect()
    try:
        with pytest.raises(UnsupportedError):
            await robot.line_reflect_pct()  # the stock build has no light sensors
        world.place("R1", x, 105.0, heading)  # on (or 2 cm left of) the line to the rack, x = 200
        await behaviours.follow_line(robot, colour=Colour.GREEN, speed_pct=40, timeout_s=30)
        px, py, ph = world.robots["R1"].pose
        assert world.floor_colour("R1") is Colour.GREEN
        assert abs(px - 200.0) < 3.0 and abs(ph - 90.0) < 15.0, (px, py, ph)  # along the line, not off it
    finally:
        await robot.close()
        runner.cancel()
