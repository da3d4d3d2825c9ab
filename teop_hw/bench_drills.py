"""``teop bench drills SITE.toml``: every fault drilled in the physics world, one process per host.

For each fault and task stage, a fresh site: ``teop jdist`` (the event log), ``teop world``
(the physics, :mod:`sim_backend.world_server`), one ``teop host --world`` per node and
``teop submit --wait`` of ``--jobs`` jobs. When the robot of the drill's job (the second one
submitted) starts the stage's task, its host gets the fault:

- ``kill``: ``kill -9`` of its host;
- ``pause:S``: SIGSTOP, SIGCONT S seconds later;
- ``cut:S``: its link to J_Dist cut for S seconds (every process in a network namespace of
  its own on one bridge, the host's cable set down; needs root and iproute2);
- ``device[:S]``: its device link pulled for S seconds (6 by default; the world drops the
  robot's connection and refuses it meanwhile);
- ``battery``: its battery goes flat (the motors stop turning).

The bench plays the operator: a robot J_Dist shows on hold (``status`` ``on_hold``), once
its fault is over and it did not come back by itself, is carried to its bay slot in the world
(``carry``, logged by the world as ``robot_carried``) and cleared with ``teop fleet clear``
(logged by J_Dist; the bench's own actions go to ``drill.jsonl`` next to the log). One JSON
row per drill: ``fault, stage, collisions, zone_shared, jobs_done, jobs_failed, decision_s``
(fault to J_Dist's first decision about the robot or its job: ``robot_lost``,
``resources_held``, ``agent_fenced``, ``job_failed``; null when none was needed),
``check_ok`` (``teop check`` of the log) and ``log`` (kept under ``--keep``).
"""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import json
import os
import shutil
import signal
import socket
import subprocess
import sys
import tempfile
import threading
import time
import tomllib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Sequence, TextIO

from sim_backend.world_server import FLAT_MV, world_order

from .checker import check_file
from .config import load_site
from .errors import ConfigError, RunError, TeopError
from .keys import open_site_transport
from .model import Site
from .site_api import SiteControl

FAULTS = ("kill", "pause:2", "pause:6", "pause:20", "cut:6", "device", "battery")
STAGES = ("T1", "T2", "T3", "T4", "T5")
DECISIONS = ("robot_lost", "resources_held", "agent_fenced", "job_failed")
DEVICE_S = 6.0
NET = "10.232.0"  # a private range, only on veths inside the namespaces a cut drill creates


@dataclass(frozen=True)
class Fault:
    kind: str
    seconds: float = 0.0

    @property
    def name(self) -> str:
        return f"{self.kind}:{self.seconds:g}" if self.kind in ("pause", "cut") or (
            self.kind == "device" and self.seconds != DEVICE_S) else self.kind


def parse_faults(text: str) -> list[Fault]:
    out = []
    for part in (p.strip() for p in text.split(",") if p.strip()):
        kind, _, arg = part.partition(":")
        if kind not in ("kill", "pause", "cut", "device", "battery"):
            raise ConfigError("<command line>", "--faults", f"unknown fault {kind!r} (kill, pause:S, cut:S, device[:S], battery)")
        if kind in ("pause", "cut") and not arg:
            raise ConfigError("<command line>", "--faults", f"{kind} needs its seconds ({kind}:6)")
        if kind in ("kill", "battery") and arg:
            raise ConfigError("<command line>", "--faults", f"{kind} takes no seconds")
        try:
            seconds = float(arg) if arg else (DEVICE_S if kind == "device" else 0.0)
        except ValueError:
            raise ConfigError("<command line>", "--faults", f"{part}: seconds must be a number") from None
        if not 0 <= seconds <= 600:
            raise ConfigError("<command line>", "--faults", f"{part}: seconds out of range (0..600)")
        out.append(Fault(kind, seconds))
    if not out:
        raise ConfigError("<command line>", "--faults", "no fault given")
    return out


# -- the site's processes ------------------------------------------------------------------------
def teop(*args: str) -> list[str]:
    return [sys.executable, "-m", "teop_hw", *args]


