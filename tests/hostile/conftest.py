"""The attacker's tools: a Zenoh session with no key, and one holding a stolen host key."""

from __future__ import annotations

import json
from typing import Any

from teop_hw.security import SiteGuard, SiteSecurity
from teop_hw.transport import Answer, Transport


async def attackers(sec: SiteSecurity, endpoint: str, stolen: str = "R1") -> tuple[Transport, Transport]:
    """(no key, stolen ``stolen`` host key), both client sessions on the site's router.

    The thief's guard is its own (it shares none of the site's caches): what it can sign is
    what R1's key signs, nothing it has not seen."""
    prefix = sec.plan.prefix
    anon = await Transport.open(prefix, connect=[endpoint])
    thief = await Transport.open(prefix, connect=[endpoint],
                                 guard=SiteGuard(sec.signer_for(stolen), sec.trust, sec.plan))
    return anon, thief


def agent(prefix: str, aid: str, job: str, tasks: list[dict[str, Any]], **over: Any) -> bytes:
    d: dict[str, Any] = {"v": 1, "id": aid, "site": prefix, "job": job, "seq": 0, "tasks": tasks,
                         "serves": None, "sets": None, "epoch": 0, "mode": "roaming", "hop_seq": 1,
                         "hops": 0, "visits": {}, "misses": 0, "outcome": None, "plan": [t["task"] for t in tasks],
                         "plan_version": 0, "inc": "", "rerun": False}
    d.update(over)
    return json.dumps(d, separators=(",", ":")).encode()


def refused(answer: Answer) -> bool:
    return answer.outcome.value == "refused"
