"""The reference sketch compiles for the ATmega328P (an Arduino Nano) with Debian's AVR toolchain.

Needs ``gcc-avr``, ``avr-libc`` and ``arduino-core-avr`` (``sudo apt-get install gcc-avr avr-libc
arduino-core-avr``); where they are not installed the test skips and says which is missing.
The Arduino core is built from its sources, as the Arduino IDE does, then the sketch is linked
against it and its flash and RAM use are checked against what a Nano has. Where simavr is
installed (``apt-get install simavr libsimavr-dev``) the compiled sketch then runs on its
ATmega328P (firmware/sim/nano_sim.c) and the serial driver talks to the real firmware.
"""

from __future__ import annotations

import asyncio
import shutil
import subprocess
import time
from pathlib import Path

import pytest
import serial

from drivers import make_driver
from drivers.lineproto import frame, parse
from sim_backend.line_firmware import FIRMWARE

ROOT = Path(__file__).resolve().parent.parent
SKETCH = ROOT / "firmware" / "teop_robot" / "teop_robot.ino"
CORE = Path("/usr/share/arduino/hardware/arduino/avr")
FLASH_BYTES = 30720  # 32 KB less the Nano's 2 KB bootloader
RAM_BYTES = 2048
STACK_RESERVE = 512  # what the call chain handle() -> snprintf needs on top of the statics


def _missing() -> str | None:
    tools = [t for t in ("avr-gcc", "avr-g++", "avr-size") if shutil.which(t) is None]
    if tools:
        return f"no AVR toolchain ({', '.join(tools)} missing: apt-get install gcc-avr avr-libc)"
    if not (CORE / "cores" / "arduino" / "Arduino.h").exists():
        return f"no Arduino AVR core at {CORE} (apt-get install arduino-core-avr)"
    return None


def _flags(variant: str) -> list[str]:
    # DECIMAL_DIG: the core's WString.cpp expects gcc 7's <float.h>; Debian's gcc-avr is 5.4.
    return ["-mmcu=atmega328p", "-DF_CPU=16000000L", "-DARDUINO=10807", "-DARDUINO_AVR_NANO",
            "-DARDUINO_ARCH_AVR", "-DDECIMAL_DIG=17", "-Os", "-ffunction-sections", "-fdata-sections",
            f"-I{CORE / 'cores' / 'arduino'}", f"-I{CORE / 'variants' / variant}"]


def _cc(args: list[str]) -> subprocess.CompletedProcess[str]:
    return subprocess.run(args, capture_output=True, text=True, timeout=120)


def build(out: Path, variant: str = "eightanaloginputs") -> Path:
    """The sketch and the core compiled and linked into ``out/teop_robot.elf``."""
    flags = _flags(variant)
    objects = []
    for src in sorted((CORE / "cores" / "arduino").iterdir()):
        obj = out / (src.name + ".o")
        if src.suffix == ".c":
            cmd = ["avr-gcc", *flags, "-c", str(src), "-o", str(obj)]
        elif src.suffix == ".cpp":
            cmd = ["avr-g++", *flags, "-std=gnu++11", "-fno-exceptions", "-fno-threadsafe-statics",
                   "-c", str(src), "-o", str(obj)]
        elif src.suffix == ".S":
            cmd = ["avr-gcc", *flags, "-x", "assembler-with-cpp", "-c", str(src), "-o", str(obj)]
        else:
            continue
        res = _cc(cmd)
        assert res.returncode == 0, f"the Arduino core's {src.name} does not compile:\n{res.stderr}"
        objects.append(str(obj))
    sketch = out / "teop_robot.o"
    res = _cc(["avr-g++", *flags, "-std=gnu++11", "-fno-exceptions", "-Wall", "-Wextra", "-Werror",
               "-x", "c++", "-c", str(SKETCH), "-o", str(sketch)])
    assert res.returncode == 0, f"{SKETCH.name} does not compile for the ATmega328P:\n{res.stderr}"
    elf = out / "teop_robot.elf"
    res = _cc(["avr-gcc", "-mmcu=atmega328p", "-Os", "-Wl,--gc-sections", "-o", str(elf), str(sketch), *objects])
    assert res.returncode == 0, f"{SKETCH.name} does not link:\n{res.stderr}"
    return elf


@pytest.fixture(scope="module")
def elf(tmp_path_factory: pytest.TempPathFactory) -> Path:
    if (why := _missing()) is not None:
        pytest.skip(why)
    return build(tmp_path_factory.mktemp("avr"))


def test_the_sketch_compiles_and_fits_a_nano(elf: Path) -> None:
    res = _cc(["avr-size", str(elf)])
    text, data, bss = (int(v) for v in res.stdout.splitlines()[1].split()[:3])
    print(f"teop_robot.ino on the ATmega328P: flash {text + data} bytes, static RAM {data + bss} bytes")
    assert text + data <= FLASH_BYTES
    assert data + bss <= RAM_BYTES - STACK_RESERVE


def test_the_sketch_refuses_a_board_without_a6_and_a7(tmp_path: Path) -> None:
    if (why := _missing()) is not None:
        pytest.skip(why)
    res = _cc(["avr-g++", *_flags("standard"), "-x", "c++", "-fsyntax-only", str(SKETCH)])
    assert res.returncode != 0 and "needs the Nano's A6 and A7" in res.stderr


