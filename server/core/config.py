"""Settings from the environment (prefix EXOTUNE_), with embedded defaults for one machine."""

from __future__ import annotations

import os
import secrets
from functools import cached_property
from pathlib import Path
from typing import Literal

from pydantic import Field, SecretStr, model_validator
from pydantic_settings import BaseSettings, SettingsConfigDict

#: Secrets that must never protect a deployment.
WEAK_SECRETS = {"changeme", "secret", "password", "development", "dev", "test", "exotune"}
MIN_SECRET_LENGTH = 32


class Settings(BaseSettings):
    """Server settings; every field is EXOTUNE_<NAME> in the environment."""

    model_config = SettingsConfigDict(env_prefix="EXOTUNE_", extra="ignore")

    environment: Literal["production", "development"] = "production"
    data_dir: Path = Field(default_factory=lambda: Path(os.environ.get(
        "XDG_DATA_HOME", Path.home() / ".local" / "share")) / "exotune")
    database_url: str | None = None
    host: str = "127.0.0.1"
    port: int = Field(default=8000, ge=1, le=65535)
    secret_key: SecretStr | None = None
    token_minutes: int = Field(default=8 * 60, ge=1, le=7 * 24 * 60)
    admin_email: str | None = None
    admin_password: SecretStr | None = None
    create_demo: bool = True
    login_max_failures_per_account: int = Field(default=5, ge=1)
    login_max_attempts_per_address: int = Field(default=30, ge=1)
    login_window_s: float = Field(default=900.0, gt=0)
    #: live device sessions one server runs at once (each is a 1 kHz loop on this machine)
    max_sessions: int = Field(default=16, ge=1, le=256)
    #: SCHED_RR priority of the device loops where the process may set it (0: never)
    session_rt_priority: int = Field(default=10, ge=0, le=99)
    #: run the device loops in a process of their own (false: on threads of the server)
    device_process: bool = True
    #: compress websocket messages (permessage-deflate): off, as it was the largest cost of
    #: the telemetry sockets, their frames are ~1 KB, and viser compresses the dashboard's own
    ws_deflate: bool = False
    #: experiment jobs waiting or running at once
    max_experiments: int = Field(default=8, ge=1, le=1000)

    @model_validator(mode="after")
    def _secret_policy(self) -> Settings:
        key = self.secret_key.get_secret_value() if self.secret_key is not None else None
        if key is not None and not key.strip():
            raise ValueError("EXOTUNE_SECRET_KEY is set but empty: unset it (the embedded "
                             "default then generates its own) or give a real secret")
        if key is not None and self.environment != "development" and (
                key.lower() in WEAK_SECRETS or len(key) < MIN_SECRET_LENGTH):
            raise ValueError(
                f"EXOTUNE_SECRET_KEY is too weak: use at least {MIN_SECRET_LENGTH} random "
                "characters (a default or short secret is accepted only with "
                "EXOTUNE_ENVIRONMENT=development)")
        if key is None and self.database_url is not None and self.environment != "development":
            raise ValueError("EXOTUNE_SECRET_KEY must be set when EXOTUNE_DATABASE_URL points at "
                             "a shared database (the embedded default generates its own)")
        return self

    @property
    def embedded(self) -> bool:
        """True when running on the default SQLite file in the data directory."""
        return self.database_url is None

    @cached_property
    def url(self) -> str:
        if self.database_url:
            return self.database_url
        self.data_dir.mkdir(parents=True, exist_ok=True)
        return f"sqlite:///{self.data_dir / 'exotune.db'}"

    @cached_property
    def signing_key(self) -> str:
        """The secret that signs tokens: configured, or generated once and kept in the data
        directory (embedded default only)."""
        if self.secret_key is not None:
            return self.secret_key.get_secret_value()
        self.data_dir.mkdir(parents=True, exist_ok=True)
        path = self.data_dir / "secret_key"
        if not path.exists():
            fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o600)
            with os.fdopen(fd, "w") as fh:
                fh.write(secrets.token_urlsafe(48))
        return path.read_text().strip()
