"""The guard of a secured site: every message signed, authorised by key and role, bounded.

A :class:`SiteGuard` sits in a :class:`teop_hw.transport.Transport` (``guard=``). It *seals*
every outgoing query payload, reply and publication into an envelope and *opens* every
incoming one; what fails is dropped with a one-line reason (:class:`MessageRejected`), a
refused query gets that reason back, and a rate-limited ``message_rejected`` record (reason,
key, claimed signer) goes to the site's event log::

    b"TG1" | alg (1 B) | len (2 B) | credential | incarnation (8 B) | seq (8 B) | ts_ms (8 B)
           | signature (64 B Ed25519, 32 B HMAC) | body

The signature covers the header, the key expression and the body, so a message cannot be
moved to another key. ``alg`` 1 is Ed25519 with a credential (node name, site, roles, the
nodes it hosts, its public key, expiry) signed by the site CA (ECDSA P-256, made by
``teop keys``); receivers need only the CA's public key and cache each credential once
verified. ``alg`` 2 is the minimal mode: HMAC-SHA256 with one secret per site; whoever holds
the secret may claim any name. A replay is refused: each sender has a random incarnation and
a counter, receivers keep a window of the counters seen per (sender, incarnation), a
timestamp outside ``skew_s`` of the receiver's clock is refused, and so is a message of an
incarnation the receiver has no window for that is dated before the receiver started (a
restarted receiver cannot be fed old traffic) or before the newest message of a window it
evicted (windows go least recently used first, a signer's own before others').

Authorisation (the table is ``teop_hw.protocol.ACCESS``; the router ACL's node keys come from it too). Every
key has an owner, who alone may *speak on it* (reply, publish); others
may only *send to it* (query) when their role allows::

    key                                   owner         who may send to it
    jdist/inbox|release|claim|lease|      distributor   hosts
          doubt|freed|stdb
    jdist/submit|edit|control             distributor   operators (console, CLI)
    jdist/status|control-state            distributor   anyone with a credential
    control/**                            distributor   nobody (publications)
    events/inbox                          log           hosts, the distributor, the log, the world,
                                                        operators (their rejections)
    log/**                                log           nobody (publications)
    node/N/inbox                          host of N     the distributor, hosts of N's neighbours
    node/N/custody|control|stdb           host of N     the distributor
    node/N/owner                          host of N     host of N (twin detection)
    state/N                               host of N     anyone with a credential (queries)
    telemetry/**                          any host      nobody (publications: a host's own robots)

A guard tells queries from replies by ownership: on a key it owns, what comes in is a query;
on any other key, what comes in must come from that key's owner. On top, the payloads that
change the site are checked against the signer: an agent to a node's inbox must carry a
*grant*, the distributor's signature over its identity, epoch, job, tasks and the hash of
their programs, and each task must be the site's definition or the grant marks it as an
edit; mu_seq copies carry a grant over their database; a return, release, claim or lease
names a robot the signer hosts (whether that robot holds the agent, zone or sequence it
names, J_Dist checks against its own book); an event batch comes from the signer's own
stream, holds only event records, and a reserved kind only from its writer
(``teop_hw.events.WRITERS``): job and ledger records (``job_done``, ``agent_released`` ...)
from the distributor, physical evidence (``collision``, ``zone_shared``) from the world (a
``world`` key, or the log's under ``teop run``); a beacon or telemetry never carries a
record's ``kind``/``ts``/``id``, and a host's names only its robots.
The distributor's guard adds the grants when it sends; hosts pass them on.

Bounds: payload size, JSON nesting depth (checked before anyone parses), a token bucket per
signer (a flood from one peer is refused without starving the others), a bounded replay
window and bounded caches everywhere. Cheap checks run first: the envelope, the clock, the
replay window and an allowance per (claimed signer, incarnation), with a small one for
incarnations not seen yet, all before any signature or credential is checked; refusals of
input whose signature was not verified are not signed.

Liveliness tokens carry no payload: they are protected by Zenoh's access control on a TLS
site (:mod:`teop_hw.keys`), not here.
"""

from __future__ import annotations

import asyncio
import base64
import contextvars
import functools
import hashlib
import hmac
import itertools
import json
import logging
import os
import re
import threading
import time
from collections import OrderedDict
from dataclasses import dataclass, field
from typing import Any, Callable, Iterable, Mapping, Protocol

from cryptography.exceptions import InvalidSignature
from cryptography.hazmat.primitives import hashes, serialization
from cryptography.hazmat.primitives.asymmetric import ec, ed25519

from . import protocol as wire
from .errors import MessageRejected
from .event_catalogue import (
    JDIST,
    LIVE,
    LOG,
    MESSAGE_REFUSED,
    MESSAGE_REJECTED,
    WORLD,
    WRITERS,
    also_written_by,
    writer_of,
)
from .events import EventSink
from .transport import Transport

log = logging.getLogger(__name__)

MAGIC = b"TG1"
ALG_ED25519, ALG_HMAC = 1, 2
SIG_LEN = {ALG_ED25519: 64, ALG_HMAC: 32}
_HEAD = 3 + 1 + 2  # magic, alg, credential length
_TAIL = 8 + 8 + 8  # incarnation, seq, ts_ms

ROLES = ("distributor", "log", "host", "operator", "world")
DISTRIBUTOR_KINDS = frozenset(k for k, w in WRITERS.items() if w == JDIST)
"""Records only the distributor writes: the job results and the ledger the checker relies on."""
_ROLE_SOURCES = {"distributor": frozenset({JDIST}), "log": frozenset({LOG, WORLD}), "world": frozenset({WORLD})}
"""Reserved sources (``teop_hw.events.WRITERS``) and the roles that may write as them: the log's
session writes its notes and, under ``teop run``, the simulated world's records."""
_WORLD_ALSO = also_written_by(WORLD)  # a world sink's own reports (records_dropped, message_rejected ...)
_RECORD_KEYS = ("kind", "ts", "id")  # a record's own fields: no beacon or telemetry may carry them
_NODE_FIELD = {"release": "robot", "claim": "robot", "lease": "robot", "freed": "robot", "doubt": "reporter"}


@dataclass(frozen=True)
class Limits:
    """What a guard accepts at most (all bounded, all configurable in ``[security]``)."""

    max_payload: int = 1 << 20
    max_depth: int = 32
    skew_s: float = 120.0
    replay_window: int = 1 << 16
    rate_per_s: float = 2000.0
    burst: float = 5000.0
    reports_per_s: float = 10.0
    peers: int = 4096
    # Replay windows one signer keeps, LRU: a flood of its new incarnations (at most fresh_per_s
    # a second) evicts its own idle ones and not, within a lease period, its live ones.
    signer_windows: int = 256
    fresh_per_s: float = 20.0  # new incarnations of one signer a second, checked before any signature
    fresh_burst: float = 64.0
    credentials_per_s: float = 50.0  # credentials never seen before, checked by the CA a second
    start_grace_s: float = 0.25  # a message dated this much before the receiver started still counts
    max_hops: int = 10_000_000  # an agent's hop number: beyond this it is a poisoning attempt


