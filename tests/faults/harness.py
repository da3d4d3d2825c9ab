"""A real multi-process site on one machine, and a nemesis that hurts it (Jepsen style).

:class:`FaultSite` starts ``teop jdist`` and one ``teop host`` process per node (or per
group of nodes) as subprocesses, submits jobs with ``teop submit --wait`` and watches the
site's events. :class:`Nemesis` injects the faults: pause (SIGSTOP, SIGCONT after a
while), ``kill -9``, SIGINT, SIGTERM, a restart with the same arguments and, on a site
spread over network namespaces (:class:`Netns`), a link going down and up.

Everything is bounded: every wait has a deadline, every process is killed at teardown,
every namespace is deleted (even when the test failed), and each process's stderr goes to
a file that :meth:`FaultSite.diagnostics` shows on failure.

Triggers ("right after the first release", "mid-task") come from the distributor's own
``--events`` file (the log the checker judges) and from a watcher subprocess (``python -m
tests.faults.harness watch``) that writes, as they happen, the event records published on
the site's bus and every liveliness token appearing or vanishing (how the harness knows
that hosts are up).
"""

from __future__ import annotations

import contextlib
import json
import os
import shutil
import signal
import socket
import subprocess
import sys
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Iterable, Sequence

from tests import waits

ROOT = Path(__file__).resolve().parents[2]
CONFIGS = ROOT / "configs"
PYTHON = sys.executable

Record = dict[str, Any]


def free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def teop_argv(*args: str) -> list[str]:
    """The ``teop`` command of this working tree (``python -m teop_hw``)."""
    return [PYTHON, "-m", "teop_hw", *args]


_HELP: dict[str, str] = {}


def cli_help(*cmd: str) -> str:
    """``teop CMD --help`` of this tree (cached): which flags the CLI has today."""
    key = " ".join(cmd)
    if key not in _HELP:
        out = subprocess.run(teop_argv(*cmd, "--help"), capture_output=True, text=True, timeout=30,
                             cwd=ROOT)
        _HELP[key] = out.stdout + out.stderr
    return _HELP[key]


def read_jsonl(path: Path) -> list[Record]:
    """Every complete JSON object line of ``path`` (a torn last line is left out)."""
    if not path.exists():
        return []
    out: list[Record] = []
    for line in path.read_text(encoding="utf-8", errors="replace").splitlines():
        with contextlib.suppress(ValueError):
            rec = json.loads(line)
            if isinstance(rec, dict):
                out.append(rec)
    return out


def tail(path: Path, lines: int = 40) -> str:
    if not path.exists():
        return "(no file)"
    text = path.read_text(encoding="utf-8", errors="replace").splitlines()
    return "\n".join(text[-lines:]) or "(empty)"


