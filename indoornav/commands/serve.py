"""`indoornav serve [--host 127.0.0.1] [--port 8000]`: every service and a worker on this
machine, behind one address, with embedded defaults.

- Redis: INDOORNAV_REDIS_URL when set; otherwise a redis-server launched here on a free
  loopback port, without persistence, stopped on exit.
- Store: INDOORNAV_STORE (local by default, under INDOORNAV_HOME).
- Worker: one Celery worker process (solo pool: a build uses every core through Ray
  already), its log in {scratch}/worker.log; --no-worker when workers run elsewhere.
"""

from __future__ import annotations

import os
import shutil
import socket
import subprocess
import sys
import tempfile
import time
from dataclasses import dataclass, field
from pathlib import Path


def register(sub) -> None:
    p = sub.add_parser("serve", help="run every service and a worker behind one address")
    p.add_argument("--host", default="127.0.0.1")
    p.add_argument("--port", type=int, default=8000)
    p.add_argument("--no-worker", action="store_true", help="do not start a worker here")
    p.set_defaults(func=_serve)


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _wait_port(host: str, port: int, proc: subprocess.Popen, what: str, timeout: float) -> None:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if proc.poll() is not None:
            raise RuntimeError(f"{what} exited with code {proc.returncode}")
        try:
            with socket.create_connection((host, port), timeout=0.5):
                return
        except OSError:
            time.sleep(0.1)
    raise RuntimeError(f"{what} did not listen on {host}:{port} within {timeout:.0f} s")


@dataclass
class Embedded:
    """The processes `serve` and `demo` start beside the services, stopped in reverse."""

    procs: list[tuple[str, subprocess.Popen]] = field(default_factory=list)
    tmp: list[Path] = field(default_factory=list)

    def start_redis(self) -> str:
        from indoornav.cli import UserError

        exe = shutil.which("redis-server")
        if exe is None:
            raise UserError(
                "no Redis configured (INDOORNAV_REDIS_URL) and no redis-server installed "
                "to launch one (scripts/setup.sh installs it)"
            )
        port = _free_port()
        d = Path(tempfile.mkdtemp(prefix="indoornav-redis-"))
        self.tmp.append(d)
        proc = subprocess.Popen(
            [exe, "--port", str(port), "--bind", "127.0.0.1", "--save", "", "--appendonly",
             "no", "--dir", str(d)],
            cwd=d, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
        )  # fmt: skip
        self.procs.append(("redis-server", proc))
        _wait_port("127.0.0.1", port, proc, "redis-server", 20)
        return f"redis://127.0.0.1:{port}/0"

    def start_worker(self, log_path: Path, queue: str) -> subprocess.Popen:
        log_path.parent.mkdir(parents=True, exist_ok=True)
        log = open(log_path, "ab")  # noqa: SIM115 (lives as long as the worker)
        proc = subprocess.Popen(
            [sys.executable, "-m", "celery", "-A", "workers.celery_app:app", "worker",
             "--pool", "solo", "-Q", queue, "-n", f"indoornav-{os.getpid()}@%h",
             "--without-gossip", "--without-mingle", "-l", "INFO"],
            stdout=log, stderr=subprocess.STDOUT, env=os.environ.copy(),
        )  # fmt: skip
        self.procs.append(("worker", proc))
        return proc

    def stop(self) -> None:
        for _name, proc in reversed(self.procs):
            if proc.poll() is None:
                proc.terminate()
                try:
                    proc.wait(20)
                except subprocess.TimeoutExpired:
                    proc.kill()
                    proc.wait()
        self.procs.clear()
        for d in self.tmp:
            shutil.rmtree(d, ignore_errors=True)
        self.tmp.clear()


def prepare(embedded: Embedded, *, worker: bool = True, quiet: bool = False):
    """Launch Redis if none is configured and a worker; returns the settings in force."""
    from contracts.settings import get_settings

    settings = get_settings()
    if not settings.redis_url:
        os.environ["INDOORNAV_REDIS_URL"] = embedded.start_redis()
        get_settings.cache_clear()
        settings = get_settings()
        if not quiet:
            print(f"serve: launched redis at {settings.redis_url}", file=sys.stderr)
    if worker:
        log = settings.scratch / "worker.log"
        embedded.start_worker(log, settings.queue_name)
        if not quiet:
            print(f"serve: started a worker (log: {log})", file=sys.stderr)
    return settings


def make_server(host: str, port: int):
    import uvicorn

    from services.gateway import create_app

    config = uvicorn.Config(create_app(), host=host, port=port, log_level="warning")
    return uvicorn.Server(config)


def check_settings() -> None:
    """Outside development, refuse default secrets before anything is started."""
    from contracts.settings import InsecureSettings, get_settings, require_safe_settings
    from indoornav.cli import UserError

    try:
        require_safe_settings(get_settings())
    except InsecureSettings as exc:
        raise UserError(str(exc)) from None


def dashboard_link(base: str, path: str = "/dashboard/") -> str:
    """The dashboard's address; in development with the (embedded, known) operator token
    in its fragment, which the page keeps for the tab and no server ever receives."""
    from contracts.settings import get_settings

    s = get_settings()
    if s.env == "development":
        return f"{base}{path}#token={s.operator_token.get_secret_value()}"
    return f"{base}{path} (sign in with INDOORNAV_OPERATOR_TOKEN)"


def _serve(args) -> int:
    check_settings()
    embedded = Embedded()
    try:
        settings = prepare(embedded, worker=not args.no_worker)
        server = make_server(args.host, args.port)
        base = f"http://{args.host}:{args.port}"
        print(
            f"serve: store={settings.store} home={settings.home} env={settings.env}\n"
            f"serve: API {base}/docs · mobile page {base}/app/\n"
            f"serve: dashboard {dashboard_link(base)}",
            file=sys.stderr,
        )
        server.run()
    finally:
        embedded.stop()
    return 0
