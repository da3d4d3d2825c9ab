"""``teop``: the one command-line entry point (``teop --help``; ``teop CMD --help``)."""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import json
import logging
import signal
import sys
from pathlib import Path
from typing import Any, Sequence

from . import __version__
from .errors import ConfigError, MigrationError, TeopError

EPILOG = "Exit status: 0 ok, 1 failure (or violations), 2 bad input, 130 interrupted."


def _positive(text: str) -> float:
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not a number") from None
    if not value > 0:
        raise argparse.ArgumentTypeError(f"must be > 0, got {text}")
    return value


def _count(text: str) -> int:
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not a whole number") from None
    if value < 1:
        raise argparse.ArgumentTypeError(f"must be >= 1, got {text}")
    return value


def _counts(text: str) -> list[int]:
    try:
        values = [int(x) for x in text.split(",") if x.strip()]
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not a list like 1,2,3,4") from None
    if not values or min(values) < 1:
        raise argparse.ArgumentTypeError(f"{text!r}: robot counts are whole numbers >= 1")
    return values


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="teop", epilog=EPILOG,
        description="Run a warehouse of robots with mobile agents over Eclipse Zenoh "
                    "(no central controller).")
    p.add_argument("--version", action="version", version=f"teop-hw {__version__}")
    p.add_argument("-v", "--verbose", action="count", default=0, help="more log output on stderr")
    sub = p.add_subparsers(dest="cmd", required=True, metavar="COMMAND")

    r = sub.add_parser("run", help="run a whole site on this machine to the end",
                       description="Run every host, J_Dist and the robots of SITE on this machine, "
                                   "submit the site's jobs, run until they are done, print a summary.",
                       epilog=EPILOG)
    r.add_argument("site", type=Path, metavar="SITE.toml")
    r.add_argument("--headless", action="store_true",
                   help="no terminal UI: live progress and a summary on the terminal")
    r.add_argument("--events", type=Path, metavar="FILE",
                   help="event log to write (default teop-runs/<site>-<time>.jsonl)")
    r.add_argument("--time-scale", type=_positive, default=1.0, metavar="X",
                   help="multiply every duration by X (0.1 runs ten times faster)")
    r.add_argument("--processes", type=_count, default=1, metavar="N",
                   help="spread the hosts over N worker processes (default 1: all in this one)")
    r.add_argument("--timeout", type=_positive, metavar="S",
                   help="give up after S seconds (default: 60 + 3x the nominal work)")
    r.add_argument("--json", type=Path, metavar="FILE", help="also write the summary as JSON")
    r.add_argument("--robots", type=_count, metavar="K",
                   help="use only the site's first K robots (the others stay out of the pool)")
    r.add_argument("--snapshot", type=Path, metavar="PNG",
                   help="write a PNG of the simulated floor (sites with a [world])")
    r.add_argument("--snapshot-at", type=_positive, default=60.0, metavar="S",
                   help="simulated second of the snapshot (default 60)")
    r.add_argument("--port", type=int, metavar="PORT",
                   help="loopback port of the run's Zenoh router (default: a free one); "
                        "`teop edit` and `teop fleet` connect to it")

    c = sub.add_parser("check", help="verify the five invariants on an event log",
                       description="Independent checker: mutual exclusion, one task per robot, "
                                   "order, exactly once, nothing lost. Exit 1 on any violation.",
                       epilog=EPILOG)
    c.add_argument("log", type=Path, metavar="EVENTS.jsonl")
    c.add_argument("--tolerance", type=float, default=0.0, metavar="S",
                   help="forgive S seconds of clock skew between PCs (default 0)")

    v = sub.add_parser("validate", help="check a site file (and job files) without running",
                       epilog=EPILOG)
    v.add_argument("site", type=Path, metavar="SITE.toml")
    v.add_argument("jobs", type=Path, nargs="*", metavar="JOBS.toml")

    b = sub.add_parser("bench", help="benchmarks (pipeline speedup, idle agents)")
    bsub = b.add_subparsers(dest="bench", required=True, metavar="BENCH")
    bp = bsub.add_parser("pipeline", help="the paper's pipeline experiment on timed robots",
                         description="Runs J jobs of N equal sequential tasks on 1..K robots; reports "
                                     "makespan, speedup over one robot, the ideal pipeline bound, "
                                     "hops per task and hand-over overheads.")
    bp.add_argument("--robots", type=_counts, default=[1, 2, 3, 4], metavar="1,2,3,4")
    bp.add_argument("--jobs", type=_count, default=4)
    bp.add_argument("--tasks", type=_count, default=4)
    bp.add_argument("--task-seconds", type=_positive, default=0.5, metavar="S")
    bp.add_argument("--events-dir", type=Path, metavar="DIR",
                    help="write each run's log as DIR/robots-K.jsonl")
    bp.add_argument("--json", type=Path, metavar="FILE", help="write the results as JSON")
    bs = bsub.add_parser("sequence", help="how fast mu_seq brings every robot to a new version",
                         description="Runs SITE's jobs and reorders two tasks EDITS times while they "
                                     "run; reports the delay from each release to every robot's update.")
    bs.add_argument("site", type=Path, metavar="SITE.toml")
    bs.add_argument("--edits", type=_count, default=10)
    bs.add_argument("--interval", type=_positive, default=0.5, metavar="S")
    bs.add_argument("--time-scale", type=_positive, default=0.05, metavar="X")
    bs.add_argument("--processes", type=_count, default=1, metavar="N")
    bs.add_argument("--json", type=Path, metavar="FILE")
    bi = bsub.add_parser("idle", help="CPU used by agents roaming with nothing to serve")
    bi.add_argument("--agents", type=_count, default=20)
    bi.add_argument("--seconds", type=_positive, default=10.0)
    bi.add_argument("--relays", type=int, default=6)
    bi.add_argument("--json", type=Path, metavar="FILE")

    h = sub.add_parser("host", help="run the hosts of some nodes (a lab PC's daemon)",
                       description="Run the agent platform of the given nodes of SITE, connected to "
                                   "a Zenoh router, until interrupted or told to shut down.",
                       epilog=EPILOG)
    h.add_argument("site", type=Path, metavar="SITE.toml")
    h.add_argument("--node", action="append", required=True, metavar="ID",
                   help="node to host (repeat for several)")
    h.add_argument("--connect", action="append", required=True, metavar="ENDPOINT",
                   help="Zenoh endpoint, e.g. tcp/192.0.2.10:7447")
    h.add_argument("--time-scale", type=_positive, default=1.0, metavar="X")

    j = sub.add_parser("jdist", help="run the Job Distributor daemon",
                       description="Run J_Dist for SITE. With --listen its session is the Zenoh "
                                   "router the hosts connect to.", epilog=EPILOG)
    j.add_argument("site", type=Path, metavar="SITE.toml")
    j.add_argument("--listen", action="append", default=[], metavar="ENDPOINT",
                   help="act as the router, listening here (e.g. tcp/0.0.0.0:7447)")
    j.add_argument("--connect", action="append", default=[], metavar="ENDPOINT",
                   help="connect to an existing router instead")
    j.add_argument("--events", type=Path, metavar="FILE", help="write the site's event log here")
    j.add_argument("--submit-site-jobs", action="store_true",
                   help="submit the jobs in the site file once every robot is up")

    s = sub.add_parser("submit", help="submit jobs to a running J_Dist", epilog=EPILOG)
    s.add_argument("jobs", type=Path, metavar="JOBS.toml")
    s.add_argument("--site", type=Path, required=True, metavar="SITE.toml",
                   help="the site the jobs are for (its tasks and key prefix)")
    s.add_argument("--connect", action="append", required=True, metavar="ENDPOINT")
    s.add_argument("--wait", action="store_true", help="wait until the jobs are done")

    e = sub.add_parser("edit", help="edit the task sequence of a running site (on the fly)",
                       description="Insert, delete, move or replace a task while jobs run. J_Dist "
                                   "refuses an edit that would make a job cyclic or name an unknown "
                                   "task or resource; nothing changes then.", epilog=EPILOG)
    e.add_argument("kind", choices=["insert", "delete", "move", "replace"])
    e.add_argument("task", metavar="TASK")
    e.add_argument("--after", metavar="TASK", help="insert/move: the task it follows")
    e.add_argument("--program", metavar="TOML",
                   help='new program as a TOML array, e.g. \'[{op = "sort"}]\'')
    e.add_argument("--resources", metavar="A,B", help="new resources, comma separated")
    e.add_argument("--duration", type=_positive, metavar="S", help="new nominal duration")
    e.add_argument("--site", type=Path, required=True, metavar="SITE.toml")
    e.add_argument("--connect", action="append", required=True, metavar="ENDPOINT")

    f = sub.add_parser("fleet", help="take a robot out of the pool after its job, or back in",
                       epilog=EPILOG)
    f.add_argument("action", choices=["drain", "resume"])
    f.add_argument("robot", metavar="ROBOT")
    f.add_argument("--site", type=Path, required=True, metavar="SITE.toml")
    f.add_argument("--connect", action="append", required=True, metavar="ENDPOINT")

    rb = sub.add_parser("robot", help="robot tools")
    rsub = rb.add_subparsers(dest="robot_cmd", required=True, metavar="ACTION")
    rc = rsub.add_parser("check", help="hardware self-test: connect, battery, sensors, motors",
                         epilog=EPILOG)
    rc.add_argument("--driver", required=True, help="driver name")
    rc.add_argument("--device", help="device (port, address or path) for the driver")
    rc.add_argument("--option", action="append", default=[], metavar="KEY=VALUE",
                    help="extra driver option (repeatable)")
    rc.add_argument("--no-motors", action="store_true", help="do not pulse the motors")
    return p


