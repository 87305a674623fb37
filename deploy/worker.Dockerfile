# The worker image: Celery workers and every Ray node (head and workers) run it, since a
# Ray task unpickles pipeline code and calls pycolmap: all nodes need the same package.
# Built from the repository root: docker build -f deploy/worker.Dockerfile .
FROM python:3.11-slim-bookworm

# libusb-1.0-0 and libgomp1: open3d-cpu links them (navigation build); the pip wheels of
# pycolmap and opencv-python-headless bring their own libraries.
RUN apt-get update \
 && apt-get install -y --no-install-recommends libusb-1.0-0 libgomp1 \
 && rm -rf /var/lib/apt/lists/*

ENV PYTHONUNBUFFERED=1 \
    PIP_NO_CACHE_DIR=1 \
    RAY_AUTH_MODE=disabled \
    RAY_USAGE_STATS_ENABLED=0 \
    # One BLAS/OpenMP thread per process: Ray runs one task per CPU already.
    OMP_NUM_THREADS=1 \
    OPENBLAS_NUM_THREADS=1

WORKDIR /app
# Dependencies first (pinned in pyproject.toml): a code change does not reinstall them.
COPY pyproject.toml README.md ./
RUN python - <<'PY' > /tmp/requirements.txt
import tomllib
print("\n".join(tomllib.load(open("pyproject.toml", "rb"))["project"]["dependencies"]))
PY
RUN pip install -r /tmp/requirements.txt
COPY contracts/ contracts/
COPY pipeline/ pipeline/
COPY workers/ workers/
COPY services/ services/
COPY indoornav/ indoornav/
# The package itself, editable as scripts/setup.sh installs it: the `indoornav` command
# and the distribution's metadata, with the code staying in /app. Its dependencies are
# the pinned ones above: pip check fails the build if they do not fit together.
RUN pip install --no-deps -e . && pip check
# Ray's worker processes inherit PYTHONPATH from their node: /app whatever their cwd.
ENV PYTHONPATH=/app

RUN useradd --create-home --uid 1000 indoornav \
 && mkdir -p /scratch /data && chown indoornav /scratch /data
USER indoornav
VOLUME ["/scratch"]

# docker-compose.yml overrides this for the Ray nodes.
CMD ["celery", "-A", "workers.celery_app:app", "worker", "--pool", "solo", "-Q", "indoornav", "-n", "worker@%h", "-l", "INFO"]
