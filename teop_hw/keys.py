"""``teop keys``: the site CA, a certificate and signing key per PC, and what a process loads.

Layout (``teop keys init DIR`` then ``teop keys issue NAME --dir DIR`` per PC)::

    DIR/ca.key  ca.crt  site.secret        the CA (keep ca.key on the admin PC only)
    DIR/NAME/   ca.crt                     copy this directory to the PC named NAME
                tls.key  tls.crt           Zenoh TLS (ECDSA P-256, CN=NAME, signed by the CA)
                sign.key cred              Ed25519 signing key and its credential (teop_hw.security)
                revoked                    the site's deny list, signed by the CA (teop keys revoke)
                site.secret                only with ``issue --hmac``: mode = "hmac"'s shared secret

``init`` also issues ``jdist`` (roles distributor and log; its certificate names ``--host``
addresses and 127.0.0.1, where its router listens). A PC's credential names the nodes it
hosts (``--nodes R1,R2``, default its own name) and its roles (``--role``: host, operator,
distributor, log); its certificate names only the PC (and ``--host`` addresses), never
``localhost``, so no PC can pose as J_Dist's router. Certificates and credentials last
``DAYS`` (90 days) and are renewed by ``issue NAME --renew``; ``issue`` refuses a name it
has issued unless ``--replace`` (which revokes the old keys) or ``--renew``. Private keys
are written mode 0600.

HMAC mode is one trust domain: every holder of ``site.secret`` can sign as anybody, J_Dist
included, so it is copied only to the PCs issued with ``--hmac``.

The site file points at a PC's directory (outside the site file, so secrets stay out of the
repository)::

    [security]
    mode = "sign"           # "off" (default), "sign" (Ed25519 under the site CA) or "hmac"
    keys = "/etc/teop/keys/pc1"
    tls = true              # Zenoh over TLS with mutual authentication, endpoints tls/HOST:PORT
    pcs = { pc1 = ["R1", "R2"] }   # for the access control, when a PC is not named after its node
    routers = ["jdist"]     # certificate names that may act as a router of the site (default jdist)

``TEOP_KEYS=DIR`` in a process's environment overrides ``keys``, so every PC can load the
same site file. ``teop doctor --keys DIR`` checks a CA directory or a PC's: chain, expiry, key
match, file modes, the deny list and ``site.secret``.

Off loopback a session runs over TLS with the access control (on every router: the
listener's ACL by certificate name; on every client: its router pinned to ``routers``), or
not at all: a plain or ACL-less endpoint that reaches beyond this machine is refused unless
the command says ``--insecure`` (then every start says so).
"""

from __future__ import annotations

import argparse
import dataclasses
import datetime as dt
import ipaddress
import json
import os
import sys
from pathlib import Path
from typing import Any, Iterable, Mapping, Sequence, TextIO

from cryptography import x509
from cryptography.exceptions import InvalidSignature
from cryptography.hazmat.primitives import hashes, serialization
from cryptography.hazmat.primitives.asymmetric import ec, ed25519
from cryptography.x509.oid import ExtendedKeyUsageOID, NameOID

from . import protocol as wire
from .config import load_site, read_toml
from .errors import ConfigError, MessageRejected
from .findings import Finding
from .security import (
    ROLES,
    CertificateAuthority,
    Credential,
    EdSigner,
    HmacSigner,
    Limits,
    SitePlan,
    SiteSecurity,
    Trust,
)
from .security_spec import SecuritySpec, parse_security
from .transport import Transport

WARN_DAYS = 14
DAYS = 90.0  # a PC's certificate and credential: short-lived, renewed by `teop keys issue NAME --renew`
CA_DAYS = 3650.0
DENY = "revoked"  # the signed deny list, in the CA directory and each PC's
KEYS_ENV = "TEOP_KEYS"  # overrides [security] keys: this PC's key directory


# -- files ---------------------------------------------------------------------------------------------


def _write(path: Path, data: bytes, *, secret: bool = False) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    if secret:
        fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o600)
        with os.fdopen(fd, "wb") as fh:
            fh.write(data)
        os.chmod(path, 0o600)
    else:
        path.write_bytes(data)


def _read(path: Path, what: str) -> bytes:
    try:
        return path.read_bytes()
    except OSError as exc:
        raise ConfigError(str(path), "", f"cannot read the {what}: {exc.strerror or exc}") from exc


def _pem_key(key: Any) -> bytes:
    return key.private_bytes(serialization.Encoding.PEM, serialization.PrivateFormat.PKCS8,
                             serialization.NoEncryption())


def _load_key(path: Path, what: str) -> Any:
    try:
        return serialization.load_pem_private_key(_read(path, what), password=None)
    except ValueError as exc:
        raise ConfigError(str(path), "", f"not a PEM private key ({what})") from exc


def _load_cert(path: Path) -> x509.Certificate:
    try:
        return x509.load_pem_x509_certificate(_read(path, "certificate"))
    except ValueError as exc:
        raise ConfigError(str(path), "", "not a PEM certificate") from exc


def _name(cn: str) -> x509.Name:
    return x509.Name([x509.NameAttribute(NameOID.COMMON_NAME, cn)])


