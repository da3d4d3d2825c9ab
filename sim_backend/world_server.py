"""The physics world in a process of its own: ``teop world SITE.toml --socket PATH``.

One pymunk :class:`~sim_backend.world.World` (the site's ``[world]``) with its safety check,
served on a Unix stream socket. Each robot's ``teop host`` (``--world PATH``) drives its
robot through the ``world`` driver (:mod:`drivers.world_robot`) over that socket, exactly as
a real robot's host drives it over its link; a host can be killed, frozen or cut off from
J_Dist while the world and the other robots go on. A Unix socket, not TCP: it is reached by
path, so a host inside a network namespace (a drill cutting its link to J_Dist) still has
its robot.

The wire: one JSON object a line each way. A request ``{"id": N, "op": ..., ...}`` gets
``{"id": N, "ok": true, ...}`` or ``{"id": N, "ok": false, "error": "..."}``; ``id`` 0
asks for no reply (the wheel command, like the line protocol's ``M`` with sequence 0).

Robot ops (one connection per robot, the first op is ``attach``):

- ``attach`` robot, slot, battery_mv, drain_mv_per_s: put the robot in its bay slot, or
  take it where it stands (a host restarted after a crash finds its robot where it stopped);
  refused while another connection drives it or its device is unplugged.
- ``wheels`` l, r, deadman_ms: wheel speeds (percent); the robot stops on its own when
  ``deadman_ms`` of world time pass without another one (the self-stop of the line
  firmware, ``sim_backend/line_firmware.py`` ``LineFirmware._step``). A dropped link stops
  nothing at once: the deadman does, as on a real robot.
- ``stop``, ``claw`` open, ``sense`` (every sensor at once), ``ticks`` n (answered, with the
  sensors, once the world has advanced n physics steps), ``info``.

Operator and drill ops (any connection): ``carry`` robot [slot] (an operator carries the
robot to its bay slot), ``unplug`` robot seconds (its device link pulled: the connection
drops and ``attach`` is refused meanwhile), ``battery`` robot mv (a battery going flat),
``status``.

The world's records go to the site's event log through J_Dist (``--connect``), on a signed site
under the world's own key (role ``world``; J_Dist's on J_Dist's PC), the only one whose
records of these kinds the log takes (``teop_hw.events.WRITERS``): ``collision``
and ``zone_shared`` (what ``teop check`` judges), ``world_link`` (a robot's device link
attached/detached), ``robot_carried``, ``device_unplugged``/``device_plugged``,
``battery_set``, ``world_poses`` (every robot's pose and zones, every ``poses_every_s`` of
world time) and ``world_summary`` when the server stops (as ``teop run`` reports its world).
"""

from __future__ import annotations

import asyncio
import contextlib
import json
import math
import os
import signal
import sys
import time
from pathlib import Path
from typing import Any, Mapping, Sequence

from teop_hw.errors import ConfigError, RunError, TransportError
from teop_hw.events import EventSink
from teop_hw.keys import open_site_transport
from teop_hw.model import Site

from .backing import HostWait
from .layout import LAYOUTS
from .world import World

HOST_TURN_S = 1.0
"""Longest real time the world waits for a robot's host to send its next command after a
control tick was answered: a busy PC costs its robot no world time, a frozen one stalls the
world this long once (then its robot's deadman stops it)."""
COMMANDS = frozenset({"wheels", "stop", "claw", "ticks"})
FLAT_MV = 5000.0
"""A flat battery: below the 5.5 V the motors need (``World._speed_factor``)."""
MAX_LINE = 1 << 16


def build_world(site: Site) -> World:
    """The site's world as ``teop run`` builds it (``teop_hw.runner.build_world``)."""
    if site.world is None:
        raise ConfigError(str(site.path), "world", "the site has no [world] to serve")
    w = site.world
    return World(LAYOUTS[w.layout](), seed=w.seed, noise=w.noise, physics_hz=w.physics_hz,
                 items=w.items, charger=w.charger)


class _Robot:
    """A robot's device side in the server: who drives it and its deadman."""

    def __init__(self, name: str) -> None:
        self.name = name
        self.conn: "_Conn | None" = None
        self.deadman_tick: int | None = None
        self.unplugged_until = 0.0  # monotonic
        self.wait = HostWait(HOST_TURN_S)