_OPENED_BY: contextvars.ContextVar["Credential | None"] = contextvars.ContextVar("teop_opened_by", default=None)


def opened_by() -> "Credential | None":
    """Who signed the message this task is handling (None: unguarded, or from this process).

    A guard sets it as it opens a query, in the task that then runs the handler, so a
    handler can name the signer of what it refuses."""
    return _OPENED_BY.get()


# -- credentials ---------------------------------------------------------------------------------


@dataclass(frozen=True)
class Credential:
    """Who signs: a name (the PC or the distributor), its roles and the nodes it hosts."""

    name: str
    site: str
    roles: frozenset[str]
    nodes: frozenset[str]
    public_key: bytes = b""
    not_after: int = 0
    raw: bytes = field(default=b"", compare=False)
    """As it travels: the signed body and the CA's signature (HMAC mode: the body only)."""

    def body(self) -> bytes:
        return json.dumps({"n": self.name, "s": self.site, "r": sorted(self.roles), "nd": sorted(self.nodes),
                           "pk": self.public_key.hex(), "na": self.not_after},
                          separators=(",", ":"), sort_keys=True).encode()

    @staticmethod
    def parse_body(body: bytes) -> "Credential":
        d = json.loads(body)
        if not isinstance(d, dict):
            raise ValueError("not an object")
        roles = frozenset(_strs(d["r"]))
        if not roles <= set(ROLES):
            raise ValueError(f"unknown role in {sorted(roles)}")
        return Credential(_str(d["n"]), _str(d["s"]), roles, frozenset(_strs(d["nd"])),
                          bytes.fromhex(_str(d["pk"])), int(d["na"]))

    def label(self) -> str:
        return f"{self.name} ({','.join(sorted(self.roles))})"


def _str(v: Any) -> str:
    if not isinstance(v, str) or len(v) > 200:
        raise ValueError("expected a short string")
    return v


def _strs(v: Any) -> list[str]:
    if not isinstance(v, list) or len(v) > 4096:
        raise ValueError("expected a list of strings")
    return [_str(x) for x in v]


def _pack_cred(body: bytes, sig: bytes) -> bytes:
    return len(body).to_bytes(2, "big") + body + sig


class CertificateAuthority:
    """The site CA's signing half: issues credentials (``teop keys`` keeps it on one PC)."""

    def __init__(self, key: ec.EllipticCurvePrivateKey, site: str) -> None:
        self.key = key
        self.site = site

    @classmethod
    def generate(cls, site: str) -> "CertificateAuthority":
        return cls(ec.generate_private_key(ec.SECP256R1()), site)

    def public_pem(self) -> bytes:
        return self.key.public_key().public_bytes(serialization.Encoding.PEM,
                                                  serialization.PublicFormat.SubjectPublicKeyInfo)

    def issue(self, name: str, roles: Iterable[str], nodes: Iterable[str], public_key: bytes,
              *, days: float = 365.0) -> Credential:
        cred = Credential(name, self.site, frozenset(roles), frozenset(nodes), public_key,
                          int(time.time() + days * 86400))
        body = cred.body()
        sig = self.key.sign(body, ec.ECDSA(hashes.SHA256()))
        return Credential(cred.name, cred.site, cred.roles, cred.nodes, cred.public_key, cred.not_after,
                          _pack_cred(body, sig))


# -- signers and trust ----------------------------------------------------------------------------


class Signer(Protocol):
    alg: int
    credential: Credential

    def sign(self, data: bytes) -> bytes: ...


class EdSigner:
    """A node's Ed25519 key with the credential the CA issued for it."""

    alg = ALG_ED25519

    def __init__(self, credential: Credential, key: ed25519.Ed25519PrivateKey) -> None:
        self.credential = credential
        self._key = key

    def sign(self, data: bytes) -> bytes:
        return self._key.sign(data)


class HmacSigner:
    """The minimal mode: one secret per site, the name and roles are only claimed."""

    alg = ALG_HMAC

    def __init__(self, name: str, site: str, roles: Iterable[str], nodes: Iterable[str], secret: bytes) -> None:
        cred = Credential(name, site, frozenset(roles), frozenset(nodes))
        self.credential = Credential(cred.name, cred.site, cred.roles, cred.nodes, raw=cred.body())
        self._secret = secret

    def sign(self, data: bytes) -> bytes:
        return hmac.new(self._secret, data, hashlib.sha256).digest()


