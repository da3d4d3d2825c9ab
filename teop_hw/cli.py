"""``teop``: the one command-line entry point (``teop --help``; ``teop CMD --help``)."""

from __future__ import annotations

import argparse
import asyncio
import importlib
import logging
import sys
import tomllib
from pathlib import Path
from typing import Any, Awaitable, Callable, Sequence

from sim_backend.world_server import default_socket, serve_world, world_order

from . import __version__, bench_central, bench_paper, robotcheck, robotjog, robotscan
from .bench import bench_idle, bench_pipeline, bench_sequence, write_json
from .bench_central import run_cli as run_central
from .bench_dist import add_parser as bench_dist_parser
from .bench_dist import run_cli as run_dist
from .bench_drills import add_parser as bench_drills_parser
from .bench_drills import main as drills_main
from .bench_hop import add_parser as bench_hop_parser
from .bench_hop import run_cli as run_hop
from .bench_paper import run_cli as run_paper
from .bench_scale import add_parser as bench_scale_parser
from .bench_scale import main as bench_scale_main
from .bench_soak import add_parser as bench_soak_parser
from .bench_soak import run_cli as run_soak
from .bench_throughput import add_parser as bench_throughput_parser
from .bench_throughput import run_cli as run_throughput
from .checker import check_file
from .cliargs import EPILOG, Parser, count, counts, endpoint, listen_endpoint, positive, ranged
from .config import load_jobs, load_site, restrict_robots, world_robots
from .daemons import control, fleet_main, run_jdist, run_router, submit
from .doctor import doctor
from .errors import ConfigError, TeopError
from .gantt import draw_log, pipeline_plot_note, plot_pipeline
from .gen import add_parser as gen_parser
from .gen import main as gen_main
from .keys import add_parser as keys_parser
from .keys import allow_insecure, open_site_transport
from .keys import main as keys_main
from .model import show_id
from .report import idle_periods, makespan, task_durations
from .runner import default_events_path, run_site, serve_hosts
from .sequence import Edit, MalformedEdit, check_edit
from .site_api import ControlError, SiteControl

FRONT_ENDS = {"console": "tui.console", "ros2": "teop_hw.ros2_bridge"}
"""Loaded by name when their command runs (:func:`_front_end`), not at the top."""


def _front_end(name: str) -> Any:
    """The operator console (Textual) or the ROS 2 bridge (rclpy): together they take about a
    second to import (measured: ``python -X importtime -c 'import teop_hw.cli'``), which every
    other teop process (a lab PC's host, J_Dist, each test's) would pay at its start. Nothing
    imports the CLI, so loading them late hides no cycle."""
    return importlib.import_module(FRONT_ENDS[name])


def _add_run(sub: Any) -> None:
    """``teop run``."""
    r = sub.add_parser("run", help="run a whole site on this machine to the end",
                       description="Run every host, J_Dist and the robots of SITE on this machine, "
                                   "submit the site's jobs, run until they are done, print a summary.",
                       epilog=EPILOG)
    r.add_argument("site", type=Path, metavar="SITE.toml")
    r.add_argument("--headless", action="store_true",
                   help="no terminal UI: live progress and a summary on the terminal (the default "
                        "when stdout is not a terminal; otherwise the operator console opens)")
    r.add_argument("--events", type=Path, metavar="FILE",
                   help="event log to write (default teop-runs/<site>-<time>.jsonl)")
    r.add_argument("--time-scale", type=ranged("time_scale"), default=1.0, metavar="X",
                   help="multiply every duration by X (0.1 runs ten times faster)")
    r.add_argument("--processes", type=ranged("processes"), default=1, metavar="N",
                   help="spread the hosts over N worker processes (default 1: all in this one)")
    r.add_argument("--timeout", type=ranged("run_timeout_s"), metavar="S",
                   help="give up after S seconds (default: 60 + 3x the nominal work)")
    r.add_argument("--json", type=Path, metavar="FILE", help="also write the summary as JSON")
    r.add_argument("--robots", type=ranged("robots"), metavar="K",
                   help="use only the site's first K robots (the others stay out of the pool)")
    r.add_argument("--snapshot", type=Path, metavar="PNG",
                   help="write a PNG of the simulated floor (sites with a [world])")
    r.add_argument("--snapshot-at", type=ranged("snapshot_at_s"), default=60.0, metavar="S",
                   help="simulated second of the snapshot (default 60)")
    r.add_argument("--port", type=ranged("port"), metavar="PORT",
                   help="loopback port of the run's Zenoh router (default: a free one); "
                        "`teop edit` and `teop fleet` connect to it")