class _Conn:
    def __init__(self, writer: asyncio.StreamWriter) -> None:
        self.writer = writer
        self.robot: _Robot | None = None
        self.tasks: set[asyncio.Task[None]] = set()

    def send(self, obj: Mapping[str, Any]) -> None:
        if not self.writer.is_closing():
            self.writer.write(json.dumps(obj, separators=(",", ":")).encode() + b"\n")


class WorldServer:
    """The world, its socket and its records (see the module docstring)."""

    def __init__(self, site: Site, socket_path: str | Path, *, time_scale: float = 1.0,
                 connect: Sequence[str] = (), poses_every_s: float = 5.0, world: World | None = None,
                 security: Any = None) -> None:
        self.site = site
        self.world = world or build_world(site)
        self.socket_path = Path(socket_path)
        self.time_scale = time_scale
        self.connect = list(connect)
        self.security = security  # a SiteSecurity (else the site file's [security]): signed with the world's key
        self.poses_every_s = poses_every_s
        self.robots: dict[str, _Robot] = {}
        self.slots: dict[str, int] = {}  # each robot's own bay slot (from its attach)
        self.sink: EventSink | None = None
        self._transport: Any = None
        self._server: asyncio.AbstractServer | None = None
        self._tasks: list[asyncio.Task[Any]] = []
        self._conns: set[_Conn] = set()
        self.world.on_breach = lambda rec: self.note(rec["kind"], **{k: v for k, v in rec.items() if k != "kind"})
        self.world.step_hooks.append(self._deadmen)

    # -- records -------------------------------------------------------------------------------
    def note(self, kind: str, **fields: Any) -> None:
        if self.sink is not None:
            self.sink.emit(kind, **fields)

    def summary(self) -> dict[str, Any]:
        w = self.world
        return {"sim_time_s": round(w.sim_time_s, 2), "items_packed": w.items_in_packaging(),
                "breaches": list(w.breaches),
                "robots": {n: {"pose": [round(v, 1) for v in r.pose], "battery_mv": round(r.battery_mv),
                               "zones": w.zone_of(n),
                               "attached": bool(self.robots.get(n) and self.robots[n].conn)}
                           for n, r in w.robots.items()}}

    # -- life ------------------------------------------------------------------------------------
    async def start(self) -> None:
        if self.connect:
            self._transport = await _open_with_retry(self.site, self.connect, security=self.security)
            self.sink = EventSink(self._transport, "world")
        self.socket_path.parent.mkdir(parents=True, exist_ok=True)
        with contextlib.suppress(FileNotFoundError):
            self.socket_path.unlink()  # a stale socket of a server that was killed
        try:
            self._server = await asyncio.start_unix_server(self._serve, path=str(self.socket_path), limit=MAX_LINE)
        except OSError as exc:
            raise RunError(f"cannot listen on {self.socket_path}: {exc.strerror or exc}") from None
        self._tasks.append(asyncio.ensure_future(self.world.run(self.time_scale)))
        if self.poses_every_s > 0:
            self._tasks.append(asyncio.ensure_future(self._poses()))

    def raise_if_died(self) -> None:
        for task in self._tasks:
            if task.done() and not task.cancelled() and task.exception() is not None:
                exc = task.exception()
                raise RunError(f"the simulated world stopped: {type(exc).__name__}: {exc}")

    async def close(self) -> None:
        if self._server is not None:
            self._server.close()
            self._server = None
        for conn in list(self._conns):
            conn.writer.close()
        for task in self._tasks:
            task.cancel()
        await asyncio.gather(*self._tasks, return_exceptions=True)
        self._tasks = []
        with contextlib.suppress(FileNotFoundError):
            self.socket_path.unlink()
        if self.sink is not None:
            self.note("world_summary", **self.summary())
            await self.sink.flush(3.0)
            self.sink.close()
            self.sink = None
        if self._transport is not None:
            await self._transport.close()
            self._transport = None

    async def _poses(self) -> None:
        while True:
            await self.world.wait_ticks(max(1, round(self.poses_every_s / self.world.dt)))
            self.note("world_poses", sim_time_s=round(self.world.sim_time_s, 2),
                      robots={n: {"pose": [round(v, 1) for v in r.pose], "zones": self.world.zone_of(n)}
                              for n, r in self.world.robots.items()})

    def _deadmen(self) -> None:
        tick = self.world.tick
        for r in self.robots.values():
            if r.deadman_tick is not None and tick >= r.deadman_tick:
                body = self.world.robots.get(r.name)
                if body is not None:  # no command for the deadman time: it stops on its own
                    body.left_pct = body.right_pct = 0.0
                r.deadman_tick = None

    # -- the socket --------------------------------------------------------------------------------
    async def _serve(self, reader: asyncio.StreamReader, writer: asyncio.StreamWriter) -> None:
        conn = _Conn(writer)
        self._conns.add(conn)
        try:
            while True:
                try:
                    line = await reader.readline()
                except (ValueError, ConnectionError):  # a line beyond the limit, a reset
                    break
                if not line:
                    break
                try:
                    req = json.loads(line)
                    if not isinstance(req, dict):
                        raise ValueError("not an object")
                except ValueError:
                    conn.send({"id": None, "ok": False, "error": "not a JSON object line"})
                    continue
                if conn.robot is not None and req.get("op") in COMMANDS:
                    conn.robot.wait.heard()
                if req.get("op") == "ticks":  # answered later: the connection keeps serving meanwhile
                    task = asyncio.ensure_future(self._ticks(conn, req))
                    conn.tasks.add(task)
                    task.add_done_callback(conn.tasks.discard)
                    continue
                self._answer(conn, req, self._handle(conn, req))
        finally:
            self._detach(conn)
            for task in list(conn.tasks):
                task.cancel()
            self._conns.discard(conn)
            writer.close()

    def _answer(self, conn: _Conn, req: Mapping[str, Any], result: dict[str, Any] | str) -> None:
        rid = req.get("id")
        if not rid:
            return
        if isinstance(result, str):
            conn.send({"id": rid, "ok": False, "error": result})
        else:
            conn.send({"id": rid, "ok": True, **result})

    async def _ticks(self, conn: _Conn, req: Mapping[str, Any]) -> None:
        try:
            n = max(1, min(100_000, int(req.get("n", 1))))
        except (TypeError, ValueError):
            self._answer(conn, req, "ticks: n must be an integer")
            return
        await self.world.wait_ticks(n)
        if conn.robot is None or conn.robot.conn is not conn:
            self._answer(conn, req, "not attached")
            return
        self._answer(conn, req, self._sense(conn.robot.name))
        conn.robot.wait.replied()  # the host's turn: the world waits a moment for its next command

    def _sense(self, name: str) -> dict[str, Any]:
        w = self.world
        body = w.robots[name]
        return {"t": w.sim_time_s, "tick": w.tick, "distance": w.distance_cm(name),
                "left": w.side_distance_cm(name, "left"), "right": w.side_distance_cm(name, "right"),
                "colour": w.floor_colour(name).value, "reflect": list(w.line_reflect_pct(name)),
                "touch": body.touching, "tacho": list(body.tacho_deg), "battery_mv": body.battery_mv}

    def _handle(self, conn: _Conn, req: Mapping[str, Any]) -> dict[str, Any] | str:
        op = req.get("op")
        try:
            if op == "attach":
                return self._attach(conn, req)
            if op in ("wheels", "stop", "claw", "sense", "info"):
                robot = conn.robot
                if robot is None or robot.conn is not conn:
                    return "not attached"
                return self._robot_op(robot, op, req)
            if op == "carry":
                return self._carry(str(req["robot"]), req.get("slot"), str(req.get("by") or "operator"))
            if op == "unplug":
                return self._unplug(str(req["robot"]), float(req["seconds"]))
            if op == "battery":
                return self._battery(str(req["robot"]), float(req["mv"]))
            if op == "status":
                return self.summary()
        except KeyError as exc:
            return f"{op}: missing {exc.args[0]}"
        except (TypeError, ValueError) as exc:
            return f"{op}: {exc}"
        return f"unknown op {op!r}"

    def _attach(self, conn: _Conn, req: Mapping[str, Any]) -> dict[str, Any] | str:
        name = str(req["robot"])
        robot = self.robots.setdefault(name, _Robot(name))
        if robot.conn is not None and robot.conn is not conn:
            return f"robot {name} is driven by another connection"
        if time.monotonic() < robot.unplugged_until:
            return f"robot {name}: no device (its link is pulled)"
        slot = int(req["slot"])
        if name not in self.world.robots:
            self.world.add_robot(name, slot=slot, battery_mv=float(req.get("battery_mv", 8000)),
                                 drain_mv_per_s=float(req.get("drain_mv_per_s", 4.0)))
        self.slots.setdefault(name, slot)
        robot.conn, conn.robot = conn, robot
        if robot.wait not in self.world.holds:
            self.world.holds.append(robot.wait)
        self.note("world_link", robot=name, state="attached", zones=self.world.zone_of(name))
        return {"dt": self.world.dt, "control_every": self.world.control_every, "t": self.world.sim_time_s,
                "time_scale": self.time_scale, "pose": list(self.world.robots[name].pose)}

    def _detach(self, conn: _Conn) -> None:
        robot = conn.robot
        conn.robot = None
        if robot is None or robot.conn is not conn:
            return
        robot.conn = None
        if robot.wait in self.world.holds:
            self.world.holds.remove(robot.wait)
        self.note("world_link", robot=robot.name, state="detached", zones=self.world.zone_of(robot.name))

    def _robot_op(self, robot: _Robot, op: str, req: Mapping[str, Any]) -> dict[str, Any]:
        body = self.world.robots[robot.name]
        if op == "wheels":
            left = max(-100.0, min(100.0, float(req["l"])))
            right = max(-100.0, min(100.0, float(req["r"])))
            ms = max(1.0, min(10_000.0, float(req["deadman_ms"])))
            body.left_pct, body.right_pct = left, right
            robot.deadman_tick = (self.world.tick + math.ceil(ms / 1000.0 / self.world.dt)) if left or right else None
            return {}
        if op == "stop":
            body.left_pct = body.right_pct = 0.0
            robot.deadman_tick = None
            return {}
        if op == "claw":
            self.world.set_claw(robot.name, bool(req["open"]))
            return {}
        if op == "sense":
            return self._sense(robot.name)
        x, y, h = body.pose
        return {"pose": [x, y, h], "zones": self.world.zone_of(robot.name), "slot": self.slots.get(robot.name)}

    def _known(self, name: str) -> None:
        if name not in self.world.robots:
            raise ValueError(f"no robot {name!r} in the world")

    def _carry(self, name: str, slot: Any, by: str) -> dict[str, Any]:
        """An operator lifts the robot and sets it down in a bay slot (its own by default)."""
        self._known(name)
        number = int(slot) if slot is not None else self.slots.get(name)
        if number is None or not 1 <= number <= len(self.world.layout.slots):
            raise ValueError(f"robot {name}: no bay slot {slot!r}")
        x, y, heading = self.world.layout.slots[number - 1]
        for other, body in self.world.robots.items():
            if other != name and math.hypot(body.pose[0] - x, body.pose[1] - y) < 16.0:
                raise ValueError(f"slot {number} is taken by {other}")
        before = self.world.zone_of(name)
        body = self.world.robots[name]
        body.left_pct = body.right_pct = 0.0
        if name in self.robots:
            self.robots[name].deadman_tick = None
        self.world.place(name, x, y, heading)
        self.note("robot_carried", robot=name, slot=number, by=by, from_zones=before,
                  sim_time_s=round(self.world.sim_time_s, 3))
        return {"slot": number, "from_zones": before}

    def _unplug(self, name: str, seconds: float) -> dict[str, Any]:
        self._known(name)
        robot = self.robots.setdefault(name, _Robot(name))
        robot.unplugged_until = time.monotonic() + max(0.0, seconds)
        self.note("device_unplugged", robot=name, seconds=seconds)
        if robot.conn is not None:
            robot.conn.writer.close()  # the host reads EOF: its link is lost

        async def plug_back() -> None:
            await asyncio.sleep(max(0.0, seconds))
            self.note("device_plugged", robot=name)

        self._tasks.append(asyncio.ensure_future(plug_back()))
        return {"until_s": seconds}

    def _battery(self, name: str, mv: float) -> dict[str, Any]:
        self._known(name)
        if not 0 <= mv <= 20000:
            raise ValueError(f"battery {mv} mV is out of range (0..20000)")
        self.world.robots[name].battery_mv = mv
        self.note("battery_set", robot=name, battery_mv=mv)
        return {"battery_mv": mv}


