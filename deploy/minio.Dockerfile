# The object store: MinIO, built from its Go module at the version scripts/setup.sh
# builds for the tests (tests/test_mapstore.py races conditional writes on that binary).
# MinIO's Docker Hub images are gone and the server is archived: deploy/README.md says
# why it is still the one here, and what to watch.
# Built from the repository root: docker build -f deploy/minio.Dockerfile .

# Static binary (no cgo), as scripts/setup.sh builds it; first build 10 min or so.
FROM golang:1.26.8-bookworm AS build
RUN CGO_ENABLED=0 go install github.com/minio/minio@v0.0.0-20260212201848-7aac2a2c5b7c

FROM debian:12.11-slim

# curl: the healthcheck (MinIO's unauthenticated /minio/health/ready).
RUN apt-get update \
 && apt-get install -y --no-install-recommends curl \
 && rm -rf /var/lib/apt/lists/*

COPY --from=build /go/bin/minio /usr/local/bin/minio

# No web console, no self-update. The root account (MINIO_ROOT_USER, MINIO_ROOT_PASSWORD)
# comes from the environment: docker-compose.yml requires both from .env (unset, MinIO
# would fall back to its well-known default account).
ENV MINIO_BROWSER=off \
    MINIO_UPDATE=off

RUN useradd --create-home --uid 1000 minio \
 && mkdir -p /data && chown minio /data
USER minio
EXPOSE 9000

HEALTHCHECK --interval=5s --timeout=5s --retries=12 \
    CMD ["curl", "-fsS", "-o", "/dev/null", "http://127.0.0.1:9000/minio/health/ready"]

ENTRYPOINT ["minio"]
CMD ["server", "/data", "--address", ":9000", "--console-address", ":9001"]
