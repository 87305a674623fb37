"""docker-compose.yml and the Dockerfiles checked against the code, standing in for
`docker compose up` (no Docker engine runs here): it parses (and `docker compose config`
renders it, where the compose plugin is installed); every variable comes from .env.example
(or has a default); every image is pinned by a tag and none comes from the MinIO
repositories Docker Hub no longer serves; the object store is MinIO built from its Go
module by deploy/minio.Dockerfile, at the version the tests run, as a non-root user with
a healthcheck; every service's image or build, command, ports and environment agree
with what the code reads (contracts/settings.py, RAY_ADDRESS of pipeline/parallel.py,
the Celery app and queue, the S3 settings); Redis needs its password and every client's
URL carries it (production settings without it are refused); both project images
install the package, and the services image builds the web client
in a Node stage and copies web/dist where the gateway serves it from; every service has a
healthcheck, the services' on /healthz, which answers 200 only when the store and Redis
do; depends_on conditions point at real services; every module the code imports is a
declared dependency; the local launcher runs the same services."""

from __future__ import annotations

import ast
import importlib
import importlib.util
import inspect
import json
import os
import re
import shlex
import shutil
import subprocess
import sys
import tomllib
from importlib.metadata import packages_distributions
from pathlib import Path
from urllib.parse import urlparse

import pytest
import yaml

from contracts.settings import InsecureSettings, Settings, require_safe_settings

ROOT = Path(__file__).resolve().parents[1]
COMPOSE = ROOT / "docker-compose.yml"
ENV_EXAMPLE = ROOT / ".env.example"

PROJECT_IMAGES = {
    "deploy/services.Dockerfile": {"api", "localize", "route", "dashboard", "gateway"},
    "deploy/worker.Dockerfile": {"ray-head", "ray-worker", "worker"},
}
# The object store: MinIO, built from source (its Docker Hub images are gone).
S3_DOCKERFILE = "deploy/minio.Dockerfile"
THIRD_PARTY = {"redis"}
# Removed from Docker Hub in September 2026 (the MinIO server is archived since April).
REMOVED_IMAGES = {"minio/minio", "minio/mc"}
# What the test puts in place of .env.example's placeholders: secrets fit for production.
STRONG = {
    "MINIO_ROOT_PASSWORD": "5f0c3b9e8a7d6e4f1a2b3c4d",
    "INDOORNAV_UPLOAD_TOKEN": "9c1e7a3b5d2f4e6a8b0c1d2e",
    "INDOORNAV_OPERATOR_TOKEN": "2b4d6f8a0c1e3a5b7d9f1e3c",
    "REDIS_PASSWORD": "7e9a1c3e5b7d9f0a2c4e6b8d",
}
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
def strong_services() -> dict[str, dict]:
    """The services as a .env with every placeholder secret changed would make them."""
    raw = yaml.safe_load(COMPOSE.read_text())
    return _interpolate(raw, {**_env_example(), **STRONG}, set())["services"]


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
    assert set(compose["services"]) == set().union(*PROJECT_IMAGES.values()) | THIRD_PARTY | {"s3"}
    # Every variable of .env.example is used, and nothing used is undocumented.
    assert set(_env_example()) == compose["_used_vars"]


def _docker_compose() -> list[str] | None:
    """The compose CLI (the docker plugin), when it is installed and answers."""
    if shutil.which("docker"):
        r = subprocess.run(["docker", "compose", "version"], capture_output=True, text=True)
        if r.returncode == 0:
            return ["docker", "compose"]
    return None


def test_docker_compose_renders_the_same_config(compose, tmp_path):
    """`docker compose config` (no engine, no pull: it only renders) agrees with the parse
    above. Skipped where the compose plugin is not installed (this machine, CI)."""
    cli = _docker_compose()
    if cli is None:
        pytest.skip("docker compose is not installed: the YAML parse above stands in for it")
    r = subprocess.run(
        [*cli, "-f", str(COMPOSE), "--env-file", str(ENV_EXAMPLE), "config", "--format", "json"],
        capture_output=True, text=True, cwd=tmp_path, timeout=60,
    )  # fmt: skip
    assert r.returncode == 0, r.stderr
    rendered = json.loads(r.stdout)["services"]
    assert set(rendered) == set(compose["services"])
    for name, svc in compose["services"].items():
        assert rendered[name]["image"] == svc["image"], name
        assert rendered[name]["environment"].get("INDOORNAV_REDIS_URL") == (
            svc.get("environment") or {}
        ).get("INDOORNAV_REDIS_URL"), name


