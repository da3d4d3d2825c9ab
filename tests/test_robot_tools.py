"""The lab's robot tools against the emulated devices: check a site's node, rename a brick,
calibrate its light sensors into the site file, scan for robots, jog one with the arrow keys."""

from __future__ import annotations

import argparse
import asyncio
import json
import os
import re
import shutil
import signal
import subprocess
import sys
import time
import tomllib
from pathlib import Path

import pytest

from drivers import make_driver
from drivers.base import Colour
from drivers.options import NxtOptions, parse
from sim_backend.backing import BenchBacking
from sim_backend.ble_robot import EmulatedBleakScanner, EmulatedBleRobot
from sim_backend.nxt_brick import EmulatedNxtBrick
from sim_backend.serial_robot import EmulatedSerialRobot
from teop_hw import behaviours
from teop_hw.errors import ConfigError
from teop_hw.robotcheck import robot_calibrate
from teop_hw.robotjog import parse_keys
from teop_hw.robotscan import Scanner, robot_scan
from teop_hw.siteedit import set_robot_options
from tests import waits
from tests.conftest import CONFIGS, ROOT

LAB = CONFIGS / "lab-nxt.toml"


def _teop(*args: str, timeout: float = 60) -> subprocess.CompletedProcess[str]:
    return subprocess.run([sys.executable, "-m", "teop_hw", *args], cwd=ROOT, capture_output=True, text=True,
                          timeout=timeout)


def _lab_build(node: str = "R1") -> str:
    """The port map of the lab site's node, as the emulator's --build (the brick the site describes)."""
    nodes = tomllib.loads(LAB.read_text())["nodes"]
    opts = next(n for n in nodes if n["id"] == node).get("options", {})
    return json.dumps({k: v for k, v in opts.items() if k.endswith(("_port", "_address"))})


def _emulator(link: Path, *extra: str) -> subprocess.Popen[str]:
    proc = subprocess.Popen([sys.executable, "-m", "sim_backend.nxt_brick", "--link", str(link), "--latency-ms", "10",
                             *extra], cwd=ROOT, stdout=subprocess.PIPE, text=True)
    assert proc.stdout is not None
    assert proc.stdout.readline().strip() == str(link)
    return proc


def _stop(proc: subprocess.Popen[str]) -> None:
    proc.send_signal(signal.SIGTERM)
    proc.wait(timeout=10)


# -- check --site --node, rename ---------------------------------------------------------------------
def test_check_uses_the_nodes_options_and_rename_makes_the_brick_fit(tmp_path: Path) -> None:
    link = tmp_path / "nxt0"
    proc = _emulator(link, "--build", _lab_build())  # a brick fresh from the box is called "NXT"
    try:
        out = _teop("robot", "check", "--site", str(LAB), "--node", "R1", "--device", str(link), "--no-motors")
        assert out.returncode == 1, out.stdout
        assert "is 'NXT', not 'NXT-R1'" in out.stdout  # the node's name option was applied
        assert "Traceback" not in out.stdout + out.stderr
        out = _teop("robot", "rename", "NXT-R1", "--site", str(LAB), "--node", "R1", "--device", str(link))
        assert out.returncode == 0, out.stdout + out.stderr
        assert "renamed 'NXT' to 'NXT-R1'" in out.stdout
        out = _teop("robot", "check", "--site", str(LAB), "--node", "R1", "--device", str(link))
        assert out.returncode == 0, out.stdout + out.stderr
        assert "name: NXT-R1" in out.stdout and out.stdout.rstrip().endswith("ok")
    finally:
        _stop(proc)