# -- processes ------------------------------------------------------------------------------------
class Proc:
    """One subprocess of the site, restartable with the same arguments."""

    def __init__(self, name: str, argv: Sequence[str], log_dir: Path, *, prefix: Sequence[str] = ()) -> None:
        self.name = name
        self.argv = list(argv)
        self.prefix = list(prefix)  # e.g. ["ip", "netns", "exec", NS] (it execs: same pid)
        self.log_dir = log_dir
        self.popen: subprocess.Popen[bytes] | None = None
        self.starts = 0
        self.paused = False
        self.stderr_paths: list[Path] = []
        self.stdout_paths: list[Path] = []

    def start(self) -> "Proc":
        if self.alive:
            raise RuntimeError(f"{self.name} is already running")
        self.starts += 1
        err = self.log_dir / f"{self.name}.{self.starts}.stderr"
        out = self.log_dir / f"{self.name}.{self.starts}.stdout"
        self.stderr_paths.append(err)
        self.stdout_paths.append(out)
        env = dict(os.environ, PYTHONUNBUFFERED="1")
        with err.open("wb") as ferr, out.open("wb") as fout:
            self.popen = subprocess.Popen(self.prefix + self.argv, stdin=subprocess.DEVNULL,
                                          stdout=fout, stderr=ferr, cwd=ROOT, env=env,
                                          start_new_session=True)
        self.paused = False
        return self

    @property
    def pid(self) -> int:
        assert self.popen is not None, f"{self.name} was never started"
        return self.popen.pid

    @property
    def alive(self) -> bool:
        return self.popen is not None and self.popen.poll() is None

    @property
    def returncode(self) -> int | None:
        return None if self.popen is None else self.popen.poll()

    def send(self, sig: int) -> None:
        if self.alive:
            with contextlib.suppress(ProcessLookupError):
                os.kill(self.pid, sig)

    def wait(self, timeout: float) -> int | None:
        """The exit status, or None if still running after ``timeout`` seconds."""
        if self.popen is None:
            return None
        try:
            return self.popen.wait(timeout)
        except subprocess.TimeoutExpired:
            return None

    def stop(self, grace_s: float = 3.0) -> None:
        """SIGCONT, SIGINT, then SIGKILL after ``grace_s``: never leaves the process behind."""
        if not self.alive:
            return
        self.send(signal.SIGCONT)
        self.paused = False
        self.send(signal.SIGINT)
        if self.wait(grace_s) is None:
            self.kill9()

    def kill9(self) -> None:
        if self.popen is None:
            return
        with contextlib.suppress(ProcessLookupError):
            self.popen.kill()
        self.popen.wait(10)
        self.paused = False

    @property
    def stdout(self) -> str:
        return self.stdout_paths[-1].read_text(errors="replace") if self.stdout_paths else ""

    @property
    def stderr(self) -> str:
        return self.stderr_paths[-1].read_text(errors="replace") if self.stderr_paths else ""

    def diagnostics(self, lines: int = 30) -> str:
        parts = []
        for i, path in enumerate(self.stderr_paths, 1):
            parts.append(f"--- {self.name} start {i} stderr ({path}) ---\n{tail(path, lines)}")
        return "\n".join(parts)


# -- network namespaces ---------------------------------------------------------------------------
NETNS_NET = "10.231.0"  # a private test range, only ever on veths inside namespaces we create


def _ip(*args: str, check: bool = True) -> subprocess.CompletedProcess[str]:
    out = subprocess.run(["ip", *args], capture_output=True, text=True, timeout=20)
    if check and out.returncode != 0:
        raise RuntimeError(f"ip {' '.join(args)}: {out.stderr.strip() or out.returncode}")
    return out


def netns_unavailable() -> str | None:
    """Why network-namespace tests cannot run here, or None when they can."""
    for tool in ("ip", "ss"):
        if shutil.which(tool) is None:
            return f"no `{tool}` command (iproute2)"
    probe = f"teopft-probe{os.getpid()}"
    out = _ip("netns", "add", probe, check=False)
    if out.returncode != 0:
        return f"`ip netns add` is not permitted here: {out.stderr.strip()}"
    _ip("netns", "del", probe, check=False)
    return None


