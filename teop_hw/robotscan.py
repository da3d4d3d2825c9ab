"""``teop robot scan``: the robots this PC could drive, and the site option that picks each.

Four sources, each on its own and each saying why it found nothing when it cannot look:

* rfcomm bindings (``/dev/rfcommN``, the NXT's Bluetooth serial port) with the address and
  channel the kernel keeps in ``/sys/class/tty/rfcommN``;
* LEGO NXT bricks on USB (vendor 0x0694, product 0x0002; the USB serial number is the
  brick's Bluetooth address);
* serial ports by id (``/dev/serial/by-id``: the name stays when ``/dev/ttyACM0`` renumbers
  after an unplug), and any ttyACM / ttyUSB port udev gave no id;
* BLE peripherals advertising the Nordic UART Service (bleak; needs BlueZ and an adapter).

``--probe`` also opens each rfcomm binding as an NXT and each serial port as a
line-protocol robot and prints the name it answers with (a brick that is off or out of
range says so). Nothing is written; the lines are for the site file.
"""

from __future__ import annotations

import argparse
import asyncio
import os
import sys
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, TextIO

from drivers import make_driver

try:  # bleak is the [ble] extra: without it the BLE source says so and the others still look
    from bleak import BleakScanner
    from bleak.exc import BleakError

    from drivers.ble_robot import NUS_SERVICE
except ImportError:
    BleakScanner = None  # type: ignore[assignment,misc]
    BleakError = OSError  # type: ignore[assignment,misc]
    NUS_SERVICE = "6e400001-b5a3-f393-e0a9-e50e24dcca9e"

from .doctor import LEGO_VENDOR, NXT_PRODUCT
from .errors import DriverError

PROBE_TIMEOUT_S = 1.0


@dataclass
class Found:
    source: str  # "rfcomm", "usb", "serial", "ble"
    where: str
    detail: str
    option: str
    probe: dict[str, Any] = field(default_factory=dict)

    def line(self) -> str:
        return f"  {self.where}  {self.detail}".rstrip() + f"\n      {self.option}"


class Scanner:
    """The sources, against a file system root (tests point it at a fake one)."""

    def __init__(self, *, sys_root: str | Path = "/sys", dev_root: str | Path = "/dev") -> None:
        self.sys, self.dev = Path(sys_root), Path(dev_root)

    def rfcomm(self) -> tuple[list[Found], str]:
        found = []
        for dev in sorted(self.dev.glob("rfcomm[0-9]*"), key=lambda p: (len(p.name), p.name)):
            attrs = self.sys / "class" / "tty" / dev.name
            address = _read(attrs / "address") or "address unknown"
            channel = _read(attrs / "channel")
            detail = address.upper() + (f" channel {channel}" if channel else "")
            found.append(Found("rfcomm", str(dev), detail,
                               f'driver = "nxt", options = {{ backend = "devfile", device = "{dev}" }}'))
        why = "" if found else ("none bound (pair the brick, then `sudo rfcomm bind N ADDRESS`, "
                                "or the teop-rfcomm@ unit: README, Real robots)")
        return found, why

    def usb_bricks(self) -> tuple[list[Found], str]:
        root = self.sys / "bus" / "usb" / "devices"
        if not root.is_dir():
            return [], f"cannot look ({root} is not there)"
        found = []
        for dev in sorted(root.glob("*")):
            if _read(dev / "idVendor") != LEGO_VENDOR or _read(dev / "idProduct") != NXT_PRODUCT:
                continue
            bus, num, serial = _read(dev / "busnum"), _read(dev / "devnum"), _read(dev / "serial")
            node = self.dev / "bus" / "usb" / f"{int(bus or 0):03d}" / f"{int(num or 0):03d}"
            access = "accessible" if os.access(node, os.R_OK | os.W_OK) else \
                "NOT accessible to this user (configs/99-lego-nxt.rules)"
            address = ":".join(serial[i:i + 2] for i in range(0, 12, 2)) if len(serial) == 12 else serial
            found.append(Found("usb", str(node), f"LEGO NXT {address} {access}".replace("  ", " "),
                               'driver = "nxt", options = { backend = "usb"'
                               + (f', host = "{address}"' if address else "") + " }"))
        return found, "" if found else "no NXT brick on USB"

    def serial_ports(self) -> tuple[list[Found], str]:
        found = []
        seen: set[str] = set()
        by_id = self.dev / "serial" / "by-id"
        for link in sorted(by_id.glob("*")) if by_id.is_dir() else []:
            real = os.path.realpath(link)
            seen.add(real)
            found.append(Found("serial", str(link), f"-> {real}",
                               f'driver = "serial", options = {{ device = "{link}" }}'))
        for dev in sorted([*self.dev.glob("ttyACM[0-9]*"), *self.dev.glob("ttyUSB[0-9]*")]):
            if os.path.realpath(dev) in seen:
                continue
            found.append(Found("serial", str(dev), "(no /dev/serial/by-id name: it may renumber after an unplug)",
                               f'driver = "serial", options = {{ device = "{dev}" }}'))
        return found, "" if found else "no USB serial port (ttyACM, ttyUSB)"

    async def ble(self, seconds: float, backend: Any = None) -> tuple[list[Found], str]:
        if BleakScanner is None:
            return [], "cannot scan: bleak is not installed (pip install 'teop-hw[ble]')"
        kwargs = {"backend": backend} if backend is not None else {}
        try:
            seen = await BleakScanner.discover(timeout=seconds, service_uuids=[NUS_SERVICE], return_adv=True,
                                               **kwargs)
        except (BleakError, OSError, asyncio.TimeoutError) as exc:
            reason = str(exc) or type(exc).__name__
            if isinstance(exc, FileNotFoundError):
                reason = "no BlueZ (its D-Bus socket is not there: is bluetoothd running?)"
            return [], f"cannot scan: {reason}"
        found = []
        for device, adv in sorted(seen.values(), key=lambda da: da[0].address):
            if NUS_SERVICE not in [u.lower() for u in adv.service_uuids]:
                continue
            name = adv.local_name or device.name or "(no name)"
            found.append(Found("ble", device.address, f"{name}  {adv.rssi} dBm",
                               f'driver = "ble", options = {{ address = "{device.address}" }}'))
        return found, "" if found else f"no Nordic UART Service advertiser heard in {seconds:g} s"


