"""Reading a viser client's websocket request: the one place that touches viser's internals.

viser (pinned at 1.1.1, the version this is tested with) hands ``on_client_connect`` a
``ClientHandle`` that does not expose the HTTP request the browser's websocket opened with.
Its websocket server (``viser.infra.WebsockServer``, on the ``websockets`` package) keeps each
live ``websockets.asyncio.server.ServerConnection`` in ``_live_connections[client_id]``, set
before any connect callback runs; the connection's ``request`` carries the path and headers.
This module reads exactly that and fails closed: anything unexpected gives None, and a client
without a request gets no dashboard; ``close`` ends such a connection through the same object
(viser has no call to drop one client). ``check_viser_version`` refuses other viser versions
at start-up rather than risk a silent change of that internal.
"""

from __future__ import annotations

import asyncio

import viser
from websockets.http11 import Request

#: The viser release the identity hook is written and tested against.
VISER_VERSION = "1.1.1"


def check_viser_version() -> None:
    if viser.__version__ != VISER_VERSION:
        raise RuntimeError(
            f"clinic_ui reads each viser client's websocket request through viser "
            f"{VISER_VERSION}'s internals, but viser {viser.__version__} is installed; "
            f"install viser=={VISER_VERSION} (pyproject pins it)")


def _connection(server: viser.ViserServer, client: viser.ClientHandle) -> object | None:
    websock = getattr(server, "_websock_server", None)
    live = getattr(websock, "_live_connections", None)
    return live.get(client.client_id) if isinstance(live, dict) else None


def connection_request(server: viser.ViserServer, client: viser.ClientHandle) -> Request | None:
    """The HTTP request that opened ``client``'s websocket, or None if it cannot be read."""
    request = getattr(_connection(server, client), "request", None)
    return request if isinstance(request, Request) else None


def close(server: viser.ViserServer, client: viser.ClientHandle, code: int,
          reason: str) -> bool:
    """Close ``client``'s websocket with ``code`` (from any thread); False if it cannot be."""
    close = getattr(_connection(server, client), "close", None)
    loop = getattr(getattr(server, "_websock_server", None), "_background_event_loop", None)
    if close is None or not isinstance(loop, asyncio.AbstractEventLoop) or loop.is_closed():
        return False
    asyncio.run_coroutine_threadsafe(close(code, reason), loop)
    return True


def request_header(server: viser.ViserServer, client: viser.ClientHandle,
                   name: str) -> str | None:
    request = connection_request(server, client)
    return None if request is None else request.headers.get(name)