class Netns:
    """One namespace per member, all on one bridge (in a namespace of its own).

    Member i gets ``10.231.0.(10+i)`` on its ``eth0``; the bridge side of its cable is
    ``v<i>`` in the bridge namespace. A link fault sets that side down (a pulled cable).
    Nothing is created in the machine's own namespace.
    """

    def __init__(self, members: Sequence[str]) -> None:
        self.tag = f"tf{os.getpid() % 100000}x{int(time.monotonic() * 1000) % 10000}"
        self.members = list(members)
        self.bridge = f"{self.tag}-br"
        self.ns = {m: f"{self.tag}-{m}" for m in self.members}
        self.addr = {m: f"{NETNS_NET}.{10 + i}" for i, m in enumerate(self.members)}
        self.veth = {m: f"v{i}" for i, m in enumerate(self.members)}
        self._created: list[str] = []

    def setup(self) -> "Netns":
        try:
            self._add(self.bridge)
            _ip("-n", self.bridge, "link", "set", "lo", "up")
            _ip("-n", self.bridge, "link", "add", "br0", "type", "bridge")
            _ip("-n", self.bridge, "link", "set", "br0", "up")
            for m in self.members:
                ns, veth = self.ns[m], self.veth[m]
                self._add(ns)
                _ip("-n", ns, "link", "set", "lo", "up")
                _ip("-n", self.bridge, "link", "add", veth, "type", "veth", "peer", "name", "eth0",
                    "netns", ns)
                _ip("-n", self.bridge, "link", "set", veth, "master", "br0")
                _ip("-n", self.bridge, "link", "set", veth, "up")
                _ip("-n", ns, "addr", "add", f"{self.addr[m]}/24", "dev", "eth0")
                _ip("-n", ns, "link", "set", "eth0", "up")
        except BaseException:
            self.teardown()
            raise
        return self

    def _add(self, name: str) -> None:
        _ip("netns", "add", name)
        self._created.append(name)

    def prefix(self, member: str) -> list[str]:
        return ["ip", "netns", "exec", self.ns[member]]

    def link_down(self, member: str) -> None:
        _ip("-n", self.bridge, "link", "set", self.veth[member], "down")

    def link_up(self, member: str) -> None:
        _ip("-n", self.bridge, "link", "set", self.veth[member], "up")

    def teardown(self) -> None:
        for name in reversed(self._created):
            _ip("netns", "del", name, check=False)
        self._created = []


# -- the site -------------------------------------------------------------------------------------
@dataclass
class SubmitResult:
    rc: int | None
    """Exit status; None if the harness had to kill it at its deadline."""
    stdout: str
    stderr: str
    seconds: float
    accepted: list[str] = field(default_factory=list)


class EventTail:
    """Incremental reader of JSON-lines files (the watcher's and the distributor's)."""

    def __init__(self, paths: Iterable[Path]) -> None:
        self.paths = list(paths)
        self._offsets = {p: 0 for p in self.paths}
        self.records: list[Record] = []

    def poll(self) -> list[Record]:
        new: list[Record] = []
        for p in self.paths:
            if not p.exists():
                continue
            size = p.stat().st_size
            if size < self._offsets[p]:
                self._offsets[p] = 0  # truncated and rewritten (a restarted writer)
            with p.open("rb") as fh:
                fh.seek(self._offsets[p])
                chunk = fh.read()
            end = chunk.rfind(b"\n")
            if end < 0:
                continue
            self._offsets[p] += end + 1
            for line in chunk[:end].splitlines():
                with contextlib.suppress(ValueError):
                    rec = json.loads(line)
                    if isinstance(rec, dict):
                        new.append(rec)
        self.records += new
        return new


