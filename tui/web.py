"""The console in a browser: ``teop tui ... --web`` serves it with textual-serve.

textual-serve runs one console process per browser tab and pipes its screen over a websocket
(textual_serve/server.py ``Server.handle_websocket``, app_service.py ``AppService``), so each tab
is an ordinary console attached to the site with ``--connect`` (or showing a log with
``--replay``): the site itself runs once, in the serving process or elsewhere.

Loopback by default. Another address is served only over HTTPS with the site's keys (this
PC's certificate, and a client certificate from the site's CA asked of every browser), or
over plain HTTP when the operator says ``--insecure``, as the daemons' plain-TCP note warns.
"""

from __future__ import annotations

import asyncio
import ipaddress
import shlex
import signal
import socket
import ssl
import sys
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Sequence

from teop_hw.errors import ConfigError
from teop_hw.keys import site_security
from teop_hw.model import Site

DEFAULT_BIND = "127.0.0.1:8000"


@dataclass(frozen=True)
class WebOptions:
    """Where and how the console is served (parsed from ``--bind`` and ``--insecure``)."""

    host: str
    port: int
    ssl: ssl.SSLContext | None = None

    @property
    def url(self) -> str:
        host = self.host
        if host in ("0.0.0.0", "::", ""):  # the browser needs a name it can reach, not "any"
            host = socket.getfqdn()
        if ":" in host:
            host = f"[{host}]"
        return f"{'https' if self.ssl else 'http'}://{host}:{self.port}"


def _is_loopback(host: str) -> bool:
    if host == "localhost":
        return True
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return False


def web_options(site: Site, bind: str, *, insecure: bool = False) -> WebOptions:
    """Check ``--bind`` against the site's security: loopback, the site's TLS keys, or ``--insecure``."""
    host, sep, port_s = bind.rpartition(":")
    host = host.strip("[]")
    if not sep or not host or not port_s.isdigit() or not 0 <= int(port_s) <= 65535:
        raise ConfigError("<command line>", "--bind", f"{bind!r} is not HOST:PORT (e.g. {DEFAULT_BIND})")
    port = int(port_s)
    if _is_loopback(host):
        return WebOptions(host, port)
    spec = site_security(site)
    if spec.on and spec.tls and spec.keys is not None:
        return WebOptions(host, port, _tls_context(spec.keys))
    if insecure:
        return WebOptions(host, port)
    raise ConfigError("<command line>", "--bind",
                      f"{host} is reachable from the network: anyone who reaches it can steer this site's "
                      "robots; set [security] keys and tls = true in the site file (HTTPS with the site's "
                      "certificates) or say --insecure")


def _tls_context(keys: Path) -> ssl.SSLContext:
    """HTTPS with this PC's certificate; a browser must show a certificate from the site's CA."""
    ctx = ssl.create_default_context(ssl.Purpose.CLIENT_AUTH)
    try:
        ctx.load_cert_chain(keys / "tls.crt", keys / "tls.key")
        ctx.load_verify_locations(keys / "ca.crt")
    except (OSError, ssl.SSLError) as exc:
        raise ConfigError(str(keys), "tls.crt/tls.key/ca.crt", f"cannot load for HTTPS: {exc}") from None
    ctx.verify_mode = ssl.CERT_REQUIRED
    return ctx


def console_command(site: Site, *, connect: Sequence[str] = (), replay: Path | None = None,
                    time_scale: float = 1.0) -> str:
    """The shell command each browser tab runs: this Python's console, attached or on a log."""
    if not Path(site.path).is_file():
        raise ConfigError("<command line>", "SITE.toml", "--web needs the site's file (each tab loads it)")
    argv = [sys.executable, "-m", "teop_hw", "tui", "--site", str(Path(site.path).resolve()),
            "--time-scale", repr(time_scale)]
    if replay is not None:
        argv += ["--replay", str(replay.resolve())]
    for ep in connect:
        argv += ["--connect", ep]
    return shlex.join(argv)


def _server(command: str, title: str, opts: WebOptions) -> Any:
    try:
        from textual_serve.server import Server
    except ImportError:
        raise ConfigError("<command line>", "--web", "needs textual-serve: pip install 'teop-hw[web]'") from None

    class _Server(Server):  # type: ignore[misc]
        async def on_startup(self, app: Any) -> None:  # our one line instead of its banner
            print(f"console for {title} in a browser: {self.public_url} (Ctrl-C stops)", flush=True)

    return _Server(command, host=opts.host, port=opts.port, title=title, public_url=opts.url)


async def serve(command: str, title: str, opts: WebOptions, stop: asyncio.Event | None = None) -> None:
    """Serve the console until Ctrl-C / SIGTERM (or ``stop`` is set); tabs still open are closed."""
    from aiohttp import web

    server = _server(command, title, opts)
    app = await server._make_app()  # its routes (/, /ws, /static) without its own loop and signals
    runner = web.AppRunner(app, handle_signals=False)
    await runner.setup()
    try:
        await web.TCPSite(runner, opts.host, opts.port, ssl_context=opts.ssl).start()
    except OSError as exc:
        await runner.cleanup()
        raise ConfigError("<command line>", "--bind", f"cannot listen on {opts.host}:{opts.port}: "
                                                      f"{exc.strerror or exc}") from None
    stop = stop or asyncio.Event()
    loop = asyncio.get_running_loop()
    for sig in (signal.SIGINT, signal.SIGTERM):
        loop.add_signal_handler(sig, stop.set)
    try:
        await stop.wait()
    finally:
        for sig in (signal.SIGINT, signal.SIGTERM):
            loop.remove_signal_handler(sig)
        await runner.cleanup()  # closes the websockets: each tab's console process is stopped
