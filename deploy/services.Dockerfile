# The services image: api, localize, route, dashboard and the gateway (one process each;
# docker-compose.yml picks the app). The localiser calls pycolmap, so the pipeline's
# dependencies are here too; Ray is installed (a dependency) but never started.
# Built from the repository root: docker build -f deploy/services.Dockerfile .
FROM python:3.11-slim-bookworm

# open3d-cpu (the navigation artefacts the route service reads) links libusb and libgomp.
RUN apt-get update \
 && apt-get install -y --no-install-recommends libusb-1.0-0 libgomp1 \
 && rm -rf /var/lib/apt/lists/*

ENV PYTHONUNBUFFERED=1 \
    PIP_NO_CACHE_DIR=1 \
    OMP_NUM_THREADS=1

WORKDIR /app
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
# Imported from /app (not pip-installed): the dashboard's static pages are plain files
# beside the code, and Ray's worker processes inherit PYTHONPATH from their node.
ENV PYTHONPATH=/app

RUN useradd --create-home --uid 1000 indoornav \
 && mkdir -p /scratch /data && chown indoornav /scratch /data
USER indoornav
EXPOSE 8000

CMD ["uvicorn", "services.gateway:app", "--host", "0.0.0.0", "--port", "8000"]
