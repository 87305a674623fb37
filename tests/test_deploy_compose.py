"""docker-compose.yml checked against the code, standing in for `docker compose up` (no
Docker engine runs here): it parses; every variable comes from .env.example (or has a
default); every service's image or build, command, ports and environment agree with what
the code reads (contracts/settings.py, RAY_ADDRESS of pipeline/parallel.py, the Celery
app and queue, the S3 settings, the bucket MinIO is given); healthchecks and depends_on
conditions are there and point at real services and real routes; the local launcher runs
the same services."""

from __future__ import annotations

import importlib
import importlib.util
import re
import shlex
import sys
from pathlib import Path
from urllib.parse import urlparse

import pytest
import yaml

from contracts.settings import Settings

ROOT = Path(__file__).resolve().parents[1]
COMPOSE = ROOT / "docker-compose.yml"
ENV_EXAMPLE = ROOT / ".env.example"

PROJECT_IMAGES = {
    "deploy/services.Dockerfile": {"api", "localize", "route", "dashboard", "gateway"},
    "deploy/worker.Dockerfile": {"ray-head", "ray-worker", "worker"},
}
ONE_SHOT = {"minio-init"}
_VAR = re.compile(r"\$\{([A-Za-z_][A-Za-z0-9_]*)(?:(:?[-?])([^}]*))?\}")


def _env_example() -> dict[str, str]:
    out = {}
    for line in ENV_EXAMPLE.read_text().splitlines():
        line = line.strip()
        if line and not line.startswith("#"):
            k, _, v = line.partition("=")
            out[k.strip()] = v.strip()
    return out


def _interpolate(value, env: dict[str, str], used: set[str]):
    """Compose's ${VAR}, ${VAR:-default}, ${VAR:?error}; '$$' is a literal '$'."""
    if isinstance(value, dict):
        return {k: _interpolate(v, env, used) for k, v in value.items()}
    if isinstance(value, list):
        return [_interpolate(v, env, used) for v in value]
    if not isinstance(value, str):
        return value

    def sub(m: re.Match) -> str:
        name, op, arg = m.group(1), m.group(2), m.group(3)
        used.add(name)
        if env.get(name):
            return env[name]
        if op in (":-", "-"):
            return arg
        raise AssertionError(f"${{{name}}} is neither in .env.example nor defaulted")

    parts = value.split("$$")
    return "$".join(_VAR.sub(sub, p) for p in parts)


@pytest.fixture(scope="module")
def compose() -> dict:
    raw = yaml.safe_load(COMPOSE.read_text())
    used: set[str] = set()
    doc = _interpolate(raw, _env_example(), used)
    doc["_used_vars"] = used
    return doc


@pytest.fixture(scope="module")
def services(compose) -> dict[str, dict]:
    return compose["services"]


def _argv(svc: dict) -> list[str]:
    """The command as argv; a `sh -c` script is split into its words."""
    cmd = svc.get("command") or svc.get("entrypoint")
    argv = shlex.split(cmd) if isinstance(cmd, str) else list(cmd)
    if argv[:2] == ["/bin/sh", "-c"]:
        return shlex.split(argv[2])
    return argv


def _opt(argv: list[str], name: str) -> str | None:
    """Value of --name=value / --name value / -n value."""
    for i, a in enumerate(argv):
        if a.startswith(name + "="):
            return a.split("=", 1)[1]
        if a == name and i + 1 < len(argv):
            return argv[i + 1]
    return None


def _settings(svc: dict) -> Settings:
    """The settings this service's process would read (pydantic validates the values)."""
    env = svc.get("environment") or {}
    fields = {}
    for key, value in env.items():
        if key.startswith("INDOORNAV_"):
            name = key.removeprefix("INDOORNAV_").lower()
            assert name in Settings.model_fields, f"{key}: no such setting in contracts"
            fields[name] = value
    return Settings(**fields)


def test_parses_and_every_variable_is_documented(compose):
    assert set(compose["services"]) == set().union(*PROJECT_IMAGES.values()) | {
        "minio", "minio-init", "redis"
    }  # fmt: skip
    # Every variable of .env.example is used, and nothing used is undocumented.
    assert set(_env_example()) == compose["_used_vars"]