def _now() -> dt.datetime:
    return dt.datetime.now(dt.timezone.utc)


# -- teop keys init / issue --------------------------------------------------------------------------------


def init(directory: str | Path, prefix: str, *, days: float = CA_DAYS, hosts: Sequence[str] = (),
         hmac: bool = False) -> Path:
    """Make the site CA in ``directory`` and issue the distributor's keys. Refuses to overwrite.

    ``hosts``: the addresses (or DNS names) J_Dist's router is reached on; 127.0.0.1 always."""
    d = Path(directory)
    if (d / "ca.key").exists():
        raise ConfigError(str(d / "ca.key"), "", "a site CA is already there (remove it to start over)")
    key = ec.generate_private_key(ec.SECP256R1())
    now = _now()
    cert = (x509.CertificateBuilder().subject_name(_name(f"teop site CA {prefix}")).issuer_name(
        _name(f"teop site CA {prefix}")).public_key(key.public_key()).serial_number(x509.random_serial_number())
        .not_valid_before(now - dt.timedelta(minutes=5)).not_valid_after(now + dt.timedelta(days=days))
        .add_extension(x509.BasicConstraints(ca=True, path_length=0), critical=True)
        .add_extension(x509.KeyUsage(digital_signature=True, key_cert_sign=True, crl_sign=True,
                                     content_commitment=False, key_encipherment=False, data_encipherment=False,
                                     key_agreement=False, encipher_only=False, decipher_only=False), critical=True)
        .sign(key, hashes.SHA256()))
    _write(d / "ca.key", _pem_key(key), secret=True)
    _write(d / "ca.crt", cert.public_bytes(serialization.Encoding.PEM))
    _write(d / "site.secret", os.urandom(32).hex().encode() + b"\n", secret=True)
    (d / "site.json").write_text(json.dumps({"prefix": prefix}) + "\n")
    _sign_deny(d, [])
    # J_Dist's router is reached on loopback by the hosts of its own PC (the recipe's X1)
    issue(d, "jdist", roles=("distributor", "log"), days=min(days, DAYS), hosts=["127.0.0.1", *hosts], hmac=hmac)
    return d


def issue(directory: str | Path, name: str, *, roles: Sequence[str] = ("host",), nodes: Sequence[str] = (),
          hosts: Sequence[str] = (), days: float = DAYS, replace: bool = False, renew: bool = False,
          hmac: bool = False) -> Path:
    """Issue PC ``name``'s TLS certificate, signing key and credential into ``directory/name``.

    A name already issued needs ``replace`` (the old keys are revoked: a stolen copy stops
    working once the PCs load the new deny list) or ``renew`` (same roles, nodes and
    addresses, fresh keys; the old ones run out at their date). ``hmac``: copy the site
    secret too (mode = "hmac"; whoever holds it can sign as anybody)."""
    d = Path(directory)
    bad = [r for r in roles if r not in ROLES]
    if bad:
        raise ConfigError("<command line>", "--role", f"unknown role {bad[0]!r} (one of {', '.join(ROLES)})")
    if not name or "/" in name or name.startswith(".") or name == DENY:
        raise ConfigError("<command line>", "NAME", f"{name!r} is no name for a PC (letters, digits, - and _)")
    ca_key = _load_key(d / "ca.key", "CA key")
    ca_cert = _load_cert(d / "ca.crt")
    prefix = _prefix(d)
    out = d / name
    old = _issued(out)
    if old is not None and not (replace or renew):
        raise ConfigError("<command line>", "NAME", f"{name} is already issued ({out}): --renew for fresh keys "
                                                   "with the same roles and nodes, --replace to revoke the old ones")
    if renew:
        if old is None:
            raise ConfigError("<command line>", "--renew", f"{name} was never issued here ({out})")
        roles, nodes = old["roles"], old["nodes"]
        hosts = hosts or old.get("hosts", [])
        hmac = hmac or (out / "site.secret").is_file()
    if replace and old is not None:
        revoke(d, name, replaced=True)
    if "host" in roles and not nodes:
        nodes = (name,)
    tls_key = ec.generate_private_key(ec.SECP256R1())
    # Only the PC's own names: a `localhost` in every certificate let any PC pose as J_Dist's router
    sans: list[x509.GeneralName] = [x509.DNSName(name)]
    for h in hosts:
        try:
            sans.append(x509.IPAddress(ipaddress.ip_address(h)))
        except ValueError:
            sans.append(x509.DNSName(h))
    now = _now()
    cert = (x509.CertificateBuilder().subject_name(_name(name)).issuer_name(ca_cert.subject)
            .public_key(tls_key.public_key()).serial_number(x509.random_serial_number())
            .not_valid_before(now - dt.timedelta(minutes=5)).not_valid_after(now + dt.timedelta(days=days))
            .add_extension(x509.BasicConstraints(ca=False, path_length=None), critical=True)
            .add_extension(x509.SubjectAlternativeName(sans), critical=False)
            .add_extension(x509.ExtendedKeyUsage([ExtendedKeyUsageOID.SERVER_AUTH, ExtendedKeyUsageOID.CLIENT_AUTH]),
                           critical=False)
            .sign(ca_key, hashes.SHA256()))
    sign_key = ed25519.Ed25519PrivateKey.generate()
    pub = sign_key.public_key().public_bytes(serialization.Encoding.Raw, serialization.PublicFormat.Raw)
    cred = CertificateAuthority(ca_key, prefix).issue(name, roles, nodes, pub, days=days)
    _write(out / "tls.key", _pem_key(tls_key), secret=True)
    _write(out / "tls.crt", cert.public_bytes(serialization.Encoding.PEM))
    _write(out / "sign.key", _pem_key(sign_key), secret=True)
    _write(out / "cred", cred.raw)
    _write(out / "ca.crt", (d / "ca.crt").read_bytes())
    if hmac:
        _write(out / "site.secret", (d / "site.secret").read_bytes(), secret=True)
    else:
        (out / "site.secret").unlink(missing_ok=True)
    entries = deny_list(d)["revoked"]
    if any(e.get("name") == name and e.get("name_revoked") for e in entries):  # issued again after a revoke
        _sign_deny(d, [dict(e, name_revoked=False) if e.get("name") == name else e for e in entries])
    deny = d / DENY
    if deny.is_file():
        _write(out / DENY, deny.read_bytes())
    (out / "site.json").write_text(json.dumps({"prefix": prefix, "name": name, "roles": sorted(roles),
                                               "nodes": sorted(nodes), "hosts": list(hosts)}) + "\n")
    return out


