"""Emulated ROS 2 robots backed by the pymunk world: ``python -m sim_backend.ros2_robot``.

A real rclpy process: every ``ros2`` robot of the site (or those ``--robots`` names) is a
differential-drive body of one :class:`~sim_backend.world.World` and a ROS 2 node that, like
a TurtleBot 3 with its bring-up, publishes ``nav_msgs/Odometry`` on ``odom`` (20 Hz, the
odom frame starting where the robot starts), ``sensor_msgs/LaserScan`` on ``scan`` (360
rays ray-cast in the world at 5 Hz, as the LDS-01 turns at 300 rpm), ``sensor_msgs/
BatteryState`` on ``battery_state`` (1 Hz) and takes ``geometry_msgs/Twist`` on ``cmd_vel``,
each under the robot's ``namespace`` option on its ``domain_id``.

The base stops itself when ``cmd_vel`` goes quiet: no command for ``cmd_vel_timeout`` (0.5 s
of world time) brakes the wheels, as ros2_control's ``diff_drive_controller`` does
(``diff_drive_controller/src/diff_drive_controller.cpp``, ``DiffDriveController::update``:
``if (age_of_last_command > cmd_vel_timeout_)`` the command is set to zero; the parameter's
default is 0.5 s in ``diff_drive_controller_parameter.yaml``). Each stop by the timeout is
printed to stdout as a JSON line (``{"kind": "cmd_vel_timeout", ...}``) and to ``--events``.

The world's safety check runs as in ``teop run``: ``collision`` and ``zone_shared`` records
go to ``--events FILE`` (JSON Lines, read with the site's log by ``teop check``), and a
``world_summary`` record when the process stops (SIGINT/SIGTERM)::

    python -m sim_backend.ros2_robot configs/lab-ros2.toml --time-scale 1 --events world.jsonl

``python -m sim_backend.ros2_robot bench configs/lab-ros2.toml --robots 1,2,3,4`` runs the
site's jobs on 1..4 of these robots (an emulator process per run, its own domain) and prints
the makespans, the speedups, the check and the breaches.
"""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import json
import math
import os
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path
from typing import Any, Sequence

import pymunk

from drivers.options import Ros2Options, parse
from teop_hw.checker import check_records
from teop_hw.config import load_site, read_toml, restrict_robots, site_from_dict
from teop_hw.errors import RunError, TeopError
from teop_hw.model import Site
from teop_hw.report import makespan
from teop_hw.runner import run_site

from .layout import LAYOUTS
from .world import MAX_SPEED_CM_S, ROBOT_CAT, TRACK_CM, WALL_CAT, SimBody, World

try:  # the [ros2] extra
    import rclpy
    from geometry_msgs.msg import Twist
    from nav_msgs.msg import Odometry
    from rclpy.executors import SingleThreadedExecutor
    from rclpy.qos import qos_profile_sensor_data
    from rclpy.signals import SignalHandlerOptions
    from sensor_msgs.msg import BatteryState, LaserScan
    IMPORT_ERROR = ""
except ImportError as exc:  # pragma: no cover - depends on the install
    IMPORT_ERROR = f"the ROS 2 emulator needs rclpy ({exc}): pip install 'teop-hw[ros2]'"

CMD_VEL_TIMEOUT_S = 0.5
"""diff_drive_controller's ``cmd_vel_timeout`` default (diff_drive_controller_parameter.yaml)."""
ODOM_EVERY_S = 0.05
SCAN_EVERY_S = 0.2  # LDS-01: 300 rpm
BATTERY_EVERY_S = 1.0
SCAN_RAYS = 360
SCAN_MIN_M, SCAN_MAX_M = 0.02, 3.5  # the lidar sits at the robot's centre; LDS-01's far limit
MAX_LAG_S = 0.1
"""Longest the world catches up after this process was held up; beyond it the time is dropped."""


