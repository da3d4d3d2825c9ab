"""The console in a browser: ``teop tui SITE --web`` run as a real process, opened in headless
Chromium (Debian's package, driven by Playwright), operated with keys as an operator would.

What the browser shows is read back by feeding the websocket's terminal bytes, as the page
receives them, into a terminal emulator (pyte): the page draws them on a canvas (xterm.js),
which has no text to query. The screenshot of the page is kept in build/test-artifacts/."""

from __future__ import annotations

import asyncio
import base64
import json
import os
import re
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path
from typing import Any, Callable

import pytest

from teop_hw.config import load_site
from teop_hw.errors import ConfigError
from teop_hw.runner import free_port
from tests import waits
from tui.web import web_options

ROOT = Path(__file__).resolve().parent.parent
ARTIFACTS = ROOT / "build" / "test-artifacts"
CHROMIUM = next((p for p in (shutil.which("chromium"), shutil.which("chromium-browser")) if p), None)

# In the page, before textual.js runs: every terminal frame the websocket brings, with when it
# arrived and when the browser next painted (requestAnimationFrame after xterm.js took it), and
# when each key went down, all on the page's clock.
HOOK = """
window.__teop = {frames: [], keys: [], size: null};
const Orig = window.WebSocket;
window.WebSocket = class extends Orig {
  constructor(url, ...rest) {
    super(url, ...rest);
    const q = new URL(url).searchParams;
    window.__teop.size = [+q.get("width"), +q.get("height")];
    this.addEventListener("message", (e) => {
      if (typeof e.data === "string") return;
      const u = new Uint8Array(e.data);
      let s = "";
      for (let i = 0; i < u.length; i += 8192) s += String.fromCharCode.apply(null, u.subarray(i, i + 8192));
      const rec = [performance.now(), btoa(s), 0];
      window.__teop.frames.push(rec);
      requestAnimationFrame(() => requestAnimationFrame(() => { rec[2] = performance.now(); }));
    });
  }
};
window.addEventListener("keydown", (e) => window.__teop.keys.push([performance.now(), e.key]), true);
"""


def _needs() -> str | None:
    """Why the browser test cannot run here, or None."""
    for mod in ("playwright", "pyte", "textual_serve"):
        try:
            __import__(mod)
        except ImportError:
            return f"needs the Python package {mod} (make test installs it)"
    if CHROMIUM is None:
        return "needs Debian's chromium (make test installs it with apt-get when root)"
    return None


class BrowserScreen:
    """The terminal the page shows, rebuilt from the frames the page received."""

    def __init__(self, page: Any) -> None:
        import pyte

        self.page = page
        self.screen: Any = None
        self.stream: Any = None
        self.pyte = pyte
        self.read = 0  # frames fed so far
        self.arrived = 0.0  # page time the frame that satisfied the last wait arrived

    async def _feed(self) -> None:
        if self.screen is None:
            size = await self.page.evaluate("window.__teop.size")
            if not size:
                return
            self.screen = self.pyte.Screen(max(size[0], 80), max(size[1], 24))
            self.stream = self.pyte.ByteStream(self.screen)

    async def wait(self, cond: Callable[[str], bool], timeout: float = 30.0, after: float = 0.0) -> float:
        """Wait until the screen's text satisfies ``cond``; returns the page time the browser painted
        the first frame (arrived after page time ``after``) that made it true."""
        end = time.monotonic() + timeout
        while True:
            await self._feed()
            if self.screen is not None:
                # Every frame that came (their bytes dropped in the page once read; the paint times stay).
                frames = await self.page.evaluate(
                    f"window.__teop.frames.slice({self.read}).map((f, i) => {{"
                    f" const r = [f[0], f[1]]; window.__teop.frames[{self.read} + i][1] = ''; return r; }})")
                for arrived, data in frames:
                    k = self.read
                    self.read += 1
                    self.stream.feed(base64.b64decode(data))
                    if arrived >= after and cond(self.text):
                        self.arrived = arrived
                        return await self._painted(k, arrived)
                if not frames and after == 0.0 and cond(self.text):
                    return 0.0
            if time.monotonic() > end:
                raise AssertionError(f"the browser never showed it; the screen was:\n{self.text}")
            await asyncio.sleep(0.02)  # this poll reads the page's frames between sleeps (waits.until cannot return a paint time)

    async def _painted(self, k: int, arrived: float) -> float:
        """When the browser painted frame ``k`` (the second animation frame after it came)."""
        painted = await waits.until(lambda: self.page.evaluate(f"window.__teop.frames[{k}][2]"), 5.0,
                                    f"frame {k} (arrived at {arrived:.0f} ms) painted")
        return float(painted)

    @property
    def text(self) -> str:
        return "\n".join(self.screen.display) if self.screen is not None else ""

    def row_bg(self, robot: str) -> str:
        """The background of the robot's name cell in the robots table (the cursor row's is its own)."""
        for y, ln in enumerate(self.screen.display if self.screen is not None else []):
            m = re.search(rf"│\s*({robot})\s", ln)
            if m:
                return str(self.screen.buffer[y][m.start(1)].bg)
        return ""

    def row(self, robot: str) -> str:
        return next((ln for ln in self.text.splitlines() if re.search(rf"│\s*{robot}\s", ln)), "")