def _image_ref(ref: str) -> tuple[str, str | None]:
    """("repository", "tag") of an image reference; the repository without Docker Hub's
    own names for itself ("docker.io/", "library/")."""
    ref = ref.split("@", 1)[0]
    head, _, last = ref.rpartition("/")
    name, _, tag = last.partition(":")
    repo = f"{head}/{name}" if head else name
    for prefix in ("docker.io/", "index.docker.io/", "registry-1.docker.io/"):
        repo = repo.removeprefix(prefix)
    return repo.removeprefix("library/"), tag or None


def _dockerfile_images() -> dict[str, list[str]]:
    """Every FROM image of the Dockerfiles (stages named by an earlier FROM aside)."""
    out = {}
    for dockerfile in [*PROJECT_IMAGES, S3_DOCKERFILE]:
        stages, images = set(), []
        for m in re.finditer(r"^FROM\s+(\S+)(?:\s+AS\s+(\S+))?", (ROOT / dockerfile).read_text(),
                             re.M | re.I):  # fmt: skip
            if m.group(1) not in stages:
                images.append(m.group(1))
            if m.group(2):
                stages.add(m.group(2))
        out[dockerfile] = images
    return out


def test_every_image_is_pinned_and_still_served(services):
    third_party = {n: s["image"] for n, s in services.items() if "build" not in s}
    assert set(third_party) == THIRD_PARTY
    refs = [*third_party.values(), *sum(_dockerfile_images().values(), [])]
    for ref in refs:
        repo, tag = _image_ref(ref)
        assert tag and tag != "latest", f"{ref}: pin the image by a tag"
        assert repo not in REMOVED_IMAGES, f"{ref}: no longer served by Docker Hub"
        assert not repo.startswith("minio/"), f"{ref}: MinIO's Docker Hub images are gone"
    # The tags .env.example gives are the ones the file defaults to.
    raw = COMPOSE.read_text()
    for var in ("REDIS_TAG",):
        default = re.search(r"\$\{" + var + r":-([^}]+)\}", raw).group(1)
        assert _env_example()[var] == default, var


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
    for name in THIRD_PARTY:
        assert ":" in services[name]["image"] and "build" not in services[name], name


def _stages(dockerfile: str) -> list[dict]:
    """The build stages of a Dockerfile: FROM image, stage name and instructions (with
    their continuation lines joined)."""
    text = re.sub(r"\\\n", " ", (ROOT / dockerfile).read_text())
    stages: list[dict] = []
    for line in text.splitlines():
        line = line.strip()
        if not line or line.startswith("#"):
            continue
        word, _, rest = line.partition(" ")
        if word.upper() == "FROM":
            m = re.match(r"(\S+)(?:\s+AS\s+(\S+))?", rest, re.I)
            stages.append({"image": m.group(1), "name": m.group(2), "steps": []})
        elif stages:
            stages[-1]["steps"].append((word.upper(), rest.strip()))
    return stages


def test_both_images_install_the_package():
    """The pinned dependencies first (a code change does not reinstall them), then the
    package itself once its code is copied: `indoornav` and its metadata exist there."""
    for dockerfile in PROJECT_IMAGES:
        final = _stages(dockerfile)[-1]
        steps = final["steps"]
        runs = [(i, arg) for i, (word, arg) in enumerate(steps) if word == "RUN"]
        deps = [i for i, arg in runs if "pip install -r /tmp/requirements.txt" in arg]
        pkg = [i for i, arg in runs if re.search(r"pip install --no-deps (-e )?\.(\s|$)", arg)]
        assert deps and pkg, f"{dockerfile}: pip install of the dependencies and the package"
        # requirements.txt is [project].dependencies of pyproject.toml, pinned there.
        text = (ROOT / dockerfile).read_text()
        assert re.search(
            r"^RUN python - <<'PY' > /tmp/requirements\.txt\n(.*\n)*?.*"
            r'\["project"\]\["dependencies"\].*\n(.*\n)*?PY$',
            text,
            re.M,
        ), dockerfile
        copied = [i for i, (word, arg) in enumerate(steps) if word == "COPY"
                  and arg.split()[0].rstrip("/") in ("contracts", "pipeline", "workers",
                                                     "services", "indoornav")]  # fmt: skip
        assert len(copied) == 5 and deps[0] < min(copied) and max(copied) < pkg[0], dockerfile
        assert "pip check" in steps[pkg[0]][1], f"{dockerfile}: pip check the pins"
        assert ("WORKDIR", "/app") in steps, dockerfile


