"""Access, limits and failure answers shared by every service (settings: contracts/settings.py).

Roles, from the request's credentials (`Authorization: Bearer <token>`, `X-API-Key`):
- operator (INDOORNAV_OPERATOR_TOKEN): everything, and alone the dashboard's data, job
  control, POIs and deleting maps;
- contributor (INDOORNAV_UPLOAD_TOKEN): upload photo sets, follow their jobs, read a map's
  statistics;
- public: localise, route, a map's POIs and exports; open, or with INDOORNAV_API_KEY set,
  that key (or either token).

`install(app)` adds what every app needs: the refusal of default secrets outside
development at startup, the early checks of `Guard` (credentials and size of the
bodies that are large, before they are read; content types), CORS for the web client,
and 503 answers when the store or Redis cannot be reached.

The rate limit on /localize is one bucket per client shared by every replica, in Redis
(`SharedRateLimiter`); the client is the direct peer, or the address X-Forwarded-For
names when that peer is a trusted proxy (INDOORNAV_TRUSTED_PROXIES; `client_address`).
"""

from __future__ import annotations

import ipaddress
import logging
import math
import secrets
import threading
import time
from collections import OrderedDict
from collections.abc import AsyncIterator, Callable
from contextlib import asynccontextmanager
from typing import Annotated, Literal

import redis
from fastapi import Depends, FastAPI, HTTPException, Request
from fastapi.exceptions import RequestValidationError
from fastapi.middleware.cors import CORSMiddleware
from fastapi.responses import JSONResponse
from fastapi.security import APIKeyHeader, HTTPAuthorizationCredentials, HTTPBearer
from redis.backoff import NoBackoff
from redis.retry import Retry

from contracts.queue import QueueUnavailable
from contracts.settings import Settings, get_settings, require_safe_settings
from contracts.storage import StorageError

log = logging.getLogger("indoornav.security")

Role = Literal["public", "contributor", "operator"]

# For /docs ("Authorize") and for reading the headers; errors are ours, not theirs.
_bearer = HTTPBearer(auto_error=False, description="upload or operator token")
_api_key = APIKeyHeader(name="X-API-Key", auto_error=False, description="API key")


def _same(a: str, b: str) -> bool:
    return secrets.compare_digest(a.encode(), b.encode())


def roles_of(token: str | None, key: str | None, settings: Settings) -> set[Role]:
    """The roles the presented credentials give."""
    roles: set[Role] = set()
    for cred in (token, key):
        if not cred:
            continue
        if _same(cred, settings.operator_token.get_secret_value()):
            roles |= {"operator", "contributor", "public"}
        elif _same(cred, settings.upload_token.get_secret_value()):
            roles |= {"contributor", "public"}
        elif settings.api_key is not None and _same(cred, settings.api_key.get_secret_value()):
            roles.add("public")
    if settings.api_key is None:
        roles.add("public")
    return roles


_NEEDS = {
    "operator": "the operator token (Authorization: Bearer <token>)",
    "contributor": "the upload token (Authorization: Bearer <token>)",
    "public": "an API key (X-API-Key: <key>)",
}


def check_access(role: Role, token: str | None, key: str | None, settings: Settings) -> None:
    """Raise 401 (no or unknown credentials) or 403 (known, but not enough)."""
    have = roles_of(token, key, settings)
    if role in have:
        return
    presented = bool(token or key)
    known = bool(have - ({"public"} if settings.api_key is None else set()))
    if presented and known:
        raise HTTPException(status_code=403, detail=f"this needs {_NEEDS[role]}")
    what = "invalid credentials" if presented else "no credentials"
    raise HTTPException(
        status_code=401,
        detail=f"{what}: this needs {_NEEDS[role]}",
        headers={"WWW-Authenticate": "Bearer"},
    )


def _from_headers(headers) -> tuple[str | None, str | None]:
    auth = headers.get("authorization") or ""
    scheme, _, value = auth.partition(" ")
    token = value.strip() if scheme.lower() == "bearer" and value.strip() else None
    return token, headers.get("x-api-key") or None


