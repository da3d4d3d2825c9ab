"""A ROS 2 robot reached over DDS: ``driver = "ros2"`` (extra ``[ros2]``).

The standard TurtleBot interface by default, every topic an option (:class:`Ros2Options`):
``geometry_msgs/Twist`` on ``cmd_vel``; ``nav_msgs/Odometry`` on ``odom`` (pose, and wheel
rotations worked out from it for ``drive``/``turn``/``follow_wall``); ``sensor_msgs/LaserScan``
on ``scan`` (the range ahead and to each side at configurable angles); and
``sensor_msgs/BatteryState`` on ``battery_state`` (volts to mV).

Self-stop: while the robot moves, a timer in the rclpy thread repeats the last velocity at
``stream_hz`` until ``deadman_s`` after the host's last command, then publishes zero (so a
stalled event loop stops the stream). Zero is published on stop, at the end of every step
(the behaviours stop in ``finally``) and on lease loss (the host stops the driver). What the
robot does when the stream stops altogether (the host killed) is its base's own timeout:
ros2_control's ``diff_drive_controller`` brakes after ``cmd_vel_timeout`` (0.5 s by default),
``kobuki_node`` after its ``cmd_vel_timeout`` (0.6 s); a base without one drives on, so check
that yours has it (``sim_backend/ros2_robot.py`` emulates the 0.5 s one).

Link state from the age of the last odometry: older than ``stale_s`` is degraded, three times
that (or no publisher left on ``odom``) lost. The robot has no floor sensor and no claw:
``follow_line``, colour markers and ``claw`` are refused at site load.

rclpy blocks in its executor: each robot has its own rclpy context (its domain), node and a
spinning thread; the event loop only reads the latest messages and waits on events.
"""

from __future__ import annotations

import asyncio
import contextlib
import math
import threading
import time
from typing import Any, Mapping

from teop_hw.errors import DriverError

from .base import LinkState, RobotDriver
from .options import Ros2Options

try:  # the [ros2] extra; without it a site still loads (capabilities are checked by class)
    import rclpy
    from geometry_msgs.msg import Twist
    from nav_msgs.msg import Odometry
    from rclpy.executors import ExternalShutdownException, SingleThreadedExecutor
    from rclpy.qos import qos_profile_sensor_data
    from rclpy.signals import SignalHandlerOptions
    from sensor_msgs.msg import BatteryState, LaserScan
    IMPORT_ERROR = ""
except ImportError as exc:  # pragma: no cover - depends on the install
    IMPORT_ERROR = (f"the ros2 driver needs rclpy and the ROS 2 messages ({exc}): "
                    "pip install 'teop-hw[ros2]' and run teop from that venv's python "
                    "(its ros_wheels_bootstrapper sets LD_LIBRARY_PATH)")

RANGE_NONE_CM = 255.0  # what the driver interface reports when nothing is in range


def yaw_of(q: Any) -> float:
    """The heading (rad) of a quaternion (REP 103: z up, anticlockwise)."""
    return math.atan2(2.0 * (q.w * q.z + q.x * q.y), 1.0 - 2.0 * (q.y * q.y + q.z * q.z))


def scan_range_cm(scan: Any, angle_deg: float, cone_deg: float = 0.0) -> float:
    """The nearest return of ``scan`` within ``cone_deg`` of ``angle_deg``, in cm (REP 117:
    +inf / NaN is nothing in range, -inf too near to measure)."""
    n = len(scan.ranges)
    if n == 0 or scan.angle_increment == 0:
        return RANGE_NONE_CM
    best = math.inf
    inc = scan.angle_increment
    steps = max(0, int(math.radians(cone_deg) / abs(inc)))
    centre = round((math.radians(angle_deg) - scan.angle_min) / inc)
    full = abs(inc) * n >= 2 * math.pi - 1.5 * abs(inc)
    for k in range(centre - steps, centre + steps + 1):
        i = k % n if full else k
        if not 0 <= i < n:
            continue
        r = scan.ranges[i]
        if math.isnan(r) or r == math.inf:
            continue
        if r == -math.inf or r < scan.range_min:
            r = 0.0
        elif r > scan.range_max:
            continue
        best = min(best, r)
    return RANGE_NONE_CM if best == math.inf else min(RANGE_NONE_CM, best * 100.0)


