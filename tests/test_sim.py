"""The pymunk warehouse: behaviours converge, items travel, runs repeat, breaches are caught."""

from __future__ import annotations

import asyncio
import math

import pytest

from drivers.base import Colour
from sim_backend.emulated_site import BUILDS
from sim_backend.layout import LAYOUTS, inside, paper_testbed
from sim_backend.render import render_png, render_text
from sim_backend.robot import SimRobot
from sim_backend.world import ROBOT_LENGTH_CM, ROBOT_WIDTH_CM, World
from teop_hw.checker import check_records
from teop_hw.config import load_site, read_toml, restrict_robots, site_from_dict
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


HANDOFF_CLEAR_CM = 3.0  # a robot stopped dead after a release and the next one waiting never nearer

WAREHOUSES = ("demo.toml", "scenario-fig7.toml", "scenario-fig8.toml", "lab-nxt.toml")


@pytest.mark.parametrize("config", WAREHOUSES)
def test_every_shipped_warehouse_is_the_paper_warehouse_floor_and_tasks(site, config):
    """One warehouse everywhere: the demo, the Fig. 7/8 scenarios and the NXT lab (whose floor
    is built as the simulated one) run T1..T5 of configs/paper-warehouse.toml on its floor."""
    other = load_site(CONFIGS / config)
    if other.world is not None:
        assert other.world.layout == site.world.layout == "drive-through"
    for tid in ("T1", "T2", "T3", "T4", "T5"):
        assert other.tasks[tid] == site.tasks[tid], tid
    assert {r: site.resources[r] for r in other.resources if r in site.resources} == dict(site.resources)
    layout = LAYOUTS[site.world.layout]()
    for node in other.robot_nodes:  # robot k parks in slot k: T5 counts k column markers
        assert node.robot is not None
        slot = node.robot.options.get("slot", node.robot.options["bay_count"])
        assert node.robot.options["bay_count"] == slot and 1 <= slot <= len(layout.slots)


async def test_the_fig7_detour_goes_north_of_the_rack_and_back_to_the_item():
    """T2A of Fig. 7 starts and ends at the rack spot: it drives into the drive-through floor's
    detour zone and nowhere else but the rack, and T3 then grips the item as usual."""
    fig7 = load_site(CONFIGS / "scenario-fig7.toml")
    world = World(LAYOUTS[fig7.world.layout](), seed=7, items=1)
    robot = await _robot(world, slot=1, bay_count=1)
    program = {t: [s.to_json() for s in fig7.tasks[t].program] for t in ("T1", "T2", "T2A", "T3")}

    async def release(resources):
        pass

    for task in ("T1", "T2"):
        await _run(world, robot, program[task], release=release)
    start = world.robots["R1"].pose
    zones: set[str] = set()
    world.step_hooks.append(lambda: zones.update(world.zone_of("R1")))
    await _run(world, robot, program["T2A"], release=release)
    world.step_hooks.clear()
    assert zones == {"rack", "detour"} == set(fig7.tasks["T2A"].resources), zones
    end = world.robots["R1"].pose
    assert abs(end[0] - start[0]) < 2 and abs(end[1] - start[1]) < 2 and abs(end[2] - start[2]) < 4
    await _run(world, robot, program["T3"], release=release)
    assert world.items_in_packaging() == 1 and not world.breaches