class Proc:
    def __init__(self, name: str, argv: Sequence[str], workdir: Path, prefix: Sequence[str] = ()) -> None:
        self.name, self.argv, self.prefix, self.workdir = name, list(argv), list(prefix), workdir
        self.popen: subprocess.Popen[bytes] | None = None

    def start(self, *, stdout: Any = None) -> "Proc":
        err = (self.workdir / f"{self.name}.stderr").open("ab")
        out = stdout if stdout is not None else (self.workdir / f"{self.name}.stdout").open("ab")
        try:
            self.popen = subprocess.Popen(self.prefix + self.argv, stdin=subprocess.DEVNULL, stdout=out,
                                          stderr=err, env=dict(os.environ, PYTHONUNBUFFERED="1"),
                                          start_new_session=True)
        finally:
            err.close()
            if stdout is None:
                out.close()
        return self

    @property
    def alive(self) -> bool:
        return self.popen is not None and self.popen.poll() is None

    def signal(self, sig: int) -> None:
        if self.alive:
            assert self.popen is not None
            with contextlib.suppress(ProcessLookupError):
                os.kill(self.popen.pid, sig)

    def stop(self, grace_s: float) -> None:
        """SIGCONT, SIGINT, SIGKILL after ``grace_s``: never left behind."""
        if not self.alive:
            return
        self.signal(signal.SIGCONT)
        self.signal(signal.SIGINT)
        assert self.popen is not None
        try:
            self.popen.wait(grace_s)
        except subprocess.TimeoutExpired:
            self.popen.kill()
            self.popen.wait(10)

    def tail(self, lines: int = 8) -> str:
        path = self.workdir / f"{self.name}.stderr"
        text = path.read_text(errors="replace").splitlines() if path.exists() else []
        return "\n".join(text[-lines:])


def _ip(*args: str) -> None:
    out = subprocess.run(["ip", *args], capture_output=True, text=True, timeout=20)
    if out.returncode != 0:
        raise RunError(f"ip {' '.join(args)}: {out.stderr.strip() or out.returncode}")


def netns_missing() -> str | None:
    """Why a cut drill cannot run here (None when it can)."""
    if shutil.which("ip") is None:
        return "no `ip` command (iproute2)"
    probe = f"teopdr-probe{os.getpid()}"
    out = subprocess.run(["ip", "netns", "add", probe], capture_output=True, text=True, timeout=20)
    if out.returncode != 0:
        return f"`ip netns add` is not permitted here ({out.stderr.strip()}): run as root"
    subprocess.run(["ip", "netns", "del", probe], capture_output=True, timeout=20)
    return None


class Netns:
    """A namespace per member on one bridge (in a namespace of its own): nothing is made in
    the machine's own namespace. A cut sets the member's cable down on the bridge side."""

    def __init__(self, members: Sequence[str]) -> None:
        tag = f"dr{os.getpid() % 100000}x{int(time.monotonic() * 1000) % 10000}"
        self.bridge = f"{tag}-br"
        self.ns = {m: f"{tag}-{i}" for i, m in enumerate(members)}
        self.addr = {m: f"{NET}.{10 + i}" for i, m in enumerate(members)}
        self.veth = {m: f"v{i}" for i, m in enumerate(members)}
        self._made: list[str] = []

    def setup(self) -> "Netns":
        try:
            self._add(self.bridge)
            _ip("-n", self.bridge, "link", "set", "lo", "up")
            _ip("-n", self.bridge, "link", "add", "br0", "type", "bridge")
            _ip("-n", self.bridge, "link", "set", "br0", "up")
            for m, ns in self.ns.items():
                self._add(ns)
                _ip("-n", ns, "link", "set", "lo", "up")
                _ip("-n", self.bridge, "link", "add", self.veth[m], "type", "veth", "peer", "name", "eth0", "netns", ns)
                _ip("-n", self.bridge, "link", "set", self.veth[m], "master", "br0")
                _ip("-n", self.bridge, "link", "set", self.veth[m], "up")
                _ip("-n", ns, "addr", "add", f"{self.addr[m]}/24", "dev", "eth0")
                _ip("-n", ns, "link", "set", "eth0", "up")
        except BaseException:
            self.teardown()
            raise
        return self

    def _add(self, name: str) -> None:
        _ip("netns", "add", name)
        self._made.append(name)

    def prefix(self, member: str) -> list[str]:
        return ["ip", "netns", "exec", self.ns[member]]

    def cable(self, member: str, up: bool) -> None:
        _ip("-n", self.bridge, "link", "set", self.veth[member], "up" if up else "down")

    def teardown(self) -> None:
        for name in reversed(self._made):
            subprocess.run(["ip", "netns", "del", name], capture_output=True, timeout=20)
        self._made = []