def _issued(pc: Path) -> dict[str, Any] | None:
    """What ``issue`` wrote for a PC (None if nothing usable is there)."""
    try:
        meta = json.loads((pc / "site.json").read_text())
        return meta if isinstance(meta, dict) and (pc / "cred").is_file() else None
    except (OSError, ValueError):
        return None


# -- the deny list ------------------------------------------------------------------------------------------


def _sign_deny(d: Path, entries: list[dict[str, Any]]) -> None:
    body = json.dumps({"site": _prefix(d), "at": int(_now().timestamp()), "revoked": entries},
                      separators=(",", ":"), sort_keys=True)
    ca_key = _load_key(d / "ca.key", "CA key")
    sig = ca_key.sign(body.encode(), ec.ECDSA(hashes.SHA256()))
    _write(d / DENY, json.dumps({"body": body, "sig": sig.hex()}).encode() + b"\n")


def revoke(directory: str | Path, name: str, *, replaced: bool = False) -> Path:
    """Put PC ``name``'s signing key and certificate on the site's signed deny list
    (``DIR/revoked``; copy it to every PC's key directory, or issue again: new directories
    carry it). Without ``replaced`` the name itself is dropped from the access control."""
    d = Path(directory)
    pc = d / name
    meta = _issued(pc)
    if meta is None:
        raise ConfigError(str(pc), "", f"{name} was never issued here (teop keys issue {name} --dir {d})")
    ca_pem = _load_cert(d / "ca.crt").public_key().public_bytes(
        serialization.Encoding.PEM, serialization.PublicFormat.SubjectPublicKeyInfo)
    cred = _credential(Trust(_prefix(d), ca_public_pem=ca_pem), pc / "cred")
    serial = _load_cert(pc / "tls.crt").serial_number
    entries = [e for e in deny_list(d)["revoked"] if e.get("pk") != cred.public_key.hex()]
    entries.append({"name": name, "pk": cred.public_key.hex(), "serial": f"{serial:x}",
                    "at": int(_now().timestamp()), "name_revoked": not replaced})
    _sign_deny(d, entries)
    if not replaced:  # nothing left to renew or to copy by mistake
        for f in ("sign.key", "tls.key", "cred", "site.secret"):
            (pc / f).unlink(missing_ok=True)
    return d / DENY


def deny_list(directory: str | Path) -> dict[str, Any]:
    """The deny list in ``directory`` (a CA directory or a PC's), its CA signature checked;
    an empty one when there is none. ConfigError when it is forged or unreadable."""
    d = Path(directory)
    path = d / DENY
    if not path.is_file():
        return {"revoked": []}
    try:
        outer = json.loads(path.read_text())
        body, sig = outer["body"].encode(), bytes.fromhex(outer["sig"])
        ca_pub = _load_cert(d / "ca.crt").public_key()
        assert isinstance(ca_pub, ec.EllipticCurvePublicKey)
        ca_pub.verify(sig, body, ec.ECDSA(hashes.SHA256()))
        inner = json.loads(body)
        if not isinstance(inner.get("revoked"), list):
            raise ValueError("no list")
        return dict(inner)
    except InvalidSignature as exc:
        raise ConfigError(str(path), "sig", "not signed by this site's CA (copy DIR/revoked from the admin PC)") from exc
    except (OSError, ValueError, KeyError, TypeError, AttributeError) as exc:
        raise ConfigError(str(path), "", f"unreadable deny list ({type(exc).__name__})") from exc


def revoked_keys(directory: str | Path) -> frozenset[bytes]:
    return frozenset(bytes.fromhex(str(e["pk"])) for e in deny_list(directory)["revoked"] if "pk" in e)


