"""``rtctl panel``: the page, served by rtctl itself with Bokeh's server, on loopback by default.

``rtctl panel [--socket PATH | --run DIR] [--port N] [--bind ADDR] [--allow-remote [--allow-origin HOST:PORT ...]]
[--certfile PEM --keyfile PEM]``

Everything the page loads comes from this server: BokehJS from Bokeh's own static route
(resources "server", forced whatever ``BOKEH_RESOURCES`` says: the rig PC has no internet),
the data over the page's websocket. Loopback (127.0.0.1, port 8765) unless ``--bind`` names
another address, which needs ``--allow-remote``; from another machine, an SSH tunnel
(``ssh -L 8765:127.0.0.1:8765 rig``) keeps it on loopback. On loopback the websocket takes
pages of loopback origins only (any port: the tunnel's), so that no other web site open in
the browser can read the rig through it; with ``--allow-remote``, pages of the bound
host:port only (for 0.0.0.0 or ::, this machine's name at the port) and of each
``--allow-origin HOST:PORT`` given by hand. ``--certfile``/``--keyfile`` serve it over TLS
(https, wss); without them a remote panel is plain HTTP, token and data in clear.

Who may watch: TCP carries no credentials, so on loopback any local user could read the rig
through a panel that served every page, while the status socket lets only its group. So
every page needs a token, as Jupyter's do (``secrets.token_urlsafe``, compared in constant
time), and the panel prints two URLs at the start: the tuning one (:attr:`PanelServer.token`:
watch, tune, capture) and the watching one (:attr:`PanelServer.watch_token`: watch only).
Only its user sees them (its terminal, its journal), who hands them on as they choose. A
request without either (the page, ``autoload.js``, the metadata) is refused with 403 before
any session is made (:func:`token_auth`), and the websocket takes only a session token that
this server signed for such a request (Bokeh's ``sign_sessions``, with a key of the
process's own): a client that makes up a session id gets no document. (Tornado also takes a
websocket whose Origin is the very Host it asked for: the panel's own page at whatever name
the browser reached it; a page of another site that got there by DNS rebinding still needs
the token.)

It runs at an ordinary priority: the daemon's writer process, which
serves the tap, and its helper threads run above every ordinary process (``loop.helper_priority``,
SCHED_FIFO), so the panel need not step aside for them; at nice 10 it lost its core to the
browsers beside it and a page's data came later (one page on the run's 2 cores, tick to page
p50: 204 ms at nice 10, 146-176 ms at nice 0 in three runs). Bad input (both --socket and --run, a missing run folder, a port in use, a
non-loopback --bind without --allow-remote, no daemon's socket to be found) is one line on
stderr and exit status 2, as is a --certfile/--keyfile pair that does not load. SIGTERM or
Ctrl-C stops it (exit 0). Not real-time: a process of its own, which nothing of the daemon
imports.
"""

from __future__ import annotations

import errno
import ipaddress
import logging
import os
import re
import secrets
import signal
import socket
import ssl
import stat
import sys
from pathlib import Path

__all__ = ["PanelServer", "PanelError", "panel_main", "DEFAULT_PORT", "LOOPBACK_ORIGINS", "is_loopback",
           "token_auth", "origins_for"]

DEFAULT_PORT = 8765
LOOPBACK_ORIGINS = ("localhost:*", "127.0.0.1:*", "[::1]:*")
NO_TOKEN_403 = ("this panel serves a page only with its token: open one of the URLs that rtctl panel printed "
                "(?token=...)")
_ORIGIN = re.compile(r"^(\[[0-9a-fA-F:.]+\]|[A-Za-z0-9.-]+):([0-9]{1,5}|\*)$")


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


class _OneLineForAForeignOrigin(logging.Filter):
    """Bokeh's refusal of a foreign origin names its own command's options: the panel's instead."""

    def filter(self, record: logging.LogRecord) -> bool:
        if str(record.msg).startswith("Refusing websocket connection from Origin"):
            origin = record.args[0] if record.args else "?"
            record.msg, record.args = ("refused a websocket from origin %s: not this panel's (rtctl panel "
                                       "--allow-origin HOST:PORT takes another)"), (origin,)
        return True


