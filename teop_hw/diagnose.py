"""Why a site is not making progress, in one line a user can act on.

``teop submit --wait`` asks this when no job has moved for a while: nodes of the site that no
``teop host`` serves, or no robot in the pool, are the usual reasons a lab's first run hangs."""

from __future__ import annotations

from typing import Any

from . import protocol as wire
from .model import Site
from .transport import Transport


async def hosted_nodes(transport: Transport, site: Site, timeout: float = 1.0) -> set[str]:
    """The site's nodes whose host has declared its liveliness token."""
    keys = await transport.alive(transport.key(wire.ALIVE_NODES), timeout=timeout)
    return {k.rsplit("/", 1)[-1] for k in keys} & set(site.nodes)


def unhosted(site: Site, hosted: set[str]) -> str | None:
    """``nobody hosts A, B (start ...)`` for the site's nodes outside ``hosted``, else None."""
    missing = sorted(set(site.nodes) - hosted)
    if not missing:
        return None
    shown = ", ".join(missing[:12]) + (f" and {len(missing) - 12} more" if len(missing) > 12 else "")
    return (f"nobody hosts {shown} (start `teop host SITE --node ID --connect ...` for "
            f"{'it' if len(missing) == 1 else 'them'})")


def stall_reason(site: Site, hosted: set[str], status: dict[str, Any]) -> str | None:
    """The reason jobs cannot progress, or None when the site looks able to run them."""
    missing = unhosted(site, hosted)
    parts = [missing] if missing else []
    if status and not status.get("robots"):
        parts.append("no robot is in the pool (robot hosts down, drained or on low battery)")
    if status.get("paused"):
        parts.append("the site is paused (unpause it from the console)")
    return "; ".join(parts) or None


__all__ = ["hosted_nodes", "stall_reason", "unhosted"]
