# The whole system on one or a few hosts: object store, queue, a Ray cluster for map
# builds, Celery workers for the job queue, and the services.
#
#   cp .env.example .env   # then change the passwords
#   docker compose up -d --build
#   docker compose up -d --scale ray-worker=4 --scale worker=2   # more of either
#
# Every setting comes from the environment (.env); the INDOORNAV_* names are the ones
# contracts/settings.py reads, RAY_ADDRESS the one pipeline/parallel.py reads.
# tests/test_deploy_compose.py checks this file against the code (no Docker engine needed).
# Sizing, and why the object store is MinIO built from source: deploy/README.md.

name: indoornav

x-indoornav-env: &indoornav-env
  INDOORNAV_HOME: /data
  INDOORNAV_WORK_DIR: /scratch
  INDOORNAV_STORE: s3
  INDOORNAV_S3_ENDPOINT: s3:9000
  INDOORNAV_S3_ACCESS_KEY: ${MINIO_ROOT_USER:?set MINIO_ROOT_USER in .env}
  INDOORNAV_S3_SECRET_KEY: ${MINIO_ROOT_PASSWORD:?set MINIO_ROOT_PASSWORD in .env}
  INDOORNAV_S3_BUCKET: ${INDOORNAV_S3_BUCKET:-indoornav}
  INDOORNAV_S3_SECURE: "false"
  INDOORNAV_S3_REGION: ${INDOORNAV_S3_REGION:-us-east-1}
  # Redis's password (requirepass) in the URL: hex, so it needs no URL escaping.
  INDOORNAV_REDIS_URL: redis://:${REDIS_PASSWORD:?set REDIS_PASSWORD in .env}@redis:6379/0
  INDOORNAV_QUEUE_NAME: ${INDOORNAV_QUEUE_NAME:-indoornav}
  INDOORNAV_JOB_VISIBILITY_TIMEOUT_S: ${INDOORNAV_JOB_VISIBILITY_TIMEOUT_S:-14400}
  INDOORNAV_VERSION_POLL_S: ${INDOORNAV_VERSION_POLL_S:-1.0}
  # Production: every process refuses to start on missing, default or placeholder secrets.
  INDOORNAV_ENV: production
  INDOORNAV_UPLOAD_TOKEN: ${INDOORNAV_UPLOAD_TOKEN:?set INDOORNAV_UPLOAD_TOKEN in .env}
  INDOORNAV_OPERATOR_TOKEN: ${INDOORNAV_OPERATOR_TOKEN:?set INDOORNAV_OPERATOR_TOKEN in .env}
  INDOORNAV_API_KEY: ${INDOORNAV_API_KEY:-}
  INDOORNAV_CORS_ORIGINS: ${INDOORNAV_CORS_ORIGINS:-}
  INDOORNAV_LOCALIZE_RATE_PER_MIN: ${INDOORNAV_LOCALIZE_RATE_PER_MIN:-60}
  RAY_AUTH_MODE: disabled
  RAY_USAGE_STATS_ENABLED: "0"

# The services wait for the store and the queue. Each creates the bucket if it is not
# there yet (contracts/storage.py, S3Store): no one-shot bucket container.
x-needs-store-and-queue: &needs-store-and-queue
  s3:
    condition: service_healthy
  redis:
    condition: service_healthy

x-service: &service
  image: indoornav-services:${INDOORNAV_IMAGE_TAG:-latest}
  build:
    context: .
    dockerfile: deploy/services.Dockerfile
  environment: *indoornav-env
  restart: unless-stopped
  depends_on: *needs-store-and-queue

x-ray-node: &ray-node
  image: indoornav-worker:${INDOORNAV_IMAGE_TAG:-latest}
  build:
    context: .
    dockerfile: deploy/worker.Dockerfile
  environment: *indoornav-env
  restart: unless-stopped
  init: true
  # Ray's object store lives in /dev/shm; Docker's default of 64 MB would push it to disk.
  shm_size: ${RAY_SHM_SIZE:-2gb}
  # Each node's scratch space is its own: an anonymous volume, one per container (also per
  # replica), shared with no other node. Ray tasks read a job's photos from the object
  # store by key (contracts/photos.py), so no filesystem is shared between the nodes.
  volumes:
    - /scratch

