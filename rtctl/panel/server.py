"""``rtctl panel``: the page, served by rtctl itself with Bokeh's server, on loopback by default.

``rtctl panel [--socket PATH | --run DIR] [--port N] [--bind ADDR] [--allow-remote]``

Everything the page loads comes from this server: BokehJS from Bokeh's own static route
(resources "server", forced whatever ``BOKEH_RESOURCES`` says: the rig PC has no internet),
the data over the page's websocket. Loopback (127.0.0.1, port 8765) unless ``--bind`` names
another address, which needs ``--allow-remote``; from another machine, an SSH tunnel
(``ssh -L 8765:127.0.0.1:8765 rig``) keeps it on loopback. On loopback the websocket takes
pages of loopback origins only (any port: the tunnel's), so that no other web site open in
the browser can read the rig through it.

At the start it prints the URL with a token (``secrets.token_urlsafe``, as Jupyter does),
kept as :attr:`PanelServer.token`: the page's writes (the tuning form, the captures) need
it; watching does not. It runs at an ordinary priority: the daemon's writer process, which
serves the tap, and its helper threads run above every ordinary process (``loop.helper_priority``,
SCHED_FIFO), so the panel need not step aside for them; at nice 10 it lost its core to the
browsers beside it and a page's data came later (one page on the run's 2 cores, tick to page
p50: 204 ms at nice 10, 146-176 ms at nice 0 in three runs). Bad input (both --socket and --run, a missing run folder, a port in use, a
non-loopback --bind without --allow-remote, no daemon's socket to be found) is one line on
stderr and exit status 2. SIGTERM or Ctrl-C stops it (exit 0). Not real-time: a process of
its own, which nothing of the daemon imports.
"""

from __future__ import annotations

import errno
import ipaddress
import logging
import os
import secrets
import signal
import socket
import stat
import sys
from pathlib import Path

__all__ = ["PanelServer", "PanelError", "panel_main", "DEFAULT_PORT", "LOOPBACK_ORIGINS", "is_loopback"]

DEFAULT_PORT = 8765
LOOPBACK_ORIGINS = ("localhost:*", "127.0.0.1:*", "[::1]:*")


class PanelError(Exception):
    """Bad input to ``rtctl panel``: its text is the one line shown (exit status 2)."""


class _OneLineForABadRequest(logging.Filter):
    """A websocket request that is not Bokeh's (no ``bokeh`` subprotocol, a bad token
    header) makes Bokeh's handler raise, and Tornado logs it with a traceback: in the
    journal, one line instead (a scan of the port must not read as a crash)."""

    def filter(self, record: logging.LogRecord) -> bool:
        from bokeh.protocol.exceptions import ProtocolError

        exc = record.exc_info[1] if record.exc_info else None
        if isinstance(exc, ProtocolError):
            record.msg, record.args = "refused a websocket request that is not a Bokeh page's: %s", (exc,)
            record.exc_info = record.exc_text = None
        return True


def is_loopback(address: str) -> bool:
    """``address`` names this machine only (127.0.0.0/8, ::1, localhost)."""
    if address == "localhost":
        return True
    try:
        return ipaddress.ip_address(address).is_loopback
    except ValueError:
        return False


def _host_for_url(address: str) -> str:
    if address in ("0.0.0.0", "::", ""):
        return socket.gethostname()
    return f"[{address}]" if ":" in address else address