def test_robot_tool_arguments_are_refused_in_one_line() -> None:
    for args, words in ((["robot", "check", "--site", str(LAB), "--node", "gateway"], "no robot node 'gateway'"),
                        (["robot", "check", "--site", str(LAB)], "--site needs the robot's node"),
                        (["robot", "check"], "name the driver"),
                        (["robot", "check", "--site", str(LAB), "--node", "R1", "--driver", "serial"], "is a 'nxt' robot"),
                        (["robot", "rename", "a b", "--driver", "nxt", "--device", "/dev/null"], "1 to 14 letters"),
                        (["robot", "rename", "X", "--driver", "serial", "--device", "/dev/null"], "only an NXT brick"),
                        (["robot", "calibrate", "--driver", "nxt", "--device", "/dev/null"], "writes into a site file"),
                        (["robot", "calibrate", "--samples", "0"], "1 to 1000 readings"),
                        (["robot", "jog", "--speed", "500"], "10 to 100 %")):
        out = _teop(*args)
        assert out.returncode == 2, (args, out.stdout, out.stderr)
        assert words in out.stderr and len(out.stderr.strip().splitlines()) == 1, out.stderr
        assert "Traceback" not in out.stderr


# -- calibrate ---------------------------------------------------------------------------------------
async def test_calibrate_reads_the_bricks_own_values_into_the_site_file(tmp_path: Path) -> None:
    site = tmp_path / "lab.toml"
    shutil.copy(LAB, site)
    before = site.read_text()
    backing = BenchBacking(colour=Colour.WHITE)
    brick = EmulatedNxtBrick(backing, name="NXT-R1", link=str(tmp_path / "rfcomm0"), latency_ms=2.0,
                             build=parse(NxtOptions, {"device": "-", **json.loads(_lab_build())}))
    await brick.start()
    out = tmp_path / "out.txt"
    try:
        def place(prompt: str) -> None:
            backing.colour = Colour.BLACK if "black line" in prompt else Colour.WHITE

        args = argparse.Namespace(driver="nxt", device=str(tmp_path / "rfcomm0"), option=[], site=site, node="R1",
                                  samples=5, dry_run=False)
        with out.open("w") as f:
            assert await robot_calibrate(args, f, ask=place) == 0
        text = out.read_text()
        assert re.search(r"black: left raw \d+ = [\d.]+ %, right raw \d+", text), text
        options = next(n["options"] for n in tomllib.loads(site.read_text())["nodes"] if n["id"] == "R1")
        # Against the uncalibrated readings: the defaults (20 / 60) would not be written back.
        assert options["light_black_pct"] < options["light_white_pct"]
        assert (options["light_black_pct"], options["light_white_pct"]) != (20.0, 60.0)
        # Only R1's options line changed; every comment and every other line is as it was.
        changed = [(a, b) for a, b in zip(before.splitlines(), site.read_text().splitlines()) if a != b]
        assert len(changed) == 1 and 'name = "NXT-R1"' in changed[0][1] and "light_white_pct" in changed[0][1]
        assert len(before.splitlines()) == len(site.read_text().splitlines())
        # A driver with the written values sees the line as 0 and the floor as 100.
        robot = make_driver("nxt", "R1", {**json.loads(_lab_build()), "device": str(tmp_path / "rfcomm0"),
                                          "call_timeout_s": 0.5,
                                          **{k: options[k] for k in ("light_black_pct", "light_white_pct")}})
        await robot.connect()
        try:
            backing.colour = Colour.BLACK
            assert all(v <= 3.0 for v in await robot.line_reflect_pct())
            backing.colour = Colour.WHITE
            assert all(v >= 97.0 for v in await robot.line_reflect_pct())
        finally:
            await robot.close()
    finally:
        await brick.stop()


async def test_calibrate_refuses_surfaces_it_cannot_tell_apart(tmp_path: Path) -> None:
    site = tmp_path / "lab.toml"
    shutil.copy(LAB, site)
    backing = BenchBacking(colour=Colour.WHITE)
    brick = EmulatedNxtBrick(backing, name="NXT-R1", link=str(tmp_path / "rfcomm0"), latency_ms=2.0,
                             build=parse(NxtOptions, {"device": "-", **json.loads(_lab_build())}))
    await brick.start()
    try:
        args = argparse.Namespace(driver="nxt", device=str(tmp_path / "rfcomm0"), option=[], site=site, node="R1",
                                  samples=3, dry_run=False)
        out = tmp_path / "out.txt"
        with out.open("w") as f:
            assert await robot_calibrate(args, f, ask=lambda _: None) == 1  # white both times
        assert "barely tell them apart" in out.read_text()
        assert site.read_text() == LAB.read_text()
    finally:
        await brick.stop()