def _add_tui(sub: Any) -> None:
    """``teop tui``."""
    t = sub.add_parser("tui", help="the operator console (Textual)",
                       description="Run SITE here and operate it live (map, robots, agents, jobs, Gantt, "
                                   "edits, drain/resume), or attach with --connect to a site run elsewhere, "
                                   "or look at a finished run with --replay. Quitting prints the run's summary.",
                       epilog=EPILOG)
    t.add_argument("site", type=Path, nargs="?", metavar="SITE.toml")
    t.add_argument("--site", type=Path, dest="site_opt", metavar="SITE.toml",
                   help="the site file (with --connect: the remote site's)")
    t.add_argument("--connect", action="append", default=[], metavar="ENDPOINT",
                   help="attach to a running site's Zenoh router instead of starting one")
    t.add_argument("--replay", type=Path, metavar="EVENTS.jsonl", help="show a finished run's log (read-only)")
    t.add_argument("--events", type=Path, metavar="FILE", help="event log to write (embedded)")
    t.add_argument("--time-scale", type=ranged("time_scale"), default=1.0, metavar="X",
                   help="multiply every duration by X (0.1 runs ten times faster)")
    t.add_argument("--port", type=ranged("port"), metavar="PORT", help="loopback port of the embedded site's router")
    t.add_argument("--web", action="store_true",
                   help="serve the console to browsers (textual-serve) instead of this terminal; Ctrl-C stops")
    t.add_argument("--bind", default="127.0.0.1:8000", metavar="HOST:PORT",
                   help="with --web: where to listen (default 127.0.0.1:8000; another address needs the "
                        "site's [security] tls keys, served as HTTPS, or --insecure)")


def _add_gantt(sub: Any) -> None:
    """``teop gantt``."""
    g = sub.add_parser("gantt", help="draw an event log as the paper's Gantt figures",
                       description="A row per robot and a row per job, a box per task coloured by job, "
                                   "idle periods blank, edits and robots leaving/joining marked (Fig. 6-8).",
                       epilog=EPILOG)
    g.add_argument("log", type=Path, nargs="+", metavar="EVENTS.jsonl",
                   help="one log, or several (one panel each, as Fig. 6(a)-(d))")
    g.add_argument("--out", type=Path, required=True, metavar="FILE.png|svg")
    g.add_argument("--by", choices=["robot", "job", "both"], default="both", help="rows per robot, per job, or both")
    g.add_argument("--clock", choices=["auto", "robot", "wall"], default="auto",
                   help="robot: the robots' clock (simulated seconds), wall: log time (auto: robot if every "
                        "task record has it)")
    g.add_argument("--title", help="figure title (default: the log's file name)")


def _add_check(sub: Any) -> None:
    """``teop check``."""
    c = sub.add_parser("check", help="verify the eight invariants on an event log",
                       description="Independent checker of an event log: (1) mutual exclusion, "
                                   "(2) one task per robot, (3) order, (4) exactly once, (5) nothing "
                                   "lost, (6) physical safety, (7) job binding, (8) ledger custody. "
                                   "Exit 1 on any violation; exit 2 for a log that proves nothing "
                                   "(empty, truncated, unreadable, or without a job_submitted).",
                       epilog=EPILOG)
    c.add_argument("log", type=Path, metavar="EVENTS.jsonl")
    c.add_argument("--tolerance", type=ranged("tolerance_s"), default=0.0, metavar="S",
                   help="forgive S seconds of clock skew between PCs (default 0)")


def _add_validate(sub: Any) -> None:
    """``teop validate``."""
    v = sub.add_parser("validate", help="check a site file (and job files) without running",
                       epilog=EPILOG)
    v.add_argument("site", type=Path, metavar="SITE.toml")
    v.add_argument("jobs", type=Path, nargs="*", default=[], metavar="JOBS.toml")