class FaultSite:
    """``teop jdist`` + ``teop host`` processes of one site, a watcher and ``teop submit``."""

    def __init__(self, site_file: Path, workdir: Path, *, netns: Netns | None = None,
                 state: bool = False, time_scale: float | None = None) -> None:
        from teop_hw.config import load_site

        self.site_file = Path(site_file)
        self.site = load_site(self.site_file)
        self.workdir = workdir
        self.workdir.mkdir(parents=True, exist_ok=True)
        self.netns = netns
        self.time_scale = time_scale  # the hosts' --time-scale (timed tasks run that much faster)
        self.events = workdir / "events.jsonl"
        self.watch_file = workdir / "watch.jsonl"
        self.state_file: Path | None = workdir / "jdist.state" if state else None
        if netns is not None:
            self.port = 7447  # every namespace has its own ports
            self.endpoint = f"tcp/{netns.addr['jdist']}:{self.port}"
        else:
            self.port = free_port()
            self.endpoint = f"tcp/127.0.0.1:{self.port}"
        # the namespaces' network is this machine's own: plain TCP there is said, not refused
        self.insecure = ["--insecure"] if netns is not None else []
        self.procs: dict[str, Proc] = {}
        self.hosts: dict[str, Proc] = {}  # node id -> the process hosting it
        self.submits: list[Proc] = []
        self.tail = EventTail([self.watch_file, self.events])
        self.faults: list[tuple[float, str]] = []

    # -- processes ---------------------------------------------------------------------------------
    def _prefix(self, member: str) -> list[str]:
        return self.netns.prefix(member) if self.netns is not None else []

    def jdist_argv(self) -> list[str]:
        argv = teop_argv("jdist", str(self.site_file), "--listen", self.endpoint,
                         "--events", str(self.events), *self.insecure)
        if self.state_file is not None:
            argv += ["--state", str(self.state_file)]
        return argv

    def start(self, groups: Sequence[Sequence[str]] | None = None, *, own: Sequence[str] | None = None,
              timeout: float = 30.0) -> "FaultSite":
        """Start J_Dist, the watcher and the hosts: one process per group (default one per
        node), or with ``own`` those nodes in a process each and the rest in one (fewer
        processes on a 2-core machine; across namespaces every node keeps its own)."""
        if groups is None and own is not None and self.netns is None:
            rest = [n for n in self.site.nodes if n not in own]
            groups = [[n] for n in own] + ([rest] if rest else [])
        groups = [list(g) for g in (groups or [[n] for n in self.site.nodes])]
        jd = self.procs["jdist"] = Proc("jdist", self.jdist_argv(), self.workdir,
                                        prefix=self._prefix("jdist")).start()
        self.wait_listening(jd, timeout)
        watch = Proc("watch", [PYTHON, "-m", "tests.faults.harness", "watch", "--prefix", self.site.prefix,
                               "--connect", self.endpoint, "--out", str(self.watch_file)],
                     self.workdir, prefix=self._prefix("jdist"))
        self.procs["watch"] = watch.start()
        self._wait_for_line(watch, "ready", timeout)
        for group in groups:
            self.start_host(group)
        self.wait_alive([n for g in groups for n in g], timeout)
        return self

    def host_argv(self, nodes: Sequence[str]) -> list[str]:
        argv = teop_argv("host", str(self.site_file), "--connect", self.endpoint, *self.insecure)
        if self.time_scale is not None:
            argv += ["--time-scale", f"{self.time_scale:g}"]
        for n in nodes:
            argv += ["--node", n]
        return argv

    def start_host(self, nodes: Sequence[str], *, name: str | None = None, member: str | None = None) -> Proc:
        """A ``teop host`` process for ``nodes``, in the namespace of the first node (or of
        ``member``, another PC of the namespaced site)."""
        name = name or "host-" + "+".join(nodes)
        proc = Proc(name, self.host_argv(nodes), self.workdir, prefix=self._prefix(member or nodes[0]))
        self.procs[name] = proc.start()
        for n in nodes:
            self.hosts.setdefault(n, proc)
        return proc

    def wait_listening(self, proc: Proc, timeout: float) -> None:
        """The distributor is up once its port listens."""
        def up() -> bool:
            if not proc.alive:
                raise AssertionError(f"{proc.name} exited with {proc.returncode} at start-up:\n"
                                     f"{proc.diagnostics()}")
            if self.netns is None:
                return waits.listening(f"tcp/127.0.0.1:{self.port}")
            return self._listening_in_netns()

        waits.until_sync(up, timeout, f"{proc.name} listening\n{proc.diagnostics()}")

    def _listening_in_netns(self) -> bool:
        assert self.netns is not None
        out = subprocess.run(self.netns.prefix("jdist") + ["ss", "-Hltn", f"sport = :{self.port}"],
                             capture_output=True, text=True, timeout=10)
        return bool(out.stdout.strip())

    def _wait_for_line(self, proc: Proc, word: str, timeout: float) -> None:
        def said() -> bool:
            if word in proc.stdout:
                return True
            if not proc.alive:
                raise AssertionError(f"{proc.name} exited with {proc.returncode}:\n{proc.diagnostics()}")
            return False

        waits.until_sync(said, timeout, f"{proc.name} saying {word!r}")

    def alive_nodes(self) -> set[str]:
        """Nodes whose host liveliness token the watcher last saw present."""
        state: dict[str, bool] = {}
        for rec in self.tail.records:
            # Hosts hold <prefix>/alive/node/<id>; robots in the pool also hold alive/robot/<id>.
            if rec.get("kind") == "_alive" and "/alive/node/" in str(rec["key"]):
                state[str(rec["key"]).rsplit("/", 1)[-1]] = bool(rec["alive"])
        return {n for n, up in state.items() if up}

    def wait_alive(self, nodes: Iterable[str], timeout: float) -> None:
        want = set(nodes)

        def up() -> bool:
            self.tail.poll()
            if want <= self.alive_nodes():
                return True
            for p in self.procs.values():
                if p.name.startswith("host-") and not p.alive and p.starts and \
                        any(self.hosts.get(n) is p for n in want):
                    raise AssertionError(f"{p.name} exited with {p.returncode} at start-up:\n{p.diagnostics()}")
            return False

        try:
            waits.until_sync(up, timeout, "the hosts up")
        except AssertionError:
            raise AssertionError(f"hosts not up after {timeout:.0f} s: {sorted(want - self.alive_nodes())}\n"
                                 + self.diagnostics()) from None
        time.sleep(0.3)  # no record says the distributor's pool has heard the same tokens: a moment for it

    # -- jobs ----------------------------------------------------------------------------------------
    def jobs_file(self, count: int, sequence: Sequence[str] = ("T1", "T2", "T3"), *, name: str = "J") -> Path:
        path = self.workdir / f"jobs-{name}.toml"
        seq = ", ".join(f'"{t}"' for t in sequence)
        path.write_text(f'[[jobs]]\nid = "{name}"\ncount = {count}\nsequences = [[{seq}]]\n')
        return path

    def submit(self, jobs: Path, *, timeout_s: float) -> Proc:
        """``teop submit JOBS --wait`` in the background (with ``--timeout`` where the CLI has it)."""
        argv = teop_argv("submit", str(jobs), "--site", str(self.site_file), "--connect", self.endpoint,
                         "--wait", *self.insecure)
        if "--timeout" in cli_help("submit"):
            argv += ["--timeout", f"{timeout_s:g}"]
        proc = Proc(f"submit{len(self.submits) + 1}", argv, self.workdir, prefix=self._prefix("jdist"))
        self.submits.append(proc)
        self.procs[proc.name] = proc.start()
        return proc

    def submit_result(self, proc: Proc, deadline_s: float) -> SubmitResult:
        """Wait (bounded) for a submit; kill it at the deadline (``rc`` is then None)."""
        t0 = time.monotonic()
        rc = proc.wait(deadline_s)
        if rc is None:
            proc.kill9()
        out = proc.stdout
        accepted: list[str] = []
        for line in out.splitlines():
            if line.startswith("accepted:"):
                accepted = [j.strip() for j in line.split(":", 1)[1].split(",") if j.strip()]
        return SubmitResult(rc, out, proc.stderr, time.monotonic() - t0, accepted)

    def clear(self, robot: str, then: str = "fail", *, timeout_s: float = 30.0) -> subprocess.CompletedProcess[str]:
        """The operator: ``teop fleet clear ROBOT --then THEN`` (after making the robot safe)."""
        self.faults.append((time.time(), f"clear {robot} --then {then}"))
        argv = self._prefix("jdist") + teop_argv("fleet", "clear", robot, "--site", str(self.site_file),
                                                 "--connect", self.endpoint, "--then", then, *self.insecure)
        return subprocess.run(argv, capture_output=True, text=True, timeout=timeout_s, cwd=ROOT)

    # -- events ----------------------------------------------------------------------------------------
    def wait_event(self, pred: Callable[[Record], bool], timeout: float, *, what: str = "an event") -> Record:
        """The first record (seen so far or arriving within ``timeout``) that ``pred`` accepts."""
        for rec in self.tail.records:
            if pred(rec):
                return rec
        def found() -> Record | None:
            return next((rec for rec in self.tail.poll() if pred(rec)), None)

        try:
            return waits.until_sync(found, timeout, what, every=0.005)
        except AssertionError:
            raise AssertionError(f"no {what} within {timeout:.0f} s\n" + self.diagnostics()) from None

    def records(self) -> list[Record]:
        """The distributor's event log (what the checker judges)."""
        return read_jsonl(self.events)

    def watched(self) -> list[Record]:
        self.tail.poll()
        return read_jsonl(self.watch_file)

    def stop_jdist(self, grace_s: float = 10.0) -> int | None:
        """SIGINT to J_Dist so it flushes its log; SIGKILL after ``grace_s``."""
        jd = self.procs["jdist"]
        if not jd.alive:
            return jd.returncode
        jd.send(signal.SIGCONT)
        jd.send(signal.SIGINT)
        rc = jd.wait(grace_s)
        if rc is None:
            jd.kill9()
        return rc

    def close(self) -> None:
        """Kill every process (submits, hosts, watcher, J_Dist), then delete the namespaces."""
        try:
            order = [p for p in self.procs.values() if p.name.startswith("submit")] + \
                    [p for p in self.procs.values() if p.name.startswith("host")] + \
                    [p for p in self.procs.values() if p.name in ("watch", "jdist")]
            rest = [p for p in self.procs.values() if p not in order]
            for p in rest + order:
                p.send(signal.SIGCONT)
                p.send(signal.SIGINT)
            # The scenario was judged already: a host still draining after this is just killed.
            deadline = time.monotonic() + 0.5
            for p in rest + order:
                if p.wait(max(0.05, deadline - time.monotonic())) is None:
                    p.kill9()
        finally:
            if self.netns is not None:
                self.netns.teardown()

    def diagnostics(self) -> str:
        parts = [f"site {self.site_file.name}, endpoint {self.endpoint}, workdir {self.workdir}",
                 f"faults: {self.faults}"]
        for p in self.procs.values():
            state = "running" if p.alive else f"exit {p.returncode}"
            parts.append(f"{p.name}: {state}, {' '.join(p.prefix + p.argv[2:])}")
        for p in self.procs.values():
            parts.append(p.diagnostics())
        return "\n".join(parts)