def revoked_names(directory: str | Path) -> frozenset[str]:
    return frozenset(str(e["name"]) for e in deny_list(directory)["revoked"] if e.get("name_revoked"))


def _prefix(d: Path) -> str:
    try:
        return str(json.loads((d / "site.json").read_text())["prefix"])
    except (OSError, ValueError, KeyError, TypeError) as exc:
        raise ConfigError(str(d / "site.json"), "prefix", "missing or unreadable (made by teop keys init)") from exc


# -- loading what one PC has ------------------------------------------------------------------------------------


def site_security(site: Any) -> SecuritySpec:
    """The ``[security]`` table of ``site``'s file (mode "off" without one, or without a file)."""
    path = Path(getattr(site, "path", "") or "")
    if not path.is_file():
        return SecuritySpec()
    table = read_toml(path).get("security")
    spec = SecuritySpec() if table is None else parse_security(table, str(path), base=path.parent)
    here = os.environ.get(KEYS_ENV)
    if here and spec.on:  # one site file for every PC; each PC says where its own keys are
        spec = dataclasses.replace(spec, keys=Path(here).expanduser())
    return spec


def site_guard(site: Any, spec: SecuritySpec | None = None) -> SiteSecurity | None:
    """This PC's :class:`SiteSecurity` for ``site`` (None when the site runs unsigned)."""
    spec = spec or site_security(site)
    if not spec.on:
        return None
    assert spec.keys is not None
    return load_pc(spec.keys, SitePlan.of(site), mode=spec.mode, limits=spec.limits)


def embedded_security(site: Any, *, processes: int = 1) -> SiteSecurity | None:
    """``teop run`` of a site whose file asks for security: every session of the embedded
    site guarded, with keys made for this run (the hosts all run in this process)."""
    spec = site_security(site)
    if not spec.on:
        return None
    if processes > 1:
        raise ConfigError(str(site.path), "security", "a secured site runs its hosts in one process under "
                                                      "teop run (for several, run teop jdist and teop host with keys)")
    return SiteSecurity.ephemeral(site, mode=spec.mode, limits=spec.limits)


_insecure = False  # set once per process by the command line's --insecure


def allow_insecure(on: bool = True) -> None:
    """``--insecure``: let this process's endpoints reach the network without TLS or the ACL."""
    global _insecure
    _insecure = on


def refuse_open(spec: SecuritySpec, endpoints: Sequence[str], *, listening: bool) -> str | None:
    """Raise ConfigError when ``endpoints`` reach beyond this machine without TLS and the
    access control (and no ``--insecure``); the line to print on start when ``--insecure``."""
    tls = spec.on and spec.tls
    open_eps = [ep for ep in non_loopback(endpoints) if not (tls and ep.startswith(("tls/", "quic/")))]
    why = "without TLS"
    if not open_eps and tls and listening and not spec.acl:
        open_eps, why = [ep for ep in non_loopback(endpoints)], "without the access control (security.acl = false)"
    if not open_eps:
        return None
    if not _insecure:
        raise ConfigError("<command line>", "--listen" if listening else "--connect",
                          f"{', '.join(open_eps)} reaches the network {why}: anyone who reaches it can steer "
                          "the robots; set [security] mode = \"sign\", keys and tls = true (README: Several PCs, "
                          "secured), or pass --insecure on a network you trust")
    return f"INSECURE: {', '.join(open_eps)} reaches the network {why} (--insecure): anyone who reaches it can " \
           "steer this site's robots"


async def open_site_transport(site: Any, name: str, *, connect: Sequence[str] = (), listen: Sequence[str] = (),
                              **kw: Any) -> Any:
    """``Transport.open`` as the site file says: signed and over TLS when ``[security]`` asks,
    else plain; off loopback without TLS refused (``--insecure``: said on stderr).

    ``name`` is the session's identity (``jdist``, a node id, ``operator``)."""
    spec = site_security(site)
    note = refuse_open(spec, [*connect, *listen], listening=bool(listen))
    if note:
        print(note, file=sys.stderr, flush=True)
    security = kw.pop("security", None) or site_guard(site, spec)
    if security is None:
        return await Transport.open(site.prefix, connect=connect, listen=listen, **kw)
    _have_key(security, spec, name, site)
    extra = dict(kw.pop("extra", None) or {})
    if spec.tls:
        assert spec.keys is not None
        extra.update(zenoh_tls(spec.keys, acl=spec.acl, plan=security.plan, pcs=spec.pcs, routers=spec.routers,
                               listening=bool(listen)))
    return await security.open_transport(name, connect=connect, listen=listen, extra=extra, **kw)