def test_services_image_builds_the_web_client():
    """A Node stage runs web/'s build (npm ci, npm run build) from the files the build
    reads, and the final image has web/dist where services/gateway.py looks for it."""
    from services.gateway import WEB_DIST

    dockerfile = "deploy/services.Dockerfile"
    stages = _stages(dockerfile)
    node = [s for s in stages[:-1] if _image_ref(s["image"])[0] == "node"]
    assert len(node) == 1 and node[0]["name"], "one named Node stage"
    node = node[0]
    workdir = [arg for word, arg in node["steps"] if word == "WORKDIR"][-1]
    runs = [arg for word, arg in node["steps"] if word == "RUN"]
    assert any(r.startswith("npm ci") for r in runs) and "npm run build" in runs
    # npm ci needs the lock file; the build reads tsconfig.json, build.mjs, src/, public/.
    copied = " ".join(arg for word, arg in node["steps"] if word == "COPY")
    for f in ("package.json", "package-lock.json", "tsconfig.json", "build.mjs", "src/",
              "public/"):  # fmt: skip
        assert f"web/{f}" in copied, f"the Node stage copies web/{f}"
        assert (ROOT / "web" / f).exists(), f
    pkg = json.loads((ROOT / "web" / "package.json").read_text())
    assert "build" in pkg["scripts"]
    assert 'join(here, "dist")' in (ROOT / "web" / "build.mjs").read_text()  # web/dist
    # The final stage copies the Node stage's dist to where the gateway serves it from.
    final = stages[-1]
    dest = WEB_DIST.relative_to(ROOT).as_posix()  # web/dist, beside the services package
    assert (
        "COPY",
        f"--from={node['name']} {workdir.rstrip('/')}/dist/ {dest}/",
    ) in final["steps"], f"{dockerfile}: COPY --from={node['name']} .../dist/ {dest}/"
    assert ("WORKDIR", "/app") in final["steps"]
    # The build context lets the client's sources in, never a local node_modules or dist.
    ignore = (ROOT / "deploy" / "services.Dockerfile.dockerignore").read_text().split()
    assert ignore[ignore.index("*") :] and "*" in ignore
    for f in ("package.json", "package-lock.json", "tsconfig.json", "build.mjs", "src/",
              "public/"):  # fmt: skip
        assert f"!web/{f}" in ignore, f
    assert not any(p.startswith("!web") and ("node_modules" in p or "dist" in p) for p in ignore)
    assert "!web/" not in ignore and "!web" not in ignore


def test_store_settings_agree_with_the_s3_server(services):
    s3 = services["s3"]
    argv = _argv(s3)
    # minio server DIR --address :PORT: its data directory is the volume.
    assert argv[:2] == ["server", "/data"], argv
    api_port = _opt(argv, "--address").rpartition(":")[2]
    assert any(v.endswith(":/data") for v in s3["volumes"]), "objects live on a volume"
    env = s3["environment"]
    for name in set().union(*PROJECT_IMAGES.values()):
        s = _settings(services[name])
        assert s.store == "s3", name
        assert s.s3_endpoint == f"s3:{api_port}", name
        assert s.s3_access_key == env["MINIO_ROOT_USER"], name
        assert s.s3_secret_key == env["MINIO_ROOT_PASSWORD"], name
        assert s.s3_region == env["MINIO_SITE_REGION"], name
        assert s.s3_secure is False, name
    # No one-shot container makes the bucket: whatever opens the store first does.
    from contracts.storage import S3Store, open_store

    assert inspect.signature(S3Store).parameters["create_bucket"].default is True
    assert "create_bucket" not in inspect.getsource(open_store)
    # The healthcheck asks MinIO's unauthenticated readiness path on that port.
    assert f"http://127.0.0.1:{api_port}/minio/health/ready" in s3["healthcheck"]["test"]


_MINIO_MODULE = re.compile(r"github\.com/minio/minio@(v[0-9A-Za-z.+-]+)")


