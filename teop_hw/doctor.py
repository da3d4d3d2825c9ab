"""``teop doctor``: what a lab PC needs to run a robot, checked, with how to fix each.

Checks the driver libraries, the Bluetooth adapter and rfcomm bindings, USB access to a
LEGO NXT (vendor 0x0694, product 0x0002; udev rule ``configs/99-lego-nxt.rules``),
permission on serial ports, that the ``teop host`` systemd unit is installed, and, given
a site or endpoints, that each robot's device exists and the distributor's Zenoh endpoint
answers (a ``tls/`` one: the handshake a host makes, with this PC's certificate), and the
site's keys (``teop keys``: chain, expiry, key match, deny list, ``site.secret``; ``--keys DIR``
or ``TEOP_KEYS``), with
a warning when a non-loopback endpoint runs without TLS, and the free space on the disks
of J_Dist's ``--events`` and ``--state`` files. Each finding is one line: ``ok``, ``warn``
or ``FAIL`` and, unless ok, the fix.
Exit status 0 when nothing failed.
"""

from __future__ import annotations

import argparse
import asyncio
import grp
import importlib.util
import os
import shutil
import socket
import ssl
import sys
from pathlib import Path
from typing import Any, Callable, Iterable, TextIO

from drivers import nxt_rfcomm

from .config import load_site
from .findings import Finding
from .keys import KEYS_ENV, check_keys, plain_note, site_security

LEGO_VENDOR, NXT_PRODUCT = "0694", "0002"
RULES = "99-lego-nxt.rules"
UNIT = "teop-host@.service"
LOW_FREE_B = 100 * 2**20  # a busy site writes ~10 MB of event log a day: warn below 100 MB
NO_FREE_B = 2**20  # below 1 MB the site stalls within minutes
LIBRARIES = {"nxt": ("nxt", "nxt-python", "nxt"), "ble": ("bleak", "bleak", "ble"),
             "serial": ("serial", "pyserial", "")}


