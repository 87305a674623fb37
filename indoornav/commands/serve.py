"""`indoornav serve [--host 127.0.0.1] [--port 8000]`: every service and a worker on this
machine, behind one address, with embedded defaults.

- Redis: INDOORNAV_REDIS_URL when set; otherwise a redis-server launched here on a free
  loopback port, without persistence, stopped on exit.
- Store: INDOORNAV_STORE (local by default, under INDOORNAV_HOME).
- Worker: one Celery worker process (solo pool: a build uses every core through Ray
  already), its log in {scratch}/worker.log; --no-worker when workers run elsewhere.

Stopping (SIGINT, SIGTERM, SIGHUP): the gateway finishes its requests (at most
`GRACEFUL_S`), then what serve started is stopped in reverse, each with a grace before it
is killed, and last whatever those processes started themselves (a local Ray cluster's),
all within about 10 s. Children run in their own session, so a terminal's Ctrl-C reaches
serve alone and the order holds (the worker goes before the Redis it acknowledges to);
and they die with serve (PR_SET_PDEATHSIG) if it is killed outright.
"""

from __future__ import annotations

import atexit
import contextlib
import ctypes
import os
import shutil
import signal
import socket
import subprocess
import sys
import tempfile
import threading
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import IO, Any

from indoornav.ports import free_port as _free_port

# Seconds each stage of stopping may take; they add up to under 10 s. uvicorn waits this
# long for requests in flight. A Celery worker's warm shutdown waits for its running task
# (a build: minutes), so it is killed after its grace: the task's message was not
# acknowledged (acks are late) and goes to the next worker, which reuses the finished steps.
GRACEFUL_S = 2.0
STOP_GRACE_S = {"worker": 3.0, "redis-server": 1.5}
DEFAULT_GRACE_S = 2.0
DESCENDANTS_GRACE_S = 1.0


def register(sub) -> None:
    p = sub.add_parser("serve", help="run every service and a worker behind one address")
    p.add_argument("--host", default="127.0.0.1")
    p.add_argument("--port", type=int, default=8000)
    p.add_argument("--no-worker", action="store_true", help="do not start a worker here")
    p.set_defaults(func=_serve)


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


# --- children that end with serve ----------------------------------------------------------

_PR_SET_PDEATHSIG = 1  # prctl(2)
_prctl: Any = None


def _die_with_parent() -> Callable[[], None] | None:
    """A preexec_fn (Linux) asking the kernel to SIGKILL the child when the thread that
    started it ends, as when serve is killed without a chance to stop anything. libc's
    prctl is looked up here, before the fork: the child only calls it. None elsewhere."""
    global _prctl
    if not sys.platform.startswith("linux"):
        return None
    if _prctl is None:
        try:
            _prctl = ctypes.CDLL(None, use_errno=True).prctl
        except (OSError, AttributeError):
            return None
    prctl, parent = _prctl, os.getpid()

    def preexec() -> None:
        prctl(_PR_SET_PDEATHSIG, int(signal.SIGKILL), 0, 0, 0)
        if os.getppid() != parent:  # the parent died before the request took effect
            os.kill(os.getpid(), signal.SIGKILL)

    return preexec


def _exit_on_signal(signum: int, _frame) -> None:
    raise SystemExit(128 + signum)


def exit_on_termination() -> None:
    """SIGTERM and SIGHUP end this process as SystemExit, so that `finally` blocks (and
    `Embedded.stop`) run: by default they end it at once and orphan its children. SIGINT
    already raises KeyboardInterrupt. uvicorn's Server.run takes these signals over while
    it runs and, once shut down, raises the one it caught again with the handler found
    before it: this one. Called again after the services are imported: pycolmap's
    logging installs a C handler that aborts on SIGTERM, unseen by Python (getsignal
    still names this one), which `signal.signal` replaces. A handler someone set on
    purpose (SIG_IGN under nohup, another function) is left. Main thread only."""
    if threading.current_thread() is not threading.main_thread():
        return
    for sig in (signal.SIGTERM, signal.SIGHUP):
        if signal.getsignal(sig) in (signal.SIG_DFL, None, _exit_on_signal):
            signal.signal(sig, _exit_on_signal)