def test_s3_is_minio_built_from_the_pinned_module(services):
    """The map store needs atomic conditional writes (tests/test_mapstore.py races them):
    the deployment builds MinIO from its Go module at the very version scripts/setup.sh
    builds for those tests, in a pinned Go image, and runs it as a non-root user."""
    s3 = services["s3"]
    assert s3["build"] == {"context": ".", "dockerfile": S3_DOCKERFILE}
    stages = _stages(S3_DOCKERFILE)
    assert len(stages) == 2, "a Go build stage and a runtime stage"
    build, final = stages
    repo, tag = _image_ref(build["image"])
    assert repo == "golang" and re.fullmatch(r"1\.\d+\.\d+-bookworm", tag), build["image"]
    # The module version: pinned (a pseudo-version or a release, never @latest), the same
    # in the Dockerfile, in scripts/setup.sh (the tests' binary) and in the image's tag.
    runs = [arg for word, arg in build["steps"] if word == "RUN"]
    install = [r for r in runs if "go install" in r]
    assert len(install) == 1 and "CGO_ENABLED=0" in install[0], install
    versions = set(_MINIO_MODULE.findall(install[0]))
    assert len(versions) == 1, install
    version = versions.pop()
    assert re.fullmatch(r"v\d+\.\d+\.\d+(-[0-9]{14}-[0-9a-f]{12})?", version), version
    setup = set(_MINIO_MODULE.findall((ROOT / "scripts" / "setup.sh").read_text()))
    assert setup == {version}, f"scripts/setup.sh builds {setup}, the deployment {version}"
    assert _image_ref(s3["image"]) == ("indoornav-minio", version), s3["image"]
    # The runtime stage: only the binary from the build stage, run by a non-root user,
    # no console, no self-update, its own healthcheck on the readiness path.
    assert any(word == "COPY" and arg.startswith(f"--from={build['name']} /go/bin/minio ")
               for word, arg in final["steps"]), "the runtime copies the built binary"  # fmt: skip
    users = [arg for word, arg in final["steps"] if word == "USER"]
    assert users and users[-1] not in ("root", "0"), "MinIO runs as a non-root user"
    runs = [arg for word, arg in final["steps"] if word == "RUN"]
    assert any(re.search(r"\buseradd\b.*\b" + re.escape(users[-1]) + r"\b", r) for r in runs)
    env = " ".join(arg for word, arg in final["steps"] if word == "ENV")
    assert "MINIO_BROWSER=off" in env and "MINIO_UPDATE=off" in env, env
    assert "MINIO_ROOT_PASSWORD" not in env, "the root account comes from compose's .env"
    health = [arg for word, arg in final["steps"] if word == "HEALTHCHECK"]
    assert health and "/minio/health/ready" in health[0], health
    tool = s3["healthcheck"]["test"][1]
    assert any(re.search(r"apt-get install .*\b" + re.escape(tool) + r"\b", r) for r in runs)
    entry = [json.loads(arg) for word, arg in final["steps"] if word == "ENTRYPOINT"]
    assert entry == [["minio"]], entry
    # The build context sends nothing: the image takes MinIO from the Go module proxy.
    ignore = (ROOT / "deploy" / "minio.Dockerfile.dockerignore").read_text().splitlines()
    assert [p.strip() for p in ignore if p.strip() and not p.startswith("#")] == ["*"]
    assert not any(word in ("COPY", "ADD") and not arg.startswith("--from=")
                   for stage in stages for word, arg in stage["steps"])  # fmt: skip


def test_queue_settings_agree_with_redis_and_the_workers(services):
    redis_argv = services["redis"]["command"]
    assert redis_argv[0] == "redis-server"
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