class Trust:
    """What a receiver believes: the CA's public key (signed mode) or the site secret (HMAC).

    Credentials are verified once and cached (bounded, failures too)."""

    def __init__(self, site: str, *, ca_public_pem: bytes | None = None, secret: bytes | None = None,
                 cache: int = 4096, revoked: frozenset[bytes] = frozenset(),
                 new_per_s: float = Limits.credentials_per_s) -> None:
        if (ca_public_pem is None) == (secret is None):
            raise ValueError("give the CA's public key or the site secret")
        self.site = site
        self._ca = (serialization.load_pem_public_key(ca_public_pem) if ca_public_pem is not None else None)
        self._secret = secret
        self._cache: OrderedDict[tuple[int, bytes], Credential | str] = OrderedDict()
        self._size = cache
        self._good: OrderedDict[tuple[bytes, bytes, bytes], None] = OrderedDict()
        self._lock = threading.Lock()
        self.revoked = revoked  # public keys on the site's signed deny list (teop_hw.keys.revoke)
        self._new_per_s = new_per_s
        self._new = _Bucket(4 * new_per_s, time.monotonic())  # CA checks of unknown credentials

    @property
    def alg(self) -> int:
        return ALG_ED25519 if self._ca is not None else ALG_HMAC

    def credential(self, alg: int, raw: bytes) -> Credential:
        if alg != self.alg:
            raise MessageRejected("wrong signature scheme for this site")
        with self._lock:
            hit = self._cache.get((alg, raw))
            if hit is not None:
                self._cache.move_to_end((alg, raw))
        if hit is None:
            with self._lock:  # random credential bytes cost an ECDSA check each: bounded a second
                fresh = self._new.take(self._new_per_s, 4 * self._new_per_s, time.monotonic())
            if not fresh:
                raise MessageRejected("rate limit: too many unknown credentials")
            hit = self._check(alg, raw)
            with self._lock:
                self._cache[(alg, raw)] = hit
                if len(self._cache) > self._size:
                    self._cache.popitem(last=False)
        if isinstance(hit, str):
            raise MessageRejected(hit)
        if hit.not_after and hit.not_after < time.time():
            raise MessageRejected(f"credential of {hit.name} expired")
        if hit.public_key in self.revoked:
            raise MessageRejected(f"credential of {hit.name} revoked")
        return hit

    def claimed(self, alg: int, raw: bytes) -> tuple[str, int]:
        """The name and node count a credential claims, without checking it (a known one's
        from the cache; a known bad one is refused here, at no cost)."""
        with self._lock:
            hit = self._cache.get((alg, raw))
        if isinstance(hit, str):
            raise MessageRejected(hit)
        if hit is not None:
            return hit.name, max(1, len(hit.nodes))
        try:
            body = raw if alg == ALG_HMAC else raw[2:2 + int.from_bytes(raw[:2], "big")]
            name = json.loads(body).get("n", "")
            return (name[:64] if isinstance(name, str) else ""), 1
        except (ValueError, AttributeError, RecursionError, UnicodeDecodeError):
            return "", 1

    def _check(self, alg: int, raw: bytes) -> Credential | str:
        try:
            if alg == ALG_HMAC:
                cred = Credential.parse_body(raw)
            else:
                n = int.from_bytes(raw[:2], "big")
                body, sig = raw[2:2 + n], raw[2 + n:]
                if not sig:
                    return "credential without a CA signature"
                assert isinstance(self._ca, ec.EllipticCurvePublicKey)
                try:
                    self._ca.verify(sig, body, ec.ECDSA(hashes.SHA256()))
                except InvalidSignature:
                    return "credential not issued by this site's CA"
                cred = Credential.parse_body(body)
                if len(cred.public_key) != 32:
                    return "credential without an Ed25519 key"
        except (ValueError, KeyError, TypeError, RecursionError, UnicodeDecodeError):
            return "malformed credential"
        if cred.site != self.site:
            return f"credential of site {cred.site[:40]!r}, not {self.site!r}"
        return Credential(cred.name, cred.site, cred.roles, cred.nodes, cred.public_key, cred.not_after, raw)

    def verify(self, cred: Credential, data: bytes, sig: bytes) -> bool:
        if self._secret is not None:
            return hmac.compare_digest(hmac.new(self._secret, data, hashlib.sha256).digest(), sig)
        # A publication reaches every handle of a process: verified once (replay is per guard).
        seen = (sig, cred.public_key, hashlib.blake2b(data, digest_size=16).digest())
        with self._lock:
            if seen in self._good:
                return True
        try:
            ed25519.Ed25519PublicKey.from_public_bytes(cred.public_key).verify(sig, data)
        except (InvalidSignature, ValueError):
            return False
        with self._lock:
            self._good[seen] = None
            if len(self._good) > self._size:
                self._good.popitem(last=False)
        return True


# -- the site's topology, as the policy needs it ----------------------------------------------------


@dataclass(frozen=True)
class TaskDef:
    resources: tuple[str, ...]
    program: str  # canonical JSON of the steps
    duration_s: float


@dataclass(frozen=True)
class SitePlan:
    """The parts of the site file the guard checks against (built from a :class:`Site`)."""

    prefix: str
    neighbours: Mapping[str, frozenset[str]]
    robots: frozenset[str]
    tasks: Mapping[str, TaskDef]

    @classmethod
    def of(cls, site: Any) -> "SitePlan":
        nb: dict[str, set[str]] = {n: set(spec.neighbours) for n, spec in site.nodes.items()}
        for n, spec in site.nodes.items():  # a link counts both ways
            for m in spec.neighbours:
                nb.setdefault(m, set()).add(n)
        robots = frozenset(n for n, spec in site.nodes.items() if getattr(spec, "robot", None) is not None)
        tasks = {tid: TaskDef(tuple(sorted(t.resources)), _canon([s.to_json() for s in t.program]),
                              float(t.duration_s)) for tid, t in site.tasks.items()}
        return cls(site.prefix, {k: frozenset(v) for k, v in nb.items()}, robots, tasks)


def _canon(value: Any) -> str:
    return json.dumps(value, sort_keys=True, separators=(",", ":"))


# -- bounds -------------------------------------------------------------------------------------------

_STRING = re.compile(rb'"(?:[^"\\]|\\.)*"', re.S)
_JSON_START = re.compile(rb"\s*[\[{]")  # a JSON object or array, after any whitespace
_NOT_BRACKETS = bytes(b for b in range(256) if b not in b"[]{}")
_ONE_KIND = bytes.maketrans(b"{}", b"[]")  # depth is depth, whatever the bracket


def json_depth_ok(body: bytes, max_depth: int) -> bool:
    """False if a JSON text nests deeper than ``max_depth`` (strings are skipped).

    Runs at C speed: strings are cut out, everything but brackets deleted, and innermost
    pairs removed once per level."""
    if body.count(b"[") + body.count(b"{") <= max_depth:
        return True
    rest = _STRING.sub(b"", body).translate(_ONE_KIND, _NOT_BRACKETS)
    for _ in range(max_depth):
        if not rest:
            return True
        rest = rest.replace(b"[]", b"")  # one level a pass
    return not rest


class _Bucket:
    __slots__ = ("tokens", "at")

    def __init__(self, burst: float, now: float) -> None:
        self.tokens = burst
        self.at = now

    def take(self, rate: float, burst: float, now: float) -> bool:
        """One token if there is one (refilled at ``rate`` a second up to ``burst``)."""
        self.tokens = min(burst, self.tokens + (now - self.at) * rate)
        self.at = now
        if self.tokens < 1:
            return False
        self.tokens -= 1
        return True


class _Window:
    """The counters seen from one (sender, incarnation): a floor plus those above it; the
    newest timestamp among them; and the sender's allowance before its signature is checked
    (someone copying a known incarnation with forged signatures spends this one, no other)."""

    __slots__ = ("top", "seen", "last_ts", "bucket")

    def __init__(self, burst: float, now: float) -> None:
        self.top = -1
        self.seen: set[int] = set()
        self.last_ts = 0.0
        self.bucket = _Bucket(burst, now)

    def fresh(self, seq: int, width: int) -> bool:
        return seq > self.top - width and seq not in self.seen

    def add(self, seq: int, width: int, ts: float) -> None:
        self.seen.add(seq)
        if seq > self.top:
            self.top = seq
        if ts > self.last_ts:
            self.last_ts = ts
        if len(self.seen) > 2 * width:
            floor = self.top - width
            self.seen = {s for s in self.seen if s > floor}