# -- the nemesis ------------------------------------------------------------------------------------
class Nemesis:
    """Faults on a :class:`FaultSite`, each logged with its wall-clock time."""

    def __init__(self, site: FaultSite) -> None:
        self.site = site
        self._threads: list[threading.Thread] = []

    def _note(self, what: str) -> float:
        now = time.time()
        self.site.faults.append((round(now, 3), what))
        return now

    def stop(self, proc: Proc) -> float:
        """SIGSTOP: the process freezes (a busy PC, a stalled Wi-Fi driver)."""
        proc.send(signal.SIGSTOP)
        proc.paused = True
        return self._note(f"SIGSTOP {proc.name}")

    def cont(self, proc: Proc) -> float:
        proc.send(signal.SIGCONT)
        proc.paused = False
        return self._note(f"SIGCONT {proc.name}")

    def pause(self, proc: Proc, seconds: float) -> threading.Thread:
        """SIGSTOP now, SIGCONT ``seconds`` later (in the background)."""
        self.stop(proc)
        th = threading.Timer(seconds, self.cont, (proc,))
        th.daemon = True
        th.start()
        self._threads.append(th)
        return th

    def kill9(self, proc: Proc) -> float:
        proc.kill9()
        return self._note(f"kill -9 {proc.name}")

    def interrupt(self, proc: Proc) -> float:
        proc.send(signal.SIGINT)
        return self._note(f"SIGINT {proc.name}")

    def terminate(self, proc: Proc) -> float:
        proc.send(signal.SIGTERM)
        return self._note(f"SIGTERM {proc.name}")

    def restart(self, proc: Proc) -> float:
        """Start ``proc`` again with the same arguments (kill -9 first if it still runs)."""
        if proc.alive:
            proc.kill9()
        proc.start()
        return self._note(f"restart {proc.name}")

    def link_down(self, member: str) -> float:
        assert self.site.netns is not None, "link faults need a site in network namespaces"
        self.site.netns.link_down(member)
        return self._note(f"link down {member}")

    def link_up(self, member: str) -> float:
        assert self.site.netns is not None, "link faults need a site in network namespaces"
        self.site.netns.link_up(member)
        return self._note(f"link up {member}")

    def join(self, timeout: float = 30.0) -> None:
        for th in self._threads:
            th.join(timeout)


