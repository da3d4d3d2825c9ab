"""Typed driver options: one msgspec model per driver class, validated once at site load.

A site file's ``options = {...}`` table of a robot is converted into its driver's model;
a wrong type, a value out of range or an unknown key becomes ``(field, reason)``, which
the config loader turns into one line naming the robot and the option.
"""

from __future__ import annotations

import re
from typing import Annotated, Any, Literal, Mapping, TypeVar, get_args, get_origin, get_type_hints

import msgspec

Pct = Annotated[float, msgspec.Meta(ge=0, le=100)]
Millivolts = Annotated[float, msgspec.Meta(ge=0, le=20000)]
Seconds = Annotated[float, msgspec.Meta(gt=0, le=3600)]
Slot = Annotated[int, msgspec.Meta(ge=1, le=64)]
NxtInput = Annotated[int, msgspec.Meta(ge=1, le=4)]
I2cAddress = Annotated[int, msgspec.Meta(ge=0x02, le=0xFE, multiple_of=2)]
Side = Literal["left", "right"]


class Options(msgspec.Struct, forbid_unknown_fields=True, kw_only=True):
    """Fields every robot may carry: program parameters (``count = "$bay_count"``)."""

    bay_count: Annotated[int, msgspec.Meta(ge=1, le=64)] | None = None

    def problem(self) -> tuple[str, str] | None:
        """A conflict between fields, as (field, reason), or None."""
        return None


class TimedOptions(Options):
    data_size: Annotated[int, msgspec.Meta(ge=1, le=10_000_000)] = 2000
    seed: str | int | None = None
    battery_mv: Millivolts = 8000
    fail_op: str | None = None


class SimOptions(Options):
    slot: Slot
    battery_mv: Millivolts = 8000
    drain_mv_per_s: Annotated[float, msgspec.Meta(ge=0, le=10000)] = 4.0


class WorldOptions(Options):
    """A robot of a world server (``teop world``), driven over its socket (``teop host --world``)."""

    socket: str
    """The world server's Unix socket path."""
    slot: Slot
    battery_mv: Millivolts = 8000
    drain_mv_per_s: Annotated[float, msgspec.Meta(ge=0, le=10000)] = 4.0
    deadman_s: Annotated[float, msgspec.Meta(ge=0.02, le=10)] = 0.1
    """The robot stops on its own this long (world time) after the last wheel command: five
    control periods, 3 cm at full speed, so a frozen host's robot stays on its line."""
    call_timeout_s: Seconds = 2.0
    link_timeout_s: Seconds = 3.0
    reconnect_max_s: Seconds = 2.0


class Ros2Options(Options):
    """A ROS 2 robot reached over DDS (``driver = "ros2"``): the TurtleBot interface by default."""

    namespace: str = ""
    """Prefix of the robot's topics (``/tb3_1`` makes ``/tb3_1/cmd_vel``); empty: none."""
    domain_id: Annotated[int, msgspec.Meta(ge=0, le=232)] | None = None
    """ROS_DOMAIN_ID of the robot's DDS network (None: the environment's, else 0)."""
    cmd_vel: str = "cmd_vel"
    odom: str = "odom"
    scan: str = "scan"
    battery_state: str = "battery_state"
    max_speed_m_s: Annotated[float, msgspec.Meta(gt=0, le=5)] = 0.22
    """Linear speed at speed_pct 100 (a TurtleBot 3 Burger's maximum: 0.22 m/s)."""
    track_m: Annotated[float, msgspec.Meta(gt=0, le=2)] = 0.11
    """Distance between the wheels (turns are commanded as wheel speeds over it)."""
    front_deg: Annotated[float, msgspec.Meta(ge=-180, le=180)] = 0.0
    """Scan angle read as the range ahead (0: straight ahead, REP 103)."""
    front_cone_deg: Annotated[float, msgspec.Meta(ge=0, le=90)] = 10.0
    """Half-width of the cone ahead whose nearest return is the range ahead."""
    left_deg: Annotated[float, msgspec.Meta(ge=-180, le=180)] = 90.0
    right_deg: Annotated[float, msgspec.Meta(ge=-180, le=180)] = -90.0
    bumper_cm: Annotated[float, msgspec.Meta(ge=0, le=200)] = 12.0
    """``goto`` waits while something is this near ahead (in the direction it drives)."""
    home_x: float = 0.0
    """Where the robot's odometry starts (its bay slot), in the floor frame (cm, cm, deg)."""
    home_y: float = 0.0
    home_heading: Annotated[float, msgspec.Meta(ge=-360, le=360)] = 0.0
    stream_hz: Annotated[float, msgspec.Meta(ge=1, le=200)] = 20.0
    """cmd_vel is repeated at this rate while the robot moves (a command stream)."""
    deadman_s: Annotated[float, msgspec.Meta(ge=0.02, le=10)] = 0.3
    """The stream stops (zero velocity published) this long after the host's last command."""
    stale_s: Annotated[float, msgspec.Meta(gt=0, le=60)] = 1.0
    """Odometry older than this makes the link degraded; three times this, lost."""
    connect_timeout_s: Seconds = 10.0
    """How long connect waits for the first odometry."""

    def problem(self) -> tuple[str, str] | None:
        for name in ("namespace", "cmd_vel", "odom", "scan", "battery_state"):
            value = getattr(self, name)
            if value and not re.fullmatch(r"/?[A-Za-z_~][A-Za-z0-9_/]*", value):
                return name, f"{value!r} is not a ROS topic name"
        return None