class _Peer:
    """One signer's replay windows, least recently used first, and its floor: a message of an
    incarnation with no window (never seen, or evicted) must be dated after it. The floor
    starts at the receiver's start (what was sent before cannot be fresh here) and rises to
    the newest timestamp of every window evicted, so an eviction never reopens a replay."""

    __slots__ = ("windows", "floor", "fresh")

    def __init__(self, floor: float, burst: float, now: float) -> None:
        self.windows: OrderedDict[bytes, _Window] = OrderedDict()
        self.floor = floor
        self.fresh = _Bucket(burst, now)  # new incarnations, before their signature is checked


# -- grants: the distributor's word on an agent -----------------------------------------------------


def agent_digest(d: Mapping[str, Any]) -> bytes:
    """What a grant covers of an agent: who it is, which epoch, what it runs and where."""
    if d.get("type") == "sequence":
        fields: list[Any] = ["sequence", d["site"], d["id"], d["db"]]
    else:
        fields = ["agent", d["site"], d["id"], d.get("inc", ""), d["epoch"], d["job"], d["seq"], d["tasks"],
                  d["serves"], d["sets"], d.get("plan", []), d.get("plan_version", 0), d.get("rerun", False)]
    return hashlib.sha256(_canon(fields).encode()).digest()


_GRANT_TAG = b"teop-grant\x00"


# -- the guard ---------------------------------------------------------------------------------------


@dataclass(frozen=True)
class _Rule:
    owner: tuple[str, str]  # ("role", R) | ("node", N) | ("host", "") any host | ("any", "")
    senders: frozenset[str]  # roles that may send to the owner; "*" any credential
    node_senders: str = ""  # "neighbours" | "self": the sending host's nodes must be so
    check: str = ""  # payload check


_DENY = _Rule(("role", "-"), frozenset())


@functools.lru_cache(maxsize=4096)
def _rule_of(key: str) -> _Rule:
    """The guard's rule for a key relative to the site prefix: its row of ``protocol.ACCESS``."""
    found = wire.access_of(key)
    if found is None:
        return _DENY
    row, node = found
    owner = (("host", "") if node == "*" else ("node", node)) if row.owner == "node" else \
        ("any", "") if row.owner == "any" else ("role", row.owner)
    return _Rule(owner, row.senders, node_senders=row.node_senders, check=row.check)


_GRANTS_LOCK = threading.Lock()