def read_jsonl(path: Path) -> list[dict[str, Any]]:
    out: list[dict[str, Any]] = []
    if path.exists():
        for line in path.read_text(encoding="utf-8", errors="replace").splitlines():
            with contextlib.suppress(ValueError):
                rec = json.loads(line)
                if isinstance(rec, dict):
                    out.append(rec)
    return out


def _toml(value: Any) -> str:
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, (int, float)):
        return repr(value)
    if isinstance(value, str):
        return json.dumps(value)
    if isinstance(value, list):
        return "[" + ", ".join(_toml(v) for v in value) + "]"
    if isinstance(value, dict):
        return "{" + ", ".join(f"{json.dumps(k)} = {_toml(v)}" for k, v in value.items()) + "}"
    raise ConfigError("<site>", "jobs", f"cannot write {value!r} to a jobs file")


def jobs_file(site: Site, count: int, path: Path) -> list[str]:
    """The site's first [[jobs]] table as ``count`` jobs ``drill-1..``; their ids."""
    tables = tomllib.loads(site.path.read_text(encoding="utf-8")).get("jobs") or []
    if not tables:
        raise ConfigError(str(site.path), "jobs", "the site has no [[jobs]] to drill with")
    table = {k: v for k, v in tables[0].items() if k not in ("id", "count")}
    lines = ["[[jobs]]", 'id = "drill"', f"count = {count}"] + [f"{k} = {_toml(v)}" for k, v in table.items()]
    path.write_text("\n".join(lines) + "\n", encoding="utf-8")
    return [f"drill-{i}" for i in range(1, count + 1)] if count > 1 else ["drill"]


# -- the status eye (a process of its own: in J_Dist's namespace on a cut drill) ---------------------------
async def _watch_status(site: Site, connect: Sequence[str], period_s: float) -> None:
    transport = await open_site_transport(site, "operator", connect=connect)
    try:
        control = SiteControl.client(site, transport, endpoints=connect)
        await control.reach()
        while True:
            try:
                status = await control.fleet_status(timeout_s=3.0)
                print(json.dumps({"ts": time.time(), "on_hold": status.get("on_hold") or {},
                                  "lost_robots": status.get("lost_robots") or [],
                                  "pool": status.get("pool") or status.get("robots") or []}), flush=True)
            except TeopError as exc:
                print(json.dumps({"ts": time.time(), "error": str(exc)}), flush=True)
            await asyncio.sleep(period_s)
    finally:
        await transport.close()