def test_project_images_build_from_the_dockerfiles(services):
    requires = re.search(r'requires-python = ">=3\.(\d+),<3\.(\d+)"',
                         (ROOT / "pyproject.toml").read_text())  # fmt: skip
    assert requires
    for dockerfile, names in PROJECT_IMAGES.items():
        text = (ROOT / dockerfile).read_text()
        minor = int(re.search(r"^FROM python:3\.(\d+)", text, re.M).group(1))
        assert int(requires.group(1)) <= minor < int(requires.group(2)), dockerfile
        # Every package the code lives in is copied into the image.
        for pkg in ("contracts", "pipeline", "workers", "services", "indoornav"):
            assert f"COPY {pkg}/ {pkg}/" in text, (dockerfile, pkg)
        for name in names:
            svc = services[name]
            assert svc["build"] == {"context": ".", "dockerfile": dockerfile}, name
            assert svc["image"].startswith("indoornav-" + Path(dockerfile).stem), name
    for name in ("minio", "minio-init", "redis"):
        assert ":" in services[name]["image"] and "build" not in services[name], name


def test_store_settings_agree_with_minio(services):
    minio = services["minio"]
    api_port = _opt(_argv(minio), "--address").lstrip(":")
    bucket_cmd = _argv(services["minio-init"])
    init_env = services["minio-init"]["environment"]
    # The bucket minio-init creates is the one the services use.
    assert any(a.endswith("$INDOORNAV_S3_BUCKET") for a in bucket_cmd), bucket_cmd
    assert "mb" in bucket_cmd and f"http://minio:{api_port}" in bucket_cmd
    for name in set().union(*PROJECT_IMAGES.values()):
        s = _settings(services[name])
        assert s.store == "s3", name
        assert s.s3_endpoint == f"minio:{api_port}", name
        assert s.s3_access_key == minio["environment"]["MINIO_ROOT_USER"], name
        assert s.s3_secret_key == minio["environment"]["MINIO_ROOT_PASSWORD"], name
        assert s.s3_bucket == init_env["INDOORNAV_S3_BUCKET"], name
        assert s.s3_secure is False, name


def test_queue_settings_agree_with_redis_and_the_workers(services):
    redis_argv = _argv(services["redis"])
    redis_port = int(_opt(redis_argv, "--port"))
    assert _opt(redis_argv, "--appendonly") == "yes", "Redis must persist the job records"
    assert any(v.endswith(":/data") for v in services["redis"]["volumes"])
    for name in set().union(*PROJECT_IMAGES.values()):
        s = _settings(services[name])
        url = urlparse(s.redis_url)
        assert (url.scheme, url.hostname, url.port) == ("redis", "redis", redis_port), name
    w = services["worker"]
    argv = _argv(w)
    celery = argv[argv.index("celery") :]
    assert _opt(celery, "-A") == "workers.celery_app:app"
    mod, attr = _opt(celery, "-A").split(":")
    assert importlib.util.find_spec(mod) is not None
    assert _opt(celery, "--pool") == "solo"  # a build already uses every core via Ray
    # The queue the worker consumes is the one the services send to.
    queue = _opt(celery, "-Q").replace(
        "$INDOORNAV_QUEUE_NAME", w["environment"]["INDOORNAV_QUEUE_NAME"]
    )
    assert queue == _settings(services["api"]).queue_name == _settings(w).queue_name
    # Replicas need distinct Celery hostnames: %h is the container's own.
    assert "%h" in _opt(celery, "-n")
    assert int(w["deploy"]["replicas"]) >= 1


