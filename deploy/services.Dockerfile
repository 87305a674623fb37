# The services image: api, localize, route, dashboard and the gateway (one process each;
# docker-compose.yml picks the app). The localiser calls pycolmap, so the pipeline's
# dependencies are here too; Ray is installed (a dependency) but never started.
# Built from the repository root: docker build -f deploy/services.Dockerfile .

# The mobile client (web/): its pinned npm packages (web/package-lock.json), then its
# build into web/dist, as scripts/setup.sh does. Only web/dist goes into the image.
# Node 20: the version scripts/setup.sh asks for; nothing of Node is left in the image.
FROM node:20.20.2-bookworm-slim AS web
WORKDIR /web
COPY web/package.json web/package-lock.json ./
RUN npm ci --no-audit --no-fund --loglevel=error
COPY web/tsconfig.json web/build.mjs ./
COPY web/src/ src/
COPY web/public/ public/
RUN npm run build

FROM python:3.11-slim-bookworm

# open3d-cpu (the navigation artefacts the route service reads) links libusb and libgomp.
RUN apt-get update \
 && apt-get install -y --no-install-recommends libusb-1.0-0 libgomp1 \
 && rm -rf /var/lib/apt/lists/*

ENV PYTHONUNBUFFERED=1 \
    PIP_NO_CACHE_DIR=1 \
    OMP_NUM_THREADS=1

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
# and the distribution's metadata, with the code staying in /app (the dashboard's static
# pages are plain files beside it). Its dependencies are the pinned ones above: pip
# check fails the build if they do not fit together.
RUN pip install --no-deps -e . && pip check
# services/gateway.py serves /app/ from web/dist beside the services package.
COPY --from=web /web/dist/ web/dist/
ENV PYTHONPATH=/app

RUN useradd --create-home --uid 1000 indoornav \
 && mkdir -p /scratch /data && chown indoornav /scratch /data
USER indoornav
EXPOSE 8000

CMD ["uvicorn", "services.gateway:app", "--host", "0.0.0.0", "--port", "8000"]