def _robots_with_batteries(text: str) -> bool:
    rows = {m.group(1): m.group(2) for m in re.finditer(r"│\s*(R[1-4])\s+S\S*.*?(\d{4})\s", text)}
    return sorted(rows) == ["R1", "R2", "R3", "R4"]


def records_of(events: Path) -> list[dict[str, Any]]:
    return [json.loads(ln) for ln in events.read_text().splitlines() if ln.strip()]


def _pct(values: list[float], q: float) -> float:
    s = sorted(values)
    return s[min(len(s) - 1, int(len(s) * q))]


@pytest.mark.slow
@pytest.mark.timeout(240)
async def test_the_console_in_headless_chromium_drains_a_robot(tmp_path) -> None:
    if (why := _needs()) is not None:
        pytest.skip(why)
    from playwright.async_api import async_playwright

    port, events = free_port(), tmp_path / "events.jsonl"
    env = dict(os.environ, PYTHONPATH=str(ROOT))
    server = subprocess.Popen(
        [sys.executable, "-m", "teop_hw", "tui", str(ROOT / "configs" / "demo.toml"), "--web",
         "--bind", f"127.0.0.1:{port}", "--events", str(events), "--time-scale", "2"],
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env, cwd=tmp_path)
    try:
        assert server.stdout is not None
        line = await asyncio.wait_for(asyncio.to_thread(server.stdout.readline), 60)
        assert f"http://127.0.0.1:{port}" in line, line
        async with async_playwright() as pw:
            browser = await pw.chromium.launch(executable_path=CHROMIUM, args=["--no-sandbox"])
            page = await browser.new_page(viewport={"width": 1600, "height": 1000})
            await page.add_init_script(HOOK)
            await page.goto(f"http://127.0.0.1:{port}/", wait_until="domcontentloaded")
            shown = BrowserScreen(page)
            await shown.wait(_robots_with_batteries, timeout=60)
            await page.locator(".textual-terminal").click()  # keys go to the terminal

            # Key to screen: a tab key, until the browser painted that tab (Jobs, then Overview).
            latencies: list[float] = []
            to_page: list[float] = []
            for i in range(20):
                key, want = ("2", "Jobs") if i % 2 == 0 else ("1", "Overview")
                await page.keyboard.press(key)
                down = (await page.evaluate("window.__teop.keys"))[-1][0]
                painted = await shown.wait(
                    lambda t, want=want: ("│ Robots" in t) == (want == "Overview") and "job " in t.lower(),
                    after=down, timeout=30)
                latencies.append(painted - down)
                to_page.append(shown.arrived - down)  # key -> the console's answer reached the page
            p50, p90 = _pct(latencies, 0.5), _pct(latencies, 0.9)
            print(f"browser key-to-screen, tab keys ({len(latencies)}): p50 {p50:.0f} ms, p90 {p90:.0f} ms")

            # The lightest key: the cursor moving in the robots table (back on the overview, R1 selected).
            await asyncio.sleep(1.0)  # the table takes the focus after the tab is painted: the cursor's focused colour
            await shown.wait(lambda t: shown.row_bg("R1") != "", timeout=10)
            await asyncio.sleep(0.5)  # the page's frames of that repaint arrive: nothing to wait on but their end
            await shown.wait(lambda t: True, timeout=10)  # every frame so far read
            cursor = shown.row_bg("R1")
            assert cursor != shown.row_bg("R2"), (cursor, shown.text)
            arrows: list[float] = []
            for i in range(20):
                key, want = ("ArrowDown", "R2") if i % 2 == 0 else ("ArrowUp", "R1")
                await page.keyboard.press(key)
                down = (await page.evaluate("window.__teop.keys"))[-1][0]
                try:
                    painted = await shown.wait(lambda t, want=want: shown.row_bg(want) == cursor, after=down,
                                               timeout=10)
                except AssertionError:
                    raise AssertionError(f"arrow {i}: cursor {cursor}, rows "
                                         f"{[shown.row_bg(r) for r in ('R1', 'R2', 'R3', 'R4')]}") from None
                arrows.append(painted - down)
            a50, a90 = _pct(arrows, 0.5), _pct(arrows, 0.9)
            print(f"browser key-to-screen, arrow keys ({len(arrows)}): p50 {a50:.0f} ms, p90 {a90:.0f} ms")
            ARTIFACTS.mkdir(parents=True, exist_ok=True)
            (ARTIFACTS / "web-latency.json").write_text(json.dumps(
                {"tab_keys": {"keys": len(latencies), "p50_ms": round(p50, 1), "p90_ms": round(p90, 1),
                              "samples_ms": [round(x, 1) for x in latencies],
                              "to_page_ms": [round(x, 1) for x in to_page]},
                 "arrow_keys": {"keys": len(arrows), "p50_ms": round(a50, 1), "p90_ms": round(a90, 1),
                                "samples_ms": [round(x, 1) for x in arrows]},
                 "load_average": os.getloadavg()}))

            # The robots table has the focus from the start: arrow down to R2, drain it, confirm.
            await page.keyboard.press("ArrowDown")
            await page.keyboard.press("d")
            await shown.wait(lambda t: "Drain R2?" in t, timeout=10)
            await page.keyboard.press("y")
            # The site's acknowledgement: at once if R2 is free, else after the job it is booked for.
            await shown.wait(lambda t: re.search(r"R2 (left the pool|leaves the pool after its job)", t) is not None,
                             timeout=30)
            await page.screenshot(path=str(ARTIFACTS / "web-console.png"))  # with the acknowledgement shown
            await shown.wait(lambda t: re.search(r"\bout \(operator\)", shown.row("R2")) is not None, timeout=90)
            assert all(re.search(r"\bin\s*│", shown.row(r)) for r in ("R1", "R3", "R4")), shown.text
            await browser.close()
    finally:
        server.send_signal(signal.SIGINT)
        out, err = await asyncio.to_thread(server.communicate, timeout=60)
    # Ctrl-C ends the run as quitting the console does: jobs still open fail with that reason (exit 1).
    assert server.returncode in (0, 1) and "site demo:" in out, (server.returncode, out, err)
    failed = {str(r.get("reason")) for r in records_of(events) if r.get("kind") == "job_failed"}
    assert failed <= {"the operator closed the console before it finished"}, failed
    assert "Traceback" not in err, err
    records = records_of(events)
    orders = [r for r in records if r.get("kind") == "operator_order" and r.get("op") == "drain"]
    assert [r["robot"] for r in orders] == ["R2"], orders
    assert re.fullmatch(r"R2 (left the pool|leaves the pool after its job.*)", str(orders[0].get("applied"))), orders
    assert any(r.get("kind") == "robot_left" and r.get("robot") == "R2" and r.get("reason") == "operator"
               for r in records)
    from teop_hw.checker import check_records
    assert check_records(records).ok, check_records(records).violations