def require(role: Role) -> Callable[..., None]:
    def dependency(
        request: Request,
        _b: Annotated[HTTPAuthorizationCredentials | None, Depends(_bearer)],
        _k: Annotated[str | None, Depends(_api_key)],
    ) -> None:
        token, key = _from_headers(request.headers)
        check_access(role, token, key, get_settings())

    dependency.__name__ = f"require_{role}"
    return dependency


Operator = Depends(require("operator"))
Contributor = Depends(require("contributor"))
Public = Depends(require("public"))


# --- rate limit -------------------------------------------------------------------------


class RateLimiter:
    """A token bucket per client, in this process (bounded: the least recently seen
    clients are forgotten first). With several replicas each limits on its own: used
    when no Redis is configured, and while Redis does not answer (`SharedRateLimiter`)."""

    def __init__(self, per_minute: float, burst: int, max_clients: int = 50_000):
        self.rate = per_minute / 60.0
        self.burst = max(1, burst)
        self.max_clients = max_clients
        self._b: OrderedDict[str, tuple[float, float]] = OrderedDict()
        self._lock = threading.Lock()

    def take(self, client: str) -> float:
        """0 when the request may go ahead, else the seconds until it may."""
        now = time.monotonic()
        with self._lock:
            tokens, last = self._b.pop(client, (float(self.burst), now))
            tokens = min(self.burst, tokens + (now - last) * self.rate)
            if tokens >= 1.0:
                self._b[client] = (tokens - 1.0, now)
                wait = 0.0
            else:
                self._b[client] = (tokens, now)
                wait = (1.0 - tokens) / self.rate
            while len(self._b) > self.max_clients:
                self._b.popitem(last=False)
        return wait


# GCRA (the generic cell rate algorithm): the token bucket above kept as one number per
# client, the time at which its bucket is full again ("theoretical arrival time", TAT).
# A request at `now` goes ahead when TAT - now <= tolerance (burst - 1 intervals), and
# moves TAT one interval on; else it is refused, and may go ahead in TAT - now - tolerance.
# One script: atomic, however many replicas ask at once; Redis's clock, not theirs.
# KEYS[1] the client's key; ARGV interval and tolerance in microseconds. Returns the
# microseconds to wait (0: go ahead).
_GCRA = """
local t = redis.call('TIME')
local now = tonumber(t[1]) * 1000000 + tonumber(t[2])
local interval = tonumber(ARGV[1])
local tolerance = tonumber(ARGV[2])
local tat = tonumber(redis.call('GET', KEYS[1]) or now)
if tat < now then tat = now end
local early = tat - now - tolerance
if early > 0 then return math.ceil(early) end
tat = tat + interval
redis.call('SET', KEYS[1], string.format('%d', tat), 'PX', math.ceil((tat - now) / 1000) + 1)
return 0
"""


class SharedRateLimiter:
    """The same limit as `RateLimiter` (bursts of `burst`, then `per_minute`), one bucket
    per client in Redis, so that N replicas together allow what one would. While Redis
    does not answer, this process's own bucket stands in (each replica then limits alone,
    as before): neither is every query refused nor is the limit dropped. The client is
    kept no longer than its bucket takes to fill."""

    RETRY_REDIS_S = 5.0

    def __init__(self, url: str, per_minute: float, burst: int, namespace: str):
        # Short timeouts, no retries: the limit must never hold a query up for long.
        self.r = redis.Redis.from_url(
            url,
            socket_connect_timeout=0.5,
            socket_timeout=0.5,
            retry=Retry(NoBackoff(), 0),
        )
        self.interval_us = 60e6 / per_minute
        self.tolerance_us = self.interval_us * (max(1, burst) - 1)
        self.namespace = namespace
        self.local = RateLimiter(per_minute, burst)
        self._script = self.r.register_script(_GCRA)
        self._down_until = 0.0

    def take(self, client: str) -> float:
        """0 when the request may go ahead, else the seconds until it may."""
        if time.monotonic() >= self._down_until:
            try:
                wait_us = self._script(
                    keys=[f"{self.namespace}:{client}"],
                    args=[f"{self.interval_us:.0f}", f"{self.tolerance_us:.0f}"],
                )
                return int(wait_us) / 1e6
            except redis.RedisError as exc:
                self._down_until = time.monotonic() + self.RETRY_REDIS_S
                log.warning("rate limit: Redis unavailable (%s); this process limits alone", exc)
        return self.local.take(client)