def _add_bench(sub: Any) -> None:
    """``teop bench``: the pipeline, sequence and idle benches here, the others from their modules."""
    b = sub.add_parser("bench", help="benchmarks (pipeline speedup, idle agents)")
    bsub = b.add_subparsers(dest="bench", required=True, metavar="BENCH")
    bp = bsub.add_parser("pipeline", help="the paper's pipeline experiment on timed robots",
                         description="Runs J jobs of N equal sequential tasks on 1..K robots; reports "
                                     "makespan, speedup over one robot, the ideal pipeline bound, "
                                     "hops per task and hand-over overheads.")
    bp.add_argument("--robots", type=counts, default=[1, 2, 3, 4], metavar="1,2,3,4")
    bp.add_argument("--jobs", type=count, default=4)
    bp.add_argument("--tasks", type=count, default=4)
    bp.add_argument("--task-seconds", type=ranged("bench_seconds"), default=0.5, metavar="S")
    bp.add_argument("--events-dir", type=Path, metavar="DIR",
                    help="write each run's log as DIR/robots-K.jsonl")
    bp.add_argument("--json", type=Path, metavar="FILE", help="write the results as JSON")
    bp.add_argument("--plot", type=Path, metavar="FILE.png",
                    help="draw the speedup against the ideal and the paper's robots")
    bs = bsub.add_parser("sequence", help="how fast mu_seq brings every robot to a new version",
                         description="Runs SITE's jobs and reorders two tasks EDITS times while they "
                                     "run; reports the delay from each release to every robot's update.")
    bs.add_argument("site", type=Path, metavar="SITE.toml")
    bs.add_argument("--edits", type=count, default=10)
    bs.add_argument("--interval", type=ranged("bench_seconds"), default=0.5, metavar="S")
    bs.add_argument("--time-scale", type=ranged("time_scale"), default=0.05, metavar="X")
    bs.add_argument("--processes", type=ranged("processes"), default=1, metavar="N")
    bs.add_argument("--json", type=Path, metavar="FILE")
    bi = bsub.add_parser("idle", help="CPU used by agents roaming with nothing to serve")
    bi.add_argument("--agents", type=count, default=20)
    bi.add_argument("--seconds", type=ranged("bench_seconds"), default=10.0)
    bi.add_argument("--relays", type=ranged("relays"), default=6)
    bi.add_argument("--policy", choices=("conscientious", "guided"), default="conscientious",
                    help="the walk (default conscientious: agents roam; guided ones wait where they are)")
    bi.add_argument("--json", type=Path, metavar="FILE")
    bench_central.add_parser(bsub)
    bench_dist_parser(bsub)
    bench_paper.add_parsers(bsub)
    bench_scale_parser(bsub)
    bench_hop_parser(bsub)
    bench_throughput_parser(bsub)
    bench_drills_parser(bsub)
    bench_soak_parser(bsub)


def _add_host(sub: Any) -> None:
    """``teop host``."""
    h = sub.add_parser("host", help="run the hosts of some nodes (a lab PC's daemon)",
                       description="Run the agent platform of the given nodes of SITE, connected to "
                                   "a Zenoh router, until interrupted or told to shut down.",
                       epilog=EPILOG)
    h.add_argument("site", type=Path, metavar="SITE.toml")
    h.add_argument("--node", action="append", required=True, metavar="ID",
                   help="node to host (repeat for several)")
    h.add_argument("--connect", action="append", required=True, metavar="ENDPOINT", type=endpoint,
                   help="Zenoh endpoint, e.g. tcp/192.0.2.10:7447")
    h.add_argument("--time-scale", type=ranged("time_scale"), default=1.0, metavar="X")
    h.add_argument("--world", type=Path, metavar="SOCKET",
                   help="drive the site's simulated robots through the world server on this socket (teop world)")


def _add_world(sub: Any) -> None:
    """``teop world``."""
    w = sub.add_parser("world", help="serve the site's physics world to robot hosts (teop host --world)",
                       description="Run the pymunk world of SITE (its [world]) with its safety check in a "
                                   "process of its own, serving robot hosts on a Unix socket; its records "
                                   "(collision, zone_shared, poses) go to J_Dist's event log. With --carry, "
                                   "order a running one to set a robot down in its bay slot.", epilog=EPILOG)
    w.add_argument("site", type=Path, metavar="SITE.toml")
    w.add_argument("--socket", type=Path, metavar="PATH", help="Unix socket (default: one per site under $XDG_RUNTIME_DIR or /tmp)")
    w.add_argument("--connect", action="append", default=[], metavar="ENDPOINT", type=endpoint,
                   help="J_Dist's Zenoh endpoint: the world's records go to its event log")
    w.add_argument("--time-scale", type=ranged("time_scale"), default=1.0, metavar="X")
    w.add_argument("--carry", metavar="ROBOT", help="order the running world: carry ROBOT to its bay slot (an operator's hands)")
    w.add_argument("--slot", type=int, metavar="N", help="with --carry: this bay slot instead of the robot's own")


