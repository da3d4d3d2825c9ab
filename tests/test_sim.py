"""The pymunk warehouse: behaviours converge, items travel, runs repeat, breaches are caught."""

from __future__ import annotations

import asyncio

import pytest

from drivers.base import Colour
from sim_backend.layout import LAYOUTS, inside, paper_testbed
from sim_backend.render import render_png, render_text
from sim_backend.robot import SimRobot
from sim_backend.world import ROBOT_LENGTH_CM, World
from teop_hw.checker import check_records
from teop_hw.config import load_site, restrict_robots
from teop_hw.programs import parse_program, run_program
from teop_hw.runner import run_site

from .conftest import CONFIGS, kinds


@pytest.fixture
def site():
    return load_site(CONFIGS / "paper-warehouse.toml")


async def _run(world: World, robot: SimRobot, program, **kw) -> None:
    steps, sub, reason = parse_program(program)
    assert steps, (sub, reason)
    loop = asyncio.ensure_future(world.run(0.0))  # as fast as the machine goes
    try:
        await run_program(steps, robot, duration_s=1.0, time_scale=1.0, params=robot.options, **kw)
    finally:
        loop.cancel()


async def _robot(world: World, name="R1", slot=4, **options) -> SimRobot:
    robot = SimRobot(name, {"slot": slot, **options}, world)
    await robot.connect()
    return robot


async def test_line_following_converges_and_stops_at_the_marker():
    world = World(paper_testbed(), seed=1)
    robot = await _robot(world)
    world.place("R1", 205.0, 112.0, 80.0)  # 5 cm off the line and 10 degrees askew
    await _run(world, robot, [{"op": "follow_line", "until": "green", "speed_pct": 40}])
    x, y, heading = world.robots["R1"].pose
    assert abs(x - 200.0) < 1.5, x
    assert abs(heading - 90.0) < 8.0, heading
    assert world.floor_colour("R1") is Colour.GREEN
    assert 225 < y < 236  # stopped on the marker, not past it


@pytest.mark.parametrize("target", [12.0, 20.0, 35.0])
async def test_wall_approach_stops_within_2_cm_of_its_set_distance(target):
    world = World(paper_testbed(), seed=2)
    robot = await _robot(world, slot=2)
    await _run(world, robot, [{"op": "drive", "until": "distance", "distance_cm": target,
                               "speed_pct": 80}])
    _, y, _ = world.robots["R1"].pose
    true_gap = 140.0 - 1.0 - (y + ROBOT_LENGTH_CM / 2)  # the wall at y = 140, 1 cm thick
    assert abs(true_gap - target) <= 2.0, true_gap
    assert abs(await robot.distance_cm() - target) <= 2.0


async def test_an_item_gripped_in_the_rack_arrives_in_the_packaging_zone(site):
    world = World(LAYOUTS[site.world.layout](), seed=3, items=1)
    robot = await _robot(world, slot=1, bay_count=1)
    released = []

    async def release(resources):
        released.extend(resources)

    for task in ("T1", "T2", "T3"):
        program = [s.to_json() for s in site.tasks[task].program]
        await _run(world, robot, program, release=release)
        if task == "T2":
            assert world.robots["R1"].item is None and world.zone_of("R1") == ["rack"]
    assert world.items_in_packaging() == 1
    assert world.robots["R1"].item is None and "packaging_zone" in world.zone_of("R1")
    assert released == ["spot_line", "rack"]
    assert not world.breaches


async def test_every_slot_of_the_drive_through_bay_is_as_near_the_exit_as_the_others(site):
    """T1 (slot to the foot of the line) and T5 (bay entrance to the slot) take the same time
    from every slot, each robot parks in its own slot, and no slot lies in a shared zone."""
    layout = LAYOUTS[site.world.layout]()
    program = {t: [s.to_json() for s in site.tasks[t].program] for t in ("T1", "T2", "T3", "T4", "T5")}
    out, back = [], []
    for slot in range(1, len(layout.slots) + 1):
        x, y, _ = layout.slots[slot - 1]
        assert not [z for z, rect in layout.zones.items() if inside(rect, x, y)]
        world = World(layout)
        robot = await _robot(world, slot=slot, bay_count=slot)
        released: list[str] = []

        async def release(resources, released=released):
            released.extend(resources)

        t0 = world.sim_time_s
        await _run(world, robot, program["T1"])
        out.append(world.sim_time_s - t0)
        assert world.zone_of("R1") == ["spot_line"]
        for task in ("T2", "T3", "T4"):
            await _run(world, robot, program[task], release=release)
        assert world.zone_of("R1") == ["bay_lane"]
        t0 = world.sim_time_s
        await _run(world, robot, program["T5"], release=release)
        back.append(world.sim_time_s - t0)
        px, py, heading = world.robots["R1"].pose
        assert abs(px - x) < 4 and abs(py - y) < 4 and abs(heading - 90) < 6, (slot, px, py, heading)
        assert released == ["spot_line", "rack", "packaging_zone", "bay_lane", "bay_corner", "bay_entry"]
        assert world.items_in_packaging() == 1 and not world.breaches
    assert max(out) - min(out) < 0.4, out
    assert max(back) - min(back) < 0.4, back


