"""The docker-compose topology as plain processes on one machine, on loopback.

No container engine is needed: a Ray head and N-1 Ray workers (`ray start --block`, each
node on its own ports and temp dir), M Celery workers (distinct hostnames, all drivers of
that one Ray cluster through RAY_ADDRESS), and the services (api, localize, route,
dashboard, gateway) under uvicorn. Redis and the object store are given (a URL and the
INDOORNAV_S3_* settings), as compose gives them to the same processes.

    python deploy/local_cluster.py --redis-url redis://127.0.0.1:6379/0 \\
        --s3-endpoint 127.0.0.1:9000 --ray-nodes 2 --celery-workers 2

prints where everything listens and runs until Ctrl-C / SIGTERM, then stops what it started.
tests/test_deploy_cluster.py drives the same class.

Every process has directories of its own under the work directory, as each container has
its own volume in compose: `<work>/nodes/<process>/scratch` (INDOORNAV_WORK_DIR),
`.../tmp` (TMPDIR) and, with the S3 store, `.../home` (INDOORNAV_HOME). Nothing on disk is shared
between the Ray nodes or with the Celery workers: the Ray tasks read a job's photos from the
object store (contracts/photos.py). With the local store (no S3 endpoint) INDOORNAV_HOME
is the store and stays one directory for all, as it is for `indoornav serve`.

Every process is started in its own session, and stopped by its own pid (and its process
group, which holds only what it spawned): nothing else on the machine is touched. `ray stop`
is never called, since it stops every Ray on the machine.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import os
import re
import shutil
import signal
import socket
import subprocess
import sys
import tempfile
import time
from dataclasses import dataclass, field
from pathlib import Path

from indoornav.ports import free_port

ROOT = Path(__file__).resolve().parents[1]
BIN = Path(sys.executable).parent

# (name, ASGI app): the services of docker-compose.yml, each alone under uvicorn.
SERVICES: tuple[tuple[str, str], ...] = (
    ("api", "services.api.app:app"),
    ("localize", "services.localize.app:app"),
    ("route", "services.route.app:app"),
    ("dashboard", "services.dashboard.app:app"),
    ("gateway", "services.gateway:app"),
)


@dataclass
class Proc:
    name: str
    popen: subprocess.Popen
    log: Path


@dataclass
class ClusterConfig:
    redis_url: str
    # INDOORNAV_* settings of the store (and anything else the processes should get).
    env: dict[str, str]
    ray_nodes: int = 2
    celery_workers: int = 2
    cpus_per_node: int = 1
    # Per node; Ray's default (30% of RAM) is far too much on a shared machine.
    object_store_bytes: int = 400_000_000
    queue: str = "indoornav"
    services: tuple[tuple[str, str], ...] = SERVICES
    host: str = "127.0.0.1"


@dataclass
class LocalCluster:
    config: ClusterConfig
    work: Path
    procs: list[Proc] = field(default_factory=list)
    ray_address: str = ""
    ports: dict[str, int] = field(default_factory=dict)
    worker_names: list[str] = field(default_factory=list)
    _ray_tmp: Path | None = None

    # --- environment ---------------------------------------------------------------

    def base_env(self) -> dict[str, str]:
        env = {
            **os.environ,
            **self.config.env,
            "RAY_AUTH_MODE": "disabled",
            "RAY_USAGE_STATS_ENABLED": "0",
            "INDOORNAV_REDIS_URL": self.config.redis_url,
            "INDOORNAV_QUEUE_NAME": self.config.queue,
            "PYTHONUNBUFFERED": "1",
        }
        env.pop("RAY_ADDRESS", None)
        return env

    def own_dirs(self, name: str) -> dict[str, Path]:
        """The directories of process `name`, shared with no other: its scratch, its
        temporary files and (with the S3 store, where it holds no objects) its home."""
        root = self.work / "nodes" / name
        dirs = {"INDOORNAV_WORK_DIR": root / "scratch", "TMPDIR": root / "tmp"}
        if self.config.env.get("INDOORNAV_STORE") == "s3":
            dirs["INDOORNAV_HOME"] = root / "home"
        for d in dirs.values():
            d.mkdir(parents=True, exist_ok=True)
        return dirs

    def _own_env(self, name: str, env: dict[str, str]) -> dict[str, str]:
        return {**env, **{k: str(v) for k, v in self.own_dirs(name).items()}}

    def _spawn(self, name: str, argv: list[str], env: dict[str, str]) -> Proc:
        log = self.work / "logs" / f"{name}.log"
        log.parent.mkdir(parents=True, exist_ok=True)
        with open(log, "ab") as fh:
            popen = subprocess.Popen(
                argv, cwd=ROOT, env=env, stdout=fh, stderr=subprocess.STDOUT,
                start_new_session=True,
            )  # fmt: skip
        p = Proc(name, popen, log)
        self.procs.append(p)
        return p

    def tail(self, name: str, n: int = 40) -> str:
        for p in self.procs:
            if p.name == name:
                lines = p.log.read_text(errors="replace").splitlines()
                return "\n".join(lines[-n:])
        return ""

    # --- Ray -----------------------------------------------------------------------

    def _ray_argv(self, node: int) -> list[str]:
        assert self._ray_tmp is not None
        # Every port explicit: two nodes on one host must not both take Ray's fixed
        # defaults (the dashboard agent's 52365, the client server's 10001), and another
        # Ray on this machine may hold them already.
        argv = [
            str(BIN / "ray"), "start", "--block",
            "--node-ip-address", self.config.host,
            "--num-cpus", str(self.config.cpus_per_node),
            "--object-store-memory", str(self.config.object_store_bytes),
            "--temp-dir", str(self._ray_tmp / f"n{node}"),
            "--disable-usage-stats",
            "--node-manager-port", str(free_port()),
            "--object-manager-port", str(free_port()),
            "--dashboard-agent-listen-port", str(free_port()),
            "--dashboard-agent-grpc-port", str(free_port()),
            "--runtime-env-agent-port", str(free_port()),
            "--metrics-export-port", str(free_port()),
        ]  # fmt: skip
        if node == 0:
            argv += [
                "--head", "--port", str(self.ports["ray"]),
                "--include-dashboard", "false",
                "--ray-client-server-port", str(free_port()),
            ]  # fmt: skip
        else:
            argv += ["--address", self.ray_address]
        return argv

    def ray_alive_nodes(self) -> int:
        """Nodes the head reports active (`ray status` reads the GCS; no dashboard needed)."""
        out = subprocess.run(
            [str(BIN / "ray"), "status", "--address", self.ray_address],
            env=self.base_env(), capture_output=True, text=True, timeout=60,
        )  # fmt: skip
        if out.returncode != 0:
            return 0
        active = out.stdout.split("Active:", 1)[-1].split("Pending:", 1)[0]
        return len(re.findall(r"^\s*\d+\s+node_", active, re.M))

    def start_ray(self, timeout: float = 120.0) -> None:
        # Short path: Ray's unix sockets live under the temp dir (sun_path is 108 bytes).
        self._ray_tmp = Path(tempfile.mkdtemp(prefix="inr-"))
        self.ports["ray"] = free_port()
        self.ray_address = f"{self.config.host}:{self.ports['ray']}"
        env = self.base_env()
        # A node's tasks (the raylet's worker processes) inherit its directories.
        head = self._spawn("ray-head", self._ray_argv(0), self._own_env("ray-head", env))
        self._wait_port(self.ports["ray"], head, timeout)
        for i in range(1, self.config.ray_nodes):
            name = f"ray-worker-{i}"
            self._spawn(name, self._ray_argv(i), self._own_env(name, env))
        deadline = time.monotonic() + timeout
        while self.ray_alive_nodes() < self.config.ray_nodes:
            for p in self.procs:
                if p.name.startswith("ray") and p.popen.poll() is not None:
                    raise RuntimeError(f"{p.name} exited:\n{self.tail(p.name)}")
            if time.monotonic() > deadline:
                raise RuntimeError(f"Ray: fewer than {self.config.ray_nodes} nodes joined")
            time.sleep(1.0)

    # --- Celery workers and services -----------------------------------------------

    def start_workers(self) -> None:
        env = {**self.base_env(), "RAY_ADDRESS": self.ray_address}
        for i in range(1, self.config.celery_workers + 1):
            name = f"worker{i}@{socket.gethostname()}"
            wenv = self._own_env(f"worker{i}", env)  # the mapper stages photos in its TMPDIR
            self._spawn(
                f"worker{i}",
                [sys.executable, "-m", "celery", "-A", "workers.celery_app:app", "worker",
                 "--pool", "solo", "-Q", self.config.queue, "-n", name,
                 "--without-gossip", "--without-mingle", "-l", "INFO"],
                wenv,
            )  # fmt: skip
            self.worker_names.append(name)

    def start_services(self, timeout: float = 90.0) -> None:
        started = []
        for name, app in self.config.services:
            port = self.ports[name] = free_port()
            env = self._own_env(name, self.base_env())
            started.append(self._spawn(
                name,
                [sys.executable, "-m", "uvicorn", app, "--host", self.config.host,
                 "--port", str(port), "--log-level", "warning"],
                env,
            ))  # fmt: skip
        for p in started:
            self._wait_port(self.ports[p.name], p, timeout)

    def url(self, service: str) -> str:
        return f"http://{self.config.host}:{self.ports[service]}"

    def _wait_port(self, port: int, proc: Proc, timeout: float) -> None:
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            if proc.popen.poll() is not None:
                raise RuntimeError(f"{proc.name} exited:\n{self.tail(proc.name)}")
            try:
                with socket.create_connection((self.config.host, port), timeout=0.5):
                    return
            except OSError:
                time.sleep(0.2)
        raise RuntimeError(f"{proc.name} did not listen on port {port} in {timeout:.0f} s")

    # --- lifecycle -----------------------------------------------------------------

    def start(self) -> LocalCluster:
        self.work.mkdir(parents=True, exist_ok=True)
        try:
            self.start_ray()
            self.start_workers()
            self.start_services()
        except BaseException:
            self.stop()
            raise
        return self

    def stop(self) -> None:
        """Services first, then workers (they are Ray drivers), then Ray workers, head last."""
        for p in reversed(self.procs):
            _stop(p.popen, timeout=30)
        self.procs.clear()
        if self._ray_tmp is not None:
            shutil.rmtree(self._ray_tmp, ignore_errors=True)
            self._ray_tmp = None

    def describe(self) -> dict:
        return {
            "ray_address": self.ray_address,
            "ray_nodes": self.config.ray_nodes,
            "celery_workers": self.worker_names,
            "services": {name: self.url(name) for name, _ in self.config.services},
            "logs": {p.name: str(p.log) for p in self.procs},
            "dirs": {p.name: str(self.work / "nodes" / p.name) for p in self.procs},
        }


def _stop(popen: subprocess.Popen, timeout: float) -> None:
    """SIGTERM (graceful: Celery's warm shutdown, `ray start --block` stops its node's
    processes), then SIGKILL of the process group this process leads, if still there."""
    if popen.poll() is None:
        popen.terminate()
        try:
            popen.wait(timeout)
        except subprocess.TimeoutExpired:
            popen.kill()
            popen.wait()
    # Stragglers in the group it leads (a Ray worker whose raylet went first): the group id
    # is this child's own pid, so only what it spawned is signalled.
    with contextlib.suppress(ProcessLookupError, PermissionError):
        os.killpg(popen.pid, signal.SIGKILL)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--redis-url", required=True)
    ap.add_argument("--s3-endpoint", help="host:port of MinIO/S3 (else the local store)")
    ap.add_argument("--ray-nodes", type=int, default=2)
    ap.add_argument("--celery-workers", type=int, default=2)
    ap.add_argument("--cpus-per-node", type=int, default=1)
    ap.add_argument("--work", type=Path, default=None)
    args = ap.parse_args(argv)
    env = {k: v for k, v in os.environ.items() if k.startswith("INDOORNAV_")}
    if args.s3_endpoint:
        env.update(INDOORNAV_STORE="s3", INDOORNAV_S3_ENDPOINT=args.s3_endpoint)
    work = args.work or Path(tempfile.mkdtemp(prefix="indoornav-cluster-"))
    cluster = LocalCluster(
        ClusterConfig(
            redis_url=args.redis_url,
            env=env,
            ray_nodes=args.ray_nodes,
            celery_workers=args.celery_workers,
            cpus_per_node=args.cpus_per_node,
        ),
        work=work,
    )
    stop = []
    signal.signal(signal.SIGTERM, lambda *_: stop.append(1))
    cluster.start()
    print(json.dumps(cluster.describe(), indent=2), flush=True)
    try:
        while not stop:
            time.sleep(0.5)
    except KeyboardInterrupt:
        pass
    finally:
        cluster.stop()
    return 0


if __name__ == "__main__":
    sys.exit(main())
