"""``teop ros2 bridge SITE --connect EP``: the site in ROS tools (extra ``[ros2]``).

Attached to a running site like the console (:func:`~teop_hw.site_api.open_remote`), it
publishes, every ``--every`` seconds:

* ``diagnostics`` (diagnostic_msgs/DiagnosticArray): one status per robot, ``teop/<robot>``,
  with its state (S1* or S^T), job, task, battery, threshold, link and pool; OK in the pool,
  WARN out of it, ERROR held or lost (what ``rqt_robot_monitor`` shows);
* ``teop/zones`` (visualization_msgs/MarkerArray): each zone of the floor as a flat cube, in
  its holder's job colour (the console's colours) while held, grey while free, with a label
  naming the holder; robots with a pose as arrows (RViz, fixed frame ``--frame``).

and serves, per robot, ``teop/<robot>/drain`` and ``teop/<robot>/resume`` (std_srvs/Trigger)
through the same acknowledged control facade as the console: ``success`` is the site's
acknowledgement, ``message`` its words (or the refusal's reason).

rclpy blocks in its executor, so the node spins in its own thread with its own context; a
service call is handed to the asyncio loop and waited for (at most ``CALL_TIMEOUT_S``).
"""

from __future__ import annotations

import asyncio
import concurrent.futures
import contextlib
import math
import signal
import threading
from dataclasses import dataclass
from typing import Any, Callable, Coroutine, Sequence

from sim_backend.layout import LAYOUTS
from tui.widgets.colours import job_colour
from tui.widgets.tables import pool_text

from .errors import ConfigError, TeopError
from .model import Site
from .site_api import SiteControl, SiteState, open_remote

try:  # the [ros2] extra
    import rclpy
    from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue
    from geometry_msgs.msg import Point
    from rclpy.executors import ExternalShutdownException, SingleThreadedExecutor
    from rclpy.signals import SignalHandlerOptions
    from std_srvs.srv import Trigger
    from visualization_msgs.msg import Marker, MarkerArray
    IMPORT_ERROR = ""
except ImportError as exc:  # depends on the install
    IMPORT_ERROR = (f"teop ros2 bridge needs rclpy and the ROS 2 messages ({exc}): "
                    "pip install 'teop-hw[ros2]'")

CALL_TIMEOUT_S = 10.0
FREE_RGBA = (0.55, 0.55, 0.55, 0.35)
HELD_ALPHA = 0.8
ZONE_HEIGHT_M = 0.02
GRID_STEP_M = 0.6  # sites without a floor: their zones in a row, this far apart


@dataclass(frozen=True)
class BridgeOptions:
    domain_id: int | None = None
    frame: str = "map"
    every_s: float = 0.5
    namespace: str = "teop"
    diagnostics_topic: str = "diagnostics"


def _rgba(hex_colour: str, alpha: float) -> tuple[float, float, float, float]:
    return (int(hex_colour[1:3], 16) / 255.0, int(hex_colour[3:5], 16) / 255.0,
            int(hex_colour[5:7], 16) / 255.0, alpha)


def zone_boxes(site: Site) -> dict[str, tuple[float, float, float, float]]:
    """Each resource's box on the floor, metres (x0, y0, x1, y1): from the site's layout, or a
    row of equal squares for a site without a floor (the markers still say who holds what)."""
    layout = LAYOUTS[site.world.layout]() if site.world is not None and site.world.layout in LAYOUTS else None
    boxes: dict[str, tuple[float, float, float, float]] = {}
    for i, res in enumerate(sorted(site.resources)):
        if layout is not None and res in layout.zones:
            x0, y0, x1, y1 = layout.zones[res]
            boxes[res] = (x0 / 100.0, y0 / 100.0, x1 / 100.0, y1 / 100.0)
        else:
            x = i * GRID_STEP_M
            boxes[res] = (x, -GRID_STEP_M, x + GRID_STEP_M * 0.8, -GRID_STEP_M * 0.2)
    return boxes


def zone_holders(state: SiteState) -> dict[str, tuple[str, str]]:
    """resource -> (agent, job) for every zone held now."""
    out: dict[str, tuple[str, str]] = {}
    for res, agent_id in state.held.items():
        agent = state.agents.get(agent_id)
        out[res] = (agent_id, agent.job if agent is not None else "")
    for robot, holds in state.holds.items():  # out of service there, still holding
        for h in holds:
            for z in h.get("resources") or []:
                out.setdefault(str(z), (robot, str(h.get("job") or "")))
    return out