async def _open_with_retry(site: Site, connect: Sequence[str], timeout_s: float = 30.0, security: Any = None) -> Any:
    """J_Dist (the site's router) may come up after the world: wait for it, saying so once."""
    end = time.monotonic() + timeout_s
    said = False
    while True:
        try:
            return await open_site_transport(site, "world", connect=connect, security=security)
        except TransportError:
            if time.monotonic() > end:
                raise
            if not said:
                print(f"teop world: waiting for the site's router at {', '.join(connect)}", file=sys.stderr, flush=True)
                said = True
            await asyncio.sleep(0.5)


async def serve_world(site: Site, socket_path: Path, *, time_scale: float, connect: Sequence[str],
                      poses_every_s: float = 5.0) -> int:
    """``teop world``: serve the world until SIGINT/SIGTERM."""
    server = WorldServer(site, socket_path, time_scale=time_scale, connect=connect, poses_every_s=poses_every_s)
    stop = asyncio.Event()
    loop = asyncio.get_running_loop()
    for sig in (signal.SIGINT, signal.SIGTERM):
        with contextlib.suppress(NotImplementedError, RuntimeError):
            loop.add_signal_handler(sig, stop.set)
    try:
        await server.start()
        where = f", records to {', '.join(connect)}" if connect else " (no event log: give --connect)"
        print(f"teop world: {site.world.layout if site.world else ''} world of {site.name} on {socket_path}"
              f"{where}; time scale {time_scale:g}; Ctrl-C to stop", file=sys.stderr, flush=True)
        while not stop.is_set():
            with contextlib.suppress(asyncio.TimeoutError):
                await asyncio.wait_for(stop.wait(), 0.5)
            server.raise_if_died()
    finally:
        await server.close()
    return 0


