"""``mount``: add the login, the proxy and the viser dashboard to the API's FastAPI app."""

from __future__ import annotations

import asyncio
import contextlib
from collections.abc import AsyncIterator, Sequence
from typing import Any

from fastapi import FastAPI

from clinic_ui import login_routes, proxy
from clinic_ui.config import DashboardSettings
from clinic_ui.dashboard import Dashboard
from clinic_ui.login_routes import CHANNEL
from clinic_ui.logins import DEACTIVATED, Login
from clinic_ui.state import UiState
from clinic_ui.views import ViewFactory, default_views
from server.audit.service import record
from server.core.config import Settings

#: How often idle logins are looked for (at most; a short idle timeout checks more often).
SWEEP_S = 15.0


def mount(app: FastAPI, settings: Settings, *, ui: DashboardSettings | None = None,
          views: Sequence[ViewFactory] | None = None) -> Dashboard:
    """Serve the dashboard from ``app``: ``/`` -> ``/ui/``, ``/login``, ``/logout`` and viser
    behind ``/ui/``; viser starts and stops with the app's lifespan. ``views`` replaces the
    default views (the session views are added this way)."""
    ui = ui if ui is not None else DashboardSettings()
    state = UiState.create(settings, ui, app.state.sessions)
    state.app_state = app.state
    app.state.ui = state
    dashboard = Dashboard(state, views if views is not None else default_views())
    app.state.dashboard = dashboard
    state.logins.on_end(lambda login, reason: _audit_end(state, login, reason))
    # A deactivated user's open tabs close at once (the proxy closes a login's websockets when
    # it ends), not at their next click: live views keep streaming without one.
    hooks = getattr(app.state, "on_user_deactivated", None)
    if hooks is None:
        hooks = app.state.on_user_deactivated = []
    hooks.append(lambda user_id: state.logins.end_user(user_id, DEACTIVATED))
    app.include_router(login_routes.router)
    app.include_router(proxy.router)

    previous = app.router.lifespan_context

    @contextlib.asynccontextmanager
    async def lifespan(a: FastAPI) -> AsyncIterator[Any]:
        port = await asyncio.to_thread(dashboard.start)
        state.upstream_port = port
        state.http = proxy.make_http_client(port)
        sweeper = asyncio.create_task(_sweep(state))
        try:
            async with previous(a) as inner:
                yield inner
        finally:
            sweeper.cancel()
            with contextlib.suppress(asyncio.CancelledError):
                await sweeper
            await state.http.aclose()
            state.http = None
            state.upstream_port = None
            await asyncio.to_thread(dashboard.stop)

    app.router.lifespan_context = lifespan
    return dashboard


async def _sweep(state: UiState) -> None:
    period = min(SWEEP_S, max(0.5, state.ui.idle_s / 4))
    while True:
        await asyncio.sleep(period)
        await asyncio.to_thread(state.logins.sweep)


def _audit_end(state: UiState, login: Login, reason: str) -> None:
    with state.sessions() as db:
        record(db, action="auth.logout", actor_id=login.user_id, actor_email=login.email,
               target=CHANNEL, reason=reason, address=login.address)
        db.commit()