def _have_key(security: SiteSecurity, spec: SecuritySpec, name: str, site: Any) -> None:
    """A wrong PC's keys: say which PC ``name`` belongs to and how to issue its keys."""
    if not name:
        return
    try:
        security.signer_for(name)
    except MessageRejected:
        here = ", ".join(sorted(security.signers)) or "?"
        pc = next((k for k, v in (spec.pcs or {}).items() if name in v), None)
        if name in ROLES + ("operator",):
            how = f"teop keys issue {name} --dir CA-DIR --role {name}"
            whose = f"keys with role {name}"
        else:
            pc = pc or name
            nodes = ",".join((spec.pcs or {}).get(pc, (name,)))
            how = f"teop keys issue {pc} --dir CA-DIR --nodes {nodes}"
            whose = f"{pc}'s keys"
        raise ConfigError(str(spec.keys), "", f"these are {here}'s keys, which do not cover {name}: use {whose} "
                                              f"(TEOP_KEYS=keys/{pc or name} or [security] keys), or issue them: "
                                              f"{how}") from None


def load_pc(directory: str | Path, plan: SitePlan, *, mode: str = "sign", limits: Limits = Limits()) -> SiteSecurity:
    """What one PC's key directory gives a process: the trust and its signer(s)."""
    d = Path(directory)
    meta_path = d / "site.json"
    try:
        meta = json.loads(meta_path.read_text())
        name, roles, nodes = str(meta["name"]), list(meta["roles"]), list(meta["nodes"])
    except (OSError, ValueError, KeyError, TypeError) as exc:
        raise ConfigError(str(meta_path), "", "missing or unreadable: is this a PC's directory "
                                              "made by `teop keys issue`?") from exc
    if mode == "hmac":
        if not (d / "site.secret").is_file():
            raise ConfigError(str(d / "site.secret"), "", f"missing: mode = \"hmac\" needs the site secret "
                                                          f"(teop keys issue {name} --dir CA-DIR --renew --hmac)")
        secret = bytes.fromhex(_read(d / "site.secret", "site secret").decode().strip())
        signer: Any = HmacSigner(name, plan.prefix, roles, nodes, secret)
        return SiteSecurity(plan, Trust(plan.prefix, secret=secret), {name: signer}, limits)
    ca_pub = _load_cert(d / "ca.crt").public_key().public_bytes(
        serialization.Encoding.PEM, serialization.PublicFormat.SubjectPublicKeyInfo)
    trust = Trust(plan.prefix, ca_public_pem=ca_pub, revoked=revoked_keys(d))
    cred = _credential(trust, d / "cred")
    key = _load_key(d / "sign.key", "signing key")
    if not isinstance(key, ed25519.Ed25519PrivateKey):
        raise ConfigError(str(d / "sign.key"), "", "not an Ed25519 key")
    return SiteSecurity(plan, trust, {name: EdSigner(cred, key)}, limits)


def _credential(trust: Trust, path: Path) -> Credential:
    try:
        return trust.credential(trust.alg, _read(path, "credential"))
    except MessageRejected as exc:
        raise ConfigError(str(path), "", exc.reason) from exc


def zenoh_tls(directory: str | Path, *, acl: bool = True, plan: SitePlan | None = None,
              pcs: Mapping[str, Iterable[str]] | None = None, routers: Sequence[str] = ("jdist",),
              listening: bool = True) -> dict[str, str]:
    """Zenoh config insertions (path -> JSON5) for TLS with mutual authentication, and, with
    ``acl`` and a plan, access control by certificate name: a listener's (the router's) by
    :func:`access_control`, a client's pinned to the ``routers``' certificate names."""
    d = Path(directory).resolve()
    tls = "transport/link/tls/"
    extra = {
        tls + "root_ca_certificate": json.dumps(str(d / "ca.crt")),
        tls + "listen_private_key": json.dumps(str(d / "tls.key")),
        tls + "listen_certificate": json.dumps(str(d / "tls.crt")),
        tls + "connect_private_key": json.dumps(str(d / "tls.key")),
        tls + "connect_certificate": json.dumps(str(d / "tls.crt")),
        tls + "enable_mtls": "true",
        # the router's certificate must name the address connected to (no PC's names localhost)
        tls + "verify_name_on_connect": "true",
    }
    if acl and plan is not None:
        gone = revoked_names(d)
        rules = (access_control(plan, pcs, routers=routers, revoked=gone) if listening
                 else router_pin(plan, [r for r in routers if r not in gone]))
        extra["access_control"] = json.dumps(rules)
    return extra


_ALL = ["put", "delete", "query", "reply", "declare_subscriber", "declare_queryable", "liveliness_token",
        "liveliness_query", "declare_liveliness_subscriber"]


def router_pin(plan: SitePlan, routers: Sequence[str]) -> dict[str, Any]:
    """A client's access control: it talks to routers whose certificate names ``routers``
    (J_Dist's), nothing else, so a PC's certificate listening as a router gets nothing."""
    rule = {"id": "router", "messages": _ALL, "flows": ["ingress", "egress"], "permission": "allow",
            "key_exprs": [f"{plan.prefix}/**"]}
    return {"enabled": True, "default_permission": "deny", "rules": [rule],
            "subjects": [{"id": "routers", "cert_common_names": list(routers)}],
            "policies": [{"rules": ["router"], "subjects": ["routers"]}]}


def node_keys(prefix: str, node: str) -> list[str]:
    """The exact keys a node's host declares (tokens, queryables) and replies on."""
    return [f"{prefix}/{k}" for k in wire.node_keys(node)]  # the rows protocol.ACCESS gives the node's host


