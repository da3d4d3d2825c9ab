"""The pymunk world: differential-drive robots with claws and sensors on the test-bed floor.

Fixed physics step (``physics_hz``, 100 by default). The world advances on its own asyncio
task, paced so that ``time_scale`` real seconds pass per simulated second (0.1: ten times
faster than real time). Drivers wait for control ticks (every ``control_every`` physics
steps), so a closed-loop behaviour sees exactly one sensor sample per tick and a run with
the same seed and the same commands is the same run.

Physical safety is checked on every step: robots touching each other (contacts) and two
robot centres inside one zone (poses) are breaches, reported through ``on_breach``.
"""

from __future__ import annotations

import asyncio
import math
import random
import time
from dataclasses import dataclass, field
from typing import Any, Callable

import pymunk

from drivers.base import Colour

from .layout import REFLECT, Layout, floor_colour, inside

ROBOT_CAT, WALL_CAT, ITEM_CAT = 0b001, 0b010, 0b100
ROBOT_LENGTH_CM, ROBOT_WIDTH_CM = 16.0, 12.0
WHEEL_DIAMETER_CM, TRACK_CM = 5.6, 11.0
MAX_SPEED_CM_S = 30.0  # at 100 % and a nominal battery
NOMINAL_MV = 8000.0
US_MAX_CM = 255.0
CLAW_REACH_CM = 11.0
HOLD_MAX_S = 0.05  # longest real-time wait of the world, per step, for an emulated device's host
HOLD_SPIN_S, HOLD_POLL_S = 0.002, 0.001  # look again at once for 2 ms, then sleep between looks:
# a longer spin would take the CPU from the very host it waits for


@dataclass
class Item:
    id: int
    body: pymunk.Body
    holder: "SimBody | None" = None


@dataclass
class SimBody:
    """One robot in the world (the driver talks to it; the world moves it)."""

    name: str
    body: pymunk.Body
    shape: pymunk.Poly
    battery_mv: float
    drain_mv_per_s: float
    left_pct: float = 0.0
    right_pct: float = 0.0
    claw_open: bool = False
    item: Item | None = None
    tacho_deg: list[float] = field(default_factory=lambda: [0.0, 0.0])
    touching: bool = False
    contacts: frozenset[str] = frozenset()

    @property
    def pose(self) -> tuple[float, float, float]:
        x, y = self.body.position
        return x, y, math.degrees(self.body.angle) % 360

    def ahead(self, forward: float, left: float = 0.0) -> tuple[float, float]:
        a = self.body.angle
        x, y = self.body.position
        return (x + forward * math.cos(a) - left * math.sin(a),
                y + forward * math.sin(a) + left * math.cos(a))