def _add_jdist(sub: Any) -> None:
    """``teop jdist``."""
    j = sub.add_parser("jdist", help="run the Job Distributor daemon",
                       description="Run J_Dist for SITE. With --listen its session is the Zenoh "
                                   "router the hosts connect to.", epilog=EPILOG)
    j.add_argument("site", type=Path, metavar="SITE.toml")
    j.add_argument("--listen", action="append", default=[], metavar="ENDPOINT", type=listen_endpoint,
                   help="act as the router, listening here (e.g. tcp/0.0.0.0:7447)")
    j.add_argument("--connect", action="append", default=[], metavar="ENDPOINT", type=endpoint,
                   help="connect to an existing router instead")
    j.add_argument("--events", type=Path, metavar="FILE", help="write the site's event log here")
    j.add_argument("--submit-site-jobs", action="store_true",
                   help="submit the jobs in the site file once every robot is up")
    j.add_argument("--state", type=Path, metavar="FILE",
                   help="keep the distributor's state in this SQLite file: a restart with the "
                        "same file (after a crash or a stop) carries on with every job")


def _add_router(sub: Any) -> None:
    """``teop router``."""
    rt = sub.add_parser("router", help="run one more Zenoh router of a site (a router per PC or subnet)",
                        description="A Zenoh router for SITE's hosts on this PC or subnet, linked to the "
                                    "site's other routers (e.g. teop jdist --listen's) with --connect.",
                        epilog=EPILOG)
    rt.add_argument("site", type=Path, metavar="SITE.toml")
    rt.add_argument("--listen", action="append", required=True, metavar="ENDPOINT", type=listen_endpoint)
    rt.add_argument("--connect", action="append", default=[], metavar="ENDPOINT", type=endpoint,
                    help="another router of the site (repeatable)")


def _add_submit(sub: Any) -> None:
    """``teop submit``."""
    s = sub.add_parser("submit", help="submit jobs to a running J_Dist", epilog=EPILOG)
    s.add_argument("jobs", type=Path, metavar="JOBS.toml")
    s.add_argument("--site", type=Path, required=True, metavar="SITE.toml",
                   help="the site the jobs are for (its tasks and key prefix)")
    s.add_argument("--connect", action="append", required=True, metavar="ENDPOINT", type=endpoint)
    s.add_argument("--wait", action="store_true",
                   help="follow the jobs to their end (exit 1 if one failed), printing faults")
    s.add_argument("--timeout", type=ranged("run_timeout_s"), metavar="S",
                   help="with --wait: give up after S seconds (exit 1)")


def _add_edit(sub: Any) -> None:
    """``teop edit``."""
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
    e.add_argument("--duration", type=positive, metavar="S", help="new nominal duration")
    e.add_argument("--site", type=Path, required=True, metavar="SITE.toml")
    e.add_argument("--connect", action="append", required=True, metavar="ENDPOINT", type=endpoint)


def _add_ros2(sub: Any) -> None:
    """``teop ros2 bridge``."""
    ros = sub.add_parser("ros2", help="the site in ROS 2 tools (extra [ros2])").add_subparsers(dest="ros2_cmd",
                                                                                            required=True)
    rb = ros.add_parser("bridge", help="publish robots (diagnostics) and zones (RViz markers); drain/resume services",
                        description="Attach to a running site and publish each robot's state as "
                                    "diagnostic_msgs/DiagnosticArray, the zones and their holders as "
                                    "visualization_msgs/MarkerArray, and serve std_srvs/Trigger "
                                    "NS/ROBOT/drain and NS/ROBOT/resume (acknowledged by the site).",
                        epilog=EPILOG)
    rb.add_argument("site", type=Path, metavar="SITE.toml")
    rb.add_argument("--connect", action="append", required=True, metavar="ENDPOINT", type=endpoint,
                    help="the site's Zenoh router (as teop tui --connect)")
    rb.add_argument("--domain-id", type=int, metavar="N", help="ROS_DOMAIN_ID (default: the environment's)")
    rb.add_argument("--frame", default="map", help="the markers' frame_id (default map)")
    rb.add_argument("--every", type=float, default=0.5, metavar="S", help="publish every S seconds (default 0.5)")
    rb.add_argument("--namespace", default="teop", metavar="NS", help="topics and services under NS (default teop)")


def _add_fleet(sub: Any) -> None:
    """``teop fleet``."""
    f = sub.add_parser("fleet", help="take a robot out of the pool after its job, or back in; clear a "
                       "robot held out of service after a failed task; status", epilog=EPILOG)
    f.add_argument("action", choices=["drain", "resume", "clear", "status"])
    f.add_argument("robot", metavar="ROBOT", nargs="?", help="the robot (not for status)")
    f.add_argument("--then", choices=["fail", "rerun", "restart"], default="fail",
                   help="clear, for a robot lost during a task: fail its job (default, the safe one), "
                        "re-run the task on another robot (idempotent tasks only), or restart: this robot, "
                        "put back at the task's start, runs it again")
    f.add_argument("--site", type=Path, required=True, metavar="SITE.toml")
    f.add_argument("--connect", action="append", required=True, metavar="ENDPOINT", type=endpoint)
    f.add_argument("--json", action="store_true", help="status: the distributor's status as JSON")