class LinkOptions(Options):
    """How a driver over a real link times out, notices trouble and reconnects."""

    call_timeout_s: Seconds = 2.0
    """Longest wait for one reply before the link counts as lost."""
    link_timeout_s: Seconds = 3.0
    """How long a call waits for a lost link to come back before the task fails."""
    degraded_ms: Annotated[float, msgspec.Meta(gt=0, le=60000)] = 250.0
    """A reply slower than this (median of the last few) marks the link degraded."""
    reconnect_max_s: Seconds = 5.0
    """Ceiling of the reconnect back-off (it starts at 0.1 s and doubles)."""
    deadman_s: Annotated[float, msgspec.Meta(ge=0.05, le=10)] = 0.5
    """The robot stops on its own this long after the last motor command."""
    emulate: bool = False
    """Run against an emulated device backed by the site's pymunk world (needs ``slot``)."""
    slot: Slot | None = None
    latency_ms: Annotated[float, msgspec.Meta(ge=0, le=2000)] = 30.0
    """Round-trip latency of the emulated device (30 ms: like Bluetooth)."""
    battery_mv: Millivolts = 8000
    drain_mv_per_s: Annotated[float, msgspec.Meta(ge=0, le=10000)] = 4.0
    control_period_s: Annotated[float, msgspec.Meta(ge=0.005, le=1)] = 0.05
    """Shortest period of the closed loops (a loop slower than it runs flat out)."""
    speed_scale: Annotated[float, msgspec.Meta(ge=0.1, le=1)] | Literal["auto"] = 1.0
    """What a program's 100 % means on this robot: a slower link wants slower wheels. "auto":
    the control loop's measured rate over ``full_speed_hz``, taken again at every wheel command,
    so a wheel travels no further between two looks at its sensors than the programs allow (a
    loaded PC or a jittery link slows the robot instead of losing the line)."""
    full_speed_hz: Annotated[float, msgspec.Meta(gt=1, le=1000)] = 16.0
    """With ``speed_scale = "auto"``: the loop rate the programs need at their full speed (the
    75th percentile of the last periods; slower, the wheels slow in proportion). 16 Hz: the
    paper warehouse's lines hold at 0.6 of full speed with loops at 8-11 Hz, and are lost at
    0.6 with 6-7 Hz (emulated bricks, 30 ms Bluetooth with and without 10 ms jitter)."""
    wheel_diameter_cm: Annotated[float, msgspec.Meta(gt=1, le=50)] = 5.6
    """The drive wheels' diameter (5.6 cm: the NXT 2.0 set's 56 x 26 tyre), for odometry."""
    track_cm: Annotated[float, msgspec.Meta(gt=2, le=100)] = 11.0
    """Distance between the two drive wheels' contact points, for turns on the spot."""
    reverse_wheels: bool = False
    """Both wheel motors are mounted the other way round (forward is negative power)."""
    reverse_left: bool = False
    """Only the left wheel motor is mounted the other way round (a mirrored build)."""
    reverse_right: bool = False
    """Only the right wheel motor is mounted the other way round."""

    def wheel_signs(self) -> tuple[int, int]:
        """The sign each wheel's power and tacho take on this build (left, right)."""
        both = -1 if self.reverse_wheels else 1
        return both * (-1 if self.reverse_left else 1), both * (-1 if self.reverse_right else 1)

    def problem(self) -> tuple[str, str] | None:
        if self.emulate and self.slot is None:
            return "slot", "an emulated robot needs its bay slot in the world (1, 2, ...)"
        if self.slot is not None and not self.emulate:
            return "slot", "only an emulated robot (emulate = true) has a slot"
        return None


