"""Settings from the environment (prefix INDOORNAV_), obtained through a cached
`get_settings()` so tests can override them."""

from __future__ import annotations

from functools import lru_cache
from pathlib import Path

from pydantic_settings import BaseSettings, SettingsConfigDict


class Settings(BaseSettings):
    model_config = SettingsConfigDict(env_prefix="INDOORNAV_", extra="ignore")

    # Where map data lives when the local object store is used (DESIGN.md: INDOORNAV_HOME).
    home: Path = Path("./data")


@lru_cache
def get_settings() -> Settings:
    return Settings()