class EmulatedBase:
    """One robot: its body, its ROS node and its ``cmd_vel`` timeout."""

    def __init__(self, world: World, name: str, body: SimBody, opts: Ros2Options, node: Any) -> None:
        self.world, self.name, self.body, self.opts, self.node = world, name, body, opts, node
        x, y, h = body.pose
        self.origin = (x, y, math.radians(h))  # the odom frame: where the robot started
        self.group = len(world.robots)  # a shape filter group of its own: the scan skips its body
        f = body.shape.filter
        body.shape.filter = pymunk.ShapeFilter(group=self.group, categories=f.categories, mask=f.mask)
        ns = opts.namespace

        def topic(t: str) -> str:
            return t if t.startswith("/") or not ns else ns.rstrip("/") + "/" + t

        self.odom_pub = node.create_publisher(Odometry, topic(opts.odom), 10)
        self.scan_pub = node.create_publisher(LaserScan, topic(opts.scan), qos_profile_sensor_data)
        self.battery_pub = node.create_publisher(BatteryState, topic(opts.battery_state), qos_profile_sensor_data)
        node.create_subscription(Twist, topic(opts.cmd_vel), self._on_cmd_vel, 10)
        self._pending: tuple[float, float] | None = None  # from the rclpy thread
        self._lock = threading.Lock()
        self.last_cmd_tick: int | None = None
        self.cmd = (0.0, 0.0)
        self.timeouts = 0
        self.on_timeout: Any = None

    def _on_cmd_vel(self, msg: Any) -> None:
        with self._lock:
            self._pending = (float(msg.linear.x), float(msg.angular.z))

    def update(self) -> None:
        """Each physics step (diff_drive_controller's update): the newest command, or the brake."""
        with self._lock:
            pending, self._pending = self._pending, None
        w = self.world
        if pending is not None:
            self.cmd = pending
            self.last_cmd_tick = w.tick
        elif self.last_cmd_tick is not None and (w.tick - self.last_cmd_tick) * w.dt > CMD_VEL_TIMEOUT_S:
            moving = self.cmd != (0.0, 0.0)
            self.cmd = (0.0, 0.0)
            self.last_cmd_tick = None
            if moving:
                self.timeouts += 1
                if self.on_timeout is not None:
                    self.on_timeout(self)
        v_cm, w_rad = self.cmd[0] * 100.0, self.cmd[1]
        half = w_rad * TRACK_CM / 2
        per_pct = MAX_SPEED_CM_S / 100.0  # the world's wheel speed per percent
        self.body.left_pct = max(-100.0, min(100.0, (v_cm - half) / per_pct))
        self.body.right_pct = max(-100.0, min(100.0, (v_cm + half) / per_pct))

    def _header(self, msg: Any, frame: str) -> None:
        now = self.node.get_clock().now().to_msg()
        msg.header.stamp = now
        msg.header.frame_id = frame

    def publish_odom(self) -> None:
        x, y, h = self.body.pose
        ox, oy, oh = self.origin
        dx, dy = (x - ox) / 100.0, (y - oy) / 100.0
        yaw = math.radians(h) - oh
        msg = Odometry()
        self._header(msg, "odom")
        msg.child_frame_id = "base_footprint"
        msg.pose.pose.position.x = dx * math.cos(-oh) - dy * math.sin(-oh)
        msg.pose.pose.position.y = dx * math.sin(-oh) + dy * math.cos(-oh)
        msg.pose.pose.orientation.z = math.sin(yaw / 2)
        msg.pose.pose.orientation.w = math.cos(yaw / 2)
        vx, vy = self.body.body.velocity
        a = self.body.body.angle
        msg.twist.twist.linear.x = (vx * math.cos(a) + vy * math.sin(a)) / 100.0
        msg.twist.twist.angular.z = float(self.body.body.angular_velocity)
        self.odom_pub.publish(msg)

    def publish_scan(self) -> None:
        msg = LaserScan()
        self._header(msg, "base_scan")
        msg.angle_min = 0.0
        msg.angle_increment = 2 * math.pi / SCAN_RAYS
        msg.angle_max = msg.angle_increment * (SCAN_RAYS - 1)
        msg.scan_time = SCAN_EVERY_S
        msg.range_min, msg.range_max = SCAN_MIN_M, SCAN_MAX_M
        msg.ranges = self.ray_cast()
        self.scan_pub.publish(msg)

    def ray_cast(self) -> list[float]:
        """Ranges (m) anticlockwise from ahead: walls and other robots, never this robot."""
        x, y = self.body.body.position
        a0 = self.body.body.angle
        far = SCAN_MAX_M * 100.0
        filt = pymunk.ShapeFilter(group=self.group, mask=ROBOT_CAT | WALL_CAT)  # its own group: never itself
        space = self.world.space
        out = []
        for i in range(SCAN_RAYS):
            a = a0 + 2 * math.pi * i / SCAN_RAYS
            hit = space.segment_query_first((x, y), (x + far * math.cos(a), y + far * math.sin(a)), 0.0, filt)
            out.append(math.inf if hit is None else hit.alpha * SCAN_MAX_M)  # REP 117: +inf, nothing in range
        return out

    def publish_battery(self) -> None:
        msg = BatteryState()
        self._header(msg, "base_link")
        msg.voltage = float(self.body.battery_mv) / 1000.0
        msg.present = True
        msg.percentage = math.nan
        self.battery_pub.publish(msg)


