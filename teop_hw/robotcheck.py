"""``teop robot check``: the self-test of one robot (what ``nxt-test`` is to nxt-python).

Connects, prints the device info, firmware and battery (mV), reads every sensor, pulses
each motor and checks that its tachometer moved, prints the link's reply latency, and
disconnects. Exit status 0 only if every check passed; a sensor the robot does not have
is reported as "not fitted" and is no failure.

    teop robot check --driver nxt --device /dev/rfcomm0
    teop robot check --driver serial --device /dev/ttyACM0
    teop robot check --driver ble --option name=teop-robot
"""

from __future__ import annotations

import argparse
import asyncio
import statistics
import sys
import time
from typing import Any, Awaitable, Callable, TextIO

from .errors import ConfigError, DriverError, UnsupportedError

PULSE_PCT = 30.0
PULSE_S = 0.4
MIN_TACHO_DEG = 5.0


def _options(args: argparse.Namespace) -> dict[str, Any]:
    options: dict[str, Any] = {}
    for item in args.option:
        key, sep, value = item.partition("=")
        if not sep or not key:
            raise ConfigError("<command line>", "--option", f"{item!r} is not KEY=VALUE")
        options[key] = value
    if args.device:
        options["address" if args.driver == "ble" else "device"] = args.device
    return options


def _show(value: Any) -> str:
    if isinstance(value, float):
        return f"{value:.1f}"
    if isinstance(value, tuple):
        return " / ".join(_show(v) for v in value)
    return str(value)


class Check:
    def __init__(self, out: TextIO) -> None:
        self.out = out
        self.failed: list[str] = []

    def line(self, text: str) -> None:
        print(text, file=self.out, flush=True)

    async def probe(self, name: str, fn: Callable[[], Awaitable[Any]], unit: str = "") -> Any:
        try:
            value = await fn()
        except UnsupportedError:
            self.line(f"  {name}: not fitted")
            return None
        except DriverError as exc:
            self.fail(name, exc.reason)
            return None
        self.line(f"  {name}: {_show(value)} {unit}".rstrip())
        return value

    def fail(self, name: str, reason: str) -> None:
        self.failed.append(name)
        self.line(f"  {name}: FAILED: {reason}")


async def check_driver(driver: Any, out: TextIO = sys.stdout, *, motors: bool = True) -> list[str]:
    """Run the checks on a connected ``driver``; returns the names of the failed ones."""
    c = Check(out)
    try:
        info = await driver.info()
    except DriverError as exc:
        c.fail("info", exc.reason)
        info = {}
    for key, value in info.items():
        c.line(f"  {key}: {value}")
    mv = await c.probe("battery", driver.battery_mv, "mV")
    if mv is not None and mv <= 0:
        c.fail("battery", f"reads {mv} mV")
    await c.probe("distance ahead", driver.distance_cm, "cm")
    for side in ("left", "right"):
        await c.probe(f"distance {side}", lambda s=side: driver.side_distance_cm(s), "cm")  # type: ignore[misc]
    await c.probe("floor colour", driver.floor_colour)
    await c.probe("line sensors", driver.line_reflect_pct, "%")
    await c.probe("touch", driver.touch_pressed)
    await c.probe("wheel tachos", driver.wheel_odometry_deg, "deg")
    if motors:
        await _pulse_motors(driver, c)
    await _loop_rates(driver, c, motors=motors)
    latencies = list(getattr(driver, "latencies_ms", []))
    if latencies:
        latencies.sort()
        c.line(f"  reply latency: p50 {statistics.median(latencies):.1f} ms, "
               f"p99 {latencies[min(len(latencies) - 1, int(len(latencies) * 0.99))]:.1f} ms "
               f"over {len(latencies)} replies")
    c.line(f"  link: {driver.link_state()}")
    return c.failed


LOOP_PERIODS = 10