# -- judging a run -----------------------------------------------------------------------------------
@dataclass
class Verdict:
    records: list[Record]
    ends: dict[str, Record]
    done: list[str]
    failed: dict[str, str]
    check_output: str
    check_rc: int


def judge(site: FaultSite, jobs: Sequence[str], sub: SubmitResult, *, jdist_rc_ok: bool = True) -> Verdict:
    """The after-scenario checks: every job ended (done, or failed with a reason) in time,
    ``submit --wait`` exited non-zero iff a job failed, and the checker (``teop check``
    and :func:`teop_hw.checker.check_file`) is clean on the distributor's log."""
    from teop_hw.checker import check_file

    t_stop = time.time()  # a job the distributor fails only because it is stopped now did not end in time
    rc = site.stop_jdist()
    records = site.records()
    diag = site.diagnostics()
    assert records, f"the distributor wrote no event log at {site.events}\n{diag}"
    ends = {str(r["job"]): r for r in records if r.get("kind") in ("job_done", "job_failed")}
    late = [j for j in jobs if j not in ends or float(ends[j].get("ts", 0)) >= t_stop]
    assert not late, (f"jobs that did not end (job_done or job_failed) within the bound: {late}; "
                      f"teop submit rc={sub.rc} after {sub.seconds:.1f} s: {sub.stdout.strip()[-300:]}\n{diag}")
    failed = {j: str(ends[j].get("reason", "")) for j in jobs if ends[j]["kind"] == "job_failed"}
    assert all(r.strip() for r in failed.values()), f"a job failed without a reason: {failed}"
    done = [j for j in jobs if ends[j]["kind"] == "job_done"]
    assert sub.rc is not None, f"teop submit --wait did not exit within its bound\n{diag}"
    if failed:
        assert sub.rc != 0, f"jobs {sorted(failed)} failed but teop submit --wait exited 0:\n{sub.stdout}"
    else:
        assert sub.rc == 0, f"every job is done but teop submit --wait exited {sub.rc}:\n{sub.stdout}{sub.stderr}"
    out = subprocess.run(teop_argv("check", str(site.events)), capture_output=True, text=True, timeout=60,
                         cwd=ROOT)
    report = check_file(site.events)
    assert out.returncode == 0 and report.ok, (
        f"teop check {site.events} exited {out.returncode}:\n{out.stdout}{out.stderr}\n"
        f"check_file: {report.violations[:20]}\nfaults: {site.faults}")
    if jdist_rc_ok:
        assert rc in (0, 130), f"teop jdist exited {rc} on SIGINT\n{site.procs['jdist'].diagnostics()}"
    return Verdict(records, ends, done, failed, out.stdout, out.returncode)