_limiters: dict[tuple, RateLimiter | SharedRateLimiter] = {}


def limiter_for(s: Settings, name: str = "localize") -> RateLimiter | SharedRateLimiter:
    """The limiter of these settings: shared through Redis when one is configured (the
    keys under the queue's name: one deployment's replicas share them), else this
    process's own."""
    key = (name, s.localize_rate_per_min, s.localize_burst, s.redis_url, s.queue_name)
    limiter = _limiters.get(key)
    if limiter is None:
        if s.redis_url:
            ns = f"indoornav:ratelimit:{s.queue_name}:{name}"
            made: RateLimiter | SharedRateLimiter = SharedRateLimiter(
                s.redis_url, s.localize_rate_per_min, s.localize_burst, ns
            )
        else:
            made = RateLimiter(s.localize_rate_per_min, s.localize_burst)
        limiter = _limiters.setdefault(key, made)
    return limiter


def _ip(text: str) -> ipaddress.IPv4Address | ipaddress.IPv6Address | None:
    """An address of X-Forwarded-For ("1.2.3.4", "1.2.3.4:80", "[::1]:80", "::1")."""
    text = text.strip().strip('"')
    if text.startswith("["):
        text = text[1:].partition("]")[0]
    elif text.count(":") == 1:
        text = text.partition(":")[0]
    try:
        return ipaddress.ip_address(text)
    except ValueError:
        return None


def _trusted(ip, networks) -> bool:
    return ip is not None and any(ip.version == n.version and ip in n for n in networks)


def client_address(request: Request, s: Settings | None = None) -> str:
    """Who sent the request: the direct peer, unless it is a trusted proxy
    (INDOORNAV_TRUSTED_PROXIES); then X-Forwarded-For is read from the right (each proxy
    appends the address it was reached from) and the first address that is not a trusted
    proxy is the client. What stands left of it was written by the client, and is not
    believed. Run uvicorn with --no-proxy-headers so that the peer is the real one (by
    default it believes X-Forwarded-For from 127.0.0.1 itself)."""
    s = s or get_settings()
    peer = request.client.host if request.client else "unknown"
    networks = s.trusted_proxy_networks
    if not networks or not _trusted(_ip(peer), networks):
        return peer
    hops = [h for v in request.headers.getlist("x-forwarded-for") for h in v.split(",")]
    client = peer
    for hop in reversed(hops):
        ip = _ip(hop)
        if ip is None:  # not an address: the last one a trusted proxy vouched for stands
            break
        client = str(ip)
        if not _trusted(ip, networks):
            break
    return client


def localize_rate_limit(request: Request) -> None:
    """Dependency of /localize: 429 with Retry-After when a client sends too many."""
    s = get_settings()
    if s.localize_rate_per_min <= 0:
        return
    client = client_address(request, s)
    wait = limiter_for(s).take(client)
    if wait > 0:
        raise HTTPException(
            status_code=429,
            detail=f"too many localisation requests from {client}: at most "
            f"{s.localize_rate_per_min:g} a minute (bursts of {s.localize_burst}); "
            f"try again in {math.ceil(wait)} s",
            headers={"Retry-After": str(math.ceil(wait))},
        )


# --- the early checks -----------------------------------------------------------------


def _route_of(method: str, path: str) -> str | None:
    """Which of the endpoints with bodies a request is for (None: none of them)."""
    parts = path.strip("/").split("/")
    if (
        method == "POST"
        and len(parts) == 4
        and parts[:2] == ["v1", "maps"]
        and parts[3] in ("photosets", "localize", "route", "pois")
    ):
        return parts[3]
    return None


_MULTIPART = {"photosets", "localize"}
_ROLE_OF = {"photosets": "contributor", "localize": "public"}


def _limit_for(route: str | None, s: Settings) -> int:
    if route == "photosets":
        return s.max_upload_bytes
    if route == "localize":
        return s.max_query_bytes
    return s.max_body_bytes


def _send_json(status: int, detail: str, headers: dict[str, str] | None = None):
    return JSONResponse({"detail": detail}, status_code=status, headers=headers)


class BodyTooLarge(HTTPException):
    def __init__(self, limit: int):
        super().__init__(status_code=413, detail=f"request body over the limit of {limit} bytes")