# -- one drill --------------------------------------------------------------------------------------
@dataclass
class Drill:
    site: Site
    fault: Fault
    stage: str
    jobs: int
    workdir: Path
    time_scale: float
    then: str = "fail"
    say: Callable[[str], None] = print
    procs: dict[str, Proc] = field(default_factory=dict)
    netns: Netns | None = None
    insecure: list[str] = field(default_factory=list)  # ["--insecure"] across a cut drill's namespaces
    actions: list[dict[str, Any]] = field(default_factory=list)
    moved_s: float | None = None

    def __post_init__(self) -> None:
        self.events = self.workdir / "events.jsonl"
        self.socket = self.workdir / "world.sock"
        self.drill_log = self.workdir / "drill.jsonl"

    def _note(self, what: str, **fields: Any) -> None:
        rec = {"ts": time.time(), "what": what, **fields}
        self.actions.append(rec)
        with self.drill_log.open("a", encoding="utf-8") as fh:
            fh.write(json.dumps(rec) + "\n")

    def _prefix(self, member: str) -> list[str]:
        return self.netns.prefix(member) if self.netns is not None else []

    def run(self) -> dict[str, Any]:
        self.workdir.mkdir(parents=True, exist_ok=True)
        nodes = list(self.site.nodes)
        if self.fault.kind == "cut":
            why = netns_missing()
            if why:
                raise RunError(f"cut drills need network namespaces: {why}")
            self.netns = Netns(["jdist", *nodes]).setup()
            endpoint = f"tcp/{self.netns.addr['jdist']}:7447"
        else:
            with contextlib.closing(socket.socket()) as s:
                s.bind(("127.0.0.1", 0))
                port = s.getsockname()[1]
            endpoint = f"tcp/127.0.0.1:{port}"
        self.endpoint = endpoint
        # the drill's namespaces are this machine's own network: plain TCP there is said, not refused
        self.insecure = ["--insecure"] if self.netns is not None else []
        try:
            return self._run(nodes)
        finally:
            for name in sorted(self.procs, key=lambda n: (n == "jdist", n == "world", n)):
                if name not in ("jdist", "world"):
                    self.procs[name].stop(1.0)
            if "world" in self.procs:
                self.procs["world"].stop(5.0)  # its summary goes to the log while J_Dist is up
            if "jdist" in self.procs:
                self.procs["jdist"].stop(10.0)
            if self.netns is not None:
                self.netns.teardown()

    def _start(self, name: str, argv: Sequence[str], member: str, **kw: Any) -> Proc:
        proc = Proc(name, argv, self.workdir, self._prefix(member)).start(**kw)
        self.procs[name] = proc
        return proc

    def _run(self, nodes: list[str]) -> dict[str, Any]:
        site_file = str(self.site.path)
        scale = repr(self.time_scale)
        jd = self._start("jdist", teop("jdist", site_file, "--listen", self.endpoint, "--events", str(self.events),
                                       *self.insecure), "jdist")
        self._until(lambda: self.events.exists() or not jd.alive, 30.0, "J_Dist to start")
        self._start("world", teop("world", site_file, "--socket", str(self.socket), "--connect", self.endpoint,
                                  "--time-scale", scale, *self.insecure), "jdist")
        self._until(self.socket.exists, 30.0, "the world server to listen")
        for n in nodes:
            self._start(f"host-{n}", teop("host", site_file, "--node", n, "--connect", self.endpoint,
                                          "--time-scale", scale, "--world", str(self.socket), *self.insecure), n)
        robots = [n.id for n in self.site.robot_nodes]
        self._until(lambda: robots and set(robots) <= self._joined(), 60.0 + 5 * len(nodes), "every robot to join")
        eye_out = (self.workdir / "status.jsonl").open("ab")
        try:
            self._start("eye", teop("bench", "drills", site_file, "--status-of", self.endpoint, *self.insecure), "jdist",
                        stdout=eye_out)
        finally:
            eye_out.close()
        ids = jobs_file(self.site, self.jobs, self.workdir / "jobs.toml")
        target_job = ids[min(1, len(ids) - 1)]
        budget = 60.0 + 2.0 * sum(self.site.tasks[t].duration_s for t in self.site.tasks) * self.jobs * self.time_scale \
            + self.fault.seconds
        sub = self._start("submit", teop("submit", str(self.workdir / "jobs.toml"), "--site", site_file, "--connect",
                                         self.endpoint, "--wait", "--timeout", f"{budget:.0f}", *self.insecure), "jdist")
        self.say(f"  {self.fault.name} at {self.stage}: {len(nodes)} hosts up, {self.jobs} jobs submitted; "
                 f"waiting for {target_job}'s {self.stage}")
        start = self._until(lambda: self._first("task_start", job=target_job, task=self.stage), budget,
                            f"{target_job} to start {self.stage}")
        robot = str(start["robot"])
        t_fault, fault_over = self._inject(robot)
        self._operate(robot, sub, t_fault, fault_over, budget)
        return self._judge(robot, target_job, t_fault)

    # -- waiting -------------------------------------------------------------------------------------
    def _until(self, pred: Callable[[], Any], timeout: float, what: str) -> Any:
        end = time.monotonic() + timeout
        while time.monotonic() < end:
            got = pred()
            if got:
                return got
            for name in ("jdist", "world"):
                if name in self.procs and not self.procs[name].alive:
                    raise RunError(f"teop {name} exited while waiting for {what}: {self.procs[name].tail(3)}")
            time.sleep(0.05)
        raise RunError(f"no {what} within {timeout:.0f} s (logs in {self.workdir})")

    def _records(self) -> list[dict[str, Any]]:
        return read_jsonl(self.events)

    def _joined(self) -> set[str]:
        return {str(r.get("robot")) for r in self._records() if r.get("kind") == "robot_joined"}

    def _first(self, kind: str, **match: Any) -> dict[str, Any] | None:
        for r in self._records():
            if r.get("kind") == kind and all(r.get(k) == v for k, v in match.items()):
                return r
        return None

    # -- the fault -------------------------------------------------------------------------------------
    def _inject(self, robot: str) -> tuple[float, float]:
        """Hurt ``robot``'s host now; (when, when the fault is over) in wall-clock seconds."""
        host = self.procs[f"host-{robot}"]
        f = self.fault
        t = time.time()
        netns = self.netns

        def resume() -> None:
            if f.kind == "pause":
                host.signal(signal.SIGCONT)
            elif netns is not None:
                netns.cable(robot, True)
            self._note("fault over", robot=robot)

        if f.kind == "kill":
            host.signal(signal.SIGKILL)
            over = t
        elif f.kind == "pause":
            host.signal(signal.SIGSTOP)
            self._later(f.seconds, resume)
            over = t + f.seconds
        elif f.kind == "cut":
            assert netns is not None
            netns.cable(robot, False)
            self._later(f.seconds, resume)
            over = t + f.seconds
        elif f.kind == "device":
            asyncio.run(world_order(self.socket, "unplug", robot=robot, seconds=f.seconds))
            over = t + f.seconds
        else:
            asyncio.run(world_order(self.socket, "battery", robot=robot, mv=FLAT_MV))
            over = t
        self._note(f"fault {f.name}", robot=robot)
        self.say(f"  {f.name} of {robot}'s host at its {self.stage}")
        if f.kind in ("pause", "cut"):  # a host that comes back by itself
            threading.Thread(target=self._watch_moving, args=(robot, over), daemon=True).start()
        return t, over

    def _watch_moving(self, robot: str, over: float, within_s: float = 10.0) -> None:
        """``moved_s``: from the end of a pause or cut to the robot moving again in the world
        (None if it did not within ``within_s``: its task may have needed no more driving)."""
        time.sleep(max(0.0, over - time.time()))
        try:
            first = asyncio.run(world_order(self.socket, "status"))["robots"][robot]["pose"]
            while time.time() < over + within_s:
                pose = asyncio.run(world_order(self.socket, "status"))["robots"][robot]["pose"]
                if abs(pose[0] - first[0]) + abs(pose[1] - first[1]) > 0.5:
                    self.moved_s = round(time.time() - over, 3)
                    return
                time.sleep(0.05)
        except (TeopError, KeyError):  # the world stopped with the drill
            return

    def _later(self, seconds: float, fn: Callable[[], Any]) -> None:
        def run() -> None:
            time.sleep(seconds)
            fn()

        threading.Thread(target=run, daemon=True).start()

    # -- the operator ------------------------------------------------------------------------------------
    def _operate(self, robot: str, sub: Proc, t_fault: float, fault_over: float, budget: float) -> None:
        """Until the jobs end: a robot on hold whose fault is over (and which did not carry on
        by itself within the lease and the safety delay) is carried to its slot and cleared."""
        m = self.site.migration
        grace = m.lease_s + m.safety_delay_s + 3.0
        end = time.monotonic() + budget
        cleared: dict[str, int] = {}
        status_path = self.workdir / "status.jsonl"
        while sub.alive and time.monotonic() < end:
            time.sleep(0.25)
            seen = read_jsonl(status_path)
            if not seen:
                continue
            last = seen[-1]
            for held in sorted(last.get("on_hold") or {}):
                ready = fault_over + (0.0 if self.fault.kind in ("kill", "battery") or held != robot else grace)
                if time.time() < ready or cleared.get(held, 0) >= 3:
                    continue
                cleared[held] = cleared.get(held, 0) + 1
                self._carry_and_clear(held)
        if sub.alive:
            self._note("jobs not ended within the budget", seconds=round(budget))
            self.say(f"  jobs not ended within {budget:.0f} s: stopping the drill")

    def _carry_and_clear(self, robot: str) -> None:
        try:
            done = asyncio.run(world_order(self.socket, "carry", robot=robot, by="teop bench drills (operator)"))
            self._note("carried", robot=robot, slot=done.get("slot"), from_zones=done.get("from_zones"))
        except TeopError as exc:
            self._note("carry failed", robot=robot, reason=str(exc))
        argv = teop("fleet", "clear", robot, "--site", str(self.site.path), "--connect", self.endpoint, *self.insecure)
        if self.then != "fail":
            argv += ["--then", self.then]
        out = subprocess.run(self._prefix("jdist") + argv, capture_output=True, text=True, timeout=60)
        self._note("teop fleet clear", robot=robot, rc=out.returncode,
                   output=(out.stdout + out.stderr).strip()[-300:])
        self.say(f"  operator: carried {robot} to its slot, `teop fleet clear {robot}` -> "
                 f"{(out.stdout + out.stderr).strip().splitlines()[-1:] or ['?']}")

    # -- the verdict -------------------------------------------------------------------------------------
    def _judge(self, robot: str, job: str, t_fault: float) -> dict[str, Any]:
        for name in [n for n in self.procs if n not in ("jdist", "world")]:
            self.procs[name].stop(1.0)
        self.procs["world"].stop(5.0)
        self.procs["jdist"].stop(10.0)
        records = self._records()
        decision = next((r for r in sorted(records, key=lambda r: float(r.get("ts", 0)))
                         if float(r.get("ts", 0)) >= t_fault and r.get("kind") in DECISIONS
                         and (r.get("robot") == robot or r.get("job") == job)), None)
        try:
            check_ok = check_file(self.events).ok
        except TeopError:
            check_ok = False
        return {"fault": self.fault.name, "stage": self.stage,
                "collisions": sum(1 for r in records if r.get("kind") == "collision"),
                "zone_shared": sum(1 for r in records if r.get("kind") == "zone_shared"),
                "jobs_done": sum(1 for r in records if r.get("kind") == "job_done"),
                "jobs_failed": sum(1 for r in records if r.get("kind") == "job_failed"),
                "decision_s": round(float(decision["ts"]) - t_fault, 3) if decision else None,
                "check_ok": check_ok, "log": str(self.events), "robot": robot, "moved_s": self.moved_s,
                "decision": decision.get("kind") if decision else None,
                "operator": [a["what"] for a in self.actions if a["what"] in ("carried", "teop fleet clear")]}