def held_then_cleared(fs: FaultSite, robot: str, job: str, t_fault: float, then: str = "fail") -> Record:
    """Wait for J_Dist to hold ``robot``'s ground for ``job``; check that nobody starts a task on
    it meanwhile (a moment past the decision), then clear it as the operator would."""
    held = fs.wait_event(lambda r: r.get("kind") == "resources_held" and r.get("robot") == robot
                         and r.get("job") == job and r.get("cause") == "lost", 30, what=f"{robot}'s ground held")
    time.sleep(1.0)  # the behaviour under test: the other jobs go on; none of them may enter the held zone
    zones = set(held["resources"])
    intruders = [r for r in fs.records() if r.get("kind") == "task_start" and r.get("robot") != robot
                 and float(r["ts"]) > t_fault and zones & set(r.get("resources") or ())]
    assert not intruders, f"tasks started in {sorted(zones)} while {robot} may stand there: {intruders}"
    out = fs.clear(robot, then)
    assert out.returncode == 0, f"teop fleet clear {robot} --then {then}: {out.stdout}{out.stderr}"
    return held


def starts_of(records: Iterable[Record], job: str, task: str) -> list[Record]:
    return [r for r in records if r.get("kind") == "task_start" and r.get("job") == job and r.get("task") == task]


def decision_after(records: Iterable[Record], t_fault: float, job: str) -> Record | None:
    """The first decision about ``job`` after a fault at ``t_fault``: its ``job_failed``, the
    re-run's ``task_start`` (``rerun: true``), an ``agent_fenced`` record of its agent, or
    its lost robot's ground held (``resources_held`` with ``cause: "lost"``)."""
    for rec in sorted(records, key=lambda r: float(r.get("ts", 0))):
        if float(rec.get("ts", 0)) < t_fault:
            continue
        kind = rec.get("kind")
        if kind == "job_failed" and rec.get("job") == job:
            return rec
        if kind == "resources_held" and rec.get("job") == job and rec.get("cause") == "lost":
            return rec
        if kind == "task_start" and rec.get("job") == job and rec.get("rerun"):
            return rec
        if kind == "agent_fenced" and (rec.get("job") in (None, job) or str(rec.get("agent", "")).startswith(job + ":")):
            return rec
    return None