class PanelServer:
    """Bokeh's server for ``source``'s page on ``address:port`` (0: a free port, then
    :attr:`port` says which). Raises PanelError when the address cannot be bound."""

    def __init__(self, source, *, address: str = "127.0.0.1", port: int = DEFAULT_PORT,
                 allow_remote: bool = False) -> None:
        from bokeh.application import Application
        from bokeh.application.handlers.function import FunctionHandler
        from bokeh.server.server import BaseServer
        from bokeh.server.tornado import BokehTornado
        from bokeh.settings import settings
        from tornado import netutil
        from tornado.httpserver import HTTPServer
        from tornado.ioloop import IOLoop

        from rtctl.panel.page import Page

        settings.resources.set_value("server")        # BokehJS from this server, never a CDN
        os.environ.pop("BOKEH_ALLOW_WS_ORIGIN", None)  # it would replace the origins below
        self.source, self.address = source, address
        self.token = secrets.token_urlsafe(24)
        try:
            self.sockets = netutil.bind_sockets(port, address)
        except OSError as exc:
            if exc.errno == errno.EADDRINUSE:
                raise PanelError(f"port {port} on {address} is in use (another rtctl panel?): give another "
                                 f"--port, or --port 0 for a free one") from None
            raise PanelError(f"cannot serve on {address}:{port}: {exc.strerror or exc}") from None
        self.port = self.sockets[0].getsockname()[1]
        origins = ["*"] if allow_remote else list(LOOPBACK_ORIGINS)
        app = Application(FunctionHandler(lambda doc: Page(doc, source, self.token)))
        self.tornado = BokehTornado({"/": app}, extra_websocket_origins=origins,
                                    absolute_url=f"http://{_host_for_url(address)}:{self.port}")
        logging.getLogger("tornado.application").addFilter(_OneLineForABadRequest())
        self.http = HTTPServer(self.tornado, xheaders=False)
        self.http.add_sockets(self.sockets)
        self.loop = IOLoop.current()
        self.server = BaseServer(self.loop, self.tornado, self.http)

    @property
    def url(self) -> str:
        return f"http://{_host_for_url(self.address)}:{self.port}/?token={self.token}"

    def serve(self) -> None:
        """Serve until SIGTERM or SIGINT; then stop the source's subscriptions."""
        def stop(*_):
            self.loop.add_callback_from_signal(self._stop)

        old = {s: signal.signal(s, stop) for s in (signal.SIGTERM, signal.SIGINT)}
        try:
            self.server.start()
            self.loop.start()
        finally:
            for s, h in old.items():
                signal.signal(s, h)
            self.source.close()

    def _stop(self) -> None:
        self.server.stop()
        self.loop.stop()


def _live_socket(path: str | None) -> Path:
    """The daemon's status socket: ``--socket``, else the one in the runtime folder."""
    from rtctl.runtime.status import StatusError, default_socket

    if path is None:
        try:
            return default_socket()
        except StatusError as exc:
            raise PanelError(f"{exc}; give --socket PATH to watch (or wait for) a daemon there") from None
    p = Path(path)
    if not p.parent.is_dir():
        raise PanelError(f"--socket {path}: no folder {p.parent} (the path of a daemon's status socket: "
                         f"its run's events.jsonl, event status_socket)")
    try:
        mode = p.stat().st_mode
    except FileNotFoundError:
        return p                                       # no daemon yet: the page waits for one
    except OSError as exc:
        raise PanelError(f"--socket {path}: {exc.strerror or exc}") from None
    if not stat.S_ISSOCK(mode):
        raise PanelError(f"--socket {path} is not a socket (a daemon's status socket: its run's events.jsonl, "
                         f"event status_socket)")
    return p


def panel_main(args) -> int:
    """``rtctl panel``: 0 when stopped; 2 and one line on stderr on bad input."""
    try:
        if args.socket and args.run:
            raise PanelError("give either --socket PATH (a running daemon) or --run DIR (a recorded run), not both")
        if not 0 <= args.port <= 65535:
            raise PanelError(f"--port {args.port}: give 0..65535 (0: a free one)")
        if not is_loopback(args.bind) and not args.allow_remote:
            raise PanelError(f"--bind {args.bind} serves the panel beyond this machine: give --allow-remote "
                             f"(writes then need the token)")
        if args.run:
            from rtctl.errors import ConfigError
            from rtctl.panel.replay import ReplaySource

            try:
                source = ReplaySource(args.run)
            except ConfigError as exc:
                raise PanelError(str(exc)) from None
        else:
            from rtctl.panel.live import LiveSource

            source = LiveSource(_live_socket(args.socket))
        server = PanelServer(source, address=args.bind, port=args.port, allow_remote=args.allow_remote)
    except PanelError as exc:
        print(f"rtctl panel: {exc}", file=sys.stderr)
        return 2
    source.start()
    print(f"rtctl panel: {source.title}", flush=True)
    print(f"  {server.url}", flush=True)
    print("  (the token is for the page's writes; watching needs none.  Ctrl-C stops the panel)", flush=True)
    server.serve()
    return 0