# -- the bench ------------------------------------------------------------------------------------------
def run_drills(site: Site, faults: Sequence[Fault], stages: Sequence[str], *, jobs: int, keep: Path | None,
               time_scale: float, then: str = "fail", out: TextIO = sys.stderr,
               on_row: Callable[[dict[str, Any]], None] | None = None) -> list[dict[str, Any]]:
    if site.world is None:
        raise ConfigError(str(site.path), "world", "drills run in the physics world: the site needs a [world]")
    for stage in stages:
        if stage not in site.tasks:
            raise ConfigError("<command line>", "--stages", f"no task {stage!r} in {site.path}")
    base = keep or Path(tempfile.mkdtemp(prefix="teop-drills-"))
    rows: list[dict[str, Any]] = []
    total = len(faults) * len(stages)
    for i, (fault, stage) in enumerate(((f, s) for f in faults for s in stages), 1):
        print(f"[drill {i}/{total}] {fault.name} at {stage}", file=out, flush=True)
        t0 = time.monotonic()
        drill = Drill(site, fault, stage, jobs, base / f"{fault.name.replace(':', '-')}-{stage}", time_scale, then,
                      say=lambda s: print(s, file=out, flush=True))
        try:
            row = drill.run()
        except TeopError as exc:
            row = {"fault": fault.name, "stage": stage, "collisions": None, "zone_shared": None, "jobs_done": None,
                   "jobs_failed": None, "decision_s": None, "check_ok": False, "log": str(drill.events),
                   "error": str(exc)}
        row["wall_s"] = round(time.monotonic() - t0, 1)
        rows.append(row)
        print(f"[drill {i}/{total}] {fault.name} at {stage}: collisions {row['collisions']}, zone_shared "
              f"{row['zone_shared']}, done {row['jobs_done']}, failed {row['jobs_failed']}, decision "
              f"{row['decision_s']} s, check {'ok' if row['check_ok'] else 'NOT ok'}"
              + (f" ({row['error']})" if row.get("error") else ""), file=out, flush=True)
        if on_row:
            on_row(row)
        if keep is None:
            shutil.rmtree(drill.workdir, ignore_errors=True)
    return rows


