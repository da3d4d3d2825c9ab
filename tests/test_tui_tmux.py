"""The console in a real terminal: tmux runs ``teop tui configs/demo.toml`` in a 160x48 pane;
send-keys types, capture-pane reads the screen."""

from __future__ import annotations

import os
import re
import shutil
import subprocess
import sys
import time
from pathlib import Path

import pytest

from tests import waits
from tests.conftest import CONFIGS, ROOT

pytestmark = pytest.mark.skipif(shutil.which("tmux") is None, reason="needs tmux")


class Pane:
    def __init__(self, tmp: Path, cmd: str, size: tuple[int, int] = (160, 48)) -> None:
        self.socket = f"teop-test-{os.getpid()}"
        w, h = str(size[0]), str(size[1])
        self.run("new-session", "-d", "-s", "t", "-x", w, "-y", h, cmd)
        self.run("set-option", "-t", "t", "window-size", "manual")  # no client: keep the size we ask for
        self.run("resize-window", "-t", "t", "-x", w, "-y", h)
        self.size = tuple(int(v) for v in self.run("display", "-p", "-t", "t",
                                                   "#{window_width} #{window_height}").split())

    def run(self, *args: str) -> str:
        return subprocess.run(["tmux", "-L", self.socket, *args], check=True, capture_output=True,
                              text=True, timeout=10).stdout

    def screen(self) -> str:
        return self.run("capture-pane", "-p", "-t", "t")

    def keys(self, *keys: str) -> None:
        self.run("send-keys", "-t", "t", *keys)

    def wait_for(self, pattern: str, timeout: float) -> float | None:
        """Seconds until ``pattern`` (a regex) is on the screen, or None."""
        t0 = time.monotonic()
        try:
            waits.until_sync(lambda: re.search(pattern, self.screen(), re.S), timeout, pattern)
        except AssertionError:
            return None
        return time.monotonic() - t0

    def close(self) -> None:
        subprocess.run(["tmux", "-L", self.socket, "kill-server"], capture_output=True, timeout=10)


def test_demo_console_in_a_real_terminal(tmp_path: Path) -> None:
    teop = f"{sys.executable} -m teop_hw"
    # stdout stays the terminal (Textual sizes itself from it); the summary lands on the screen.
    cmd = (f"unset COLUMNS LINES; cd {ROOT} && {teop} tui {CONFIGS / 'demo.toml'} --time-scale 0.4 --events {tmp_path / 'e.jsonl'}; "
           "echo EXIT=$?; sleep 30")
    t0 = time.monotonic()
    pane = Pane(tmp_path, cmd)
    try:
        assert pane.size == (160, 48)
        # Robots with batteries, agents resident on robots and Gantt boxes, within seconds.
        assert pane.wait_for(r"R1 .*\d{4}.*R4 .*\d{4}", timeout=15) is not None, pane.screen()
        assert pane.wait_for(r"resident", timeout=10) is not None, pane.screen()
        assert pane.wait_for(r"│R1 +[·\s]*T1", timeout=10) is not None, pane.screen()  # a Gantt row
        assert re.search(r"R\d[→↗↑↖←↙↓↘]", pane.screen()), "no robot on the floor"
        shown_s = time.monotonic() - t0
        print(f"robots, batteries, agents, floor and Gantt on screen {shown_s:.2f} s after start")
        assert shown_s < 10.0  # 5 s is the target on an idle machine; CI shares 2 cores
        # the header names the embedded site's Zenoh endpoint (for teop fleet / teop edit --connect)
        assert pane.wait_for(r"zenoh tcp/127\.0\.0\.1:\d+", timeout=5) is not None, pane.screen()
        pane.keys("s")
        assert pane.wait_for("Submit jobs", timeout=5) is not None, pane.screen()
        for keys in ("rush", "Tab", "T1 T2 T3 T4 T5", "Enter"):  # as a person types: focus moves first
            pane.keys(keys)
            time.sleep(0.3)  # the behaviour under test: a person's typing pace
        assert pane.wait_for("accepted: rush", timeout=10) is not None, pane.screen()
        pane.keys("d")
        assert pane.wait_for(r"Drain R1\?", timeout=5) is not None, pane.screen()
        pane.keys("n")
        pane.keys("2")  # the jobs tab
        assert pane.wait_for(r"rush\s", timeout=5) is not None, pane.screen()
        pane.keys("q")
        assert pane.wait_for(r"EXIT=\d", timeout=30) is not None, pane.screen()
        summary = pane.screen()
        assert "site demo:" in summary and "events:" in summary, summary
        assert "Traceback" not in summary
    finally:
        pane.close()
