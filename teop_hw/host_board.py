"""What a host knows of the robots from their beacons (:class:`StateBoard`), and what the
hosts of one process share on a site: one beacon board and one event sink per session."""

from __future__ import annotations

import asyncio
import logging
from typing import Any

from . import protocol as wire
from .errors import AgentRejected, TeopError
from .events import EventSink
from .model import RobotState
from .transport import Transport

log = logging.getLogger(__name__)

ASK_STATE_TIMEOUTS_S = (0.5, 1.0, 2.0, 4.0)
"""How long each direct ask of a robot the board has no state for waits (then it waits for beacons)."""


class StateBoard:
    """The robot states this host has heard on the beacons, and waiters on them.

    A beacon also says whether the robot takes new work (in the pool, not draining, its
    lease valid): an agent that would book a robot (it serves S1*) is attracted only by
    robots that do, so a drained robot never makes agents spin towards it."""

    def __init__(self) -> None:
        self._states: dict[str, tuple[RobotState, bool, bool]] = {}
        self._working: dict[str, tuple[str, int | None]] = {}  # robot -> the job and sequence it runs now
        self._waiters: dict[RobotState, list[asyncio.Future]] = {}
        self._booked: dict[tuple[str, int | None], list[asyncio.Future]] = {}  # woken when a robot takes a job

    def update(self, robot: str, state: RobotState, busy: bool, accepting: bool = True,
               working: RobotState | None = None) -> None:
        self._states[robot] = (state, busy, accepting)
        if working is not None and working.job is not None:
            self._working[robot] = (working.job, working.seq)
        else:
            self._working.pop(robot, None)
        for job, seq in ((state.job, state.seq), (working.job, working.seq) if working else (None, None)):
            if job is not None:
                for fut in self._booked.get((job, seq), ()):
                    if not fut.done():
                        fut.set_result(True)
        if self._serves(state, busy, accepting, state):
            for fut in self._waiters.get(state, ()):
                if not fut.done():
                    fut.set_result(True)

    def forget(self, robot: str) -> None:
        self._states.pop(robot, None)
        self._working.pop(robot, None)

    @staticmethod
    def _serves(state: RobotState, busy: bool, accepting: bool, serves: RobotState) -> bool:
        return state == serves and not busy and (accepting or not serves.free)

    def matches(self, serves: RobotState) -> set[str]:
        return {r for r, (s, busy, acc) in self._states.items() if self._serves(s, busy, acc, serves)}

    def booked_for(self, job: str | None, seq: int | None) -> set[str]:
        """Robots now working on (or waiting in) that job's sequence."""
        if job is None:
            return set()
        return ({r for r, (s, _, _) in self._states.items() if s.job == job and s.seq == seq}
                | {r for r, js in self._working.items() if js == (job, seq)})

    async def wait_for(self, serves: RobotState, timeout: float, *, booked: bool = False) -> bool:
        """True as soon as some robot is free in ``serves`` (or, with ``booked``, as soon as a
        robot takes that job's sequence); False after ``timeout``."""
        if self.matches(serves) or (booked and self.booked_for(serves.job, serves.seq)):
            return True
        fut = asyncio.get_running_loop().create_future()
        lists = [self._waiters.setdefault(serves, [])]
        if booked and serves.job is not None:
            lists.append(self._booked.setdefault((serves.job, serves.seq), []))
        for waiting in lists:
            waiting.append(fut)
        try:
            return await asyncio.wait_for(fut, timeout)
        except asyncio.TimeoutError:
            return False
        finally:
            self._unwait(serves, fut)

    def _unwait(self, serves: RobotState, fut: asyncio.Future) -> None:
        _discard(self._waiters, serves, fut)
        if serves.job is not None:
            _discard(self._booked, (serves.job, serves.seq), fut)


def _discard(table: dict[Any, list[asyncio.Future]], key: Any, fut: asyncio.Future) -> None:
    waiting = table.get(key)
    if waiting and fut in waiting:
        waiting.remove(fut)
        if not waiting:
            del table[key]


class _HostsShare:
    """What the hosts of one process share on a site: one per session, on a handle of its
    own, closed with the last host that leaves."""

    NAME = ""

    def __init__(self, transport: Transport) -> None:
        self._transport = transport
        self._users: set[str] = set()

    @classmethod
    def of(cls, transport: Transport) -> Any:
        return transport.session_local(cls.NAME, lambda: cls(transport.share()))

    async def leave(self, node_id: str) -> None:
        self._users.discard(node_id)
        if not self._users:
            self._transport.drop_session_local(self.NAME, self)
            self._close()
            await self._transport.close()

    def _close(self) -> None:
        pass


