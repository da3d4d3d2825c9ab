"""``teop robot check``: the self-test of one robot (what ``nxt-test`` is to nxt-python).

Connects, prints the device info, firmware and battery (mV), reads every sensor, pulses
each motor and checks that its tachometer moved, prints the link's reply latency, and
disconnects. Exit status 0 only if every check passed; a sensor the robot does not have
is reported as "not fitted" and is no failure.

    teop robot check --driver nxt --device /dev/rfcomm0
    teop robot check --driver serial --device /dev/ttyACM0
    teop robot check --driver ble --option name=teop-robot
    teop robot check --site configs/lab-nxt.toml --node R1      (that node's driver and options)

Also here: ``teop robot rename`` (an NXT brick's name) and ``teop robot calibrate`` (the
light sensors' black and white readings into the site file).
"""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import inspect
import re
import statistics
import sys
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any, AsyncIterator, Awaitable, Callable, TextIO

from drivers import DRIVERS, NEEDS_WORLD, needs_world
from sim_backend.layout import LAYOUTS
from sim_backend.world import World

from .config import load_site
from .errors import ConfigError, DriverError, UnsupportedError
from .model import WorldSpec
from .robotfactory import make_driver
from .siteedit import set_robot_options

PULSE_PCT = 30.0
PULSE_S = 0.4
MIN_TACHO_DEG = 5.0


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


@dataclass
class Target:
    """The robot a ``teop robot`` tool works on: a driver and its options, from the command
    line or from a node of a site file (``--site SITE --node R1``: that node's options, with
    ``--device`` / ``--option`` on top)."""

    driver: str
    options: dict[str, Any]
    label: str
    world: WorldSpec | None = None
    site: Path | None = None
    node: str | None = None


def target(args: argparse.Namespace, *, drop: tuple[str, ...] = ()) -> Target:
    """The robot the arguments name; ConfigError (one line) if they name none."""
    site_path: Path | None = getattr(args, "site", None)
    node: str | None = getattr(args, "node", None)
    options: dict[str, Any] = {}
    world: WorldSpec | None = None
    driver = args.driver
    if site_path is not None:
        if not node:
            raise ConfigError("<command line>", "--node", "--site needs the robot's node (--node R1)")
        site = load_site(site_path)
        spec = site.nodes.get(node)
        if spec is None or spec.robot is None:
            robots = ", ".join(n.id for n in site.robot_nodes) or "none"
            raise ConfigError(str(site_path), "nodes", f"no robot node {node!r} (robots: {robots})")
        if driver and driver != spec.robot.driver:
            raise ConfigError("<command line>", "--driver",
                              f"{node} of {site_path} is a {spec.robot.driver!r} robot, not {driver!r}")
        driver = spec.robot.driver
        options = dict(spec.robot.options)
        world = site.world
    elif node:
        raise ConfigError("<command line>", "--node", "--node needs the site file (--site SITE.toml)")
    if not driver:
        raise ConfigError("<command line>", "--driver", "name the driver (--driver nxt) or a site's node "
                                                        "(--site SITE.toml --node R1)")
    if driver not in DRIVERS:
        raise ConfigError("<command line>", "--driver", f"unknown driver {driver!r} (known: {', '.join(DRIVERS)})")
    for item in getattr(args, "option", []):
        key, sep, value = item.partition("=")
        if not sep or not key:
            raise ConfigError("<command line>", "--option", f"{item!r} is not KEY=VALUE")
        options[key] = value
    if getattr(args, "device", None):
        key = "address" if driver == "ble" else "device"
        options[key] = args.device
        if options.get("emulate") in (True, "true"):  # a real device named: not the emulation
            options.pop("emulate")
            options.pop("slot", None)
    for key in drop:
        options.pop(key, None)
    if driver in NEEDS_WORLD:
        slot = options.get("slot", 1)
        if not isinstance(slot, int) and not (isinstance(slot, str) and slot.isdigit()):
            raise ConfigError("<command line>", "--option slot", f"{str(slot)[:20]!r} is not a bay slot number")
        options["slot"] = int(slot)
    where = f" {args.device}" if getattr(args, "device", None) else ""
    label = f"{node} of {site_path} ({driver}{where})" if site_path is not None else f"{driver}{where}"
    return Target(driver, options, label, world, site_path, node)


@contextlib.asynccontextmanager
async def connected(t: Target, robot_id: str = "check", *, time_scale: float = 0.1) -> AsyncIterator[Any]:
    """The target's driver, connected (and its simulated world running, if it lives in one,
    ``time_scale`` real seconds per simulated second); DriverError if it does not answer,
    ConfigError for a bad option."""
    world = world_task = None
    if needs_world(t.driver, t.options):  # a simulated or emulated robot lives on a test bed
        spec = t.world or WorldSpec()
        world = World(LAYOUTS[spec.layout](), seed=spec.seed, noise=spec.noise, physics_hz=spec.physics_hz,
                      items=spec.items, charger=spec.charger)
        world_task = asyncio.ensure_future(world.run(time_scale))
    try:
        try:
            driver = make_driver(t.driver, t.node or robot_id, t.options, world=world, strict=False)
        except ValueError as exc:
            raise ConfigError(str(t.site) if t.site else "<command line>",
                              f"nodes.{t.node}.options" if t.site else "--option", str(exc)) from None
        await driver.connect()
        try:
            yield driver
        finally:
            await driver.close()
    finally:
        if world_task is not None:
            world_task.cancel()
            with contextlib.suppress(asyncio.CancelledError):
                await world_task