class WorldClient:
    """A connection to a world server for one-off orders (operator, drills, tests)."""

    def __init__(self, socket_path: str | Path, *, timeout_s: float = 5.0) -> None:
        self.socket_path = str(socket_path)
        self.timeout_s = timeout_s
        self._reader: asyncio.StreamReader | None = None
        self._writer: asyncio.StreamWriter | None = None
        self._next = 0

    async def __aenter__(self) -> "WorldClient":
        try:
            self._reader, self._writer = await asyncio.open_unix_connection(self.socket_path, limit=MAX_LINE)
        except OSError as exc:
            raise RunError(f"no world server on {self.socket_path}: {exc.strerror or exc}") from None
        return self

    async def __aexit__(self, *exc: Any) -> None:
        if self._writer is not None:
            self._writer.close()
            with contextlib.suppress(Exception):
                await self._writer.wait_closed()

    async def call(self, op: str, **fields: Any) -> dict[str, Any]:
        """One order; its answer, or RunError with the server's reason."""
        assert self._reader is not None and self._writer is not None, "use async with"
        self._next += 1
        self._writer.write(json.dumps({"id": self._next, "op": op, **fields}).encode() + b"\n")
        try:
            while True:
                line = await asyncio.wait_for(self._reader.readline(), self.timeout_s)
                if not line:
                    raise RunError(f"world server on {self.socket_path} closed the connection")
                reply = json.loads(line)
                if reply.get("id") == self._next:
                    break
        except asyncio.TimeoutError:
            raise RunError(f"world server on {self.socket_path}: no answer to {op} within {self.timeout_s:g} s") from None
        if not reply.get("ok"):
            raise RunError(f"world server: {reply.get('error')}")
        return {k: v for k, v in reply.items() if k not in ("id", "ok")}


async def world_order(socket_path: Path, op: str, **fields: Any) -> dict[str, Any]:
    async with WorldClient(socket_path) as client:
        return await client.call(op, **fields)


def default_socket(site: Site) -> Path:
    """Where ``teop world`` listens unless told (per user, per site)."""
    base = os.environ.get("XDG_RUNTIME_DIR") or "/tmp"
    return Path(base) / f"teop-world-{site.name}.sock"


__all__ = ["FLAT_MV", "WorldClient", "WorldServer", "build_world", "default_socket", "serve_world",
           "world_order"]
