"""Dashboard settings from the environment (prefix EXOTUNE_UI_): idle timeout, cookie policy."""

from __future__ import annotations

from typing import Literal

from pydantic import Field
from pydantic_settings import BaseSettings, SettingsConfigDict


class DashboardSettings(BaseSettings):
    """How browser logins behave; every field is EXOTUNE_UI_<NAME> in the environment."""

    model_config = SettingsConfigDict(env_prefix="EXOTUNE_UI_", extra="ignore")

    #: A login with no activity (page loads, clicks, edits) for this long ends.
    idle_minutes: float = Field(default=30.0, gt=0, le=24 * 60)
    #: ``auto``: Secure when the request came over https (directly, or as the reverse proxy's
    #: X-Forwarded-Proto says); ``always`` for deployments where the proxy does not say.
    secure_cookie: Literal["auto", "always", "never"] = "auto"
    #: How long the proxy's ticket for one websocket connection to viser stays redeemable.
    ticket_seconds: float = Field(default=30.0, gt=0, le=300)

    @property
    def idle_s(self) -> float:
        return self.idle_minutes * 60.0