class NxtOptions(LinkOptions):
    backend: Literal["devfile", "usb", "bluetooth"] = "devfile"
    device: str | None = None
    """The Bluetooth serial device file (``/dev/rfcomm0``) for the devfile backend."""
    name: str | None = None
    """The brick's name (``NXT``): only that brick is accepted."""
    host: str | None = None
    """The brick's Bluetooth address (``00:16:53:01:02:03``)."""
    left_motor: Literal["A", "B", "C"] = "B"
    right_motor: Literal["A", "B", "C"] = "C"
    claw_motor: Literal["A", "B", "C"] | None = "A"
    regulation: Literal["off", "speed"] = "off"
    """Wheel motor regulation by the brick's firmware: off (raw power) or speed (each wheel
    holds its speed under load and on a low battery; the firmware's REGULATION_MODE_MOTOR_SPEED)."""
    claw_power: Pct = 40
    claw_deg: Annotated[int, msgspec.Meta(ge=10, le=720)] = 90
    # The default port map is one LEGO NXT 2.0 retail set (8547): touch sensors on 1 (and 2),
    # the colour sensor on 3, the ultrasonic on 4 (docs/nxt-build.md).
    ultrasonic_port: NxtInput | None = 4
    side_ultrasonic_port: NxtInput | None = None
    """A second range sensor for the side (wall following): a second LEGO ultrasonic on a
    port of its own (the warehouse build puts it on 2), or a sensor behind a multiplexer."""
    side_ultrasonic_address: I2cAddress = 0x02
    """Its I2C address: a LEGO ultrasonic answers at 0x02 only; another address needs a
    sensor that can be set to it (and may then share the front one's port)."""
    side: Side = "left"
    colour_port: NxtInput | None = 3
    """The NXT 2.0 colour sensor, looking down: the floor markers and, without light
    sensors, the line (the robot follows the line's edge)."""
    light_left_port: NxtInput | None = None
    light_right_port: NxtInput | None = None
    """Two NXT 1.0 light sensors either side of the line (not in the NXT 2.0 set)."""
    touch_port: NxtInput | None = 1
    light_black_pct: Pct = 20.0
    """Calibration: what the light sensors read (PCT_FULL_SCALE) on the black line..."""
    light_white_pct: Pct = 60.0
    """... and on the white floor; both map onto 0..100 reflect."""
    max_wheel_dps: Annotated[float, msgspec.Meta(gt=0, le=2000)] = 614.0
    """Wheel motor speed at 100 % (deg/s), to size the self-stop tacho limit."""
    jitter_ms: Annotated[float, msgspec.Meta(ge=0, le=2000)] = 0.0
    """Mean random extra on each round trip of the emulated brick (Bluetooth is not steady)."""

    def problem(self) -> tuple[str, str] | None:
        if p := super().problem():
            return p
        if self.backend == "devfile" and not self.device and not self.emulate:
            return "device", "the devfile backend needs the device file (device = \"/dev/rfcomm0\")"
        if self.backend == "bluetooth" and not self.host and not self.emulate:
            return "host", ("the bluetooth backend needs the brick's address (host = \"00:16:53:XX:XX:XX\"): "
                            "finding it by name is a ~10 s inquiry, longer than the connect timeout")
        motors: dict[str, str] = {}
        for field in ("left_motor", "right_motor", "claw_motor"):
            port = getattr(self, field)
            if port is not None:
                if port in motors:
                    return field, f"motor port {port} is already the {motors[port]}"
                motors[port] = field
        analog: dict[int, str] = {}
        for field in ("colour_port", "light_left_port", "light_right_port", "touch_port",
                      "ultrasonic_port", "side_ultrasonic_port"):
            port = getattr(self, field)
            if port is None:
                continue
            digital = field.endswith("ultrasonic_port")
            if port in analog and not (digital and analog[port].endswith("ultrasonic_port")):
                return field, f"sensor port {port} is already the {analog[port]}"
            analog.setdefault(port, field)
        if (self.ultrasonic_port is not None and self.ultrasonic_port == self.side_ultrasonic_port
                and self.side_ultrasonic_address == 0x02):
            return "side_ultrasonic_address", ("two range sensors on one port need distinct I2C addresses (a LEGO "
                                               "ultrasonic is always 0x02: give the second its own port)")
        if (self.light_left_port is None) != (self.light_right_port is None):
            field = "light_right_port" if self.light_right_port is None else "light_left_port"
            return field, "line following needs both light sensors (or neither: the colour sensor follows the edge)"
        if self.light_white_pct <= self.light_black_pct:
            return "light_white_pct", "must be above light_black_pct"
        return None


