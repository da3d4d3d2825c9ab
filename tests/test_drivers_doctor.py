"""``teop doctor`` against a fake /sys, /dev and /etc."""

from __future__ import annotations

import argparse
import io
import os
import socket
import subprocess
import sys
from pathlib import Path

from teop_hw.doctor import Doctor, doctor, zenoh_reachable

ROOT = Path(__file__).resolve().parent.parent


def _tree(tmp_path: Path, *, nxt_mode: int | None = None, tty_mode: int | None = None, bt: bool = True):
    sysfs, dev, etc = tmp_path / "sys", tmp_path / "dev", tmp_path / "etc"
    (sysfs / "class" / "bluetooth").mkdir(parents=True)
    if bt:
        (sysfs / "class" / "bluetooth" / "hci0").mkdir()
    (sysfs / "bus" / "usb" / "devices").mkdir(parents=True)
    dev.mkdir()
    etc.mkdir()
    if nxt_mode is not None:
        usb = sysfs / "bus" / "usb" / "devices" / "1-2"
        usb.mkdir()
        for name, value in (("idVendor", "0694"), ("idProduct", "0002"), ("busnum", "1"), ("devnum", "7")):
            (usb / name).write_text(value + "\n")
        node = dev / "bus" / "usb" / "001" / "007"
        node.parent.mkdir(parents=True)
        node.write_text("")
        node.chmod(nxt_mode)
    if tty_mode is not None:
        (dev / "ttyACM0").write_text("")
        (dev / "ttyACM0").chmod(tty_mode)
    return Doctor(sys_root=sysfs, dev_root=dev, etc_root=etc)


def test_everything_there(tmp_path):
    d = _tree(tmp_path, nxt_mode=0o666, tty_mode=0o666)
    (tmp_path / "dev" / "rfcomm0").write_text("")
    lines = [f.line() for f in d.bluetooth() + d.nxt_usb() + d.serial_ports()]
    assert any(line.startswith("ok   Bluetooth adapter hci0") for line in lines)
    assert any("rfcomm bound: rfcomm0" in line for line in lines)
    assert any("LEGO NXT on USB at" in line and "accessible" in line for line in lines)
    assert any("ttyACM0 is readable and writable" in line for line in lines)


def test_missing_pieces_say_how_to_fix_them(tmp_path):
    d = _tree(tmp_path, bt=False)
    findings = d.bluetooth() + d.nxt_usb() + d.serial_ports([str(tmp_path / "dev" / "ttyUSB9")]) + d.unit()
    text = "\n".join(f.line() for f in findings)
    assert "no Bluetooth adapter" in text and "rfkill" in text
    assert "99-lego-nxt.rules" in text
    assert "ttyUSB9 does not exist" in text
    assert "teop-host@.service" in text and "systemctl enable" in text
    assert {f.status for f in findings} >= {"warn", "FAIL"}


def test_no_access_to_the_brick_is_a_failure(tmp_path):
    if os.geteuid() == 0:  # root may open anything: nothing to refuse
        d = _tree(tmp_path, nxt_mode=0o000)
        assert d.nxt_usb()[0].status == "ok"
        return
    d = _tree(tmp_path, nxt_mode=0o000)
    f = d.nxt_usb()[0]
    assert f.status == "FAIL" and "udevadm" in f.fix


def test_zenoh_endpoint_reachability():
    server = socket.socket()
    server.bind(("127.0.0.1", 0))
    server.listen(1)
    port = server.getsockname()[1]
    try:
        ok = zenoh_reachable([f"tcp/127.0.0.1:{port}"])
    finally:
        server.close()
    assert ok[0].status == "ok"
    down = zenoh_reachable([f"tcp/127.0.0.1:{port}"], timeout_s=0.5)
    assert down[0].status == "FAIL" and "teop jdist" in down[0].fix


async def test_doctor_on_a_site(tmp_path):
    d = _tree(tmp_path)
    args = argparse.Namespace(site=ROOT / "configs" / "lab-nxt.toml", node=["R1"], connect=[])
    out = io.StringIO()
    code = await doctor(args, out, d)
    text = out.getvalue()
    assert "nxt-python is installed" in text
    assert "/dev/rfcomm0 does not exist" in text  # the site's device, not bound in the fake /dev
    assert code == 1


def test_teop_doctor_runs_without_a_traceback():
    out = subprocess.run([sys.executable, "-m", "teop_hw", "doctor"], cwd=ROOT, capture_output=True,
                         text=True, timeout=60)
    assert out.returncode in (0, 1)
    assert "Traceback" not in out.stderr and "failed," in out.stdout


def test_rfcomm_bindings_show_their_brick_and_whether_they_survive_a_reboot(tmp_path):
    d = _tree(tmp_path)
    (tmp_path / "dev" / "rfcomm0").write_text("")
    (tmp_path / "sys" / "class" / "tty" / "rfcomm0").mkdir(parents=True)
    (tmp_path / "sys" / "class" / "tty" / "rfcomm0" / "address").write_text("00:16:53:0e:40:01\n")
    text = "\n".join(f.line() for f in d.bluetooth())
    assert "rfcomm bound: rfcomm0 (00:16:53:0E:40:01)" in text
    assert "not made at boot" in text and "teop-rfcomm@.service" in text
    wants = tmp_path / "etc" / "systemd" / "system" / "multi-user.target.wants"
    wants.mkdir(parents=True)
    (wants / "teop-rfcomm@0.service").write_text("")
    assert "not made at boot" not in "\n".join(f.line() for f in d.bluetooth())


def test_the_bluetooth_backend_check(tmp_path):
    d = _tree(tmp_path)
    d.rfcomm_unavailable = lambda: "this Python has no AF_BLUETOOTH sockets"  # type: ignore[method-assign]
    d.which = lambda name: None  # type: ignore[method-assign]
    needed = d.bluetooth_backend(needed=True)
    assert needed[0].status == "FAIL" and "devfile" in needed[0].fix
    assert any("rfcomm tool is not installed" in f.what for f in needed)
    assert d.bluetooth_backend(needed=False)[0].status == "warn"
    d.rfcomm_unavailable = lambda: None  # type: ignore[method-assign]
    d.which = lambda name: "/usr/bin/rfcomm"  # type: ignore[method-assign]
    assert [f.status for f in d.bluetooth_backend(needed=True)] == ["ok"]


async def test_doctor_fails_a_site_robot_on_the_bluetooth_backend_it_cannot_open(tmp_path):
    site = tmp_path / "lab.toml"
    site.write_text((ROOT / "configs" / "lab-nxt.toml").read_text().replace(
        'backend = "devfile", device = "/dev/rfcomm0", name = "NXT-R1"',
        'backend = "bluetooth", host = "00:16:53:0E:40:01", name = "NXT-R1"'))
    d = _tree(tmp_path)
    d.rfcomm_unavailable = lambda: "this Python has no AF_BLUETOOTH sockets"  # type: ignore[method-assign]
    out = io.StringIO()
    assert await doctor(argparse.Namespace(site=site, node=["R1"], connect=[]), out, d) == 1
    assert 'FAIL backend = "bluetooth" cannot work' in out.getvalue()
