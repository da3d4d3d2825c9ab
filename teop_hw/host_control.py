"""An operator's orders for one robot (forwarded by the distributor): drain, resume,
restart, revoke and threshold, each answered once applied or refused with the reason."""

from __future__ import annotations

from typing import Callable

from . import protocol as wire
from .errors import AgentRejected
from .host_inbox import Inbox, StandingOrders
from .host_pool import RobotPool
from .host_runtime import RobotRuntime

MAX_THRESHOLD_MV = 20000  # a battery threshold an operator may set: 0 .. this


class RobotControl:
    """Applies operator orders to the robot's parts; ``join(reason)`` puts it back in the
    pool (the host catches up on mu_seq first), ``beacon()`` says the new state."""

    def __init__(self, robot: str, pool: RobotPool, runtime: RobotRuntime, inbox: Inbox,
                 orders: StandingOrders, *, join: Callable[[str], None], beacon: Callable[[], None]) -> None:
        self.robot = robot
        self.pool = pool
        self.runtime = runtime
        self.inbox = inbox
        self.orders = orders
        self._join = join
        self._beacon = beacon

    async def on_control(self, payload: bytes, _key: str) -> bytes:
        """One order: the reply once applied; AgentRejected (a refusal) with the reason."""
        order = wire.decode(payload, wire.RobotOrder, what="control message")
        op, state = order.op, self.runtime
        if op == "drain":
            self.pool.draining = self.pool.draining or "operator"
            self.pool.maybe_leave()
            self._beacon()
            applied = (f"{self.robot} left the pool" if not self.pool.in_pool else
                       f"{self.robot} leaves the pool after its job ({state.state.label()})")
        elif op == "resume":
            self.pool.draining = None
            self._join("operator")
            self._beacon()
            applied = f"{self.robot} is in the pool"
        elif op == "restart":
            # Cleared after a loss, put back at its task's start by the operator: it runs it again.
            if order.state is None or state.resident is not None:
                raise AgentRejected("restart: the state the robot was put back in, on a robot without a task")
            state.restart(wire.state_of(order.state), set(order.done or ()))
            self._beacon()
            applied = f"{self.robot} stands at the start of {state.state.task} of {state.state.job}"
        elif op == "revoke":
            if order.agent is None:
                raise AgentRejected("revoke: which agent (id, incarnation, epoch)")
            aid, inc, epoch = order.agent
            if self.inbox.holds((aid, inc, epoch)):
                return wire.encode(wire.RevokeReply(True))
            self.orders.fence(aid, inc, epoch + 1)  # J_Dist re-issues it: this copy never starts here
            return wire.encode(wire.RevokeReply(False, fenced=True))
        elif op == "threshold":
            mv = order.mv
            if mv is None or not 0 <= mv <= MAX_THRESHOLD_MV:
                raise AgentRejected(f"threshold: mv must be a number from 0 to {MAX_THRESHOLD_MV}")
            self.pool.battery_threshold_mv = float(mv)
            applied = f"{self.robot} battery threshold {mv:g} mV"
        else:
            raise AgentRejected(f"unknown robot order {op!r}")
        return wire.encode(wire.OrderApplied(applied, self.pool.in_pool, state.state.label()))


__all__ = ["RobotControl"]