def _read(path: Path) -> str:
    try:
        return path.read_text().strip()
    except OSError:
        return ""


async def _probe(f: Found) -> None:
    """Open the device as the robot it should be and note what answers."""
    if f.source == "rfcomm":
        driver = make_driver("nxt", "scan", {"device": f.where, "call_timeout_s": PROBE_TIMEOUT_S})
    elif f.source == "serial":
        driver = make_driver("serial", "scan", {"device": f.where, "call_timeout_s": PROBE_TIMEOUT_S,
                                                "reset_wait_s": 2.0})
    else:
        return
    try:
        await driver.connect()
    except DriverError as exc:
        f.probe = {"error": exc.reason.removeprefix("cannot connect: ")}
        return
    try:
        info = await driver.info()
        f.probe = {k: info[k] for k in ("name", "firmware") if k in info}
    except DriverError as exc:
        f.probe = {"error": exc.reason}
    finally:
        await driver.close()


async def robot_scan(args: argparse.Namespace, out: TextIO = sys.stdout, *, scanner: Scanner | None = None,
                     ble_backend: Any = None) -> int:
    """``teop robot scan``; 0 whatever it finds (it is a listing)."""
    s = scanner or Scanner()
    sections: list[tuple[str, tuple[list[Found], str]]] = [
        ("rfcomm bindings (NXT over Bluetooth)", s.rfcomm()),
        ("NXT bricks on USB", s.usb_bricks()),
        ("serial ports", s.serial_ports()),
    ]
    if args.no_ble:
        sections.append(("BLE robots (Nordic UART Service)", ([], "not scanned (--no-ble)")))
    else:
        print(f"scanning BLE for {args.ble_seconds:g} s ...", file=out, flush=True)
        sections.append((f"BLE robots (Nordic UART Service), {args.ble_seconds:g} s scan",
                         await s.ble(args.ble_seconds, ble_backend)))
    if args.probe:
        await asyncio.gather(*(_probe(f) for _, (found, _) in sections for f in found))
    total = 0
    for title, (found, why) in sections:
        print(f"{title}:" + (f" {why}" if not found else ""), file=out)
        for f in found:
            total += 1
            print(f.line(), file=out)
            if f.probe:
                print("      answers: " + (f"FAILED: {f.probe['error']}" if "error" in f.probe else
                                          ", ".join(f"{k} {v}" for k, v in f.probe.items())), file=out)
    print(f"{total} found", file=out)
    return 0
