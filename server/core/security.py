"""Password hashing (Argon2id) and bearer tokens (signed JWT)."""

from __future__ import annotations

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


def decode_token(token: str, key: str, kind: str = "access") -> int | None:
    """The user id in a valid, unexpired token of the given kind, else None."""
    try:
        payload = jwt.decode(token, key, algorithms=[ALGORITHM],
                             options={"require": ["sub", "exp", "typ"]})
    except jwt.PyJWTError:
        return None
    if payload.get("typ") != kind:
        return None
    try:
        return int(payload["sub"])
    except (TypeError, ValueError):
        return None