class Doctor:
    """The checks, against a file system root (tests point it at a fake one)."""

    def __init__(self, *, sys_root: str | Path = "/sys", dev_root: str | Path = "/dev",
                 etc_root: str | Path = "/etc") -> None:
        self.sys, self.dev, self.etc = Path(sys_root), Path(dev_root), Path(etc_root)

    def libraries(self, drivers: Iterable[str]) -> list[Finding]:
        out = []
        for name in sorted(set(drivers)):
            if name not in LIBRARIES:
                continue
            module, package, extra = LIBRARIES[name]
            if importlib.util.find_spec(module) is None:
                how = f"pip install 'teop-hw[{extra}]'" if extra else f"pip install {package}"
                out.append(Finding("FAIL", f"the {name} driver needs {package}, which is not installed", how))
            else:
                out.append(Finding("ok", f"{package} is installed (the {name} driver)"))
        return out

    def bluetooth(self) -> list[Finding]:
        adapters = sorted(p.name for p in (self.sys / "class" / "bluetooth").glob("hci*"))
        if not adapters:
            return [Finding("warn", "no Bluetooth adapter (needed for NXT over Bluetooth and for BLE robots)",
                            "plug in a USB Bluetooth dongle; check `rfkill list` and `systemctl status bluetooth`")]
        out = [Finding("ok", f"Bluetooth adapter {', '.join(adapters)}")]
        bound = sorted(p.name for p in self.dev.glob("rfcomm*"))
        if bound:
            shown = [f"{b} ({a})" if (a := _read(self.sys / "class" / "tty" / b / "address")) else b for b in bound]
            out.append(Finding("ok", f"rfcomm bound: {', '.join(shown)}"))
            wants = self.etc / "systemd" / "system" / "multi-user.target.wants"
            if not any(wants.glob("teop-rfcomm@*.service")):
                out.append(Finding("warn", "the rfcomm binding is not made at boot (BlueZ 5 no longer reads rfcomm.conf)",
                                   "sudo cp configs/teop-rfcomm@.service /etc/systemd/system/; echo "
                                   "NXT_ADDRESS=00:16:53:XX:XX:XX | sudo tee /etc/teop/rfcomm-0.env; "
                                   "sudo systemctl enable --now teop-rfcomm@0"))
        else:
            out.append(Finding("warn", "no rfcomm binding (the NXT's Bluetooth serial port)",
                               "pair the brick (bluetoothctl: pair 00:16:53:XX:XX:XX, PIN 1234), then "
                               "`sudo rfcomm bind 0 00:16:53:XX:XX:XX` gives /dev/rfcomm0"))
        return out

    which: Callable[[str], str | None] = staticmethod(shutil.which)
    rfcomm_unavailable: Callable[[], str | None] = staticmethod(nxt_rfcomm.unavailable)

    def bluetooth_backend(self, needed: bool) -> list[Finding]:
        """The NXT over a direct RFCOMM socket (``backend = "bluetooth"``, no PyBluez) and the
        ``rfcomm`` tool the devfile backend's binding is made with."""
        out = []
        why = self.rfcomm_unavailable()
        if why is None:
            out.append(Finding("ok", "RFCOMM sockets work (backend = \"bluetooth\" needs no PyBluez)"))
        else:
            out.append(Finding("FAIL" if needed else "warn", f"backend = \"bluetooth\" cannot work: {why}",
                               "use backend = \"devfile\" with device = \"/dev/rfcomm0\" (README: Real robots, "
                               "step 3), or run teop on a python3 built with Bluetooth (Debian's, Fedora's)"))
        if self.which("rfcomm") is None:
            out.append(Finding("warn", "the rfcomm tool is not installed (it binds /dev/rfcommN to a brick)",
                               "Debian/Ubuntu: sudo apt install bluez; Fedora: sudo dnf install bluez-deprecated; "
                               "Arch: bluez-deprecated-tools"))
        return out

    def nxt_usb(self) -> list[Finding]:
        out = []
        for dev in sorted((self.sys / "bus" / "usb" / "devices").glob("*")):
            try:
                vendor = (dev / "idVendor").read_text().strip()
                product = (dev / "idProduct").read_text().strip()
            except OSError:
                continue
            if vendor != LEGO_VENDOR or product != NXT_PRODUCT:
                continue
            bus = int((dev / "busnum").read_text())
            num = int((dev / "devnum").read_text())
            node = self.dev / "bus" / "usb" / f"{bus:03d}" / f"{num:03d}"
            if os.access(node, os.R_OK | os.W_OK):
                out.append(Finding("ok", f"LEGO NXT on USB at {node}, accessible"))
            else:
                out.append(Finding("FAIL", f"LEGO NXT on USB at {node}, but this user may not open it",
                                   f"sudo cp configs/{RULES} /etc/udev/rules.d/ && sudo udevadm control --reload"
                                   " && sudo udevadm trigger (then replug the brick)"))
        if not out and not (self.etc / "udev" / "rules.d" / RULES).exists():
            out.append(Finding("warn", "no NXT on USB, and its udev rule is not installed",
                               f"sudo cp configs/{RULES} /etc/udev/rules.d/ && sudo udevadm control --reload"))
        return out

    def serial_ports(self, extra: Iterable[str] = ()) -> list[Finding]:
        ports = sorted({*map(str, self.dev.glob("ttyACM*")), *map(str, self.dev.glob("ttyUSB*")),
                        *map(str, self.dev.glob("rfcomm*")), *extra})
        out = []
        for port in ports:
            path = Path(port)
            if not path.exists():
                out.append(Finding("FAIL", f"{port} does not exist",
                                   "plug the robot in (USB) or bind it (`sudo rfcomm bind N ADDRESS`); "
                                   "`ls /dev/ttyACM* /dev/ttyUSB* /dev/rfcomm*` lists what is there"))
            elif os.access(path, os.R_OK | os.W_OK):
                out.append(Finding("ok", f"{port} is readable and writable"))
            else:
                group = _group_of(path)
                out.append(Finding("FAIL", f"{port} is not readable and writable by this user",
                                   f"sudo usermod -aG {group} $USER, then log out and in again"))
        return out

    def unit(self) -> list[Finding]:
        if (self.etc / "systemd" / "system" / UNIT).exists():
            return [Finding("ok", f"systemd unit {UNIT} is installed")]
        return [Finding("warn", f"systemd unit {UNIT} is not installed (teop host will not start at boot)",
                        f"sudo cp configs/{UNIT} /etc/systemd/system/ && sudo systemctl daemon-reload && "
                        "sudo systemctl enable --now teop-host@R1 (your robot's node id)")]


def _read(path: Path) -> str:
    try:
        return path.read_text().strip().upper()
    except OSError:
        return ""


def _group_of(path: Path) -> str:
    try:
        return grp.getgrgid(path.stat().st_gid).gr_name
    except (KeyError, OSError):
        return "dialout"


def _mount_of(path: Path) -> Path:
    p = path
    while not os.path.ismount(p) and p.parent != p:
        p = p.parent
    return p