class SiteGuard:
    """Seals and opens every message of one transport (see the module docstring).

    Thread-safe: a transport opens what it receives on Zenoh's threads."""

    def __init__(self, signer: Signer, trust: Trust, plan: SitePlan, limits: Limits = Limits(), *,
                 clock: Callable[[], float] = time.time, grants: OrderedDict | None = None) -> None:
        self.signer = signer
        self.me = signer.credential
        self.trust = trust
        self.plan = plan
        self.limits = limits
        self._clock = clock
        self._prefix = plan.prefix + "/"
        self._inc = os.urandom(8)
        self._seq = itertools.count(1)
        self._lock = threading.Lock()
        self._peers: OrderedDict[str, _Peer] = OrderedDict()  # replay windows by signer, LRU
        self._window_count = 0
        self.started = clock()
        """Messages dated before this are refused from any incarnation this guard has not seen."""
        # For signers with no record here (or forgotten with theirs), less a grace shorter than
        # any restart (a process takes longer to start): guards of one process made a moment
        # apart, and PCs' clocks a little apart, still talk at once.
        self._start_floor = self.started - limits.start_grace_s
        self._forgot = 0.0  # the newest timestamp of the signers forgotten with all their windows
        self._own_floors: dict[str, float] = {}  # signer -> our start, in its clock (restore_offsets)
        self._offsets: dict[str, float] = {}  # signer -> its newest timestamp less our clock then
        self._buckets: OrderedDict[str, _Bucket] = OrderedDict()
        self._grants: OrderedDict[tuple, str] = OrderedDict() if grants is None else grants  # hosts pass on
        # Guards open on Zenoh's threads: the grants they share take one lock for all of them.
        self._grants_lock = self._lock if grants is None else _GRANTS_LOCK
        self._verified: OrderedDict[tuple[str, bytes], bool] = OrderedDict()
        self.rejected = 0
        self.sealed = 0  # messages sent through this guard
        self.report: Callable[[dict[str, Any]], None] | None = None
        """Called with (key, reason, signer) of each rejection (see :class:`RejectionReporter`)."""

    # -- sealing --------------------------------------------------------------------------------------
    def seal(self, key: str, payload: bytes) -> bytes:
        self.sealed += 1
        if payload[:1] == b"{" and key.endswith("/inbox") and (
                "distributor" in self.me.roles or "host" in self.me.roles):
            payload = self._with_grant(key, payload)
        cred = self.me.raw
        head = (MAGIC + bytes([self.signer.alg]) + len(cred).to_bytes(2, "big") + cred + self._inc
                + next(self._seq).to_bytes(8, "big") + int(self._clock() * 1000).to_bytes(8, "big"))
        sig = self.signer.sign(head + b"\x00" + key.encode() + b"\x00" + payload)
        return head + sig + payload

    def _with_grant(self, key: str, payload: bytes) -> bytes:
        """The distributor grants what it sends to a node; hosts put back a grant a message lost."""
        to_node = key.startswith(self._prefix + "node/")
        granting = "distributor" in self.me.roles and to_node
        if not granting and b'"grant":"' in payload and b'"grant":""' not in payload:
            return payload  # a host passes a grant on as it came (J_Dist always grants anew: epochs change)
        try:
            d = json.loads(payload)
            if not isinstance(d, dict) or "id" not in d:
                return payload
            if granting:
                d["grant"] = self.grant(d)
            else:
                with self._grants_lock:
                    grant = self._grants.get(_grant_key(d))
                if grant is None:
                    return payload
                d["grant"] = grant
        except (ValueError, KeyError, TypeError, RecursionError):
            return payload  # not an agent: sent as it is, the receiver judges it
        return json.dumps(d, separators=(",", ":")).encode()

    def grant(self, agent: Mapping[str, Any]) -> str:
        """The distributor's signature over an agent (or mu_seq copy), as it travels in ``grant``."""
        sig = self.signer.sign(_GRANT_TAG + agent_digest(agent))
        return (base64.b64encode(self.me.raw).decode() + "." + base64.b64encode(sig).decode())

    # -- opening ----------------------------------------------------------------------------------------
    def open(self, key: str, payload: bytes) -> bytes:
        signer: Credential | None = None
        try:
            body, signer = self._open(key, payload)
            _OPENED_BY.set(signer)
            return body
        except MessageRejected as exc:
            self.rejected += 1
            if self.report is not None:
                self.report({"key": key, "reason": exc.reason,
                             "signer": signer.name if signer is not None else _claimed(payload)})
            raise

    def _open(self, key: str, payload: bytes) -> tuple[bytes, Credential | None]:
        """Cheapest checks first: the envelope, the clock, the replay window and the sender's
        allowance cost no cryptography, so a flood of garbage or of forged signatures is refused
        before any signature or credential is checked (see :meth:`_admit`)."""
        lim = self.limits
        if len(payload) > lim.max_payload + 4096:
            raise MessageRejected(f"payload of {len(payload)} bytes (at most {lim.max_payload})")
        if payload[:3] != MAGIC or len(payload) < _HEAD:
            raise MessageRejected("not signed")
        alg = payload[3]
        n = int.from_bytes(payload[4:6], "big")
        sig_len = SIG_LEN.get(alg)
        end = _HEAD + n + _TAIL
        if sig_len is None or len(payload) < end + sig_len:
            raise MessageRejected("malformed envelope")
        raw = payload[_HEAD:_HEAD + n]
        inc = payload[_HEAD + n:_HEAD + n + 8]
        seq = int.from_bytes(payload[_HEAD + n + 8:_HEAD + n + 16], "big")
        ts = int.from_bytes(payload[_HEAD + n + 16:end], "big") / 1000
        if abs(self._clock() - ts) > lim.skew_s:
            raise MessageRejected(f"stale or future timestamp ({self._clock() - ts:+.0f} s)")
        if alg != self.trust.alg:
            raise MessageRejected("wrong signature scheme for this site")
        name, scale = self.trust.claimed(alg, raw)
        self._admit(name, inc, seq, ts, scale)
        cred = self.trust.credential(alg, raw)
        sig, body = payload[end:end + sig_len], payload[end + sig_len:]
        if not self.trust.verify(cred, payload[:end] + b"\x00" + key.encode() + b"\x00" + body, sig):
            raise MessageRejected("bad signature")
        try:  # the sender is who it says: from here a refusal is signed, so it can trust it
            return self._open_verified(key, cred, inc, seq, ts, body), cred
        except MessageRejected as exc:
            exc.verified = True
            raise

    def _admit(self, name: str, inc: bytes, seq: int, ts: float, scale: int) -> None:
        """Before any signature is checked: a replayed counter, a message of an unknown
        incarnation dated before this receiver started (or before one it forgot), and a
        sender over its allowance are refused. The allowance is per (claimed signer,
        incarnation), the sending guard's own (Zenoh does not say which session a query came
        from); an incarnation not seen yet draws from its signer's small allowance for new ones,
        which forged signatures under random incarnations use up without touching the real ones."""
        lim = self.limits
        now = time.monotonic()
        with self._lock:
            peer = self._peers.get(name)
            window = peer.windows.get(inc) if peer is not None else None
            if window is not None:
                if not window.fresh(seq, lim.replay_window):
                    raise MessageRejected("replayed message")
                if not window.bucket.take(lim.rate_per_s * scale, lim.burst * scale, now):
                    raise MessageRejected(f"rate limit: {name[:40]} sends more than "
                                          f"{lim.rate_per_s * scale:g} messages/s")
                return
            floor = peer.floor if peer is not None else max(self._forgot, self._own_floors.get(name, self._start_floor))
            if ts <= floor:
                if floor == self._start_floor:
                    since, ago = "this receiver started", self.started - ts
                elif peer is None and floor == self._own_floors.get(name):
                    since, ago = "this receiver started (by its clock)", floor + self.limits.start_grace_s - ts
                else:
                    since, ago = "the last one it forgot", floor - ts
                raise MessageRejected(f"replayed message: an incarnation of {name[:40] or '?'} not seen here, dated "
                                      f"{ago:.1f} s before {since}")
            if peer is None:
                bucket = self._fresh_bucket(name, now)
            else:
                bucket = peer.fresh
            if not bucket.take(lim.fresh_per_s * scale, lim.fresh_burst * scale, now):
                raise MessageRejected(f"rate limit: new incarnations of {name[:40] or '?'} over "
                                      f"{lim.fresh_per_s * scale:g} a second")

    def _fresh_bucket(self, name: str, now: float) -> _Bucket:
        """The allowance of new incarnations of a signer with no window yet (bounded table)."""
        b = self._buckets.get("fresh:" + name)
        if b is None:
            b = self._buckets["fresh:" + name] = _Bucket(self.limits.fresh_burst, now)
            while len(self._buckets) > 2 * self.limits.peers:
                self._buckets.popitem(last=False)
        else:
            self._buckets.move_to_end("fresh:" + name)
        return b

    def _open_verified(self, key: str, cred: Credential, inc: bytes, seq: int, ts: float,
                       body: bytes) -> bytes:
        lim = self.limits
        rule = self._rule(key)
        self._authorise(key, rule, cred, body)
        with self._lock:
            window = self._window(cred, inc, ts)
            if not window.fresh(seq, lim.replay_window):
                raise MessageRejected("replayed message")
            window.add(seq, lim.replay_window, ts)
            self._take_token(cred)
            self._offsets[cred.name] = ts - self._clock()
            if len(self._offsets) > lim.peers:
                self._offsets.pop(next(iter(self._offsets)))
        if _JSON_START.match(body) and not json_depth_ok(body, lim.max_depth):
            raise MessageRejected(f"JSON nested deeper than {lim.max_depth}")
        if rule.check and body:
            try:
                self._check_payload(key, rule, cred, body)
            except (TypeError, ValueError, KeyError, AttributeError, OverflowError):
                raise MessageRejected(f"malformed payload from {cred.label()}") from None
        return body

    def _window(self, cred: Credential, inc: bytes, ts: float) -> _Window:
        """The replay window of a verified (signer, incarnation), made on first sight; the
        least recently used are evicted, the signer's own first (a flood of new incarnations
        of one key pushes out only that key's idle ones), then the idlest signer's."""
        lim = self.limits
        now = time.monotonic()
        peer = self._peers.get(cred.name)
        if peer is None:
            floor = max(self._forgot, self._own_floors.pop(cred.name, self._start_floor))
            peer = self._peers[cred.name] = _Peer(floor, lim.fresh_burst, now)
            fresh = self._buckets.pop("fresh:" + cred.name, None)
            if fresh is not None:
                peer.fresh = fresh
        self._peers.move_to_end(cred.name)
        window = peer.windows.get(inc)
        if window is not None:
            peer.windows.move_to_end(inc)
            return window
        if ts <= peer.floor:  # checked before the signature too; this is the verified answer
            raise MessageRejected("replayed message: dated before its signer's incarnations seen here")
        scale = max(1, len(cred.nodes))
        window = peer.windows[inc] = _Window(lim.burst * scale, now)
        self._window_count += 1
        if len(peer.windows) > lim.signer_windows:
            self._evict(peer)
        while self._window_count > lim.peers:
            idlest_name, idlest = next(iter(self._peers.items()))
            if idlest.windows:
                self._evict(idlest)
            if not idlest.windows:
                del self._peers[idlest_name]
                self._forgot = max(self._forgot, idlest.floor)  # forgotten signers share one floor
        return window

    def clock_offsets(self) -> dict[str, float]:
        """How far each signer's clock runs ahead of this receiver's (its newest timestamp less
        this clock on receipt; network delay makes it a little low): what a restart needs."""
        with self._lock:
            return dict(self._offsets)

    def restore_offsets(self, offsets: Mapping[str, Any]) -> None:
        """After a restart: a signer's old incarnations are refused if dated before this start
        *in that signer's clock* (its offset as the last run measured it), so a PC whose clock
        lags is heard at once and what it sent before the restart still cannot be replayed."""
        with self._lock:
            for name, off in list(offsets.items())[: self.limits.peers]:
                if (isinstance(name, str) and isinstance(off, (int, float)) and not isinstance(off, bool)
                        and abs(off) <= self.limits.skew_s and name not in self._peers):
                    self._own_floors[name] = self.started + float(off) - self.limits.start_grace_s

    def _evict(self, peer: _Peer) -> None:
        _inc, old = peer.windows.popitem(last=False)
        self._window_count -= 1
        peer.floor = max(peer.floor, old.last_ts)

    def _take_token(self, cred: Credential) -> None:
        # A PC that hosts many nodes speaks for all of them: its allowance grows with them.
        scale = max(1, len(cred.nodes))
        rate, burst = self.limits.rate_per_s * scale, self.limits.burst * scale
        now = time.monotonic()
        b = self._buckets.get(cred.name)
        if b is None:
            b = self._buckets[cred.name] = _Bucket(burst, now)
            if len(self._buckets) > 2 * self.limits.peers:
                self._buckets.popitem(last=False)
        else:
            self._buckets.move_to_end(cred.name)
        if not b.take(rate, burst, now):
            raise MessageRejected(f"rate limit: {cred.name} sends more than {rate:g} messages/s")

    # -- authorisation ----------------------------------------------------------------------------------
    def _rule(self, key: str) -> _Rule:
        if not key.startswith(self._prefix):
            return _DENY
        return _rule_of(key[len(self._prefix):])

    @staticmethod
    def _owns(cred: Credential, owner: tuple[str, str]) -> bool:
        kind, what = owner
        if kind == "role":
            return what in cred.roles
        if kind == "node":
            return "host" in cred.roles and what in cred.nodes
        if kind == "host":
            return "host" in cred.roles
        return bool(cred.roles & {"host", "log", "distributor"})  # "any": telemetry

    def _authorise(self, key: str, rule: _Rule, cred: Credential, body: bytes) -> None:
        if rule is _DENY:
            raise MessageRejected("no one may send on this key")
        if not self._owns(self.me, rule.owner) or (rule.owner[0] == "host" and rule.check == "beacon" and body):
            # Not ours: only the key's owner speaks on it (a reply, a publication, a beacon).
            if not self._owns(cred, rule.owner):
                raise MessageRejected(f"{cred.label()} may not speak for {_owner_text(rule.owner)}")
            return
        if "*" in rule.senders:
            return
        if not (cred.roles & rule.senders):
            raise MessageRejected(f"{cred.label()} may not send to {_owner_text(rule.owner)} on this key")
        if rule.node_senders and not (cred.roles & {"distributor"} and "distributor" in rule.senders):
            node = rule.owner[1]
            if rule.node_senders == "self" and node not in cred.nodes:
                raise MessageRejected(f"{cred.label()} does not host {node}")
            if rule.node_senders == "neighbours" and not (cred.nodes & self.plan.neighbours.get(node, frozenset())):
                raise MessageRejected(f"{cred.label()} hosts no neighbour of {node}")

    # -- payload checks ---------------------------------------------------------------------------------
    def _check_payload(self, key: str, rule: _Rule, cred: Credential, body: bytes) -> None:
        check = rule.check
        mine = self._owns(self.me, rule.owner)
        if not mine and check not in ("beacon", "custody", "telemetry"):
            return  # replies of the owner need no more
        try:
            d = json.loads(body)
        except (ValueError, RecursionError):
            if mine and check in ("inbox", "jdist-inbox", "events") or check in ("beacon", "telemetry"):
                raise MessageRejected("not JSON") from None
            return  # a malformed request: the handler refuses it itself
        if check in ("beacon", "telemetry"):
            self._check_live(cred, "a beacon" if check == "beacon" else "telemetry", d)
            return
        if check == "custody":
            if not mine and isinstance(d, dict) and d.get("node") not in cred.nodes:
                raise MessageRejected(f"{cred.label()} reported custody of {str(d.get('node'))[:40]!r}")
            return
        if not mine:
            return
        if check == "events":
            self._check_events(cred, d)
        elif check in ("inbox", "jdist-inbox"):
            self._check_agent(cred, d, returning=check == "jdist-inbox")
        elif check.startswith("jdist-"):
            what = check[6:]
            fld = _NODE_FIELD.get(what)
            if fld is None or not isinstance(d, dict):
                return
            node = d.get(fld)
            if node not in cred.nodes:
                raise MessageRejected(f"{cred.label()} does not host {str(node)[:40]!r} ({what})")
            # Whether that robot holds the agent, the zone or the sequence it names is J_Dist's
            # book's to say (issue 19): a guard cache any host can fill proves nothing.

    def _check_events(self, cred: Credential, d: Any) -> None:
        if not isinstance(d, dict) or not isinstance(d.get("records"), list):
            raise MessageRejected("not an event batch")
        source, stream = d.get("source"), d.get("stream")
        # A reserved source (the world, J_Dist, the log) goes by role, never by a PC's or node's name.
        allowed = (cred.nodes | {cred.name}) - {WORLD, JDIST, LOG}
        for role in cred.roles & _ROLE_SOURCES.keys():
            allowed = allowed | _ROLE_SOURCES[role]
        if not isinstance(source, str) or source not in allowed or not isinstance(stream, str) or not stream.startswith(f"{source}/"):
            raise MessageRejected(f"{cred.label()} may not write records of {str(source)[:40]!r}")
        distributor = "distributor" in cred.roles
        for rec in d["records"]:
            if not isinstance(rec, dict) or not _is_event(rec):
                raise MessageRejected("a record that is not an event (needs a numeric ts and a string kind)")
            kind = rec["kind"]
            if kind.startswith(LIVE):
                raise MessageRejected(f"{cred.label()} wrote a {kind[:40]} record (a console's own kind, never logged)")
            writer = writer_of(kind)
            if writer is not None and writer != source:
                raise MessageRejected(f"{cred.label()} may not write {kind[:40]} records as {source[:40]!r} "
                                      f"(only {writer!r} writes them)")
            if source == WORLD and writer != WORLD and kind not in _WORLD_ALSO:
                raise MessageRejected(f"{cred.label()} wrote a {kind[:40]} record as the world "
                                      "(the world writes only its own records)")
            if "operator" in cred.roles and not distributor and not (
                    kind in (MESSAGE_REJECTED, MESSAGE_REFUSED) or kind.startswith("operator")):
                raise MessageRejected(f"{cred.label()} may not write {kind[:40]} records")
            if not distributor and "host" in cred.roles and source != WORLD:
                for fld in ("robot", "node"):
                    who = rec.get(fld)
                    if who is not None and who not in cred.nodes and who != "jdist":
                        raise MessageRejected(f"{cred.label()} wrote a {kind[:40]} record "
                                              f"for {str(who)[:40]!r}")

    def _check_live(self, cred: Credential, what: str, d: Any) -> None:
        """A beacon or telemetry: never a record's fields, and a host's only of its own robots."""
        if not isinstance(d, dict):
            raise MessageRejected(f"{cred.label()} sent {what} that is not an object")
        field_ = next((k for k in _RECORD_KEYS if k in d), None)
        if field_ is not None:
            raise MessageRejected(f"{cred.label()} sent {what} with {field_!r} (a record's own field)")
        if what == "a beacon":
            if "robot" in d and d["robot"] not in cred.nodes:
                raise MessageRejected(f"{cred.label()} sent the state of {str(d['robot'])[:40]!r}")
            return
        if cred.roles & {"distributor", "log", "world"}:
            return  # the site's own run (teop run, the console's embedded site) speaks for every robot
        robots = d.get("robots", {})
        if not isinstance(robots, dict):
            raise MessageRejected(f"{cred.label()} sent {what} whose robots are not a table")
        other = next((r for r in robots if r not in cred.nodes), None)
        if other is not None:
            raise MessageRejected(f"{cred.label()} sent {what} of {str(other)[:40]!r}")
        world = next((k for k in ("sim_time_s", "items_packed") if k in d), None)
        if world is not None:
            raise MessageRejected(f"{cred.label()} sent the world's {world} in {what}")

    def _check_agent(self, cred: Credential, d: Any, *, returning: bool) -> None:
        if not isinstance(d, dict):
            raise MessageRejected("not an agent")
        if "type" not in d and not returning and not isinstance(d.get("tasks"), list):
            raise MessageRejected("not an agent")
        for count in ("hop_seq", "hops"):
            n = d.get(count, 0)
            if not isinstance(n, int) or isinstance(n, bool) or not 0 <= n <= self.limits.max_hops:
                raise MessageRejected(f"agent {str(d.get('id'))[:40]!r}: {count} {str(n)[:24]} out of bounds "
                                      f"(0 to {self.limits.max_hops})")
        grant = d.get("grant")
        if not isinstance(grant, str) or not grant:
            raise MessageRejected(f"agent {str(d.get('id'))[:40]!r} carries no grant from the distributor")
        try:
            digest = agent_digest(d)
        except (KeyError, TypeError, ValueError):
            raise MessageRejected("malformed agent") from None
        with self._lock:
            known = self._verified.get((grant, digest))
        if known is None:
            known = self._verify_grant(grant, digest)
            self._remember(self._verified, (grant, digest), known)
        if not known:
            raise MessageRejected(f"agent {str(d.get('id'))[:40]!r}: grant does not match (forged or altered)")
        self._remember(self._grants, _grant_key(d), grant, lock=self._grants_lock)
        if d.get("type") == "sequence":
            return
        edited = int(d.get("plan_version", 0) or 0) > 0
        for t in d["tasks"]:
            if not isinstance(t, dict):
                raise MessageRejected("malformed agent task")
            ref = self.plan.tasks.get(str(t.get("task")))
            same = ref is not None and (
                tuple(sorted(t.get("resources", ()))) == ref.resources and _canon(t.get("program")) == ref.program
                and float(t.get("duration_s", -1)) == ref.duration_s)
            if not same and not edited:
                raise MessageRejected(f"agent {str(d.get('id'))[:40]!r}: task {str(t.get('task'))[:40]!r} is not "
                                      "the site's definition and no edit names it")
        if returning:
            outcome = d.get("outcome")
            if isinstance(outcome, dict) and (outcome.get("ok") or "robot" in outcome):
                # An outcome that names a robot comes from that robot's host; whether that robot
                # is the one J_Dist's book has for the agent, J_Dist checks.
                robot = outcome.get("robot")
                if robot not in cred.nodes:
                    raise MessageRejected(f"{cred.label()} returned agent {str(d.get('id'))[:40]!r} with "
                                          f"an outcome on {str(robot)[:40]!r}")

    def vouches(self, d: Mapping[str, Any], grant: str) -> bool:
        """Whether ``grant`` is a distributor's grant over ``d`` (an agent or a mu_seq copy)."""
        try:
            digest = agent_digest(d)
        except (KeyError, TypeError, ValueError):
            return False
        return bool(grant) and self._verify_grant(grant, digest)

    def _verify_grant(self, grant: str, digest: bytes) -> bool:
        try:
            cred_b64, sig_b64 = grant.split(".")
            raw, sig = base64.b64decode(cred_b64, validate=True), base64.b64decode(sig_b64, validate=True)
            cred = self.trust.credential(self.trust.alg, raw)
        except (ValueError, MessageRejected):
            return False
        return "distributor" in cred.roles and self.trust.verify(cred, _GRANT_TAG + digest, sig)

    def _remember(self, cache: OrderedDict, key: Any, value: Any, size: int = 20_000,
                  lock: Any = None) -> None:
        with lock or self._lock:
            cache[key] = value
            cache.move_to_end(key)
            if len(cache) > size:
                cache.popitem(last=False)


