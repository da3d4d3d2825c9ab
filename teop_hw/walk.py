"""Where an agent goes next: the paper's conscientious walk and the guided walk.

``conscientious`` (the paper's, kept as the baseline): a neighbour whose robot's beacon
shows a state the agent serves first, then a never-visited neighbour, then the one visited
least recently. It is blind beyond one hop, so the hops to find a robot grow with the site
(about 0.4 N on a ring with chords).

``guided``: the beacons say which robots are in a state the agent serves (or busy with its
job); the agent takes the neighbour nearest to one of them by hop count, least recently
visited on ties, so it reaches the robot in as many hops as it is away, at any size.
The hop counts come from :class:`HopTable`, the site's one hop table: distances from every
node to every robot node, computed once per site by one breadth-first search per robot
(R x N entries, not N x N). Every "which neighbour next" of the system is asked here:
:func:`next_hop` (agents, mu_seq) and :func:`nearest` / :func:`by_distance` (the
distributor's entry for a released agent).
Beacons only decide where to walk; the agent still has to find the state at the robot.
"""

from __future__ import annotations

import weakref
from collections import deque
from typing import AbstractSet, Callable, Iterable, Mapping, Protocol, Sequence

from .model import NodeKind, Site

FAR = 10**6  # the hop count of a node from which no target can be reached


class Walker(Protocol):
    """What the walk reads of an agent: its memory of visits (node -> hop count then)."""

    @property
    def visits(self) -> Mapping[str, int]: ...


class HopTable:
    """Hop counts from every node to each robot node (links are two-way)."""

    def __init__(self, neighbours: Mapping[str, Sequence[str]], robots: Iterable[str]) -> None:
        self._to: dict[str, dict[str, int]] = {}
        for robot in robots:
            dist = {robot: 0}
            queue = deque([robot])
            while queue:
                n = queue.popleft()
                for m in neighbours.get(n, ()):
                    if m not in dist:
                        dist[m] = dist[n] + 1
                        queue.append(m)
            self._to[robot] = dist

    @property
    def robots(self) -> set[str]:
        return set(self._to)

    def hops(self, node: str, target: str) -> int:
        """Hops from ``node`` to the robot node ``target`` (FAR if unknown or unreachable)."""
        return self._to.get(target, {}).get(node, FAR)

    def to(self, targets: AbstractSet[str]) -> Callable[[str], int]:
        """``distance(node)``: hops from ``node`` to the nearest of ``targets``."""
        tables = [self._to[t] for t in targets if t in self._to]
        if not tables:
            return lambda _node: FAR
        if len(tables) == 1:
            only = tables[0]
            return lambda node: only.get(node, FAR)
        return lambda node: min(t.get(node, FAR) for t in tables)


_BY_ID: dict[int, tuple["weakref.ref[Site]", HopTable]] = {}


def hop_table(site: Site) -> HopTable:
    """The site's :class:`HopTable`, computed on first use and kept while the site lives."""
    held = _BY_ID.get(id(site))
    if held is not None and held[0]() is site:
        return held[1]
    table = HopTable({nid: n.neighbours for nid, n in site.nodes.items()},
                     [nid for nid, n in site.nodes.items() if n.kind is NodeKind.ROBOT])
    key = id(site)
    _BY_ID[key] = (weakref.ref(site, lambda _ref: _BY_ID.pop(key, None)), table)
    return table


def distance(site: Site, targets: AbstractSet[str]) -> Callable[[str], int]:
    """``distance(node)``: hops from ``node`` to the nearest of the robot nodes ``targets``."""
    return hop_table(site).to(targets)


def nearest(site: Site, nodes: Sequence[str], targets: AbstractSet[str]) -> str:
    """Of ``nodes`` (not empty), the one nearest to any of ``targets``; the first on ties."""
    to = distance(site, targets)
    return min(nodes, key=to)


def by_distance(site: Site, nodes: Sequence[str], targets: AbstractSet[str]) -> list[str]:
    """``nodes`` nearest to ``targets`` first (stable: the given order on ties)."""
    to = distance(site, targets)
    return sorted(nodes, key=to)


def next_hop(agent: Walker, neighbours: Sequence[str], *,
             exclude: AbstractSet[str] = frozenset(), prefer: AbstractSet[str] = frozenset(),
             distance: Callable[[str], int] | None = None) -> str | None:
    """The neighbour to migrate to, or None when every neighbour is excluded.

    ``prefer``: robots whose beacons show a state the agent serves (or that it waits for);
    ``distance``: hops from a node to the nearest of them (guided walk; None: conscientious)."""
    candidates = [n for n in neighbours if n not in exclude]
    if not candidates:
        return None
    visits = agent.visits
    if distance is not None:  # guided: shortest path first, least recently visited on ties
        return min(candidates, key=lambda n: (distance(n), visits.get(n, -1)))
    for n in candidates:  # a neighbour whose beacon shows a state this agent serves goes first
        if n in prefer:
            return n
    for n in candidates:
        if n not in visits:
            return n
    return min(candidates, key=lambda n: visits[n])


__all__ = ["FAR", "HopTable", "by_distance", "distance", "hop_table", "nearest", "next_hop"]
