"""A ``sim`` site with its robots swapped for real drivers against emulated devices.

Every ``sim`` robot of the site file becomes an ``nxt`` (or ``serial`` / ``ble``) robot
with ``emulate = true``: its driver talks nxt-python (pyserial, bleak) to an emulated
device on a pty (bleak's backend seam), and the device drives the same pymunk body. So the
paper's warehouse runs end to end through the real library code paths::

    python -m sim_backend.emulated_site configs/paper-warehouse.toml --driver nxt \\
        --robots 1,2,3,4 --time-scale 0.1

A lab's site for real robots runs as it is: each robot of the chosen driver keeps its own
options (its build, calibration, name) with its device swapped for an emulated one in its bay
slot (``slot``, else ``bay_count``, else its place among the robots), and a site without a
``[world]`` gets the drive-through test bed its robots' floor is laid out as::

    python -m sim_backend.emulated_site configs/lab-nxt.toml --driver nxt --robots 4
"""

from __future__ import annotations

import argparse
import asyncio
import json
import sys
from pathlib import Path
from typing import Any

from teop_hw.config import read_toml, restrict_robots, site_from_dict
from teop_hw.errors import TeopError
from teop_hw.model import Site
from teop_hw.report import makespan
from teop_hw.runner import run_site

_KEEP = ("slot", "bay_count", "battery_mv", "drain_mv_per_s")
BUILDS: dict[str, dict[str, Any]] = {"nxt": {"touch_port": None, "light_left_port": 1, "light_right_port": 2,
                                             "side_ultrasonic_port": 4, "side_ultrasonic_address": 0x04}}
"""The sensing the warehouse programs are tuned for: the colour sensor for the markers, two
light sensors for the line, a range sensor ahead and one to the left. Five sensors on four
ports: the side one is declared at I2C address 0x04 behind the front one, which no LEGO
part can do (docs/nxt-build.md says which builds are real)."""
_DEVICE = ("device", "address", "host", "backend")
"""A real robot's link options: the emulation replaces them."""
REAL = ("nxt", "serial", "ble")


def emulated_site(path: str | Path, *, driver: str = "nxt", latency_ms: float = 30.0,
                  jobs: int | None = None, extra: dict[str, Any] | None = None,
                  layout: str = "drive-through") -> Site:
    """The site at ``path`` with each sim robot, and each real robot, on ``driver`` against
    an emulated device (a site without a ``[world]`` gets ``layout``)."""
    data = read_toml(path)
    robots = [n for n in data.get("nodes", []) if isinstance(n, dict) and n.get("kind") == "robot"]
    for k, node in enumerate(robots, start=1):
        own = node.get("options", {}) if isinstance(node.get("options"), dict) else {}
        if node.get("driver") == driver and driver in REAL:  # a lab robot: its build stays
            options = {key: v for key, v in own.items() if key not in _DEVICE}
        elif node.get("driver") == "sim" or node.get("driver") in REAL:
            options = {key: v for key, v in own.items() if key in _KEEP} | BUILDS.get(driver, {})
        else:
            continue
        options.setdefault("slot", own.get("bay_count", k))
        if node.get("driver") != driver:  # a sim robot: its speeds from its loop rate, unless told
            options.setdefault("speed_scale", "auto")
        node["driver"] = driver
        node["options"] = {**options, "emulate": True, "latency_ms": latency_ms, **(extra or {})}
    if robots and "world" not in data:
        data["world"] = {"layout": layout, "seed": 7}
    if jobs is not None:
        for job in data.get("jobs", []):
            if "count" in job:
                job["count"] = jobs
    return site_from_dict(data, path)


async def _measure(args: argparse.Namespace) -> list[dict[str, Any]]:
    out = []
    for k in args.robots:
        extra = {"speed_scale": args.speed_scale} if args.speed_scale is not None else {}
        site = emulated_site(args.site, driver=args.driver, latency_ms=args.latency_ms, jobs=args.jobs,
                             extra=extra | ({"jitter_ms": args.jitter_ms} if args.jitter_ms else {}))
        site = restrict_robots(site, k)
        events = Path(args.events_dir) / f"{args.driver}-robots-{k}.jsonl" if args.events_dir else None
        if events:
            events.parent.mkdir(parents=True, exist_ok=True)
        res = await run_site(site, events_path=events, time_scale=site.time_scale * args.time_scale)
        world = res.world or {}
        assert res.report is not None
        row = {"robots": k, "done": len(res.done), "jobs": len(res.jobs), "failed": res.failed,
               "makespan_s": round(makespan(res.records), 2), "wall_s": round(res.wall_s, 1),
               "check": "ok" if res.report.ok else res.report.violations,
               "breaches": world.get("breaches"), "items_packed": world.get("items_packed"),
               "loop_hz": res.loop_hz, "events": str(events) if events else None, "poses": {n: r["pose"] for n, r in world.get("robots", {}).items()}}
        out.append(row)
        print(json.dumps(row), flush=True)
    base = out[0]["makespan_s"] if out and out[0]["robots"] == 1 else None
    for row in out:
        if base:
            row["speedup"] = round(base / row["makespan_s"], 2) if row["makespan_s"] else None
    return out


def _speed_scale(text: str) -> float | str:
    if text == "auto":
        return text
    try:
        return float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is neither a number nor auto") from None


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m sim_backend.emulated_site", description=__doc__.split("\n")[0])
    p.add_argument("site")
    p.add_argument("--driver", default="nxt", choices=["nxt", "serial", "ble"])
    p.add_argument("--robots", type=lambda s: [int(x) for x in s.split(",")], default=[1, 2, 3, 4])
    p.add_argument("--time-scale", type=float, default=0.1)
    p.add_argument("--latency-ms", type=float, default=30.0)
    p.add_argument("--speed-scale", type=_speed_scale, default=None,
                   help="what the programs' 100 %% means on these robots: a number from 0.1 to 1, or "
                        "auto, from each robot's measured loop rate (default: a lab robot's own, auto "
                        "for a sim robot made an emulated one)")
    p.add_argument("--jitter-ms", type=float, default=0.0, help="mean random extra on each round trip")
    p.add_argument("--jobs", type=int, default=None, help="override the job count")
    p.add_argument("--events-dir", default=None)
    p.add_argument("--json", default=None, help="write the rows here")
    args = p.parse_args(argv)
    try:
        rows = asyncio.run(_measure(args))
    except TeopError as exc:  # a bad site or a robot that does not answer: one line, no traceback
        print(f"{p.prog}: error: {exc}", file=sys.stderr)
        return 2
    print("robots  makespan  speedup  done  check  breaches  loop Hz (median per robot)")
    for r in rows:
        hz = " ".join(f"{n} {v:g}" for n, v in sorted(r["loop_hz"].items()))
        print(f"{r['robots']:>6}  {r['makespan_s']:>8}  {r.get('speedup', '-'):>7}  "
              f"{r['done']}/{r['jobs']}  {r['check'] if r['check'] == 'ok' else 'FAIL'}  "
              f"{len(r['breaches'] or []):>8}  {hz}")
    if args.json:
        Path(args.json).write_text(json.dumps(rows, indent=1))
    ok = all(r["check"] == "ok" and not r["breaches"] and r["done"] == r["jobs"] for r in rows)
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