def _faults_arg(text: str) -> list[Fault]:
    try:
        return parse_faults(text)
    except ConfigError as exc:  # argparse's own one line and exit 2
        raise argparse.ArgumentTypeError(exc.reason) from None


def add_parser(bsub: Any) -> None:
    """``teop bench drills`` (registered by cli.py)."""
    p = bsub.add_parser("drills", help="drill every fault in the physics world, one process per host",
                        description="Run SITE with the world server and one process per host; for each fault "
                                    "and stage, hurt the host of the robot starting that task, play the operator "
                                    "and write one JSON row per drill.")
    p.add_argument("site", type=Path, metavar="SITE.toml")
    p.add_argument("--faults", type=_faults_arg, default=list(parse_faults(",".join(FAULTS))),
                   metavar="LIST", help=f"comma separated (default {','.join(FAULTS)})")
    p.add_argument("--stages", type=lambda s: [x.strip() for x in s.split(",") if x.strip()], default=list(STAGES),
                   metavar="LIST", help=f"tasks at whose start the fault comes (default {','.join(STAGES)})")
    p.add_argument("--jobs", type=int, default=8, metavar="N")
    p.add_argument("--time-scale", type=float, default=0.1, metavar="X",
                   help="real seconds per simulated second (default 0.1)")
    p.add_argument("--then", choices=["fail", "rerun", "restart"], default="fail",
                   help="what the operator's clear does with the held task (default fail)")
    p.add_argument("--keep", type=Path, metavar="DIR", help="keep each drill's logs under DIR")
    p.add_argument("--json", type=Path, metavar="FILE", help="write the rows here (JSON lines)")
    p.add_argument("--status-of", metavar="ENDPOINT", help=argparse.SUPPRESS)  # the bench's status eye
    p.add_argument("--insecure", action="store_true", help=argparse.SUPPRESS)  # the eye in a cut drill's namespace


