"""Settings from the environment (prefix INDOORNAV_), obtained through a cached
`get_settings()` so tests can override them."""

from __future__ import annotations

import ipaddress
from functools import lru_cache
from pathlib import Path
from typing import Literal

from pydantic import SecretStr, field_validator
from pydantic_settings import BaseSettings, SettingsConfigDict

# Embedded defaults: what `indoornav serve`, `make demo` and the tests run with. Outside
# development they are refused (`insecure_settings`).
DEV_UPLOAD_TOKEN = "dev-upload-token"
DEV_OPERATOR_TOKEN = "dev-operator-token"
DEV_S3_SECRETS = ("minioadmin",)
# .env.example's placeholders start with this: a copy nobody edited is refused too.
PLACEHOLDER_PREFIX = "change-me"
MIN_SECRET_CHARS = 16


class Settings(BaseSettings):
    model_config = SettingsConfigDict(env_prefix="INDOORNAV_", extra="ignore")

    # "production" refuses to start on embedded default or missing secrets.
    env: Literal["development", "production"] = "development"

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

    # A worker lowers its CPU priority by this much (os.nice): a map build uses every core
    # for minutes, and on a machine it shares with the services the queries come first.
    worker_nice: int = 10

    # Local scratch space for workers (photos being built) and services (fetched bundles).
    work_dir: Path | None = None
    # How often a service looks at CURRENT to pick up a newly published map version.
    version_poll_s: float = 1.0

    # Access (services/security.py). Contributors upload with the upload token; operators
    # (dashboard data, job control, POIs, deleting maps) need the operator token; both go
    # as `Authorization: Bearer <token>`. Localise, route and the map's public data are
    # open unless an API key is set, then they need `X-API-Key: <key>` (or a token).
    upload_token: SecretStr = SecretStr(DEV_UPLOAD_TOKEN)
    operator_token: SecretStr = SecretStr(DEV_OPERATOR_TOKEN)
    api_key: SecretStr | None = None

    # Limits. Bodies over a limit are refused with 413 before they are read whole.
    max_upload_bytes: int = 4 * 1024**3  # one photo-set upload (every photo + GCP file)
    max_photo_bytes: int = 50 * 1024**2  # one photo of a set
    max_query_bytes: int = 25 * 1024**2  # one /localize request
    max_body_bytes: int = 1024**2  # any other request (JSON bodies)
    # Width x height a photo may declare, checked from its header before any decoding
    # (a 20000x20000 PNG is a few hundred KB and would decode to 1.2 GB).
    max_image_pixels: int = 60_000_000
    # An uploaded photo whose long side is over this is stored scaled to it, once, upright
    # and with its EXIF kept true (pipeline.exif.shrink_photo): mapping describes photos
    # at 1024 px and instruction photos are shown at 1024 px, so a 12-48 MP original only
    # costs storage and decoding. 0 stores photos as uploaded.
    max_photo_long_side: int = 2048
    # Per-client (address) token bucket on /localize: this many a minute, bursts of
    # `localize_burst`; 0 turns it off.
    localize_rate_per_min: float = 60.0
    localize_burst: int = 10
    # The reverse proxies in front of the services: addresses or networks, comma-separated
    # ("10.0.0.5, 10.1.0.0/16"). A request whose direct peer is one of them is taken to be
    # from the client its X-Forwarded-For names (the nearest address not itself a proxy);
    # from any other peer the header is ignored. Empty: no proxy is trusted.
    trusted_proxies: str = ""
    # Origins the web client may be served from when it is not served by the gateway
    # itself (comma-separated, e.g. "https://nav.example.org"; "*" for any).
    cors_origins: str = ""

    @field_validator("api_key", mode="before")
    @classmethod
    def _empty_key_is_none(cls, v):
        # compose passes an unset variable as "": no key, localise and route are open.
        raw = v.get_secret_value() if isinstance(v, SecretStr) else v
        return None if raw is None or not str(raw).strip() else v

    @field_validator("trusted_proxies")
    @classmethod
    def _proxies_parse(cls, v: str) -> str:
        for item in v.split(","):
            if item.strip():
                try:
                    ipaddress.ip_network(item.strip(), strict=False)
                except ValueError:
                    raise ValueError(f"not an address or network: {item.strip()!r}") from None
        return v

    @property
    def scratch(self) -> Path:
        return self.work_dir if self.work_dir is not None else self.home / "work"

    @property
    def cors_origin_list(self) -> list[str]:
        return [o.strip().rstrip("/") for o in self.cors_origins.split(",") if o.strip()]

    @property
    def trusted_proxy_networks(self) -> list[ipaddress.IPv4Network | ipaddress.IPv6Network]:
        return [
            ipaddress.ip_network(p.strip(), strict=False)
            for p in self.trusted_proxies.split(",")
            if p.strip()
        ]


