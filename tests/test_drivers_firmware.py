"""The reference Arduino sketch speaks the protocol the drivers speak: compiled for this
machine against a small Arduino stub (g++), fed request lines, its replies parsed. (Where
simavr is installed, tests/test_firmware_build.py runs the AVR build itself.)"""

from __future__ import annotations

import shutil
import subprocess
from pathlib import Path

import pytest

from drivers.lineproto import Snapshot, frame, parse

ROOT = Path(__file__).resolve().parent.parent
SKETCH = ROOT / "firmware" / "teop_robot" / "teop_robot.ino"

ARDUINO_H = r"""
#pragma once
#include <cstdio>
#include <cstring>
#include <cstdlib>
#include <cstdint>
#include <deque>
#define HIGH 1
#define LOW 0
#define INPUT 0
#define OUTPUT 1
#define INPUT_PULLUP 2
#define RISING 3
#define A0 14
#define A1 15
#define A2 16
#define A3 17
#define A4 18
#define A5 19
#define A6 20
#define A7 21
#define NUM_ANALOG_INPUTS 8
#define _BV(b) (1 << (b))
#define COM1B1 5
#define WGM11 1
#define WGM12 3
#define WGM13 4
#define CS11 1
extern unsigned char TCCR1A, TCCR1B;
extern unsigned int ICR1, OCR1B;
extern unsigned long fake_ms;
extern int pwm[32];
inline void pinMode(int, int) {}
inline void digitalWrite(int, int) {}
inline void analogWrite(int pin, int v) { pwm[pin] = v; }
inline int analogRead(int pin) { return pin == A6 ? 819 : 120; }  // 8000 mV; white floor
inline unsigned long pulseIn(int pin, int, unsigned long) { return pin == A3 ? 100 : 42 * 58; }
inline unsigned long millis() { return fake_ms; }
inline void delay(unsigned long ms) { fake_ms += ms; }
inline void delayMicroseconds(unsigned int) {}
inline long map(long x, long a, long b, long c, long d) { return (x - a) * (d - c) / (b - a) + c; }
inline int digitalPinToInterrupt(int p) { return p; }
inline void attachInterrupt(int, void (*)(), int) {}
inline void noInterrupts() {}
inline void interrupts() {}
struct FakeSerial {
  std::deque<char> in;
  void begin(long) {}
  int available() { return (int)in.size(); }
  int read() { char c = in.front(); in.pop_front(); return (unsigned char)c; }
  void print(const char *s) { fputs(s, stdout); }
  void println(const char *s) { fputs(s, stdout); fputs("\r\n", stdout); }
};
extern FakeSerial Serial;
"""

MAIN = r"""
#include "Arduino.h"
unsigned long fake_ms = 0;
int pwm[32];
unsigned char TCCR1A, TCCR1B;
unsigned int ICR1, OCR1B;
FakeSerial Serial;
void setup();
void loop();
int main() {
  setup();
  int c;
  while ((c = getchar()) != EOF) {
    if (c == '~') { fake_ms += 1000; loop(); printf("PWM %d %d\n", pwm[5], pwm[6]); continue; }
    Serial.in.push_back((char)c);
    if (c == '\n') while (Serial.available()) loop();
  }
  return 0;
}
"""


@pytest.fixture(scope="module")
def firmware(tmp_path_factory) -> Path:
    if shutil.which("g++") is None:
        pytest.skip("needs g++ to build the sketch for this machine")
    d = tmp_path_factory.mktemp("fw")
    (d / "Arduino.h").write_text(ARDUINO_H)
    (d / "main.cpp").write_text(MAIN)
    (d / "sketch.cpp").write_text('#include "Arduino.h"\n' + SKETCH.read_text())
    exe = d / "robot"
    subprocess.run(["g++", "-std=c++17", "-Wall", "-Werror", "-Wno-unused-variable", "-I", str(d), "-o", str(exe),
                    str(d / "main.cpp"), str(d / "sketch.cpp")], check=True, capture_output=True, timeout=120)
    return exe


def _talk(exe: Path, data: bytes) -> list:
    out = subprocess.run([str(exe)], input=data, capture_output=True, timeout=30).stdout
    return [parse(line.rstrip(b"\r")) if not line.startswith(b"PWM") else line.decode()
            for line in out.split(b"\n") if line]


def test_hello_handshake_sensors_and_refusals(firmware):
    msgs = _talk(firmware, frame("@", 1, ["V"]) + frame("@", 2, ["S"]) + frame("@", 3, ["B"])
                 + frame("@", 4, ["Q"]) + frame("@", 5, ["M", "500", "0", "100"]))
    hello, v, s, b, q, m = msgs
    assert hello.kind == "!" and hello.words[:3] == ("HELLO", "teop", "1")
    assert v.seq == 1 and v.words[:3] == ("OK", "teop", "1")
    snap = Snapshot.from_words(s.words[1:])
    assert s.seq == 2 and snap.distance_cm == 42 and snap.colour.value == "white"
    assert abs(snap.battery_mv - 8000) < 10 and snap.reflect_left == 100  # ADC 819 through a 1:2 divider
    assert b.words[0] == "OK" and abs(int(b.words[1]) - 8000) < 10
    assert q.words == ("ER", "unknown") and m.words == ("ER", "range")


def test_a_cr_before_the_newline_is_ignored(firmware):
    line = frame("@", 9, ["B"])
    msgs = _talk(firmware, line[:-1] + b"\r\n" + line[:3] + b"\r" + line[3:] + frame("@", 10, ["B"]))
    assert [m.seq for m in msgs if m is not None and m.kind == "="] == [9, 10]


def test_garbage_is_dropped_and_seq_zero_gets_no_reply(firmware):
    bad_crc = frame("@", 7, ["B"])[:-3] + b"00\n"
    msgs = _talk(firmware, b"\x01\xfe noise\n" + bad_crc + b"x" * 150 + b"\n" + frame("@", 0, ["M", "40", "40", "500"])
                 + frame("@", 8, ["B"]))
    assert [m.seq for m in msgs if m is not None and m.kind == "="] == [8]


def test_deadman_stops_the_wheels(firmware):
    msgs = _talk(firmware, frame("@", 0, ["M", "40", "40", "500"]) + b"~")
    assert msgs[-1] == "PWM 0 0"  # a second later without a new M: stopped
    msgs = _talk(firmware, frame("@", 0, ["M", "40", "40", "5000"]) + b"~")
    assert msgs[-1] == "PWM 102 102"  # still within its 5 s