def main(argv: Sequence[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    logging.basicConfig(level=[logging.WARNING, logging.INFO, logging.DEBUG][min(args.verbose, 2)],
                        format="%(levelname)s %(name)s: %(message)s", stream=sys.stderr)
    try:
        return _dispatch(args)
    except TeopError as exc:
        print(f"teop: error: {exc}", file=sys.stderr)
        return exc.exit_code
    except KeyboardInterrupt:
        print("teop: interrupted", file=sys.stderr)
        return 130


def _dispatch(args: argparse.Namespace) -> int:
    from .config import load_jobs, load_site

    if args.cmd == "check":
        return _check(args)
    if args.cmd == "validate":
        site = load_site(args.site)
        for path in args.jobs:
            load_jobs(path, site)
        print(f"{args.site}: ok ({len(site.nodes)} nodes, {len(site.robot_nodes)} robots, "
              f"{len(site.tasks)} tasks, {len(site.jobs)} jobs)")
        return 0
    if args.cmd == "run":
        from .config import restrict_robots

        site = load_site(args.site)
        if args.robots:
            site = restrict_robots(site, args.robots)
        if args.snapshot and site.world is None:
            raise ConfigError(str(args.site), "world", "--snapshot needs a simulated [world]")
        return asyncio.run(_run(site, args))
    if args.cmd == "bench":
        return asyncio.run(_bench(args))
    if args.cmd == "host":
        from .runner import serve_hosts

        site = load_site(args.site)
        for nid in args.node:
            if nid not in site.nodes:
                raise ConfigError(str(args.site), "nodes", f"no node {nid!r} in this site")
        asyncio.run(serve_hosts(site, args.node, args.connect,
                                time_scale=site.time_scale * args.time_scale))
        return 0
    if args.cmd == "jdist":
        return asyncio.run(_jdist(load_site(args.site), args))
    if args.cmd == "submit":
        site = load_site(args.site)
        load_jobs(args.jobs, site)  # one-line errors name the jobs file before anything is sent
        return asyncio.run(_submit(site, args))
    if args.cmd == "robot":
        return asyncio.run(_robot_check(args))
    if args.cmd == "edit":
        return asyncio.run(_edit(load_site(args.site), args))
    if args.cmd == "fleet":
        site = load_site(args.site)
        if args.robot not in site.nodes or site.nodes[args.robot].robot is None:
            raise ConfigError(str(args.site), "nodes", f"no robot node {args.robot!r}")
        return asyncio.run(_fleet(site, args))
    raise AssertionError(args.cmd)


def _check(args: argparse.Namespace) -> int:
    from .checker import check_file

    if not args.log.is_file():
        raise ConfigError(str(args.log), "", "no such file")
    report = check_file(args.log, tolerance_s=args.tolerance)
    for v in report.violations:
        print(v)
    if report.violations:
        print(f"{args.log}: {len(report.violations)} violation(s)", file=sys.stderr)
        return 1
    print(f"{args.log}: ok ({report.jobs} jobs, {report.tasks_run} tasks on {report.robots} robots, "
          f"{report.events} events)")
    return 0


async def _run(site, args: argparse.Namespace) -> int:
    from .runner import default_events_path, run_site

    events = args.events or default_events_path(site)
    scale = site.time_scale * args.time_scale
    from .report import idle_periods, makespan, task_durations

    snapshot = (args.snapshot, args.snapshot_at) if args.snapshot else None
    res = await run_site(site, events_path=events, time_scale=scale, processes=args.processes,
                         timeout_s=args.timeout, progress=True, snapshot=snapshot, port=args.port)
    hops = sum(1 for r in res.records if r["kind"] == "agent_hop")
    visited = {r["dst"] for r in res.records if r["kind"] == "agent_hop"} | \
              {r["src"] for r in res.records if r["kind"] == "agent_hop"}
    summary = {
        "site": site.name, "jobs": len(res.jobs), "done": len(res.done), "failed": res.failed,
        "tasks": sum(1 for r in res.records if r["kind"] == "task_end"),
        "hops": hops, "nodes_visited": len(visited - {"jdist"}), "nodes": len(site.nodes),
        "makespan_s": round(res.makespan_s, 3), "wall_s": round(res.wall_s, 3),
        "cpu_s": round(res.cpu_s, 3), "peak_rss_mb": round(res.peak_rss_mb, 1),
        "worker_peak_rss_mb": [round(m, 1) for m in res.worker_peak_mb],
        "processes": args.processes, "time_scale": scale, "events": str(events),
        "check": "ok" if res.report.ok else res.report.violations,
        "robots": len(site.robot_nodes),
        "task_durations_s": task_durations(res.records),
        "idle_periods_s": idle_periods(res.records),
        "robot_makespan_s": round(makespan(res.records), 3),
        "world": res.world,
        "script_errors": res.script_errors,
    }
    print(f"site {site.name}: {summary['done']}/{summary['jobs']} jobs done, "
          f"{len(res.failed)} failed, {summary['tasks']} tasks, {hops} hops over "
          f"{summary['nodes_visited']}/{summary['nodes']} nodes")
    workers = (f" + workers {'+'.join(f'{m:.0f}' for m in res.worker_peak_mb)} MB"
               if res.worker_peak_mb else "")
    print(f"makespan {summary['makespan_s']} s, wall {summary['wall_s']} s, cpu {summary['cpu_s']} s, "
          f"peak rss {summary['peak_rss_mb']} MB{workers}")
    for jid, reason in res.failed.items():
        print(f"  job {jid} failed: {reason}")
    if res.world is not None:
        idle = [p["seconds"] for p in summary["idle_periods_s"]]
        print(f"world: {res.world['sim_time_s']} s simulated, robot makespan "
              f"{summary['robot_makespan_s']} s, items packed {res.world['items_packed']}, "
              f"physical breaches {len(res.world['breaches'])}")
        for task, d in summary["task_durations_s"].items():
            print(f"  {task}: {d['n']} runs, {d['min']}-{d['max']} s (median {d['median']}, "
                  f"spread {d['spread']})")
        if idle:
            print(f"  idle between tasks: {len(idle)} waits, median {sorted(idle)[len(idle) // 2]:.2f} s, "
                  f"max {max(idle):.2f} s")
        if args.snapshot:
            print(f"snapshot: {args.snapshot}")
    for err in res.script_errors:
        print(f"script step refused: {err}")
    print(f"events: {events}")
    if res.report.ok:
        print("check: ok")
    else:
        print(f"check: {len(res.report.violations)} violation(s)")
        for v in res.report.violations[:20]:
            print(f"  {v}")
    if args.json:
        from .bench import write_json

        write_json(args.json, summary)
    return 0 if res.report.ok and not res.failed and not res.script_errors else 1


async def _bench(args: argparse.Namespace) -> int:
    from .bench import bench_idle, bench_pipeline, bench_sequence, write_json
    from .config import load_site

    if args.bench == "sequence":
        data = await bench_sequence(load_site(args.site), edits=args.edits, interval_s=args.interval,
                                    time_scale=args.time_scale, processes=args.processes)
        ok = data["versions_reaching_every_robot"] == args.edits
    elif args.bench == "pipeline":
        data = await bench_pipeline(args.robots, jobs=args.jobs, tasks=args.tasks,
                                    task_seconds=args.task_seconds, events_dir=args.events_dir)
        ok = all(r["check"] == "ok" and r["jobs_failed"] == 0 for r in data["results"])
    else:
        data = await bench_idle(agents=args.agents, seconds=args.seconds, relays=args.relays)
        ok = True
    if args.json:
        write_json(args.json, data)
    return 0 if ok else 1


async def _jdist(site, args: argparse.Namespace) -> int:
    from .distributor import JobDistributor
    from .events import EventLog
    from .transport import Transport

    if not args.listen and not args.connect:
        raise ConfigError("<command line>", "--listen/--connect", "give at least one endpoint")
    mode = "router" if args.listen else "client"
    transport = await Transport.open(site.prefix, mode=mode, listen=args.listen, connect=args.connect)
    stop = asyncio.Event()
    loop = asyncio.get_running_loop()
    for sig in (signal.SIGINT, signal.SIGTERM):
        with contextlib.suppress(NotImplementedError, RuntimeError):
            loop.add_signal_handler(sig, stop.set)
    log = EventLog(transport, args.events) if args.events else None
    dist = JobDistributor(site, transport)
    try:
        if log:
            log.start()
        await dist.start()
        print(f"jdist for {site.name} ({site.prefix}) up; Ctrl-C to stop", file=sys.stderr)
        if args.submit_site_jobs:
            want = {n.id for n in site.robot_nodes}
            while not want <= dist.pool and not stop.is_set():
                await asyncio.sleep(0.1)
            dist.submit(site.jobs)
        await stop.wait()
    finally:
        await dist.stop()
        await transport.close()
        if log:
            log.close()
    return 0


async def _submit(site, args: argparse.Namespace) -> int:
    from .config import read_toml
    from .events import EventLog
    from .transport import Transport

    tables = read_toml(args.jobs).get("jobs", [])
    transport = await Transport.open(site.prefix, connect=args.connect)
    try:
        log = EventLog(transport, None)
        if args.wait:
            log.start()
        try:
            reply = await transport.request(
                transport.key("jdist", "submit"),
                json.dumps({"source": str(args.jobs), "jobs": tables}).encode(), timeout=5.0)
        except MigrationError as exc:
            reason = exc.reason.removeprefix("refused: ")
            raise TeopError(f"submit to {site.prefix}: {reason}") from None
        accepted = json.loads(reply)["accepted"]
        print(f"accepted: {', '.join(accepted)}")
        if args.wait:
            await log.wait_finished(set(accepted))
            failed = [j for j in accepted if log.finished[j]["kind"] == "job_failed"]
            for j in failed:
                print(f"job {j} failed: {log.finished[j].get('reason')}")
            return 1 if failed else 0
    finally:
        await transport.close()
    return 0


async def _edit(site, args: argparse.Namespace) -> int:
    import tomllib

    from .transport import Transport

    edit: dict[str, Any] = {"kind": args.kind, "task": args.task}
    if args.after:
        edit["after"] = args.after
    if args.program:
        try:
            edit["program"] = tomllib.loads(f"program = {args.program}")["program"]
        except tomllib.TOMLDecodeError as exc:
            raise ConfigError("<command line>", "--program", f"not a TOML array: {exc}") from None
    if args.resources:
        edit["resources"] = [r.strip() for r in args.resources.split(",") if r.strip()]
    if args.duration:
        edit["duration_s"] = args.duration
    transport = await Transport.open(site.prefix, connect=args.connect)
    try:
        reply = await transport.request(transport.key("jdist", "edit"), json.dumps(edit).encode(),
                                        timeout=5.0)
    except MigrationError as exc:
        raise ConfigError("<command line>", args.kind, exc.reason.removeprefix("refused: ")) from None
    finally:
        await transport.close()
    print(f"{args.kind} {args.task}: sequence version {json.loads(reply)['version']}")
    return 0


async def _fleet(site, args: argparse.Namespace) -> int:
    from .transport import Transport

    transport = await Transport.open(site.prefix, connect=args.connect)
    try:
        await asyncio.sleep(0.3)  # let the session reach the router before the put
        transport.publish(transport.key("control", "fleet"),
                          json.dumps({"robot": args.robot, "action": args.action}).encode())
        await asyncio.sleep(0.2)
    finally:
        await transport.close()
    print(f"{args.action} {args.robot}: sent")
    return 0


async def _robot_check(args: argparse.Namespace) -> int:
    from drivers import DRIVERS, NEEDS_WORLD, make_driver

    from .errors import DriverError, UnsupportedError

    if args.driver not in DRIVERS:
        raise ConfigError("<command line>", "--driver",
                          f"unknown driver {args.driver!r} (known: {', '.join(DRIVERS)})")
    options: dict[str, Any] = {}
    for item in args.option:
        key, sep, value = item.partition("=")
        if not sep or not key:
            raise ConfigError("<command line>", "--option", f"{item!r} is not KEY=VALUE")
        options[key] = value
    if args.device:
        options["device"] = args.device
    world = None
    world_task = None
    if args.driver in NEEDS_WORLD:  # a simulated robot checks out on the test bed
        from sim_backend.layout import paper_testbed
        from sim_backend.world import World

        options = {"slot": int(options.get("slot", 1)), **{k: v for k, v in options.items() if k != "slot"}}
        world = World(paper_testbed())
        world_task = asyncio.ensure_future(world.run(0.1))
    try:
        driver = make_driver(args.driver, "check", options, world=world)
    except ValueError as exc:
        raise ConfigError("<command line>", "--option", str(exc)) from None
    print(f"connecting ({args.driver}{' ' + args.device if args.device else ''}) ...")
    await driver.connect()
    try:
        for key, value in (await driver.info()).items():
            print(f"  {key}: {value}")
        print(f"  battery: {await driver.battery_mv()} mV")
        print(f"  link: {driver.link_state()}")
        probes = [("distance", driver.distance_cm, "cm"), ("colour", driver.floor_colour, ""),
                  ("line", driver.line_reflect_pct, "%"), ("touch", driver.touch_pressed, "")]
        for name, probe, unit in probes:
            try:
                value = await probe()
                if isinstance(value, float):
                    value = f"{value:.1f}"
                elif isinstance(value, tuple):
                    value = " / ".join(f"{v:.1f}" for v in value)
                print(f"  {name}: {value} {unit}".rstrip())
            except UnsupportedError:
                print(f"  {name}: not supported")
        if not args.no_motors:
            try:
                await driver.set_wheel_speeds(30, 30)
                await asyncio.sleep(0.3)
                await driver.stop()
                print("  motors: pulsed")
            except UnsupportedError:
                print("  motors: not supported")
    except DriverError:
        raise
    finally:
        await driver.close()
        if world_task is not None:
            world_task.cancel()
    print("ok")
    return 0