def test_site_edit_keeps_comments_and_refuses_what_it_cannot_edit(tmp_path: Path) -> None:
    site = tmp_path / "s.toml"
    site.write_text('# head\n[[nodes]]\nid = "R1"  # the first\nkind = "robot"\n\n[nodes.options]\n'
                    'device = "/dev/x"  # its port\nlight_black_pct = 20.0\n\n[[nodes]]\nid = "R2"\nkind = "robot"\n')
    set_robot_options(site, "R1", {"light_black_pct": 12.5, "light_white_pct": 61.0})
    set_robot_options(site, "R2", {"light_black_pct": 15.0})
    text = site.read_text()
    assert "# head" in text and "# the first" in text and "# its port" in text
    data = tomllib.loads(text)
    assert data["nodes"][0]["options"] == {"device": "/dev/x", "light_black_pct": 12.5, "light_white_pct": 61.0}
    assert data["nodes"][1]["options"] == {"light_black_pct": 15.0}
    with pytest.raises(ConfigError, match="no \\[\\[nodes\\]\\] table with id = 'R9'"):
        set_robot_options(site, "R9", {"light_black_pct": 1.0})
    site.write_text('nodes = [{ id = "R1", options = { a = 1 } }]\n')  # a layout it does not edit
    with pytest.raises(ConfigError):
        set_robot_options(site, "R1", {"light_black_pct": 1.0})
    assert site.read_text() == 'nodes = [{ id = "R1", options = { a = 1 } }]\n'


# -- scan --------------------------------------------------------------------------------------------
async def test_scan_lists_every_source_and_probes_who_answers(tmp_path: Path) -> None:
    sys_root, dev = tmp_path / "sys", tmp_path / "dev"
    (sys_root / "class" / "tty" / "rfcomm0").mkdir(parents=True)
    (sys_root / "class" / "tty" / "rfcomm0" / "address").write_text("00:16:53:0e:40:01\n")
    (sys_root / "class" / "tty" / "rfcomm0" / "channel").write_text("1\n")
    usb = sys_root / "bus" / "usb" / "devices" / "1-1"
    usb.mkdir(parents=True)
    for name, value in (("idVendor", "0694"), ("idProduct", "0002"), ("busnum", "1"), ("devnum", "4"),
                        ("serial", "0016530E4002")):
        (usb / name).write_text(value + "\n")
    (dev / "serial" / "by-id").mkdir(parents=True)
    brick = EmulatedNxtBrick(BenchBacking(), name="NXT-R1", link=str(dev / "rfcomm0"), latency_ms=2.0)
    await brick.start()
    ardu = EmulatedSerialRobot(BenchBacking(), name="ardu-7", link=str(dev / "ttyACM0"), latency_ms=2.0)
    await ardu.start()
    (dev / "serial" / "by-id" / "usb-Arduino_Nano_123-if00").symlink_to(dev / "ttyACM0")
    (dev / "ttyUSB3").write_text("")  # a port udev gave no id
    ble = EmulatedBleRobot(BenchBacking(), address="C0:FF:EE:00:09:01", name="teop-B9")
    await ble.start()
    out = tmp_path / "scan.txt"
    try:
        args = argparse.Namespace(no_ble=False, ble_seconds=0.3, probe=True)
        with out.open("w") as f:
            assert await robot_scan(args, f, scanner=Scanner(sys_root=sys_root, dev_root=dev),
                                    ble_backend=EmulatedBleakScanner) == 0
    finally:
        await ble.stop()
        await ardu.stop()
        await brick.stop()
    text = out.read_text()
    print(text)
    assert f"{dev / 'rfcomm0'}  00:16:53:0E:40:01 channel 1" in text
    assert f'backend = "devfile", device = "{dev / "rfcomm0"}"' in text
    assert "answers: name NXT-R1, firmware 1.29" in text
    assert "LEGO NXT 00:16:53:0E:40:02" in text and 'backend = "usb", host = "00:16:53:0E:40:02"' in text
    assert f'device = "{dev / "serial" / "by-id" / "usb-Arduino_Nano_123-if00"}"' in text
    assert "answers: name ardu-7" in text
    assert f"{dev / 'ttyUSB3'}  (no /dev/serial/by-id name" in text
    assert "C0:FF:EE:00:09:01  teop-B9  -60 dBm" in text and 'driver = "ble"' in text
    assert f"{dev / 'ttyACM0'}  " not in text  # listed once, by its id
    assert "5 found" in text