def robot_statuses(state: SiteState) -> list[dict[str, Any]]:
    """One status per robot: level (0 OK, 1 WARN, 2 ERROR), message and key-values."""
    out = []
    for rid, r in sorted(state.robots.items()):
        holds = state.holds.get(rid) or []
        pool = pool_text(r, holds)
        level = 2 if holds or r.lost else 0 if r.in_pool else 1
        values = {"state": r.state, "job": r.job or "", "task": r.task or "",
                  "battery_mv": f"{r.battery_mv:.0f}" if r.battery_mv is not None else "",
                  "threshold_mv": f"{r.threshold_mv:.0f}" if r.threshold_mv else "",
                  "link": r.link or ("up" if r.host_up else "down"), "pool": pool,
                  "tasks_done": str(r.tasks_done)}
        words = [r.state] + ([f"job {r.job}"] if r.job else []) + ([f"task {r.task}"] if r.task else [])
        out.append({"robot": rid, "level": level, "message": " · ".join(words + [f"pool {pool}"]),
                    "values": values})
    return out


class Bridge:
    """The ROS node: publishers, per-robot services, its own rclpy context and thread."""

    def __init__(self, control: SiteControl, opts: BridgeOptions, loop: asyncio.AbstractEventLoop) -> None:
        if IMPORT_ERROR:
            raise ConfigError("<command line>", "ros2 bridge", IMPORT_ERROR)
        self.control, self.opts, self.loop = control, opts, loop
        self.site = control.site
        self.boxes = zone_boxes(self.site)
        self.ctx = rclpy.Context()
        try:
            rclpy.init(context=self.ctx, domain_id=opts.domain_id, signal_handler_options=SignalHandlerOptions.NO)
            self.node = rclpy.create_node("teop_bridge", namespace="/", context=self.ctx)
        except Exception as exc:  # rclpy's RCLError and kin: translated at the boundary
            with contextlib.suppress(Exception):
                rclpy.shutdown(context=self.ctx)
            raise ConfigError("<command line>", "--domain-id", f"cannot start ROS 2: {exc}") from None
        ns = opts.namespace.strip("/")
        self.diag_pub = self.node.create_publisher(DiagnosticArray, opts.diagnostics_topic, 10)
        self.zone_pub = self.node.create_publisher(MarkerArray, f"{ns}/zones", 10)
        self.services = []
        for robot in sorted(n.id for n in self.site.robot_nodes):
            for action in ("drain", "resume"):
                self.services.append(self.node.create_service(
                    Trigger, f"{ns}/{robot}/{action}", self._handler(robot, action)))
        self.executor = SingleThreadedExecutor(context=self.ctx)
        self.executor.add_node(self.node)
        self.thread = threading.Thread(target=self._spin, name="rclpy-bridge", daemon=True)
        self.thread.start()

    def _spin(self) -> None:
        with contextlib.suppress(ExternalShutdownException):
            self.executor.spin()

    def _handler(self, robot: str, action: str) -> Callable[[Any, Any], Any]:
        call: Callable[[str], Coroutine[Any, Any, str]] = getattr(self.control, action)

        def handle(_request: Any, response: Any) -> Any:
            fut = asyncio.run_coroutine_threadsafe(call(robot), self.loop)
            try:
                response.message = fut.result(timeout=CALL_TIMEOUT_S)
                response.success = True
            except TeopError as exc:  # the site's refusal, one line
                response.success, response.message = False, str(exc)
            except concurrent.futures.TimeoutError:
                fut.cancel()
                response.success = False
                response.message = f"{action} {robot}: no acknowledgement within {CALL_TIMEOUT_S:.0f} s"
            return response

        return handle

    # -- messages ------------------------------------------------------------------------------------
    def diagnostics(self, state: SiteState) -> Any:
        msg = DiagnosticArray()
        msg.header.stamp = self.node.get_clock().now().to_msg()
        for s in robot_statuses(state):
            st = DiagnosticStatus()
            st.level = bytes([s["level"]])
            st.name, st.hardware_id, st.message = f"teop/{s['robot']}", s["robot"], s["message"]
            st.values = [KeyValue(key=k, value=v) for k, v in s["values"].items()]
            msg.status.append(st)
        return msg

    def markers(self, state: SiteState) -> Any:
        stamp = self.node.get_clock().now().to_msg()
        jobs = list(state.jobs)
        holders = zone_holders(state)
        out = MarkerArray()
        for i, (res, (x0, y0, x1, y1)) in enumerate(sorted(self.boxes.items())):
            holder = holders.get(res)
            rgba = _rgba(job_colour(jobs, holder[1]), HELD_ALPHA) if holder else FREE_RGBA
            cube = self._marker(stamp, "teop_zones", i, Marker.CUBE)
            cube.pose.position.x, cube.pose.position.y = (x0 + x1) / 2, (y0 + y1) / 2
            cube.pose.position.z = ZONE_HEIGHT_M / 2
            cube.scale.x, cube.scale.y, cube.scale.z = max(abs(x1 - x0), 0.01), max(abs(y1 - y0), 0.01), ZONE_HEIGHT_M
            cube.color.r, cube.color.g, cube.color.b, cube.color.a = rgba
            label = self._marker(stamp, "teop_zone_labels", i, Marker.TEXT_VIEW_FACING)
            label.pose.position.x, label.pose.position.y = cube.pose.position.x, cube.pose.position.y
            label.pose.position.z = 0.15
            label.scale.z = 0.08
            label.color.r = label.color.g = label.color.b = label.color.a = 1.0
            label.text = f"{res}: {holder[0]} ({holder[1]})" if holder else f"{res}: free"
            out.markers += [cube, label]
        robots = sorted(state.robots)
        for i, rid in enumerate(robots):
            r = state.robots[rid]
            if r.pose is None:
                continue
            x, y, h = r.pose
            arrow = self._marker(stamp, "teop_robots", i, Marker.ARROW)
            arrow.points = [Point(x=x / 100.0, y=y / 100.0, z=0.05),
                            Point(x=x / 100.0 + 0.15 * math.cos(math.radians(h)),
                                  y=y / 100.0 + 0.15 * math.sin(math.radians(h)), z=0.05)]
            arrow.scale.x, arrow.scale.y, arrow.scale.z = 0.04, 0.08, 0.08
            colour = job_colour(jobs, r.job) if r.job else "#ffffff"
            arrow.color.r, arrow.color.g, arrow.color.b, arrow.color.a = _rgba(colour, 1.0)
            out.markers.append(arrow)
        return out

    def _marker(self, stamp: Any, ns: str, i: int, kind: int) -> Any:
        m = Marker()
        m.header.frame_id, m.header.stamp = self.opts.frame, stamp
        m.ns, m.id, m.type, m.action = ns, i, kind, Marker.ADD
        m.pose.orientation.w = 1.0
        return m

    def publish(self, state: SiteState) -> None:
        self.diag_pub.publish(self.diagnostics(state))
        self.zone_pub.publish(self.markers(state))

    def close(self) -> None:
        self.executor.shutdown(timeout_sec=1.0)
        with contextlib.suppress(Exception):
            self.node.destroy_node()
        with contextlib.suppress(Exception):
            rclpy.shutdown(context=self.ctx)
        self.thread.join(timeout=2.0)


