"""Task programs as data: a small declarative step language run by hosts.

Agents carry programs as JSON lists of steps (``{"op": "follow_line", "until": "green"}``);
a host validates them and runs them against its robot through the driver interface.
Nothing received over the network is ever executed as code: an unknown op or a bad
argument is refused, at site load and again when an agent arrives.

=============  =====================================================================
op             arguments (defaults)
=============  =====================================================================
sort, merge    soft compute tasks of the paper's emulation, on the node's data
add, sub       ``value`` (1)
div            ``value`` (2, non-zero)
wait           ``seconds``
drive          ``until`` = distance | colour | line | cm; ``distance_cm`` (stop when the
               range ahead is at most this), ``colour`` and ``count`` (1), ``cm``;
               ``speed_pct`` (40), ``reverse`` (false), ``timeout_s`` (60)
turn           ``direction`` = left | right; ``angle_deg`` or ``until_line = true``;
               ``speed_pct`` (25)
follow_line    ``until`` (a colour), ``count`` (1), ``speed_pct`` (30), ``timeout_s``
follow_wall    ``side`` = left | right, ``distance_cm``, ``until`` (a colour) and ``count``,
               or ``cm`` (travelled, by odometry); ``speed_pct`` (35), ``timeout_s``
goto           ``x_cm``, ``y_cm`` (the site's floor frame), ``heading_deg`` (none),
               ``speed_pct`` (60), ``tolerance_cm`` (1), ``timeout_s`` (60); each a number
               or ``"$option"``; a robot that knows its pose (odometry) drives there,
               waiting while its range ahead reads under its ``bumper_cm``
claw           ``open`` (true or false)
release        ``resources``: hand-off resources of this task the robot has now left
=============  =====================================================================

``count`` may name a robot option (``count = "$bay_count"``): each robot fills in its own.
A task's nominal duration is shared evenly by its compute steps (sort .. div); motion steps
take the time the robot takes.
"""

from __future__ import annotations

import math
import re
import time
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any, Awaitable, Callable, Mapping, Sequence

from drivers.base import Colour

from . import behaviours
from .errors import DriverError
from .model import ID_PATTERN, LIMITS, Limit, Step, show_id

if TYPE_CHECKING:
    from drivers.base import RobotDriver

COMPUTE_OPS = ("sort", "merge", "add", "sub", "div")
COLOURS = tuple(c.value for c in Colour if c is not Colour.NONE)


@dataclass(frozen=True)
class ArgSpec:
    kind: type | tuple[type, ...]
    required: bool = False
    check: Callable[[Any], str | None] | None = None
    choices: tuple[str, ...] = ()
    limit: Limit | None = None
    """The documented range of a numeric argument (:data:`teop_hw.model.LIMITS`)."""


def _non_zero(v: Any) -> str | None:
    return None if v != 0 else "must not be 0"


def _count(v: Any) -> str | None:
    if isinstance(v, str):
        if v.startswith("$") and re.fullmatch(ID_PATTERN, v[1:]):
            return None
        return "must be a number or \"$option\" (a robot option's name)"
    return LIMITS["step_count"].check(v)


def _coord(v: Any) -> str | None:
    if isinstance(v, str):
        return _count(v) if v.startswith("$") else "must be a number or \"$option\" (a robot option's name)"
    return None if abs(v) <= 100_000 else "must be within 100000 (cm or deg)"


def _ids(v: Any) -> str | None:
    if not v or len(v) > 64:
        return "must be a non-empty list of at most 64 ids"
    bad = next((x for x in v if not isinstance(x, str) or not re.fullmatch(ID_PATTERN, x)), None)
    return None if bad is None else f"{show_id(bad)} is not a valid id"


def _arg(kind: type | tuple[type, ...], limit: str | None = None, **kw: Any) -> ArgSpec:
    return ArgSpec(kind, limit=LIMITS[limit] if limit else None, **kw)