async def test_scan_says_why_a_source_found_nothing(tmp_path: Path) -> None:
    out = tmp_path / "scan.txt"
    with out.open("w") as f:
        await robot_scan(argparse.Namespace(no_ble=False, ble_seconds=0.1, probe=False), f,
                         scanner=Scanner(sys_root=tmp_path / "nosys", dev_root=tmp_path / "nodev"),
                         ble_backend=_NoAdapter)
    text = out.read_text()
    assert "rfcomm bindings (NXT over Bluetooth): none bound" in text
    assert "NXT bricks on USB: cannot look" in text
    assert "serial ports: no USB serial port" in text
    assert "cannot scan: No Bluetooth adapters found." in text
    assert "0 found" in text


class _NoAdapter(EmulatedBleakScanner):
    async def start(self) -> None:
        from bleak.exc import BleakError

        raise BleakError("No Bluetooth adapters found.")


# -- jog ---------------------------------------------------------------------------------------------
def test_parse_keys() -> None:
    assert parse_keys(b"\x1b[A\x1b[A\x1bOBq") == ["up", "up", "down", "quit"]
    assert parse_keys(b"\x1b[1;5Cw ") == ["up", "stop"]  # an unknown sequence is skipped whole


@pytest.mark.skipif(shutil.which("tmux") is None, reason="needs tmux")
def test_jog_in_a_real_terminal(tmp_path: Path) -> None:
    """Held arrow keys drive, the robot stops after the keys are let go, q quits."""
    from tests.test_tui_tmux import Pane

    link = tmp_path / "nxt0"
    proc = _emulator(link)
    cmd = (f"cd {ROOT} && {sys.executable} -m teop_hw robot jog --driver nxt --device {link} --speed 50; "
           "echo EXIT=$?; sleep 30")
    pane = Pane(tmp_path, cmd, size=(150, 20))
    try:
        assert pane.wait_for(r"stopped at 50 %.*tacho L \+0 R \+0", timeout=20) is not None, pane.screen()
        t0 = time.monotonic()
        while time.monotonic() - t0 < 1.5:  # the key held: the terminal repeats it ~30 times a second
            pane.keys("Up")
            time.sleep(0.05)  # the behaviour under test: a key held for 1.5 s
        screen = pane.screen()
        assert "↑ forward at 50 %" in screen, screen
        assert pane.wait_for(r"stopped at 50 %", timeout=3) is not None, pane.screen()
        def far() -> re.Match | None:
            m = re.search(r"tacho L \+(\d+) R \+(\d+)", pane.screen())
            return m if m and int(m[1]) > 100 and int(m[2]) > 100 else None

        m = waits.until_sync(far, 5.0, "both tachos past 100")
        time.sleep(0.6)  # the behaviour under test: stopped, the tachos stay
        again = re.search(r"tacho L \+(\d+) R \+(\d+)", pane.screen())
        assert again and abs(int(again[1]) - int(m[1])) <= 10, pane.screen()
        pane.keys("Left")
        assert pane.wait_for(r"← left", timeout=3) is not None, pane.screen()
        pane.keys("q")
        assert pane.wait_for(r"stopped\. tacho L .*EXIT=0", timeout=10) is not None, pane.screen()
        assert "Traceback" not in pane.screen()
    finally:
        pane.close()
        _stop(proc)


def test_jog_without_a_terminal_is_refused_in_one_line() -> None:
    out = subprocess.run([sys.executable, "-m", "teop_hw", "robot", "jog", "--driver", "nxt", "--device", "/dev/null"],
                         cwd=ROOT, capture_output=True, text=True, timeout=30, stdin=subprocess.DEVNULL)
    assert out.returncode == 2 and "needs a terminal" in out.stderr and "Traceback" not in out.stderr


