"""The reverse proxy to viser under /ui/: its page and its websocket, only with a live login.

HTTP goes through httpx (the maintained async client FastAPI's own test client is built on),
the websocket through ``websockets`` (the library viser itself serves with, so both ends speak
the same implementation). Each admitted websocket gets its own upstream connection carrying a
ticket (see ``tickets``); when the login ends the proxy closes both ends.
"""

from __future__ import annotations

import asyncio
import contextlib
import gzip

import httpx
from fastapi import APIRouter, Request, WebSocket
from fastapi.responses import RedirectResponse, Response
from starlette.websockets import WebSocketDisconnect
from websockets.asyncio.client import ClientConnection, connect
from websockets.exceptions import ConnectionClosed, InvalidHandshake
from websockets.typing import Subprotocol

from clinic_ui import tickets
from clinic_ui.state import UiState, same_origin

#: viser's own limit for one websocket message (large meshes, plotly.js).
MAX_MESSAGE = 50 * 1024 * 1024
#: Close code for the browser when its login ends (private range 4000-4999).
CLOSE_LOGGED_OUT = 4001
#: Added to viser's page: back to the login page within seconds once this login has ended
#: (logout here or in another tab, idle timeout), since the websocket alone cannot say so.
WATCH_SCRIPT = b"""<script>/* exotune: leave the dashboard when the login ends */
(() => {
  const check = async () => {
    try {
      const r = await fetch("../login/state", {cache: "no-store", credentials: "same-origin"});
      if (r.status === 401) {
        const body = await r.json();
        location.replace("../login?ended=" + encodeURIComponent(body.ended || "out"));
      }
    } catch (e) { /* the server is restarting: keep trying */ }
  };
  setInterval(check, 3000);
})();
</script>"""
PAGE_HEADERS = {"Cache-Control": "no-store", "X-Content-Type-Options": "nosniff",
                "X-Frame-Options": "DENY", "Referrer-Policy": "same-origin"}

router = APIRouter(include_in_schema=False)


def _state(conn: Request | WebSocket) -> UiState:
    return conn.app.state.ui


@router.get("/ui")
def ui_slash() -> RedirectResponse:
    return RedirectResponse("ui/", status_code=308)


@router.get("/ui/{path:path}")
async def ui_page(request: Request, path: str) -> Response:
    state = _state(request)
    # In a thread: a login found expired here is ended, and its end is written to the audit
    # log, which must not block the event loop.
    if await asyncio.to_thread(state.login_of, request.cookies, touch=True) is None:
        to_login = "../" * (path.count("/") + 1) + "login"
        return RedirectResponse(to_login, status_code=303, headers={"Cache-Control": "no-store"})
    if state.http is None:
        return Response("the dashboard is starting", status_code=503)
    is_page = path in ("", "index.html")
    if is_page and state.page is not None:
        body = state.page
        media = "text/html; charset=utf-8"
    else:
        # identity: viser gzips for browsers that accept it, and the page is rewritten below.
        upstream = await state.http.get("/" + path, headers={"Accept-Encoding": "identity"})
        if upstream.status_code != 200:
            return Response("not found", status_code=upstream.status_code)
        body = upstream.content
        media = upstream.headers.get("content-type", "application/octet-stream")
        if is_page:
            body = body.replace(b"</head>", WATCH_SCRIPT + b"</head>", 1)
            state.page = body  # viser's page is one static file for the process's life
    headers = dict(PAGE_HEADERS)
    if "gzip" in request.headers.get("accept-encoding", "") and len(body) > 1024:
        body = _gzipped(state, path, body)
        headers["Content-Encoding"] = "gzip"
        headers["Vary"] = "Accept-Encoding"
    return Response(body, media_type=media, headers=headers)


def _gzipped(state: UiState, path: str, body: bytes) -> bytes:
    cached = state.gzip_cache.get(path)
    if cached is None or cached[0] != len(body):
        cached = state.gzip_cache[path] = (len(body), gzip.compress(body, 6))
    return cached[1]


@router.websocket("/ui")
@router.websocket("/ui/")
async def ui_socket(websocket: WebSocket) -> None:
    state = _state(websocket)
    login = await asyncio.to_thread(state.login_of, websocket.cookies, touch=True)
    if login is None or not same_origin(websocket.headers) or state.upstream_port is None:
        # Closing before accepting refuses the handshake (HTTP 403): nothing reaches viser.
        await websocket.close(code=1008)
        return
    offered = [Subprotocol(p) for p in websocket.scope.get("subprotocols", [])]
    ticket = state.tickets.issue(login.sid, login.user_id)
    try:
        upstream = await connect(
            f"ws://127.0.0.1:{state.upstream_port}/", subprotocols=offered or None,
            additional_headers={tickets.HEADER: ticket}, proxy=None, compression=None,
            max_size=MAX_MESSAGE, open_timeout=10, user_agent_header="exotune-proxy")
    except (OSError, InvalidHandshake, TimeoutError):
        await websocket.close(code=1011)
        return
    await websocket.accept(subprotocol=upstream.subprotocol)
    loop = asyncio.get_running_loop()
    ended = asyncio.Event()
    unwatch = state.logins.watch(login.sid, lambda _: loop.call_soon_threadsafe(ended.set))
    pumps = [asyncio.create_task(_browser_to_viser(websocket, upstream, state, login.sid)),
             asyncio.create_task(_viser_to_browser(upstream, websocket)),
             asyncio.create_task(ended.wait())]
    try:
        await asyncio.wait(pumps, return_when=asyncio.FIRST_COMPLETED)
    finally:
        unwatch()
        for task in pumps:
            task.cancel()
        await asyncio.gather(*pumps, return_exceptions=True)
        await upstream.close()
        with contextlib.suppress(RuntimeError, WebSocketDisconnect):
            if ended.is_set():
                await websocket.close(code=CLOSE_LOGGED_OUT, reason="logged out")
            else:
                await websocket.close()


async def _browser_to_viser(websocket: WebSocket, upstream: ClientConnection, state: UiState,
                            sid: str) -> None:
    while True:
        message = await websocket.receive()
        if message["type"] == "websocket.disconnect":
            return
        data = message.get("bytes")
        if data is None:
            data = message.get("text")
        if data is None:
            continue
        try:
            await upstream.send(data)
        except ConnectionClosed:
            return
        # What the person does on the dashboard (clicks, edits, moving the view) arrives as
        # these messages; the viser client sends nothing on its own while left alone. An
        # expired login is ended by the sweeper (in a thread), not here on the event loop.
        if not state.logins.is_live(sid):
            return
        state.logins.touch_live(sid)


async def _viser_to_browser(upstream: ClientConnection, websocket: WebSocket) -> None:
    with contextlib.suppress(ConnectionClosed):
        async for data in upstream:
            if isinstance(data, bytes):
                await websocket.send_bytes(data)
            else:
                await websocket.send_text(data)


def make_http_client(port: int) -> httpx.AsyncClient:
    # trust_env=False: a proxy configured in the environment must not see loopback traffic.
    return httpx.AsyncClient(base_url=f"http://127.0.0.1:{port}", trust_env=False,
                             timeout=httpx.Timeout(10.0))