def access_control(plan: SitePlan, names: Mapping[str, Iterable[str]] | None = None, *,
                   routers: Sequence[str] = ("jdist",), revoked: Iterable[str] = ()) -> dict[str, Any]:
    """Zenoh's access control for a site's router: a PC's certificate (CN = its PC's name, or
    the node id) may declare liveliness tokens and queryables, and reply, only on its own
    nodes' exact keys (:func:`node_keys`); the routers (J_Dist) hold the rest: ``alive/jdist``
    and J_Dist's queryables are theirs alone. A name on the deny list gets nothing.

    Router-side rules: they stop a session without the site's certificate from declaring a
    token, a queryable or a subscription of the site at all (TLS stops it connecting first)."""
    p = plan.prefix
    gone = set(revoked)
    node_rules = []
    kept = [r for r in routers if r not in gone]
    subjects: list[dict[str, Any]] = [{"id": "routers", "cert_common_names": kept}] if kept else []
    policies: list[dict[str, Any]] = [{"rules": ["all"], "subjects": ["routers"]}] if kept else []
    by_pc: dict[str, list[str]] = {str(k): list(v) for k, v in (names or {}).items()}
    for node in sorted(plan.neighbours):
        pc = next((k for k, v in by_pc.items() if node in v), node)
        if pc in gone or pc in kept:
            continue
        rid = f"node-{node}"
        # replies carry the served (exact) key: teop_hw.transport answers on its queryable's key
        node_rules.append({"id": rid, "messages": ["liveliness_token", "declare_queryable", "reply"],
                           "flows": ["ingress"], "permission": "allow", "key_exprs": node_keys(p, node)})
        if not any(s["id"] == pc for s in subjects):
            subjects.append({"id": pc, "cert_common_names": [pc]})
            policies.append({"rules": ["member", "hear"], "subjects": [pc]})
        policies.append({"rules": [rid], "subjects": [pc]})
    # What any member sends (its own declarations are the node rules), and all it may hear.
    member = {"id": "member", "messages": ["put", "delete", "query", "declare_subscriber", "liveliness_query",
                                           "declare_liveliness_subscriber"],
              "flows": ["ingress"], "permission": "allow", "key_exprs": [f"{p}/**"]}
    hear = {"id": "hear", "messages": _ALL, "flows": ["egress"], "permission": "allow", "key_exprs": [f"{p}/**"]}
    everything = dict(hear, id="all", flows=["ingress", "egress"])
    for name in ("operator", "world"):  # they send and hear; they declare nothing of their own
        if name not in gone and not any(s["id"] == name for s in subjects):
            subjects.append({"id": name, "cert_common_names": [name]})
            policies.append({"rules": ["member", "hear"], "subjects": [name]})
    return {"enabled": True, "default_permission": "deny", "rules": [everything, member, hear, *node_rules],
            "subjects": subjects, "policies": policies}


def non_loopback(endpoints: Iterable[str]) -> list[str]:
    """Endpoints that reach beyond this machine (a wildcard listen address does too)."""
    out = []
    for ep in endpoints:
        proto, _, addr = ep.partition("/")
        host = addr.rpartition(":")[0].strip("[]")
        if proto in ("unixsock-stream", "unixpipe", "vsock"):
            continue
        if host == "localhost":
            continue
        try:
            if ipaddress.ip_address(host).is_loopback:
                continue
        except ValueError:
            pass
        out.append(ep)
    return out


def non_loopback_without_tls(endpoints: Iterable[str]) -> list[str]:
    """Endpoints that reach beyond this machine over plain TCP/UDP."""
    return [ep for ep in non_loopback(endpoints) if not ep.startswith("tls/")]


def plain_note(endpoints: Iterable[str]) -> str | None:
    """The loud note for a site reachable from the network without TLS, or None."""
    open_eps = non_loopback_without_tls(endpoints)
    if not open_eps:
        return None
    return ("WARNING: " + ", ".join(open_eps) + " is reachable from the network without TLS: anyone who can "
            "reach it can steer this site's robots. Make keys (teop keys init/issue) and set [security] "
            "mode, keys and tls = true in the site file.")


# -- teop doctor --keys -----------------------------------------------------------------------------------------