class LineOptions(LinkOptions):
    """Robots speaking the teop line protocol (firmware/PROTOCOL.md)."""


class SerialOptions(LineOptions):
    device: str | None = None
    """The serial port (``/dev/ttyACM0``, ``/dev/rfcomm1`` for an HC-05)."""
    baud: Literal[9600, 19200, 38400, 57600, 115200] = 115200
    reset_wait_s: Annotated[float, msgspec.Meta(ge=0, le=10)] = 2.0
    """Opening the port resets an Arduino: wait this long for its HELLO."""

    def problem(self) -> tuple[str, str] | None:
        if p := super().problem():
            return p
        if not self.device and not self.emulate:
            return "device", "a serial robot needs its port (device = \"/dev/ttyACM0\")"
        return None


class BleOptions(LineOptions):
    address: str | None = None
    name: str | None = None
    """Scan for a peripheral advertising this name (when there is no address)."""
    scan_timeout_s: Seconds = 5.0
    connect_timeout_s: Seconds = 20.0
    """Longest wait for the connection and service discovery (BlueZ needs 5-10 s; bleak's
    default is 30 s)."""

    def problem(self) -> tuple[str, str] | None:
        if p := super().problem():
            return p
        if not self.address and not self.name and not self.emulate:
            return "address", "a BLE robot needs its address or its advertised name"
        return None


M = TypeVar("M", bound=Options)
_AT = re.compile(r"^(?P<msg>.*?)(?: - at `\$(?:\.(?P<path>[^`]*))?`)?$")
_UNKNOWN = re.compile(r"unknown field `(?P<field>[^`]+)`")
_MISSING = re.compile(r"missing required field `(?P<field>[^`]+)`")


def parse(model: type[M], options: Mapping[str, Any] | None, *, strict: bool = True) -> M:
    """``options`` as ``model``; raises :class:`OptionError` naming the field."""
    # A site file has no null: "none" says a port or motor is not fitted (touch_port = "none").
    options = {k: (None if v == "none" and k.endswith(("_port", "_motor")) else v) for k, v in (options or {}).items()}
    try:
        parsed = msgspec.convert(options, model, strict=strict)
    except msgspec.ValidationError as exc:
        text = str(exc)
        if m := _UNKNOWN.search(text):
            known = ", ".join(sorted(f for f in model.__struct_fields__))
            raise OptionError(m["field"], f"unknown option (options: {known})") from None
        if m := _MISSING.search(text):
            raise OptionError(m["field"], "required") from None
        m = _AT.match(text)
        field, msg = (m["path"] or "", m["msg"]) if m else ("", text)
        if msg.startswith("Invalid enum value") and (choices := _choices(model, field)):
            msg += f" (one of {', '.join(map(repr, choices))})"
        raise OptionError(field, msg.replace("Expected", "expected")) from None
    if p := parsed.problem():
        raise OptionError(*p)
    return parsed


def _choices(model: type, field: str) -> list[Any]:
    def walk(t: Any) -> list[Any]:
        if get_origin(t) is Literal:
            return list(get_args(t))
        return [c for a in get_args(t) for c in walk(a)]

    return walk(get_type_hints(model, include_extras=True).get(field))


class OptionError(ValueError):
    """A driver option is wrong: ``field`` and ``reason``."""

    def __init__(self, field: str, reason: str) -> None:
        self.field, self.reason = field, reason
        super().__init__(f"{field}: {reason}" if field else reason)
