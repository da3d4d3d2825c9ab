"""Task programs as data: a small declarative step language run by hosts.

Agents carry programs as JSON lists of steps (``{"op": "sort"}``); a host validates and runs
them against its robot through the driver interface. Nothing received over the network is
ever executed as code: an unknown op or a bad argument is refused.

Ops of this module (the paper's emulation tasks, Section 7.1):

=========  ===============================  =============================================
op         arguments                        meaning
=========  ===============================  =============================================
sort       none                             sort the node's data
merge      none                             merge the two sorted halves of the data
add        ``value`` (number, default 1)    add a constant to every element
sub        ``value`` (number, default 1)    subtract a constant
div        ``value`` (non-zero, default 2)  divide by a constant
wait       ``seconds`` (>= 0)               stand still for that long (scaled)
=========  ===============================  =============================================

A task's nominal duration is shared evenly by its compute steps (sort .. div); the timed
robot pads each to its share, so a task lasts its nominal duration times the time scale.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any, Callable, Mapping, Sequence

from .model import Step

if TYPE_CHECKING:
    from drivers.base import RobotDriver

COMPUTE_OPS = ("sort", "merge", "add", "sub", "div")


@dataclass(frozen=True)
class ArgSpec:
    kind: type | tuple[type, ...]
    required: bool = False
    check: Callable[[Any], str | None] | None = None


def _non_negative(v: Any) -> str | None:
    return None if v >= 0 else "must be >= 0"


def _non_zero(v: Any) -> str | None:
    return None if v != 0 else "must not be 0"


_NUMBER = (int, float)
OPS: dict[str, dict[str, ArgSpec]] = {
    "sort": {},
    "merge": {},
    "add": {"value": ArgSpec(_NUMBER)},
    "sub": {"value": ArgSpec(_NUMBER)},
    "div": {"value": ArgSpec(_NUMBER, check=_non_zero)},
    "wait": {"seconds": ArgSpec(_NUMBER, required=True, check=_non_negative)},
}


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
        return None, "op", f"unknown op {op!r} (known: {', '.join(sorted(OPS))})"
    spec = OPS[op]
    for name, value in data.items():
        if name == "op":
            continue
        if name not in spec:
            known = ", ".join(sorted(spec)) or "none"
            return None, name, f"unknown argument of {op!r} (arguments: {known})"
        arg = spec[name]
        if isinstance(value, bool) or not isinstance(value, arg.kind):
            return None, name, f"wrong type {type(value).__name__}"
        if isinstance(value, float) and not math.isfinite(value):
            return None, name, f"must be a finite number, got {value}"
        if arg.check and (reason := arg.check(value)):
            return None, name, reason
    for name, arg in spec.items():
        if arg.required and name not in data:
            return None, name, f"required by {op!r}"
    return Step.from_json(data), "", ""


def parse_program(data: Any) -> tuple[tuple[Step, ...] | None, str, str]:
    """Parse a whole program; returns (steps, "", "") or (None, subfield, reason)."""
    if not isinstance(data, list) or not data:
        return None, "", "a program is a non-empty list of steps"
    steps = []
    for i, item in enumerate(data):
        step, sub, reason = parse_step(item)
        if step is None:
            return None, f"[{i}]" + (f".{sub}" if sub else ""), reason
        steps.append(step)
    return tuple(steps), "", ""


def step_plan(program: Sequence[Step], duration_s: float) -> list[tuple[Step, float]]:
    """Each step with the (unscaled) seconds it should last."""
    waits = sum(float(s.arg("seconds", 0)) for s in program if s.op == "wait")
    n_compute = sum(1 for s in program if s.op in COMPUTE_OPS)
    share = max(0.0, duration_s - waits) / n_compute if n_compute else 0.0
    return [(s, float(s.arg("seconds", 0)) if s.op == "wait" else share) for s in program]


async def run_program(
    program: Sequence[Step], driver: "RobotDriver", *, duration_s: float, time_scale: float
) -> dict[str, Any]:
    """Run a validated program on ``driver``; returns a small result record."""
    started = time.monotonic()
    for step, seconds in step_plan(program, duration_s):
        scaled = seconds * time_scale
        if step.op == "wait":
            await driver.hold(scaled)
        else:
            await driver.compute(step.op, dict(step.args), scaled)
    return {"seconds": round(time.monotonic() - started, 6)}
