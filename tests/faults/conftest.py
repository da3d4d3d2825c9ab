"""Fixtures of the fault-injection tests: sites of real processes, torn down whatever happens."""

from __future__ import annotations

from pathlib import Path
from typing import Any, Callable, Iterator

import pytest

from teop_hw.config import load_site

from .harness import FaultSite, Netns, netns_unavailable


@pytest.hookimpl(hookwrapper=True, tryfirst=True)
def pytest_runtest_makereport(item: pytest.Item, call: Any) -> Iterator[None]:
    outcome = yield
    rep = outcome.get_result()  # type: ignore[attr-defined]
    setattr(item, "rep_" + rep.when, rep)


@pytest.fixture(params=["loopback", pytest.param("netns", marks=pytest.mark.slow)])
def where(request: pytest.FixtureRequest) -> str:
    """Run the scenario on loopback, and again with every process in a network namespace."""
    return str(request.param)


@pytest.fixture
def make_site(request: pytest.FixtureRequest, tmp_path: Path) -> Iterator[Callable[..., FaultSite]]:
    """``make_site(SITE.toml, where="loopback"|"netns", state=False, extra=("pc2",))``: a
    FaultSite (``extra``: more namespaces, PCs that host no node at first) that is always
    closed (processes killed, namespaces deleted); its logs are printed on failure."""
    made: list[FaultSite] = []

    def make(site_file: Path, *, where: str = "loopback", state: bool = False,
             extra: tuple[str, ...] = (), time_scale: float | None = None) -> FaultSite:
        ns = None
        if where == "netns":
            reason = netns_unavailable()
            if reason:
                pytest.skip(f"network namespaces unavailable: {reason}")
            ns = Netns(["jdist", *load_site(site_file).nodes, *extra]).setup()
        try:
            fs = FaultSite(site_file, tmp_path / f"site{len(made) + 1}", netns=ns, state=state,
                           time_scale=time_scale)
        except BaseException:
            if ns is not None:
                ns.teardown()
            raise
        made.append(fs)
        return fs

    yield make
    rep = getattr(request.node, "rep_call", None)
    for fs in made:
        if rep is not None and rep.failed:
            print(fs.diagnostics())
        fs.close()