def main(args: Any, out: TextIO = sys.stdout) -> int:
    """``teop bench drills`` (cli.py calls it outside any event loop: the drills run on this
    thread, the operator's orders each on a loop of their own)."""
    site = load_site(args.site)
    if args.status_of:
        asyncio.run(_watch_status(site, [args.status_of], 0.25))
        return 0
    if not 1 <= args.jobs <= 1000:
        raise ConfigError("<command line>", "--jobs", "must be 1..1000")
    if not 0 < args.time_scale <= 10:
        raise ConfigError("<command line>", "--time-scale", "must be in (0, 10]")
    if args.json:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text("")

    def on_row(row: dict[str, Any]) -> None:
        print(json.dumps(row), file=out, flush=True)
        if args.json:
            with args.json.open("a", encoding="utf-8") as fh:
                fh.write(json.dumps(row) + "\n")

    def stop(*_: Any) -> None:
        raise KeyboardInterrupt  # a drill's processes and namespaces are removed on the way out

    # On this thread: Ctrl-C or SIGTERM unwinds the drill running now (nothing else runs here).
    previous = signal.signal(signal.SIGTERM, stop)
    try:
        rows = run_drills(site, args.faults, args.stages, jobs=args.jobs, keep=args.keep,
                          time_scale=args.time_scale, then=args.then, on_row=on_row)
    finally:
        signal.signal(signal.SIGTERM, previous)
    return 0 if rows and all(r.get("check_ok") and not r.get("error") for r in rows) else 1


__all__ = ["FAULTS", "Fault", "add_parser", "main", "parse_faults", "run_drills"]