def ros2_robots(site: Site, names: Sequence[str] | None = None) -> dict[str, Ros2Options]:
    out = {}
    for n in site.robot_nodes:
        if n.robot is not None and n.robot.driver == "ros2" and (not names or n.id in names):
            out[n.id] = parse(Ros2Options, n.robot.options)
    if names:
        missing = [r for r in names if r not in out]
        if missing:
            raise RunError(f"{site.path}: no ros2 robot {', '.join(missing)} in the site")
    if not out:
        raise RunError(f"{site.path}: the site has no ros2 robots to emulate")
    return out


class Emulator:
    """The world and every emulated base in it, its records to ``events``."""

    def __init__(self, site: Site, robots: dict[str, Ros2Options], *, layout: str, seed: int,
                 time_scale: float, events: Path | None, domain: int | None = None,
                 battery_mv: float = 8000.0, drain_mv_per_s: float = 4.0) -> None:
        self.site = site
        self.world = World(LAYOUTS[layout](), seed=seed, items=0, charger=False)
        self.time_scale = time_scale
        self.events = events.open("a", encoding="utf-8") if events else None
        self.world.on_breach = lambda rec: self.note(rec.pop("kind"), **rec)
        if domain is None:
            domains = {o.domain_id for o in robots.values()}
            if len(domains) > 1:
                raise RunError(f"{site.path}: the emulated robots are on several ROS domains "
                               f"({', '.join(sorted(map(str, domains)))}): emulate each domain's apart")
            domain = domains.pop()
        self.ctx = rclpy.Context()
        rclpy.init(context=self.ctx, domain_id=domain, signal_handler_options=SignalHandlerOptions.NO)
        self.executor = SingleThreadedExecutor(context=self.ctx)
        self.bases: dict[str, EmulatedBase] = {}
        slots = self.world.layout.slots
        for name, o in robots.items():
            slot = 1 + min(range(len(slots)), key=lambda k: math.hypot(slots[k][0] - o.home_x, slots[k][1] - o.home_y))
            body = self.world.add_robot(name, slot=slot, battery_mv=battery_mv, drain_mv_per_s=drain_mv_per_s)
            self.world.place(name, o.home_x, o.home_y, o.home_heading)
            node = rclpy.create_node(f"emulated_{name.replace('-', '_')}", context=self.ctx)
            self.executor.add_node(node)
            base = EmulatedBase(self.world, name, body, o, node)
            base.on_timeout = self._timed_out
            self.bases[name] = base
        self.world.step_hooks.append(self._step)
        self._every = {k: max(1, round(s / self.world.dt)) for k, s in
                       (("odom", ODOM_EVERY_S), ("scan", SCAN_EVERY_S), ("battery", BATTERY_EVERY_S))}
        self._thread = threading.Thread(target=self._spin, name="rclpy-emulator", daemon=True)
        self.lag_dropped_s = 0.0

    def note(self, kind: str, **fields: Any) -> None:
        rec = {"ts": time.time(), "kind": kind, "source": "ros2-emulator", **fields}
        if self.events is not None:
            self.events.write(json.dumps(rec) + "\n")
            self.events.flush()

    def _timed_out(self, base: EmulatedBase) -> None:
        rec = {"kind": "cmd_vel_timeout", "robot": base.name, "ts": time.time(),
               "sim_time_s": round(self.world.sim_time_s, 3)}
        print(json.dumps(rec), flush=True)
        self.note("cmd_vel_timeout", robot=base.name, sim_time_s=rec["sim_time_s"])

    def _spin(self) -> None:
        with contextlib.suppress(Exception):  # rclpy's shutdown ends the spin with its own error
            self.executor.spin()

    def _step(self) -> None:
        # the world calls this after each physics step: the command for the next one
        tick = self.world.tick
        for base in self.bases.values():
            base.update()
            if tick % self._every["odom"] == 0:
                base.publish_odom()
            if tick % self._every["scan"] == 0:
                base.publish_scan()
            if tick % self._every["battery"] == 0:
                base.publish_battery()

    def summary(self) -> dict[str, Any]:
        w = self.world
        return {"sim_time_s": round(w.sim_time_s, 2), "breaches": list(w.breaches),
                "lag_dropped_s": round(self.lag_dropped_s, 3),
                "robots": {n: {"pose": [round(v, 1) for v in r.pose], "battery_mv": round(r.battery_mv),
                               "zones": w.zone_of(n), "cmd_vel_timeouts": self.bases[n].timeouts}
                           for n, r in w.robots.items()}}

    async def _run_world(self) -> None:
        """The world paced to the wall clock; time this process lost (descheduled on a busy
        machine) is dropped, not caught up in a burst: a real base's controller runs on the
        wall clock, and a burst of world time would fire its cmd_vel timeout spuriously."""
        w = self.world
        w.time_scale = self.time_scale
        step_s = w.dt * self.time_scale
        due = time.monotonic()
        while True:
            w.step()
            due += step_s
            now = time.monotonic()
            if now - due > MAX_LAG_S:
                self.lag_dropped_s += now - due
                due = now
            await asyncio.sleep(max(0.0, due - now))

    async def run(self, stop: asyncio.Event) -> None:
        self._thread.start()
        for base in self.bases.values():  # the first odometry and scan at once: drivers connect on it
            base.publish_odom()
            base.publish_scan()
            base.publish_battery()
        world = asyncio.ensure_future(self._run_world())
        print(json.dumps({"kind": "ready", "robots": sorted(self.bases), "pid": os.getpid()}), flush=True)
        try:
            await stop.wait()
        finally:
            world.cancel()
            with contextlib.suppress(asyncio.CancelledError):
                await world
            self.note("world_summary", **self.summary())
            self.executor.shutdown(timeout_sec=1.0)
            rclpy.shutdown(context=self.ctx)
            self._thread.join(timeout=2.0)
            if self.events is not None:
                self.events.close()