async def run_bridge(site: Site, connect: Sequence[str], opts: BridgeOptions, *, time_scale: float = 1.0,
                     stop: asyncio.Event | None = None) -> None:
    """Attach to the site and keep ROS up to date until Ctrl-C / SIGTERM (or ``stop``)."""
    if IMPORT_ERROR:
        raise ConfigError("<command line>", "ros2 bridge", IMPORT_ERROR)
    stop = stop or asyncio.Event()
    loop = asyncio.get_running_loop()
    async with open_remote(site, connect, time_scale=time_scale) as control:
        sub = control.events.subscribe()
        state = sub.snapshot

        async def follow() -> None:
            async for rec in sub:
                state.apply(rec)

        follower = asyncio.ensure_future(follow())
        bridge = await asyncio.to_thread(Bridge, control, opts, loop)
        for sig in (signal.SIGINT, signal.SIGTERM):
            loop.add_signal_handler(sig, stop.set)
        ns = opts.namespace.strip("/")
        print(f"bridge for {site.name} at {', '.join(connect)} up: {opts.diagnostics_topic}, {ns}/zones, "
              f"{ns}/<robot>/drain|resume (domain {opts.domain_id if opts.domain_id is not None else 'default'}); "
              "Ctrl-C stops", flush=True)
        try:
            while not stop.is_set():
                bridge.publish(state)
                with contextlib.suppress(asyncio.TimeoutError):
                    await asyncio.wait_for(stop.wait(), opts.every_s)
        finally:
            for sig in (signal.SIGINT, signal.SIGTERM):
                loop.remove_signal_handler(sig)
            follower.cancel()
            sub.close()
            await asyncio.to_thread(bridge.close)