# -- the lab's site on emulated bricks, as shipped -----------------------------------------------------
@pytest.mark.slow
@pytest.mark.xfail(strict=False, reason=(
    "a known control bug, 1 run in 3 also on 57a4bbc: the two-light-sensor follower at the lab's 11 Hz and "
    "speed_scale 0.6 overshoots the curve after the foot of the line (T2) with both sensors on white and drives "
    "straight on; a naive turn-back search broke the bay's column lines, so it waits for a tuned one"))
def test_the_lab_site_runs_on_emulated_bricks_as_shipped(tmp_path: Path) -> None:
    out = subprocess.run([sys.executable, "-m", "sim_backend.emulated_site", str(LAB), "--driver", "nxt",
                          "--robots", "2", "--jobs", "2", "--time-scale", "0.2", "--json", str(tmp_path / "r.json")],
                         cwd=ROOT, capture_output=True, text=True, timeout=400)
    assert out.returncode == 0, out.stdout + out.stderr
    assert "Traceback" not in out.stderr
    assert re.search(r"^\s+2\s+[\d.]+\s+\S+\s+2/2\s+ok\s+0\s+R1 [\d.]+ R2 [\d.]+$", out.stdout, re.M), out.stdout


def test_emulated_site_errors_are_one_line(tmp_path: Path) -> None:
    bad = tmp_path / "bad.toml"
    bad.write_text(LAB.read_text().replace('bay_count = 1,', 'bay_count = "one",'))
    out = subprocess.run([sys.executable, "-m", "sim_backend.emulated_site", str(bad), "--robots", "4"],
                         cwd=ROOT, capture_output=True, text=True, timeout=60)
    assert out.returncode == 2, out.stdout + out.stderr
    assert "Traceback" not in out.stderr and len(out.stderr.strip().splitlines()) == 1, out.stderr
    assert "bay_count" in out.stderr


# -- the units ---------------------------------------------------------------------------------------
@pytest.mark.skipif(shutil.which("systemd-analyze") is None, reason="needs systemd-analyze")
@pytest.mark.parametrize("unit,instance", [("teop-host@.service", "R1"), ("teop-rfcomm@.service", "0")])
def test_the_systemd_units_parse(tmp_path: Path, unit: str, instance: str) -> None:
    """systemd-analyze verify: no unknown key or bad value (a missing binary on this PC is fine)."""
    copy = tmp_path / unit.replace("@.", f"@{instance}.")
    copy.write_text((CONFIGS / unit).read_text())
    res = subprocess.run(["systemd-analyze", "verify", str(copy)], capture_output=True, text=True, timeout=60)
    bad = [ln for ln in (res.stdout + res.stderr).splitlines()
           if not re.search(r"is not executable|Unit \S+ not found|Failed to create \S+/start", ln) and ln.strip()]
    assert not bad, bad


# -- per-robot build options ---------------------------------------------------------------------------
async def test_wheel_diameter_and_track_are_the_robots_own(tmp_path: Path) -> None:
    """Driving 20 cm turns wheels of twice the diameter half as far; a 90 degree turn on a
    wider track turns them further."""
    turned = {}
    for name, opts in (("small", {"wheel_diameter_cm": 5.6}), ("big", {"wheel_diameter_cm": 11.2}),
                       ("wide", {"wheel_diameter_cm": 5.6, "track_cm": 22.0})):
        backing = BenchBacking()
        emu = EmulatedSerialRobot(backing, link=str(tmp_path / f"tty{name}"), latency_ms=1.0)
        await emu.start()
        robot = make_driver("serial", "A1", {"device": emu.device, "reset_wait_s": 0.05, **opts})
        await robot.connect()
        try:
            if name == "wide":
                await behaviours.turn(robot, direction="left", angle_deg=90, speed_pct=40)
                turned[name] = (abs(backing.tacho[0]) + abs(backing.tacho[1])) / 2
            else:
                await behaviours.drive(robot, until="cm", cm=20, speed_pct=60)
                turned[name] = sum(backing.tacho) / 2
        finally:
            await robot.close()
            await emu.stop()
    assert turned["small"] == pytest.approx(20 / (3.14159 * 5.6) * 360, rel=0.1)
    assert turned["big"] == pytest.approx(turned["small"] / 2, rel=0.15)
    assert turned["wide"] == pytest.approx(90 / 360 * 3.14159 * 22.0 / (3.14159 * 5.6) * 360, rel=0.1)