async def _loop_rates(driver: Any, c: Check, *, motors: bool) -> None:
    """How fast the closed loops can run on this link: one period's reads (and, unless
    ``--no-motors``, its wheel command, standing still) timed over ``LOOP_PERIODS``.
    Only for a robot behind a link (a simulated one answers at once)."""
    if not hasattr(driver, "latencies_ms"):
        return
    side = getattr(getattr(driver, "opts", None), "side", "left")
    line = [driver.floor_colour, driver.line_reflect_pct]
    loops = {"line following": line,
             "wall following": [driver.floor_colour, driver.wheel_odometry_deg,
                                lambda: driver.side_distance_cm(side)]}
    rates = []
    for name, reads in loops.items():
        try:
            for read in list(reads):
                try:
                    await read()
                except UnsupportedError:
                    if read != driver.line_reflect_pct:
                        raise
                    reads.remove(read)  # one colour sensor: the edge follower reads only it
            t0 = time.perf_counter()
            for _ in range(LOOP_PERIODS):
                for read in reads:
                    await read()
                if motors:
                    await driver.set_wheel_speeds(0.0, 0.0)
            rates.append(f"{name} {LOOP_PERIODS / (time.perf_counter() - t0):.1f} Hz")
        except UnsupportedError:
            rates.append(f"{name} not fitted")
        except DriverError as exc:
            c.fail(f"loop rate ({name})", exc.reason)
    c.line(f"  loop rate: {', '.join(rates)} (the most a control loop gets on this link)")


async def _pulse_motors(driver: Any, c: Check) -> None:
    roles = driver.motor_roles() if hasattr(driver, "motor_roles") else ["left", "right"]
    for role in roles:
        try:
            if hasattr(driver, "pulse_motor"):
                before = await driver.motor_tacho_deg(role)
                # A claw pulses open first: closed, it already sits at its mechanical stop.
                power = -PULSE_PCT if role == "claw" else PULSE_PCT
                await driver.pulse_motor(role, power, PULSE_S)
                after = await driver.motor_tacho_deg(role)
                if role == "claw":
                    await driver.pulse_motor(role, -power, PULSE_S)
            else:
                t0 = await driver.wheel_odometry_deg()
                await driver.set_wheel_speeds(PULSE_PCT, PULSE_PCT)
                await asyncio.sleep(PULSE_S)
                await driver.stop()
                t1 = await driver.wheel_odometry_deg()
                before, after = t0[roles.index(role)], t1[roles.index(role)]
        except UnsupportedError:
            c.line(f"  motor {role}: not fitted")
            continue
        except DriverError as exc:
            c.fail(f"motor {role}", exc.reason)
            continue
        moved = after - before
        if abs(moved) < MIN_TACHO_DEG:
            c.fail(f"motor {role}", f"pulsed at {PULSE_PCT:.0f} % for {PULSE_S} s, tacho moved {moved:.0f} deg")
        else:
            c.line(f"  motor {role}: pulsed, tacho moved {moved:+.0f} deg")


async def robot_check(args: argparse.Namespace, out: TextIO = sys.stdout) -> int:
    """``teop robot check``; 0 if every check passed."""
    from drivers import DRIVERS, NEEDS_WORLD, make_driver

    if args.driver not in DRIVERS:
        raise ConfigError("<command line>", "--driver",
                          f"unknown driver {args.driver!r} (known: {', '.join(DRIVERS)})")
    options = _options(args)
    world = world_task = None
    if args.driver in NEEDS_WORLD:  # a simulated robot checks out on the test bed
        from sim_backend.layout import paper_testbed
        from sim_backend.world import World

        slot = options.get("slot", 1)
        if not isinstance(slot, int) and not (isinstance(slot, str) and slot.isdigit()):
            raise ConfigError("<command line>", "--option slot", f"{str(slot)[:20]!r} is not a bay slot number")
        options = {**options, "slot": int(slot)}
        world = World(paper_testbed())
        world_task = asyncio.ensure_future(world.run(0.1))
    try:
        driver = make_driver(args.driver, "check", options, world=world, strict=False)
    except ValueError as exc:
        raise ConfigError("<command line>", "--option", str(exc)) from None
    where = f" {args.device}" if args.device else ""
    print(f"connecting ({args.driver}{where}) ...", file=out, flush=True)
    try:
        await driver.connect()
    except DriverError as exc:
        print(f"  connect: FAILED: {exc.reason}", file=out)
        print("FAILED: cannot connect", file=out)
        return 1
    try:
        failed = await check_driver(driver, out, motors=not args.no_motors)
    finally:
        await driver.close()
        if world_task is not None:
            world_task.cancel()
    if failed:
        print(f"FAILED: {', '.join(failed)}", file=out)
        return 1
    print("ok", file=out)
    return 0
