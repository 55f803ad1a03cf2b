"""What the dashboard's routes and its viser app share: settings, logins, signer, tickets."""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any

import httpx
from fastapi import Request
from sqlalchemy.orm import Session, sessionmaker

from clinic_ui import cookie
from clinic_ui.config import DashboardSettings
from clinic_ui.logins import Login, LoginStore
from clinic_ui.tickets import Tickets
from server.core.config import Settings


@dataclass
class UiState:
    settings: Settings
    ui: DashboardSettings
    sessions: sessionmaker[Session]
    logins: LoginStore
    signer: cookie.CookieSigner
    tickets: Tickets
    #: The API app's ``state``: the services the dashboard shares with the REST API
    #: (``experiments``, ``session_manager``, ``settings``), set by ``mount``.
    app_state: Any = field(default=None)
    #: Where viser listens (127.0.0.1 and the port it bound), set when it starts.
    upstream_port: int | None = field(default=None)
    #: The client for viser's page while it runs.
    http: httpx.AsyncClient | None = field(default=None)
    #: viser's page with the login watcher added, and gzipped copies of what was served.
    page: bytes | None = field(default=None)
    gzip_cache: dict[str, tuple[int, bytes]] = field(default_factory=dict)

    @classmethod
    def create(cls, settings: Settings, ui: DashboardSettings,
               sessions: sessionmaker[Session]) -> UiState:
        key = settings.signing_key
        return cls(settings, ui, sessions, LoginStore(ui.idle_s),
                   cookie.CookieSigner(cookie.derive_key(key, "cookie")),
                   Tickets(cookie.derive_key(key, "ticket"), ui.ticket_seconds))

    def login_of(self, cookies: dict[str, str], *, touch: bool) -> Login | None:
        """The live login a request's cookie names; ``touch`` counts the request as activity."""
        sid = self.signer.unsign(cookies.get(cookie.NAME))
        if sid is None:
            return None
        return self.logins.touch(sid) if touch else self.logins.get(sid)


def same_origin(headers: Mapping[str, str]) -> bool:
    """False when the browser says the request comes from another origin (cross-site form
    posts, cross-site websocket hijacking); requests without an Origin header pass."""
    origin = headers.get("origin")
    if origin is None:
        return True
    return origin.split("://", 1)[-1].rstrip("/") == headers.get("host", "")


def ui_state(request: Request) -> UiState:
    return request.app.state.ui