def check_keys(directory: str | Path, mode: str | None = None) -> list[Any]:
    """Findings (teop_hw.findings.Finding) for a CA directory or a PC's: chain, expiry, key match,
    file modes, the deny list, and ``site.secret`` where ``mode`` (the site's, when known) needs it."""
    d = Path(directory)
    out: list[Finding] = []
    ca_path = d / "ca.crt"
    if not ca_path.is_file():
        return [Finding("FAIL", f"{ca_path} is missing", f"teop keys init {d} (or copy the PC's directory again)")]
    try:
        ca = _load_cert(ca_path)
    except ConfigError as exc:
        return [Finding("FAIL", str(exc), f"teop keys init {d}")]
    out += _expiry("site CA", ca_path, ca)
    ca_key_path = d / "ca.key"
    if ca_key_path.is_file():
        out += _mode(ca_key_path)
        try:
            if _public(_load_key(ca_key_path, "CA key")) != _public(ca):
                out.append(Finding("FAIL", f"{ca_key_path} does not match {ca_path}", f"teop keys init a new {d}"))
            else:
                out.append(Finding("ok", f"CA key matches {ca_path}"))
        except ConfigError as exc:
            out.append(Finding("FAIL", str(exc)))
    pcs = [d] if (d / "tls.crt").is_file() else sorted(p for p in d.iterdir() if (p / "tls.crt").is_file())
    if not pcs:
        out.append(Finding("warn", f"no PC keys under {d}", f"teop keys issue NAME --dir {d}"))
    try:
        deny = deny_list(d)
    except ConfigError as exc:
        out.append(Finding("FAIL", str(exc), "copy the CA directory's revoked file here again"))
        deny = {"revoked": []}
    gone = {str(e.get("pk")) for e in deny["revoked"]}
    if (d / DENY).is_file():
        out.append(Finding("ok", f"deny list {d / DENY}: {len(gone)} revoked keys, signed by the site CA"))
    for pc in pcs:
        out += _check_pc(pc, ca, gone)
        out += _secret(pc, mode)
    return out


def _secret(pc: Path, mode: str | None) -> list[Any]:
    """``site.secret`` lets its holder sign as anybody: only where mode = "hmac" needs it."""
    path = pc / "site.secret"
    if not path.is_file():
        if mode == "hmac":
            return [Finding("FAIL", f"{pc.name}: no {path}, and the site runs mode = \"hmac\"",
                            f"teop keys issue {pc.name} --dir CA-DIR --renew --hmac")]
        return []
    if mode == "hmac":
        return [*_mode(path), Finding("ok", f"{pc.name}: site.secret for mode = \"hmac\" (one trust domain: its "
                                            "holder can sign as any PC, J_Dist included)")]
    return [*_mode(path), Finding("FAIL" if mode == "sign" else "warn",
                                  f"{pc.name}: holds {path}, which signs as anybody (J_Dist included) in mode "
                                  "\"hmac\"; a signed site does not need it", f"rm {path}")]


def _public(obj: Any) -> bytes:
    key = obj.public_key()
    return key.public_bytes(serialization.Encoding.PEM, serialization.PublicFormat.SubjectPublicKeyInfo)


def _expiry(what: str, path: Path, cert: x509.Certificate) -> list[Any]:
    left = (cert.not_valid_after_utc - _now()).total_seconds() / 86400
    if left < 0:
        return [Finding("FAIL", f"{what} {path} expired {-left:.0f} days ago", "issue it again (teop keys issue)")]
    if left < WARN_DAYS:
        return [Finding("warn", f"{what} {path} expires in {left:.0f} days", "issue it again soon (teop keys issue)")]
    return [Finding("ok", f"{what} {path} valid for {left:.0f} more days")]


def _mode(path: Path) -> list[Any]:
    if path.stat().st_mode & 0o077:
        return [Finding("FAIL", f"{path} is readable by other users", f"chmod 600 {path}")]
    return []


def _check_pc(pc: Path, ca: x509.Certificate, revoked: set[str] | None = None) -> list[Any]:
    out: list[Finding] = []
    name = pc.name
    fix = f"teop keys issue {name} --dir {pc.parent}"
    try:
        cert = _load_cert(pc / "tls.crt")
        ca_pub = ca.public_key()
        assert isinstance(ca_pub, ec.EllipticCurvePublicKey)
        try:
            ca_pub.verify(cert.signature, cert.tbs_certificate_bytes, ec.ECDSA(hashes.SHA256()))
        except InvalidSignature:
            out.append(Finding("FAIL", f"{pc / 'tls.crt'} was not issued by this site's CA", fix))
        else:
            cn = cert.subject.get_attributes_for_oid(NameOID.COMMON_NAME)
            cn_text = str(cn[0].value) if cn and isinstance(cn[0].value, str) else "?"
            out.append(Finding("ok", f"{name}: certificate CN={cn_text} chains to the site CA"))
        out += _expiry(f"{name}: certificate", pc / "tls.crt", cert)
        for key_file in ("tls.key", "sign.key"):
            if (pc / key_file).is_file():
                out += _mode(pc / key_file)
        if _public(_load_key(pc / "tls.key", "TLS key")) != _public(cert):
            out.append(Finding("FAIL", f"{name}: tls.key does not match tls.crt", fix))
        else:
            out.append(Finding("ok", f"{name}: TLS key matches its certificate"))
        ca_pem = ca.public_key().public_bytes(serialization.Encoding.PEM,
                                              serialization.PublicFormat.SubjectPublicKeyInfo)
        meta = json.loads((pc / "site.json").read_text())
        trust = Trust(str(meta["prefix"]), ca_public_pem=ca_pem)
        cred = _credential(trust, pc / "cred")
        sign_key = _load_key(pc / "sign.key", "signing key")
        pub = sign_key.public_key().public_bytes(serialization.Encoding.Raw, serialization.PublicFormat.Raw)
        if pub != cred.public_key:
            out.append(Finding("FAIL", f"{name}: sign.key does not match its credential", fix))
        elif cred.public_key.hex() in (revoked or set()):
            out.append(Finding("FAIL", f"{name}: its keys are on the site's deny list (revoked)",
                               f"teop keys issue {name} --dir CA-DIR --replace, and copy the new directory"))
        else:
            out.append(Finding("ok", f"{name}: signing key matches its credential ({cred.label()}, "
                                     f"nodes {', '.join(sorted(cred.nodes)) or '-'}, site {cred.site})"))
    except (ConfigError, OSError, ValueError, KeyError) as exc:
        out.append(Finding("FAIL", f"{name}: {exc}", fix))
    return out


