"""Fuzz of the guard's decoder: whatever arrives, ``open`` returns the body or raises
MessageRejected, never anything else (12,000 cases in all, derandomised)."""

from __future__ import annotations

import json

from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from teop_hw.errors import MessageRejected
from teop_hw.security import SiteSecurity

from .conftest import chain_site

SITE = chain_site(robots=3, jobs=1, tasks=3)
SEC = SiteSecurity.ephemeral(SITE)
P = SITE.prefix
KEYS = [f"{P}/{k}" for k in ("node/R2/inbox", "node/R1/inbox", "jdist/inbox", "jdist/release", "jdist/claim",
                             "jdist/lease", "jdist/control", "jdist/status", "events/inbox", "state/*",
                             "state/R1", "node/*/custody", "control/state", "log/jdist", "node/R1/owner",
                             "telemetry/R1", "nowhere")] + ["other/jdist/inbox", ""]
RECEIVERS = ["jdist", "log", "R1", "R2", "operator"]
SENDERS = ["jdist", "log", "R1", "R2", "R3", "operator"]
FAST = settings(max_examples=4000, deadline=None, derandomize=True,
                suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large])

json_values = st.recursive(
    st.none() | st.booleans() | st.integers() | st.floats(allow_nan=True) | st.text(max_size=20),
    lambda inner: st.lists(inner, max_size=5) | st.dictionaries(
        st.sampled_from(["id", "type", "grant", "tasks", "robot", "records", "source", "stream", "kind", "ts",
                         "agent", "outcome", "ok", "node", "db", "site", "epoch", "seq", "job", "task", "program",
                         "resources", "duration_s", "plan_version", "inc", "x"]) | st.text(max_size=5),
        inner, max_size=8),
    max_leaves=30)


def _open(receiver: str, key: str, payload: bytes) -> None:
    try:
        SEC.guard(receiver).open(key, payload)
    except MessageRejected as exc:
        assert exc.reason and len(exc.reason) < 1000


@FAST
@given(st.sampled_from(RECEIVERS), st.sampled_from(KEYS), st.binary(max_size=600))
def test_random_bytes(receiver, key, payload):
    _open(receiver, key, payload)


@FAST
@given(st.sampled_from(RECEIVERS), st.sampled_from(SENDERS), st.sampled_from(KEYS), st.binary(max_size=200),
       st.lists(st.tuples(st.integers(0, 2000), st.integers(0, 255)), max_size=6), st.integers(0, 400))
def test_mutated_envelopes(receiver, sender, key, body, flips, cut):
    sealed = bytearray(SEC.guard(sender).seal(key, body))
    for at, value in flips:
        if sealed:
            sealed[at % len(sealed)] = value
    _open(receiver, key, bytes(sealed[:len(sealed) - cut] if cut < len(sealed) else sealed))


@FAST
@given(st.sampled_from(RECEIVERS), st.sampled_from(SENDERS), st.sampled_from(KEYS), json_values)
def test_signed_json_of_any_shape(receiver, sender, key, value):
    body = json.dumps(value).encode()
    _open(receiver, key, SEC.guard(sender).seal(key, body))