# -- the watcher (a subprocess: python -m tests.faults.harness watch ...) --------------------------------
def _watch_main(argv: Sequence[str]) -> int:
    import argparse

    import zenoh

    p = argparse.ArgumentParser(prog="watch")
    p.add_argument("cmd", choices=["watch"])
    p.add_argument("--prefix", required=True)
    p.add_argument("--connect", required=True)
    p.add_argument("--out", type=Path, required=True)
    args = p.parse_args(argv)
    cfg = zenoh.Config()
    cfg.insert_json5("mode", '"client"')
    cfg.insert_json5("connect/endpoints", json.dumps([args.connect]))
    cfg.insert_json5("scouting/multicast/enabled", "false")
    cfg.insert_json5("scouting/gossip/enabled", "false")
    def opened() -> zenoh.Session | None:
        with contextlib.suppress(zenoh.ZError):
            return zenoh.open(cfg)
        return None

    try:
        session = waits.until_sync(opened, 20.0, "the router", every=0.2)
    except AssertionError:
        print("watch: cannot reach the router", file=sys.stderr)
        return 1
    lock = threading.Lock()
    fh = args.out.open("a", encoding="utf-8")

    def write(line: str) -> None:
        with lock:
            fh.write(line.rstrip("\n") + "\n")
            fh.flush()  # a trigger must see a record the moment it arrives

    def on_event(sample: zenoh.Sample) -> None:
        write(sample.payload.to_string())

    def on_token(sample: zenoh.Sample) -> None:
        write(json.dumps({"ts": time.time(), "kind": "_alive", "key": str(sample.key_expr),
                          "alive": sample.kind == zenoh.SampleKind.PUT}))

    stop = threading.Event()
    signal.signal(signal.SIGINT, lambda *_: stop.set())
    signal.signal(signal.SIGTERM, lambda *_: stop.set())
    subs = [session.declare_subscriber(f"{args.prefix}/events/**", on_event),
            session.liveliness().declare_subscriber(f"{args.prefix}/alive/**", on_token, history=True)]
    print("ready", flush=True)
    stop.wait(600.0)  # a watcher never outlives a test by more than this
    for s in subs:
        with contextlib.suppress(Exception):
            s.undeclare()
    with contextlib.suppress(Exception):
        session.close()
    fh.close()
    return 0


if __name__ == "__main__":
    sys.exit(_watch_main(sys.argv[1:]))