def test_redis_requires_its_password_and_every_client_has_it(services, strong_services):
    redis = services["redis"]
    password = redis["environment"]["REDIS_PASSWORD"]
    assert password
    # The entrypoint writes `requirepass "$REDIS_PASSWORD"` to the config file that
    # redis-server is given, then hands over to the image's own entrypoint.
    script = redis["entrypoint"][2]
    conf = redis["command"][1]
    assert redis["entrypoint"][:2] == ["/bin/sh", "-c"] and conf.endswith(".conf")
    assert re.search(r"printf 'requirepass \"%s\"\\n' \"\$REDIS_PASSWORD\" > " + re.escape(conf),
                     script), script  # fmt: skip
    assert script.rstrip().endswith('exec docker-entrypoint.sh "$@"')
    assert password not in " ".join(redis["command"]), "the password stays off argv"
    # The healthcheck authenticates (REDISCLI_AUTH) and needs PONG: an unauthenticated
    # redis-cli ping prints NOAUTH and still exits 0.
    assert redis["environment"]["REDISCLI_AUTH"] == password
    assert "grep -q PONG" in " ".join(redis["healthcheck"]["test"])
    for name in set().union(*PROJECT_IMAGES.values()):
        assert urlparse(_settings(services[name]).redis_url).password == password, name
    # Production settings: what compose gives each process passes with real secrets, is
    # refused with .env.example's placeholders, and is refused without the password.
    for name in set().union(*PROJECT_IMAGES.values()):
        role = "services" if name in PROJECT_IMAGES["deploy/services.Dockerfile"] else "worker"
        good = _settings(strong_services[name])
        assert good.env == "production"
        require_safe_settings(good, role=role)
        with pytest.raises(InsecureSettings, match="REDIS_URL's password is .env.example's"):
            require_safe_settings(_settings(services[name]), role=role)
        bare = good.model_copy(update={"redis_url": good.redis_url.replace(
            f":{STRONG['REDIS_PASSWORD']}@", "")})  # fmt: skip
        assert urlparse(bare.redis_url).password is None
        with pytest.raises(InsecureSettings, match="INDOORNAV_REDIS_URL has no password"):
            require_safe_settings(bare, role=role)
    # `indoornav serve`'s own Redis listens on loopback only: no password needed there.
    local = good.model_copy(update={"redis_url": "redis://127.0.0.1:6390/0"})
    require_safe_settings(local, role="worker")
    with_query = good.model_copy(update={"redis_url": "redis://redis:6379/0?password=" + "a" * 20})
    require_safe_settings(with_query, role="worker")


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
    for name in ("ray-head", "ray-worker", "worker"):
        assert services[name]["environment"]["RAY_AUTH_MODE"] == "disabled"
    cluster = yaml.safe_load((ROOT / "deploy" / "ray-cluster.yaml").read_text())
    assert cluster["provider"]["type"] and cluster["docker"]["image"].startswith("indoornav-worker")
    assert any(f"--port={port}" in c for c in cluster["head_start_ray_commands"])
    assert any(f":{port}" in c for c in cluster["worker_start_ray_commands"])


def _mounts(svc: dict) -> list[tuple[str | None, str]]:
    """(source, target) of each volume: source None for an anonymous volume."""
    out = []
    for v in svc.get("volumes") or []:
        if isinstance(v, dict):
            out.append((v.get("source"), v["target"]))
        else:
            src, sep, rest = v.partition(":")
            out.append((src, rest.split(":")[0]) if sep else (None, src))
    return out


def test_each_ray_node_has_its_own_scratch(compose, services):
    """Ray tasks read a job's photos from the object store (contracts/photos.py), so no
    volume is shared between the Ray nodes: each container's scratch (INDOORNAV_WORK_DIR)
    is an anonymous volume of its own. A named volume or a host directory would be one
    directory for every replica of a service, and for every service mounting it."""
    nodes = PROJECT_IMAGES["deploy/worker.Dockerfile"]
    for name in nodes:
        scratch = str(_settings(services[name]).work_dir)
        mounts = _mounts(services[name])
        assert (None, scratch) in mounts, f"{name}: no scratch volume of its own at {scratch}"
        shared = [src for src, _ in mounts if src is not None]
        assert not shared, f"{name} mounts {shared}: shared by its replicas and other nodes"
    assert "worker-scratch" not in (compose.get("volumes") or {})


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
        # Every service's healthcheck is /healthz: the store and Redis answer.
        assert m.group(2) == "/healthz", (name, test)
        assert _serves_get(app, m.group(2)), f"{name}: healthcheck path {m.group(2)} not served"


@pytest.mark.parametrize("module", ["api", "localize", "route", "dashboard"])
def test_each_service_answers_healthz_only_when_store_and_redis_do(
    module, redis_url, tmp_path, monkeypatch
):
    from conftest import free_port
    from fastapi.testclient import TestClient

    from services.common import reset_caches

    for k in list(os.environ):
        if k.startswith("INDOORNAV_"):
            monkeypatch.delenv(k)
    create_app = importlib.import_module(f"services.{module}.app").create_app

    def status(**env: str) -> int:
        base = {"HOME": str(tmp_path / "home"), "REDIS_URL": redis_url}
        for k, v in {**base, **env}.items():
            monkeypatch.setenv(f"INDOORNAV_{k}", v)
        reset_caches()
        with TestClient(create_app(), raise_server_exceptions=False) as c:
            r = c.get("/healthz")
            assert r.status_code != 200 or r.json() == {"status": "ok"}
            return r.status_code

    try:
        assert status() == 200
        # The store away: an S3 server nobody listens on.
        assert status(STORE="s3", S3_ENDPOINT=f"127.0.0.1:{free_port()}") == 503
        if module == "route":  # the same code in each; the client rides out ~10 s first
            monkeypatch.delenv("INDOORNAV_STORE")
            assert status(REDIS_URL=f"redis://127.0.0.1:{free_port()}/0") == 503
    finally:
        reset_caches()