def _add_cancel(sub: Any) -> None:
    """``teop cancel``."""
    ca = sub.add_parser("cancel", help="cancel a running job (its agents are recalled)", epilog=EPILOG)
    ca.add_argument("job", metavar="JOB")
    ca.add_argument("--site", type=Path, required=True, metavar="SITE.toml")
    ca.add_argument("--connect", action="append", required=True, metavar="ENDPOINT", type=endpoint)


def _add_robot(sub: Any) -> None:
    """``teop robot check|rename|calibrate|jog|scan``."""
    rb = sub.add_parser("robot", help="robot tools")
    rsub = rb.add_subparsers(dest="robot_cmd", required=True, metavar="ACTION")
    rc = rsub.add_parser("check", help="hardware self-test: connect, battery, sensors, motors",
                         epilog=EPILOG)
    rc.add_argument("--no-motors", action="store_true", help="do not pulse the motors")
    rn = rsub.add_parser("rename", help="set an NXT brick's name (what the site's name option checks)",
                         epilog=EPILOG)
    rn.add_argument("name", metavar="NAME", help="the new name (1 to 14 letters, digits, - _ .)")
    ca_ = rsub.add_parser("calibrate", help="read the light sensors over black and white into the site file",
                          epilog=EPILOG)
    ca_.add_argument("--samples", type=int, default=10, help="readings per surface (median)")
    ca_.add_argument("--dry-run", action="store_true", help="print the values, do not write the site file")
    jg = rsub.add_parser("jog", help="drive a robot with the arrow keys (it stops when they are let go)",
                         epilog=EPILOG)
    jg.add_argument("--speed", type=float, default=40.0, help="wheel speed in %% (+ and - change it)")
    for tp in (rc, rn, ca_, jg):
        tp.add_argument("--driver", help="driver name (or the node's, with --site and --node)")
        tp.add_argument("--device", help="device (port, address or path) for the driver")
        tp.add_argument("--option", action="append", default=[], metavar="KEY=VALUE",
                        help="extra driver option (repeatable)")
        tp.add_argument("--site", type=Path, metavar="SITE.toml", help="take the driver and options of a node")
        tp.add_argument("--node", metavar="ID", help="that node (with --site)")
    sc = rsub.add_parser("scan", help="list the rfcomm bindings, NXT bricks on USB, serial ports and BLE robots",
                         epilog=EPILOG)
    sc.add_argument("--ble-seconds", type=float, default=5.0, help="how long to listen for BLE advertisers")
    sc.add_argument("--no-ble", action="store_true", help="do not scan for BLE robots")
    sc.add_argument("--probe", action="store_true", help="open each binding and port and print who answers "
                    "(not while a teop host drives them: an NXT's link has one reader)")


def _add_doctor(sub: Any) -> None:
    """``teop doctor``."""
    dr = sub.add_parser("doctor", help="check this PC for what running a robot needs, and say how to fix it",
                        epilog=EPILOG)
    dr.add_argument("--site", type=Path, metavar="SITE.toml", help="also check this site's devices and Zenoh")
    dr.add_argument("--node", action="append", default=[], metavar="ID", help="only this node's robot (repeatable)")
    dr.add_argument("--connect", action="append", default=[], metavar="ENDPOINT",
                    help="the Zenoh endpoint of the distributor to try")
    dr.add_argument("--keys", type=Path, metavar="DIR", help="check a key directory (teop keys): chain, expiry, keys")
    dr.add_argument("--events", type=Path, metavar="FILE", help="J_Dist's event log: is there room on its disk")
    dr.add_argument("--state", type=Path, metavar="FILE", help="J_Dist's state file: is there room on its disk")


_SUBCOMMANDS: tuple[Callable[[Any], None], ...] = (
    _add_run, _add_tui, _add_gantt, _add_check, _add_validate, _add_bench, gen_parser,
    _add_host, _add_world, _add_jdist, _add_router, _add_submit, _add_edit, _add_ros2,
    _add_fleet, _add_cancel, _add_robot, _add_doctor, keys_parser)
"""Each adds its subcommand, in the order ``teop --help`` lists them."""


