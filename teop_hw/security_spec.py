"""The ``[security]`` table of a site file, validated (:func:`parse_security`).

Apart from ``teop_hw.keys`` (which loads the keys it names) so that the site loader can check
the table without importing the key tools, which themselves read site files.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any, Mapping

from .errors import ConfigError
from .security import Limits

MODES = ("off", "sign", "hmac")


@dataclass(frozen=True)
class SecuritySpec:
    """The ``[security]`` table of a site file."""

    mode: str = "off"
    keys: Path | None = None
    tls: bool = False
    acl: bool = True
    limits: Limits = Limits()
    pcs: Mapping[str, tuple[str, ...]] | None = None
    """PC name -> the nodes it hosts, for the access control (default: each PC is named after its node)."""
    routers: tuple[str, ...] = ("jdist",)
    """Certificate names a client accepts as its router, and that route for the others."""

    @property
    def on(self) -> bool:
        return self.mode != "off"


LIMIT_FIELDS = {"max_payload": int, "max_depth": int, "skew_s": float, "rate_per_s": float, "burst": float,
                 "fresh_per_s": float, "fresh_burst": float, "signer_windows": int, "start_grace_s": float}


def parse_security(table: Any, file: str, base: Path | None = None) -> SecuritySpec:
    """Validate a ``[security]`` table; ConfigError names the field."""
    if not isinstance(table, Mapping):
        raise ConfigError(file, "security", "must be a table")
    known = {"mode", "keys", "tls", "acl", "pcs", "routers", *LIMIT_FIELDS}
    for k in table:
        if k not in known:
            raise ConfigError(file, f"security.{k}", f"unknown field (known: {', '.join(sorted(known))})")
    mode = table.get("mode", "sign" if "keys" in table else "off")
    if mode not in MODES:
        raise ConfigError(file, "security.mode", f"must be one of {', '.join(MODES)}, not {str(mode)[:40]!r}")
    keys = table.get("keys")
    if keys is not None and not isinstance(keys, str):
        raise ConfigError(file, "security.keys", "must be a path (a string)")
    if mode != "off" and not keys:
        raise ConfigError(file, "security.keys", f"mode {mode!r} needs this PC's key directory (teop keys issue)")
    for flag in ("tls", "acl"):
        if not isinstance(table.get(flag, False), bool):
            raise ConfigError(file, f"security.{flag}", "must be true or false")
    limits: dict[str, Any] = {}
    for k, kind in LIMIT_FIELDS.items():
        if k in table:
            v = table[k]
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not v > 0 or v > 1e9:
                raise ConfigError(file, f"security.{k}", "must be a positive number")
            limits[k] = kind(v)
    pcs = table.get("pcs")
    if pcs is not None and (not isinstance(pcs, Mapping) or not all(
            isinstance(v, list) and all(isinstance(n, str) for n in v) for v in pcs.values())):
        raise ConfigError(file, "security.pcs", "must map PC names to lists of node ids")
    routers = table.get("routers", ["jdist"])
    if not isinstance(routers, list) or not routers or not all(isinstance(n, str) and n for n in routers):
        raise ConfigError(file, "security.routers", "must be a list of certificate names (e.g. [\"jdist\"])")
    path = Path(keys).expanduser() if keys else None
    if path is not None and not path.is_absolute() and base is not None:
        path = base / path
    tls = bool(table.get("tls", False))
    if tls and mode == "off":
        raise ConfigError(file, "security.tls", "TLS needs this PC's keys: set security.keys")
    return SecuritySpec(mode, path, tls, bool(table.get("acl", True)), Limits(**limits),
                        {str(k): tuple(v) for k, v in pcs.items()} if pcs else None, tuple(routers))