def token_auth(tokens: dict[str, str]):
    """Bokeh's auth provider for the panel (an ``AuthProvider``): a page (its HTML,
    ``autoload.js``, the metadata) is served only to a request whose ``?token=`` is one of
    ``tokens``, else 403 and no session is made; the websocket is guarded by Bokeh's signed
    session token (made only for such a request) and the origin rule."""
    from bokeh.server.auth_provider import AuthProvider
    from bokeh.server.views.ws import WSHandler
    from tornado.web import HTTPError

    from rtctl.panel.page import access_of

    def get_user(handler):
        if isinstance(handler, WSHandler):
            return "websocket"                 # its session token is checked by Bokeh (signed)
        access = access_of(handler.get_argument("token", None), tokens)
        if access is None:
            raise HTTPError(403, reason=NO_TOKEN_403)
        return access

    class TokenAuth(AuthProvider):
        @property
        def get_user(self):
            return get_user

        @property
        def get_login_url(self):
            return lambda handler: "/"         # never used: get_user refuses with 403 itself

    return TokenAuth()


def origins_for(address: str, port: int, allow_remote: bool, extra: list[str]) -> list[str]:
    """The websocket's origins: on loopback without --allow-remote any loopback port (the
    panel's own or an SSH tunnel's); else the bound host:port (this machine's names for a
    wildcard address); each ``--allow-origin`` after. Raises PanelError for a malformed one."""
    for o in extra:
        if not _ORIGIN.match(o) or (not o.endswith(":*") and not 0 < int(o.rsplit(":", 1)[1]) <= 65535):
            raise PanelError(f"--allow-origin {o}: give HOST:PORT (e.g. rig.lab:8765, [fe80::1]:8765) as the "
                             f"browser's address bar shows the panel")
    if not allow_remote and is_loopback(address):
        return [*LOOPBACK_ORIGINS, *extra]
    if address in ("0.0.0.0", "::", ""):
        names = dict.fromkeys(n.lower() for n in (socket.gethostname(), socket.getfqdn()) if n and not is_loopback(n))
        own = [f"{n}:{port}" for n in names]
    else:
        own = [f"{_host_for_url(address)}:{port}"]
    return [*own, *extra]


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
                 allow_remote: bool = False, allow_origins: list[str] | tuple = (),
                 certfile: str | None = None, keyfile: str | None = None) -> None:
        from bokeh.application import Application
        from bokeh.application.handlers.function import FunctionHandler
        from bokeh.server.server import BaseServer
        from bokeh.server.tornado import BokehTornado
        from bokeh.settings import settings
        from bokeh.util.token import generate_secret_key
        from tornado import netutil
        from tornado.httpserver import HTTPServer
        from tornado.ioloop import IOLoop

        from rtctl.panel.page import TUNE, WATCH, Page

        settings.resources.set_value("server")        # BokehJS from this server, never a CDN
        os.environ.pop("BOKEH_ALLOW_WS_ORIGIN", None)  # it would replace the origins below
        self.source, self.address = source, address
        self.token = secrets.token_urlsafe(24)        # watch, tune and capture
        self.watch_token = secrets.token_urlsafe(24)  # watch only
        tokens = {TUNE: self.token, WATCH: self.watch_token}
        self.tls = _tls_context(certfile, keyfile)
        try:
            self.sockets = netutil.bind_sockets(port, address)
        except OSError as exc:
            if exc.errno == errno.EADDRINUSE:
                raise PanelError(f"port {port} on {address} is in use (another rtctl panel?): give another "
                                 f"--port, or --port 0 for a free one") from None
            raise PanelError(f"cannot serve on {address}:{port}: {exc.strerror or exc}") from None
        self.port = self.sockets[0].getsockname()[1]
        try:
            self.origins = origins_for(address, self.port, allow_remote, list(allow_origins))
        except PanelError:
            for s in self.sockets:
                s.close()
            raise
        app = Application(FunctionHandler(lambda doc: Page.for_session(doc, source, tokens)))
        self.tornado = BokehTornado({"/": app}, extra_websocket_origins=self.origins,
                                    absolute_url=f"{self.scheme}://{_host_for_url(address)}:{self.port}",
                                    auth_provider=token_auth(tokens),
                                    sign_sessions=True, secret_key=generate_secret_key().encode())
        logging.getLogger("tornado.application").addFilter(_OneLineForABadRequest())
        logging.getLogger("bokeh.server.views.ws").addFilter(_OneLineForAForeignOrigin())
        self.http = HTTPServer(self.tornado, xheaders=False, ssl_options=self.tls)
        self.http.add_sockets(self.sockets)
        self.loop = IOLoop.current()
        self.server = BaseServer(self.loop, self.tornado, self.http)

    @property
    def scheme(self) -> str:
        return "https" if self.tls is not None else "http"

    @property
    def url(self) -> str:
        """The page that watches, tunes and captures."""
        return f"{self.scheme}://{_host_for_url(self.address)}:{self.port}/?token={self.token}"

    @property
    def watch_url(self) -> str:
        """The page that watches only (its writes refused)."""
        return f"{self.scheme}://{_host_for_url(self.address)}:{self.port}/?token={self.watch_token}"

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