def _grant_key(d: Mapping[str, Any]) -> tuple:
    if d.get("type") == "sequence":
        return ("sequence", str(d.get("id")))
    return ("agent", str(d.get("id")), str(d.get("inc", "")), str(d.get("epoch")))


def _is_event(rec: Mapping[str, Any]) -> bool:
    ts = rec.get("ts")
    kind = rec.get("kind")
    return (isinstance(ts, (int, float)) and not isinstance(ts, bool) and ts == ts and abs(ts) < 1e11
            and isinstance(kind, str) and 0 < len(kind) <= 64)


def _owner_text(owner: tuple[str, str]) -> str:
    kind, what = owner
    return {"role": f"the {what}", "node": f"node {what}", "host": "a host"}.get(kind, "the site")


def _claimed(payload: bytes) -> str:
    """The name an envelope claims, for the record of a rejected one (never trusted)."""
    try:
        if payload[:3] != MAGIC:
            return ""
        n = int.from_bytes(payload[4:6], "big")
        raw = payload[_HEAD:_HEAD + n]
        body = raw if payload[3] == ALG_HMAC else raw[2:2 + int.from_bytes(raw[:2], "big")]
        name = json.loads(body).get("n", "")
        return str(name)[:64]
    except Exception:
        return ""


# -- reporting ---------------------------------------------------------------------------------------


