"""Routes of the login: the form, logging in and out, and the login's state for the page.

Logging in goes through ``server.users.service.authenticate``, the API's own check: the same
accounts, rate limits and audit entries (with target ``dashboard``).
"""

from __future__ import annotations

from typing import Annotated

from fastapi import APIRouter, Form, HTTPException, Request
from fastapi.responses import HTMLResponse, JSONResponse, RedirectResponse, Response

from clinic_ui import cookie, login_page
from clinic_ui.logins import IDLE, LOGGED_OUT
from clinic_ui.state import same_origin, ui_state
from server.core.deps import client_address
from server.users import service as users

CHANNEL = "dashboard"
#: Why the login page is shown again, from the ``ended`` query parameter.
ENDED = {"idle": "You were logged out after a while without activity. Please log in again.",
         "out": "You have logged out."}

router = APIRouter(include_in_schema=False)


def _page(status: int = 200, **kwargs: str) -> HTMLResponse:
    return HTMLResponse(login_page.render(**kwargs), status_code=status,
                        headers=login_page.HEADERS)


@router.get("/")
def root() -> RedirectResponse:
    return RedirectResponse("ui/", status_code=303)


@router.get("/login")
def login_form(request: Request, ended: str = "") -> Response:
    state = ui_state(request)
    if state.login_of(request.cookies, touch=False) is not None:
        return RedirectResponse("ui/", status_code=303)
    response = _page(info=ENDED.get(ended, ""))
    if cookie.NAME in request.cookies:
        cookie.clear_login_cookie(response, cookie.is_secure(request, state.ui))
    return response


@router.post("/login")
def login(request: Request, email: Annotated[str, Form()],
          password: Annotated[str, Form()]) -> Response:
    state = ui_state(request)
    if not same_origin(request.headers):
        return _page(403, error="This form can only be sent from exotune's own page.")
    address = client_address(request)
    with state.sessions() as db:
        try:
            user = users.authenticate(db, request.app.state.login_limits, email, password,
                                      address, channel=CHANNEL)
        except HTTPException as exc:
            return _page(exc.status_code, error=str(exc.detail), email=email[:254])
        login = state.logins.open(user.id, user.email, address)
    response = RedirectResponse("ui/", status_code=303)
    cookie.set_login_cookie(response, state.signer.sign(login.sid),
                            cookie.is_secure(request, state.ui))
    return response


@router.post("/logout")
def logout(request: Request) -> Response:
    state = ui_state(request)
    if not same_origin(request.headers):
        return _page(403, error="Logging out can only be asked from exotune's own page.")
    sid = state.signer.unsign(request.cookies.get(cookie.NAME))
    if sid is not None:
        state.logins.end(sid, LOGGED_OUT)
    response = RedirectResponse("login?ended=out", status_code=303)
    cookie.clear_login_cookie(response, cookie.is_secure(request, state.ui))
    return response


@router.get("/login/state")
def login_state(request: Request) -> JSONResponse:
    """Whether this browser is logged in (polled by the dashboard page; not activity)."""
    state = ui_state(request)
    sid = state.signer.unsign(request.cookies.get(cookie.NAME))
    login = state.logins.get(sid) if sid else None
    if login is None:
        reason = state.logins.ended_reason(sid) if sid else None
        return JSONResponse({"logged_in": False, "ended": "idle" if reason == IDLE else "out"},
                            status_code=401, headers={"Cache-Control": "no-store"})
    return JSONResponse({"logged_in": True, "email": login.email,
                         "idle_left_s": round(state.logins.idle_left(login))},
                        headers={"Cache-Control": "no-store"})