async def test_one_wheel_reversed(tmp_path: Path) -> None:
    backing = BenchBacking()
    emu = EmulatedSerialRobot(backing, link=str(tmp_path / "tty"), latency_ms=1.0)
    await emu.start()
    robot = make_driver("serial", "A1", {"device": emu.device, "reset_wait_s": 0.05, "reverse_left": True})
    await robot.connect()
    try:
        await robot.set_wheel_speeds(30, 30)
        # the left motor is mounted mirrored
        await waits.until(lambda: (backing.left_pct, backing.right_pct) == (-30, 30), 2.0, "the wheels driven")
        await robot.stop()
        backing.tacho = [-100.0, 100.0]
        robot._snap = None
        assert await robot.wheel_odometry_deg() == (100.0, 100.0)  # both wheels went forward
    finally:
        await robot.close()
        await emu.stop()


async def test_nxt_speed_regulation(tmp_path: Path) -> None:
    brick = EmulatedNxtBrick(BenchBacking(), link=str(tmp_path / "rfcomm0"), latency_ms=1.0)
    await brick.start()
    try:
        for regulation, mode_bit, reg in (("off", 0, 0), ("speed", 0x04, 0x01)):
            robot = make_driver("nxt", "R1", {"device": brick.device, "regulation": regulation, "reverse_right": True})
            await robot.connect()
            try:
                await robot.set_wheel_speeds(50, 50)
                await waits.until(lambda: brick.motors[2].speed == -50, 2.0, "the command taken")  # both telegrams
                left, right = brick.motors[1], brick.motors[2]  # B and C
                assert (left.mode & 0x04, left.reg_mode) == (mode_bit, reg)
                assert left.speed == 50 and right.speed == -50
            finally:
                await robot.close()
    finally:
        await brick.stop()


@pytest.mark.skipif(shutil.which("tmux") is None, reason="needs tmux")
async def test_a_killed_jog_leaves_the_robot_stopped_by_its_self_stop(tmp_path: Path) -> None:
    from tests.test_tui_tmux import Pane

    link = tmp_path / "nxt0"
    proc = _emulator(link)
    cmd = f"cd {ROOT} && exec {sys.executable} -m teop_hw robot jog --driver nxt --device {link} --speed 50"
    pane = Pane(tmp_path, cmd, size=(150, 20))
    try:
        assert pane.wait_for(r"stopped at 50 %", timeout=20) is not None, pane.screen()
        for _ in range(10):
            pane.keys("Up")
            await asyncio.sleep(0.05)  # the behaviour under test: a key held, as a terminal repeats it
        assert pane.wait_for(r"↑ forward", timeout=3) is not None, pane.screen()
        jog_pid = int(pane.run("display", "-p", "-t", "t", "#{pane_pid}"))
        os.kill(jog_pid, signal.SIGKILL)  # mid-drive: no stop is ever sent
        await asyncio.sleep(1.0)  # the behaviour under test: the self-stop (deadman_s = 0.5 s of travel) runs out
        robot = make_driver("nxt", "R1", {"device": str(link), "call_timeout_s": 0.5})
        await robot.connect()
        try:
            first = await robot.wheel_odometry_deg()
            await asyncio.sleep(0.5)  # the behaviour under test: for 0.5 s nothing moves
            assert await robot.wheel_odometry_deg() == first  # the wheels stand still
        finally:
            await robot.close()
    finally:
        pane.close()
        _stop(proc)


def test_teop_robot_scan_on_this_machine_runs_without_a_traceback() -> None:
    out = _teop("robot", "scan", "--ble-seconds", "0.5")
    assert out.returncode == 0, out.stdout + out.stderr
    assert "Traceback" not in out.stdout + out.stderr
    for source in ("rfcomm bindings", "NXT bricks on USB", "serial ports", "BLE robots"):
        assert source in out.stdout
    assert re.search(r"^\d+ found$", out.stdout, re.M)