def build_parser() -> argparse.ArgumentParser:
    p = Parser(
        prog="teop", epilog=EPILOG,
        description="Run a warehouse of robots with mobile agents over Eclipse Zenoh "
                    "(no central controller).")
    p.add_argument("--version", action="version", version=f"teop-hw {__version__}")
    p.add_argument("-v", "--verbose", action="count", default=0, help="more log output on stderr")
    sub = p.add_subparsers(dest="cmd", required=True, metavar="COMMAND")
    for add in _SUBCOMMANDS:
        add(sub)
    for cmd in ("tui", "host", "world", "jdist", "router", "submit", "edit", "fleet", "cancel"):
        sub.choices[cmd].add_argument("--insecure", action="store_true",
                                      help="allow plain TCP (or no access control) beyond this machine: anyone "
                                           "on the network can steer the robots (said at every start); with "
                                           "tui --web, a non-loopback --bind over plain HTTP too")
    return p



def _run_daemon(coro: Any) -> Any:
    """``asyncio.run`` on uvloop where it is installed: the daemons and benches spend much of
    their CPU in the event loop's own machinery, which uvloop does in C (about 12% less CPU
    and 11% more jobs/s in ``teop bench throughput``). The console keeps asyncio's loop."""
    try:
        import uvloop  # optional: not on Windows (pyproject)
    except ImportError:
        return asyncio.run(coro)
    with asyncio.Runner(loop_factory=uvloop.new_event_loop) as runner:
        return runner.run(coro)


