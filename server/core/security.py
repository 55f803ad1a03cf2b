"""Password hashing (Argon2id) and bearer tokens (signed JWT)."""

from __future__ import annotations

import threading
import time
from datetime import UTC, datetime, timedelta

import jwt
from argon2 import PasswordHasher
from argon2.exceptions import InvalidHashError, VerificationError, VerifyMismatchError

_hasher = PasswordHasher()
ALGORITHM = "HS256"
MIN_PASSWORD_LENGTH = 10


def hash_password(password: str) -> str:
    return _hasher.hash(password)


def verify_password(password_hash: str, password: str) -> bool:
    try:
        return _hasher.verify(password_hash, password)
    except (VerifyMismatchError, VerificationError, InvalidHashError):
        return False


#: A valid hash to verify against when the account does not exist, so a wrong email costs as
#: long as a wrong password (no account enumeration by timing).
DUMMY_HASH = hash_password("not-a-real-password-0")


def create_token(user_id: int, key: str, minutes: int, kind: str = "access") -> str:
    now = datetime.now(UTC)
    payload = {"sub": str(user_id), "iat": now, "exp": now + timedelta(minutes=minutes),
               "typ": kind}
    return jwt.encode(payload, key, algorithm=ALGORITHM)


#: Tokens whose signature and claims have been verified: (token, key, kind) -> (user id, exp).
#: Every authenticated request decodes its token (PyJWT: ~30 us of the ~0.5 ms a request
#: costs), and a client sends the same token for hours. Only successes are kept and the
#: expiry is checked on every use, so a cached token is accepted exactly when a fresh decode
#: would accept it (the signature and iat/nbf cannot change; only exp depends on the time).
_verified: dict[tuple[str, str, str], tuple[int, int]] = {}
VERIFIED_CACHE_SIZE = 4096
_verified_lock = threading.Lock()


def decode_token(token: str, key: str, kind: str = "access") -> int | None:
    """The user id in a valid, unexpired token of the given kind, else None."""
    cache_key = (token, key, kind)
    hit = _verified.get(cache_key)
    if hit is not None:
        user_id, exp = hit
        if exp <= time.time():  # PyJWT's rule: expired once exp <= now
            with _verified_lock:
                _verified.pop(cache_key, None)
            return None
        return user_id
    try:
        payload = jwt.decode(token, key, algorithms=[ALGORITHM],
                             options={"require": ["sub", "exp", "typ"]})
    except jwt.PyJWTError:
        return None
    if payload.get("typ") != kind:
        return None
    try:
        user_id = int(payload["sub"])
    except (TypeError, ValueError):
        return None
    with _verified_lock:  # a miss: rare, and iterating needs no concurrent insert
        if len(_verified) >= VERIFIED_CACHE_SIZE:
            del _verified[next(iter(_verified))]  # the oldest (dicts keep insertion order)
        _verified[cache_key] = (user_id, int(payload["exp"]))
    return user_id