_NUMBER = (int, float)
_SPEED = _arg(_NUMBER, "speed_pct")
_TIMEOUT = _arg(_NUMBER, "timeout_s")
_COUNT = ArgSpec((int, str), check=_count)
_COLOUR = ArgSpec(str, choices=COLOURS)
OPS: dict[str, dict[str, ArgSpec]] = {
    "sort": {},
    "merge": {},
    "add": {"value": _arg(_NUMBER, "value")},
    "sub": {"value": _arg(_NUMBER, "value")},
    "div": {"value": _arg(_NUMBER, "value", check=_non_zero)},
    "wait": {"seconds": _arg(_NUMBER, "seconds", required=True)},
    "drive": {"until": ArgSpec(str, required=True, choices=("distance", "colour", "line", "cm")),
              "distance_cm": _arg(_NUMBER, "distance_cm"), "colour": _COLOUR,
              "count": _COUNT, "cm": _arg(_NUMBER, "cm"), "speed_pct": _SPEED,
              "reverse": ArgSpec(bool), "timeout_s": _TIMEOUT},
    "turn": {"direction": ArgSpec(str, required=True, choices=("left", "right")),
             "angle_deg": _arg(_NUMBER, "angle_deg"), "until_line": ArgSpec(bool),
             "speed_pct": _SPEED, "timeout_s": _TIMEOUT},
    "follow_line": {"until": ArgSpec(str, required=True, choices=COLOURS), "count": _COUNT,
                    "speed_pct": _SPEED, "timeout_s": _TIMEOUT},
    "follow_wall": {"side": ArgSpec(str, required=True, choices=("left", "right")),
                    "distance_cm": _arg(_NUMBER, "distance_cm", required=True),
                    "until": ArgSpec(str, choices=COLOURS), "count": _COUNT,
                    "cm": _arg(_NUMBER, "cm"), "speed_pct": _SPEED, "timeout_s": _TIMEOUT},
    "goto": {"x_cm": ArgSpec((int, float, str), required=True, check=_coord),
             "y_cm": ArgSpec((int, float, str), required=True, check=_coord),
             "heading_deg": ArgSpec((int, float, str), check=_coord),
             "speed_pct": _SPEED, "tolerance_cm": _arg(_NUMBER, "distance_cm"), "timeout_s": _TIMEOUT},
    "claw": {"open": ArgSpec(bool, required=True)},
    "release": {"resources": ArgSpec(list, required=True, check=_ids)},
}
MAX_STEPS = 1000
# An argument a step needs, given another argument's value.
_NEEDS: dict[tuple[str, Any], str] = {("drive", "distance"): "distance_cm", ("drive", "colour"): "colour",
                                      ("drive", "cm"): "cm"}


def step_needs(step: Step) -> frozenset[str]:
    """The optional driver capabilities (RobotDriver method names) running ``step`` needs."""
    op = step.op
    if op in COMPUTE_OPS:
        return frozenset({"compute"})
    if op == "drive":
        sensor = {"distance": "distance_cm", "colour": "floor_colour", "line": "line_reflect_pct",
                  "cm": "wheel_odometry_deg"}[step.arg("until")]
        return frozenset({"set_wheel_speeds", sensor})
    if op == "turn":
        extra = {"line_reflect_pct"} if step.arg("until_line") else set()
        return frozenset({"set_wheel_speeds", "wheel_odometry_deg", *extra})
    if op == "follow_line":
        return frozenset({"set_wheel_speeds", "floor_colour", "line_reflect_pct"})
    if op == "follow_wall":
        colour = {"floor_colour"} if step.arg("until") else set()
        return frozenset({"set_wheel_speeds", "wheel_odometry_deg", "side_distance_cm", *colour})
    if op == "goto":
        return frozenset({"set_wheel_speeds", "floor_pose"})
    if op == "claw":
        return frozenset({"set_claw"})
    return frozenset()  # wait, release: every driver can


def parse_step(data: Any) -> tuple[Step | None, str, str]:
    """Parse one step; returns (step, "", "") or (None, subfield, reason)."""
    if isinstance(data, str):
        data = {"op": data}
    if not isinstance(data, Mapping):
        return None, "", f"a step must be a table like {{op = \"sort\"}}, not {type(data).__name__}"
    op = data.get("op")
    if not isinstance(op, str):
        return None, "op", "missing or not a string"
    if op not in OPS:
        return None, "op", f"unknown op {show_id(op)} (known: {', '.join(sorted(OPS))})"
    spec = OPS[op]
    for name, value in data.items():
        if name == "op":
            continue
        if not isinstance(name, str) or not re.fullmatch(r"[A-Za-z0-9_]{1,64}", name):
            return None, show_id(name), f"unknown argument of {op!r}"
        if name not in spec:
            known = ", ".join(sorted(spec)) or "none"
            return None, name, f"unknown argument of {op!r} (arguments: {known})"
        arg = spec[name]
        kinds = arg.kind if isinstance(arg.kind, tuple) else (arg.kind,)
        if isinstance(value, bool) != (bool in kinds) or not isinstance(value, arg.kind):
            return None, name, f"wrong type {type(value).__name__}"
        if isinstance(value, float) and not math.isfinite(value):
            return None, name, f"must be a finite number, got {value}"
        if arg.limit is not None and (reason := arg.limit.check(value)):
            return None, name, reason
        if arg.choices and value not in arg.choices:
            return None, name, f"{show_id(value)} is not one of {', '.join(arg.choices)}"
        if arg.check and (reason := arg.check(value)):
            return None, name, reason
    for name, arg in spec.items():
        if arg.required and name not in data:
            return None, name, f"required by {op!r}"
    need = _NEEDS.get((op, data.get("until")))
    if need and need not in data:
        return None, need, f"required by {op!r} until {data['until']!r}"
    if op == "follow_wall" and ("until" in data) == ("cm" in data):
        return None, "until", "follow_wall needs either until (a colour) or cm"
    if op == "turn" and ("angle_deg" in data) == bool(data.get("until_line")):
        return None, "angle_deg", "a turn needs either angle_deg or until_line = true"
    return Step.from_json(data), "", ""