def test_ray_topology_agrees_with_ray_address(services):
    head = _argv(services["ray-head"])
    assert head[:2] == ["ray", "start"] and "--head" in head and "--block" in head
    port = int(_opt(head, "--port"))
    address = f"ray-head:{port}"
    # pipeline/parallel.py joins the cluster named by RAY_ADDRESS.
    assert "RAY_ADDRESS" in (ROOT / "pipeline" / "parallel.py").read_text()
    assert services["worker"]["environment"]["RAY_ADDRESS"] == address
    worker_argv = _argv(services["worker"])
    assert _opt(worker_argv[: worker_argv.index("&&")], "--address") == address
    rw = _argv(services["ray-worker"])
    assert rw[:2] == ["ray", "start"] and "--block" in rw
    assert _opt(rw, "--address") == address
    assert (
        int(_opt(rw, "--num-cpus")) >= 1 and int(services["ray-worker"]["deploy"]["replicas"]) >= 1
    )
    # Tasks read photos by path from the worker's scratch: the same volume on both.
    scratch = _settings(services["worker"]).work_dir
    assert f"worker-scratch:{scratch}" in services["worker"]["volumes"]
    assert f"worker-scratch:{scratch}" in services["ray-worker"]["volumes"]
    for name in ("ray-head", "ray-worker", "worker"):
        assert services[name]["environment"]["RAY_AUTH_MODE"] == "disabled"
    cluster = yaml.safe_load((ROOT / "deploy" / "ray-cluster.yaml").read_text())
    assert cluster["provider"]["type"] and cluster["docker"]["image"].startswith("indoornav-worker")
    assert any(f"--port={port}" in c for c in cluster["head_start_ray_commands"])
    assert any(f":{port}" in c for c in cluster["worker_start_ray_commands"])


def _serves_get(app, path: str) -> bool:
    """Whether the app has a GET route for path (Starlette's own matching, which also
    looks into included routers)."""
    from starlette.routing import Match

    scope = {"type": "http", "method": "GET", "path": path, "root_path": "",
             "query_string": b"", "headers": []}  # fmt: skip
    return any(r.matches(scope)[0] == Match.FULL for r in app.routes)


def test_services_commands_ports_and_healthchecks(services):
    for name in PROJECT_IMAGES["deploy/services.Dockerfile"]:
        svc = services[name]
        argv = _argv(svc)
        assert argv[0] == "uvicorn", name
        mod, attr = argv[1].split(":")
        app = getattr(importlib.import_module(mod), attr)  # the app really exists
        port = int(_opt(argv, "--port"))
        assert _opt(argv, "--host") == "0.0.0.0", name
        published = [str(p) for p in svc["ports"]]
        assert len(published) == 1 and published[0].endswith(f":{port}"), (name, published)
        test = " ".join(svc["healthcheck"]["test"])
        m = re.search(r"http://127\.0\.0\.1:(\d+)(/[^'\"]*)", test)
        assert m and int(m.group(1)) == port, (name, test)
        assert _serves_get(app, m.group(2)), f"{name}: healthcheck path {m.group(2)} not served"


def test_healthchecks_and_dependencies(services):
    healthy = {n for n, s in services.items() if s.get("healthcheck")}
    assert healthy == set(services) - ONE_SHOT
    for name in healthy:
        hc = services[name]["healthcheck"]
        assert hc["test"][0] in ("CMD", "CMD-SHELL") and hc["interval"] and hc["retries"], name
    for name, svc in services.items():
        deps = svc.get("depends_on", {})
        assert isinstance(deps, dict), f"{name}: depends_on needs conditions"
        for dep, cond in deps.items():
            assert dep in services, (name, dep)
            want = "service_completed_successfully" if dep in ONE_SHOT else "service_healthy"
            assert cond["condition"] == want, (name, dep)
    # Whatever talks to the store or the queue waits for both.
    for name in set().union(*PROJECT_IMAGES.values()) - {"ray-head", "ray-worker"}:
        assert {"minio-init", "redis"} <= set(services[name]["depends_on"]), name
    assert set(services["minio-init"]["depends_on"]) == {"minio"}
    for name in ("worker", "ray-worker"):
        assert "ray-head" in services[name]["depends_on"], name
    # No cycles.
    seen: dict[str, int] = {}

    def visit(n: str) -> None:
        assert seen.get(n) != 1, f"dependency cycle through {n}"
        if seen.get(n) == 2:
            return
        seen[n] = 1
        for d in services[n].get("depends_on", {}):
            visit(d)
        seen[n] = 2

    for n in services:
        visit(n)


def test_local_launcher_runs_the_same_services(services):
    spec = importlib.util.spec_from_file_location(
        "local_cluster", ROOT / "deploy" / "local_cluster.py"
    )
    mod = importlib.util.module_from_spec(spec)
    sys.modules.setdefault("local_cluster", mod)  # dataclasses look their module up
    spec.loader.exec_module(mod)
    from_compose = {n: _argv(services[n])[1] for n in PROJECT_IMAGES["deploy/services.Dockerfile"]}
    assert dict(mod.SERVICES) == from_compose