services:
  # The object store: MinIO, built from its Go module at a pinned version (the one the
  # tests race conditional writes on; deploy/minio.Dockerfile), serving S3 from its
  # volume as a single drive. The services log in with its root account.
  s3:
    image: indoornav-minio:v0.0.0-20260212201848-7aac2a2c5b7c
    build:
      context: .
      dockerfile: deploy/minio.Dockerfile
    command: ["server", "/data", "--address", ":9000", "--console-address", ":9001"]
    environment:
      MINIO_ROOT_USER: ${MINIO_ROOT_USER:?set MINIO_ROOT_USER in .env}
      MINIO_ROOT_PASSWORD: ${MINIO_ROOT_PASSWORD:?set MINIO_ROOT_PASSWORD in .env}
      MINIO_SITE_REGION: ${INDOORNAV_S3_REGION:-us-east-1}
    volumes:
      - s3-data:/data
    healthcheck:
      # Unauthenticated; the image has curl for it.
      test: ["CMD", "curl", "-fsS", "-o", "/dev/null", "http://127.0.0.1:9000/minio/health/ready"]
      interval: 5s
      timeout: 5s
      retries: 12
    restart: unless-stopped

  # Broker and job records. Append-only file plus snapshots: a restart loses no job.
  # The password goes into a config file written at start (the image's entrypoint then
  # drops to the redis user), so it is in no process's command line; redis-cli, the
  # healthcheck, reads it from REDISCLI_AUTH. Without it a client gets NOAUTH (and
  # redis-cli still exits 0: hence the grep for PONG).
  redis:
    image: redis:${REDIS_TAG:-7.4.6-alpine}
    entrypoint:
      - /bin/sh
      - -c
      - >-
        umask 077 &&
        printf 'requirepass "%s"\n' "$$REDIS_PASSWORD" > /tmp/requirepass.conf &&
        chown redis /tmp/requirepass.conf &&
        exec docker-entrypoint.sh "$$@"
      - sh
    command: ["redis-server", "/tmp/requirepass.conf", "--port", "6379", "--appendonly", "yes", "--appendfsync", "everysec", "--save", "300", "1"]
    environment:
      REDIS_PASSWORD: ${REDIS_PASSWORD:?set REDIS_PASSWORD in .env}
      REDISCLI_AUTH: ${REDIS_PASSWORD:?set REDIS_PASSWORD in .env}
    volumes:
      - redis-data:/data
    healthcheck:
      test: ["CMD-SHELL", "redis-cli -p 6379 ping | grep -q PONG"]
      interval: 5s
      timeout: 3s
      retries: 12
    restart: unless-stopped

  # Ray: one head, N workers (--scale ray-worker=N). The head takes no tasks (num-cpus 0)
  # so a busy node never slows the cluster's control plane.
  ray-head:
    <<: *ray-node
    command:
      - ray
      - start
      - --head
      - --block
      - --port=6379
      - --num-cpus=0
      - --object-store-memory=${RAY_OBJECT_STORE_BYTES:-2000000000}
      - --include-dashboard=true
      - --dashboard-host=0.0.0.0
      - --dashboard-port=8265
      - --disable-usage-stats
    ports:
      - "${RAY_DASHBOARD_PORT:-8265}:8265"
    healthcheck:
      test: ["CMD", "ray", "health-check", "--address=ray-head:6379"]
      interval: 10s
      timeout: 10s
      retries: 12
      start_period: 20s

  ray-worker:
    <<: *ray-node
    command:
      - ray
      - start
      - --block
      - --address=ray-head:6379
      - --num-cpus=${RAY_CPUS_PER_NODE:-4}
      - --object-store-memory=${RAY_OBJECT_STORE_BYTES:-2000000000}
      - --disable-usage-stats
    deploy:
      replicas: ${RAY_WORKERS:-2}
    depends_on:
      ray-head:
        condition: service_healthy
    healthcheck:
      test: ["CMD", "python", "-c", "import psutil, sys; sys.exit(0 if any(p.name() == 'raylet' for p in psutil.process_iter()) else 1)"]
      interval: 15s
      timeout: 5s
      retries: 5
      start_period: 20s

  # Celery workers: each takes one job at a time (solo pool) and drives its build on the
  # Ray cluster. A Ray driver must run on a Ray node, so each worker joins the cluster as
  # a node without CPUs (it runs the driver only: the mapper, database writes), then
  # starts Celery. Distinct hostnames (%h = the container's) tell the workers apart.
  worker:
    <<: *ray-node
    environment:
      <<: *indoornav-env
      RAY_ADDRESS: ray-head:6379
    command:
      - /bin/sh
      - -c
      - >-
        ray start --address=ray-head:6379 --num-cpus=0 --disable-usage-stats &&
        exec celery -A workers.celery_app:app worker --pool solo
        -Q "$$INDOORNAV_QUEUE_NAME" -n worker@%h --without-gossip --without-mingle -l INFO
    deploy:
      replicas: ${CELERY_WORKERS:-2}
    depends_on:
      <<: *needs-store-and-queue
      ray-head:
        condition: service_healthy
    healthcheck:
      test: ["CMD-SHELL", "celery -A workers.celery_app:app inspect ping -d worker@$$HOSTNAME --timeout 10"]
      interval: 60s
      timeout: 30s
      retries: 3
      start_period: 60s

  # The services, each alone (scale localize for query load), and the gateway that serves
  # all of them behind one address (what `indoornav serve` runs; the phone page and the
  # dashboard use it). Each answers /healthz with 200 only when the store and Redis do
  # (services/health.py; the gateway's own in services/gateway.py).
  api:
    <<: *service
    command: ["uvicorn", "services.api.app:app", "--host", "0.0.0.0", "--port", "8000"]
    ports:
      - "${API_PORT:-8001}:8000"
    healthcheck:
      test: ["CMD", "python", "-c", "import urllib.request; urllib.request.urlopen('http://127.0.0.1:8000/healthz', timeout=5)"]
      interval: 10s
      timeout: 8s
      retries: 6
      start_period: 20s

  localize:
    <<: *service
    command: ["uvicorn", "services.localize.app:app", "--host", "0.0.0.0", "--port", "8000"]
    ports:
      - "${LOCALIZE_PORT:-8002}:8000"
    healthcheck:
      test: ["CMD", "python", "-c", "import urllib.request; urllib.request.urlopen('http://127.0.0.1:8000/healthz', timeout=5)"]
      interval: 10s
      timeout: 8s
      retries: 6
      start_period: 20s

  route:
    <<: *service
    command: ["uvicorn", "services.route.app:app", "--host", "0.0.0.0", "--port", "8000"]
    ports:
      - "${ROUTE_PORT:-8003}:8000"
    healthcheck:
      test: ["CMD", "python", "-c", "import urllib.request; urllib.request.urlopen('http://127.0.0.1:8000/healthz', timeout=5)"]
      interval: 10s
      timeout: 8s
      retries: 6
      start_period: 20s

  dashboard:
    <<: *service
    command: ["uvicorn", "services.dashboard.app:app", "--host", "0.0.0.0", "--port", "8000"]
    ports:
      - "${DASHBOARD_PORT:-8004}:8000"
    healthcheck:
      test: ["CMD", "python", "-c", "import urllib.request; urllib.request.urlopen('http://127.0.0.1:8000/healthz', timeout=5)"]
      interval: 10s
      timeout: 8s
      retries: 6
      start_period: 20s

  gateway:
    <<: *service
    command: ["uvicorn", "services.gateway:app", "--host", "0.0.0.0", "--port", "8000"]
    ports:
      - "${GATEWAY_PORT:-8000}:8000"
    healthcheck:
      test: ["CMD", "python", "-c", "import urllib.request; urllib.request.urlopen('http://127.0.0.1:8000/healthz', timeout=5)"]
      interval: 10s
      timeout: 8s
      retries: 6
      start_period: 20s

volumes:
  s3-data:
  redis-data:
