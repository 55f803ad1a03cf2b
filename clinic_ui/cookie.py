"""The login cookie: a signed login id, HttpOnly, SameSite=Strict, Secure over https."""

from __future__ import annotations

import base64
import hashlib
import hmac

from fastapi import Request, Response

from clinic_ui.config import DashboardSettings

NAME = "exotune_login"


def derive_key(signing_key: str, purpose: str) -> bytes:
    """A key for one purpose from the server's signing key, so a cookie signature can never
    pass for an API token's or a ticket's."""
    return hmac.new(signing_key.encode(), f"exotune dashboard {purpose}".encode(),
                    hashlib.sha256).digest()


class CookieSigner:
    """Signs login ids into cookie values and reads them back."""

    def __init__(self, key: bytes) -> None:
        self._key = key

    def _mac(self, sid: str) -> str:
        digest = hmac.new(self._key, sid.encode(), hashlib.sha256).digest()
        return base64.urlsafe_b64encode(digest).rstrip(b"=").decode()

    def sign(self, sid: str) -> str:
        return f"{sid}.{self._mac(sid)}"

    def unsign(self, value: str | None) -> str | None:
        """The login id in a cookie value with a valid signature, else None."""
        if not value or value.count(".") != 1:
            return None
        sid, mac = value.split(".")
        return sid if sid and hmac.compare_digest(mac, self._mac(sid)) else None


def is_secure(request: Request, settings: DashboardSettings) -> bool:
    if settings.secure_cookie != "auto":
        return settings.secure_cookie == "always"
    # uvicorn rewrites the scheme from X-Forwarded-Proto for its trusted proxies.
    return request.url.scheme in ("https", "wss")


def set_login_cookie(response: Response, value: str, secure: bool) -> None:
    # No Max-Age: a browser session cookie; the idle timeout is enforced server-side.
    response.set_cookie(NAME, value, httponly=True, samesite="strict", secure=secure, path="/")


def clear_login_cookie(response: Response, secure: bool) -> None:
    response.delete_cookie(NAME, httponly=True, samesite="strict", secure=secure, path="/")