class BeaconBoard(StateBoard, _HostsShare):
    """The one board of a process's hosts on a site: every beacon is opened and decoded
    once per process, not once per host, and the hosts here set their own robots' states
    directly (their echoes are ignored)."""

    NAME = "beacon-board"

    def __init__(self, transport: Transport) -> None:
        StateBoard.__init__(self)
        _HostsShare.__init__(self, transport)
        self._local: set[str] = set()  # robot nodes hosted in this process
        self._dormant: dict[str, tuple[tuple[RobotState, bool, bool], tuple[str, int | None] | None]] = {}
        """Robots whose host's token vanished: their last state, restored when it comes back."""
        self._ready: asyncio.Future | None = None
        self._asking: dict[str, asyncio.Future] = {}
        """Robots alive but not on the board (their beacons missed): asked for their state."""

    async def join(self, node_id: str, *, robot: bool) -> None:
        """``node_id``'s host uses this board from now on (it has heard every beacon so far)."""
        self._users.add(node_id)
        if robot:
            self._local.add(node_id)
        if self._ready is None:
            self._ready = asyncio.ensure_future(self._start())
        await asyncio.shield(self._ready)

    async def _start(self) -> None:
        t = self._transport
        t.watch_tokens(t.key(wire.ALIVE_NODES), self._on_node_token)
        t.subscribe(t.key(wire.BEACONS), self._on_beacon)
        for _key, payload in await t.gather(t.key(wire.BEACONS), timeout=0.5):
            self._on_beacon("", payload)

    async def _ask_state(self, robot: str) -> None:
        """An idle robot does not beacon again, so a beacon this board missed (its subscription
        not yet at the router, a gather answered late on a loaded machine) would leave the robot
        off the board for good and agents waiting for a robot it already is: ask it directly
        (non-robot nodes have no state to answer; a few tries, then it is left to its beacons)."""
        t = self._transport
        try:
            if self._ready is not None:
                await asyncio.shield(self._ready)
            for timeout in ASK_STATE_TIMEOUTS_S:
                if robot in self._states or robot in self._dormant:
                    return
                for _key, payload in await t.gather(t.key(wire.state(robot)), timeout=timeout):
                    self._on_beacon("", payload)
        except TeopError as exc:
            log.debug("asking %s for its state: %s", robot, exc)
        finally:
            self._asking.pop(robot, None)

    def _on_node_token(self, key: str, alive: bool) -> None:
        """A host gone (crashed, frozen, cut off) serves no agent: agents stop heading for its
        robot and wait (backing off) instead of walking to it and back. Its last state comes
        back with its token (an idle robot does not beacon again; this host's own session may
        be the one that was cut off), and its next beacon corrects it."""
        robot = key.rsplit("/", 1)[-1]
        if robot in self._local:
            return
        if alive and robot not in self._states and robot not in self._dormant and robot not in self._asking:
            self._asking[robot] = asyncio.ensure_future(self._ask_state(robot))
        if not alive:
            last = self._states.get(robot)
            if last is not None:
                self._dormant[robot] = (last, self._working.get(robot))
            self.forget(robot)
        elif robot not in self._states and robot in self._dormant:
            (state, busy, accepting), working = self._dormant.pop(robot)
            self.update(robot, state, busy, accepting,
                        RobotState(working[0], working[1], None) if working else None)

    def _on_beacon(self, _key: str, payload: bytes) -> None:
        try:
            b = wire.decode(payload, wire.Beacon, what="beacon")
        except AgentRejected as exc:
            log.debug("ignoring a beacon: %s", exc)
            return
        if b.robot not in self._local:  # a local robot's state is set directly, never from an echo
            self._dormant.pop(b.robot, None)
            self.update(b.robot, wire.state_of(b.state), b.busy, b.accepting,
                        wire.state_of(b.working) if b.working else None)

    def _close(self) -> None:
        for task in self._asking.values():
            task.cancel()
        self._asking.clear()


class ProcessSink(_HostsShare):
    """The event sink the hosts of one process share on an unsigned site (source ``hosts``)."""

    NAME = "event-sink"

    def __init__(self, transport: Transport) -> None:
        super().__init__(transport)
        self.sink = EventSink(transport, "hosts")

    def join(self, node_id: str) -> EventSink:
        self._users.add(node_id)
        return self.sink

    def _close(self) -> None:
        self.sink.close()



__all__ = ["BeaconBoard", "ProcessSink", "StateBoard"]