async def _serve(args: argparse.Namespace) -> int:
    site = load_site(args.site)
    robots = ros2_robots(site, args.robots.split(",") if args.robots else None)
    layout = site.world.layout if site.world is not None else args.layout
    emu = Emulator(site, robots, layout=layout, seed=args.seed, time_scale=args.time_scale,
                   events=Path(args.events) if args.events else None, domain=args.domain_id)
    stop = asyncio.Event()
    loop = asyncio.get_running_loop()
    for sig in (signal.SIGINT, signal.SIGTERM):
        loop.add_signal_handler(sig, stop.set)
    await emu.run(stop)
    return 0


# -- the bench: the site's jobs on 1..N emulated robots -------------------------------------------
def read_records(path: Path) -> list[dict[str, Any]]:
    """The complete JSON object lines of ``path`` (a torn last line left out)."""
    out = []
    if path.exists():
        for line in path.read_text(encoding="utf-8", errors="replace").splitlines():
            with contextlib.suppress(ValueError):
                rec = json.loads(line)
                if isinstance(rec, dict):
                    out.append(rec)
    return out


def _site_for(path: str, domain: int) -> Site:
    data = read_toml(path)
    for node in data.get("nodes", []):
        if isinstance(node, dict) and node.get("driver") == "ros2":
            node["options"] = {**node.get("options", {}), "domain_id": domain}
    return site_from_dict(data, path)


def _start_emulator(site_file: str, robots: Sequence[str], *, domain: int, time_scale: float,
                    events: Path, layout: str) -> subprocess.Popen[bytes]:
    env = dict(os.environ, ROS_DOMAIN_ID=str(domain), PYTHONUNBUFFERED="1")
    out, err = events.with_suffix(".out"), events.with_suffix(".err")  # files: a full pipe would stall it
    with out.open("wb") as fout, err.open("wb") as ferr:
        proc = subprocess.Popen([sys.executable, "-m", "sim_backend.ros2_robot", site_file, "--robots", ",".join(robots),
                                 "--time-scale", str(time_scale), "--events", str(events), "--domain-id", str(domain),
                                 "--layout", layout], stdout=fout, stderr=ferr, env=env)
    deadline = time.monotonic() + 60
    while '"ready"' not in out.read_text(errors="replace"):
        if proc.poll() is not None or time.monotonic() > deadline:
            proc.kill()
            lines = err.read_text(errors="replace").strip().splitlines() or ["no output"]
            raise RunError(f"the ROS 2 emulator did not start: {lines[-1]}")
        time.sleep(0.05)
    return proc


def _stop(proc: subprocess.Popen[bytes]) -> None:
    if proc.poll() is None:
        proc.send_signal(signal.SIGINT)
        try:
            proc.wait(10)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait(5)