class InsecureSettings(RuntimeError):
    """Production settings with missing or embedded default secrets."""


def _weak(value: str, defaults: tuple[str, ...]) -> str | None:
    """Why a secret is not fit for production, or None."""
    if not value or value in defaults:
        return "is unset or the development default"
    if value.lower().startswith(PLACEHOLDER_PREFIX):
        return "is still .env.example's placeholder"
    if len(value) < MIN_SECRET_CHARS:
        return f"is shorter than {MIN_SECRET_CHARS} characters"
    return None


def insecure_settings(settings: Settings, *, role: str = "services") -> list[str]:
    """What is wrong with the secrets of `settings` for production (empty: nothing).

    `role` is "services" (every secret) or "worker" (the store's only: workers take no
    HTTP requests)."""
    problems = []
    dev_tokens = (DEV_UPLOAD_TOKEN, DEV_OPERATOR_TOKEN)
    up = settings.upload_token.get_secret_value()
    op = settings.operator_token.get_secret_value()
    if role == "services":
        for name, value in (("INDOORNAV_UPLOAD_TOKEN", up), ("INDOORNAV_OPERATOR_TOKEN", op)):
            why = _weak(value, dev_tokens)
            if why:
                problems.append(f"{name} {why}")
        if up == op:
            problems.append("INDOORNAV_UPLOAD_TOKEN and INDOORNAV_OPERATOR_TOKEN are the same")
        if settings.api_key is not None:
            key = settings.api_key.get_secret_value()
            why = _weak(key, dev_tokens)
            if why:
                problems.append(f"INDOORNAV_API_KEY {why}")
            if key in (up, op):
                problems.append("INDOORNAV_API_KEY must differ from the tokens")
        if "*" in settings.cors_origin_list:
            problems.append("INDOORNAV_CORS_ORIGINS is '*': name the web client's origins")
    if settings.store == "s3":
        for name, value in (
            ("INDOORNAV_S3_ACCESS_KEY", settings.s3_access_key),
            ("INDOORNAV_S3_SECRET_KEY", settings.s3_secret_key),
        ):
            if value in DEV_S3_SECRETS or value.lower().startswith(PLACEHOLDER_PREFIX):
                problems.append(f"{name} is MinIO's default or .env.example's placeholder")
    return problems


def require_safe_settings(settings: Settings, *, role: str = "services") -> None:
    """Refuse to start in production with default or missing secrets (a clear message)."""
    if settings.env == "development":
        return
    problems = insecure_settings(settings, role=role)
    # Redis holds the job queue and records: reachable beyond this host, it needs its
    # password (requirepass) in the URL. A loopback or unix-socket Redis is exempt: the
    # one `indoornav serve` launches for itself listens on 127.0.0.1 only.
    if settings.redis_url:
        from urllib.parse import parse_qs, urlsplit

        url = urlsplit(settings.redis_url)
        password = url.password or parse_qs(url.query).get("password", [""])[0]
        local = url.scheme == "unix" or url.hostname in ("127.0.0.1", "localhost", "::1")
        if not password and not local:
            problems.append("INDOORNAV_REDIS_URL has no password (redis://:PASSWORD@host)")
        elif password.lower().startswith(PLACEHOLDER_PREFIX):
            problems.append("INDOORNAV_REDIS_URL's password is .env.example's placeholder")
    if problems:
        raise InsecureSettings(
            f"refusing to start with INDOORNAV_ENV={settings.env}: "
            + "; ".join(problems)
            + " (set them in the environment, or INDOORNAV_ENV=development for a trial run)"
        )


@lru_cache
def get_settings() -> Settings:
    return Settings()