def _tls_context(certfile: str | None, keyfile: str | None) -> ssl.SSLContext | None:
    """The TLS context of ``--certfile``/``--keyfile`` (both or neither); PanelError in one
    line for a pair that does not load."""
    if certfile is None and keyfile is None:
        return None
    if certfile is None or keyfile is None:
        raise PanelError("give both --certfile PEM and --keyfile PEM (TLS), or neither (plain HTTP)")
    for option, path in (("--certfile", certfile), ("--keyfile", keyfile)):
        if not Path(path).is_file():
            raise PanelError(f"{option} {path}: no such file (a PEM file: the certificate, its private key)")
    ctx = ssl.create_default_context(ssl.Purpose.CLIENT_AUTH)

    def _no_passphrase():
        raise PanelError(f"--keyfile {keyfile}: the key is encrypted (a passphrase); give the panel an "
                         f"unencrypted key (openssl pkey -in KEY -out KEY.pem), readable by its user only")
    try:
        ctx.load_cert_chain(certfile, keyfile, password=_no_passphrase)   # never a prompt on the terminal
    except (ssl.SSLError, OSError) as exc:
        why = getattr(exc, "reason", None) or getattr(exc, "strerror", None) or str(exc)
        raise PanelError(f"--certfile {certfile} --keyfile {keyfile}: not a certificate and its private key "
                         f"in PEM ({why})") from None
    return ctx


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
            raise PanelError(f"--bind {args.bind} serves the panel beyond this machine: give --allow-remote, or keep "
                             f"it on loopback and reach it through an SSH tunnel (ssh -L)")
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
        server = PanelServer(source, address=args.bind, port=args.port, allow_remote=args.allow_remote,
                             allow_origins=args.allow_origin or [], certfile=args.certfile, keyfile=args.keyfile)
    except PanelError as exc:
        print(f"rtctl panel: {exc}", file=sys.stderr)
        return 2
    source.start()
    print(f"rtctl panel: {source.title}", flush=True)
    print(f"  {server.url}", flush=True)
    if source.live:
        print(f"  watch only: {server.watch_url}", flush=True)
    if not is_loopback(args.bind) or args.allow_origin:
        print(f"  pages of {', '.join(server.origins)} only", flush=True)
    if not is_loopback(args.bind) and server.tls is None:
        print("  plain HTTP: the token and the data cross the network in clear; an SSH tunnel "
              f"(ssh -L {server.port}:127.0.0.1:{server.port} RIG, the panel on loopback) or "
              "--certfile/--keyfile keeps them private", flush=True)
    if source.live:
        print("  (a page needs one of these tokens, the first to tune and capture: without one the panel serves "
              "nothing of the rig.  Ctrl-C stops the panel)", flush=True)
    else:
        print("  (the page needs this token: without it the panel serves nothing of the run.  Ctrl-C stops the "
              "panel)", flush=True)
    server.serve()
    return 0
