"""Settings from the environment (prefix INDOORNAV_), obtained through a cached
`get_settings()` so tests can override them."""

from __future__ import annotations

from functools import lru_cache
from pathlib import Path
from typing import Literal

from pydantic_settings import BaseSettings, SettingsConfigDict


class Settings(BaseSettings):
    model_config = SettingsConfigDict(env_prefix="INDOORNAV_", extra="ignore")

    # Where map data lives when the local object store is used (DESIGN.md: INDOORNAV_HOME).
    home: Path = Path("./data")

    # Object store: "local" keeps objects under {home} (so {home}/maps/{map_id}/...);
    # "s3" talks to MinIO/S3.
    store: Literal["local", "s3"] = "local"
    s3_endpoint: str = "127.0.0.1:9000"  # host:port, as the minio client wants it
    s3_access_key: str = "minioadmin"
    s3_secret_key: str = "minioadmin"
    s3_bucket: str = "indoornav"
    s3_secure: bool = False
    s3_region: str = "us-east-1"

    # Job queue. None means "no Redis configured": `indoornav serve` then launches its own.
    redis_url: str | None = None
    queue_name: str = "indoornav"
    # A job that runs longer than this is handed to another worker (acks are late).
    job_visibility_timeout_s: int = 4 * 3600

    # Local scratch space for workers (photos being built) and services (fetched bundles).
    work_dir: Path | None = None
    # How often a service looks at CURRENT to pick up a newly published map version.
    version_poll_s: float = 1.0

    @property
    def scratch(self) -> Path:
        return self.work_dir if self.work_dir is not None else self.home / "work"


@lru_cache
def get_settings() -> Settings:
    return Settings()
