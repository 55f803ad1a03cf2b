"""Settings: no default or weak secret outside development mode; a shared database needs a
secret; the embedded default generates one and keeps it (mode 0600)."""

from __future__ import annotations

import stat

import pytest
from pydantic import ValidationError
from srvkit import API, TestClient

from server.app import create_app
from server.core.config import MIN_SECRET_LENGTH, WEAK_SECRETS, Settings
from server.core.security import create_token, decode_token

SHARED = "postgresql+psycopg://u:p@127.0.0.1:1/db"  # never connected to


@pytest.mark.parametrize("secret", [
    *sorted(WEAK_SECRETS), "CHANGEME", "Secret", "short", "x" * (MIN_SECRET_LENGTH - 1)])
def test_weak_secrets_are_refused_outside_development(secret, monkeypatch) -> None:
    with pytest.raises(ValidationError, match="EXOTUNE_SECRET_KEY is too weak"):
        Settings(secret_key=secret, database_url=SHARED)
    monkeypatch.setenv("EXOTUNE_SECRET_KEY", secret)
    with pytest.raises(ValidationError, match="EXOTUNE_SECRET_KEY"):
        Settings()  # embedded default, production: still refused
    monkeypatch.setenv("EXOTUNE_ENVIRONMENT", "development")
    s = Settings(database_url=SHARED)
    assert s.signing_key == secret


def test_a_long_random_secret_is_accepted(monkeypatch) -> None:
    monkeypatch.setenv("EXOTUNE_SECRET_KEY", "q" * 20 + "Z7" * 10)
    monkeypatch.setenv("EXOTUNE_DATABASE_URL", SHARED)
    s = Settings()
    assert s.environment == "production" and s.signing_key == "q" * 20 + "Z7" * 10
    assert "Z7Z7" not in repr(s)  # a SecretStr: not printed


def test_a_shared_database_without_a_secret_is_refused(monkeypatch) -> None:
    monkeypatch.setenv("EXOTUNE_DATABASE_URL", SHARED)
    with pytest.raises(ValidationError, match="EXOTUNE_SECRET_KEY must be set"):
        Settings()
    monkeypatch.setenv("EXOTUNE_ENVIRONMENT", "development")
    Settings()  # allowed when developing


def test_an_unknown_environment_is_refused() -> None:
    with pytest.raises(ValidationError, match="environment"):
        Settings(environment="staging")


def test_the_embedded_default_generates_and_keeps_its_secret(tmp_path, monkeypatch) -> None:
    monkeypatch.setenv("EXOTUNE_DATA_DIR", str(tmp_path / "data"))
    first = Settings()
    assert first.embedded and first.environment == "production"
    key = first.signing_key
    path = tmp_path / "data" / "secret_key"
    assert path.exists() and len(key) >= MIN_SECRET_LENGTH
    assert stat.S_IMODE(path.stat().st_mode) == 0o600
    second = Settings()  # the next start
    assert second.signing_key == key
    token = create_token(1, key, 5)
    assert decode_token(token, second.signing_key) == 1
    # another data directory, another secret
    monkeypatch.setenv("EXOTUNE_DATA_DIR", str(tmp_path / "other"))
    assert Settings().signing_key != key


def test_the_embedded_default_migrates_itself_and_is_ready(tmp_path, monkeypatch) -> None:
    monkeypatch.setenv("EXOTUNE_DATA_DIR", str(tmp_path / "data"))
    app = create_app()
    try:
        with TestClient(app) as client:
            assert client.get("/readyz").json() == {"status": "ready"}
            assert client.get(f"{API}/auth/me").status_code == 401
        assert (tmp_path / "data" / "exotune.db").exists()
    finally:
        app.state.engine.dispose()


def test_an_empty_secret_is_refused_or_ignored(tmp_path, monkeypatch) -> None:
    monkeypatch.setenv("EXOTUNE_DATA_DIR", str(tmp_path / "data"))
    monkeypatch.setenv("EXOTUNE_SECRET_KEY", "")
    try:
        s = Settings()
    except ValidationError:
        return  # refused: fine
    assert len(s.signing_key) >= MIN_SECRET_LENGTH  # or treated as unset: the generated one