def _size(n: float) -> str:
    for unit in ("B", "KB", "MB", "GB"):
        if n < 1024 or unit == "GB":
            return f"{n:.0f} {unit}" if unit == "B" else f"{n:.1f} {unit}"
        n /= 1024
    return f"{n:.1f} TB"


def free_space(files: dict[str, Path]) -> list[Finding]:
    """The free space on the disk of each file J_Dist keeps (``{"--events": path, ...}``):
    a full disk stalls the site until there is room (nothing is lost, nothing new accepted)."""
    out = []
    for flag, path in files.items():
        path = Path(os.path.abspath(path))
        where = next((p for p in (path, *path.parents) if p.exists()), Path("/"))
        if where == path and path.is_dir():
            out.append(Finding("FAIL", f"{flag} {path} is a directory", f"give a file name: {flag} {path}/NAME"))
            continue
        folder = where if where.is_dir() else where.parent
        disk = _mount_of(folder)
        try:
            st = os.statvfs(folder)
        except OSError as exc:
            out.append(Finding("FAIL", f"{flag} {path}: cannot look at its disk ({exc.strerror or exc})"))
            continue
        free = st.f_bavail * st.f_frsize
        total = st.f_blocks * st.f_frsize
        said = f"{flag} {path}: {_size(free)} free of {_size(total)} on {disk}"
        if not os.access(folder, os.W_OK) or (where == path and not os.access(path, os.W_OK)):
            out.append(Finding("FAIL", f"{said}, but this user may not write there",
                               f"choose a writable place for {flag}, or give this user the right to write {folder}"))
        elif free < NO_FREE_B:
            out.append(Finding("FAIL", f"{said}: the site will stall within minutes",
                               f"free space on {disk} (old event logs: gzip them), or put {flag} on a larger disk"))
        elif free < LOW_FREE_B:
            out.append(Finding("warn", f"{said}: low (a busy site writes ~10 MB of event log a day)",
                               f"free space on {disk}, or put {flag} on a larger disk; a full disk stalls "
                               "the site until there is room"))
        else:
            out.append(Finding("ok", said))
    return out


def zenoh_reachable(endpoints: Iterable[str], timeout_s: float = 2.0, keys: Path | None = None) -> list[Finding]:
    """A TCP connection to each ``tcp/HOST:PORT`` endpoint (where the distributor listens); a
    TLS handshake with this PC's certificate (``keys``) to each ``tls/HOST:PORT``."""
    out = []
    for ep in endpoints:
        proto, _, addr = ep.partition("/")
        host, _, port = addr.rpartition(":")
        if proto == "tls" and host and port.isdigit():
            out.append(tls_reachable(ep, host.strip("[]"), int(port), keys, timeout_s))
            continue
        if proto != "tcp" or not host or not port.isdigit():
            out.append(Finding("warn", f"{ep}: only tcp/HOST:PORT and tls/HOST:PORT endpoints are checked"))
            continue
        try:
            with socket.create_connection((host.strip("[]"), int(port)), timeout=timeout_s):
                pass
        except OSError as exc:
            out.append(Finding("FAIL", f"Zenoh endpoint {ep} does not answer ({exc.strerror or exc})",
                               "start the distributor there (teop jdist SITE.toml --listen "
                               f"{ep}); check the address and that the firewall lets TCP {port} in"))
        else:
            out.append(Finding("ok", f"Zenoh endpoint {ep} answers"))
    return out


