"""Browser logins: server-side records of who is logged in, ended by logout or idle timeout.

Kept in process memory like the login rate limits: one exotune process serves a clinic, and a
restart logs every browser out (the cookie only names a record that no longer exists).
"""

from __future__ import annotations

import secrets
import threading
import time
from collections import OrderedDict
from collections.abc import Callable
from dataclasses import dataclass, field

#: How many ended logins keep their reason (for the page that asks why it was logged out).
ENDED_KEPT = 10_000
#: Why a login ended (also the reason written to the audit log).
LOGGED_OUT = "logged out"
IDLE = "idle timeout"
DEACTIVATED = "account deactivated"


@dataclass
class Login:
    """One browser's login: who, from where, and when it was last active (monotonic s)."""

    sid: str
    user_id: int
    email: str
    address: str
    started: float
    last_seen: float
    ended: str | None = field(default=None)


EndListener = Callable[[Login, str], None]


class LoginStore:
    """Open, look up, touch and end logins; a login idle for ``idle_s`` ends on next sight."""

    def __init__(self, idle_s: float, clock: Callable[[], float] = time.monotonic) -> None:
        self.idle_s = idle_s
        self._clock = clock
        self._logins: dict[str, Login] = {}
        self._lock = threading.Lock()
        self._listeners: list[EndListener] = []
        self._ended: OrderedDict[str, str] = OrderedDict()
        self._watchers: dict[str, list[Callable[[str], None]]] = {}

    def on_end(self, listener: EndListener) -> None:
        """Call ``listener(login, reason)`` whenever a login ends (from the ending thread)."""
        self._listeners.append(listener)

    def watch(self, sid: str, callback: Callable[[str], None]) -> Callable[[], None]:
        """Call ``callback(reason)`` when login ``sid`` ends (at once if it has); returns the
        function that stops watching."""
        with self._lock:
            live = sid in self._logins
            if live:
                self._watchers.setdefault(sid, []).append(callback)
        if not live:
            callback(self.ended_reason(sid) or LOGGED_OUT)

        def unwatch() -> None:
            with self._lock:
                callbacks = self._watchers.get(sid, [])
                if callback in callbacks:
                    callbacks.remove(callback)
                if not callbacks:
                    self._watchers.pop(sid, None)

        return unwatch

    def open(self, user_id: int, email: str, address: str) -> Login:
        now = self._clock()
        login = Login(secrets.token_urlsafe(32), user_id, email, address, now, now)
        with self._lock:
            self._logins[login.sid] = login
        return login

    def get(self, sid: str) -> Login | None:
        """The live login ``sid`` names, without counting this look-up as activity."""
        with self._lock:
            login = self._logins.get(sid)
            expired = login is not None and self._clock() - login.last_seen > self.idle_s
        if expired:
            self.end(sid, IDLE)
            return None
        return login

    def touch(self, sid: str) -> Login | None:
        """The live login ``sid`` names, marked active now."""
        login = self.get(sid)
        if login is not None:
            login.last_seen = self._clock()
        return login

    def is_live(self, sid: str) -> bool:
        """Whether ``sid`` is open and not idle past the timeout (ends nothing)."""
        with self._lock:
            login = self._logins.get(sid)
            return login is not None and self._clock() - login.last_seen <= self.idle_s

    def touch_live(self, sid: str) -> None:
        """Mark ``sid`` active now if it is open (ends nothing)."""
        with self._lock:
            login = self._logins.get(sid)
            if login is not None:
                login.last_seen = self._clock()

    def idle_left(self, login: Login) -> float:
        return max(0.0, self.idle_s - (self._clock() - login.last_seen))

    def end(self, sid: str, reason: str) -> Login | None:
        """End the login (idempotent); listeners hear of it once."""
        with self._lock:
            login = self._logins.pop(sid, None)
            watchers = self._watchers.pop(sid, [])
            if login is not None:
                self._ended[sid] = reason
                while len(self._ended) > ENDED_KEPT:
                    self._ended.popitem(last=False)
        if login is None:
            return None
        login.ended = reason
        for listener in list(self._listeners):
            listener(login, reason)
        for callback in watchers:
            callback(reason)
        return login

    def ended_reason(self, sid: str) -> str | None:
        """Why the login ``sid`` ended, if it ended lately."""
        with self._lock:
            return self._ended.get(sid)

    def end_user(self, user_id: int, reason: str) -> None:
        with self._lock:
            sids = [s for s, login in self._logins.items() if login.user_id == user_id]
        for sid in sids:
            self.end(sid, reason)

    def sweep(self) -> int:
        """End every login idle past the timeout; how many ended."""
        now = self._clock()
        with self._lock:
            stale = [s for s, login in self._logins.items() if now - login.last_seen > self.idle_s]
        for sid in stale:
            self.end(sid, IDLE)
        return len(stale)