@contextlib.contextmanager
def _signals_held() -> Iterator[None]:
    """No second Ctrl-C or SIGTERM interrupts the stopping half-way (it is bounded)."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    sigs = (signal.SIGINT, signal.SIGTERM, signal.SIGHUP)
    old = {sig: signal.signal(sig, signal.SIG_IGN) for sig in sigs}
    try:
        yield
    finally:
        for sig, handler in old.items():
            signal.signal(sig, handler)


def _descendants(pids: list[int]) -> list[Any]:
    """Every process below `pids` now (psutil.Process objects, which know their start time
    and so are never confused with a later process of the same pid)."""
    try:
        import psutil
    except ImportError:  # without psutil: Ray's own processes die with their parent
        return []
    out = []
    for pid in pids:
        with contextlib.suppress(psutil.Error):
            out.extend(psutil.Process(pid).children(recursive=True))
    return out


def _end(proc: subprocess.Popen, grace: float) -> None:
    if proc.poll() is None:
        with contextlib.suppress(ProcessLookupError):
            proc.terminate()
        try:
            proc.wait(grace)
            return
        except subprocess.TimeoutExpired:
            pass
        with contextlib.suppress(ProcessLookupError):
            proc.kill()
    proc.wait()


def _end_all(procs: list[Any], grace: float) -> None:
    if not procs:
        return
    import psutil

    alive = []
    for p in procs:
        with contextlib.suppress(psutil.Error):
            p.terminate()
            alive.append(p)
    _, alive = psutil.wait_procs(alive, timeout=grace)
    for p in alive:
        with contextlib.suppress(psutil.Error):
            p.kill()
    psutil.wait_procs(alive, timeout=grace)


@dataclass
class Embedded:
    """The processes `serve` and `demo` start beside the services, stopped in reverse."""

    procs: list[tuple[str, subprocess.Popen]] = field(default_factory=list)
    tmp: list[Path] = field(default_factory=list)
    files: list[IO] = field(default_factory=list)
    _at_exit: bool = field(default=False, init=False, repr=False)

    def launch(self, name: str, argv: list[str], **popen: Any) -> subprocess.Popen:
        """Start a child that `stop` ends: in its own session (a terminal's signals go to
        serve, which stops the children in order) and killed by the kernel if this
        process dies first. Start children from the main thread (or one that lives as long):
        the kernel ties them to the thread that started them."""
        if not self._at_exit:
            atexit.register(self.stop)  # whatever path the caller leaves by
            self._at_exit = True
        proc = subprocess.Popen(
            argv, start_new_session=True, preexec_fn=_die_with_parent(), **popen
        )
        self.procs.append((name, proc))
        return proc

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
        proc = self.launch(
            "redis-server",
            [exe, "--port", str(port), "--bind", "127.0.0.1", "--save", "", "--appendonly",
             "no", "--dir", str(d)],
            cwd=d, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
        )  # fmt: skip
        _wait_port("127.0.0.1", port, proc, "redis-server", 20)
        return f"redis://127.0.0.1:{port}/0"

    def start_worker(self, log_path: Path, queue: str) -> subprocess.Popen:
        log_path.parent.mkdir(parents=True, exist_ok=True)
        log = open(log_path, "ab")  # noqa: SIM115 (lives as long as the worker)
        self.files.append(log)
        return self.launch(
            "worker",
            [sys.executable, "-m", "celery", "-A", "workers.celery_app:app", "worker",
             "--pool", "solo", "-Q", queue, "-n", f"indoornav-{os.getpid()}@%h",
             "--without-gossip", "--without-mingle", "-l", "INFO"],
            stdout=log, stderr=subprocess.STDOUT, env=os.environ.copy(),
        )  # fmt: skip

    def stop(self) -> None:
        """End the children in reverse (SIGTERM, then SIGKILL after their grace), then
        whatever they had started (snapshotted first: once a child is gone its own
        children are no longer found under it). Idempotent."""
        with _signals_held():
            procs = list(reversed(self.procs))
            below = _descendants([p.pid for _, p in procs if p.poll() is None])
            for name, proc in procs:
                _end(proc, STOP_GRACE_S.get(name, DEFAULT_GRACE_S))
            _end_all(below, DESCENDANTS_GRACE_S)
            self.procs.clear()
            for f in self.files:
                f.close()
            self.files.clear()
            for d in self.tmp:
                shutil.rmtree(d, ignore_errors=True)
            self.tmp.clear()


def prepare(embedded: Embedded, *, worker: bool = True, quiet: bool = False):
    """Launch Redis if none is configured and a worker; returns the settings in force."""
    from contracts.settings import get_settings

    exit_on_termination()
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

    # proxy_headers off: uvicorn would believe X-Forwarded-For from 127.0.0.1 by itself;
    # INDOORNAV_TRUSTED_PROXIES says whom the services believe (services/security.py).
    config = uvicorn.Config(
        create_app(), host=host, port=port, log_level="warning",
        timeout_graceful_shutdown=GRACEFUL_S, proxy_headers=False,
    )  # fmt: skip
    exit_on_termination()  # again: importing the services (pycolmap) took SIGTERM over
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
    exit_on_termination()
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