@pytest.mark.slow
async def test_the_nxt_labs_sim_twin_runs_its_jobs_on_emulated_bricks(tmp_path):
    """configs/lab-nxt.toml with a [world] of its floor and its bricks emulated (slot k for
    robot k): its own programs, speeds and speed_scale finish a job clean. One brick: a pipeline
    of four runs the same tasks in tests/test_drivers_warehouse.py (a brick starved of CPU loses
    its line, so the twin stays small)."""
    data = read_toml(CONFIGS / "lab-nxt.toml")
    data["world"] = {"layout": "drive-through", "seed": 3, "items": 1}
    for node in data["nodes"]:
        if node.get("driver") == "nxt":
            opts = node["options"]
            node["options"] = {"emulate": True, "slot": opts["bay_count"], "latency_ms": 30.0,
                               "bay_count": opts["bay_count"], "speed_scale": opts["speed_scale"],
                               **BUILDS["nxt"]}  # the sensing the programs are tuned for
    data["jobs"] = [{"id": "order", "count": 1, "sequences": [["T1", "T2", "T3", "T4", "T5"]]}]
    twin = restrict_robots(site_from_dict(data, "<lab-nxt twin>"), 1)
    assert {n.robot.driver for n in twin.robot_nodes if n.robot} == {"nxt"}
    res = await run_site(twin, events_path=tmp_path / "lab.jsonl", time_scale=0.2, timeout_s=300)
    assert res.done == res.jobs and not res.failed, res.failed
    assert res.report.ok, res.report.violations
    assert res.world["items_packed"] == 1 and res.world["breaches"] == []
    slot = LAYOUTS["drive-through"]().slots[0]
    x, y, _ = res.world["robots"]["R1"]["pose"]
    assert abs(x - slot[0]) < 4 and abs(y - slot[1]) < 4  # parked back in slot 1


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


def _footprint_gap_cm(a: tuple[float, float, float], b: tuple[float, float, float]) -> float:
    """The shortest distance between two robots' bodies at poses ``a`` and ``b`` (0 if they touch)."""
    import pymunk  # the world's own physics library measures the gap between the two boxes

    space = pymunk.Space()
    shapes = []
    for x, y, heading in (a, b):
        body = pymunk.Body(body_type=pymunk.Body.KINEMATIC)
        body.position, body.angle = (x, y), math.radians(heading)
        shape = pymunk.Poly.create_box(body, (ROBOT_LENGTH_CM, ROBOT_WIDTH_CM))
        space.add(body, shape)
        shapes.append(shape)
    a_box, b_box = shapes
    corners = [[s.body.local_to_world(v) for v in s.get_vertices()] for s in shapes]
    for box, other in ((a_box, corners[1]), (b_box, corners[0])):  # an edge through the other box: they overlap
        if any(box.segment_query(p, q, 0.0) is not None for p, q in zip(other, other[1:] + other[:1])):
            return 0.0
    return max(0.0, min([b_box.point_query(v).distance for v in corners[0]]
                        + [a_box.point_query(v).distance for v in corners[1]]))


async def test_a_robot_that_stops_dead_at_any_release_stands_clear_of_the_next_robot(site):
    """The hand-off rule's physical half: when a task releases a hand-off zone, the robot has
    driven far enough off the spot that, stopped dead right there (its host killed or frozen,
    its battery flat), it does not touch the next robot, which drives into the zone and stops
    where the previous task ends. Measured on the real programs in the real world, for every
    hand-off of the loop and every slot."""
    layout = LAYOUTS[site.world.layout]()
    tasks = ("T1", "T2", "T3", "T4", "T5")
    program = {t: [s.to_json() for s in site.tasks[t].program] for t in tasks}
    gaps: dict[str, float] = {}
    for slot in range(1, len(layout.slots) + 1):
        world = World(layout, items=1)
        robot = await _robot(world, slot=slot, bay_count=slot)
        waits: dict[str, tuple[float, float, float]] = {}  # zone -> where a robot waits in it
        dead: dict[str, tuple[float, float, float]] = {}  # zone -> where the releasing robot stood

        async def release(resources, dead=dead, world=world):
            for zone in resources:
                dead[zone] = world.robots["R1"].pose

        for task in tasks:
            await _run(world, robot, program[task], release=release)
            for zone in world.zone_of("R1"):
                if zone in layout.handoff_zones:
                    waits[zone] = world.robots["R1"].pose
        assert set(waits) == set(layout.handoff_zones) == set(dead) & set(layout.handoff_zones), (waits, dead)
        for zone, pose in waits.items():
            gap = _footprint_gap_cm(pose, dead[zone])
            gaps[zone] = min(gap, gaps.get(zone, gap))
    short = {z: round(g, 1) for z, g in gaps.items() if g < HANDOFF_CLEAR_CM}
    assert not short, f"released with less than {HANDOFF_CLEAR_CM} cm to the next robot: {short} (all: {gaps})"