class RejectionReporter:
    """Turns a guard's rejections into ``message_rejected`` records, at most ``per_s`` a second
    (the rest are counted in the next record's ``suppressed``): a flood cannot flood the log.

    Safe from any thread: records are handed to the loop that made the reporter."""

    def __init__(self, emit: Callable[..., Any], loop: Any, *, per_s: float = 10.0, node: str = "") -> None:
        self._emit = emit
        self._loop = loop
        self._per_s = per_s
        self._tokens = per_s
        self._at = time.monotonic()
        self._suppressed = 0
        self._lock = threading.Lock()
        self.node = node

    def __call__(self, info: dict[str, Any]) -> None:
        with self._lock:
            now = time.monotonic()
            self._tokens = min(self._per_s, self._tokens + (now - self._at) * self._per_s)
            self._at = now
            if self._tokens < 1:
                self._suppressed += 1
                return
            self._tokens -= 1
            suppressed, self._suppressed = self._suppressed, 0
        fields = {"node": self.node, "key": info["key"][-120:], "reason": info["reason"][:300],
                  "signer": info.get("signer", ""), "suppressed": suppressed}
        try:
            self._loop.call_soon_threadsafe(lambda: self._emit("message_rejected", **fields))
        except RuntimeError:  # the loop is gone: nothing left to log to
            pass


