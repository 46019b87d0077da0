"""Serve the pendant to one browser at a time, behind a fresh token (``armreg console --web``).

textual-serve runs the pendant command once per websocket and relays its screen to xterm.js
in the page. It has no authentication and no limit on sessions, so this server adds both: a
request needs the token printed at start (``?token=``, then an HttpOnly cookie, as Jupyter
does), and while one browser drives the arm every other page load or websocket gets 409.
"""

from __future__ import annotations

import asyncio
import secrets
import signal
import socket
from collections.abc import Callable

from aiohttp import web
from aiohttp.typedefs import Handler
from textual_serve.server import Server

#: Seconds to wait at shutdown for the pendant app to quit once its session is closed.
SHUTDOWN_S = 10.0

FORBIDDEN = "no valid token: open the URL with ?token= that armreg console --web printed"
TAKEN = "another pendant is in control: try again when it leaves"

#: The page may load its own static files and open its websocket, nothing from elsewhere:
#: the template links a Google font, which off-line can hold the page's load event (and the
#: terminal's connection, made on load) until the DNS look-up times out.
PAGE_POLICY = ("default-src 'self'; script-src 'self' 'unsafe-inline'; "
               "style-src 'self' 'unsafe-inline'; img-src 'self' data:")

WILDCARD_HOSTS = frozenset({"", "0.0.0.0", "::"})


def public_url(host: str, port: int) -> str:
    """Return the URL a browser reaches the server at, listening on ``host``:``port``.

    The page's static and websocket URLs are built from it, and the cookie only rides on
    requests to the host the page came from, so it must be the host the user is told.
    """
    told = socket.gethostname() if host in WILDCARD_HOSTS else host
    if ":" in told:  # an IPv6 address
        told = f"[{told}]"
    return f"http://{told}:{port}"


class PendantServer(Server):
    """textual-serve's server with a token on every request and one session at a time.

    Parameters
    ----------
    command : str
        Shell command of the pendant app, run once per browser session.
    token : str
        The secret a request must carry, as ``?token=`` or in the cookie that sets.
    host : str
        Address to listen on.
    port : int
        TCP port to listen on.
    """

    def __init__(self, command: str, token: str, host: str = "127.0.0.1",
                 port: int = 8000) -> None:
        super().__init__(command, host=host, port=port, title="armreg pendant",
                         public_url=public_url(host, port))
        self.token = token
        # Cookies are per host, not per port: two pendants on one machine keep theirs apart.
        self.cookie = f"armreg-pendant-{port}"
        self._session: web.Request | None = None  # the websocket of the controlling browser
        self._free = asyncio.Event()  # set while no browser is in control
        self._free.set()

    @property
    def url(self) -> str:
        """Return the URL to open the pendant with, the token included."""
        return f"{self.public_url}/?token={self.token}"

    async def _make_app(self) -> web.Application:
        app = await super()._make_app()
        app.middlewares.append(self._guard)
        return app

    def _carries_token(self, request: web.Request) -> bool:
        offered = request.query.get("token", request.cookies.get(self.cookie, ""))
        # Bytes: compare_digest refuses str that is not ASCII, and the query is the user's.
        return secrets.compare_digest(offered.encode(), self.token.encode())

    @web.middleware
    async def _guard(self, request: web.Request, handler: Handler) -> web.StreamResponse:
        """Refuse a request without the token; given in the query, set it as a cookie.

        The page's own requests (static files, the websocket whose URL the script makes)
        carry no token, only the cookie.
        """
        if not self._carries_token(request):
            return web.Response(status=403, text=FORBIDDEN)
        response = await handler(request)
        if "token" in request.query and not response.prepared:
            response.set_cookie(self.cookie, self.token, httponly=True, samesite="Strict")
        return response

    async def handle_index(self, request: web.Request) -> web.StreamResponse:
        """Serve the page, unless another browser is in control."""
        if self._session is not None:
            return web.Response(status=409, text=TAKEN)
        response = await super().handle_index(request)
        response.headers["Content-Security-Policy"] = PAGE_POLICY
        return response

    async def handle_websocket(self, request: web.Request) -> web.WebSocketResponse:
        """Run the pendant for this browser, unless another is in control.

        The check and the claim run with no ``await`` between them, so two websockets
        opened together cannot both pass. The claim lasts until the pendant app has quit,
        so the next session never runs beside the last one's app.
        """
        if self._session is not None:
            raise web.HTTPConflict(text=TAKEN)
        self._session = request
        self._free.clear()
        try:
            return await super().handle_websocket(request)
        finally:
            self._session = None
            self._free.set()

    async def on_startup(self, app: web.Application) -> None:
        """Print nothing: :func:`serve` says the URL once the port is bound."""

    async def end_session(self) -> bool:
        """End the live session, if any; return whether its pendant app quit in time.

        textual-serve's websocket handler, cancelled, closes the websocket and tells the
        app to quit. This must run before the server shuts down: from then on aiohttp drops
        what the browser sends, its answer to the close too, and the close waits it out.
        """
        if self._session is not None:
            self._session.task.cancel()
        try:
            await asyncio.wait_for(self._free.wait(), SHUTDOWN_S)
        except TimeoutError:
            return False
        return True

    async def run_until_stopped(self, say: Callable[[str], None]) -> None:
        """Listen, ``say`` the URL, and serve until SIGINT or SIGTERM.

        Parameters
        ----------
        say : Callable[[str], None]
            Shown the one line with the URL, once the port is bound (a busy port fails
            before any URL is shown).
        """
        stopped = asyncio.Event()
        loop = asyncio.get_running_loop()
        for signum in (signal.SIGINT, signal.SIGTERM):
            loop.add_signal_handler(signum, stopped.set)
        runner = web.AppRunner(await self._make_app(), shutdown_timeout=SHUTDOWN_S)
        await runner.setup()
        try:
            site = web.TCPSite(runner, self.host, self.port)
            await site.start()
            say(f"pendant at {self.url}  (one browser at a time; Ctrl+C stops)")
            await stopped.wait()
            await site.stop()  # no new browser from here on
            if not await self.end_session():
                say(f"the pendant app did not quit within {SHUTDOWN_S:g} s of its session's end")
        finally:
            await runner.cleanup()


def serve(command: str, host: str = "127.0.0.1", port: int = 8000,
          say: Callable[[str], None] = print) -> None:
    """Serve the pendant ``command`` to a browser with a fresh token until SIGINT or SIGTERM.

    Parameters
    ----------
    command : str
        Shell command of the pendant app, run once per browser session.
    host : str
        Address to listen on; the default reaches this machine only.
    port : int
        TCP port to listen on.
    say : Callable[[str], None]
        Shown the one line with the URL and its token.
    """
    server = PendantServer(command, secrets.token_urlsafe(24), host, port)
    asyncio.run(server.run_until_stopped(say))