class World:
    def __init__(self, layout: Layout, *, seed: int = 0, noise: float = 0.0, physics_hz: int = 100,
                 control_every: int = 2, items: int = 4, charger: bool = True,
                 charge_mv_per_s: float = 20.0) -> None:
        self.layout = layout
        self.rng = random.Random(seed)
        self.noise = noise
        self.dt = 1.0 / physics_hz
        self.control_every = control_every
        self.charger = charger
        self.charge_mv_per_s = charge_mv_per_s
        self.space = pymunk.Space()
        self.robots: dict[str, SimBody] = {}
        self.items: list[Item] = []
        self.stock = items
        self.tick = 0
        self.breaches: list[dict[str, Any]] = []
        self.on_breach: Callable[[dict[str, Any]], None] | None = None
        self._active_breaches: set[tuple] = set()
        self._waiters: list[tuple[int, asyncio.Future]] = []
        self._shape_owner: dict[pymunk.Shape, str] = {}
        self._running = False
        self.time_scale = 1.0
        """Real seconds per simulated second of the current run (emulated devices pace by it)."""
        self.step_hooks: list[Callable[[], None]] = []
        """Called after every physics step (emulated devices' firmware runs here)."""
        self.holds: list[Callable[[], bool]] = []
        """Emulated devices whose host is still working out its next command: while one
        says True the world waits (a few ms of real time at most), so a busy CPU does not
        cost the robots simulated time."""
        wall_filter = pymunk.ShapeFilter(categories=WALL_CAT, mask=ROBOT_CAT)
        for a, b in layout.walls:
            seg = pymunk.Segment(self.space.static_body, a, b, 1.0)
            seg.filter = wall_filter
            seg.friction = 0.6
            self.space.add(seg)
        self._dispense()

    # -- time ------------------------------------------------------------------------------------
    @property
    def sim_time_s(self) -> float:
        return self.tick * self.dt

    @property
    def control_period_s(self) -> float:
        return self.dt * self.control_every

    async def run(self, time_scale: float) -> None:
        """Advance the world until cancelled, ``time_scale`` real s per simulated s."""
        self._running = True
        self.time_scale = time_scale
        start = time.monotonic()
        base_tick = self.tick
        try:
            while True:
                if self.holds:
                    held = time.monotonic()
                    while any(hold() for hold in self.holds) and (waited := time.monotonic() - held) < HOLD_MAX_S:
                        await asyncio.sleep(0.0 if waited < HOLD_SPIN_S else HOLD_POLL_S)
                    start += time.monotonic() - held
                self.step()
                due = start + (self.tick - base_tick) * self.dt * time_scale
                await asyncio.sleep(max(0.0, due - time.monotonic()))
        finally:
            self._running = False

    async def wait_ticks(self, n: int) -> None:
        fut = asyncio.get_running_loop().create_future()
        self._waiters.append((self.tick + max(1, n), fut))
        await fut

    def step(self) -> None:
        for r in self.robots.values():
            self._drive(r)
        self.space.step(self.dt)
        self.tick += 1
        for r in self.robots.values():
            self._after_step(r)
        self._carry_items()
        self._dispense()
        self._check_safety()
        for hook in self.step_hooks:
            hook()
        if self._waiters:
            ready = [w for w in self._waiters if w[0] <= self.tick]
            if ready:
                self._waiters = [w for w in self._waiters if w[0] > self.tick]
                for _, fut in ready:
                    if not fut.done():
                        fut.set_result(None)

    # -- robots ----------------------------------------------------------------------------------
    def add_robot(self, name: str, *, slot: int, battery_mv: float = NOMINAL_MV,
                  drain_mv_per_s: float = 4.0) -> SimBody:
        if name in self.robots:
            raise ValueError(f"robot {name!r} is already in the world")
        if not 1 <= slot <= len(self.layout.slots):
            raise ValueError(f"slot {slot} does not exist (1..{len(self.layout.slots)})")
        x, y, heading = self.layout.slots[slot - 1]
        for other in self.robots.values():
            ox, oy, _ = other.pose
            if math.hypot(ox - x, oy - y) < ROBOT_LENGTH_CM:
                raise ValueError(f"slot {slot} is taken by {other.name}")
        mass = 0.6
        body = pymunk.Body(mass, pymunk.moment_for_box(mass, (ROBOT_LENGTH_CM, ROBOT_WIDTH_CM)))
        body.position = (x, y)
        body.angle = math.radians(heading)
        shape = pymunk.Poly.create_box(body, (ROBOT_LENGTH_CM, ROBOT_WIDTH_CM), radius=0.5)
        shape.filter = pymunk.ShapeFilter(categories=ROBOT_CAT, mask=ROBOT_CAT | WALL_CAT)
        shape.friction = 0.6
        self.space.add(body, shape)
        sim = SimBody(name, body, shape, float(battery_mv), float(drain_mv_per_s))
        self.robots[name] = sim
        self._shape_owner[shape] = name
        return sim

    def remove_robot(self, name: str) -> None:
        r = self.robots.pop(name, None)
        if r is not None:
            self._shape_owner.pop(r.shape, None)
            self.space.remove(r.body, r.shape)

    def place(self, name: str, x: float, y: float, heading_deg: float) -> None:
        """Put a robot somewhere (tests and drills)."""
        r = self.robots[name]
        r.body.position = (x, y)
        r.body.angle = math.radians(heading_deg)
        r.body.velocity = (0, 0)
        r.body.angular_velocity = 0
        self.space.reindex_shapes_for_body(r.body)

    def _speed_factor(self, r: SimBody) -> float:
        return max(0.0, min(1.1, r.battery_mv / NOMINAL_MV)) if r.battery_mv > 5500 else 0.0

    def _drive(self, r: SimBody) -> None:
        f = self._speed_factor(r) * MAX_SPEED_CM_S / 100.0
        vl, vr = r.left_pct * f, r.right_pct * f
        v, w = (vl + vr) / 2, (vr - vl) / TRACK_CM
        a = r.body.angle
        r.body.velocity = (v * math.cos(a), v * math.sin(a))
        r.body.angular_velocity = w
        circ = math.pi * WHEEL_DIAMETER_CM
        r.tacho_deg[0] += vl * self.dt / circ * 360.0
        r.tacho_deg[1] += vr * self.dt / circ * 360.0
        load = (abs(r.left_pct) + abs(r.right_pct)) / 200.0
        r.battery_mv = max(0.0, r.battery_mv - (r.drain_mv_per_s * load + 0.05) * self.dt)

    def _after_step(self, r: SimBody) -> None:
        others: list[pymunk.Shape] = []
        r.body.each_arbiter(lambda arb: others.extend(s for s in arb.shapes if s is not r.shape))
        r.touching = bool(others)
        r.contacts = frozenset(self._shape_owner[s] for s in others if s in self._shape_owner)
        if self.charger and r.left_pct == 0 and r.right_pct == 0 and inside(self.layout.charger, *r.pose[:2]):
            r.battery_mv = min(8400.0, r.battery_mv + self.charge_mv_per_s * self.dt)

    # -- items and the claw ------------------------------------------------------------------------
    def _dispense(self) -> None:
        """The smart rack presents its next item when the last one was taken."""
        rx, ry = self.layout.rack_cm
        if self.stock <= 0:
            return
        for it in self.items:
            if it.holder is None and math.hypot(it.body.position[0] - rx, it.body.position[1] - ry) < 6:
                return
        body = pymunk.Body(body_type=pymunk.Body.KINEMATIC)
        body.position = (rx, ry)
        shape = pymunk.Poly.create_box(body, (4, 4))
        shape.filter = pymunk.ShapeFilter(categories=ITEM_CAT, mask=0)
        self.space.add(body, shape)
        self.items.append(Item(len(self.items) + 1, body))
        self.stock -= 1

    def set_claw(self, name: str, open_claw: bool) -> None:
        r = self.robots[name]
        if r.claw_open == open_claw:
            return
        r.claw_open = open_claw
        if open_claw and r.item is not None:
            r.item.holder = None
            r.item.body.velocity = (0, 0)
            r.item = None
        elif not open_claw and r.item is None:
            cx, cy = r.ahead(CLAW_REACH_CM)
            free = [it for it in self.items if it.holder is None]
            near = min(free, key=lambda it: math.hypot(it.body.position[0] - cx, it.body.position[1] - cy),
                       default=None)
            if near is not None and math.hypot(near.body.position[0] - cx, near.body.position[1] - cy) <= 5.0:
                near.holder = r
                r.item = near

    def _carry_items(self) -> None:
        for it in self.items:
            if it.holder is not None:
                it.body.position = it.holder.ahead(CLAW_REACH_CM)
                it.body.angle = it.holder.body.angle
                self.space.reindex_shapes_for_body(it.body)

    def items_in_packaging(self) -> int:
        return sum(1 for it in self.items
                   if it.holder is None and inside(self.layout.packaging, *it.body.position))

    # -- sensors ---------------------------------------------------------------------------------
    def _noisy(self, value: float, scale: float) -> float:
        return value + self.rng.gauss(0.0, self.noise * scale) if self.noise else value

    def _ray(self, r: SimBody, start: tuple[float, float], angle: float) -> float:
        end = (start[0] + US_MAX_CM * math.cos(angle), start[1] + US_MAX_CM * math.sin(angle))
        hit = self.space.segment_query_first(
            start, end, 0.0, pymunk.ShapeFilter(mask=ROBOT_CAT | WALL_CAT, group=0))
        if hit is not None and hit.shape is r.shape:  # never see oneself
            hit = None
        d = US_MAX_CM if hit is None else hit.alpha * US_MAX_CM
        return max(0.0, min(US_MAX_CM, self._noisy(d, 1.0)))

    def distance_cm(self, name: str) -> float:
        r = self.robots[name]
        return self._ray(r, r.ahead(ROBOT_LENGTH_CM / 2 + 0.6), r.body.angle)

    def side_distance_cm(self, name: str, side: str) -> float:
        r = self.robots[name]
        sign = 1.0 if side == "left" else -1.0
        return self._ray(r, r.ahead(0.0, sign * (ROBOT_WIDTH_CM / 2 + 0.6)),
                         r.body.angle + sign * math.pi / 2)

    def floor_colour(self, name: str) -> Colour:
        return floor_colour(self.layout, *self.robots[name].ahead(5.0))

    def line_reflect_pct(self, name: str) -> tuple[float, float]:
        r = self.robots[name]
        out = []
        for lateral in (2.5, -2.5):
            value = REFLECT[floor_colour(self.layout, *r.ahead(7.0, lateral))]
            out.append(max(0.0, min(100.0, self._noisy(value, 3.0))))
        return out[0], out[1]

    # -- physical safety ----------------------------------------------------------------------------
    def _check_safety(self) -> None:
        now: set[tuple] = set()
        names = sorted(self.robots)
        for a in names:
            for b in self.robots[a].contacts:
                if a < b:
                    now.add(("collision", a, b))
        for zone, rect in self.layout.zones.items():
            there = [n for n in names if inside(rect, *self.robots[n].pose[:2])]
            if len(there) > 1:
                now.add(("zone_shared", zone, *there))
        for key in now - self._active_breaches:
            record = {"kind": key[0], "sim_time_s": round(self.sim_time_s, 3)}
            if key[0] == "collision":
                record.update(robots=[key[1], key[2]])
            else:
                record.update(zone=key[1], robots=list(key[2:]))
            self.breaches.append(record)
            if self.on_breach:
                self.on_breach(record)
        self._active_breaches = now

    def zone_of(self, name: str) -> list[str]:
        x, y, _ = self.robots[name].pose
        return [z for z, rect in self.layout.zones.items() if inside(rect, x, y)]