def test_healthchecks_and_dependencies(services):
    healthy = {n for n, s in services.items() if s.get("healthcheck")}
    assert healthy == set(services), "every service has a healthcheck"
    for name in healthy:
        hc = services[name]["healthcheck"]
        assert hc["test"][0] in ("CMD", "CMD-SHELL") and hc["interval"] and hc["retries"], name
    for name, svc in services.items():
        deps = svc.get("depends_on", {})
        assert isinstance(deps, dict), f"{name}: depends_on needs conditions"
        for dep, cond in deps.items():
            assert dep in services, (name, dep)
            assert cond["condition"] == "service_healthy", (name, dep)
    # Whatever talks to the store or the queue waits for both.
    for name in set().union(*PROJECT_IMAGES.values()) - {"ray-head", "ray-worker"}:
        assert {"s3", "redis"} <= set(services[name]["depends_on"]), name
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


def _declared() -> tuple[set[str], set[str]]:
    """Distribution names of [project].dependencies and of every extra, normalised."""
    proj = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]

    def names(reqs: list[str]) -> set[str]:
        return {re.split(r"[\[=<>!~; ]", r, maxsplit=1)[0].lower().replace("_", "-")
                for r in reqs}  # fmt: skip

    extras = set().union(*(names(v) for v in proj.get("optional-dependencies", {}).values()))
    return names(proj["dependencies"]), extras


def _modules_of(dist_names: set[str]) -> set[str]:
    return {
        mod
        for mod, dists in packages_distributions().items()
        if any(d.lower().replace("_", "-") in dist_names for d in dists)
    }


CODE_DIRS = ("services", "workers", "contracts", "pipeline", "indoornav", "tests", "deploy",
             "bench")  # fmt: skip


def test_every_imported_module_is_declared():
    """What the code imports is the standard library, the project's own code, or a
    distribution pyproject.toml names itself (not one that happens to come along with
    another): the images install [project].dependencies only."""
    runtime, extras = _declared()
    declared = _modules_of(runtime | extras)
    local = {p.stem for d in CODE_DIRS for p in (ROOT / d).rglob("*.py")} | set(CODE_DIRS)
    missing: dict[str, set[str]] = {}
    for d in CODE_DIRS:
        for path in (ROOT / d).rglob("*.py"):
            for node in ast.walk(ast.parse(path.read_text(), str(path))):
                if isinstance(node, ast.Import):
                    mods = [a.name for a in node.names]
                elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
                    mods = [node.module]
                else:
                    continue
                for m in (m.split(".")[0] for m in mods):
                    if m not in sys.stdlib_module_names and m not in local | declared:
                        missing.setdefault(m, set()).add(str(path.relative_to(ROOT)))
    assert not missing, f"imported but not declared in pyproject.toml: {missing}"
    # Code that runs in the images (not tests, bench or dev tools) needs runtime deps:
    # what the healthchecks run inside them, psutil in the ray-worker's.
    in_image = _modules_of(runtime)
    hc_imports = set()
    raw = yaml.safe_load(COMPOSE.read_text())["services"]
    for svc in raw.values():
        test = svc.get("healthcheck", {}).get("test", [])
        if "python" in test and "-c" in test:
            tree = ast.parse(test[test.index("-c") + 1])
            hc_imports |= {a.name.split(".")[0] for n in ast.walk(tree)
                           if isinstance(n, ast.Import) for a in n.names}  # fmt: skip
    assert "psutil" in hc_imports and "psutil" in in_image
    assert not {m for m in hc_imports if m not in sys.stdlib_module_names} - in_image


def test_local_launcher_runs_the_same_services(services):
    spec = importlib.util.spec_from_file_location(
        "local_cluster", ROOT / "deploy" / "local_cluster.py"
    )
    mod = importlib.util.module_from_spec(spec)
    sys.modules.setdefault("local_cluster", mod)  # dataclasses look their module up
    spec.loader.exec_module(mod)
    from_compose = {n: _argv(services[n])[1] for n in PROJECT_IMAGES["deploy/services.Dockerfile"]}
    assert dict(mod.SERVICES) == from_compose