# -- one process's view: which guard each session gets -------------------------------------------------


class SiteSecurity:
    """How the sessions of one process are guarded: the site plan, the trust, the signers.

    ``signers`` maps a session name (``jdist``, ``log``, a node id, ``operator``) to its
    signer; a PC only has the keys issued to it (see :mod:`teop_hw.keys`)."""

    def __init__(self, plan: SitePlan, trust: Trust, signers: Mapping[str, Signer],
                 limits: Limits = Limits()) -> None:
        self.plan = plan
        self.trust = trust
        self.signers = dict(signers)
        self.limits = limits
        self._grants: OrderedDict[tuple, str] = OrderedDict()

    @classmethod
    def ephemeral(cls, site: Any, *, mode: str = "sign", limits: Limits = Limits(),
                  operators: Iterable[str] = ("operator",)) -> "SiteSecurity":
        """A fresh CA (or secret) and a key for every node, the distributor, the log and the
        operators: the embedded site and tests, where every session runs on this machine."""
        names: dict[str, tuple[tuple[str, ...], tuple[str, ...]]] = {
            "jdist": (("distributor", "log"), ()), "log": (("log",), ()), "world": (("world",), ())}
        for n in site.nodes:
            names[n] = (("host",), (n,))
        for op in operators:
            names[op] = (("operator",), ())
        plan = SitePlan.of(site)
        if mode == "hmac":
            secret = os.urandom(32)
            signers: dict[str, Signer] = {name: HmacSigner(name, site.prefix, roles, nodes, secret)
                                          for name, (roles, nodes) in names.items()}
            return cls(plan, Trust(site.prefix, secret=secret), signers, limits)
        ca = CertificateAuthority.generate(site.prefix)
        signers = {}
        for name, (roles, nodes) in names.items():
            key = ed25519.Ed25519PrivateKey.generate()
            pub = key.public_key().public_bytes(serialization.Encoding.Raw, serialization.PublicFormat.Raw)
            signers[name] = EdSigner(ca.issue(name, roles, nodes, pub, days=1), key)
        return cls(plan, Trust(site.prefix, ca_public_pem=ca.public_pem()), signers, limits)

    def signer_for(self, name: str) -> Signer:
        signer = self.signers.get(name)
        if signer is None:
            # A PC key may cover several nodes: the first credential that hosts ``name``.
            signer = next((s for s in self.signers.values() if name in s.credential.nodes), None)
        if signer is None and name in ROLES + ("operator",):
            # "operator" (the CLI, the console): this PC's key if it has that role.
            signer = next((s for s in self.signers.values() if name in s.credential.roles), None)
        if signer is None and name == WORLD:  # the world beside J_Dist: the log's key writes its records
            signer = next((s for s in self.signers.values() if "log" in s.credential.roles), None)
        if signer is None:
            raise MessageRejected(f"no key for {name!r} on this machine (teop keys issue {name})")
        return signer

    def guard(self, name: str) -> SiteGuard:
        """A new guard for one handle (each its own replay windows; grants shared)."""
        return SiteGuard(self.signer_for(name), self.trust, self.plan, self.limits, grants=self._grants)

    def share(self, base: Any, name: str) -> Any:
        """``base.share()`` with ``name``'s guard, whose rejections go to the event log."""
        import asyncio

        guard = self.guard(name)
        handle = base.share(guard=guard)
        self._report_to(guard, EventSink(handle, self._source(guard, name)), asyncio.get_running_loop(), name)
        return handle

    @staticmethod
    def _source(guard: SiteGuard, name: str) -> str:
        return name if name in guard.me.nodes or name == guard.me.name else guard.me.name

    def _report_to(self, guard: SiteGuard, sink: Any, loop: Any, name: str) -> None:
        guard.report = RejectionReporter(sink.emit, loop, per_s=self.limits.reports_per_s, node=name)

    async def open_transport(self, name: str, **kw: Any) -> Any:
        """``Transport.open(prefix, **kw)`` with ``name``'s guard, whose rejections are logged."""
        guard = self.guard(name)
        transport = await Transport.open(self.plan.prefix, guard=guard, **kw)
        self._report_to(guard, EventSink(transport, self._source(guard, name)), asyncio.get_running_loop(), name)
        return transport


__all__ = ["SiteSecurity", "Credential", "CertificateAuthority", "EdSigner", "HmacSigner", "Limits", "RejectionReporter",
           "SiteGuard", "SitePlan", "Trust", "agent_digest", "json_depth_ok", "opened_by", "DISTRIBUTOR_KINDS"]