async def test_the_same_seed_gives_the_same_run(site):
    async def once(seed):
        world = World(LAYOUTS[site.world.layout](), seed=seed, noise=0.8)
        robot = await _robot(world, slot=3)
        await _run(world, robot, [s.to_json() for s in site.tasks["T1"].program])
        return world.tick, world.robots["R1"].pose, world.robots["R1"].battery_mv

    first, again, other = await once(5), await once(5), await once(6)
    assert first == again
    assert other != first


def test_a_planted_overlap_in_a_zone_is_caught():
    world = World(paper_testbed())
    world.add_robot("R1", slot=1)
    world.add_robot("R2", slot=2)
    seen = []
    world.on_breach = seen.append
    world.step()
    assert not world.breaches
    world.place("R1", 185.0, 120.0, 0.0)
    world.place("R2", 220.0, 120.0, 180.0)  # both in spot_line, 35 cm apart: no contact
    world.step()
    assert [b["kind"] for b in world.breaches] == ["zone_shared"]
    assert world.breaches[0]["zone"] == "spot_line" and world.breaches[0]["robots"] == ["R1", "R2"]
    world.place("R2", 195.0, 120.0, 0.0)  # now touching
    world.step()
    assert "collision" in [b["kind"] for b in world.breaches]
    assert seen == world.breaches
    # and the checker turns such records into violations of invariant 6
    records = [{"ts": 1.0, "kind": b["kind"], **{k: v for k, v in b.items() if k != "kind"}}
               for b in world.breaches]
    report = check_records(records)
    assert len(report.violations) == 2 and all("invariant 6" in v for v in report.violations)


async def test_battery_drains_with_motor_use_and_recharges_in_the_bay():
    world = World(paper_testbed(), charge_mv_per_s=50.0)
    robot = await _robot(world, slot=1, battery_mv=7000)
    idle = world.robots["R1"].battery_mv
    await _run(world, robot, [{"op": "drive", "until": "distance", "distance_cm": 30, "speed_pct": 100}])
    moved = world.robots["R1"].battery_mv
    assert moved < idle - 1.0
    world.place("R1", 25.0, 35.0, 90.0)  # back in its slot, motors off
    for _ in range(200):
        world.step()
    assert world.robots["R1"].battery_mv > moved + 50


async def test_renderings_show_the_floor(tmp_path):
    world = World(paper_testbed())
    world.add_robot("R1", slot=1)
    world.add_robot("R2", slot=4)
    text = render_text(world, cols=100)
    assert "1" in text and "2" in text and "#" in text and "g" in text and "r" in text
    png = render_png(world, tmp_path / "floor.png")
    from PIL import Image

    with Image.open(png) as img:
        assert img.size == (1200, 900)
        assert img.getpixel((int(200 * 3), int(900 - 238 * 3))) == (40, 170, 60)  # the green rack


async def test_paper_warehouse_with_two_robots_packs_every_item(site, tmp_path):
    res = await run_site(restrict_robots(site, 2), events_path=tmp_path / "ev.jsonl", time_scale=0.01)
    assert len(res.done) == 4 and not res.failed
    assert res.report.ok, res.report.violations
    assert res.world["items_packed"] == 4 and not res.world["breaches"]
    assert {r["robot"] for r in kinds(res.records, "task_start")} == {"R1", "R2"}
    released = kinds(res.records, "resource_released")
    assert {tuple(r["resources"]) for r in released} == {("spot_line",), ("rack",), ("packaging_zone",),
                                                          ("bay_lane",), ("bay_corner", "bay_entry")}
    layout = LAYOUTS[site.world.layout]()
    for name, robot in res.world["robots"].items():  # every robot parked back in its own slot
        slot = layout.slots[site.nodes[name].robot.options["slot"] - 1]
        assert robot["zones"] == [] and inside(layout.bay, *robot["pose"][:2])
        assert abs(robot["pose"][0] - slot[0]) < 4 and abs(robot["pose"][1] - slot[1]) < 4