async def bench(site_file: str, counts: Sequence[int], *, time_scale: float, out_dir: Path,
                domain: int, layout: str = "drive-through") -> list[dict[str, Any]]:
    rows: list[dict[str, Any]] = []
    out_dir.mkdir(parents=True, exist_ok=True)
    for k in counts:
        site = restrict_robots(_site_for(site_file, domain), k)
        names = [n.id for n in site.robot_nodes]
        world_events = out_dir / f"world-robots-{k}.jsonl"
        world_events.unlink(missing_ok=True)
        events = out_dir / f"ros2-robots-{k}.jsonl"
        proc = _start_emulator(site_file, names, domain=domain, time_scale=time_scale, events=world_events,
                               layout=layout)
        try:
            res = await run_site(site, events_path=events, time_scale=time_scale)
        finally:
            _stop(proc)
        world = read_records(world_events)
        summary: dict[str, Any] = next((r for r in reversed(world) if r["kind"] == "world_summary"), {})
        report = check_records(res.records + [r for r in world if r["kind"] in ("collision", "zone_shared")])
        breaches = [r for r in world if r["kind"] in ("collision", "zone_shared")]
        rows.append({"robots": k, "done": len(res.done), "jobs": len(res.jobs), "failed": res.failed,
                     "makespan_s": round(makespan(res.records), 2), "wall_s": round(res.wall_s, 1),
                     "check": "ok" if report.ok else report.violations, "breaches": breaches,
                     "world_s": summary.get("sim_time_s"), "lag_dropped_s": summary.get("lag_dropped_s"),
                     "events": str(events), "world_events": str(world_events)})
        print(json.dumps({key: v for key, v in rows[-1].items() if key != "breaches"} | {"breaches": len(breaches)}),
              flush=True)
    base = rows[0]["makespan_s"] if rows and rows[0]["robots"] == 1 else None
    for row in rows:
        row["speedup"] = round(base / row["makespan_s"], 2) if base and row["makespan_s"] else None
    return rows


def main(argv: list[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    prog = "python -m sim_backend.ros2_robot"
    if argv[:1] == ["bench"]:
        p = argparse.ArgumentParser(prog=f"{prog} bench", description="the site's jobs on 1..N emulated ROS 2 robots")
        p.add_argument("site")
        p.add_argument("--robots", type=lambda s: [int(x) for x in s.split(",")], default=[1, 2, 3, 4])
        p.add_argument("--time-scale", type=float, default=0.5)
        p.add_argument("--domain-id", type=int, default=int(os.environ.get("ROS_DOMAIN_ID") or 0) or 42)
        p.add_argument("--out", default="teop-runs/ros2-bench")
        p.add_argument("--json", default=None, help="write the rows here")
        args = p.parse_args(argv[1:])
        try:
            rows = asyncio.run(bench(args.site, args.robots, time_scale=args.time_scale, out_dir=Path(args.out),
                                     domain=args.domain_id))
        except TeopError as exc:
            print(f"{prog}: error: {exc}", file=sys.stderr)
            return 2
        print("robots  makespan_s  speedup  done  check  breaches  emulator_lag_s")
        for r in rows:
            print(f"{r['robots']:>6}  {r['makespan_s']:>10}  {r.get('speedup') or '-':>7}  "
                  f"{r['done']}/{r['jobs']}  {'ok' if r['check'] == 'ok' else 'FAIL'}  {len(r['breaches']):>8}  "
                  f"{r.get('lag_dropped_s')}")
        if args.json:
            Path(args.json).write_text(json.dumps(rows, indent=1))
        return 0 if all(r["check"] == "ok" and not r["breaches"] and r["done"] == r["jobs"] for r in rows) else 1
    p = argparse.ArgumentParser(prog=prog, description=(__doc__ or "").split("\n")[0])
    p.add_argument("site", help="the site file: its ros2 robots are emulated, each at its home pose")
    p.add_argument("--robots", default="", help="only these robots (comma-separated ids)")
    p.add_argument("--time-scale", type=float, default=1.0, help="real seconds per simulated second")
    p.add_argument("--layout", default="drive-through", choices=sorted(LAYOUTS),
                   help="the floor when the site has no [world]")
    p.add_argument("--seed", type=int, default=7)
    p.add_argument("--domain-id", type=int, default=None, help="ROS_DOMAIN_ID (overrides the robots' option)")
    p.add_argument("--events", default=None, help="append the world's records here (JSON Lines)")
    args = p.parse_args(argv)
    if IMPORT_ERROR:
        print(f"{prog}: error: {IMPORT_ERROR}", file=sys.stderr)
        return 2
    try:
        return asyncio.run(_serve(args))
    except TeopError as exc:
        print(f"{prog}: error: {exc}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