def main(argv: Sequence[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    logging.basicConfig(level=[logging.WARNING, logging.INFO, logging.DEBUG][min(args.verbose, 2)],
                        format="%(levelname)s %(name)s: %(message)s", stream=sys.stderr)
    allow_insecure(bool(getattr(args, "insecure", False)))
    try:
        return _dispatch(args)
    except TeopError as exc:
        print(f"teop: error: {exc}", file=sys.stderr)
        return exc.exit_code
    except KeyboardInterrupt:
        print("teop: interrupted", file=sys.stderr)
        return 130


def _validate(args: argparse.Namespace) -> int:
    site = load_site(args.site)
    for path in args.jobs:
        load_jobs(path, site)
    print(f"{args.site}: ok ({len(site.nodes)} nodes, {len(site.robot_nodes)} robots, "
          f"{len(site.tasks)} tasks, {len(site.jobs)} jobs)")
    return 0


def _run_cmd(args: argparse.Namespace) -> int:
    site = load_site(args.site)
    if args.robots:
        site = restrict_robots(site, args.robots)
    if args.snapshot and site.world is None:
        raise ConfigError(str(args.site), "world", "--snapshot needs a simulated [world]")
    return _run_daemon(_run(site, args))


def _bench_cmd(args: argparse.Namespace) -> int:
    if args.bench == "drills":  # outside any event loop: the drills run their own
        return drills_main(args)
    return _run_daemon(_bench(args))


def _gantt(args: argparse.Namespace) -> int:
    draw_log(args.log, args.out, by=args.by, clock=args.clock, title=args.title)
    print(f"{args.out}: Gantt chart of {', '.join(map(str, args.log))}")
    return 0


def _host(args: argparse.Namespace) -> int:
    site = load_site(args.site)
    for nid in args.node:
        if nid not in site.nodes:
            raise ConfigError(str(args.site), "nodes", f"no node {show_id(nid)} in this site")
    if args.world:
        site = world_robots(site, args.world)
    _run_daemon(serve_hosts(site, args.node, args.connect,
                            time_scale=site.time_scale * args.time_scale))
    return 0


def _world(args: argparse.Namespace) -> int:
    site = load_site(args.site)
    sock = args.socket or default_socket(site)
    if args.carry:
        done = asyncio.run(world_order(sock, "carry", robot=args.carry, slot=args.slot, by="teop world --carry"))
        print(f"{args.carry} set down in bay slot {done['slot']} (was in {', '.join(done['from_zones']) or 'no zone'})")
        return 0
    return _run_daemon(serve_world(site, sock, time_scale=site.time_scale * args.time_scale, connect=args.connect))


def _jdist(args: argparse.Namespace) -> int:
    return _run_daemon(run_jdist(load_site(args.site), listen=args.listen, connect=args.connect,
                                 events=args.events, state=args.state,
                                 submit_site_jobs=args.submit_site_jobs))


def _router(args: argparse.Namespace) -> int:
    return _run_daemon(run_router(load_site(args.site), listen=args.listen, connect=args.connect))


def _submit(args: argparse.Namespace) -> int:
    site = load_site(args.site)
    load_jobs(args.jobs, site)  # one-line errors name the jobs file before anything is sent
    return asyncio.run(submit(site, args.jobs, connect=args.connect, wait=args.wait,
                              timeout_s=args.timeout))


def _cancel(args: argparse.Namespace) -> int:
    return asyncio.run(control(load_site(args.site), {"op": "cancel", "job": args.job},
                               connect=args.connect))


def _check(args: argparse.Namespace) -> int:
    report = check_file(args.log, tolerance_s=args.tolerance)  # ConfigError: proves nothing
    for note in report.notes:
        print(f"note: {note}")
    for v in report.violations:
        print(v)
    if report.violations:
        print(f"{args.log}: {len(report.violations)} violation(s)", file=sys.stderr)
        return 1
    print(f"{args.log}: ok ({report.jobs} jobs, {report.tasks_run} tasks on {report.robots} robots, "
          f"{report.events} events)")
    return 0


def _tui(args: argparse.Namespace) -> int:
    path = args.site_opt or args.site
    if path is None:
        raise ConfigError("<command line>", "SITE.toml", "give the site file (with --connect: --site SITE.toml)")
    site = load_site(path)
    scale = site.time_scale * args.time_scale

    console = _front_end("console")
    args.web = console.web_options(site, args.bind, insecure=args.insecure) if args.web else None
    if args.replay:
        asyncio.run(console.run_replay(site, args.replay, time_scale=scale, web=args.web))
        return 0
    if args.connect:
        asyncio.run(console.run_attached(site, args.connect, time_scale=scale, web=args.web))
        print(f"detached from {site.name} at {', '.join(args.connect)}")
        return 0
    args.processes, args.json, args.snapshot, args.headless = 1, None, None, False
    return asyncio.run(_run(site, args, console=True))


def _ros2_bridge(args: argparse.Namespace) -> int:
    if not 0.05 <= args.every <= 60:
        raise ConfigError("<command line>", "--every", f"{args.every} is not between 0.05 and 60 seconds")
    site = load_site(args.site)
    bridge = _front_end("ros2")
    opts = bridge.BridgeOptions(domain_id=args.domain_id, frame=args.frame, every_s=args.every, namespace=args.namespace)
    asyncio.run(bridge.run_bridge(site, args.connect, opts, time_scale=site.time_scale))
    print(f"bridge for {site.name} stopped")
    return 0


async def _run(site, args: argparse.Namespace, console: bool = False) -> int:
    events = args.events or default_events_path(site)
    scale = site.time_scale * args.time_scale

    snapshot = (args.snapshot, args.snapshot_at) if args.snapshot else None
    # In a terminal the console opens, unless asked for what only a headless run does.
    interactive = not args.headless and sys.stdout.isatty() and sys.stdin.isatty()
    if console or (interactive and args.processes == 1 and not snapshot):
        res = await _front_end("console").run_embedded(site, events_path=events, time_scale=scale, port=args.port,
                                 web=getattr(args, "web", None))
    else:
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
    print(f"time: jobs took {summary['makespan_s']} s of wall clock (first submitted to last ended); "
          f"the whole run {summary['wall_s']} s wall clock, {summary['cpu_s']} s CPU, "
          f"peak rss {summary['peak_rss_mb']} MB{workers}")
    for jid, reason in res.failed.items():
        print(f"  job {jid} failed: {reason}")
    robot_clock = any("robot_time_s" in r for r in res.records)
    unit = "simulated s" if robot_clock else "wall-clock s"
    if res.world is not None:
        print(f"world: {res.world['sim_time_s']} simulated s at time scale {scale:g} "
              f"(1 wall-clock s = {1 / scale:g} simulated s); robots busy {summary['robot_makespan_s']} "
              f"simulated s from the first task to the last, items packed {res.world['items_packed']}, "
              f"physical breaches {len(res.world['breaches'])}")
    if summary["task_durations_s"]:
        print(f"task durations ({unit}, over every run of each task):")
        for task, d in summary["task_durations_s"].items():
            print(f"  {task}: {d['n']} run{'s' if d['n'] != 1 else ''}, {d['min']}-{d['max']} "
                  f"(median {d['median']}, spread {d['spread']})")
    idle = [p["seconds"] for p in summary["idle_periods_s"]]
    if idle:
        print(f"idle between two tasks of a job on one robot ({unit}): {len(idle)} waits, "
              f"median {sorted(idle)[len(idle) // 2]:.2f}, max {max(idle):.2f}")
    if args.snapshot:
        print(f"snapshot: {args.snapshot}" if args.snapshot.exists()
              else f"snapshot: not written (the run ended before simulated second {args.snapshot_at:g})")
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
        write_json(args.json, summary)
    return 0 if res.report.ok and not res.failed and not res.script_errors else 1


_BENCHES: dict[str, Callable[[argparse.Namespace], Awaitable[int]]] = {
    "hop": run_hop, "soak": run_soak, "throughput": run_throughput, "scale": bench_scale_main,
    "central": run_central, "fig9": run_paper, "pipelines": run_paper, "all": run_paper,
}
"""``teop bench NAME``: the benches with a module of their own (sequence, pipeline, idle: below)."""


async def _bench(args: argparse.Namespace) -> int:
    if args.bench in _BENCHES:
        return await _BENCHES[args.bench](args)
    if args.bench == "distributor":
        return run_dist(args)
    if args.bench == "sequence":
        data = await bench_sequence(load_site(args.site), edits=args.edits, interval_s=args.interval,
                                    time_scale=args.time_scale, processes=args.processes)
        ok = data["versions_reaching_every_robot"] == args.edits
    elif args.bench == "pipeline":
        data = await bench_pipeline(args.robots, jobs=args.jobs, tasks=args.tasks,
                                    task_seconds=args.task_seconds, events_dir=args.events_dir)
        ok = all(r["check"] == "ok" and r["jobs_failed"] == 0 for r in data["results"])
        if args.plot:
            plot_pipeline(data, args.plot)
            print(pipeline_plot_note(data, args.plot))
    else:
        data = await bench_idle(agents=args.agents, seconds=args.seconds, relays=args.relays, policy=args.policy)
        ok = True
    if args.json:
        write_json(args.json, data)
        print(f"wrote {args.json}: the results as JSON")
    return 0 if ok else 1


async def _edit(site, args: argparse.Namespace) -> int:
    edit: dict[str, Any] = {"kind": args.kind, "task": args.task}
    if args.after is not None:
        edit["after"] = args.after
    if args.program is not None:
        try:
            edit["program"] = tomllib.loads(f"program = {args.program}")["program"]
        except tomllib.TOMLDecodeError as exc:
            raise ConfigError("<command line>", "--program", f"not a TOML array: {exc}") from None
        except (RecursionError, ValueError):
            raise ConfigError("<command line>", "--program", "not a TOML array of steps") from None
    if args.resources is not None:
        edit["resources"] = [r.strip() for r in args.resources.split(",")]
    if args.duration is not None:
        edit["duration_s"] = args.duration
    try:
        check_edit(edit)  # the same schema J_Dist applies: refuse here, before anything is sent
    except MalformedEdit as exc:
        flags = {"task": "TASK", "after": "--after", "program": "--program", "resources": "--resources",
                 "duration_s": "--duration", "kind": "KIND"}
        name = exc.field.split(".")[0].split("[")[0]
        field = flags.get(name, name) + exc.field[len(name):] if exc.field else "edit"
        raise ConfigError("<command line>", field, exc.reason) from None

    transport = await open_site_transport(site, "operator", connect=args.connect)
    control = SiteControl.client(site, transport, endpoints=args.connect)
    try:
        await control.reach()
        version = await control.edit(Edit.from_json(edit))
    except ControlError as exc:
        raise ConfigError("<command line>", args.kind, exc.said) from None
    finally:
        await transport.close()
    print(f"{args.kind} {args.task}: sequence version {version}")
    return 0


async def _robot_tool(args: argparse.Namespace) -> int:
    tools = {"check": robotcheck.robot_check, "rename": robotcheck.robot_rename,
             "calibrate": robotcheck.robot_calibrate, "jog": robotjog.robot_jog, "scan": robotscan.robot_scan}
    return await tools[args.robot_cmd](args)


_HANDLERS: dict[str, Callable[[argparse.Namespace], int]] = {
    "check": _check,
    "validate": _validate,
    "run": _run_cmd,
    "bench": _bench_cmd,
    "tui": _tui,
    "ros2": _ros2_bridge,
    "gantt": _gantt,
    "gen": gen_main,
    "host": _host,
    "world": _world,
    "jdist": _jdist,
    "router": _router,
    "submit": _submit,
    "cancel": _cancel,
    "robot": lambda args: asyncio.run(_robot_tool(args)),
    "doctor": lambda args: asyncio.run(doctor(args)),
    "keys": keys_main,
    "edit": lambda args: asyncio.run(_edit(load_site(args.site), args)),
    "fleet": lambda args: fleet_main(load_site(args.site), args),
}
"""``teop CMD``'s handler."""


def _dispatch(args: argparse.Namespace) -> int:
    handler = _HANDLERS.get(args.cmd)
    if handler is None:
        raise AssertionError(args.cmd)
    return handler(args)