# -- CLI ----------------------------------------------------------------------------------------------------------


def add_parser(sub: Any) -> None:
    """``teop keys init|issue|revoke``: the registration cli.py calls."""
    p = sub.add_parser("keys", help="make the site CA and the per-PC certificates and signing keys")
    ks = p.add_subparsers(dest="keys_cmd", required=True)
    pi = ks.add_parser("init", help="make a site CA (and the distributor's keys) in DIR")
    pi.add_argument("dir")
    g = pi.add_mutually_exclusive_group(required=True)
    g.add_argument("--site", help="the site file (its prefix binds the keys to the site)")
    g.add_argument("--prefix", help="the site's key prefix (instead of --site)")
    pi.add_argument("--host", action="append", default=[],
                    help="an address or DNS name J_Dist's PC is reached on (hosts check its certificate names it)")
    pi.add_argument("--days", type=float, default=CA_DAYS, help=f"the CA's lifetime (default {CA_DAYS:g} days)")
    pi.add_argument("--hmac", action="store_true", help="give J_Dist's directory site.secret too (mode = \"hmac\")")
    pp = ks.add_parser("issue", help="issue a PC's certificate, signing key and credential")
    pp.add_argument("name", help="the PC's name (its certificate's CN); a host PC hosts node NAME by default")
    pp.add_argument("--dir", required=True, help="the CA directory (teop keys init)")
    pp.add_argument("--role", action="append", choices=ROLES, help="repeat for several (default host)")
    pp.add_argument("--nodes", default="", help="comma-separated nodes this PC hosts (default: NAME)")
    pp.add_argument("--host", action="append", default=[], help="an address or DNS name of the PC (SAN)")
    pp.add_argument("--days", type=float, default=DAYS, help=f"lifetime (default {DAYS:g} days; renew with --renew)")
    how = pp.add_mutually_exclusive_group()
    how.add_argument("--renew", action="store_true", help="fresh keys for a PC issued before, same roles and nodes")
    how.add_argument("--replace", action="store_true", help="issue again and revoke the old keys (a stolen copy)")
    pp.add_argument("--hmac", action="store_true",
                    help="also copy site.secret (mode = \"hmac\" only: its holder can sign as anybody, J_Dist too)")
    pr = ks.add_parser("revoke", help="put a PC's keys on the site's signed deny list (DIR/revoked)")
    pr.add_argument("name")
    pr.add_argument("--dir", required=True, help="the CA directory (teop keys init)")


def _use(pc: Path) -> str:
    """How a PC loads its keys: the same words as the README's recipe."""
    return (f"copy {pc} to the PC named {pc.name}, and there start teop with TEOP_KEYS=<that directory> "
            f"(or set [security] keys = \"<that directory>\" in its site file)")


def main(args: argparse.Namespace, out: TextIO = sys.stdout) -> int:
    if args.keys_cmd == "revoke":
        deny = revoke(args.dir, args.name)
        print(f"{args.name} revoked in {deny}: copy it into every PC's key directory (beside ca.crt) and "
              "restart their teop (a new `teop keys issue` directory carries it too)", file=out)
        return 0
    if not 0 < args.days <= 36500:
        raise ConfigError("<command line>", "--days", "must be a number of days from 0 to 36500")
    if args.keys_cmd == "init":
        prefix = args.prefix
        if args.site:
            prefix = load_site(args.site).prefix
        d = init(args.dir, prefix, days=args.days, hosts=args.host, hmac=args.hmac)
        print(f"site CA for {prefix} in {d} (keep {d / 'ca.key'} on this PC only); distributor keys in "
              f"{d / 'jdist'}: {_use(d / 'jdist')}", file=out)
        return 0
    nodes = [n for n in args.nodes.split(",") if n]
    pc = issue(args.dir, args.name, roles=args.role or ["host"], nodes=nodes, hosts=args.host, days=args.days,
               replace=args.replace, renew=args.renew, hmac=args.hmac)
    said = " (the old keys are on the deny list: copy " + str(Path(args.dir) / DENY) + " to every PC)" \
        if args.replace else ""
    print(f"keys for {args.name} in {pc}, valid {args.days:g} days (renew: teop keys issue {args.name} --dir "
          f"{args.dir} --renew){said}: {_use(pc)}", file=out)
    return 0


__all__ = ["SecuritySpec", "embedded_security", "open_site_transport", "site_guard", "site_security", "access_control",
           "allow_insecure", "check_keys", "deny_list", "init", "issue", "load_pc", "parse_security", "plain_note",
           "refuse_open", "revoke", "router_pin", "zenoh_tls"]
