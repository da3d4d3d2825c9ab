"""The reference sketch compiles for the ATmega328P (an Arduino Nano) with Debian's AVR toolchain.

Needs ``gcc-avr``, ``avr-libc`` and ``arduino-core-avr`` (``sudo apt-get install gcc-avr avr-libc
arduino-core-avr``); where they are not installed the test skips and says which is missing.
The Arduino core is built from its sources, as the Arduino IDE does, then the sketch is linked
against it and its flash and RAM use are checked against what a Nano has.
"""

from __future__ import annotations

import shutil
import subprocess
from pathlib import Path

import pytest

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
    from sim_backend.line_firmware import FIRMWARE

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