async def robot_check(args: argparse.Namespace, out: TextIO = sys.stdout) -> int:
    """``teop robot check``; 0 if every check passed."""
    t = target(args)
    print(f"connecting ({t.label}) ...", file=out, flush=True)
    try:
        async with connected(t) as driver:
            failed = await check_driver(driver, out, motors=not args.no_motors)
    except DriverError as exc:
        print(f"  connect: FAILED: {exc.reason}", file=out)
        print("FAILED: cannot connect", file=out)
        return 1
    if failed:
        print(f"FAILED: {', '.join(failed)}", file=out)
        return 1
    print("ok", file=out)
    return 0


NAME_CHARS = re.compile(r"^[A-Za-z0-9_.-]{1,14}$")


async def robot_rename(args: argparse.Namespace, out: TextIO = sys.stdout) -> int:
    """``teop robot rename NAME``: set an NXT brick's name (nxt-python's set_brick_name)."""
    if not NAME_CHARS.match(args.name):
        raise ConfigError("<command line>", "NAME", f"{args.name[:30]!r}: 1 to 14 letters, digits, '-', '_' or '.'")
    t = target(args, drop=("name",))  # the brick is not yet called what the site says
    if t.driver != "nxt":
        raise ConfigError("<command line>", "--driver", f"only an NXT brick has a name to set (not {t.driver!r})")
    try:
        async with connected(t) as driver:
            old = (await driver.info()).get("name", "?")
            got = await driver.rename(args.name)
    except DriverError as exc:
        print(f"FAILED: {exc.reason}", file=out)
        return 1
    if got != args.name:
        print(f"FAILED: the brick says {got!r} after the rename", file=out)
        return 1
    print(f"renamed {old!r} to {got!r}" + (f" (site option name = {got!r} for {t.node})" if t.node else ""), file=out)
    return 0


# c_input.c: a light sensor's PCT_FULL_SCALE value is its normalised reading (0..1023) x 100 / 1023.
CAL_SAMPLES = 10
MIN_CONTRAST_PCT = 5.0


async def _sample_light(driver: Any, n: int) -> dict[str, tuple[float, float]]:
    """Median (raw, pct) per light sensor over ``n`` readings."""
    got: dict[str, list[tuple[int, int, int]]] = {}
    for _ in range(n):
        for side, reading in (await driver.light_readings()).items():
            got.setdefault(side, []).append(reading)
        await driver.clock.sleep(0.05)
    return {side: (statistics.median(r[0] for r in rs), statistics.median(r[2] for r in rs))
            for side, rs in got.items()}


def _ask(prompt: str) -> None:
    input(prompt)


async def robot_calibrate(args: argparse.Namespace, out: TextIO = sys.stdout,
                          ask: Callable[[str], Awaitable[None] | None] = _ask) -> int:
    """``teop robot calibrate``: the light sensors over the black line and over the white floor,
    read as the brick reports them (PCT_FULL_SCALE, none of the driver's calibration), written
    into the node's ``light_black_pct`` / ``light_white_pct`` in the site file."""
    if not 1 <= args.samples <= 1000:
        raise ConfigError("<command line>", "--samples", f"{args.samples}: 1 to 1000 readings")
    t = target(args)
    if t.driver != "nxt":
        raise ConfigError("<command line>", "--driver", f"calibrate reads NXT light sensors (not {t.driver!r}); "
                                                        "a line-protocol robot calibrates in its firmware")
    if t.site is None or t.node is None:
        raise ConfigError("<command line>", "--site", "calibrate writes into a site file: --site SITE.toml --node R1")
    readings: dict[str, dict[str, tuple[float, float]]] = {}
    try:
        async with connected(t) as driver:
            for surface in ("black", "white"):
                prompt = (f"Put {t.node}'s light sensors over the {'black line' if surface == 'black' else 'white floor'}"
                          ", then press Enter ")
                res = ask(prompt)
                if inspect.isawaitable(res):
                    await res
                readings[surface] = await _sample_light(driver, args.samples)
                shown = ", ".join(f"{side} raw {raw:.0f} = {pct:.1f} %" for side, (raw, pct) in readings[surface].items())
                print(f"  {surface}: {shown}", file=out, flush=True)
    except DriverError as exc:
        print(f"FAILED: {exc.reason}", file=out)
        return 1
    except UnsupportedError as exc:
        print(f"FAILED: {exc.reason}", file=out)
        return 1
    black = statistics.mean(p for _, p in readings["black"].values())
    white = statistics.mean(p for _, p in readings["white"].values())
    if white - black < MIN_CONTRAST_PCT:
        print(f"FAILED: white reads {white:.1f} %, black {black:.1f} %: the sensors barely tell them apart "
              "(lower them to about 1 cm over the floor, and check they point down)", file=out)
        return 1
    values = {"light_black_pct": round(black, 1), "light_white_pct": round(white, 1)}
    if args.dry_run:
        print(f"{t.node}: light_black_pct = {values['light_black_pct']}, light_white_pct = "
              f"{values['light_white_pct']} (not written: --dry-run)", file=out)
        return 0
    set_robot_options(t.site, t.node, values)
    print(f"{t.site}: {t.node} light_black_pct = {values['light_black_pct']}, "
          f"light_white_pct = {values['light_white_pct']}", file=out)
    return 0
