"""Tickets: how the proxy tells the viser app which login a websocket connection belongs to.

For every browser websocket it admits, the proxy opens its own connection to viser and adds a
ticket header to that upstream request: a JWT (PyJWT, already the API's token library) signed
with a key of its own, naming the login, valid for seconds and redeemable once. viser listens
on 127.0.0.1 only, but any local process could connect to it; without a fresh ticket a
connection gets an empty dashboard.
"""

from __future__ import annotations

import secrets
import threading
import time
from dataclasses import dataclass

import jwt

HEADER = "X-Exotune-Ticket"
AUDIENCE = "exotune-viser"
ALGORITHM = "HS256"


@dataclass(frozen=True)
class Ticket:
    sid: str
    user_id: int


class Tickets:
    """Issue and redeem single-use, short-lived tickets."""

    def __init__(self, key: bytes, ttl_s: float) -> None:
        self._key = key
        self.ttl_s = ttl_s
        self._redeemed: dict[str, float] = {}  # jti -> expiry, until it would expire anyway
        self._lock = threading.Lock()

    def issue(self, sid: str, user_id: int) -> str:
        now = time.time()
        return jwt.encode({"sid": sid, "sub": str(user_id), "aud": AUDIENCE,
                           "jti": secrets.token_urlsafe(16), "iat": int(now),
                           "exp": now + self.ttl_s}, self._key, algorithm=ALGORITHM)

    def redeem(self, token: str | None) -> Ticket | None:
        """The login a valid, unexpired, not yet redeemed ticket names, else None."""
        if not token:
            return None
        try:
            claims = jwt.decode(token, self._key, algorithms=[ALGORITHM], audience=AUDIENCE,
                                options={"require": ["sid", "sub", "jti", "exp", "aud"]})
            ticket = Ticket(str(claims["sid"]), int(claims["sub"]))
        except (jwt.PyJWTError, TypeError, ValueError):
            return None
        now = time.time()
        with self._lock:
            for jti in [j for j, exp in self._redeemed.items() if exp < now]:
                del self._redeemed[jti]
            if claims["jti"] in self._redeemed:
                return None
            self._redeemed[claims["jti"]] = float(claims["exp"])
        return ticket