def test_web_binds_loopback_only_unless_tls_or_insecure(tmp_path) -> None:
    site = load_site(ROOT / "configs" / "demo.toml")
    assert web_options(site, "127.0.0.1:8000").ssl is None
    assert web_options(site, "[::1]:8000").host == "::1"
    with pytest.raises(ConfigError, match="--bind.*reachable from the network.*--insecure"):
        web_options(site, "0.0.0.0:8000")
    assert web_options(site, "0.0.0.0:8000", insecure=True).ssl is None
    with pytest.raises(ConfigError, match="--bind.*not HOST:PORT"):
        web_options(site, "8000")
    cli = subprocess.run([sys.executable, "-m", "teop_hw", "tui", str(ROOT / "configs" / "demo.toml"), "--web",
                          "--bind", "10.1.2.3:8000"], capture_output=True, text=True, timeout=60,
                         env=dict(os.environ, PYTHONPATH=str(ROOT)), cwd=tmp_path)
    assert cli.returncode == 2 and "Traceback" not in cli.stderr
    assert cli.stderr.strip().count("\n") == 0 and "--insecure" in cli.stderr, cli.stderr


async def test_another_address_is_https_with_the_sites_keys_and_asks_a_client_certificate(tmp_path) -> None:
    import ssl

    import aiohttp

    from teop_hw.keys import init, issue
    from tui.web import WebOptions, serve

    keys = tmp_path / "keys"
    init(keys, "teop/web")
    issue(keys, "op", roles=["operator"], hosts=["127.0.0.1"])
    issue(keys, "browser", roles=["operator"])
    text = (ROOT / "configs" / "demo.toml").read_text()
    site_file = tmp_path / "site.toml"
    site_file.write_text(text + f'\n[security]\nmode = "sign"\nkeys = "{keys / "op"}"\ntls = true\n')
    site = load_site(site_file)
    opts = web_options(site, "0.0.0.0:8443")
    assert opts.ssl is not None and opts.ssl.verify_mode == ssl.CERT_REQUIRED and opts.url.startswith("https://")
    port = free_port()
    stop = asyncio.Event()
    server = asyncio.ensure_future(serve("true", site.name, WebOptions("127.0.0.1", port, opts.ssl), stop))
    try:
        client = ssl.create_default_context(cafile=str(keys / "ca.crt"))
        client.check_hostname = False  # the name is the PC's; the chain is what is checked here
        async with aiohttp.ClientSession() as http:
            refused = ""
            for _ in range(100):  # until it listens
                try:
                    async with http.get(f"https://127.0.0.1:{port}/", ssl=client) as resp:
                        pytest.fail(f"served without a client certificate: {resp.status}")
                except (aiohttp.ClientSSLError, ssl.SSLError) as exc:
                    refused = repr(exc)  # refused in the handshake: no certificate from the site's CA
                    break
                except aiohttp.ClientConnectorError:
                    await asyncio.sleep(0.05)  # not listening yet
                except aiohttp.ClientError as exc:  # TLS 1.3: the refusal comes with the first read
                    refused = repr(exc)
                    break
            assert refused, "never refused: the server never listened"
            client.load_cert_chain(keys / "browser" / "tls.crt", keys / "browser" / "tls.key")
            async with http.get(f"https://127.0.0.1:{port}/", ssl=client) as resp:
                assert resp.status == 200 and "textual-terminal" in await resp.text()
    finally:
        stop.set()
        await server