def _topic(namespace: str, name: str) -> str:
    if name.startswith("/") or not namespace:
        return name
    return namespace.rstrip("/") + "/" + name


class Ros2Robot(RobotDriver):
    def __init__(self, robot_id: str, opts: Ros2Options, *, world: Any = None) -> None:
        super().__init__(robot_id)
        self.opts = opts
        self.track_cm = opts.track_m * 100.0
        self.bumper_cm = opts.bumper_cm
        self._lock = threading.Lock()
        self._ctx: Any = None
        self._node: Any = None
        self._executor: Any = None
        self._thread: threading.Thread | None = None
        self._pub: Any = None
        self._loop: asyncio.AbstractEventLoop | None = None
        self._odom_event: asyncio.Event | None = None
        self._connected = False
        # the latest messages (written by the rclpy thread)
        self._odom_at = 0.0  # monotonic
        self._pose: tuple[float, float, float] | None = None  # odom frame: m, m, rad
        self._scan: Any = None
        self._battery_v: float | None = None
        self._odom_seq = 0
        self._periods: list[float] = []
        # wheel rotations worked out from the odometry (drive by cm, turn by angle)
        self._wheels_cm = [0.0, 0.0]
        # the command stream (read by the rclpy timer)
        self._cmd = (0.0, 0.0)
        self._cmd_until = 0.0
        self._moving = False
        self.published = 0

    # -- the rclpy side (its own thread) ---------------------------------------------------------
    def _on_odom(self, msg: Any) -> None:
        p = msg.pose.pose
        pose = (p.position.x, p.position.y, yaw_of(p.orientation))
        now = time.monotonic()
        with self._lock:
            if self._pose is not None:
                dx, dy = pose[0] - self._pose[0], pose[1] - self._pose[1]
                ds = dx * math.cos(self._pose[2]) + dy * math.sin(self._pose[2])
                dth = math.atan2(math.sin(pose[2] - self._pose[2]), math.cos(pose[2] - self._pose[2]))
                half = dth * self.opts.track_m / 2
                self._wheels_cm[0] += (ds - half) * 100.0
                self._wheels_cm[1] += (ds + half) * 100.0
                if self._odom_at:
                    self._periods = (self._periods + [now - self._odom_at])[-20:]
            self._pose = pose
            self._odom_at = now
            self._odom_seq += 1
        loop, ev = self._loop, self._odom_event
        if loop is not None and ev is not None:
            with contextlib.suppress(RuntimeError):  # the loop closed under us
                loop.call_soon_threadsafe(ev.set)

    def _on_scan(self, msg: Any) -> None:
        with self._lock:
            self._scan = msg

    def _on_battery(self, msg: Any) -> None:
        if math.isfinite(msg.voltage) and msg.voltage > 0:
            with self._lock:
                self._battery_v = float(msg.voltage)

    def _publish(self, v: float, w: float) -> None:
        msg = Twist()
        msg.linear.x = float(v)
        msg.angular.z = float(w)
        if self._pub is not None:
            self._pub.publish(msg)
            self.published += 1

    def _stream(self) -> None:
        """The command stream: repeat the velocity until its deadline, then zero once."""
        with self._lock:  # published under the lock: a stop never overtakes a repeat
            moving, cmd, until = self._moving, self._cmd, self._cmd_until
            if moving and time.monotonic() >= until:
                self._moving = False
                cmd = (0.0, 0.0)
            if moving:
                self._publish(*cmd)

    def _spin(self) -> None:
        with contextlib.suppress(ExternalShutdownException, Exception):
            self._executor.spin()

    # -- required -------------------------------------------------------------------------------
    async def connect(self) -> None:
        if self._connected:
            return
        if IMPORT_ERROR:
            raise DriverError(self.robot_id, IMPORT_ERROR)
        o = self.opts
        self._loop = asyncio.get_running_loop()
        self._odom_event = asyncio.Event()
        try:
            self._ctx = rclpy.Context()
            # no signal handlers: the host's own handle SIGINT/SIGTERM (and stop the robot)
            rclpy.init(context=self._ctx, domain_id=o.domain_id, signal_handler_options=SignalHandlerOptions.NO)
            self._node = rclpy.create_node(f"teop_{self.robot_id.replace('-', '_')}", context=self._ctx)
            ns = o.namespace
            self._pub = self._node.create_publisher(Twist, _topic(ns, o.cmd_vel), 10)
            self._node.create_subscription(Odometry, _topic(ns, o.odom), self._on_odom, 10)
            self._node.create_subscription(LaserScan, _topic(ns, o.scan), self._on_scan, qos_profile_sensor_data)
            self._node.create_subscription(BatteryState, _topic(ns, o.battery_state), self._on_battery,
                                           qos_profile_sensor_data)
            self._node.create_timer(1.0 / o.stream_hz, self._stream)
            self._executor = SingleThreadedExecutor(context=self._ctx)
            self._executor.add_node(self._node)
        except Exception as exc:  # rclpy's RCLError and kin: translated at the boundary
            self._teardown()
            raise DriverError(self.robot_id, f"cannot start ROS 2 (domain {o.domain_id}): {exc}") from None
        self._thread = threading.Thread(target=self._spin, name=f"rclpy-{self.robot_id}", daemon=True)
        self._thread.start()
        deadline = time.monotonic() + o.connect_timeout_s
        while self._pose is None:
            if time.monotonic() > deadline:
                topic = _topic(o.namespace, o.odom)
                await asyncio.to_thread(self._teardown)
                raise DriverError(self.robot_id, f"no odometry on {topic} within {o.connect_timeout_s:g} s "
                                                 f"(ROS_DOMAIN_ID {o.domain_id if o.domain_id is not None else 'from the environment'})")
            await self._wait_odom(0.2)
        self._connected = True
        self._publish(0.0, 0.0)  # a robot we take over must not resume an old command

    def _teardown(self) -> None:
        if self._executor is not None:
            with contextlib.suppress(Exception):
                self._executor.shutdown(timeout_sec=1.0)
        if self._ctx is not None:
            with contextlib.suppress(Exception):
                rclpy.shutdown(context=self._ctx)
        if self._thread is not None:
            self._thread.join(timeout=2.0)
        if self._node is not None:
            with contextlib.suppress(Exception):
                self._node.destroy_node()
        self._ctx = self._node = self._executor = self._thread = self._pub = None

    async def close(self) -> None:
        if self._ctx is None:
            return
        with self._lock, contextlib.suppress(Exception):
            self._moving = False
            self._publish(0.0, 0.0)
        await asyncio.sleep(0.05)  # let DDS carry the zero before the participant goes
        self._connected = False
        await asyncio.to_thread(self._teardown)

    def link_state(self) -> LinkState:
        if not self._connected:
            return LinkState.DISCONNECTED
        age = time.monotonic() - self._odom_at
        if age > 3 * self.opts.stale_s:
            return LinkState.LOST
        return LinkState.DEGRADED if age > self.opts.stale_s else LinkState.OK

    async def battery_mv(self) -> int:
        deadline = time.monotonic() + self.opts.stale_s * 3
        while self._battery_v is None:
            if time.monotonic() > deadline:
                raise DriverError(self.robot_id, f"no BatteryState on {_topic(self.opts.namespace, self.opts.battery_state)}")
            await asyncio.sleep(0.05)
        return round(self._battery_v * 1000.0)

    def battery_reading_mv(self) -> float | None:
        v = self._battery_v
        return None if v is None or self.link_state() is LinkState.LOST else v * 1000.0

    # -- capabilities -------------------------------------------------------------------------
    async def info(self) -> Mapping[str, Any]:
        x, y, h = await self.floor_pose()
        o = self.opts
        return {"driver": "ros2", "device": f"DDS domain {o.domain_id if o.domain_id is not None else 'env'}, "
                                            f"{_topic(o.namespace, o.cmd_vel)}",
                "pose": f"({x:.1f}, {y:.1f}) cm, {h:.0f} deg", "link": self.link_state().value}

    def _check_link(self, what: str) -> None:
        if not self._connected:
            raise DriverError(self.robot_id, f"{what}: not connected")
        if self.link_state() is LinkState.LOST:
            raise DriverError(self.robot_id, f"{what}: link lost (no odometry for "
                                             f"{time.monotonic() - self._odom_at:.1f} s)")

    async def set_wheel_speeds(self, left_pct: float, right_pct: float) -> None:
        self._check_link("set wheel speeds")
        left = max(-100.0, min(100.0, float(left_pct))) / 100.0 * self.opts.max_speed_m_s
        right = max(-100.0, min(100.0, float(right_pct))) / 100.0 * self.opts.max_speed_m_s
        v, w = (left + right) / 2, (right - left) / self.opts.track_m
        with self._lock:
            self._cmd = (v, w)
            self._cmd_until = time.monotonic() + self.opts.deadman_s
            self._moving = bool(v or w)
            self._publish(v, w)

    async def stop(self) -> None:
        with self._lock:
            self._moving = False
            self._cmd = (0.0, 0.0)
            self._publish(0.0, 0.0)

    async def _range(self, angle_deg: float, cone_deg: float) -> float:
        deadline = time.monotonic() + 3 * self.opts.stale_s  # the first scan may follow the odometry
        while (scan := self._scan) is None:
            if time.monotonic() > deadline:
                raise DriverError(self.robot_id, f"no LaserScan on {_topic(self.opts.namespace, self.opts.scan)}")
            await asyncio.sleep(0.02)
        return scan_range_cm(scan, angle_deg, cone_deg)

    async def distance_cm(self) -> float:
        self._check_link("measure distance")
        return await self._range(self.opts.front_deg, self.opts.front_cone_deg)

    async def side_distance_cm(self, side: str) -> float:
        self._check_link(f"measure distance to the {side}")
        return await self._range(self.opts.left_deg if side == "left" else self.opts.right_deg, 0.0)

    async def wheel_odometry_deg(self) -> tuple[float, float]:
        self._check_link("count wheel rotations")
        per_deg = math.pi * self.wheel_diameter_cm / 360.0
        with self._lock:
            left, right = self._wheels_cm
        return left / per_deg, right / per_deg

    async def floor_pose(self) -> tuple[float, float, float]:
        self._check_link("read its pose")
        with self._lock:
            pose = self._pose
        assert pose is not None  # connect waited for the first odometry
        o = self.opts
        h = math.radians(o.home_heading)
        x, y = pose[0] * 100.0, pose[1] * 100.0
        return (o.home_x + x * math.cos(h) - y * math.sin(h), o.home_y + x * math.sin(h) + y * math.cos(h),
                math.degrees(h + pose[2]) % 360.0)

    async def _wait_odom(self, timeout: float) -> bool:
        assert self._odom_event is not None
        self._odom_event.clear()
        try:
            await asyncio.wait_for(self._odom_event.wait(), timeout)
        except asyncio.TimeoutError:
            return False
        return True

    async def control_tick(self) -> None:
        """The next odometry message: a closed loop sees each sample once."""
        self._check_link("wait for odometry")
        if self._periods:
            self.control_period_s = sorted(self._periods)[len(self._periods) // 2]
        if not await self._wait_odom(3 * self.opts.stale_s):
            raise DriverError(self.robot_id, f"no odometry for {3 * self.opts.stale_s:g} s (link lost)")


__all__ = ["Ros2Robot", "scan_range_cm", "yaw_of"]