def parse_program(data: Any) -> tuple[tuple[Step, ...] | None, str, str]:
    """Parse a whole program; returns (steps, "", "") or (None, subfield, reason)."""
    if not isinstance(data, list) or not data:
        return None, "", "a program is a non-empty list of steps"
    if len(data) > MAX_STEPS:
        return None, "", f"at most {MAX_STEPS} steps, got {len(data)}"
    steps = []
    for i, item in enumerate(data):
        step, sub, reason = parse_step(item)
        if step is None:
            return None, f"[{i}]" + (f".{sub}" if sub else ""), reason
        steps.append(step)
    return tuple(steps), "", ""


def step_plan(program: Sequence[Step], duration_s: float) -> list[tuple[Step, float]]:
    """Each step with the (unscaled) seconds it should last (0 for motion steps)."""
    waits = sum(float(s.arg("seconds", 0)) for s in program if s.op == "wait")
    n_compute = sum(1 for s in program if s.op in COMPUTE_OPS)
    share = max(0.0, duration_s - waits) / n_compute if n_compute else 0.0
    return [(s, float(s.arg("seconds", 0)) if s.op == "wait" else share if s.op in COMPUTE_OPS else 0.0)
            for s in program]


def resolve(value: Any, params: Mapping[str, Any], robot: str) -> Any:
    """Fill in a ``"$option"`` reference from the robot's options."""
    if isinstance(value, str) and value.startswith("$"):
        name = value[1:]
        if name not in params:
            raise DriverError(robot, f"program needs robot option {name!r}")
        return params[name]
    return value


Releaser = Callable[[list[str]], Awaitable[None]]


async def run_program(
    program: Sequence[Step], driver: "RobotDriver", *, duration_s: float, time_scale: float,
    params: Mapping[str, Any] | None = None, release: Releaser | None = None,
) -> dict[str, Any]:
    """Run a validated program on ``driver``; returns a small result record."""
    params = params or {}
    scale = 1.0 if driver.own_clock else time_scale
    started = time.monotonic()
    for step, seconds in step_plan(program, duration_s):
        a = dict(step.args)
        count = int(resolve(a.get("count", 1), params, driver.robot_id))
        if step.op == "wait":
            await driver.hold(seconds * scale)
        elif step.op in COMPUTE_OPS:
            await driver.compute(step.op, a, seconds * scale)
        elif step.op == "drive":
            await behaviours.drive(driver, until=a["until"], distance_cm=a.get("distance_cm"),
                                   colour=Colour(a["colour"]) if "colour" in a else None, count=count,
                                   cm=a.get("cm"), speed_pct=a.get("speed_pct", 40),
                                   reverse=a.get("reverse", False), timeout_s=a.get("timeout_s", 60))
        elif step.op == "turn":
            await behaviours.turn(driver, direction=a["direction"], angle_deg=a.get("angle_deg"),
                                  until_line=a.get("until_line", False),
                                  speed_pct=a.get("speed_pct", 25), timeout_s=a.get("timeout_s", 30))
        elif step.op == "follow_line":
            await behaviours.follow_line(driver, colour=Colour(a["until"]), count=count,
                                         speed_pct=a.get("speed_pct", 30),
                                         timeout_s=a.get("timeout_s", 120))
        elif step.op == "follow_wall":
            await behaviours.follow_wall(driver, side=a["side"], distance_cm=a["distance_cm"],
                                         colour=Colour(a["until"]) if "until" in a else None,
                                         count=count, cm=a.get("cm"), speed_pct=a.get("speed_pct", 35),
                                         timeout_s=a.get("timeout_s", 120))
        elif step.op == "goto":
            heading = a.get("heading_deg")
            await behaviours.goto(driver, x_cm=float(resolve(a["x_cm"], params, driver.robot_id)),
                                  y_cm=float(resolve(a["y_cm"], params, driver.robot_id)),
                                  heading_deg=None if heading is None else float(resolve(heading, params, driver.robot_id)),
                                  speed_pct=a.get("speed_pct", 60), tolerance_cm=a.get("tolerance_cm", 1.0),
                                  timeout_s=a.get("timeout_s", 60))
        elif step.op == "claw":
            await driver.set_claw(open_claw=a["open"])
        elif step.op == "release":
            if release is not None:
                await release(list(a["resources"]))
        else:  # parse_step admits only the ops above
            raise DriverError(driver.robot_id, f"cannot run op {step.op!r}")
    return {"seconds": round(time.monotonic() - started, 6)}