def tls_reachable(ep: str, host: str, port: int, keys: Path | None, timeout_s: float) -> Finding:
    """The handshake a host makes (teop_hw.keys.zenoh_tls): this PC's certificate, the site CA,
    the router's certificate naming the address; the router's name said."""
    if keys is None:
        return Finding("FAIL", f"{ep}: a TLS endpoint is checked with this PC's keys",
                       "give --keys DIR (this PC's key directory) or --site SITE.toml with [security] keys")
    ctx = ssl.SSLContext(ssl.PROTOCOL_TLS_CLIENT)
    ctx.minimum_version = ssl.TLSVersion.TLSv1_3  # what Zenoh's rustls speaks
    try:
        ctx.load_verify_locations(str(keys / "ca.crt"))
        ctx.load_cert_chain(str(keys / "tls.crt"), str(keys / "tls.key"))
    except (OSError, ssl.SSLError) as exc:
        return Finding("FAIL", f"{ep}: cannot load this PC's certificate from {keys} ({exc})",
                       f"teop doctor --keys {keys}")
    try:
        with socket.create_connection((host, port), timeout=timeout_s) as raw, \
                ctx.wrap_socket(raw, server_hostname=host) as tls:
            cert = tls.getpeercert() or {}
    except ssl.SSLCertVerificationError as exc:
        return Finding("FAIL", f"Zenoh TLS endpoint {ep}: its certificate is refused ({exc.verify_message})",
                       f"a router of this site listens there? its certificate must name {host} "
                       f"(teop keys issue jdist --dir CA-DIR --renew --host {host})")
    except (OSError, ssl.SSLError) as exc:
        return Finding("FAIL", f"Zenoh TLS endpoint {ep} does not answer a TLS handshake "
                               f"({getattr(exc, 'strerror', None) or exc})",
                       f"start the distributor there (teop jdist SITE.toml --listen {ep}); check the address, "
                       f"the firewall (TCP {port}) and that this PC's keys are of the same site")
    subject: Any = cert.get("subject", ())
    cn = next((str(v) for rdn in subject for k, v in rdn if k == "commonName"), "?")
    return Finding("ok", f"Zenoh TLS endpoint {ep} answers as {cn}, certified by the site CA in {keys}")


def keys_of(args: argparse.Namespace, site: Any) -> Path | None:
    """This PC's key directory: ``--keys``, else the site's (``[security] keys`` or TEOP_KEYS), else TEOP_KEYS."""
    spec = site_security(site) if site is not None else None
    if getattr(args, "keys", None):
        return Path(args.keys)
    if spec is not None and spec.on:
        return spec.keys
    here = os.environ.get(KEYS_ENV)
    return Path(here).expanduser() if here else None


def _keys(args: argparse.Namespace, site: Any, endpoints: list[str]) -> list[Finding]:
    """The site's keys (``[security] keys``, TEOP_KEYS or ``--keys DIR``), and a loud note for plain TCP."""
    out: list[Finding] = []
    spec = site_security(site) if site is not None else None
    keys_dir = keys_of(args, site)
    if keys_dir is not None:
        out += check_keys(keys_dir, spec.mode if spec is not None and spec.on else None)
    if spec is not None and not spec.tls:
        note = plain_note(endpoints)
        if note:
            out.append(Finding("warn", note, "teop keys init DIR --site SITE.toml; teop keys issue NAME --dir DIR; "
                                             "[security] mode = \"sign\", keys = \"DIR/NAME\", tls = true"))
    return out


def _site_devices(site: Any, nodes: list[str]) -> tuple[list[str], list[str], list[Finding]]:
    drivers, devices, out = [], [], []
    for n in site.robot_nodes:
        if nodes and n.id not in nodes:
            continue
        drivers.append(n.robot.driver)
        options = n.robot.options
        if options.get("emulate"):
            out.append(Finding("ok", f"robot {n.id}: emulated ({n.robot.driver}), needs no device"))
        elif isinstance(options.get("device"), str):
            devices.append(options["device"])
    return drivers, devices, out


async def doctor(args: argparse.Namespace, out: TextIO = sys.stdout, d: Doctor | None = None) -> int:
    d = d or Doctor()
    findings: list[Finding] = []
    drivers: list[str] = ["nxt", "serial", "ble"]
    devices: list[str] = []
    site: Any = None
    endpoints = list(args.connect)
    if args.site:
        site = load_site(args.site)
        drivers, devices, found = _site_devices(site, args.node)
        findings += found
        endpoints += list(getattr(site, "endpoints", ()) or ())
    findings += d.libraries(drivers)
    findings += d.bluetooth()
    findings += d.bluetooth_backend(needed=site is not None and any(
        n.robot.options.get("backend") == "bluetooth" and not n.robot.options.get("emulate")
        for n in site.robot_nodes if n.robot is not None and (not args.node or n.id in args.node)))
    findings += d.nxt_usb()
    findings += d.serial_ports(devices)
    findings += d.unit()
    findings += await asyncio.to_thread(zenoh_reachable, endpoints, 2.0, keys_of(args, site))
    findings += _keys(args, site if args.site else None, endpoints)
    kept = {flag: getattr(args, attr) for flag, attr in (("--events", "events"), ("--state", "state"))
            if getattr(args, attr, None)}
    findings += free_space(kept)
    for f in findings:
        print(f.line(), file=out)
    failed = sum(1 for f in findings if f.status == "FAIL")
    warned = sum(1 for f in findings if f.status == "warn")
    print(f"{failed} failed, {warned} warnings, {len(findings) - failed - warned} ok", file=out)
    return 1 if failed else 0