class Guard:
    """ASGI middleware: before a body is read, refuse a request whose credentials cannot
    upload or localise, whose declared size is over the limit, or whose content type is
    not the one the endpoint takes; while it is read, stop at the limit (413)."""

    def __init__(self, app):
        self.app = app

    async def __call__(self, scope, receive, send):
        if scope["type"] != "http":
            return await self.app(scope, receive, send)
        s = get_settings()
        route = _route_of(scope["method"], scope["path"])
        headers = {k.decode("latin-1").lower(): v.decode("latin-1") for k, v in scope["headers"]}
        limit = _limit_for(route, s)

        refusal = None
        if route in _ROLE_OF:
            token, key = _from_headers(headers)
            try:
                check_access(_ROLE_OF[route], token, key, s)  # type: ignore[arg-type]
            except HTTPException as exc:
                refusal = _send_json(exc.status_code, exc.detail, exc.headers)
        if refusal is None and route is not None:
            ctype = headers.get("content-type", "").split(";")[0].strip().lower()
            want = "multipart/form-data" if route in _MULTIPART else "application/json"
            if ctype != want:
                refusal = _send_json(
                    415, f"content type {ctype or 'none'!r}: this endpoint takes {want}"
                )
        if refusal is None:
            declared = headers.get("content-length")
            if declared is not None:
                try:
                    n = int(declared)
                except ValueError:
                    refusal = _send_json(400, "invalid Content-Length")
                else:
                    if n > limit:
                        refusal = _send_json(
                            413, f"request body of {n} bytes is over the limit of {limit} bytes"
                        )
        if refusal is not None:
            return await refusal(scope, receive, send)

        seen = 0

        async def receive_limited():
            nonlocal seen
            message = await receive()
            if message["type"] == "http.request":
                seen += len(message.get("body", b""))
                if seen > limit:
                    raise BodyTooLarge(limit)
            return message

        await self.app(scope, receive_limited, send)


# --- failures and startup ---------------------------------------------------------------


def _unavailable(what: str):
    async def handler(request: Request, exc: Exception) -> JSONResponse:
        # The reason, not the request: no photo or token goes to the log.
        log.warning("%s %s: %s unavailable: %s", request.method, request.url.path, what, exc)
        return JSONResponse(
            {"detail": f"{what} unavailable, try again later: {exc}"},
            status_code=503,
            headers={"Retry-After": "5"},
        )

    return handler


async def _invalid(request: Request, exc: RequestValidationError) -> JSONResponse:
    """422 with where and why, without echoing the input: FastAPI's own answer repeats
    it, which fails to render (a 500) for NaN and would copy large bodies back."""
    errors = [
        {"type": e.get("type"), "loc": [str(x) for x in e.get("loc", ())], "msg": e.get("msg")}
        for e in exc.errors()[:20]
    ]
    return JSONResponse({"detail": errors}, status_code=422)


def install(app: FastAPI) -> FastAPI:
    """Everything a service app needs around its routes (see the module docstring)."""
    s = get_settings()
    app.add_exception_handler(RequestValidationError, _invalid)
    app.add_exception_handler(StorageError, _unavailable("object store"))
    app.add_exception_handler(QueueUnavailable, _unavailable("job queue"))
    app.add_exception_handler(redis.RedisError, _unavailable("job queue (Redis)"))
    app.add_middleware(Guard)
    origins = s.cors_origin_list
    if origins:
        app.add_middleware(
            CORSMiddleware,
            allow_origins=origins,
            allow_methods=["GET", "POST", "DELETE"],
            allow_headers=["Authorization", "X-API-Key", "Content-Type"],
            expose_headers=["X-Map-Version", "Retry-After"],
            max_age=600,
        )
    return app


def checked_lifespan(on_shutdown: Callable[[], None] | None = None):
    """A lifespan that refuses to start on default secrets outside development."""

    @asynccontextmanager
    async def lifespan(app: FastAPI) -> AsyncIterator[None]:
        settings = get_settings()
        require_safe_settings(settings)
        if settings.env == "development":
            log.info("development settings: embedded default tokens are accepted")
        try:
            yield
        finally:
            if on_shutdown is not None:
                on_shutdown()

    return lifespan