def test_the_sketch_speaks_the_protocol_version_the_host_expects() -> None:
    """The words of its V reply and HELLO are those drivers/linerobot.py parses."""
    text = SKETCH.read_text()
    assert '"%s teop 1 %s %s %s %lu"' in text  # head, FIRMWARE, NAME, CAPS, millis()
    assert f'FIRMWARE[] = "{FIRMWARE}"' in text


def test_the_ble_sketch_compiles_for_an_esp32() -> None:
    """firmware/teop_robot_ble: compiled where arduino-cli has the ESP32 core (esp32:esp32)."""
    cli = shutil.which("arduino-cli")
    if cli is None:
        pytest.skip("no arduino-cli with the ESP32 core here (arduino-cli core install esp32:esp32); "
                    "Debian packages no ESP32 toolchain")
    cores = _cc([cli, "core", "list"])
    if "esp32:esp32" not in cores.stdout:
        pytest.skip("arduino-cli has no ESP32 core (arduino-cli core install esp32:esp32)")
    res = _cc([cli, "compile", "--fqbn", "esp32:esp32:esp32", str(ROOT / "firmware" / "teop_robot_ble")])
    assert res.returncode == 0, res.stdout + res.stderr


# -- the compiled sketch, running: simavr's ATmega328P with its UART on a pty -------------------------
HARNESS = ROOT / "firmware" / "sim" / "nano_sim.c"


@pytest.fixture(scope="module")
def nano(elf: Path, tmp_path_factory: pytest.TempPathFactory):
    """The sketch's machine code running on simavr; yields the pty its UART is on."""
    cc = shutil.which("cc")
    if cc is None or not Path("/usr/include/simavr/sim_avr.h").exists():
        pytest.skip("no simavr to run the sketch on (apt-get install simavr libsimavr-dev) or no C compiler")
    exe = tmp_path_factory.mktemp("simavr") / "nano_sim"
    res = _cc([cc, "-O2", "-I/usr/include/simavr", str(HARNESS), "-o", str(exe), "-lsimavr", "-lsimavrparts",
               "-lpthread", "-lutil"])
    assert res.returncode == 0, res.stderr
    proc = subprocess.Popen([str(exe), str(elf)], stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, text=True)
    try:
        assert proc.stdout is not None
        lines = iter(proc.stdout.readline, "")
        pts = next((ln.split()[1] for ln in lines if ln.startswith("pty ")), "")
        assert pts.startswith("/dev/pts/"), pts
        with serial.Serial(pts, 115200) as port:  # booted: it answers
            assert any(_ask(port, frame("@", 1, ["V"])) for _ in range(10)), "the sketch never answered"
        yield pts
    finally:
        proc.terminate()
        try:
            proc.wait(timeout=5)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait(timeout=5)


def _ask(port, line: bytes, timeout: float = 1.0) -> bytes:
    """The reply to ``line`` (b"" if none comes in ``timeout``); what else comes (the boot's
    HELLO, the tail of a line flushed half-read) is skipped."""
    seq = line[1:line.index(b" ")]
    port.reset_input_buffer()
    port.write(line)
    end = time.monotonic() + timeout
    while (left := end - time.monotonic()) > 0:
        port.timeout = left
        got = port.read_until(b"\n")
        msg = parse(got.rstrip(b"\n"))
        if msg is not None and msg.kind == "=" and str(msg.seq).encode() == seq:
            return got
    return b""


def test_the_running_sketch_ignores_a_cr_before_the_newline_only(nano: str) -> None:
    """PROTOCOL.md: a \\r before the \\n is ignored; a \\r inside a line makes it garbage."""
    with serial.Serial(nano, 115200, timeout=1.0) as port:
        crlf = _ask(port, frame("@", 7, ["V"])[:-1] + b"\r\n")
        msg = parse(crlf.rstrip(b"\n"))
        assert msg is not None and msg.seq == 7 and msg.words[:6] == ("OK", "teop", "1", "0.4", "ardu", "WCDLFIO")
        assert msg.words[6].isdigit()  # millis() since boot
        line = frame("@", 8, ["B"])
        assert _ask(port, line[:3] + b"\r" + line[3:], timeout=0.5) == b""  # dropped
        assert parse(_ask(port, line).rstrip(b"\n")) is not None  # and the next line is fine


async def test_the_serial_driver_against_the_running_sketch(nano: str) -> None:
    """The host's driver and the real firmware: handshake (with the uptime), every sensor at
    once, a motor command without a reply, the uptime growing on the board's own clock."""
    robot = make_driver("serial", "N1", {"device": nano, "reset_wait_s": 0.1, "call_timeout_s": 1.0})
    await robot.connect()
    try:
        info = await robot.info()
        assert info["firmware"] == "0.4" and info["name"] == "ardu" and info["capabilities"] == "WCDLFIO"
        first = info["uptime_s"]
        assert await robot.distance_cm() == 255.0  # no echo on a floating pin: nothing in range
        assert await robot.wheel_odometry_deg() == (0.0, 0.0)
        await robot.set_wheel_speeds(40, 40)  # sequence 0: the sketch sends nothing back
        await robot.stop()
        await asyncio.sleep(0.3)  # the behaviour under test: the board's uptime grows while it runs on
        again = await robot.info()
        assert again["uptime_s"] > first and again["board_restarts"] == 0
    finally:
        await robot.close()
